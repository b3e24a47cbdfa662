"""What every engine is: one way to run a validated config, and what it can run.

An engine is found by name (``swarm.engines.get``). It declares what it supports
(``Capabilities``) and refuses anything else with one line (``Refused``, a ConfigError) before
anything runs or is written, the same through the CLI, a sweep and the Python API. ``run``
writes the run directory and returns an ``Outcome``; a failed or interrupted run is an outcome
with its code, not an exception, so that every caller ends it the same way.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Callable

from swarm.config import ConfigError

#: Exit codes of a run (the CLI exits with them): done, failed (a role or a user's law), and
#: interrupted by SIGINT or SIGTERM.
DONE, FAILED, INTERRUPTED, TERMINATED = 0, 4, 130, 143


class Refused(ConfigError):
    """An engine cannot run this config with these options; str() is the one line to show."""

    def __init__(self, message: str):
        super().__init__("", message)


@dataclass(frozen=True)
class RunOptions:
    """How to run, beyond the config. Each field but ``live``, ``on_interrupt`` and ``say`` is
    an option an engine may not take (Capabilities.options); the defaults are what every
    engine takes. ``live`` asks for the live view where the engine has one (processes)."""

    run_id: str | None = None  # key prefix swarm/<run-id>/ (default: fresh)
    listen: tuple[str, ...] = ()  # Zenoh endpoints the hub listens on
    connect: tuple[str, ...] = ()  # Zenoh endpoints to connect to
    external: tuple[str, ...] = ()  # roles started by hand: 'world', 'agent:3', ...
    live: bool = False  # the monitor's live view on the terminal
    view_url: str | None = None  # stream the run to the Rerun gRPC proxy there
    #: called once when an interrupt arrives, before what was recorded is written (the CLI
    #: ignores further signals there, so that they cannot cut the writing)
    on_interrupt: Callable[[], None] | None = field(default=None, compare=False)
    #: where the run's lines to its user go as they happen (errors, warnings); None: stderr
    say: Callable[[str], None] | None = field(default=None, compare=False)

    def tell(self, line: str) -> None:
        if self.say is not None:
            self.say(line)
        else:
            print(line, file=sys.stderr, flush=True)

    def given(self) -> list[str]:
        """The options set to something other than their default (live, on_interrupt and say
        aside: every engine takes them)."""
        default = RunOptions()
        return [f.name for f in fields(self) if f.name not in ("live", "on_interrupt", "say")
                and getattr(self, f.name) != getattr(default, f.name)]


#: How each option is named to a user (the CLI's flag, which the API's field matches).
OPTION_FLAGS = {"run_id": "--run-id", "listen": "--listen", "connect": "--connect",
                "external": "--external", "view_url": "--view"}


@dataclass(frozen=True)
class Capabilities:
    modes: frozenset[str]  # run.mode values it runs
    options: frozenset[str] = frozenset()  # RunOptions fields it takes beyond the defaults
    max_agents: int | None = None  # None: the config's own bound
    why_max: str = ""  # what the bound is, for the refusal
    namespaces: bool = False  # network.namespaces: runs across real kernel network stacks


@dataclass
class Outcome:
    summary: dict  # summary.json, as written
    code: int = DONE  # DONE, FAILED (summary["failure"] says why), INTERRUPTED, TERMINATED

    @property
    def failure(self) -> str | None:
        return self.summary.get("failure") if self.code == FAILED else None


class Engine:
    """The base every engine derives from: the checks its capabilities imply, the run
    directory's first file, then the engine's own ``_run``."""

    name: str = ""
    summary: str = ""  # one line, for --help and docs
    capabilities: Capabilities = Capabilities(frozenset({"lockstep"}))

    def check(self, cfg: dict, options: RunOptions = RunOptions()) -> None:
        """Raise Refused unless this engine runs ``cfg`` with ``options``."""
        caps = self.capabilities
        mode = cfg["run"]["mode"]
        if mode not in caps.modes:
            raise Refused(f"run.mode = {mode!r} needs the processes engine (the {self.name} "
                          f"engine runs {' and '.join(sorted(caps.modes))} only)")
        for name in options.given():
            if name not in caps.options:
                raise Refused(f"{OPTION_FLAGS[name]} needs the processes engine (the "
                              f"{self.name} engine does not take it)")
        if cfg["network"]["namespaces"] and not caps.namespaces:
            raise Refused(f"network.namespaces = true needs the processes engine (the "
                          f"{self.name} engine runs in one process, on no network)")
        n = len(cfg["agents"])
        if caps.max_agents is not None and n > caps.max_agents:
            raise Refused(f"agents: {n} agents is more than the {self.name} engine is tested "
                          f"with (at most {caps.max_agents}){caps.why_max}")
        self._check(cfg, options)

    def _check(self, cfg: dict, options: RunOptions) -> None:
        """Checks of this engine's own (endpoints, topology...); raise Refused."""

    def run(self, cfg: dict, out: Path, options: RunOptions = RunOptions()) -> Outcome:
        """Run a validated config and write its run directory ``out`` (made if missing).

        From its config.toml on, a run directory gets its summary.json, however early an
        interrupt comes: one that lands before the engine notes signals itself (between
        config.toml and the engine's first steps) leaves the summary of a run with nothing
        recorded."""
        self.check(cfg, options)
        try:
            prepare(out, cfg)
            return self._run(cfg, out, options)
        except KeyboardInterrupt:
            from swarm.roles.recorder.recorder import SUMMARY

            if not (out / "config.toml").is_file() or (out / SUMMARY).exists():
                raise  # no run started here, or its summary is written: nothing to add
            if options.on_interrupt is not None:
                options.on_interrupt()
            return Outcome(interrupted_summary(cfg, out, self.name), INTERRUPTED)

    def _run(self, cfg: dict, out: Path, options: RunOptions) -> Outcome:
        raise NotImplementedError

    def share_key(self, cfg: dict) -> str | None:
        """Configs with the same key may run together in one run_many call; None: alone."""
        return None

    def run_many(self, cfgs: list[dict], outs: list[Path],
                 options: RunOptions = RunOptions()) -> list[Outcome]:
        """Several runs with the same options (a sweep's): one after the other, unless the
        engine shares work between them (share_key)."""
        return [self.run(cfg, out, options) for cfg, out in zip(cfgs, outs)]


