"""The readers of the control plane drop, count and survive what is wrong: the supervisor's
reports and presence (children.drain), every child's control key (Node._on_control), the
monitor's agent reports, the world's agent tokens, a restarted agent's Resume. Each over an
in-memory bus or a fake inbox, without processes."""

from __future__ import annotations

import json
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents.process import checked_resume
from swarm import config
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.engines.processes import supervisor
from swarm.engines.processes.children import Child, Events, drain
from swarm.roles.monitor.monitor import MonitorRole
from swarm.runtime.node import ConfigMismatch, Node, Stop, WireErrors, config_digest
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Command, Control, Report, Resume, WireError
from world.world import WorldRole

ROOT = Path(__file__).resolve().parents[2]
RUN = "r"
ERROR = {"role": "agent", "id": 3, "type": "ValueError", "message": "boom",
         "traceback": "Traceback ..."}


def _cfg(*sets: str) -> dict:
    return config.load(ROOT / "configs" / "paper.toml", ["run.duration=0.05", *sets])


class _Inbox:
    def __init__(self, items: list) -> None:
        self.items = list(items)

    def get(self, timeout: float | None = None):
        return self.items.pop(0) if self.items else None

    get_nowait = get


def _children() -> list[Child]:
    return ([Child("world", 0, None)] + [Child("agent", i, None) for i in range(1, 5)]
            + [Child("monitor", 0, None), Child("recorder", 0, None)])


def _report_key(role: str, ident: int | str) -> str:
    return keys.report(RUN, role, ident)


def _report(role: str, ident: int, what: str, info: object) -> bytes:
    text = info if isinstance(info, str) else json.dumps(info)
    return encode(Report(role, ident, what, text))


def _drain(items: list, tmp_path: Path) -> tuple[list[Child], WireErrors, list[dict]]:
    children = _children()
    errors = WireErrors("supervisor", late_probes=False)
    events = Events(tmp_path / "events.jsonl")
    drain(children, _Inbox(items), events, 0.0, errors)
    path = tmp_path / "events.jsonl"
    written = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    return children, errors, written


# ---- the supervisor --------------------------------------------------------------------------

#: (key, payload, the kind the supervisor counts it as): the brief's cases and their kin
BAD_REPORTS = [
    (_report_key("world", 0), msgpack.packb([1, "report", "world", 0, "done", "{not json"]),
     "malformed"),
    (_report_key("world", 0), _report("world", 0, "done", "[1, 2]"), "malformed"),
    (_report_key("world", 0), _report("world", 0, "done", "null"), "malformed"),
    (_report_key("world", 0), _report("world", 0, "done", {"monitor": [1]}), "malformed"),
    (_report_key("world", 0), _report("world", 0, "done", {"agent_events": [{"tick": 1}]}),
     "malformed"),
    (_report_key("world", 0), _report("world", 0, "done", "[" * 50000), "malformed"),
    (_report_key("world", 0), _report("world", 0, "error", [1, 2]), "malformed"),
    (_report_key("world", 0), _report("world", 0, "error", "{not json"), "malformed"),
    (_report_key("world", 0), _report("world", 0, "event", {"agent": 3, "tick": 1, "t": 0.0}),
     "malformed"),
    (_report_key("world", 0), _report("world", 0, "event",
                                      {"event": "agent_down", "agent": 3, "tick": 1, "t": 0.0,
                                       "meanwhile": "wait", "self": 1}), "malformed"),
    (_report_key("agent", 2), _report("agent", 2, "rejoined", "{not json"), "malformed"),
    (_report_key("agent", 2), _report("agent", 2, "rejoined", {"role": "x"}), "malformed"),
    (_report_key("monitor", 0), _report("monitor", 0, "wired", "surprise"), "malformed"),
    (_report_key("monitor", 0), _report("monitor", 0, "what", "{}"), "malformed"),
    (_report_key("agent", 3), _report("agent", 3, "error", ERROR | {"id": 2}), "wrong_sender"),
    (_report_key("agent", 3), _report("agent", 3, "event",
                                      {"event": "agent_down", "agent": 3, "tick": 1, "t": 0.0,
                                       "meanwhile": "wait"}), "wrong_sender"),
    (_report_key("agent", 9), _report("agent", 9, "done", {}), "wrong_sender"),
    (_report_key("ghost", 0), _report("ghost", 0, "done", {}), "wrong_sender"),
    (_report_key("world", 0), _report("agent", 2, "done", {}), "wrong_sender"),  # not its key
    (_report_key("agent", 2), _report("agent", 3, "error", ERROR), "wrong_sender"),
    (keys.alive(RUN, "agent", 99), "put", "wrong_sender"),
    (keys.alive(RUN, "agent", "x"), "delete", "wrong_sender"),
    (_report_key("world", 0), b"\x00\xffgarbage", "malformed"),
    (_report_key("world", 0), encode(Control("probe", "x")), "unexpected_type"),
    (_report_key("world", 0), encode(Command(1, 0, 0, 0.0, np.zeros(3), 0.0)),
     "unexpected_type"),
]


