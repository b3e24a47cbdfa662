"""``swarm calibrate``: the reliable link model's parameters, measured on the real stack.

It runs a config with ``network.namespaces = true`` in realtime, with the emulated links
perfect, so that what each message meets is the kernel's and the transport's alone. Then it
fits, per link class, ``links.<class>`` with ``model = "reliable"``:

- ``dropout``: the kernel's loss on that class's links (the agents' mean);
- ``latency``, ``rto``, ``fast_share``, ``fast_retransmit`` and ``queue``: the values whose
  model ages come closest to the measured p50 and p99, the median of the runs' (one run's
  quantiles move by more than 30 % from run to run on the real stack; squared differences of
  their logarithms, ages under a tick counted as one: the emulator's resolution), found on
  grids (``rto`` from 1 ms to 2 s): the first four together on a coarse one with no queue
  bound and on a coarser one with a queue of 0, then each of the five in turn on its fine
  one, until none improves. TCP resends most lost segments after about a round trip
  (a fast retransmit, once later ones are acknowledged) and the rest after its timeout: one
  ``rto`` alone cannot give both the many near-immediate deliveries and the rare long waits.
  And a sender that drops or skips what queues behind a stalled segment gives a median of a
  tick with a tail of hundreds of ms, which a model that holds every message cannot
  (``queue``: unset, or how many wait). The share of messages a model loses beyond the
  real stack's lost share (of the messages sent: an agent sends no command for a measurement
  it skipped, and the emulated run skips those itself) counts against it, squared.

The result is a TOML fragment of ``[links.*]`` tables. Pasted into the config (with
``network.namespaces`` off), it lets the emulated run meet roughly what the real stack did.
"""

from __future__ import annotations

import copy
import math
import tempfile
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np

from swarm import config as config_mod
from swarm.config import LINK_CLASSES
from swarm.quantiles import percentiles
from swarm.wire.links import LinkModel, link_rng

#: The rto values tried [s]: log-spaced from 1 ms to 2 s.
RTO_GRID = np.geomspace(0.001, 2.0, 56)


def measure(cfg: dict, duration: float, out: Path | None = None) -> dict[str, Any]:
    """Run ``cfg`` in realtime across its namespaces, emulated links perfect, for
    ``duration`` s; returns summary.json. Raises RuntimeError naming why a run failed."""
    from swarm import engines

    run = copy.deepcopy(cfg)
    run["run"].update(mode="realtime", duration=duration)
    for cls in LINK_CLASSES:
        run["links"][cls].update(latency=0.0, jitter=0.0, dropout=0.0, model="lossy")
        run["links"][cls].pop("burst", None)
    for agent in run["agents"]:
        agent.pop("links", None)
    run = config_mod.validate(run)
    with tempfile.TemporaryDirectory(prefix="swarm-calibrate-") as tmp:
        outcome = engines.get("processes").run(run, out or Path(tmp) / "run")
    if outcome.code:
        raise RuntimeError(f"the calibration run failed: {outcome.failure or outcome.code}")
    return outcome.summary


def measured_ages(summary: dict, cls: str) -> dict[str, Any] | None:
    """One run's ages [s] on a link class: the agents' median p50, p90 and p99 on arrival,
    and of the share of the messages sent that the transport lost (``missing``). Every
    measurement is sent: its share of seqs that never came. Commands and neighbour inputs:
    their ``lost_fraction``, if every agent's is known; else their share of seqs that never
    came, which counts those never sent too, and then ``never_sent_counted`` is True. None
    where an agent's summary has no share; None for the whole if no agent timed a message."""
    per_agent = summary.get("links", {}).get(cls, {})
    arrivals = [s["arrival"] for s in per_agent.values() if s.get("arrival", {}).get("age_s")]
    if not arrivals:
        return None
    out: dict[str, Any] = {
        q: float(np.median([a["age_s"][q] for a in arrivals])) for q in ("p50", "p90", "p99")}
    lost = [a.get("lost_fraction") for a in arrivals]
    if cls != "sense" and None not in lost:
        out["missing"] = float(np.median(lost))
    else:
        out["missing"] = _median([a.get("missing_fraction") for a in arrivals])
        if cls != "sense":
            out["never_sent_counted"] = True
    return out


def _median(values: list[float | None]) -> float | None:
    """The median, or None if a value is missing (a reading from incomplete data is none)."""
    return None if None in values else float(np.median(values))


