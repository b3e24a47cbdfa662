"""swarm.wire.bodies: the schema of the JSON bodies of reports and control messages. What every
process really sends passes; each way a body can be wrong raises WireError of its kind (never
another exception), so that the readers can drop and count it."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.wire import bodies
from swarm.wire.bodies import report_body, start_body
from swarm.wire.messages import Control, Report, WireError

START = {"t0": 1.7e9, "config_digest": "0123abcd00000042"}
WORLD_DONE = {
    "mode": "lockstep", "wall_time": 1.5, "ticks_per_second": 6667.0,
    "links": {"command": {"1": {"sent": 10, "dropped": 0, "delivered": 10,
                                "age_s": {"p50": 0.0, "p90": 0.0, "p99": 0.0, "max": 0.0}}}},
    "agent_losses": [{"event": "agent_lost", "agent": 3, "tick": 5, "t": 0.005,
                      "policy": "hold"}],
    "agent_events": [{"event": "agent_down", "agent": 3, "tick": 4, "t": 0.004,
                      "meanwhile": "wait"},
                     {"event": "agent_rejoined", "agent": 3, "tick": 9, "t": 0.009, "seq": 9},
                     {"event": "agent_lost", "agent": 3, "tick": 5, "t": 0.005,
                      "policy": "hold", "why": "not back"}],
    "wire_errors": {"malformed": 3}, "rss_mb": 40.5, "peak_rss_mb": 41.0,
    "pss_mb": 12.5,
}
REALTIME_WORLD_DONE = {
    "mode": "realtime", "wall_time": 1.0, "ticks_per_second": None,
    "lateness_s": {"p50": 1e-4, "p90": 2e-4, "p99": 3e-4, "max": 0.01}, "late_ticks": 2,
    "late_ticks_fraction": 0.002,
    "lateness_by_tenth": [{"from_s": 0.0, "p50": 1e-4, "p99": 2e-4, "max": 3e-4,
                           "late_fraction": 0.0}],
}
AGENT_DONE = {"links": {"sense": {"sent": 5, "dropped": 1, "delivered": 4},
                        "peer": {"sent": 5, "dropped": 0, "delivered": 5}},
              "controller": {"qp_solves": 3, "qp_infeasible": 0, "qp_active": 1},
              "sent": {"command": {"count": 5, "last_seqs": [0, 1, 2, 3, 4]},
                       "peer": {"count": 0, "last_seqs": []}},
              "wire_errors": {}}
MONITOR_DONE = {"monitor": {"agent_presence": [{"agent": 2, "event": "gone", "after_tick": 3}],
                            "ticks_checked": 1001, "frames_missing": 0, "edge_alerts": 0,
                            "alerts": 0, "first_edge_alert": None, "first_alerts": [], "stopped": "end of run"},
                "wire_errors": {"out_of_order": 1}}
RECORDER_DONE = {"frames_written": 1001, "wire_errors": {}}
ERROR = {"role": "agent", "id": 3, "type": "ValueError", "message": "boom",
         "traceback": "Traceback ..."}


def _rep(what: str, info: object, role: str = "world", ident: int = 0) -> Report:
    return Report(role, ident, what, info if isinstance(info, str) else json.dumps(info))


def _kind(fn, *args) -> str:
    with pytest.raises(WireError) as got:
        fn(*args)
    return got.value.kind


# ---- what the processes send passes ----------------------------------------------------------


def test_the_start_the_supervisor_sends() -> None:
    assert start_body(Control("start", json.dumps(START))) == START
    assert start_body(Control("start", '{"t0": 17, "config_digest": "x"}'))["t0"] == 17


@pytest.mark.parametrize("role, ident, body", [
    ("world", 0, WORLD_DONE), ("world", 0, REALTIME_WORLD_DONE), ("agent", 2, AGENT_DONE),
    ("monitor", 0, MONITOR_DONE), ("recorder", 0, RECORDER_DONE),
    ("world", 0, {"some_new_statistic": [1, 2]})])  # unknown fields are kept
def test_every_done_a_process_sends(role: str, ident: int, body: dict) -> None:
    got = report_body(_rep("done", body, role, ident))
    assert json.dumps(got) == json.dumps(body)


def test_the_other_reports_the_processes_send() -> None:
    assert report_body(Report("monitor", 0, "wired", "")) == {}
    assert report_body(_rep("error", ERROR, "agent", 3)) == ERROR
    assert report_body(_rep("error", {**ERROR, "role": "world", "id": 0})) is not None
    for rec in WORLD_DONE["agent_events"]:
        assert report_body(_rep("event", rec)) == rec
    rejoined = {"first_seq": 12, "world_tick": 12, "measurements_resent": 3}
    assert report_body(_rep("rejoined", rejoined, "agent", 2)) == rejoined
    wiring = {"waits_for": "never saw alive/agent/3"}
    assert report_body(_rep("wiring", wiring, "monitor", 0)) == wiring


def test_what_the_node_and_the_world_send_really_passes() -> None:
    """The bodies as the real code writes them: Node.report of a world's statistics and
    the world's own event records."""
    import numpy as np

    from swarm.bus.memory import MemoryBus, MemoryNetwork
    from swarm.runtime.node import Node
    from swarm.wire.codec import decode

    net = MemoryNetwork(objects=False)
    bus, sup = MemoryBus(net), MemoryBus(net)
    inbox = sup.inbox(["swarm/r/report/*/*"])
    node = Node(bus, "r", "world", 0, {"run": {}})
    node.report("wired")
    node.report("done", {**WORLD_DONE, "x": float(np.float64(0.5))})
    node.report("event", WORLD_DONE["agent_events"][0])
    while (item := inbox.get_nowait()) is not None:
        report_body(decode(item[1], Report))


