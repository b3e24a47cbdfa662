"""The processes engine's handshakes on a slow start and a slow end (a large swarm, a loaded
machine), without processes: a child's Node.wire and the supervisor's wire and stop on fake
inboxes, fake processes and a fake clock. Messages that come faster than a process reads them
must not keep it from probing, reporting and taking the start; a child waits as long as the
supervisor is still wiring the others; the supervisor gives up only when no process got wired
for WIRE_TIMEOUT s; a slow start sends far fewer probes and reports than a quick one would in
the same time; children that leave or report one by one after the stop are not cut short,
and what a SIGTERM makes them report is kept."""

from __future__ import annotations

import json
import types
from pathlib import Path

import pytest

from swarm import config
from swarm.bus.memory import MemoryBus, MemoryNetwork
from swarm.engines.processes import children as children_mod
from swarm.engines.processes import lifecycle
from swarm.engines.processes.children import Child, Events
from swarm.runtime import node as node_mod
from swarm.runtime.node import Node, WireErrors, config_digest
from swarm.wire import keys
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Control, Report

ROOT = Path(__file__).resolve().parents[2]
RUN = "r"
PROBE = encode(Control("probe", "supervisor/0"))  # (no digest: none is checked)
SENT_PROBE = encode(Control("probe", "supervisor/0 digest"))  # what _run_wire sends
#: more items than a reader takes in the few probe periods of these tests (the fake inboxes
#: count 10 us of reading per item): a reader that takes this many before it looks elsewhere
#: drains until its inbox is empty, which a flood never lets happen
FLOOD = 50_000
READ = 1e-5  # s of fake time per item read


class _Clock:
    """A fake monotonic clock; the fake inboxes advance it by what a blocking get waits."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch) -> _Clock:
    c = _Clock()
    fake = types.SimpleNamespace(monotonic=c.monotonic, time=lambda: 1.7e9 + c.now)
    monkeypatch.setattr(node_mod, "time", fake)
    monkeypatch.setattr(lifecycle, "time", fake)
    monkeypatch.setattr(children_mod, "time", fake)
    return c


def _node(role: str = "world") -> tuple[Node, dict, MemoryBus]:
    """A child's node on an in-memory network, and a second session there (the supervisor's
    side: it hears the node's reports)."""
    cfg = config.load(ROOT / "configs" / "paper.toml", ["run.duration=0.05"])
    net = MemoryNetwork(objects=False)
    return Node(MemoryBus(net), RUN, role, 0, cfg), cfg, MemoryBus(net)


def _start(cfg: dict) -> tuple[str, bytes]:
    info = {"t0": 1.7e9, "config_digest": config_digest(cfg)}
    return keys.control(RUN), encode(Control("start", json.dumps(info)))


class _Flood:
    """A data inbox that is never empty: garbage on a data key, item after item."""

    def __init__(self, clock: _Clock) -> None:
        self.clock = clock
        self.taken = 0

    def get(self, timeout: float | None = None):
        return self.get_nowait()

    def get_nowait(self):
        self.taken += 1
        assert self.taken < FLOOD, "the flood kept the reader from everything else"
        self.clock.now += READ
        return keys.cmd(RUN, 1), b"\x00\xffgarbage"


class _Quiet:
    """A data inbox where nothing arrives: a get waits its whole timeout."""

    def __init__(self, clock: _Clock) -> None:
        self.clock = clock

    def get(self, timeout: float | None = None):
        self.clock.now += timeout or 0.0
        return None

    def get_nowait(self):
        return None


class _Ctl:
    """A control inbox: the supervisor's probe at every turn of the wiring loop until
    ``start_at`` (fake time), then the start."""

    def __init__(self, clock: _Clock, start: tuple[str, bytes], start_at: float,
                 probing: bool = True) -> None:
        self.clock, self.start, self.start_at, self.probing = clock, start, start_at, probing
        self.turn = None

    def get_nowait(self):
        if self.clock.now >= self.start_at:
            return self.start
        if self.probing and self.turn != self.clock.now:  # one probe per turn
            self.turn = self.clock.now
            return keys.control(RUN), PROBE
        return None


