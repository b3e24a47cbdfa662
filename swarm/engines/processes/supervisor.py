"""The supervisor of ``swarm up --engine processes``: it does no physics and no control.

It opens the hub session, starts one fresh interpreter per role (world, every agent, monitor,
recorder), runs the wiring handshake (see swarm.runtime.node), announces the start, watches
the children and their reports, and ends the run however it ends: the world's last tick,
Ctrl-C, SIGTERM, or a child that fails or dies. Ending is: stop message, grace period,
SIGTERM, SIGKILL, and every child reaped. Children also die with it if it is killed
(PR_SET_PDEATHSIG and its liveliness token). At the end it turns the recorder's journal into
trajectory.npz and summary.json.

Here: run() as its steps, and the summary and exit code; the bookkeeping of the children is
in children.py, the wiring, watching and stopping in lifecycle.py.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from swarm.errors import first_divergence
from swarm import config as config_mod
from swarm import law as user_law
from swarm.wire import keys
from swarm.wire.arrivals import lost_in_transit
from swarm.bus import security
from swarm.bus.endpoints import split_endpoint
from swarm.engines.processes import forks, netns, topology
from swarm.engines.processes.hosts import hosts, ids_text
from swarm.engines.interrupts import Interrupted, Signals
from swarm.engines.processes.children import Child, Events, mark_env, rss_mb, spawn
from swarm.engines.processes.lifecycle import Failure, stop, watch, wire
from swarm.bus.zenoh_bus import ZenohBus, free_port
from swarm.files import claim
from swarm.wire.codec import encode
from swarm.wire.messages import Control
from swarm.runtime.node import WireErrors, config_digest
from swarm.roles.recorder.recorder import JOURNAL, Recorder, read_journal, reserve
from swarm.scenario import Scenario

EXIT_FAILED = 4  # a child failed or died


def child_listen(hub: list[str], configured: list[str]) -> list[str]:
    """Where spawned children listen: the config's transport.listen if set, else an ephemeral
    port on the hub's own address, so that processes started by hand on other machines (which
    reach the hub) can reach them too; loopback when the hub is on loopback."""
    if configured:
        return list(configured)
    out = []
    for ep in hub:
        proto, host, _ = split_endpoint(ep)
        if proto in ("tcp", "udp", "tls", "quic") and host:
            out.append(f"{proto}/{host}:0")
    return out or ["tcp/127.0.0.1:0"]


def parse_external(items: list[str], n: int) -> set[tuple[str, int]]:
    """'agent:3', 'agent:65-128', 'world', 'monitor' -> {(role, id)}; raises ValueError with a
    clear message."""
    from swarm.runtime.process import UsageError, parse_ids

    out = set()
    for item in items:
        role, _, ident = item.partition(":")
        if role == "agent":
            try:
                ids = parse_ids(ident)
            except UsageError:
                ids = ()
            if not ids or not all(1 <= i <= n for i in ids):
                raise ValueError(f"--external {item!r}: expected agent:<id> or "
                                 f"agent:<first>-<last> (an agent host) with ids in 1..{n}")
            out.update(("agent", i) for i in ids)
        elif role in ("world", "monitor", "recorder", "viewer") and not ident:
            out.add((role, 0))
        else:
            raise ValueError(f"--external {item!r}: expected world, monitor, recorder, "
                             f"viewer or agent:<id>")
    return out


@dataclass
class _Run:
    """One run as the steps of run() pass it on: its plan, then what happens to it."""

    cfg: dict
    out: Path
    scenario: Scenario
    run_id: str
    hub: list[str]  # where the hub listens
    dial: list[str]  # whom the hub dials (of the caller's connect: what it does not listen on)
    external: set[tuple[str, int]]  # the processes started by hand
    events: Events
    journal: Path
    roles: list[tuple[str, int, list[str]]]  # (role, id, that process's own arguments)
    common: list[str]  # every process's arguments
    endpoints: topology.Plan
    stats: dict[str, Any]
    marks_dir: str | None = None
    marks: dict[tuple[str, int], user_law.Mark] = field(default_factory=dict)
    started: float = 0.0  # time.monotonic() at the start of the spawning
    children: list[Child] = field(default_factory=list)
    signals: Signals = field(default_factory=Signals)
    # what the supervisor drops of its reports and presence items
    errors: WireErrors = field(default_factory=lambda: WireErrors("supervisor",
                                                                  late_probes=False))
    announced: bool = False  # the interrupt is in events.jsonl
    #: the run's wall-clock start (t0) and where an interrupt cut it (end)
    clock: dict[str, float] = field(default_factory=dict)
    code: int = 0
    net: Any = None  # the run's namespaces (network.namespaces: netns.RunNetwork)

    def enter(self, name: tuple[str, int]) -> list[str]:
        """The command prefix that starts process ``name`` in its namespace."""
        return self.net.enter(name) if self.net is not None else []

    def check(self) -> None:
        """Raise Interrupted once a signal came, Failure once the run's network stopped
        working (its delay hold exited)."""
        self.signals.check()
        why = self.net.check() if self.net is not None else ""
        if why:
            raise Failure(why)


def run(cfg: dict, out: Path, run_id: str | None = None, listen: list[str] | None = None,
        connect: list[str] | None = None, live: bool = True,
        external: set[tuple[str, int]] = frozenset(), view_url: str | None = None,
        say: Callable[[str], None] | None = None) -> tuple[dict, int]:
    """Run a validated config as processes; returns (summary, exit code). Roles in
    ``external`` are not spawned: they are started by hand (possibly on other machines) with
    the same run id and connect to this supervisor's hub. With ``view_url`` a viewer process
    streams the run to the Rerun gRPC proxy there (a viewer started by hand is
    ``external``)."""
    net = netns.RunNetwork(cfg) if cfg["network"]["namespaces"] else None
    if net is not None:  # made first: the hub's address is the run's uplink
        net.up()
    try:
        r = _plan(cfg, out, run_id, listen, connect, live, external, view_url, say, net)
    except BaseException:
        if net is not None:
            net.down()
        raise
    r.started = time.monotonic()
    with r.signals.installed():  # the caller's handlers come back however the run ends
        try:
            _session(r)
        finally:
            _reap_all(r)
            if net is not None:  # after every child: nothing is left in its namespace
                try:
                    _note_packets(r, net)
                finally:
                    net.down()
        return _conclude(r)


def _note_packets(r: _Run, net: netns.RunNetwork) -> None:
    """summary.json's ``network.agents.<id>.packets``: what crossed each agent's kernel link
    and what the kernel dropped on it, read before the namespaces go (absent, and said so in
    events.jsonl, if the counters could not be read); and ``network.hold``, what the delay
    hold did (netns.RunNetwork.stop_hold)."""
    counts = net.packets()  # (the queues' counters first: they go with the hold)
    hold = net.stop_hold()
    if hold is not None:  # what the delay hold took of the machine, and how it kept time
        r.stats.setdefault("network", {})["hold"] = hold
    agents = r.stats.get("network", {}).get("agents", {})
    if counts is None:
        r.events("network_counters_unread")
        return
    for ident, link in agents.items():
        if ident in counts:
            link["packets"] = counts[ident]


def _plan(cfg: dict, out: Path, run_id: str | None, listen: list[str] | None,
          connect: list[str] | None, live: bool, external: set[tuple[str, int]],
          view_url: str | None, say: Callable[[str], None] | None,
          net: netns.RunNetwork | None = None) -> _Run:
    """The run's id, hub, files in ``out``, processes and their endpoints, and the marks of a
    user's law."""
    scenario = Scenario.from_config(cfg)
    run_id = run_id or f"{cfg['run']['name']}-{secrets.token_hex(4)}"
    hub = (listen or [security.loopback(cfg, free_port())])
    if net is not None:  # the supervisor's uplink into the run's bridge
        hub = [security.loopback(cfg, free_port()).replace("127.0.0.1",
                                                            net.host(("supervisor", 0)))]
    links = list(connect or cfg["transport"]["connect"]) or hub
    events = Events(out / "events.jsonl")
    if say is not None:
        events.say = say
    journal = claim(out / JOURNAL)
    if journal.exists():
        journal.unlink()
    reserve(out)
    cfg_path = out / "config.toml"
    common = [str(cfg_path), "--run-id", run_id, "--supervised"]
    roles = _roles(scenario, out, live, external, view_url)
    shape = topology.resolve(cfg, external)
    if shape == "sparse":
        common += ["--topology", "sparse"]
    endpoints = topology.plan(shape, [(role, ident) for role, ident, _ in roles], links,
                              child_listen(hub, cfg["transport"]["listen"]),
                              [int(p) for p in scenario.parent],
                              cfg["controller"]["nominal"] == "communicated",
                              host_of=net.host if net is not None else None,
                              datagrams=config_mod.datagrams(cfg))
    r = _Run(cfg=cfg, out=out, scenario=scenario, run_id=run_id, hub=hub,
             dial=[ep for ep in (connect or []) if ep not in hub], external=external,
             events=events, journal=journal, roles=roles, common=common, endpoints=endpoints,
             stats={"engine": "processes", "run_id": run_id, "mode": cfg["run"]["mode"],
                    "endpoints": {"hub": hub, "connect": links}, "topology": shape},
             net=net)
    if net is not None:
        r.stats["network"] = net.describe()
        events("network", subnet=str(net.subnet), uplink=net.uplink,
               holders=[h.pid for h in net.holders.values()],
               hold=net.hold.pid if net.hold is not None else None)
    # Each follower with a user's law notes in a mark where its law is (swarm.law.Mark): a law
    # that ends its process, or a call past the limit, is then named with its tick.
    if cfg["controller"]["law"] != user_law.BUILTIN:
        r.marks_dir = tempfile.mkdtemp(prefix=f"swarm-law-{os.getpid()}-")
        r.marks = {("agent", i + 1): user_law.Mark(Path(r.marks_dir) / f"agent-{i + 1}",
                                                   create=True)
                   for i in range(1, scenario.n)}
    return r


