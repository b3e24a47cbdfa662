"""Start one agent by hand and let it join a run: the recipe for runs across machines, here
on one machine over loopback.

    python examples/join_agent.py

It starts `swarm up configs/paper.toml` with agent 4 left out (--external agent:4): the
supervisor spawns the world, agents 1-3, the monitor and the recorder, and waits. Then it
starts agent 4 by hand with the same config, the same --set overrides and the run id, dialling
the supervisor's hub; the run starts once it has joined. On two machines, the second command
runs on the other one, with the first machine's address in --connect (README, Runs across
machines).
"""

from __future__ import annotations

import argparse
import secrets
import subprocess
import sys
from pathlib import Path

from swarm.bus.zenoh_bus import free_port

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "paper.toml")
SETS = ["--set", "run.duration=3"]  # the same overrides on both sides: the configs must match


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/join-example"))
    args = ap.parse_args()
    run_id, hub = f"join-{secrets.token_hex(3)}", f"tcp/127.0.0.1:{free_port()}"
    swarm = [sys.executable, "-m", "swarm"]
    up = subprocess.Popen([*swarm, "up", CONFIG, *SETS, "--run-id", run_id, "--listen", hub,
                           "--external", "agent:4", "--out", str(args.out), "--force",
                           "--no-live", "--no-plots"])
    try:
        agent = subprocess.run([*swarm, "agent", CONFIG, *SETS, "--id", "4", "--run-id", run_id,
                                "--connect", hub], timeout=300)
        code = up.wait(timeout=120)
    finally:
        if up.poll() is None:
            up.terminate()
            up.wait()
    print(f"swarm up exited {code}, agent 4 exited {agent.returncode}")
    sys.exit(code or agent.returncode)


if __name__ == "__main__":
    main()
