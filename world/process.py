"""The world process of ``swarm up``: the World on a Zenoh session."""

from __future__ import annotations

import queue
import threading
import time
from typing import Callable

import numpy as np

from swarm.runtime import drive
from swarm.wire import keys
from swarm.bus import security
from swarm.bus.zenoh_bus import ZenohBus
from swarm.wire.codec import encode
from swarm import strict_json
from swarm.errors import Diverged, first_divergence
from swarm.wire.messages import Control, Frames
from swarm.runtime.node import POLL, Node, Stop
from swarm.wire.protocol import FRAME_CONSUMERS, frame_window
from swarm.scenario import Scenario
from world.world import WorldRole


def main(cfg: dict, run_id: str, listen: list[str], connect: list[str], holder: list,
         wire_timeout: float = 60.0, stall_timeout: float = 30.0,
         frame_consumers: tuple[str, ...] = FRAME_CONSUMERS) -> dict:
    """Run the world until its last tick; returns its statistics. ``holder`` receives the Node
    (so that a failure can still be reported)."""
    scenario = Scenario.from_config(cfg)
    realtime = cfg["run"]["mode"] == "realtime"
    with ZenohBus(listen=listen, connect=connect,
                  extra=security.zenoh_settings(cfg, "world", 0)) as bus:
        node = Node(bus, run_id, "world", 0, cfg)
        holder.append(node)
        role = WorldRole(scenario, bus, run_id, on_wire_error=node.wire_errors,
                         realtime=realtime, clock=time.monotonic,
                         frame_consumers=frame_consumers)
        bus.watch(keys.alive(run_id, "agent", "*"), role.inbox)
        publish = {keys.sense(run_id): role.pub_sense, keys.frame(run_id): role.pub_frame}
        # Realtime never waits: its frames go out through a thread of their own (FrameSender),
        # so that a consumer that is behind holds that thread back, never the world's clock.
        sender = FrameSender(role.pub_frame, frame_window(scenario.n)) if realtime else \
            role.pub_frame
        batcher = FrameBatcher(lambda msg: sender(encode(msg)),
                               1 if realtime else FRAMES_PER_MESSAGE, scenario.ticks)
        role.on_frame = batcher.add
        role.members.on_event = lambda rec: node.report("event", rec)
        expect = {keys.cmd(run_id, i + 1) for i in range(scenario.n)}
        drive.handle_items(role, node.wire(role.inbox, publish, expect, wire_timeout))
        stats: dict = {"mode": cfg["run"]["mode"]}
        start = time.perf_counter()

        def end_frames() -> bytes:
            """The frames computed so far, then their end (blocking: never dropped), so
            that a consumer keeps every tick the world made however the run ends."""
            batcher.flush()
            end = encode(Control("end", strict_json.dumps({"tick": role.k})))
            if isinstance(sender, FrameSender):
                sender.close(end)  # after every frame queued: the same order on the wire
                stats["frames_dropped"] = sender.dropped
            else:
                role.pub_frame(end)
            return end

        try:
            if realtime:
                stats.update(_realtime(node, role, drive.RunClock(node.start_info["t0"])))
                end_frames()  # a consumer whose last frames were dropped knows it is over
            else:
                drive.lockstep(node, role, stall_timeout,
                               lambda: role.behind() or f"commands of agents "
                                       f"{role.world.waiting_for(role.k)} at tick {role.k}")
                wall = time.perf_counter() - start
                stats.update(wall_time=wall, ticks_per_second=scenario.ticks / wall)
        except Diverged as exc:
            # The run ends here: the frames so far, then the end, in order on each key.
            role.pub_sense(end_frames())
            wall = time.perf_counter() - start
            stats.update(diverged=exc.record, ended_at=role.k, wall_time=wall,
                         ticks_per_second=role.k / wall if wall > 0 else None)
        except BaseException:  # stopped (a failure elsewhere, an interrupt) or failed
            try:
                end_frames()
            except Exception:  # the session may be going: what was sent is kept
                pass
            raise
        stats["links"] = {"command": role.world.link_stats()}
        stats["agent_losses"] = role.members.losses
        stats["agent_events"] = role.members.events
        stats["wire_errors"] = node.wire_errors.counts
        node.report("done", stats)
        # Stay until the stop: closing the session now would drop what Zenoh still queues
        # for a consumer that is behind (its acks are still taken meanwhile).
        try:
            while True:
                drive.drain(role, role.inbox.get(timeout=POLL))
                node.poll_control()
        except Stop:
            pass
        return stats


