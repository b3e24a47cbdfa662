"""The in-process engine: the world and every agent in one process, over a MemoryBus.

The roles are the same classes the processes engine runs; a deterministic scheduler hands each
role its messages and lets it advance as far as they allow. It is the reference the Zenoh
emulator must equal, and the fast path for tests and sweeps.
"""

from __future__ import annotations

import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

# Loaded with the engine, not at the first random draw of a run: an interrupt that lands inside
# the import of numpy.random's compiled modules is lost (the run went on and exited 0).
import numpy as np
import numpy.random  # noqa: F401

from agents.agent import AgentRole
from swarm import law as user_law
from swarm.law_helper import Hosted
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.engines.base import (FAILED, INTERRUPTED, TERMINATED, Capabilities, Engine, Outcome,
                               RunOptions, interrupted_summary)
from swarm.engines.interrupts import Interrupted, Signals
from swarm.errors import Diverged, RunFailure, RunInterrupted, first_divergence
from swarm.roles.monitor.monitor import MonitorRole
from swarm.roles.recorder.recorder import Recorder, RecorderRole, reserve
from swarm.roles.viewer.viewer import ViewerRole, close_stream
from swarm.runtime import drive
from swarm.wire import keys
from swarm.wire.codec import encode
from swarm.safety import SafetyMonitor
from swarm.scenario import Scenario
from world.frames import FRAMES_PER_MESSAGE, FrameOutput
from world.world import WorldRole


class Deadlock(RuntimeError):
    """No role can advance and no message is in flight: a bug, never a user mistake."""


def simulate(scenario: Scenario, recorder: Recorder, monitor: SafetyMonitor | None = None,
             run_id: str = "inprocess", serialize: bool = False, scene: Any = None,
             roles: Iterable[Callable[[MemoryBus], Any]] = (),
             check: Callable[[], None] | None = None) -> dict:
    """Run every tick: the world, every agent, the monitor, the recorder (into ``recorder``)
    and, with a viewer's ``scene``, the viewer, all over one in-memory bus, driven together
    (swarm.runtime.drive.together). Returns run statistics. ``monitor``: the SafetyMonitor the
    monitor role keeps (default a fresh one). ``roles``: factories of roles of the caller's
    own, each made on the run's bus (docs/architecture.md, "Adding a role"). With
    ``serialize``, every message crosses the bus as msgpack bytes, as over Zenoh (slower, same
    result). ``check()`` runs between two roles' turns (drive.together); what it raises ends
    the run there, after the consumers took every frame computed, as any other exception does:
    raised anywhere else, an interrupt may cut one role's handling of one message."""
    net = MemoryNetwork(objects=not serialize)
    bus = MemoryBus(net)
    # no frame consumers to wait for: one scheduler runs every role
    world = WorldRole(scenario, bus, run_id, on_frame=lambda frame: None)
    frames = FrameOutput(bus.message_publisher(keys.frame(run_id), encode), FRAMES_PER_MESSAGE,
                         scenario.ticks)
    world.on_frame = frames.add
    watch = MonitorRole(scenario, MemoryBus(net), run_id, safety=monitor)
    reporting: list[Any] = [RecorderRole(scenario, MemoryBus(net), run_id, recorder)]  # stats
    if scene is not None:
        reporting.append(ViewerRole(scenario, MemoryBus(net), run_id, scene))
    consumers = [watch, *reporting, *(make(MemoryBus(net)) for make in roles)]
    spec = scenario.cfg["controller"]["law"]
    # A user's law runs in a helper process (swarm.law_helper.Hosted): however it fails (an exit, a
    # crash, a call past the limit), this process goes on to write what was recorded.
    law = None
    if spec != user_law.BUILTIN and scenario.n > 1:
        try:
            law = Hosted(spec, check=check, agents=range(2, scenario.n + 1))  # followers
        except user_law.LawError as err:
            raise RunFailure(f"controller.law {user_law.shown(spec)}: {err}") from None
    found: list[dict] = []  # divergences: the world's, then the agents' (first_divergence)

    def world_diverged(role: Any, exc: Diverged) -> None:
        # The run ends here: the frames so far, then the end, in order on each key.
        found.append(exc.record)
        world.send_sense(frames.end(world.k))

    agents: list[AgentRole] = []
    try:
        agents = [AgentRole(scenario, i, MemoryBus(net), run_id, law=law)
                  for i in range(scenario.n)]
        everyone: list[Any] = [world, *agents, *consumers]
        start = time.perf_counter()
        drive.together(everyone, world_diverged, check)
        wall = time.perf_counter() - start
        stuck = [r for r in everyone if not r.done]
        if stuck and not (found or any(a.diverged for a in agents)):
            raise Deadlock(f"no role can advance at tick {world.k}: world waits for "
                           f"{world.world.waiting_for(world.k)}")
    except BaseException:  # a failure or an interrupt: the frames computed are recorded
        if not found:
            frames.end(world.k)
        drive.together(consumers)
        raise
    finally:
        if law is not None:
            law.close()
    diverged = first_divergence(found + [a.diverged for a in agents if a.diverged])
    stats = {
        "diverged": diverged,
        "state_at_divergence": diverged and world.state_at(diverged["tick"]),
        "engine": "inprocess",
        "wall_time": wall,
        "ticks_per_second": scenario.ticks / wall if wall > 0 else None,
        "controller": {str(a.agent.id): a.agent.stats() for a in agents if a.agent.stats()},
        "links": {
            "command": world.world.link_stats(),
            "sense": {str(a.agent.id): a.agent.sense.stats.summary(scenario.dt) for a in agents},
            "peer": {str(a.agent.id): a.agent.peer.stats.summary(scenario.dt)
                     for a in agents if a.agent.peer is not None},
        },
    }
    for role in reporting:
        stats.update(role.stats())
    stats["monitor"] = watch.live()
    return stats