def _roles(scenario: Scenario, out: Path, live: bool, external: set[tuple[str, int]],
           view_url: str | None) -> list[tuple[str, int, list[str]]]:
    """The run's processes in the order they start: (role, id, that process's arguments)."""
    viewer = bool(view_url) or ("viewer", 0) in external
    consumers = ",".join(["monitor", "recorder"] + ["viewer"] * viewer)
    roles = [("world", 0, ["--frame-consumers", consumers])]
    roles += [("agent", i + 1, ["--id", str(i + 1)]) for i in range(scenario.n)]
    roles += [("monitor", 0, ["--live"] if live else []), ("recorder", 0, ["--out", str(out)])]
    if viewer:
        roles.append(("viewer", 0, ["--view-url", view_url] if view_url else []))
    return roles


def _session(r: _Run) -> None:
    """The hub's session: spawn, wire, start and watch the run, then stop every child,
    however the run ended (its end, an interrupt, a failure)."""
    hub_cfg = {**r.cfg, "transport": {**r.cfg["transport"], "topology": r.stats["topology"]}}
    with ZenohBus(listen=r.hub, connect=r.dial,
                  extra=security.zenoh_settings(hub_cfg, "supervisor", 0),
                  datagrams=config_mod.datagrams(r.cfg)) as bus:
        bus.token(keys.alive(r.run_id, "supervisor", 0))
        reports = bus.inbox([keys.report(r.run_id, "*", "*")])
        bus.watch(keys.alive(r.run_id, "*", "*"), reports)
        ctl = bus.publisher(keys.control(r.run_id))
        try:
            _spawn(r)
            start = _start(r, reports, ctl)
            _watch_and_collect(r, reports, start)
        except Interrupted as why:
            r.clock["end"] = time.time()
            r.events("interrupted", signal=str(why))
            r.announced = True
        except Failure as why:
            r.code = EXIT_FAILED
            r.stats["failure"] = str(why)
            r.events.say(f"error: {why}")
        finally:
            noted = len(r.signals.got)
            # a signal during the stop's grace period hurries it (SIGTERM at once)
            stop(r.children, ctl, reports, r.events, r.errors,
                 lambda: len(r.signals.got) > noted,
                 "interrupted" if r.signals.got else "end of run",
                 await_reports=r.code == 0 and not r.signals.got)


