"""What a user reads on the console: the final lines of a run, laid out for the terminal's
width, with edge collisions and non-neighbour pairs inside r apart; a realtime run's timing
and its warning; the monitor's alert and progress lines; --help at 80 columns."""

from __future__ import annotations

import re
import types

import numpy as np
import pytest

from swarm.apps import cli, console
from swarm.roles.monitor.live import progress_line
from swarm.safety import SafetyMonitor
from swarm.roles.monitor.process import describe
from swarm.wire.messages import Frame

SUMMARY = {
    "ticks": 20001, "ticks_expected": 20001, "verdict": "safe", "collided": False,
    "complete": True, "diverged": None, "collided_edges": [],
    "min_d": {"2": 0.081, "3": 0.126, "4": 0.104}, "min_pair_distance": 0.047,
    "non_neighbour_pairs_inside_r": {"count": 1, "pairs": [[1, 3]], "min_distance": 0.047},
    "final_tracking_error": 2.79e-4, "ticks_per_second": 1164.2,
}


@pytest.mark.parametrize("width", [40, 80, 120, 250])
def test_final_lines_fit_the_terminal_and_never_cut_a_field(width: int) -> None:
    lines = console.summary_lines(SUMMARY, width)
    fields = [f for line in lines for f in line.split("  |  ")]
    assert all(len(line) <= width for line in lines if "  |  " in line), lines
    assert not any(line.endswith("|") or line.startswith("|") for line in lines)
    assert fields[0] == "no collision: every edge kept d_i > 0"
    assert "1 non-neighbour pair inside r (1-3; closest 0.047 m)" in fields
    assert "20001 ticks at 1164 ticks/s" in fields
    if width >= 250:
        assert len(lines) == 1
    if width == 80:
        assert len(lines) == 3


def test_final_lines_count_edge_collisions_apart_from_pairs() -> None:
    s = {**SUMMARY, "verdict": "collided", "collided": True, "collided_edges": ["2", "4"],
         "min_d": {"2": -0.2, "3": 0.1, "4": -0.01},
         "non_neighbour_pairs_inside_r": {"count": 0, "pairs": [], "min_distance": None}}
    text = "\n".join(console.summary_lines(s, 80))
    assert text.startswith("COLLISION: 2 of 3 edges reached d_i <= 0")
    assert "non-neighbour" not in text and "min pair distance 0.047 m" in text


def test_a_gap_too_small_for_three_decimals_is_not_printed_as_zero() -> None:
    """2.36e-05 m read 'min d4 0.000' under 'no collision', and a gap of -1e-06 '-0.000'."""
    s = {**SUMMARY, "min_d": {"2": 0.005, "3": 0.009, "4": 2.36e-05}}
    assert "min d4 2.36e-05, d2 0.005, d3 0.009" in "\n".join(console.summary_lines(s, 120))
    s = {**SUMMARY, "verdict": "collided", "collided": True, "collided_edges": ["4"],
         "min_d": {"2": 0.005, "3": 0.0, "4": -1e-06}}
    assert "min d4 -1e-06, d3 0.000, d2 0.005" in "\n".join(console.summary_lines(s, 120))


def test_an_edge_inside_r_between_two_ticks_is_a_warning_beside_the_verdict() -> None:
    s = {**SUMMARY, "inside_r_between_ticks": {"2": 0.05}}
    lines = console.summary_lines(s, 80)
    assert lines[0].startswith("no collision: every edge kept d_i > 0")
    assert "WARNING: edge 2 inside r between ticks (t = 0.050 s): run.dt too coarse" in \
        "\n".join(lines) and all(len(line) <= 80 for line in lines), lines
    s["inside_r_between_ticks"] = {"3": 0.2, "2": 0.1}
    assert "WARNING: 2 edges inside r between ticks (t = 0.100 s)" in "\n".join(
        console.summary_lines(s, 80))


def test_an_interrupted_run_says_where_and_how_fast() -> None:
    s = {**SUMMARY, "ticks": 8852, "interrupted": True, "ticks_per_second": 1023.0}
    assert "interrupted at tick 8852 of 20001, 1023 ticks/s" in console.summary_lines(s, 80)[-1]


def test_a_failed_run_says_so_and_what_was_recorded_not_a_verdict() -> None:
    """A run that failed (its ticks' edges kept d_i > 0 only because it stopped) gets no "no
    collision" verdict and no "speed unknown": it says it failed and how far it got."""
    s = {**SUMMARY, "ticks": 11, "ticks_per_second": None,
         "failure": "agent 2's law (x.py:law) raised ZeroDivisionError at tick 20: boom"}
    lines = console.summary_lines(s, 80)
    assert lines == ["FAILED: the run did not finish, 11 of 20001 ticks recorded (no verdict)"]