def test_a_flood_does_not_keep_a_node_from_probing_and_taking_the_start(clock) -> None:
    node, cfg, sup = _node()
    reports = sup.inbox([keys.report(RUN, "*", "*")])
    node.ctl = _Ctl(clock, _start(cfg), start_at=clock.now + 0.1)
    flood = _Flood(clock)
    early = node.wire(flood, {}, set(), timeout=60.0)
    assert node.start_info["config_digest"] == config_digest(cfg)
    assert 0 < len(early) < FLOOD
    assert reports.get_nowait() is not None  # it reported wired meanwhile


def test_a_wired_node_waits_as_long_as_the_supervisor_is_wiring(clock) -> None:
    """The others take 5 timeouts to start; the supervisor probes meanwhile: no timeout."""
    node, cfg, _ = _node()
    began = clock.now
    node.ctl = _Ctl(clock, _start(cfg), start_at=began + 5.0)
    node.wire(_Quiet(clock), {}, set(), timeout=1.0)
    assert node.start_info and clock.now >= began + 5.0


def test_a_supervised_node_waits_as_long_as_its_supervisor_lives(clock, monkeypatch
                                                                  ) -> None:
    """No probe from the supervisor for 5 timeouts (its routes are slow to form), but it is
    alive: the child waits for it."""
    node, cfg, _ = _node()
    monkeypatch.setattr(node_mod, "_SUPERVISOR", 4242)
    monkeypatch.setattr(node_mod, "parent_gone", lambda: False)
    began = clock.now
    node.ctl = _Ctl(clock, _start(cfg), start_at=began + 5.0, probing=False)
    node.wire(_Quiet(clock), {}, set(), timeout=1.0)
    assert node.start_info and clock.now >= began + 5.0


def test_a_node_without_a_supervisor_still_times_out(clock) -> None:
    node, cfg, _ = _node()
    began = clock.now
    node.ctl = _Ctl(clock, _start(cfg), start_at=began + 5.0, probing=False)
    with pytest.raises(TimeoutError, match="never heard a probe on"):
        node.wire(_Quiet(clock), {}, set(), timeout=1.0)
    assert clock.now < began + 1.5


def test_a_slow_start_sends_few_probes_and_a_quick_one_is_not_delayed(clock) -> None:
    """Probes and 'wired' reports: every PROBE_PERIOD at first, then at a 20th of the time
    waited (at most PROBE_PERIOD_MAX): over a 60 s start about 130, not 3000."""
    node, cfg, sup = _node()
    reports = sup.inbox([keys.report(RUN, "*", "*")])
    probes: list[float] = []
    node.ctl = _Ctl(clock, _start(cfg), start_at=clock.now + 60.0)
    began = clock.now
    node.wire(_Quiet(clock), {"k": lambda _p: probes.append(clock.now - began)}, set(),
              timeout=60.0)
    wired = 0
    while reports.get_nowait() is not None:
        wired += 1
    assert len(probes) < 200 and wired < 200, (len(probes), wired)
    quick = [t for t in probes if t < 0.4]
    assert len(quick) >= 0.4 / node_mod.PROBE_PERIOD - 2, quick  # unchanged at first
    gaps = [b - a for a, b in zip(probes, probes[1:])]
    assert max(gaps) <= node_mod.PROBE_PERIOD_MAX + 0.05
    assert all(gap <= max(node_mod.PROBE_PERIOD, t / 20) + 0.05 for t, gap in zip(probes, gaps))


def test_a_node_not_wired_says_what_it_waits_for(clock) -> None:
    """From WIRING_SAID s of wiring on, every WIRING_SAID s, a 'wiring' report names what is
    missing (here a key no one probes), so that a failed wiring can say why."""
    from swarm.wire.bodies import report_body

    node, cfg, sup = _node()
    reports = sup.inbox([keys.report(RUN, "*", "*")])
    node.ctl = _Ctl(clock, _start(cfg), start_at=clock.now + 12.0)
    node.wire(_Quiet(clock), {}, {keys.cmd(RUN, 3)}, timeout=60.0)
    said = []
    while (item := reports.get_nowait()) is not None:
        rep = decode(item[1], Report)
        assert rep.what == "wiring", rep  # never 'wired': it never heard agent 3's key
        said.append(report_body(rep)["waits_for"])
    assert said == ["never heard a probe on agent/3/cmd"] * 2, said  # at 5 and 10 s