def _spawn(r: _Run) -> None:
    """A child for every process of the plan: spawned, or noted as started by hand. Agents
    share processes K to a host (run.agents_per_process): the host's first agent's process,
    started with --ids, is each of its agents' Child's."""
    law = r.cfg["controller"]["law"]
    spawned = [ident for role, ident, _ in r.roles
               if role == "agent" and (role, ident) not in r.external]
    host_of = {ids[0]: ids for ids in hosts(spawned, r.cfg["run"]["agents_per_process"])
               if len(ids) > 1}
    shared: dict[int, tuple[Any, str]] = {}  # agent id -> its host's process, its --ids
    for role, ident, extra in r.roles:
        r.check()
        if (role, ident) in r.external:
            r.children.append(Child(role, ident, None))
            r.events("external", role=role, id=ident)
        elif role == "agent" and ident in shared:
            proc, text = shared[ident]
            r.children.append(Child(role, ident, proc))
            r.events("spawned", role=role, id=ident, pid=proc.pid, host=text)
        elif role == "agent" and ident in host_of:
            ids = host_of[ident]
            args = [*r.common, *r.endpoints.args((role, ident)), "--ids", ids_text(ids)]
            proc = spawn(role, args, None, r.enter((role, ident)))
            shared.update((i, (proc, ids_text(ids))) for i in ids)
            r.children.append(Child(role, ident, proc))
            r.events("spawned", role=role, id=ident, pid=proc.pid, host=ids_text(ids))
        else:
            args = [*r.common, *r.endpoints.args((role, ident)), *extra]
            mark = r.marks.get((role, ident))
            r.children.append(Child(role, ident, spawn(role, args, mark_env(mark),
                                                       r.enter((role, ident))),
                                    mark=mark, law=law if mark else ""))
            r.events("spawned", role=role, id=ident, pid=r.children[-1].pid)
    if r.external:
        r.events.say(f"waiting for processes started by hand: run id {r.run_id}, hub "
                     f"{', '.join(r.hub)}")