# ---- what is wrong raises WireError of its kind -----------------------------------------------


@pytest.mark.parametrize("info", [
    "", "{not json", "[1, 2]", "null", '"t0"', "{}", '{"t0": 1.0}',
    '{"config_digest": "x"}', '{"t0": "1", "config_digest": "x"}',
    '{"t0": NaN, "config_digest": "x"}', '{"t0": Infinity, "config_digest": "x"}',
    '{"t0": 1e999, "config_digest": "x"}',
    '{"t0": true, "config_digest": "x"}', '{"t0": 1.0, "config_digest": 5}',
    '{"t0": 1.0, "config_digest": "x", "more": 1}', "[" * 100000, "1" * 5000],
    ids=lambda info: info[:40])
def test_a_bad_start_is_malformed(info: str) -> None:
    assert _kind(start_body, Control("start", info)) == "malformed"


@pytest.mark.parametrize("what, info", [
    ("done", "{not json"), ("done", ""), ("done", "[1]"), ("done", "3"), ("done", "null"),
    ("done", {"wire_errors": [1]}), ("done", {"wire_errors": {"x": "1"}}),
    ("done", {"wire_errors": {"x": 1.5}}), ("done", {"monitor": []}),
    ("done", {"monitor": {"ticks_checked": "1001"}}), ("done", {"monitor": {"edge_alerts": "0"}}),
    ("done", {"agent_events": [{"tick": 1}]}), ("done", {"agent_events": [3]}),
    ("done", {"agent_losses": {"event": "agent_lost"}}), ("done", {"links": {"command": 3}}),
    ("done", {"links": []}), ("done", {"controller": {"qp_solves": "many"}}),
    ("done", {"rss_mb": "40"}), ("done", {"rss_mb": True}), ("done", {"late_ticks": 1.5}),
    ("done", {"lateness_by_tenth": [[]]}), ("done", {"ticks_per_second": "fast"}),
    ("done", {"frames_written": None}), ("done", {"sent": {"sense": {"count": 1,
                                                                    "last_seqs": [0]}}}),
    ("done", {"sent": {"command": {"count": -1, "last_seqs": []}}}),
    ("done", {"sent": {"command": {"count": 1, "last_seqs": [0.5]}}}),
    ("done", {"sent": {"command": {"count": 1}}}), ("done", {"sent": [1]}),
    ("done", {"sent": {}}), ("done", {"sent": {"peer": {"count": 0, "last_seqs": []}}}),
    ("done", {"sent": {"command": {"count": 1.0, "last_seqs": [0]}}}),
    ("done", {"sent": {"command": {"count": 2, "last_seqs": [0, 1], "extra": 1}}}),
    ("done", {"sent": {"command": {"count": 2, "last_seqs": [1, 0]}}}),
    ("done", {"sent": {"command": {"count": 2, "last_seqs": [-1, 0]}}}),
    ("done", {"sent": {"command": {"count": 1, "last_seqs": [0, 1]}}}),
    ("done", {"sent": {"command": {"count": 600, "last_seqs": list(range(513))}}}),
    ("done", {"deep": [[[[[[[[[[[[1]]]]]]]]]]]]}),
    ("done", "[" * 100000 + "]" * 100000), ("done", "{" * 3000),
    ("error", [1, 2]), ("error", "{not json"), ("error", {"role": "world"}),
    ("error", {**ERROR, "role": "world", "id": 0, "extra": 1}),
    ("error", {"role": "world", "id": "0", "type": "E", "message": "m", "traceback": ""}),
    ("error", {"role": "world", "id": 0, "type": None, "message": "m", "traceback": ""}),
    ("event", {"agent": 3, "tick": 4, "t": 0.0}), ("event", "{not json"),
    ("event", {"event": "agent_exploded", "agent": 3, "tick": 4, "t": 0.0}),
    ("event", {"event": "agent_down", "agent": 3, "tick": 4, "t": 0.0}),
    ("event", {"event": "agent_down", "agent": "3", "tick": 4, "t": 0.0, "meanwhile": "x"}),
    ("event", {"event": "agent_down", "agent": 3, "tick": 4, "t": 0.0, "meanwhile": "x",
               "source": "me"}),
    ("event", '{"event": "agent_down", "agent": 3, "tick": 4, "t": NaN, "meanwhile": "x"}'),
    ("event", {"event": "agent_lost", "agent": 3, "tick": 4, "t": 0.0, "policy": 1}),
    ("event", [1]),
    ("wired", "{}"), ("wired", "x"),
    ("bogus", "{}"), ("", ""),
], ids=lambda x: str(x)[:40])
def test_a_bad_world_report_is_malformed(what: str, info: object) -> None:
    assert _kind(report_body, _rep(what, info)) == "malformed"


