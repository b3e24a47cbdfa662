"""A host's K agents' laws: one call each (what a host does) against one vectorised call of the
reference law for all K, run by hand (not in CI):

    python benchmarks/bench_host_law.py [--agents 32] [--calls 2000]

agents.control.follower_input broadcasts over leading dimensions, so a host could compute its
agents' inputs with one numpy call on (K, 3) arrays; each agent's call is swarm._fast's C
function instead, when it is built. Prints both times per host tick (the minimum of 5 repeats,
side by side in one run), for a static edge with the divergent flow under a box of a_max.
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents import control  # noqa: E402
from swarm import native  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", type=int, default=32, help="agents in the host, K")
    ap.add_argument("--calls", type=int, default=2000, help="host ticks per repeat")
    args = ap.parse_args()
    k = args.agents
    rng = np.random.default_rng(0)
    e, nu, e_star, u_nb = (rng.normal(size=(k, 3)) for _ in range(4))
    e += 1.0
    gains = np.full(k, 4.0), np.full(k, 4.0), np.full(k, 1.0)
    rows = [(list(e[i]), list(nu[i]), list(e_star[i]), None, None, list(u_nb[i]), 4.0, 4.0,
             1.0, 1.0, 0.3, 1e-6, 20.0) for i in range(k)]
    reference = native.REFERENCES["follower_input"]

    def one_call_each() -> None:
        for row in rows:
            control.follower_input(*row)

    def one_call_for_all() -> None:
        reference(e, nu, e_star, None, None, u_nb, *gains, 1.0, 0.3, 1e-6, 20.0)

    times = {name: min(timeit.repeat(f, number=args.calls, repeat=5)) / args.calls * 1e6
             for name, f in (("each", one_call_each), ("all", one_call_for_all))}
    print(f"backend {native.name()}, K = {k}: one call per agent {times['each']:.1f} us, "
          f"one vectorised call for all {times['all']:.1f} us a host tick")


if __name__ == "__main__":
    main()