def test_a_large_swarm_probes_no_faster_than_its_readers_read() -> None:
    """1,000 agents at PROBE_PERIOD would be 50,000 probes a second for the world: each
    probes at most every n / PROBE_RATE s; a small run keeps PROBE_PERIOD."""
    assert node_mod.probe_period(0.0, 4) == node_mod.PROBE_PERIOD
    assert node_mod.probe_period(0.0, 1000) == pytest.approx(1000 / node_mod.PROBE_RATE)
    assert node_mod.probe_period(0.0, 1000) > node_mod.PROBE_PERIOD
    assert node_mod.probe_period(1e6, 10**6) == node_mod.PROBE_PERIOD_MAX


# ---- the supervisor --------------------------------------------------------------------------


def _children() -> list[Child]:
    return ([Child("world", 0, None)] + [Child("agent", i, None) for i in range(1, 5)]
            + [Child("monitor", 0, None), Child("recorder", 0, None)])


def _wired(c: Child) -> tuple[str, bytes]:
    return keys.report(RUN, c.role, c.ident), encode(Report(c.role, c.ident, "wired", ""))


class _Reports:
    """The supervisor's report inbox: ``script(now)`` says what has arrived by fake time now
    (a list of items, taken in order, again and again when ``repeat``)."""

    def __init__(self, clock: _Clock, script, repeat: bool = False) -> None:
        self.clock, self.script, self.repeat = clock, script, repeat
        self.taken = 0
        self.sent: list = []

    def get(self, timeout: float | None = None):
        item = self.get_nowait()
        if item is None:
            self.clock.now += timeout or 0.0
        return item

    def get_nowait(self):
        due = self.script(self.clock.now)
        if self.repeat and due:
            self.taken += 1
            assert self.taken < FLOOD, "the reports kept the supervisor from everything else"
            self.clock.now += READ
            return due[self.taken % len(due)]
        if len(self.sent) < len(due):
            self.sent.append(due[len(self.sent)])
            return self.sent[-1]
        return None


def _run_wire(children: list[Child], reports: _Reports, tmp_path: Path) -> list[bytes]:
    sent: list[bytes] = []
    lifecycle.wire(children, reports, sent.append, Events(tmp_path / "events.jsonl"),
                    WireErrors("supervisor", late_probes=False), "digest")
    return sent


def test_the_supervisor_wires_a_start_that_is_only_slow(clock, tmp_path: Path) -> None:
    """One process newly wired every 40 s: 280 s in all, more than WIRE_TIMEOUT, and no
    60 s without progress."""
    children = _children()
    began = clock.now
    reports = _Reports(clock, lambda now: [_wired(c) for i, c in enumerate(children)
                                           if now >= began + 40.0 * (i + 1)])
    _run_wire(children, reports, tmp_path)
    assert all(c.wired for c in children) and clock.now >= began + 280.0


def test_the_supervisor_gives_up_after_wire_timeout_without_progress(clock, tmp_path: Path
                                                                     ) -> None:
    children = _children()
    began = clock.now
    reports = _Reports(clock, lambda now: [_wired(c) for c in children[:5]])
    with pytest.raises(lifecycle.Failure, match=r"none newly in the last 60 s\): monitor, "
                                                  r"recorder"):
        _run_wire(children, reports, tmp_path)
    assert began + lifecycle.WIRE_TIMEOUT <= clock.now < began + lifecycle.WIRE_TIMEOUT + 1