@pytest.mark.parametrize("key, payload, kind", BAD_REPORTS,
                         ids=[f"{i}-{kind}" for i, (_, _, kind) in enumerate(BAD_REPORTS)])
def test_the_supervisor_drops_and_counts_a_bad_report(tmp_path: Path, key: str, payload,
                                                      kind: str, capsys) -> None:
    children, errors, written = _drain([(key, payload)], tmp_path)
    assert errors.counts == {kind: 1}
    assert all(c.done is None and c.error is None and not c.wired and not c.lost
               for c in children)
    assert written == []
    assert "[supervisor] dropped a message" in capsys.readouterr().err


def test_a_flood_of_bad_reports_is_counted_and_logged_once_per_kind(tmp_path: Path,
                                                                    capsys) -> None:
    items = [(k, p) for k, p, _ in BAD_REPORTS] * 3
    _, errors, _ = _drain(items, tmp_path)
    expected: dict[str, int] = {}
    for _, _, kind in BAD_REPORTS:
        expected[kind] = expected.get(kind, 0) + 3
    assert errors.counts == expected
    assert capsys.readouterr().err.count("[supervisor] dropped a message") == len(expected)


def test_the_supervisor_still_takes_the_good_reports_around_the_bad(tmp_path: Path) -> None:
    bad = [(k, p) for k, p, _ in BAD_REPORTS]
    rec = {"event": "agent_down", "agent": 3, "tick": 4, "t": 0.004, "meanwhile": "wait"}
    good = [
        (_report_key("world", 0), _report("world", 0, "wired", "")),
        (_report_key("world", 0), _report("world", 0, "event", rec)),
        (_report_key("agent", 2), _report("agent", 2, "rejoined",
                                          {"first_seq": 3, "world_tick": 3,
                                           "measurements_resent": 1})),
        (_report_key("agent", 3), _report("agent", 3, "error", ERROR)),
        (_report_key("world", 0), _report("world", 0, "done", {"wall_time": 1.0})),
        (keys.alive(RUN, "supervisor", 0), "put"),  # its own token: not counted
        (keys.alive(RUN, "monitor", 0), "delete"),
    ]
    items = bad + [x for g in good for x in (g, *bad[:2])] + bad
    children, errors, written = _drain(items, tmp_path)
    by = {c.name: c for c in children}
    assert by["world"].wired and by["world"].done == {"wall_time": 1.0}
    assert by["agent 3"].error == ERROR
    assert by["monitor"].lost  # started by hand (proc None), its token vanished
    assert [e["event"] for e in written] == ["wired", "agent_down", "rejoined", "error"]
    assert written[1]["source"] == "world" and written[2]["first_seq"] == 3
    assert sum(errors.counts.values()) == 2 * len(bad) + 2 * len(good)


def test_the_supervisor_s_counts_are_in_summary_wire_errors(tmp_path: Path) -> None:
    scenario = Scenario.from_config(_cfg())
    children = _children()
    children[0].done = {"wire_errors": {"malformed": 2}}
    errors = WireErrors("supervisor", late_probes=False)
    errors(WireError("wrong_sender", "x"))
    errors(WireError("malformed", "x"))
    errors(WireError("malformed", "x"))
    summary = supervisor._finish(scenario, tmp_path, tmp_path / "frames.msgpack", children,
                                 {}, errors)
    assert summary["wire_errors"] == {"world": {"malformed": 2},
                                      "supervisor": {"wrong_sender": 1, "malformed": 2}}
    assert json.loads((tmp_path / "summary.json").read_text())["wire_errors"] == \
        summary["wire_errors"]