def test_a_realtime_run_prints_its_timing_and_warns_past_one_percent(capsys) -> None:
    late = {**SUMMARY, "late_ticks_fraction": 0.13, "lateness_s": {"p99": 0.257}}
    console.print_summary("runs/x", late)
    out, err = capsys.readouterr()
    assert "realtime: 13.0 % of ticks late, lateness p99 257 ms" in out
    assert err.strip() == ("warning: 13.0 % of ticks late (over 1 %): real delays added to the "
                           "emulated ones")
    assert len(err.strip()) <= 80
    console.print_summary("runs/x", {**late, "late_ticks_fraction": 0.006})
    out, err = capsys.readouterr()
    assert "realtime: 0.6 % of ticks late" in out and err == ""


def _monitor_with_alerts() -> SafetyMonitor:
    """Agents 1 <- 2 <- 3 on a line: agent 3 folds back past agent 2 onto the leader (a pair
    that is no edge inside r), then agent 2 onto the leader (an edge collision)."""
    mon = SafetyMonitor(np.array([-1, 0, 1]), 0.3)
    for tick, p in enumerate([[[0, 0, 0], [-1, 0, 0], [-2, 0, 0]],
                              [[0, 0, 0], [-1, 0, 0], [-0.1, 0.0, 0]],
                              [[0, 0, 0], [-0.2, 0, 0], [-0.1, 0.5, 0]]]):
        mon.check(Frame(tick, tick * 0.001, np.ravel(p).astype(float), np.zeros(9),
                        np.zeros(9)))
    return mon


def test_alert_lines_name_the_kind() -> None:
    mon = _monitor_with_alerts()
    lines = [describe(a) for a in mon.alerts]
    assert lines == ["[monitor] ALERT t=0.001 s pair 1-3, not neighbours, inside r by "
                     "0.2000 m",
                     "[monitor] ALERT t=0.002 s edge 2-1 collision: d = -0.1000 m"]
    verdict = mon.live()
    assert (verdict["edge_alerts"], verdict["pair_alerts"]) == (1, 1)


def test_the_progress_line_counts_ticks_and_alerts() -> None:
    line = progress_line(types.SimpleNamespace(ticks=12), _monitor_with_alerts())
    assert line == "[monitor] tick 3/12, min d_i -0.100 m, alerts: 1 edge, 1 pair"
    mon = _monitor_with_alerts()  # the longest: a run of a million ticks, many alerts
    mon.ticks_checked, mon.alerts = 999_999, mon.alerts * 500
    line = progress_line(types.SimpleNamespace(ticks=1_000_001), mon)
    assert len(line) <= 80, line


@pytest.mark.parametrize("name", [name for name, c in cli.command().commands.items()
                                  if not c.hidden])
def test_help_reads_well_at_80_columns(name: str, monkeypatch, capsys) -> None:
    monkeypatch.setenv("COLUMNS", "80")
    with pytest.raises(SystemExit) as done:
        cli.command().main([name, "--help"], prog_name="swarm")
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert all(len(line) <= 80 for line in text.splitlines()), text
    assert not re.search(r"<(bool|list\[|str>|int>|float>)", text), text
    assert "╭" not in text  # click's plain layout, not rich's narrow panels
    if name == "users":
        assert "for\n  [transport.auth]" in text or "for [transport.auth]" in text
    if name in ("world", "agent", "monitor"):
        assert "tls/ if the config has [transport.tls], else tcp/" in " ".join(text.split())
    if name == "up":
        assert "--set KEY=VALUE" in text and "--plots / --no-plots" in text


def test_a_diverged_run_says_which_ticks_were_judged() -> None:
    """'judged up to tick 300 only' was printed of a run that judged 255 ticks (a law behind a
    sense latency) and of one that judged tick 300's state too."""
    div = {"agent": 3, "tick": 300, "t": 0.3, "quantity": "command"}
    s = {**SUMMARY, "verdict": "diverged", "collided": None, "diverged": div, "ticks": 300,
         "last_tick_judged": 300}
    fields = [f for line in console.summary_lines(s, 120) for f in line.split("  |  ")]
    assert fields[:2] == ["DIVERGED: no collision up to tick 300, the last judged",
                          "command of agent 3 not finite at tick 300 (t = 0.300 s): the run "
                          "ended there"]
    none = {**s, "ticks": 0, "last_tick_judged": -1, "min_d": {}}
    assert console.summary_lines(none, 120)[0].startswith("DIVERGED: no tick judged")
