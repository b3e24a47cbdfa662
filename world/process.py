"""The world process of ``swarm up``: the World on a Zenoh session."""

from __future__ import annotations

import time

import numpy as np

from swarm.errors import Diverged
from swarm.quantiles import named
from swarm.runtime import drive
from swarm.runtime.node import Node
from swarm.runtime.process import STALL_TIMEOUT, Context, Hosting
from swarm.wire import keys
from swarm.wire.codec import encode
from swarm.wire.messages import Control
from swarm.wire.protocol import FRAME_CONSUMERS, frame_window
from world.frames import FRAMES_PER_MESSAGE, FrameOutput, FrameSender
from world.world import WorldRole


class WorldHosting(Hosting):
    """The world in a process of its own. Realtime never waits: its frames go out through a
    thread of their own (FrameSender), so that a consumer that is behind holds that thread
    back, never the world's clock."""

    role = "world"

    def open(self, ctx: Context):
        s, run_id = ctx.scenario, ctx.args.run_id
        consumers = FRAME_CONSUMERS if ctx.args.frame_consumers is None else \
            ctx.args.frame_consumers
        if ctx.realtime:  # a measurement a link cannot take now is dropped, never waited for
            ctx.bus.drop_when_congested([keys.sense(run_id)])
        role = WorldRole(s, ctx.bus, run_id, on_frame=lambda f: None,
                         on_wire_error=ctx.node.wire_errors, realtime=ctx.realtime,
                         clock=time.monotonic, frame_consumers=consumers)
        ctx.bus.watch(keys.alive(run_id, "agent", "*"), role.inbox)
        pub_frame = ctx.bus.publisher(keys.frame(run_id))
        if ctx.realtime:
            role.sender = FrameSender(pub_frame, frame_window(s.n))
            role.frames = FrameOutput(lambda msg: role.sender(encode(msg)), 1, s.ticks,
                                      lambda msg: role.sender.close(encode(msg)))
        else:
            role.sender = None
            role.frames = FrameOutput(lambda msg: pub_frame(encode(msg)), FRAMES_PER_MESSAGE,
                                      s.ticks)
        role.on_frame = role.frames.add
        role.members.on_event = lambda rec: ctx.node.report("event", rec)
        # (the probes wait for room even where realtime data is dropped: they must arrive)
        publish = {keys.sense(run_id): ctx.bus.publisher(keys.sense(run_id), block=True),
                   keys.frame(run_id): pub_frame}
        return role, publish, {keys.cmd(run_id, i + 1) for i in range(s.n)}, set()

    def run(self, ctx: Context, role: WorldRole) -> dict:
        s = ctx.scenario
        stats: dict = {"mode": ctx.cfg["run"]["mode"]}
        start = time.perf_counter()

        def end_frames() -> Control:
            end = role.frames.end(role.k)
            if role.sender is not None:
                stats["frames_dropped"] = role.sender.dropped
            return end

        try:
            if ctx.realtime:
                clock = drive.RunClock(ctx.node.start_info["t0"])
                role.now = clock.now
                stats.update(_realtime(ctx.node, role, clock))
                end_frames()  # a consumer whose last frames were dropped knows it is over
            else:
                drive.lockstep(ctx.node, role, STALL_TIMEOUT,
                               lambda: role.behind() or f"commands of agents "
                                       f"{role.world.waiting_for(role.k)} at tick {role.k}",
                               ctx.cfg["network"]["resend_after"])
                wall = time.perf_counter() - start
                stats.update(wall_time=wall, ticks_per_second=s.ticks / wall)
        except Diverged as exc:
            # The run ends here: the frames so far, then the end, in order on each key.
            role.send_sense(end_frames())
            wall = time.perf_counter() - start
            stats.update(diverged=exc.record, ended_at=role.k, wall_time=wall,
                         ticks_per_second=role.k / wall if wall > 0 else None,
                         state_at_divergence=role.state_at(exc.record["tick"]))
        except BaseException:  # stopped (a failure elsewhere, an interrupt) or failed
            try:
                end_frames()
            except Exception:  # the session may be going: what was sent is kept
                pass
            raise
        stats["links"] = {"command": role.world.link_stats()}
        stats["agent_losses"] = role.members.losses
        stats["agent_events"] = role.members.events
        return stats

    def linger(self, ctx: Context, role: WorldRole) -> None:
        """Stay until the stop: closing the session now would drop what Zenoh still queues
        for a consumer that is behind (its acks are still taken meanwhile)."""
        drive.linger(ctx.node, role)


HOSTING = WorldHosting()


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
        role.end_if_diverged(k)
        now = clock.now()
        lateness[k] = now - k * s.dt
        if k % s.period == 0:
            role.send_sense(world.sense(k, sent=now))
        role.on_frame(world.step(k, now=clock.now()))
        role.k = k + 1
        if world.diverged is not None:
            raise world.diverged
    wall = clock.now()
    q = named(lateness)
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
                        **named(part, (50, 99)),
                        "max": float(part.max()), "late_fraction": float(np.mean(part > dt))})
        first += len(part)
    return out
