"""The in-process engine: the world and every agent in one process, over a MemoryBus.

The roles are the same classes the processes engine runs; a deterministic scheduler hands each
role its messages and lets it advance as far as they allow. It is the reference the Zenoh
emulator must equal, and the fast path for tests and sweeps.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any, Callable

# Loaded with the engine, not at the first random draw of a run: an interrupt that lands inside
# the import of numpy.random's compiled modules is lost (the run went on and exited 0).
import numpy as np
import numpy.random  # noqa: F401

from agents.agent import AgentRole
from swarm import law as user_law
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.engines.base import FAILED, INTERRUPTED, Capabilities, Engine, Outcome, RunOptions
from swarm.errors import Diverged, RunFailure, RunInterrupted, first_divergence
from swarm.roles.recorder.recorder import Recorder, reserve
from swarm.roles.viewer.viewer import close_stream
from swarm.safety import SafetyMonitor
from swarm.scenario import Scenario
from world.world import WorldRole


class Deadlock(RuntimeError):
    """No role can advance and no message is in flight: a bug, never a user mistake."""


def simulate(scenario: Scenario, recorder: Recorder, monitor: SafetyMonitor | None = None,
             run_id: str = "inprocess", serialize: bool = False, viewer: Any = None) -> dict:
    """Run every tick; frames go to the recorder (and monitor, and a ViewerRole's ``frame``,
    with the monitor's alerts). Returns run statistics. With ``serialize``, every message
    crosses the in-memory bus as msgpack bytes, as over Zenoh (slower, same result)."""
    net = MemoryNetwork(objects=not serialize)

    def on_frame(frame):
        recorder.add(frame)
        alerts = monitor.check(frame) if monitor is not None else []
        if viewer is not None:
            viewer.frame(frame)
            for alert in alerts:
                viewer.alert(alert.as_dict())

    world = WorldRole(scenario, MemoryBus(net), run_id, on_frame=on_frame)
    spec = scenario.cfg["controller"]["law"]
    # A user's law runs in a helper process (swarm.law.Hosted): however it fails (an exit, a
    # crash, a call past the limit), this process goes on to write what was recorded.
    law = None
    if spec != user_law.BUILTIN and scenario.n > 1:
        try:
            law = user_law.Hosted(spec)
        except user_law.LawError as err:
            raise RunFailure(f"controller.law {user_law.shown(spec)}: {err}") from None
    found: list[dict] = []  # divergences: the world's, then the agents' (first_divergence)
    try:
        agents = [AgentRole(scenario, i, MemoryBus(net), run_id, law=law)
                  for i in range(scenario.n)]
        roles: list[Any] = [world, *agents]
        start = time.perf_counter()
        while not world.done:
            moved = False
            for role in roles:
                while (item := role.inbox.get_nowait()) is not None:
                    role.handle(*item)
                    moved = True
                try:
                    moved = role.progress() or moved
                except Diverged as exc:  # the world's: it ends there, as in its own process
                    found.append(exc.record)
                    roles.remove(world)
                    moved = True
                    break
            if not moved:
                if found or any(a.diverged for a in agents):
                    break  # every agent has acted on every measurement sent before the end
                raise Deadlock(f"no role can advance at tick {world.k}: world waits for "
                               f"{world.world.waiting_for(world.k)}")
        wall = time.perf_counter() - start
    finally:
        if law is not None:
            law.close()
    diverged = first_divergence(found + [a.diverged for a in agents if a.diverged])
    return {
        "diverged": diverged,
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


def run(cfg: dict, out: Path, view_url: str | None = None,
        on_interrupt: Callable[[], None] | None = None) -> dict:
    """Run a validated config in process, write the run directory, return the summary. With
    ``view_url``, the run is logged as it goes to the Rerun gRPC proxy there.

    An interrupt (KeyboardInterrupt) mid-run writes the ticks recorded so far, marked
    ``"interrupted": true``, and raises RunInterrupted with that summary; ``on_interrupt`` is
    called first (the CLI ignores further signals there, so that they cannot cut the writing)."""
    start = time.perf_counter()
    reserve(out)
    recorder: Recorder | None = None
    monitor: SafetyMonitor | None = None
    viewer = None
    try:
        scenario = Scenario.from_config(cfg)
        recorder = Recorder(scenario)
        monitor = SafetyMonitor(scenario.parent, cfg["controller"]["r"])
        if view_url is not None:
            viewer = _viewer(cfg, scenario, view_url)
        # a law or a state past float64's range overflows: that is the verdict 'diverged'
        # (or, finite, the run's numbers), not a warning per operation
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            stats = simulate(scenario, recorder, monitor, viewer=viewer)
    except RunFailure as exc:  # e.g. a user's law raised: keep what was recorded, then say so
        if recorder is not None and monitor is not None:
            exc.summary = recorder.finish(out, {"engine": "inprocess", "failure": str(exc),
                                                "monitor": monitor.live()})
        raise
    except KeyboardInterrupt:  # a tick cut short is not recorded (Recorder.add marks it last)
        if on_interrupt is not None:
            on_interrupt()
        wall = time.perf_counter() - start
        if recorder is None:  # interrupted before the first tick
            recorder = Recorder(Scenario.from_config(cfg))
        if monitor is None:
            monitor = SafetyMonitor(recorder.s.parent, cfg["controller"]["r"])
        summary = recorder.finish(out, {
            "engine": "inprocess", "interrupted": True, "wall_time": wall,
            "ticks_per_second": recorder.recorded / wall if wall > 0 else None,
            "monitor": monitor.live()})
        raise RunInterrupted(summary) from None
    finally:
        lost = close_stream(viewer.scene.rec) if viewer is not None else None
    if viewer is not None:
        stats["view"] = viewer.stats()
        if lost:
            print(f"warning: the Rerun viewer went away: {lost}", file=sys.stderr, flush=True)
            stats["view"]["sink_error"] = lost
    stats["monitor"] = monitor.live()
    return recorder.finish(out, stats, stats.pop("diverged"))


def _viewer(cfg: dict, scenario: Scenario, view_url: str) -> Any:
    """A ViewerRole logging the run to the Rerun gRPC proxy at ``view_url``."""
    from swarm import config as config_mod
    from swarm.roles.viewer.viewer import Scene, ViewerRole, open_stream

    rec = open_stream(f"{cfg['run']['name']}-inprocess", url=view_url)
    scene = Scene(scenario, rec)
    scene.setup(config_mod.dumps(cfg))
    return ViewerRole(scenario, "inprocess", scene, lambda err: None)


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
            return Outcome(stop.summary, INTERRUPTED)


def recorded(summary: dict, out: Path) -> str:
    """What a failed run left: "20 of 201 ticks recorded in DIR"."""
    if not summary.get("ticks"):
        return f"nothing recorded in {out}"
    return f"{summary['ticks']} of {summary['ticks_expected']} ticks recorded in {out}"


ENGINE = InProcess()
