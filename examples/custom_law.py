"""The paper's divergent-flow law (Tang et al., eq. 3) written as a ``controller.law``.

    swarm up configs/paper.toml --set controller.law=examples/custom_law.py:law

gives the built-in law's trajectory (to rounding); `python examples/custom_law.py` compares the
two over 3 s in process. Copy this file to try your own barrier: the
function gets what the follower knows (swarm.law.LawInput) and returns its input u_i; the agent
clips it to the actuator box controller.a_max afterwards. See docs/custom-law.md.
"""

from __future__ import annotations

import numpy as np

from agents import control
from swarm.law import LawInput


def law(x: LawInput) -> np.ndarray:
    """u_i = u^n_i - k_o g_i phi_i: the nominal law plus the constructive barrier feedback."""
    omega_dot = None if x.omega is None else np.zeros(3)  # Assumption 2: constant Omega*_i
    u = control.nominal(x.e, x.nu, x.e_star, x.omega, omega_dot, x.u_neighbour, x.kp, x.kv,
                        x.eta)
    rel = control.relative_state(x.e, x.nu, x.r, x.d_dot)
    return u + control.barrier_term(rel, x.ko, x.d_floor)


if __name__ == "__main__":  # run as a script: this law against the built-in one, 3 s in process
    import tempfile
    from pathlib import Path

    from swarm import config, engines

    paper = Path(__file__).resolve().parents[1] / "configs" / "paper.toml"
    runs = {}
    for name, law_spec in (("builtin", "builtin"), ("custom", f"{Path(__file__).resolve()}:law")):
        cfg = config.load(paper, ["run.duration=3", f"controller.law={law_spec}"])
        with tempfile.TemporaryDirectory() as out:
            outcome = engines.get("inprocess").run(cfg, Path(out))
            if outcome.code:  # the law failed: its engine said why on stderr
                raise SystemExit(outcome.code)
            runs[name] = np.load(Path(out) / "trajectory.npz")["p"]
    gap = float(np.max(np.abs(runs["custom"] - runs["builtin"])))
    print(f"max |p_custom - p_builtin| over {len(runs['custom'])} ticks = {gap:.3g} m")