def fit(cfg: dict, summaries: list[dict]) -> dict[str, dict[str, Any]]:
    """The reliable model of each link class that carried messages in every calibration run,
    from their summaries: {class: {model, latency, dropout, rto, fast_share, fast_retransmit,
    queue (None: unbounded), measured (the runs' median quantiles), runs (each run's),
    fitted}}."""
    dt, period = cfg["run"]["dt"], max(1, round(cfg["run"]["control_dt"] / cfg["run"]["dt"]))
    # as many messages a stream as a calibration run gave each link (within bounds)
    n = min(20_000, max(1_000, int(summaries[0].get("ticks", 4_000)) // period)) \
        if summaries else 4_000
    out: dict[str, dict[str, Any]] = {}
    for cls in LINK_CLASSES:
        runs = [measured_ages(s, cls) for s in summaries]
        if not runs or None in runs:
            continue
        measured = {q: float(np.median([r[q] for r in runs])) for q in ("p50", "p90", "p99")}
        measured["missing"] = _median([r["missing"] for r in runs])
        if any(r.get("never_sent_counted") for r in runs):
            measured["never_sent_counted"] = True
        per_agent = summaries[0]["links"][cls]
        loss = _loss(cfg, [int(i) for i, s in per_agent.items() if "arrival" in s])
        best = _search(loss, dt, period, measured, n)
        model = _quantiles(loss, dt, period, **best, n=n)
        out[cls] = {"model": "reliable",
                    **{k: v if v is None else round(v, 4) for k, v in best.items()},
                    "dropout": round(loss, 4), "measured": measured, "runs": runs,
                    "fitted": model}
    return out


#: The reliable model's own keys of a [links.<class>] table, which the fit sets.
RELIABLE_KEYS = ("rto", "fast_share", "fast_retransmit", "queue")
#: The quantiles of the ages that the fit matches.
QUANTILES = ("p50", "p99")
#: The fast_share and fast_retransmit values tried.
SHARE_GRID = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)
FAST_GRID = np.geomspace(0.001, 0.05, 10)
#: The queue values tried (None: every message waits).
QUEUE_GRID = (None, 0, 1, 2, 4, 8, 16, 32)


def _search(loss: float, dt: float, period: int, measured: dict[str, float], n: int = 4000
            ) -> dict[str, Any]:
    """The parameters of least _error: the other four together on a coarse grid with no
    queue bound and on a coarser one with a queue of 0 (the two ends of its range), then
    each of the five over its fine grid in turn, the others held, until a round improves
    nothing (at most 6). Of equal errors, the first of a grid wins (the smaller value; no
    queue bound)."""
    p50 = measured["p50"]
    grids = {
        "latency": sorted({min(p50, dt / 2), *np.geomspace(dt, max(p50, dt), 6).tolist()}),
        "rto": RTO_GRID.tolist(),
        "fast_share": list(SHARE_GRID),
        "fast_retransmit": FAST_GRID.tolist(),
        "queue": list(QUEUE_GRID),
    }
    params: dict[str, Any] = {"latency": min(p50, dt / 2), "rto": 0.2, "fast_share": 0.0,
                              "fast_retransmit": 0.001, "queue": None}

    def error(**change: Any) -> float:
        return _error(_quantiles(loss, dt, period, **{**params, **change}, n=n), measured, dt)

    coarse = [{"latency": v, "rto": r, "fast_share": f, "fast_retransmit": x, "queue": q}
              for q, step in ((None, 2), (0, 4)) for v in grids["latency"][::2]
              for r in grids["rto"][::step] for f in SHARE_GRID for x in FAST_GRID[::2]
              if f > 0 or x == FAST_GRID[0]]  # (no fast share: its delay is moot)
    params.update(min(coarse, key=lambda change: error(**change)))
    best = error()
    for _ in range(6):
        moved = False
        for name, grid in grids.items():
            got, at = min((error(**{name: v}), i) for i, v in enumerate(grid))
            if got < best - 1e-12:
                params[name], best, moved = grid[at], got, True
        if not moved:
            break
    return {k: v if v is None else (int(v) if k == "queue" else float(v))
            for k, v in params.items()}


def _loss(cfg: dict, agent_ids: list[int]) -> float:
    """The mean kernel loss of those agents' links (each direction's, the [network] table's
    with the agent's own on top)."""
    net = cfg["network"]
    losses = [cfg["agents"][i - 1].get("network", {}).get("loss", net["loss"]) for i in agent_ids]
    return float(np.mean(losses)) if losses else net["loss"]


#: How many streams of messages a model's quantiles are the median of, each of its own seed:
#: as the real stack's are the median of its agents' and runs' (3 or 4 agents, 3 runs). One
#: stream's p99 is a poor estimate of a reliable link's: at 5 % loss, fast_share 0.99 and rto
#: 191 ms, 4,000 messages of eight seeds gave 188 to 535 ms.
STREAMS = 9


def link_params(table: dict[str, Any]) -> dict[str, Any]:
    """A LinkModel's parameters from a [links.<class>] table's model, latency, dropout and
    (reliable) rto, fast_share, fast_retransmit, queue; no jitter, no bursts."""
    return {"latency": table["latency"], "jitter": 0.0, "jitter_dist": "uniform",
            "dropout": table["dropout"], "model": table.get("model", "lossy"),
            "rto": table.get("rto", 0.2), "fast_share": table.get("fast_share", 0.0),
            "fast_retransmit": table.get("fast_retransmit", 0.001),
            "queue": table.get("queue")}


def model_ages(table: dict[str, Any], dt: float, period: int, n: int = 4000,
               streams: int = STREAMS) -> dict[str, float]:
    """A link model's ages [s] on arrival (p50, p90, p99) and the fraction of its messages
    it loses (``missing``): the median over ``streams`` seeds of each one's first n
    messages (its schedule, the fates its receivers apply)."""
    runs = []
    for seed in range(streams):
        fates = LinkModel(link_params(table), dt, link_rng(seed, "sense", 1),
                          period).schedule(n)
        ages = fates[fates >= 0] * dt
        runs.append([*(percentiles(ages, (50, 90, 99)) if ages.size else [np.nan] * 3),
                     np.mean(fates < 0)])
    p50, p90, p99, missing = np.median(np.array(runs), axis=0)
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "missing": float(missing)}