# ---- a child's node: the control key ---------------------------------------------------------


def _node(role: str = "agent", ident: int = 2) -> tuple[Node, dict]:
    cfg = _cfg()
    return Node(MemoryBus(MemoryNetwork(objects=False)), RUN, role, ident, cfg), cfg


def _ctl(node: Node, payload: bytes) -> None:
    node._on_control((keys.control(RUN), payload))


def _ids(cases: list) -> list[str]:
    return [f"{i}-{case[-1]}" for i, case in enumerate(cases)]


BAD_CONTROLS = [
    (encode(Control("start", "{not json")), "malformed"),
    (encode(Control("start", "[1]")), "malformed"),
    (encode(Control("start", "")), "malformed"),
    (encode(Control("start", '{"t0": "soon", "config_digest": "x"}')), "malformed"),
    (encode(Control("start", '{"t0": NaN, "config_digest": "x"}')), "malformed"),
    (encode(Control("start", '{"config_digest": "x"}')), "malformed"),
    (encode(Control("start", "[" * 100000)), "malformed"),
    (encode(Control("bogus", "")), "malformed"),
    (msgpack.packb([1, "ctl", "stop", 5]), "malformed"),
    (b"garbage", "malformed"),
    (encode(Report("world", 0, "done", "{}")), "unexpected_type"),
]


@pytest.mark.parametrize("payload, kind", BAD_CONTROLS, ids=_ids(BAD_CONTROLS))
def test_a_node_drops_and_counts_a_bad_control(payload: bytes, kind: str) -> None:
    node, _ = _node()
    _ctl(node, payload)
    assert node.wire_errors.counts == {kind: 1} and node.start_info == {}


def test_a_node_takes_the_start_once_and_stops_on_stop() -> None:
    node, cfg = _node()
    _ctl(node, encode(Control("probe", "supervisor/0")))
    start = {"t0": 1.7e9, "config_digest": config_digest(cfg)}
    _ctl(node, encode(Control("start", json.dumps(start))))
    assert node.start_info == start and node.wire_errors.counts == {}
    _ctl(node, encode(Control("start", json.dumps({**start, "t0": 5.0}))))
    assert node.start_info == start and node.wire_errors.counts == {"out_of_order": 1}
    with pytest.raises(Stop, match="end of run"):
        _ctl(node, encode(Control("stop", "end of run")))


def test_the_supervisor_s_token_going_stops_a_child_only_if_its_supervisor_is_gone(
        monkeypatch) -> None:
    """A supervised child's supervisor is its parent process: while that lives, its token
    going is a link Zenoh closed (it comes back with the link). A process started by hand
    has only the token to go by."""
    import os

    from swarm.runtime import node as node_mod

    node, _ = _node()
    gone = (keys.alive(RUN, "supervisor", 0), "delete")
    monkeypatch.setattr(node_mod, "_SUPERVISOR", os.getppid())
    node._on_control(gone)  # its parent runs: no stop
    node._on_control((keys.alive(RUN, "supervisor", 0), "put"))
    monkeypatch.setattr(node_mod, "_SUPERVISOR", os.getppid() + 100_000)  # not its parent
    with pytest.raises(Stop, match="the supervisor is gone"):
        node._on_control(gone)
    monkeypatch.setattr(node_mod, "_SUPERVISOR", None)  # started by hand
    with pytest.raises(Stop, match="the supervisor is gone"):
        node._on_control(gone)


def test_a_start_of_another_config_is_still_a_mismatch() -> None:
    node, _ = _node()
    with pytest.raises(ConfigMismatch):
        _ctl(node, encode(Control("start", '{"t0": 1.0, "config_digest": "0000"}')))


def test_a_restarted_agent_s_start_information_is_checked_too() -> None:
    node, cfg = _node()
    with pytest.raises(WireError):
        node.accept_start({"t0": "x", "config_digest": config_digest(cfg)})
    with pytest.raises(WireError):
        node.accept_start([])
    node.accept_start({"t0": 1.0, "config_digest": config_digest(cfg)})
    assert node.start_info["t0"] == 1.0


# ---- the monitor: the agents' reports --------------------------------------------------------