def _start(r: _Run, reports: Any, ctl: Any) -> dict:
    """Wire every child, then announce the start; returns the start's info (t0, digest)."""
    digest = config_digest(r.cfg)
    wire(r.children, reports, ctl, r.events, r.errors, digest, r.check)
    r.stats["startup_s"] = time.monotonic() - r.started
    start = {"t0": time.time() + 0.2, "config_digest": digest}
    ctl(encode(Control("start", json.dumps(start))))
    r.clock["t0"] = start["t0"]
    r.events("started", startup_s=round(r.stats["startup_s"], 4), run_id=r.run_id, hub=r.hub)
    return start


def _watch_and_collect(r: _Run, reports: Any, start: dict) -> None:
    """Watch the run to its end (restarting agents as run.restart says), then collect what
    the children measured of themselves."""

    def respawn(c: Child) -> None:
        args = [*r.common, *r.endpoints.args(("agent", c.ident)), "--id",
                str(c.ident), "--rejoin", json.dumps(start)]
        if c.mark is not None:
            c.mark.leave()
        c.proc = spawn("agent", args, mark_env(c.mark), r.enter(("agent", c.ident)))
        r.events("spawned", role=c.role, id=c.ident, pid=c.pid, restart=c.restarts)

    failed = watch(r.children, reports, r.events, r.cfg["run"], r.errors, respawn,
                   r.check)
    if failed:
        r.code = EXIT_FAILED
        r.stats["failure"] = failed
    _unfinished_laws(r)
    # what each child measured of itself at its end, else /proc now
    r.stats["rss_mb"] = {c.name: (c.done or {}).get("rss_mb") or rss_mb(c.pid)
                         for c in r.children if c.pid or c.done}
    r.stats["peak_rss_mb"] = {c.name: c.done["peak_rss_mb"] for c in r.children
                              if c.done and "peak_rss_mb" in c.done}
    r.stats["pss_mb"] = {c.name: c.done["pss_mb"] for c in r.children
                         if c.done and "pss_mb" in c.done}
    # the agents of a host share its process, and its memory: each process counted once
    by_process = {c.pid: r.stats["rss_mb"].get(c.name) for c in r.children if c.pid}
    r.stats["process_count"] = len(by_process)
    r.stats["rss_mb_total"] = sum(v for v in by_process.values() if v)
    # what the processes take together; absent unless every process said its share
    pss = {c.pid: r.stats["pss_mb"].get(c.name) for c in r.children if c.pid}
    if pss and all(v is not None for v in pss.values()):
        r.stats["pss_mb_total"] = sum(pss.values())


#: A law still in a call this long when a run ends, and ten control periods, had stopped
#: its agent (a call caught in its usual microseconds, or a process preempted, is not).
UNFINISHED_LAW = 0.1  # s


