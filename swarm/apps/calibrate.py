"""``swarm calibrate``: the reliable link model's parameters, measured on the real stack.

It runs a config with ``network.namespaces = true`` in realtime, with the emulated links
perfect, so that what each message meets is the kernel's and the transport's alone. Then it
fits, per link class, ``links.<class>`` with ``model = "reliable"``:

- ``latency``: the ages' median;
- ``dropout``: the kernel's loss on that class's links (the agents' mean);
- ``rto``: the retransmission time whose model ages come closest to the measured p50 and p99
  (on a log scale, over a grid from 1 ms to 2 s).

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
    run's summary: {class: {model, latency, dropout, rto, measured, fitted}}."""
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
        latency = round(measured["p50"], 4)
        best = min(RTO_GRID, key=lambda rto: _error(latency, loss, rto, dt, period, measured))
        model = _quantiles(latency, loss, float(best), dt, period)
        out[cls] = {"model": "reliable", "latency": latency, "dropout": round(loss, 4),
                    "rto": round(float(best), 4), "measured": measured, "fitted": model}
    return out


def _loss(cfg: dict, agent_ids: list[int]) -> float:
    """The mean kernel loss of those agents' links (each direction's, the [network] table's
    with the agent's own on top)."""
    net = cfg["network"]
    losses = [cfg["agents"][i - 1].get("network", {}).get("loss", net["loss"]) for i in agent_ids]
    return float(np.mean(losses)) if losses else net["loss"]


def _quantiles(latency: float, loss: float, rto: float, dt: float, period: int,
               n: int = 4000) -> dict[str, float]:
    params = {"latency": latency, "jitter": 0.0, "jitter_dist": "uniform", "dropout": loss,
              "model": "reliable", "rto": rto}
    ages = LinkModel(params, dt, link_rng(0, "sense", 1), period).schedule(n) * dt
    return {f"p{q}": float(np.percentile(ages, q)) for q in (50, 90, 99)}


def _error(latency: float, loss: float, rto: float, dt: float, period: int,
           measured: dict[str, float]) -> float:
    model = _quantiles(latency, loss, rto, dt, period)
    return sum((math.log(max(model[q], dt)) - math.log(max(measured[q], dt))) ** 2
               for q in ("p50", "p99"))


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
                  f"dropout = {fit_['dropout']!r}", f"rto = {fit_['rto']!r}"]
    return "\n".join(lines) + "\n"
