"""The raw Zenoh lockstep ceiling: fan one tick out to N processes, wait for all N replies.

    python benchmarks/raw_fanout.py --repliers 4 --ticks 5000 [--shared] [--repeat 3]

A "world" (this process, the hub) publishes a ~200-byte tick message, either one per replier
key (``.../tick/<i>``, the default, like a world sending each agent its own sensing) or one
message on a shared key (``--shared``); N replier processes (fresh interpreters started with
subprocess, each a ZenohBus connecting to the hub) answer every tick with ~100 bytes on
``.../reply/<i>``; the world starts the next tick only when all N replies of this one are in.
Nothing else happens, so ticks/s is the ceiling of any lockstep world loop on this transport.
It goes through :class:`swarm.bus.zenoh_bus.ZenohBus`, so it measures exactly our transport
(publisher options, inbox pump threads and all).

The last line of output is JSON: {"repliers": N, "ticks_per_second": ..., "mode": ...}.
:func:`measure` is importable for other benchmarks.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import struct
import subprocess
import sys
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run by hand from anywhere: make `swarm` importable
    sys.path.insert(0, str(ROOT))

from swarm.bus.zenoh_bus import ZenohBus, free_port  # noqa: E402

TICK_BYTES = 200
REPLY_BYTES = 100
PROBE = -1  # tick number of the probes that establish the routes before timing starts
STOP = -2  # tick number that tells the repliers to exit
HEADER = struct.Struct("<qi")  # tick number, replier index
WAIT = 30.0  # seconds without progress after which the world gives up


def measure(repliers: int, ticks: int, shared: bool, warmup: int = 200) -> float:
    """Lockstep ticks per second of a world and ``repliers`` replier processes.

    ``shared``: one tick message per tick on one key all repliers subscribe to (else one
    message per replier on its own key). ``warmup`` ticks run first and are not timed.
    Every child process is stopped before this returns or raises."""
    if repliers < 1 or ticks < 1:
        raise ValueError("need at least one replier and one tick")
    port = free_port()
    prefix = f"bench/raw/{uuid.uuid4().hex[:8]}"  # keeps concurrent runs apart
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    children: list[subprocess.Popen] = []
    world = ZenohBus(listen=[f"tcp/127.0.0.1:{port}"])
    try:
        world.token(f"{prefix}/alive/world")
        inbox = world.inbox([f"{prefix}/reply/*"])
        world.watch(f"{prefix}/alive/replier/*", inbox=inbox)
        if shared:
            puts = [world.publisher(f"{prefix}/tick")]
        else:
            puts = [world.publisher(f"{prefix}/tick/{i}") for i in range(repliers)]
        for i in range(repliers):
            cmd = [sys.executable, str(Path(__file__).resolve()), "--replier", str(i),
                   "--port", str(port), "--prefix", prefix] + (["--shared"] if shared else [])
            children.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL))

        def next_item(what: str) -> tuple[str, bytes | str]:
            item = inbox.get(timeout=WAIT)
            if item is None:
                dead = [c.args[3] for c in children if c.poll() is not None]
                raise RuntimeError(f"no {what} within {WAIT} s (exited repliers: {dead})")
            return item

        # 1. Every replier is up (its token is seen) ...
        alive: set[str] = set()
        while len(alive) < repliers:
            key, what = next_item("replier presence")
            if what == "put":
                alive.add(key)
        # 2. ... and routes both ways exist: probe until each replier has answered a probe.
        probe = HEADER.pack(PROBE, 0).ljust(TICK_BYTES, b"t")
        answered: set[int] = set()
        deadline = time.monotonic() + WAIT
        while len(answered) < repliers:
            if time.monotonic() > deadline:
                raise RuntimeError(f"only {len(answered)} of {repliers} repliers answered probes")
            for put in puts:
                put(probe)
            until = time.monotonic() + 0.02  # resend period of the probes, not a sync sleep
            while (left := until - time.monotonic()) > 0:
                item = inbox.get(timeout=left)
                if item is None:
                    break
                if isinstance(item[1], bytes):
                    tick, index = HEADER.unpack_from(item[1])
                    if tick == PROBE:
                        answered.add(index)

        # 3. The lockstep loop.
        def run(first: int, count: int) -> None:
            get = inbox.get
            unpack = HEADER.unpack_from
            for tick in range(first, first + count):
                message = HEADER.pack(tick, 0).ljust(TICK_BYTES, b"t")
                for put in puts:
                    put(message)
                missing = repliers
                while missing:
                    item = get(WAIT)
                    if item is None:
                        raise RuntimeError(f"tick {tick}: {missing} replies missing after {WAIT} s")
                    payload = item[1]
                    if isinstance(payload, str):  # liveliness
                        if payload == "delete":
                            raise RuntimeError(f"replier {item[0]} went away during tick {tick}")
                        continue
                    if unpack(payload)[0] == tick:  # late probe answers are skipped
                        missing -= 1

        run(0, warmup)
        t0 = time.perf_counter()
        run(warmup, ticks)
        elapsed = time.perf_counter() - t0

        stop = HEADER.pack(STOP, 0).ljust(TICK_BYTES, b"t")
        for put in puts:
            put(stop)
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        return ticks / elapsed
    finally:
        world.close()  # the world's token goes: repliers still running exit on their own
        _stop_all(children)


def _stop_all(children: list[subprocess.Popen]) -> None:
    """Terminate, then kill, then reap every child, however the measurement ended."""
    for child in children:
        if child.poll() is None:
            child.terminate()
    for child in children:
        try:
            child.wait(timeout=3)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


def replier_main(index: int, port: int, prefix: str, shared: bool) -> int:
    """One replier: answer every tick with REPLY_BYTES; exit on STOP or when the world's token
    goes (so it never outlives a world that died)."""
    with ZenohBus(connect=[f"tcp/127.0.0.1:{port}"]) as bus:
        inbox = bus.inbox([f"{prefix}/tick" if shared else f"{prefix}/tick/{index}"])
        bus.watch(f"{prefix}/alive/world", inbox=inbox)
        reply = bus.publisher(f"{prefix}/reply/{index}")
        bus.token(f"{prefix}/alive/replier/{index}")
        tail = HEADER.pack(0, index)[8:].ljust(REPLY_BYTES - 8, b"r")
        get = inbox.get
        while True:
            item = get(WAIT * 4)
            if item is None:
                return 2  # the world is silent for far too long
            payload = item[1]
            if isinstance(payload, str):
                if payload == "delete":
                    return 0
                continue
            if struct.unpack_from("<q", payload)[0] == STOP:
                return 0
            reply(payload[:8] + tail)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repliers", type=int, default=4)
    parser.add_argument("--ticks", type=int, default=5000)
    parser.add_argument("--warmup", type=int, default=200, help="untimed ticks first")
    parser.add_argument("--shared", action="store_true", help="one tick key for all repliers")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs (fresh processes each); the median is reported")
    parser.add_argument("--replier", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--port", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--prefix", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.replier is not None:
        return replier_main(args.replier, args.port, args.prefix, args.shared)
    # SIGTERM would end the process without running `finally`: turn it into SystemExit so
    # measure() still stops its children (those of a SIGKILLed world exit when its token goes).
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    runs = [measure(args.repliers, args.ticks, args.shared, args.warmup)
            for _ in range(max(1, args.repeat))]
    print(json.dumps({
        "repliers": args.repliers,
        "ticks_per_second": round(statistics.median(runs), 1),
        "mode": "shared" if args.shared else "per-key",
        "ticks": args.ticks,
        "runs": [round(r, 1) for r in runs],
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
