"""Detection latency of the safety monitor in realtime at 1 kHz, run by hand (not in CI):

    python benchmarks/bench_detection.py [--rounds 3] [--duration 10] [--agents 4 32]
                                         [--out benchmarks/results] [--keep DIR]
    python benchmarks/bench_detection.py --inprocess     # only count each scenario's alerts

What it measures: for every edge alert (an edge i-parent(i) reaching d_i <= 0), the time from
the world tick k at which d_i <= 0 first holds to the monitor's alert for tick k on the wire
(key swarm/<run-id>/monitor/alerts), in `swarm up --mode realtime` at run.dt = run.control_dt =
1 ms (the processes engine, one OS process per role, `transport.topology = "mesh"`). The goal
stated for the product: p99 within 2 control periods (2 ms).

Scenario (written by this script, one config per N): the leader and ceil(N/4) - 1 quiet
followers ("anchors", in a chain 5 m apart along -x, well damped and starting at their places,
so that they never move) each have up to 3 oscillating followers, 4 agents per anchor in all:
nearly undamped (kp 300..500, kv = 0.01, ko = 0, controller.barrier = "none"), each started
2.6..3.4 m out on a line that passes 0.1 m from its anchor, so that it swings through the
anchor and back (r = 0.3 m, c = 1 m, d_i(0) > 0), each pass an edge crossing, about 4 a
second per swinging follower (`--inprocess`, lockstep, 10 s: 123 edge alerts with 4 agents,
983 with 32). Links are perfect (zero latency); alerts of kind 'pair' (non-neighbours inside
r) also occur and are counted, not measured.

How: each run is `swarm up CFG --mode realtime --no-plots --no-live --listen
tcp/127.0.0.1:PORT --run-id ID` in its own process group, and this process joins the run
with a `ZenohBus` connected to that hub, subscribed to the alerts, to the world's frames
(`world/frame`, one tick per message in realtime) and to `ctl` (the supervisor's 'start',
info {t0, config_digest}). Its main thread only stamps each arrival with time.monotonic();
the messages are decoded after the run. For an edge alert of tick k:

- A (alert - frame): alert arrival - arrival of frame k at this process. Frame k leaves the
  world when tick k is computed, so A is world tick -> alert on the wire, less one loopback
  hop of the frame (world -> this process): the monitor's own share.
- B (alert - due): alert arrival - the due time of tick k on the run clock, t0 + k dt (t0 a
  time.time() value, converted to the monotonic clock as the roles do,
  swarm/runtime/drive.py's RunClock). B also holds the world's lateness at tick k.
- frame - due: arrival of frame k - its due time (world lateness + one hop), for every frame.

This process is one more subscriber of the frames (the world sends each to one more peer):
the price of seeing them. A monitor that falls behind has frames dropped for it by the world
(summary.json monitor.frames_missing, kept per round): an alert is then for the first tick it
saw inside, so its latency counts from a tick after the one d_i <= 0 first held.

Rounds (--rounds) alternate the order of the N's, so that machine noise hits both alike;
percentiles pool every round's samples of one N (the JSON also keeps each round's). The
columns: `edge alerts` samples measured / alerts the monitor published (summary.json
monitor.edge_alerts), `A` and `B` p50 / p90 / p99 / max in ms, `frame - due` p50 / p99,
`late ticks` the world's late_ticks_fraction (ticks that began more than dt after their due
time) and `lateness p99` from summary.json (the world's own lateness at the start of a tick),
the median over rounds; `p99 <= 2 ms (A / B)`: whether the goal holds for each. If the world
is late, B mostly measures that, not the monitor: compare A. The load average
(os.getloadavg) before each run is recorded: figures from a loaded machine say little. A run
that ends incomplete (exit 4: a world too late for the recorder) is still measured; one with
no ticks (e.g. not wired in time) is listed under the table and in the JSON (`failed_runs`).

Only 127.0.0.1 is used. Every process started is stopped: the `swarm up` run on a normal end
by itself; on Ctrl-C, SIGTERM or a timeout its process group gets SIGINT (the supervisor ends
the run and writes its directory), and SIGKILL if it has not ended within 30 s.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import secrets
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import tomli_w  # noqa: E402

from swarm import native  # noqa: E402
from swarm.bus.zenoh_bus import ZenohBus, free_port  # noqa: E402
from swarm.wire import keys  # noqa: E402
from swarm.wire.bodies import start_body  # noqa: E402
from swarm.wire.codec import control_of, decode  # noqa: E402
from swarm.wire.messages import Control, Frames, WireError  # noqa: E402

DT = 0.001  # s: run.dt = run.control_dt
GOAL_S = 2 * DT  # the product's goal for p99: two control periods
GOLDEN = (math.sqrt(5) - 1) / 2
ANCHOR_SPACING = 5.0  # m
C, R, MISS = 1.0, 0.3, 0.1  # m: edge length, safety distance, how far a swing misses its anchor
STOP_GRACE = 30.0  # s from SIGINT to SIGKILL


def scenario(n: int, duration: float, seed: int = 1) -> dict:
    """The config of N agents described in the module docstring (many edge crossings)."""
    anchors = math.ceil(n / 4)
    agents: list[dict] = [{"p0": [0.0, 0.0, 0.0], "gains": {"kp": 4.0, "kv": 4.0}}]
    for a in range(1, anchors):  # agents 2..anchors: quiet, at their places
        agents.append({"p0": [-ANCHOR_SPACING * a, 0.0, 0.0], "parent": a,
                       "edge": {"c": ANCHOR_SPACING, "g": [-1.0, 0.0, 0.0]},
                       "gains": {"kp": 10.0, "kv": 7.0, "ko": 0.0}})
    for k in range(n - anchors):  # the swinging followers, up to 3 per anchor, 120 deg apart
        anchor = k % anchors
        ang = 2 * math.pi * (k // anchors) / 3
        g = np.array([0.0, math.cos(ang), math.sin(ang)])  # desired bearing, in the y-z plane
        side = np.array([0.0, -math.sin(ang), math.cos(ang)])
        amp = 1.6 + 0.8 * ((k * GOLDEN) % 1.0)  # different amplitudes and gains: out of phase
        kp = 300.0 + 200.0 * ((k * GOLDEN * GOLDEN) % 1.0)
        s = MISS / C  # the swing's line through c g misses the anchor by c s = MISS
        line = g * math.sqrt(1 - s * s) + side * s
        p0 = np.array([-ANCHOR_SPACING * anchor, 0.0, 0.0]) + C * g + amp * line
        agents.append({"p0": [round(float(x), 9) for x in p0], "parent": anchor + 1,
                       "edge": {"c": C, "g": [round(float(x), 12) for x in g]},
                       "gains": {"kp": round(kp, 6), "kv": 0.01, "ko": 0.0}})
    return {
        "run": {"name": f"detection-{n}", "duration": duration, "dt": DT, "control_dt": DT,
                "seed": seed, "mode": "realtime"},
        "controller": {"nominal": "distributed", "barrier": "none", "r": R},
        "leader": {"trajectory": "static"},
        "agents": agents,
        "links": {link: {"latency": 0.0} for link in ("sense", "command", "peer")},
        "transport": {"topology": "mesh"},
    }


class RunFailed(Exception):
    """A run that ended without ticks to measure (e.g. not wired in time on a loaded machine)."""


class Interrupted(Exception):
    """SIGTERM, handled like Ctrl-C."""


def _on_term(signum, frame) -> None:
    raise Interrupted()


def stop(proc: subprocess.Popen) -> None:
    """End the run's process group (pgid = the supervisor's pid, still unreaped so that the id
    cannot have been reused): SIGINT, then SIGKILL after STOP_GRACE s."""
    if proc.poll() is not None:
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut this short
    try:
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=STOP_GRACE)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()
    finally:
        signal.signal(signal.SIGINT, old)


def clock_offset() -> float:
    """time.time() - time.monotonic(), from the tightest of a few readings."""
    best = None
    for _ in range(20):
        a = time.monotonic()
        w = time.time()
        b = time.monotonic()
        if best is None or b - a < best[0]:
            best = (b - a, w - (a + b) / 2)
    return best[1]


def observe(cfg_path: Path, out: Path, duration: float) -> dict:
    """One realtime run observed from this process: the arrivals, decoded, and summary.json."""
    run_id = f"detect-{secrets.token_hex(3)}"
    hub = f"tcp/127.0.0.1:{free_port()}"
    log = out.with_suffix(".log")
    args = [sys.executable, "-m", "swarm", "up", str(cfg_path), "--mode", "realtime",
            "--no-plots", "--no-live", "--listen", hub, "--run-id", run_id, "--out", str(out),
            "--force"]
    load = os.getloadavg()
    arrivals: list[tuple] = []  # (monotonic, key, payload[, time - monotonic on ctl])
    frame_key, alert_key, ctl_key = keys.frame(run_id), keys.alerts(run_id), keys.control(run_id)
    with open(log, "wb") as logf:
        proc = subprocess.Popen(args, stdout=logf, stderr=subprocess.STDOUT,
                                start_new_session=True, env=dict(os.environ))
        try:
            # Zenoh keeps dialling the hub until the supervisor listens; the children take
            # seconds to start and wire, so this session has joined long before 'start'.
            with ZenohBus(connect=[hub]) as bus:
                inbox = bus.inbox([alert_key, frame_key, ctl_key])
                deadline = time.monotonic() + duration + 600.0
                get, now, append = inbox.get, time.monotonic, arrivals.append
                while True:
                    item = get(timeout=0.5)
                    stamp = now()
                    if item is None:
                        if proc.poll() is not None:
                            break
                        if stamp > deadline:
                            raise RunFailed(f"the run did not end within {duration + 600:g} "
                                            f"s: stopped (see {log})")
                        continue
                    if item[0] == ctl_key:  # the offset when it came, as the roles take it
                        append((stamp, *item, clock_offset()))
                    else:
                        append((stamp, *item))
            code = proc.wait()
        finally:
            stop(proc)
    # Exit 4 with a summary: the run ended but is incomplete (a world too late to keep up
    # drops frames for the recorder); its alerts are still measured, and that is recorded.
    summary = json.loads((out / "summary.json").read_text()) \
        if (out / "summary.json").exists() else {}
    if code not in (0, 4) or "monitor" not in summary or not summary.get("ticks"):
        text = log.read_text(errors="replace").splitlines()
        why = next((line for line in text if line.startswith("error:")), "no error line")
        raise RunFailed(f"swarm up exited {code} without a measurable run ({why}; see {log})")
    res = analyse(arrivals, frame_key, alert_key, ctl_key, summary, load)
    res["exit_code"] = code
    return res


def analyse(arrivals: list, frame_key: str, alert_key: str, ctl_key: str, summary: dict,
            load: tuple) -> dict:
    """Latencies A and B of every edge alert, and frame - due of every frame."""
    t0 = offset = None
    frame_at: dict[int, float] = {}
    alerts: list[tuple[float, dict]] = []
    errors = 0
    for stamp, key, payload, *at in arrivals:
        try:
            if key == frame_key:
                frames = decode(payload, (Frames, Control))  # Controls: probes, the 'end'
                if isinstance(frames, Control):
                    continue
                for k in range(frames.tick, frames.tick + frames.count):
                    frame_at.setdefault(k, stamp)
            elif key == alert_key:
                alerts.append((stamp, json.loads(payload)))
            elif key == ctl_key:
                ctl = control_of(payload, "start")
                if ctl is not None and t0 is None:
                    t0, offset = start_body(ctl)["t0"], at[0]
        except (WireError, ValueError):
            errors += 1
    origin = None if t0 is None else t0 - offset  # run time 0 on this process's monotonic clock
    edge = [(s, a) for s, a in alerts if a["kind"] == "edge"]
    lat_a = [s - frame_at[a["tick"]] for s, a in edge if a["tick"] in frame_at]
    lat_b = [] if origin is None else [s - (origin + a["tick"] * DT) for s, a in edge]
    frame_due = [] if origin is None else [s - (origin + k * DT) for k, s in frame_at.items()]
    return {
        "load_before": [round(x, 2) for x in load],
        "start_seen": t0 is not None,
        "edge_alerts_received": len(edge),
        "edge_alerts_published": summary["monitor"]["edge_alerts"],
        "pair_alerts_received": len(alerts) - len(edge),
        "edge_alerts_without_frame": len(edge) - len(lat_a),
        "frames_received": len(frame_at),
        "ticks_recorded": summary["ticks"],
        "undecodable": errors,
        "late_ticks_fraction": summary.get("late_ticks_fraction"),
        "lateness_s": summary.get("lateness_s"),
        "ticks_per_second": summary.get("ticks_per_second"),
        "frames_missing_at_monitor": summary["monitor"].get("frames_missing"),
        "frames_missing_at_recorder": summary.get("frames_missing"),
        "complete": summary.get("complete"),
        "a_s": lat_a, "b_s": lat_b, "frame_due_s": frame_due,
    }


def quantiles(xs: list[float]) -> dict | None:
    if not xs:
        return None
    a = np.asarray(xs)
    return {"n": len(xs), **{f"p{q}": float(np.percentile(a, q)) for q in (50, 90, 99)},
            "max": float(a.max())}


def ms(q: dict | None, which=("p50", "p90", "p99", "max")) -> str:
    return "-" if q is None else " / ".join(f"{q[w] * 1e3:.2f}" for w in which)


def check_inprocess(sizes: list[int], duration: float, tmp: Path) -> None:
    """Each scenario once in lockstep with the in-process engine: its edge and pair alerts."""
    for n in sizes:
        cfg = tmp / f"detection-{n}.toml"
        cfg.write_bytes(tomli_w.dumps(scenario(n, duration)).encode())
        out = tmp / f"inprocess-{n}"
        subprocess.run([sys.executable, "-m", "swarm", "up", str(cfg), "--engine", "inprocess",
                        "--mode", "lockstep", "--no-plots", "--out", str(out), "--force"],
                       check=True, stdout=subprocess.DEVNULL, timeout=1800)
        mon = json.loads((out / "summary.json").read_text())["monitor"]
        print(f"N = {n}: {mon['edge_alerts']} edge alerts, {mon['pair_alerts']} pair alerts in "
              f"{duration:g} s (lockstep, in process)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=10.0, help="run seconds per run")
    ap.add_argument("--agents", type=int, nargs="+", default=[4, 32])
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    ap.add_argument("--keep", type=Path, help="keep the configs and run directories here")
    ap.add_argument("--inprocess", action="store_true",
                    help="only count each scenario's alerts in process (lockstep), and exit")
    args = ap.parse_args()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # also when started in background
    signal.signal(signal.SIGTERM, _on_term)
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.keep or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        if args.inprocess:
            check_inprocess(args.agents, args.duration, tmp)
            return
        args.out.mkdir(parents=True, exist_ok=True)
        cfgs = {}
        for n in args.agents:
            cfgs[n] = tmp / f"detection-{n}.toml"
            cfgs[n].write_bytes(tomli_w.dumps(scenario(n, args.duration)).encode())
        runs: dict[int, list[dict]] = {n: [] for n in args.agents}
        failed: list[dict] = []
        try:
            for r in range(args.rounds):
                order = args.agents if r % 2 == 0 else args.agents[::-1]
                for n in order:
                    try:
                        res = observe(cfgs[n], tmp / f"run-{n}-{r}", args.duration)
                    except RunFailed as why:
                        failed.append({"n": n, "round": r, "why": str(why)})
                        print(f"round {r}, N = {n}: {why}", flush=True)
                        continue
                    runs[n].append(res)
                    print(f"round {r}, N = {n}: {len(res['a_s'])} samples, A p50/p99 "
                          f"{ms(quantiles(res['a_s']), ('p50', 'p99'))} ms, B p50/p99 "
                          f"{ms(quantiles(res['b_s']), ('p50', 'p99'))} ms, late ticks "
                          f"{res['late_ticks_fraction']:.1%}, load {res['load_before'][0]:.1f}",
                          flush=True)
        except (KeyboardInterrupt, Interrupted):
            print("interrupted: the rounds done so far follow", file=sys.stderr, flush=True)
    report(args, runs, failed)


SAMPLES = ("a_s", "b_s", "frame_due_s")  # a run's latency samples [s]


def report(args: argparse.Namespace, runs: dict[int, list[dict]], failed: list[dict]) -> None:
    """Write detection.json and print the Markdown table (pooled over the rounds of each N)."""
    result: dict = {"when": time.strftime("%Y-%m-%d %H:%M"), "rounds": args.rounds,
                    "duration_s": args.duration, "dt_s": DT, "goal_p99_s": GOAL_S,
                    "c_built": native._fast is not None, "cpus": os.cpu_count(),
                    "failed_runs": failed, "by_n": {}}
    for n, rs in runs.items():
        if not rs:
            continue
        pooled = {k: quantiles([x for r in rs for x in r[k]]) for k in SAMPLES}
        result["by_n"][str(n)] = {
            **pooled,
            "goal_met_a": pooled["a_s"] is not None and pooled["a_s"]["p99"] <= GOAL_S,
            "goal_met_b": pooled["b_s"] is not None and pooled["b_s"]["p99"] <= GOAL_S,
            "late_ticks_fraction_median": statistics.median(r["late_ticks_fraction"]
                                                            for r in rs),
            "lateness_p99_s_median": statistics.median(r["lateness_s"]["p99"] for r in rs),
            "rounds": [{**{k: v for k, v in r.items() if k not in SAMPLES},
                        **{k: quantiles(r[k]) for k in SAMPLES}} for r in rs],
        }
    (args.out / "detection.json").write_text(json.dumps(result, indent=2))
    if not result["by_n"]:
        print("no run was measured", flush=True)
    print("\n| N | edge alerts (measured / published) | A: alert - frame, p50 / p90 / p99 / "
          "max (ms) | B: alert - due, p50 / p90 / p99 / max (ms) | frame - due, p50 / p99 (ms) "
          "| late ticks | lateness p99 (ms) | p99 <= 2 ms (A / B) |")
    print("|---|---|---|---|---|---|---|---|")
    for n, row in result["by_n"].items():
        rs = runs[int(n)]
        measured = sum(len(r["a_s"]) for r in rs)
        published = sum(r["edge_alerts_published"] for r in rs)
        goal = " / ".join("yes" if row[g] else "no" for g in ("goal_met_a", "goal_met_b"))
        print(f"| {n} | {measured} / {published} | {ms(row['a_s'])} | {ms(row['b_s'])} | "
              f"{ms(row['frame_due_s'], ('p50', 'p99'))} | "
              f"{row['late_ticks_fraction_median']:.1%} | "
              f"{row['lateness_p99_s_median'] * 1e3:.2f} | {goal} |")
    for f in failed:
        print(f"\nround {f['round']}, N = {f['n']} not measured: {f['why']}")
    loads = [r["load_before"][0] for rs in runs.values() for r in rs]
    if loads:
        print(f"\nload average (1 min) before the runs: {min(loads):.1f} .. {max(loads):.1f} "
              f"on {os.cpu_count()} CPUs; results in {args.out / 'detection.json'}")


if __name__ == "__main__":
    main()