@pytest.mark.slow
def test_the_processes_not_wired_are_named_in_one_line(clock, tmp_path: Path) -> None:
    """Among 1,000 agents, those not wired read as ranges, not 1,000 names."""
    children = [Child("world", 0, None)] + [Child("agent", i, None) for i in range(1, 1001)]
    late = {0, 3, 4, 5, 7, *range(100, 1001)}  # positions in children: world, agents 3-5, ...
    reports = _Reports(clock, lambda now: [_wired(c) for i, c in enumerate(children)
                                           if i not in late])
    with pytest.raises(lifecycle.Failure) as failed:
        _run_wire(children, reports, tmp_path)
    assert str(failed.value).endswith("): world, agents 3-5,7,100-1000"), str(failed.value)
    assert lifecycle.names([Child("agent", 9, None)]) == "agent 9"


def test_a_failed_wiring_names_what_the_first_three_waited_for(clock, tmp_path: Path) -> None:
    children = [Child(c.role, c.ident, _Proc(clock, float("inf"))) for c in _children()]
    waits = {("monitor", 0): "never saw alive/agent/3", ("agent", 2): "never heard a probe "
             "on agent/1/peer", ("agent", 3): "its udp/ links to its data peers never came up",
             ("agent", 4): "never saw alive/agent/9"}

    def script(now: float) -> list:
        return [(keys.report(RUN, c.role, c.ident),
                 encode(Report(c.role, c.ident, "wiring", json.dumps({"waits_for": w}))))
                for c in children for (role, ident), w in waits.items()
                if (c.role, c.ident) == (role, ident)]
    reports = _Reports(clock, script)
    with pytest.raises(lifecycle.Failure) as failed:
        _run_wire(children, reports, tmp_path)
    assert str(failed.value).endswith(
        "): world, monitor, recorder, agents 1-4; agent 2 never heard a probe on agent/1/peer; "
        "agent 3 its udp/ links to its data peers never came up; agent 4 never saw "
        "alive/agent/9"), str(failed.value)


@pytest.mark.parametrize("said, ends", [
    ("", "): agent 3, to be started by hand (--external), never joined; world, monitor waited "
         "for them"),
    # one that joined and reports what it waits for is no "never joined"
    ("its udp/ links to its data peers never came up",
     "): world, monitor, agent 3; agent 3 its udp/ links to its data peers never came up")])
def test_agents_started_by_hand_that_never_came_are_named_first(clock, tmp_path: Path,
                                                                said: str, ends: str) -> None:
    """swarm up --external agent:3: the world and the monitor, spawned here, wait for agent 3
    as it waits for nobody; the failure names it as the one missing."""
    children = [Child(role, i, None if (role, i) == ("agent", 3) else _Proc(clock, float("inf")))
                for role, i in [("world", 0), *(("agent", i) for i in range(1, 5)),
                                ("monitor", 0)]]
    children[3].waits_for = said
    wired = {("agent", 1), ("agent", 2), ("agent", 4)}
    reports = _Reports(clock, lambda now: [_wired(c) for c in children
                                           if (c.role, c.ident) in wired])
    with pytest.raises(lifecycle.Failure) as failed:
        _run_wire(children, reports, tmp_path)
    assert str(failed.value).endswith(ends), str(failed.value)


def test_reports_that_keep_coming_do_not_keep_the_supervisor_from_the_start(clock,
                                                                          tmp_path: Path
                                                                          ) -> None:
    """Every child repeats its 'wired' report faster than the supervisor reads them: once
    each was read, the wiring ends (the rest are read later)."""
    children = _children()
    reports = _Reports(clock, lambda now: [_wired(c) for c in children], repeat=True)
    sent = _run_wire(children, reports, tmp_path)
    assert all(c.wired for c in children) and reports.taken < FLOOD
    assert sent == [SENT_PROBE] * len(sent)
    # the events say when each was first wired, once
    wired = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    wired = [(e["role"], e["id"]) for e in wired if e["event"] == "wired"]
    assert sorted(wired) == sorted((c.role, c.ident) for c in children)


class _Proc:
    """A child process that exits (code 0) at fake time ``exits_at``, or when signalled."""

    def __init__(self, clock: _Clock, exits_at: float) -> None:
        self.clock, self.exits_at, self.pid = clock, exits_at, 4242
        self.returncode: int | None = None
        self.signals: list[int] = []

    def poll(self) -> int | None:
        if self.returncode is None and self.clock.now >= self.exits_at:
            self.returncode = 0
        return self.returncode

    def send_signal(self, sig: int) -> None:
        self.signals.append(sig)
        self.returncode = -sig

    def wait(self, timeout: float | None = None) -> int | None:
        return self.poll()