#: Lockstep sends the monitor and recorder this many frames per message (or what 20 ms of wall
#: time gathered): one put and one decode instead of 32 on a 2-core machine's busiest path.
FRAMES_PER_MESSAGE = 32
FRAME_FLUSH_S = 0.02


class FrameBatcher:
    def __init__(self, send, most: int, ticks: int):
        self.send, self.most, self.last = send, most, ticks - 1
        self.pending: list = []
        self.since = 0.0

    def add(self, frame) -> None:
        if not self.pending:
            self.since = time.monotonic()
        self.pending.append(frame)
        if (len(self.pending) >= self.most or frame.tick >= self.last
                or time.monotonic() - self.since > FRAME_FLUSH_S):
            self.flush()

    def flush(self) -> None:
        if self.pending:
            self.send(Frames.join(self.pending))
            self.pending = []


class FrameSender:
    """Realtime frames put on the wire by a thread of their own, through a queue of at most
    ``capacity`` messages: a consumer that is behind blocks that thread (the put waits, as in
    lockstep), never the world's clock; what does not fit in the queue meanwhile (a consumer
    stalled for seconds) is dropped here, counted, and seen missing by the consumers."""

    def __init__(self, put: Callable[[bytes], None], capacity: int):
        self.put = put
        self.queue: queue.Queue = queue.Queue(maxsize=capacity)
        self.dropped = 0
        self.thread = threading.Thread(target=self._run, name="frames", daemon=True)
        self.thread.start()

    def __call__(self, payload: bytes) -> None:
        try:
            self.queue.put_nowait(payload)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while (payload := self.queue.get()) is not None:
            try:
                self.put(payload)
            except Exception:  # the session is closing: nothing more can go out
                return

    def close(self, last: bytes) -> None:
        """Send ``last`` after everything queued, then end the thread once it is all out."""
        self.queue.put(last)
        self.queue.put(None)
        self.thread.join()


def _realtime(node: Node, role: WorldRole, clock: drive.RunClock) -> dict:
    """Tick at t_k = k dt on the wall clock and never wait for commands."""
    s = role.s
    world = role.world
    # Filled now, not zeros: the pages are touched before the first tick, so that the
    # process's memory does not grow with the run (a soak measures that).
    lateness = np.full(s.ticks, np.nan)
    for k in range(s.ticks):
        clock.wait_until(node, role, k * s.dt)
        if role.members.watching:
            role.check_suspects()
        if role.diverged_agents:
            raise Diverged(**first_divergence(role.diverged_agents))
        now = clock.now()
        lateness[k] = now - k * s.dt
        if k % s.period == 0:
            role.send_sense(world.sense(k, sent=now))
        role.on_frame(world.step(k, now=clock.now()))
        role.k = k + 1
        if world.diverged is not None:
            raise world.diverged
    wall = clock.now()
    q = {f"p{p}": float(np.percentile(lateness, p)) for p in (50, 90, 99)}
    q["max"] = float(lateness.max())
    return {"wall_time": wall, "ticks_per_second": s.ticks / wall if wall > 0 else None,
            "lateness_s": q, "late_ticks": int(np.sum(lateness > s.dt)),
            "late_ticks_fraction": float(np.mean(lateness > s.dt)),
            "lateness_by_tenth": lateness_by_tenth(lateness, s.dt)}


def lateness_by_tenth(lateness: np.ndarray, dt: float) -> list[dict]:
    """Tick lateness in each tenth of the run (from_s: where it starts in run time), to see
    whether it drifts over a long run."""
    out = []
    first = 0
    for part in np.array_split(lateness, 10):
        if len(part):
            out.append({"from_s": round(first * dt, 6),
                        **{f"p{q}": float(np.percentile(part, q)) for q in (50, 99)},
                        "max": float(part.max()), "late_fraction": float(np.mean(part > dt))})
        first += len(part)
    return out