def _unfinished_laws(r: _Run) -> None:
    """A user's law still inside a call when the run ended (realtime: the world went on
    without its commands), said in one line and in summary.json's ``laws_unfinished``."""
    unfinished = []
    period = r.scenario.dt * r.scenario.period
    for c in r.children:
        where = c.mark.read() if c.mark is not None and c.running() else None
        if where is not None and where[1] > max(UNFINISHED_LAW, 10 * period):
            unfinished.append({"agent": c.ident, "tick": where[0],
                               "in_law_s": round(where[1], 3)})
            r.events.say(f"warning: agent {c.ident}'s law had not returned when the run "
                         f"ended (its call at tick {where[0]}, {where[1]:.3g} s long): it "
                         f"sent no command from there on")
    if unfinished:
        r.stats["laws_unfinished"] = unfinished


def _reap_all(r: _Run) -> None:
    """Belt and braces: nothing outlives the run (a child the stop missed is killed), and the
    marks of the users' laws go."""
    for c in r.children:
        if c.running():
            c.proc.kill()
            c.proc.wait()
    forks.stop()
    for mark in r.marks.values():
        mark.close()
    if r.marks_dir:
        shutil.rmtree(r.marks_dir, ignore_errors=True)


def _conclude(r: _Run) -> tuple[dict, int]:
    """summary.json and the exit code: 128 + the first signal's number if one came (however
    late), EXIT_FAILED for a failure or an incomplete record, else 0."""
    signals, events = r.signals, r.events
    if signals.got:
        r.clock.setdefault("end", time.time())
    summary = _finish(r.scenario, r.out, r.journal, r.children, r.stats, r.errors, r.clock)
    if signals.got:  # however late it came, the run was interrupted
        if not r.announced:
            events("interrupted", signal=signal.Signals(signals.got[0]).name)
        r.code = 128 + signals.got[0]
    elif r.code == 0:
        why = incomplete(summary, r.scenario.ticks)
        if why:
            events.say(f"error: the run is incomplete: {why}")
            r.code = EXIT_FAILED
        elif summary["frames_missing"]:  # realtime: the world does not wait, it drops
            events.say(f"warning: the record is incomplete, no verdict from it but a "
                       f"collision: {dropped(summary['frames_missing'])}")
        # (of a process that was lost or failed, the run has said so already)
        silent = [c.name for c in r.children if c.done is None and not c.lost
                  and c.error is None and c.exited in (0, None)]
        if r.code == 0 and silent:
            events.say(f"warning: no end-of-run report from {', '.join(silent)} (its "
                       f"statistics are absent)")
    return summary, r.code


def incomplete(summary: dict, ticks: int) -> str:
    """Why a run could not finish its record ('' if it did): ticks the recorder or the
    monitor never got, up to the run's end (its last tick, or where it diverged), besides the
    frames the world dropped for them in realtime (counted: dropped())."""
    end = summary["diverged"]["tick"] if summary.get("diverged") else ticks
    checked = summary.get("monitor", {}).get("ticks_checked")
    missing = summary.get("frames_missing", {})
    if (summary["ticks"] + missing.get("recorder", 0) >= end and checked is not None
            and checked + missing.get("monitor", 0) >= end):
        return ""
    lost = f", {dropped(missing)}" if missing else ""
    return (f"{summary['ticks']} of {end} ticks recorded, {checked} checked by the "
            f"monitor{lost}")


def dropped(missing: dict[str, int]) -> str:
    """'12 frames dropped for the recorder, 3 for the monitor (they fell behind)'."""
    parts = [f"{n} frames dropped for the {who}" if i == 0 else f"{n} for the {who}"
             for i, (who, n) in enumerate(missing.items())]
    return ", ".join(parts) + (" (it fell behind)" if len(parts) == 1 else
                               " (they fell behind)")


def _lost_in_transit(links: dict[str, dict], children: list[Child], scenario: Scenario,
                     events: list[dict]) -> dict[str, dict]:
    """Each command and neighbour-input arrival joined with what its sender said it sent
    (realtime agents: done["sent"]; swarm.wire.arrivals.lost_in_transit). Not where the
    sender or the receiving agent restarted or rejoined (``Child.restarts``, the world's
    ``events``): one end then counted only its last process's messages."""
    again = {e.get("agent") for e in events if e.get("event") == "agent_rejoined"}
    again |= {c.ident for c in children if c.role == "agent" and c.restarts}
    for c in children:
        sent = (c.done or {}).get("sent") if c.role == "agent" else None
        if not sent or c.ident in again:
            continue
        receivers = {"command": [c.ident],
                     "peer": [j + 1 for j in scenario.children(c.ident - 1)]}
        for cls, mine in sent.items():
            for ident in receivers[cls]:
                link = links[cls].get(str(ident), {})
                if "arrival" in link and ident not in again:
                    link["arrival"] = lost_in_transit(link["arrival"], mine)
    return links