@pytest.mark.parametrize("info", [
    "{not json", "[]", {"first_seq": 1, "world_tick": 2},
    {"first_seq": 1, "world_tick": 2, "measurements_resent": 3, "role": "x"},
    {"first_seq": 1.0, "world_tick": 2, "measurements_resent": 3}])
def test_a_bad_rejoined_is_malformed(info: object) -> None:
    assert _kind(report_body, _rep("rejoined", info, "agent", 2)) == "malformed"


@pytest.mark.parametrize("info", ["{not json", "[]", {}, {"waits_for": 3},
                                  {"waits_for": "x", "more": 1}], ids=lambda x: str(x)[:40])
def test_a_bad_wiring_report_is_malformed(info: object) -> None:
    assert _kind(report_body, _rep("wiring", info, "agent", 2)) == "malformed"


def test_a_kind_its_role_never_sends_or_another_process_s_error_is_a_wrong_sender() -> None:
    rejoined = {"first_seq": 1, "world_tick": 2, "measurements_resent": 3}
    assert _kind(report_body, _rep("rejoined", rejoined, "world", 0)) == "wrong_sender"
    assert _kind(report_body, _rep("event", WORLD_DONE["agent_events"][0], "agent",
                                   3)) == "wrong_sender"
    assert _kind(report_body, _rep("error", ERROR, "agent", 2)) == "wrong_sender"
    assert _kind(report_body, _rep("error", ERROR, "world", 0)) == "wrong_sender"


def test_a_body_longer_than_max_body_is_oversized(monkeypatch) -> None:
    monkeypatch.setattr(bodies, "MAX_BODY", 100)
    assert _kind(report_body, _rep("done", {"x": "y" * 100})) == "oversized"
    assert report_body(_rep("done", {"x": "y" * 10})) == {"x": "y" * 10}


@settings(max_examples=100, deadline=None)
@given(what=st.sampled_from(["wired", "done", "error", "event", "rejoined", "start", "x"]),
       role=st.sampled_from(["world", "agent", "monitor", "recorder", ""]),
       info=st.one_of(st.text(max_size=200),
                      st.recursive(st.none() | st.booleans() | st.integers() | st.floats()
                                   | st.text(max_size=10),
                                   lambda c: st.lists(c, max_size=4)
                                   | st.dictionaries(st.sampled_from(
                                       ["event", "agent", "tick", "t", "t0", "config_digest",
                                        "role", "id", "type", "message", "traceback",
                                        "monitor", "wire_errors", "links", "agent_events",
                                        "meanwhile", "seq", "first_seq"]) | st.text(max_size=5),
                                       c, max_size=6), max_leaves=20).map(json.dumps)))
def test_any_body_gives_a_dict_or_a_wire_error(what: str, role: str, info: str) -> None:
    """Whatever the text, the checks return a dict or raise WireError, nothing else."""
    try:
        if what == "start":
            got = start_body(Control("start", info))
        else:
            got = report_body(Report(role, 0, what, info))
    except WireError as err:
        assert err.kind in ("malformed", "wrong_sender", "oversized")
    else:
        assert type(got) is dict