def _monitor() -> tuple[MonitorRole, list[WireError]]:
    errors: list[WireError] = []
    role = MonitorRole(Scenario.from_config(_cfg()), MemoryBus(MemoryNetwork()), RUN,
                       lambda a: None, lambda r: None, errors.append, clock=lambda: 0.0)
    return role, errors


BAD_AGENT_REPORTS = [
    (_report("agent", 2, "done", "{not json"), "malformed"),
    (_report("agent", 2, "done", "[]"), "malformed"),
    (_report("agent", 2, "error", [1]), "malformed"),
    (_report("agent", 2, "rejoined", "{x"), "malformed"),
    (_report("agent", 2, "event", {"event": "agent_down"}), "wrong_sender"),
    (_report("agent", 9, "done", {}), "wrong_sender"),
    (_report("world", 0, "done", {}), "wrong_sender"),
    (b"\x01\x02", "malformed"),
]


@pytest.mark.parametrize("payload, kind", BAD_AGENT_REPORTS, ids=_ids(BAD_AGENT_REPORTS))
def test_the_monitor_drops_and_counts_a_bad_agent_report(payload: bytes, kind: str) -> None:
    role, errors = _monitor()
    role.handle(keys.report(RUN, "agent", 2), payload)
    assert [e.kind for e in errors] == [kind] and role.done_agents == set()


def test_the_monitor_takes_an_agent_s_done() -> None:
    role, errors = _monitor()
    role.handle(keys.report(RUN, "agent", 2), _report("agent", 2, "wired", ""))
    role.handle(keys.report(RUN, "agent", 2), _report("agent", 2, "done", {"wire_errors": {}}))
    assert role.done_agents == {2} and errors == []


# ---- the world: tokens under alive/agent/ ----------------------------------------------------


def test_the_world_drops_tokens_of_agents_that_do_not_exist() -> None:
    errors: list[WireError] = []
    bus = MemoryBus(MemoryNetwork(objects=False))
    role = WorldRole(Scenario.from_config(_cfg()), bus, RUN, on_wire_error=errors.append,
                     clock=lambda: 0.0)
    for ident in ("x", "99", "0", "-1", "1.5", ""):
        for what in ("put", "delete"):
            role.presence(keys.alive(RUN, "agent", ident), what)
    assert {e.kind for e in errors} == {"wrong_sender"} and len(errors) == 12
    assert role.members.suspects == {} and role.members.losses == []
    role.presence(keys.alive(RUN, "agent", 3), "delete")  # a real agent's is still heard
    assert 3 in role.members.suspects


# ---- a restarted agent: the world's Resume ---------------------------------------------------

TICKS, PERIOD = 51, 1


def _resume(**kw) -> bytes:
    fields = dict(agent=3, first=12, tick=12, from_seq=10, count=3, t=np.zeros(3),
                  a=np.zeros(9), b=np.zeros(9), refused="")
    fields.update(kw)
    return encode(Resume(**fields))


def test_a_resume_the_world_sends_passes() -> None:
    assert checked_resume(_resume(), 3, TICKS, PERIOD, False).first == 12
    assert checked_resume(_resume(first=-1, count=0, from_seq=0, t=np.zeros(0), a=np.zeros(0),
                                  b=np.zeros(0), refused="declared lost"),
                          3, TICKS, PERIOD, False).refused
    assert checked_resume(_resume(first=-1, count=0, from_seq=0, t=np.zeros(0), a=np.zeros(0),
                                  b=np.zeros(0)), 3, TICKS, PERIOD, True).first == -1


def test_a_resume_from_the_world_role_itself_passes() -> None:
    cfg = _cfg("run.restart=on-failure", "links.sense.latency=0.002")
    net = MemoryNetwork(objects=False)
    bus, agent_bus = MemoryBus(net), MemoryBus(net)
    scenario = Scenario.from_config(cfg)
    from world.world import WorldRole

    role = WorldRole(scenario, bus, RUN, clock=lambda: 0.0)
    inbox = agent_bus.inbox([keys.resume(RUN, 3)])
    for agent in range(1, 5):
        for seq in range(10 if agent == 3 else 20):
            role.handle(keys.cmd(RUN, agent), encode(Command(agent, seq, seq, seq * 1e-3,
                                                             np.ones(3), 0.0)))
    role.progress()
    role.handle(keys.cmd(RUN, 3), encode(Control("rejoin", "agent/3")))
    got = checked_resume(inbox.get_nowait()[1], 3, scenario.ticks, scenario.period, False)
    assert got.first == 10 and got.count > 0


