"""``swarm calibrate``: the reliable link model's parameters, measured on the real stack.

It runs a config with ``network.namespaces = true`` in realtime, with the emulated links
perfect, so that what each message meets is the kernel's and the transport's alone. Then it
fits, per link class, ``links.<class>`` with ``model = "reliable"``:

- ``dropout``: the kernel's loss on that class's links (the agents' mean);
- ``latency``, ``rto``, ``fast_share`` and ``fast_retransmit``: the values whose model ages
  come closest to the measured p50 and p99 (squared differences of their logarithms,
  ages under a tick counted as one: the emulator's resolution), found on grids (``rto`` from
  1 ms to 2 s): all four together on a coarse one, then each in turn on its fine one, until
  none improves. TCP resends most lost segments after about a round trip (a fast retransmit,
  once later ones are acknowledged) and the rest after its timeout: one ``rto`` alone cannot
  give both the many near-immediate deliveries and the rare long waits.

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


def fit(cfg: dict, summary: dict) -> dict[str, dict[str, Any]]:
    """The reliable model of each link class that carried messages, from a calibration
    run's summary: {class: {model, latency, dropout, rto, fast_share, fast_retransmit,
    measured, fitted}}."""
    dt, period = cfg["run"]["dt"], max(1, round(cfg["run"]["control_dt"] / cfg["run"]["dt"]))
    out: dict[str, dict[str, Any]] = {}
    for cls in LINK_CLASSES:
        per_agent = summary.get("links", {}).get(cls, {})
        arrivals = [s["arrival"] for s in per_agent.values() if s.get("arrival", {}).get("age_s")]
        if not arrivals:
            continue
        measured = {q: float(np.median([a["age_s"][q] for a in arrivals]))
                    for q in ("p50", "p90", "p99")}
        loss = _loss(cfg, [int(i) for i, s in per_agent.items() if "arrival" in s])
        best = _search(loss, dt, period, measured)
        model = _quantiles(loss, dt, period, **best)
        out[cls] = {"model": "reliable", **{k: round(v, 4) for k, v in best.items()},
                    "dropout": round(loss, 4), "measured": measured, "fitted": model}
    return out


#: The quantiles of the ages that the fit matches.
QUANTILES = ("p50", "p99")
#: The fast_share and fast_retransmit values tried.
SHARE_GRID = (0.0, 0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99)
FAST_GRID = np.geomspace(0.001, 0.05, 10)


def _search(loss: float, dt: float, period: int, measured: dict[str, float]
            ) -> dict[str, float]:
    """The parameters of least _error: all four together on a coarse grid, then each over
    its fine grid in turn, the others held, until a round improves nothing (at most 6)."""
    p50 = measured["p50"]
    grids = {
        "latency": sorted({min(p50, dt / 2), *np.geomspace(dt, max(p50, dt), 6).tolist()}),
        "rto": RTO_GRID.tolist(),
        "fast_share": list(SHARE_GRID),
        "fast_retransmit": FAST_GRID.tolist(),
    }
    params = {"latency": min(p50, dt / 2), "rto": 0.2, "fast_share": 0.0,
              "fast_retransmit": 0.001}

    def error(**change: float) -> float:
        return _error(_quantiles(loss, dt, period, **{**params, **change}), measured, dt)

    coarse = [{"latency": v, "rto": r, "fast_share": f, "fast_retransmit": x}
              for v in grids["latency"][::2] for r in grids["rto"][::2] for f in SHARE_GRID
              for x in FAST_GRID[::2]
              if f > 0 or x == FAST_GRID[0]]  # (no fast share: its delay is moot)
    params.update(min(coarse, key=lambda change: error(**change)))
    best = error()
    for _ in range(6):
        moved = False
        for name, grid in grids.items():
            got, value = min((error(**{name: v}), v) for v in grid)
            if got < best - 1e-12:
                params[name], best, moved = float(value), got, True
        if not moved:
            break
    return {k: float(v) for k, v in params.items()}


def _loss(cfg: dict, agent_ids: list[int]) -> float:
    """The mean kernel loss of those agents' links (each direction's, the [network] table's
    with the agent's own on top)."""
    net = cfg["network"]
    losses = [cfg["agents"][i - 1].get("network", {}).get("loss", net["loss"]) for i in agent_ids]
    return float(np.mean(losses)) if losses else net["loss"]


def _quantiles(loss: float, dt: float, period: int, latency: float, rto: float,
               fast_share: float = 0.0, fast_retransmit: float = 0.001, n: int = 4000
               ) -> dict[str, float]:
    """The model's ages [s] at those parameters: p50, p90, p99 of n messages."""
    params = {"latency": latency, "jitter": 0.0, "jitter_dist": "uniform", "dropout": loss,
              "model": "reliable", "rto": rto, "fast_share": fast_share,
              "fast_retransmit": fast_retransmit}
    ages = LinkModel(params, dt, link_rng(0, "sense", 1), period).schedule(n) * dt
    return {f"p{q}": float(np.percentile(ages, q)) for q in (50, 90, 99)}


def _error(model: dict[str, float], measured: dict[str, float], dt: float) -> float:
    return sum((math.log(max(model[q], dt)) - math.log(max(measured[q], dt))) ** 2
               for q in QUANTILES)


def fragment(source: str, cfg: dict, fitted: dict[str, dict[str, Any]], duration: float
             ) -> str:
    """The TOML fragment: a comment saying what was measured, then the [links.*] tables."""
    lines = [f"# swarm calibrate {source}, {date.today().isoformat()}: {duration:g} s in "
             f"realtime across network namespaces (network.loss = {cfg['network']['loss']:g},"
             f" rate = {cfg['network']['rate']:g} bit/s)",
             "# Paste into the config (network.namespaces off) to emulate that stack."]
    for cls, fit_ in fitted.items():
        m, f = fit_["measured"], fit_["fitted"]
        lines += ["", f"# measured ages p50 {m['p50'] * 1e3:.2f} ms, p90 {m['p90'] * 1e3:.2f} ms,"
                      f" p99 {m['p99'] * 1e3:.2f} ms; this model p50 {f['p50'] * 1e3:.2f}, "
                      f"p90 {f['p90'] * 1e3:.2f}, p99 {f['p99'] * 1e3:.2f} ms",
                  f"[links.{cls}]", 'model = "reliable"', f"latency = {fit_['latency']!r}",
                  f"dropout = {fit_['dropout']!r}", f"rto = {fit_['rto']!r}",
                  f"fast_share = {fit_['fast_share']!r}",
                  f"fast_retransmit = {fit_['fast_retransmit']!r}"]
    return "\n".join(lines) + "\n"