def interrupted_summary(cfg: dict, out: Path, engine: str, wall: float = 0.0,
                        recorder: Any = None, monitor: Any = None) -> dict:
    """Write the summary.json and trajectory.npz of a run interrupted after ``wall`` s: the
    ticks ``recorder`` (a Recorder) holds, marked ``"interrupted": true``, with what
    ``monitor`` (a SafetyMonitor) saw; without a recorder, a run interrupted before its first
    tick: no ticks, no verdict. Returns the summary."""
    from swarm.roles.recorder.recorder import Recorder
    from swarm.safety import SafetyMonitor
    from swarm.scenario import Scenario

    rate = None
    if recorder is None:
        recorder = Recorder(Scenario.from_config(cfg))
    elif wall > 0:
        rate = recorder.recorded / wall
    if monitor is None:
        monitor = SafetyMonitor(recorder.s.parent, cfg["controller"]["r"])
    return recorder.finish(out, {"engine": engine, "interrupted": True, "wall_time": wall,
                                 "ticks_per_second": rate, "monitor": monitor.live()})


def prepare(out: Path, cfg: dict) -> None:
    """Make the run directory and write its config.toml, or raise Refused saying why not
    (before anything runs: a folder that cannot be written would lose the whole run)."""
    from swarm.roles.recorder.recorder import write_config

    try:
        out.mkdir(parents=True, exist_ok=True)
        write_config(out, cfg)
    except OSError as exc:
        raise Refused(f"{out}: cannot write the run directory there "
                      f"({exc.strerror or exc})") from None
