"""Watch a running swarm's alerts from another process, over Zenoh.

    python examples/watch_alerts.py                    # starts configs/paper.toml and watches it
    python examples/watch_alerts.py --run-id demo --connect tcp/127.0.0.1:7447

The second form watches a run started elsewhere with the mesh topology (a session from
outside hears only what reaches the hub), for instance:

    swarm up configs/paper.toml --run-id demo --listen tcp/127.0.0.1:7447 \\
        --set transport.topology=mesh

The monitor publishes each alert as JSON on swarm/<run-id>/monitor/alerts: kind 'edge' (an
edge reached d_i <= 0, a collision) or 'pair' (two agents that are not neighbours came within
r), ids, t, tick, value. The watcher ends when the run's supervisor leaves (its liveliness
token on swarm/<run-id>/alive/supervisor/0 goes).
"""

from __future__ import annotations

import argparse
import json
import secrets
import subprocess
import sys
from pathlib import Path

from swarm.bus.zenoh_bus import ZenohBus, free_port
from swarm.wire import keys

ROOT = Path(__file__).resolve().parents[1]


def watch(run_id: str, connect: str, running=lambda: True) -> int:
    """Print every alert of run ``run_id`` until its supervisor leaves (or ``running()`` turns
    false); returns how many."""
    count = 0
    with ZenohBus(connect=[connect]) as bus:  # listens on 127.0.0.1, an ephemeral port
        inbox = bus.inbox([keys.alerts(run_id)])
        bus.watch(keys.alive(run_id, "supervisor", 0), inbox)  # (key, "put" | "delete")
        print(f"watching {keys.alerts(run_id)} through {connect}", flush=True)
        while True:
            item = inbox.get(timeout=1.0)
            if item is None:
                if not running():
                    return count
                continue
            key, payload = item
            if isinstance(payload, str):  # the supervisor's token
                if payload == "delete":
                    print(f"the run ended: {count} alert{'s' * (count != 1)}", flush=True)
                    return count
                continue
            alert = json.loads(payload)
            a, b = alert["ids"]
            what = ("edge collision, d" if alert["kind"] == "edge"
                    else "non-neighbours inside r, dist - r")
            print(f"t = {alert['t']:.3f} s  {alert['kind']} {a}-{b} ({what} = "
                  f"{alert['value']:.4f} m)", flush=True)
            count += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-id", help="the run to watch (default: start one)")
    ap.add_argument("--connect", help="its hub, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--out", type=Path, default=Path("runs/watch-example"),
                    help="the run directory of the run this starts")
    args = ap.parse_args()
    if args.run_id and args.connect:
        watch(args.run_id, args.connect)
        return
    if args.run_id or args.connect:
        sys.exit("error: give both --run-id and --connect, or neither")
    run_id, hub = f"watch-{secrets.token_hex(3)}", f"tcp/127.0.0.1:{free_port()}"
    run = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(ROOT / "configs/paper.toml"),
                            "--run-id", run_id, "--listen", hub, "--out", str(args.out),
                            "--force", "--no-live", "--no-plots", "--set", "run.duration=4",
                            "--set", "transport.topology=mesh"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:  # Zenoh keeps dialling the hub until the supervisor listens
        watch(run_id, hub, running=lambda: run.poll() is None)
    finally:
        if run.poll() is None:
            run.terminate()
        run.wait()


if __name__ == "__main__":
    main()