def run(cfg: dict, out: Path, view_url: str | None = None,
        on_interrupt: Callable[[], None] | None = None) -> dict:
    """Run a validated config in process, write the run directory, return the summary. With
    ``view_url``, the run is logged as it goes to the Rerun gRPC proxy there.

    Ctrl-C and SIGTERM are only noted while the run goes (swarm.engines.interrupts): the run
    ends at the next turn of its loop, writes the ticks recorded so far, marked
    ``"interrupted": true``, and raises RunInterrupted with that summary and the signal's
    number; ``on_interrupt`` is called then (the CLI ignores further signals there, so that
    they cannot cut what it has left to say)."""
    start = time.perf_counter()
    signals = Signals()
    recorder: Recorder | None = None
    monitor: SafetyMonitor | None = None
    scene = None
    stopped: dict | None = None  # the summary of a run interrupted
    with signals.installed():
        try:
            reserve(out)
            scenario = Scenario.from_config(cfg)
            recorder = Recorder(scenario)
            monitor = SafetyMonitor(scenario.parent, cfg["controller"]["r"])
            if view_url is not None:
                scene = _scene(cfg, scenario, view_url)
            # a law or a state past float64's range overflows: that is the verdict 'diverged'
            # (or, finite, the run's numbers), not a warning per operation
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                stats = simulate(scenario, recorder, monitor, scene=scene, check=signals.check)
        except (RunFailure, Interrupted, KeyboardInterrupt) as exc:
            if isinstance(exc, RunFailure) and not signals.got:  # e.g. a user's law raised:
                if recorder is not None and monitor is not None:  # keep what was recorded
                    exc.summary = recorder.finish(out, {"engine": "inprocess",
                                                        "failure": str(exc),
                                                        "monitor": monitor.live()})
                raise
            # an interrupt (KeyboardInterrupt: off the main thread), or a failure a signal to
            # the whole group caused (it ended the law's helper too): the interrupt it is
            stopped = interrupted_summary(cfg, out, "inprocess", time.perf_counter() - start,
                                          recorder, monitor)
        finally:
            lost = close_stream(scene.rec) if scene is not None else None
        if stopped is None:
            if lost:
                print(f"warning: the Rerun viewer went away: {lost}", file=sys.stderr,
                      flush=True)
                stats["view"]["sink_error"] = lost
            late = list(signals.got)  # read once: a signal may come while this writes
            if late:  # however late it came, the run was interrupted
                stats["interrupted"] = True
            stopped = recorder.finish(out, stats, stats.pop("diverged"),
                                      stats.pop("state_at_divergence"))
            if not late:
                return stopped
        if on_interrupt is not None:  # inside: the handlers it sets stay (installed())
            on_interrupt()
    raise RunInterrupted(stopped, signals.got[0] if signals.got else None)


def _scene(cfg: dict, scenario: Scenario, view_url: str) -> Any:
    """The viewer role's Scene, logging the run to the Rerun gRPC proxy at ``view_url``."""
    from swarm import config as config_mod
    from swarm.roles.viewer.viewer import Scene, open_stream

    rec = open_stream(f"{cfg['run']['name']}-inprocess", url=view_url)
    scene = Scene(scenario, rec)
    scene.setup(config_mod.dumps(cfg))
    return scene


class InProcess(Engine):
    name = "inprocess"
    summary = "one process, every role over the in-memory bus (lockstep)"
    capabilities = Capabilities(frozenset({"lockstep"}), frozenset({"view_url"}))

    def _run(self, cfg: dict, out: Path, options: RunOptions) -> Outcome:
        try:
            return Outcome(run(cfg, out, view_url=options.view_url,
                               on_interrupt=options.on_interrupt))
        except RunFailure as exc:  # what was recorded is written: say so, and what it was
            summary = exc.summary or {"failure": str(exc), "ticks": 0}
            options.tell(f"error: {exc} ({recorded(summary, out)})")
            return Outcome(summary, FAILED)
        except RunInterrupted as stop:
            return Outcome(stop.summary, TERMINATED if stop.signum == signal.SIGTERM
                           else INTERRUPTED)


def recorded(summary: dict, out: Path) -> str:
    """What a failed run left: "20 of 201 ticks recorded in DIR"."""
    if not summary.get("ticks"):
        return f"nothing recorded in {out}"
    return f"{summary['ticks']} of {summary['ticks_expected']} ticks recorded in {out}"


ENGINE = InProcess()