def _finish(scenario: Scenario, out: Path, journal: Path, children: list[Child],
            stats: dict, errors: WireErrors, clock: dict[str, float] | None = None) -> dict:
    """The run's summary.json, written from the journal and the children's reports. With
    ``clock["end"]`` (an interrupt) it says ``interrupted`` and, if the world could not report
    its speed, the speed of the ticks recorded from ``clock["t0"]`` to the interrupt."""
    rec = read_journal(journal, scenario) if journal.exists() else Recorder(scenario)
    reports = {c.name: c.done or {} for c in children}
    world = reports.get("world", {})
    for key in ("wall_time", "ticks_per_second", "lateness_s", "late_ticks",
                "late_ticks_fraction", "lateness_by_tenth"):
        if key in world:
            stats[key] = world[key]
    links: dict[str, dict] = {"command": world.get("links", {}).get("command", {}),
                              "sense": {}, "peer": {}}
    for c in children:
        if c.role == "agent" and c.done:
            for cls in ("sense", "peer"):
                if cls in c.done.get("links", {}):
                    links[cls][str(c.ident)] = c.done["links"][cls]
    stats["links"] = _lost_in_transit(links, children, scenario,
                                      world.get("agent_events", []))
    # a process whose end-of-run report never came (realtime does not wait for the agents':
    # one lost on a lossy link as it closed): what it would have said is absent, said here
    stats["reports_missing"] = [c.name for c in children if c.done is None]
    clock = clock or {}
    stats["interrupted"] = "end" in clock
    if "end" in clock:
        wall = clock["end"] - clock.get("t0", clock["end"])
        if stats.get("ticks_per_second") is None and wall > 0:
            stats.update(wall_time=wall, ticks_per_second=rec.recorded / wall)
    losses = world.get("agent_losses", [])
    stats["agent_losses"] = {"count": len(losses), "events": losses}
    happened = world.get("agent_events", [])  # also in events.jsonl, as they happened
    stats["agent_events"] = {
        "down": sum(e["event"] == "agent_down" for e in happened),
        "rejoined": sum(e["event"] == "agent_rejoined" for e in happened),
        "lost": len(losses),
        "restarts": sum(c.restarts for c in children),
        "events": happened}
    stats["controller"] = {str(c.ident): c.done["controller"] for c in children
                           if c.role == "agent" and c.done and c.done.get("controller")}
    if "monitor" in reports.get("monitor", {}):
        stats["monitor"] = reports["monitor"]["monitor"]
    # frames a consumer missed: realtime drops what a consumer cannot take (lockstep waits)
    missing = {"recorder": reports.get("recorder", {}).get("frames_missing", 0),
               "monitor": stats.get("monitor", {}).get("frames_missing", 0),
               "viewer": reports.get("viewer", {}).get("view", {}).get("frames_missing", 0)}
    stats["frames_missing"] = {k: v for k, v in missing.items() if v}
    diverged = first_divergence([r["diverged"] for r in reports.values()
                                 if r.get("diverged")])
    if "view" in reports.get("viewer", {}):
        stats["view"] = reports["viewer"]["view"]
    stats["wire_errors"] = {name: r.get("wire_errors", {}) for name, r in reports.items()
                            if r.get("wire_errors")}
    if errors.counts:  # what the supervisor itself dropped
        stats["wire_errors"]["supervisor"] = dict(errors.counts)
    stats["processes"] = {c.name: {"pid": c.pid, "exit_code": c.exited, "error": c.error,
                                   "external": c.proc is None, "lost": c.lost,
                                   "restarts": c.restarts}
                          for c in children}
    # the state there, where the world stopped at its tick (lockstep; its record may name
    # another agent whose law diverged at the same tick, first to reach it)
    stopped_at = (world.get("diverged") or {}).get("tick")
    state = world.get("state_at_divergence") if diverged and stopped_at == diverged["tick"] \
        else None
    return rec.finish(out, stats, diverged, state)