@pytest.mark.parametrize("kw, kind", [
    (dict(agent=2), "wrong_sender"),
    (dict(tick=-1), "malformed"), (dict(tick=10**6), "malformed"),
    (dict(first=-1), "malformed"), (dict(first=10**6), "malformed"),
    (dict(count=4), "malformed"),  # the sizes do not add up
    (dict(count=-1), "malformed"), (dict(from_seq=-5), "malformed"),
    (dict(from_seq=11), "malformed"),  # measurements the world had not sent by tick 12
])
def test_a_bad_resume_is_a_wire_error(kw: dict, kind: str) -> None:
    with pytest.raises(WireError) as got:
        checked_resume(_resume(**kw), 3, TICKS, PERIOD, False)
    assert got.value.kind == kind


def test_a_realtime_resume_with_a_past_to_replay_is_malformed() -> None:
    with pytest.raises(WireError, match="realtime"):
        checked_resume(_resume(), 3, TICKS, PERIOD, True)
    assert decode(_resume(), Resume).count == 3


def test_the_world_ignores_foreign_agent_tokens() -> None:
    """A token under alive/agent/ that is no agent id of the run (a foreign process's) going
    away is no loss, and crashes nothing."""
    from swarm.scenario import Scenario
    from world.world import WorldRole

    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml"))
    role = WorldRole(s, MemoryBus(MemoryNetwork()), "r", on_frame=lambda f: None,
                     clock=lambda: 0.0)
    for ident in ("x", "", "99", "0", "-1", "2/extra"):
        role.presence(f"swarm/r/alive/agent/{ident}", "delete")
    assert not role.members.suspects and not role.members.losses


def test_the_monitor_refuses_a_report_on_another_agents_key() -> None:
    from swarm.roles.monitor.monitor import MonitorRole
    from swarm.scenario import Scenario
    from swarm.wire.codec import encode
    from swarm.wire.messages import Report

    s = Scenario.from_config(config.load(ROOT / "configs" / "paper.toml"))
    errors: list = []
    role = MonitorRole(s, MemoryBus(MemoryNetwork()), "r", lambda a: None, lambda p: None,
                       errors.append)
    role.handle("swarm/r/report/agent/3", encode(Report("agent", 2, "done", "{}")))
    assert [e.kind for e in errors] == ["wrong_sender"] and not role.done_agents
    role.handle("swarm/r/report/agent/2", encode(Report("agent", 2, "done", "{}")))
    assert role.done_agents == {2}


def test_a_process_whose_end_report_never_came_is_named_in_the_summary(tmp_path: Path) -> None:
    """Realtime does not wait for the agents' end-of-run reports: one lost on a lossy link as
    its process closed leaves its statistics absent, and the summary says whose."""
    scenario = Scenario.from_config(_cfg())
    children = _children()
    for c in children:
        if c.name != "agent 3":
            c.done = {}
    summary = supervisor._finish(scenario, tmp_path, tmp_path / "frames.msgpack", children,
                                 {}, WireErrors("supervisor", late_probes=False))
    assert summary["reports_missing"] == ["agent 3"]
    for c in children:
        c.done = c.done or {}
    assert supervisor._finish(scenario, tmp_path, tmp_path / "frames.msgpack", children, {},
                              WireErrors("supervisor", late_probes=False)
                              )["reports_missing"] == []


def test_a_probe_of_another_config_refuses_the_process_before_it_is_wired() -> None:
    """The supervisor's probe carries its config digest: a process of another config refused
    itself only at the start, which ended the run that waited for it."""
    node, cfg = _node()
    node._check_digest(encode(Control("probe", f"supervisor/0 {config_digest(cfg)}")))
    node._check_digest(encode(Control("probe", "supervisor/0")))  # (none given: none checked)
    node._check_digest(encode(Control("probe", "world/0 0000")))  # (not the supervisor's)
    with pytest.raises(ConfigMismatch, match="differs from the supervisor's"):
        node._check_digest(encode(Control("probe", "supervisor/0 0000")))
