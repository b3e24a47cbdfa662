"""The monitor's vectorized checks (both pair backends) against a plain loop over every edge and
every pair, and its live view at N = 64 (a summary, not 63 rows)."""

from __future__ import annotations

import io
import math
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.wire.messages import Frame, Frames
from swarm.roles.monitor.live import LiveView
from swarm.safety import SafetyMonitor

R = 0.3


def brute_force(parent: list[int], frames: list[np.ndarray]) -> tuple[list, float, list]:
    """Alerts (kind, ids, tick) on an edge entering d_i <= 0 or two agents that are not
    neighbours entering dist <= r, the smallest pair distance (over every pair), and each
    edge's smallest d_i, by loops."""
    n = len(parent)
    alerts, edge_in, pair_in = [], {}, {}
    min_pair, min_d = math.inf, [math.inf] * (n - 1)
    for tick, p in enumerate(frames):
        for i in range(1, n):
            d = math.dist(p[i], p[parent[i]]) - R
            min_d[i - 1] = min(min_d[i - 1], d)
            if d <= 0 and not edge_in.get(i):
                alerts.append(("edge", [i + 1, parent[i] + 1], tick))
            edge_in[i] = d <= 0
        for i in range(n):
            for j in range(i + 1, n):
                dist = math.dist(p[i], p[j])
                min_pair = min(min_pair, dist)
                if parent[j] == i or parent[i] == j:
                    continue  # a neighbour: its edge alert says it
                if dist <= R and not pair_in.get((i, j)):
                    alerts.append(("pair", [i + 1, j + 1], tick))
                pair_in[(i, j)] = dist <= R
    return alerts, min_pair, min_d


@pytest.mark.parametrize("backend", ["all", "near"])
@settings(deadline=None, max_examples=60, database=None)
@given(st.integers(2, 12), st.integers(0, 2**32 - 1))
def test_checks_equal_a_loop_over_every_edge_and_pair(backend: str, n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    parent = [-1] + [int(rng.integers(0, i)) for i in range(1, n)]
    # a small box, so that edges and pairs cross r and come back out now and then
    frames = [rng.uniform(-0.6, 0.6, (n, 3)) for _ in range(8)]
    mon = SafetyMonitor(np.array(parent), R, backend=backend)
    got = []
    for tick, p in enumerate(frames):
        got += [(a.kind, a.ids, a.tick) for a in mon.check(
            Frame(tick, tick * 0.001, p.ravel(), np.zeros(3 * n), np.zeros(3 * n)))]
    alerts, min_pair, min_d = brute_force(parent, frames)
    assert sorted(got) == sorted(alerts)
    verdict = mon.live()  # counted apart: collisions of edges, non-neighbours inside r
    assert verdict["edge_alerts"] == sum(a[0] == "edge" for a in alerts)
    assert verdict["pair_alerts"] == sum(a[0] == "pair" for a in alerts)
    assert mon.ticks_checked == len(frames)
    assert mon.min_pair == pytest.approx(min_pair, abs=1e-12)
    assert mon.min_d == pytest.approx(min_d, abs=1e-12)



@pytest.mark.parametrize("backend", ["all", "near"])
@settings(deadline=None, max_examples=80, database=None)
@given(st.integers(2, 12), st.integers(0, 2**32 - 1), st.lists(st.integers(1, 9), min_size=1,
                                                             max_size=5))
def test_a_batch_is_checked_as_its_frames_one_by_one(backend: str, n: int, seed: int,
                                                     sizes: list[int]) -> None:
    """check_frames() on batches of frames (as the world sends them) against check() on each
    frame: the same alerts in the same order, the same minima and last gaps, bit for bit."""
    rng = np.random.default_rng(seed)
    parent = np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])
    one, batched = SafetyMonitor(parent, R, backend=backend), SafetyMonitor(parent, R,
                                                                            backend=backend)
    tick = 0
    for size in sizes:
        frames = [Frame(tick + j, (tick + j) * 0.001, rng.uniform(-0.6, 0.6, 3 * n),
                        np.zeros(3 * n), np.zeros(3 * n)) for j in range(size)]
        want = [a for f in frames for a in one.check(f)]
        got = batched.check_frames(Frames.join(frames))
        assert [a.as_dict() for a in got] == [a.as_dict() for a in want]
        tick += size
    assert [a.as_dict() for a in batched.alerts] == [a.as_dict() for a in one.alerts]
    for name in ("ticks_checked", "last_tick", "min_pair", "min_pair_at"):
        assert getattr(batched, name) == getattr(one, name), name
    for name in ("min_d", "last_d", "_edge_in"):
        assert getattr(batched, name).tobytes() == getattr(one, name).tobytes(), name
    for got, want in zip(batched.pairs.close(), one.pairs.close()):
        assert got.tobytes() == want.tobytes()


def _render(n: int, closest: tuple[int, ...] = (5,), ticks: int = 1) -> str:
    """The live table after ``ticks`` ticks with the agents of ``closest`` moved toward their
    neighbours, each tick nearer (their edges the closest)."""
    from rich.console import Console

    parent = np.array([-1] + list(range(n - 1)))
    mon = SafetyMonitor(parent, R)
    for tick in range(ticks):
        p = np.stack([-np.arange(n) * 1.0, np.zeros(n), np.zeros(n)], 1)
        for k, i in enumerate(closest):
            p[i] += [0.5 + 0.1 * k * (ticks - tick) / ticks, 0.0, 0.0]
        mon.check(Frame(tick, tick * 0.001, p.ravel(), np.zeros(3 * n), np.zeros(3 * n)))
    view = LiveView(types.SimpleNamespace(ticks=100, parent=parent), mon)
    out = io.StringIO()
    Console(file=out, width=100, color_system=None).print(view._table())
    return out.getvalue()


def _rows(text: str) -> list[str]:
    return [line.split()[1] for line in text.splitlines() if "->" in line]


def test_live_view_summarizes_a_large_swarm() -> None:
    text = _render(64)
    rows = _rows(text)
    assert len(rows) == 8  # the closest edges only
    assert "6->5" in rows  # the closest is shown
    assert rows == sorted(rows, key=lambda e: int(e.split("->")[0]))  # in edge order
    assert "... 55 more" in text and "median" in text


def test_live_view_rows_keep_their_order_and_count_ticks() -> None:
    """Rows stay in edge order whichever edge is nearest now; the title counts the ticks
    checked against the run's (a run of 100 ticks, ticks 0..99, ends at '100 of 100')."""
    first, later = _render(8, closest=(5, 2), ticks=1), _render(8, closest=(2, 5), ticks=3)
    assert _rows(first) == _rows(later) == [f"{i}->{i - 1}" for i in range(2, 9)]
    assert "1 of 100 ticks" in first and "3 of 100 ticks" in later
    assert "d_i now [m]" in first and "min d_i [m]" in first  # not eaten as markup


def test_live_view_lists_every_edge_of_a_small_swarm() -> None:
    text = _render(8)
    assert len([line for line in text.splitlines() if "->" in line]) == 7
    assert "more" not in text
