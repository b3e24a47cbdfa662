"""The per-step control computation of one follower: divergent flow against CBF-QP, side by side
in one run (run by hand, not in CI):

    python benchmarks/bench_control.py [--steps 20000] [--rounds 5]

Both go through the same Agent.act() an agent process calls every control period, on the same
stream of measurements (a recorded run of configs/paper.toml), so the difference is the barrier:
phi_i = g^T nu / d and one vector term, against building the braking-distance constraint and
solving the QP with DAQP. Also times the QP solve alone, the nominal law alone, and the
model-based prediction stage (controller.predict = "model") alone. Rounds
alternate the controllers so that machine noise hits both alike; the table shows medians.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.agent import Agent  # noqa: E402
from agents.cbf import SafetyFilter  # noqa: E402
from swarm import config  # noqa: E402
from swarm.engines import inprocess  # noqa: E402
from swarm.wire.messages import Sense  # noqa: E402
from swarm.scenario import Scenario  # noqa: E402


def measurements(steps: int) -> list[Sense]:
    """Agent 2's relative measurements along a real run (so the QP sees real, active cases)."""
    cfg = config.load(ROOT / "configs" / "paper.toml", [f"run.duration={steps * 0.001:g}"])
    with tempfile.TemporaryDirectory() as tmp:
        inprocess.run(cfg, Path(tmp))
        traj = np.load(Path(tmp) / "trajectory.npz")
        p, v = traj["p"], traj["v"]
    e, nu = p[:, 1] - p[:, 0], v[:, 1] - v[:, 0]
    return [Sense(2, k, k, k * 0.001, e[k], nu[k]) for k in range(len(e))]


def time_agent(barrier: str, meas: list[Sense]) -> float:
    """Seconds per act() of agent 2 with the given barrier."""
    cfg = config.load(ROOT / "configs" / "paper.toml",
                      [f"controller.barrier={barrier}", "controller.a_max=20",
                       f"run.duration={len(meas) * 0.001:g}"])
    agent = Agent(Scenario.from_config(cfg), 1)
    start = time.perf_counter()
    for k, m in enumerate(meas):  # the link is perfect: message k arrives and is held at k
        agent.push_sense(m)
        agent.act(k)
    return (time.perf_counter() - start) / len(meas)


def time_law(meas: list[Sense], law) -> float:
    """One follower's whole law (nominal, divergent flow, box) from a relative measurement:
    ``law`` is control.follower_input (the C backend where built) or its numpy reference."""
    e_star, zero = np.array([-1.0, 0.0, 0.0]), np.zeros(3)
    rows = [(m.a.tolist(), m.b.tolist()) for m in meas]  # as an agent gets them off the wire
    start = time.perf_counter()
    for e, nu in rows:
        law(e, nu, e_star, None, None, zero, 1.0, 2.0, 7.0, 1.0, 0.3, 1e-6, 20.0)
    return (time.perf_counter() - start) / len(meas)


def time_qp_only(meas: list[Sense]) -> float:
    f = SafetyFilter(0.3, 20.0, 1.0)
    u_nom = np.array([-5.0, 0.0, 0.0])
    zero = np.zeros(3)
    start = time.perf_counter()
    for m in meas:
        f.filter(u_nom, m.a, m.b, zero)
    return (time.perf_counter() - start) / len(meas)


def time_prediction(meas: list[Sense], latency: float = 0.1) -> float:
    """controller.predict = "model" alone, per control step: record the command just sent and
    carry a measurement ``latency`` [s] old to when the next command acts (10 ms later),
    as an agent does (agents.predict.InputHistory)."""
    from agents.predict import InputHistory, capacity

    dt = 0.001
    lag = int(round(latency / dt))
    hist = InputHistory((), 0.01, capacity(latency + 0.01, dt))
    zero = np.zeros(3)
    u = np.array([1.0, -2.0, 0.5])
    start = time.perf_counter()
    for k, m in enumerate(meas):
        hist.record(k * dt, u)
        hist.predict(m.a, m.b, (k - lag) * dt, k * dt, zero)
    return (time.perf_counter() - start) / len(meas)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    meas = measurements(args.steps)
    from agents import control
    from swarm import native

    res: dict[str, list[float]] = {"none": [], "divergent_flow": [], "cbf_qp": [], "qp": [],
                                   "law": [], "law_reference": [], "predict": []}
    for _ in range(args.rounds):
        for name in ("none", "divergent_flow", "cbf_qp"):
            res[name].append(time_agent(name, meas))
        res["qp"].append(time_qp_only(meas))
        res["law"].append(time_law(meas, control.follower_input))
        res["law_reference"].append(time_law(meas, native.REFERENCES["follower_input"]))
        res["predict"].append(time_prediction(meas))
    med = {k: statistics.median(v) * 1e6 for k, v in res.items()}
    print("| per control step of one follower (median of rounds) | us |\n|---|---|")
    print(f"| nominal law only (barrier none) | {med['none']:.1f} |")
    print(f"| divergent flow (the paper) | {med['divergent_flow']:.1f} |")
    print(f"| CBF-QP (nominal + constraint + DAQP solve) | {med['cbf_qp']:.1f} |")
    print(f"| control.follower_input alone, backend {native.name()} | {med['law']:.1f} |")
    print(f"| its numpy reference | {med['law_reference']:.1f} |")
    print(f"| the CBF-QP filter alone (constraint + DAQP solve) | {med['qp']:.1f} |")
    print(f"| predict = model alone (record + predict, 100 ms window; numpy) | "
          f"{med['predict']:.1f} |")
    print(f"\nwhole step: CBF-QP costs {med['cbf_qp'] / med['divergent_flow']:.1f}x the divergent "
          f"flow; the QP filter alone costs {med['qp'] / med['law']:.1f}x the whole follower law")


if __name__ == "__main__":
    main()
