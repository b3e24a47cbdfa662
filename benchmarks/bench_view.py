"""What ``swarm up --view`` costs, run by hand (not in CI):

    python benchmarks/bench_view.py [--rounds 3] [--duration 5] [--out benchmarks/results]

configs/paper.toml, processes engine, lockstep, with and without ``--view`` in the same rounds
(alternating, so that machine noise hits both alike). The view streams to a headless Rerun
server on 127.0.0.1 (``rerun --serve-grpc``, started here, stopped at the end): what a viewer
window would receive, without a window's drawing on this machine's cores. Reports the world's
ticks/s with and without, the viewer process's CPU seconds and RSS (from its done report),
the samples it logged and dropped, and the Rerun server's RSS. Prints a Markdown table and
writes the raw numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from rerun_env import analytics_off  # noqa: E402  (tests/rerun_env.py)
from swarm.apps.view import Sink, rerun_command, spawn  # noqa: E402
from swarm.bus.zenoh_bus import free_port  # noqa: E402


def swarm_up(out: Path, duration: float, view: str | None) -> dict:
    args = [sys.executable, "-m", "swarm", "up", str(ROOT / "configs" / "paper.toml"), "--out",
            str(out), "--no-plots", "--no-live", "--force", "--set", f"run.duration={duration}"]
    if view:
        args += ["--view", view]
    subprocess.run(args, check=True, capture_output=True, env={**os.environ,
                                                                "PYTHONPATH": str(ROOT)})
    return json.loads((out / "summary.json").read_text())


def server_rss_mb(pid: int) -> float | None:
    try:
        import psutil

        proc = psutil.Process(pid)
        return sum(p.memory_info().rss for p in [proc, *proc.children(recursive=True)]) / 2**20
    except Exception:
        return None


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = ap.parse_args()
    port = free_port()
    work = tempfile.TemporaryDirectory()
    sink = Sink(f"rerun+http://127.0.0.1:{port}/proxy",
                spawn(rerun_command("--serve-grpc", "--port", str(port),
                                    "--server-memory-limit", "256MiB"),
                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                      env=analytics_off(Path(work.name) / "xdg")))
    rows: list[dict] = []
    try:
        sink.wait_listening(port)
        with tempfile.TemporaryDirectory() as tmp:
            for k in range(args.rounds):
                for view in (None, sink.url) if k % 2 == 0 else (sink.url, None):
                    s = swarm_up(Path(tmp) / "run", args.duration, view)
                    row = {"round": k, "view": bool(view), "ticks_per_second":
                           s["ticks_per_second"]}
                    if view:
                        row.update(viewer_cpu_s=s["view"]["cpu_s"],
                                   viewer_cpu_run_s=s["view"]["cpu_run_s"],
                                   viewer_rss_mb=s["rss_mb"]["viewer"],
                                   viewer_peak_rss_mb=s["peak_rss_mb"].get("viewer"),
                                   samples_logged=s["view"]["samples_logged"],
                                   samples_dropped=s["view"]["samples_dropped"],
                                   wall_time=s["wall_time"],
                                   server_rss_mb=server_rss_mb(sink.proc.pid))
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    finally:
        sink.stop()
        work.cleanup()
    off = [r["ticks_per_second"] for r in rows if not r["view"]]
    on = [r for r in rows if r["view"]]
    med = statistics.median
    print("\n| | lockstep ticks/s (median of %d) |" % args.rounds)
    print("|---|---|")
    print(f"| without --view | {med(off):.0f} |")
    print(f"| with --view | {med(r['ticks_per_second'] for r in on):.0f} |")
    print(f"\nviewer: CPU {med(r['viewer_cpu_s'] for r in on):.2f} s in all, "
          f"{med(r['viewer_cpu_run_s'] for r in on):.2f} s during the "
          f"{med(r['wall_time'] for r in on):.2f} s of the run, RSS "
          f"{med(r['viewer_rss_mb'] for r in on):.1f} MB (peak "
          f"{med(r['viewer_peak_rss_mb'] or 0 for r in on):.1f}), samples logged "
          f"{med(r['samples_logged'] for r in on):.0f}, dropped "
          f"{med(r['samples_dropped'] for r in on):.0f}; Rerun server RSS "
          f"{max(r['server_rss_mb'] or 0 for r in on):.0f} MB")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "view.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