def _quantiles(loss: float, dt: float, period: int, latency: float, rto: float,
               fast_share: float = 0.0, fast_retransmit: float = 0.001,
               queue: int | None = None, n: int = 4000) -> dict[str, float]:
    """The reliable model's ages [s] at those parameters (model_ages)."""
    return model_ages({"model": "reliable", "latency": latency, "dropout": loss, "rto": rto,
                       "fast_share": fast_share, "fast_retransmit": fast_retransmit,
                       "queue": queue}, dt, period, n)


def _error(model: dict[str, float], measured: dict[str, Any], dt: float) -> float:
    """The squared differences of the quantiles' logarithms, and of the share of messages
    the model loses beyond the real stack's missing share (where that was measured): losing
    what the real stack did not deliver is free, more counts against the model (a queue
    could otherwise meet the ages by losing most messages)."""
    ages = sum((math.log(max(model[q], dt)) - math.log(max(measured[q], dt))) ** 2
               for q in QUANTILES)
    real = measured.get("missing")
    return ages + (0.0 if real is None else max(0.0, model["missing"] - real) ** 2)


def fragment(source: str, cfg: dict, fitted: dict[str, dict[str, Any]], duration: float,
             runs: int = 1) -> str:
    """The TOML fragment: a comment saying what was measured, then the [links.*] tables."""
    lines = [f"# swarm calibrate {source}, {date.today().isoformat()}: {runs} run(s) of "
             f"{duration:g} s in realtime across network namespaces (network.loss = "
             f"{cfg['network']['loss']:g}, rate = {cfg['network']['rate']:g} bit/s)",
             "# Paste into the config (network.namespaces off) to emulate that stack."]
    for cls, fit_ in fitted.items():
        m, f = fit_["measured"], fit_["fitted"]
        spread = ", ".join(f"{r['p99'] * 1e3:.2f}" for r in fit_["runs"])
        missing = ("" if m.get("missing") is None
                   else f"; {100 * m['missing']:.1f} % " + (
                       "missing, never sent included" if m.get("never_sent_counted")
                       else "lost"))
        lines += ["", f"# measured ages p50 {m['p50'] * 1e3:.2f} ms, p90 {m['p90'] * 1e3:.2f} ms,"
                      f" p99 {m['p99'] * 1e3:.2f} ms (the runs' median; each run's p99: "
                      f"{spread} ms){missing}",
                  f"# this model p50 {f['p50'] * 1e3:.2f}, p90 {f['p90'] * 1e3:.2f}, p99 "
                  f"{f['p99'] * 1e3:.2f} ms; {100 * f['missing']:.1f} % lost",
                  f"[links.{cls}]", 'model = "reliable"', f"latency = {fit_['latency']!r}",
                  f"dropout = {fit_['dropout']!r}"]
        lines += [f"{k} = {fit_[k]!r}" for k in RELIABLE_KEYS if fit_.get(k) is not None]
    return "\n".join(lines) + "\n"