def test_children_that_leave_one_by_one_after_the_stop_are_not_signalled(clock,
                                                                         tmp_path: Path
                                                                         ) -> None:
    """Ten children, one leaving every 2 s after the stop (20 s in all, more than GRACE):
    none gets a SIGTERM; one that never leaves gets it GRACE s after the last one left."""
    began = clock.now
    children = [Child("agent", i, _Proc(clock, began + 2.0 * (i + 1))) for i in range(10)]
    stuck = Child("monitor", 0, _Proc(clock, float("inf")))
    sent: list[bytes] = []
    lifecycle.stop(children + [stuck], sent.append, _Quiet(clock),
                    Events(tmp_path / "events.jsonl"), WireErrors("supervisor"))
    assert [c.proc.signals for c in children] == [[]] * 10
    assert [c.proc.returncode for c in children] == [0] * 10
    assert stuck.proc.signals[:1] == [lifecycle.signal.SIGTERM]
    assert began + 20.0 + lifecycle.GRACE <= clock.now < began + 20.0 + lifecycle.GRACE + 1


def _done(c: Child) -> tuple[str, bytes]:
    return keys.report(RUN, c.role, c.ident), encode(Report(c.role, c.ident, "done", "{}"))


def test_children_that_report_their_end_one_by_one_are_not_signalled(clock, tmp_path: Path
                                                                     ) -> None:
    """Ten children report their end one every 2 s after the stop, then all leave at 22 s:
    each report is progress, none gets a SIGTERM."""
    began = clock.now
    children = [Child("agent", i, _Proc(clock, began + 22.0)) for i in range(10)]
    reports = _Reports(clock, lambda now: [_done(c) for i, c in enumerate(children)
                                           if now >= began + 2.0 * (i + 1)])
    lifecycle.stop(children, [].append, reports, Events(tmp_path / "events.jsonl"),
                    WireErrors("supervisor"))
    assert [c.proc.signals for c in children] == [[]] * 10
    assert all(c.done == {} for c in children)


def test_a_report_that_comes_after_its_child_left_is_waited_for(clock, tmp_path: Path
                                                                 ) -> None:
    """A child leaves cleanly at 1 s and its end report comes at 2.5 s (a lossy link resent
    it after the process was gone): it is taken. One whose report never comes is waited for
    GRACE s after the last child left, no longer. A run that was interrupted or failed does
    not wait for them: the stop cut its children short, and they exit 0 with no report."""
    for planned in (True, False):
        began = clock.now
        late, silent = (Child("agent", i, _Proc(clock, began + 1.0)) for i in (1, 2))
        reports = _Reports(clock, lambda now: [_done(late)] if now >= began + 2.5 else [])
        lifecycle.stop([late, silent], [].append, reports, Events(tmp_path / "events.jsonl"),
                       WireErrors("supervisor"), await_reports=planned)
        assert [c.proc.signals for c in (late, silent)] == [[], []]
        if planned:
            assert late.done == {} and silent.done is None
            assert began + 2.5 + lifecycle.GRACE <= clock.now < began + 2.5 + lifecycle.GRACE + 1
        else:
            assert late.done is None
            assert clock.now < began + 1.0 + 1


def test_a_report_sent_on_the_way_out_after_a_sigterm_is_kept(clock, tmp_path: Path) -> None:
    """A child that reports its end only once SIGTERM reaches it (a realtime agent the
    grace cut short): its report is read after the signals, not lost."""
    child = Child("agent", 1, _Proc(clock, float("inf")))
    reports = _Reports(clock, lambda now: [_done(child)] if child.proc.signals else [])
    lifecycle.stop([child], [].append, reports, Events(tmp_path / "events.jsonl"),
                    WireErrors("supervisor"))
    assert child.proc.signals == [lifecycle.signal.SIGTERM] and child.done == {}
