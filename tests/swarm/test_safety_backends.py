"""The safety check's two pair backends held to each other: NearPairs (a k-d tree per tick)
gives AllPairs's (the reference, every pair) alerts, closest pair and verdict, bit for bit,
over ticks checked one at a time or many at once; and the one place that picks between them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import safety
from swarm.safety import AllPairs, NearPairs, SafetyMonitor

ROOT = Path(__file__).resolve().parents[2]


def readings(mon: SafetyMonitor) -> str:
    """Everything a reader gets of the pair check, as text: repr() writes each float's exact
    value (and NaN equals NaN there, as the reference's minima may hold it)."""
    close = tuple(a.tobytes() for a in mon.pairs.close())
    return repr(([a.as_dict() for a in mon.alerts], mon.min_pair, mon.min_pair_at,
                 safety.verdict(mon, complete=True), close))


def both(parent: np.ndarray, r: float, p: np.ndarray, sizes: list[int] | None = None,
         near_sizes: list[int] | None = None) -> tuple[SafetyMonitor, SafetyMonitor]:
    """The ticks p (T, N, 3) checked by both backends, ``sizes`` ticks per call (default one),
    the spatial one in ``near_sizes`` (default the same); each call's alerts are compared, and
    then every reading."""
    sizes = sizes or [1] * len(p)
    near_sizes = near_sizes or sizes
    t = np.arange(len(p)) * 0.01
    ref, near = SafetyMonitor(parent, r, backend="all"), SafetyMonitor(parent, r, backend="near")
    assert isinstance(ref.pairs, AllPairs) and isinstance(near.pairs, NearPairs)
    got: dict[str, list] = {"all": [], "near": []}
    for mon, chunks in ((ref, sizes), (near, near_sizes)):
        k = 0
        for size in chunks:
            got[mon.backend or ""] += [a.as_dict() for a in mon.check_positions(
                k, t[k:k + size], p[k:k + size])]
            k += size
        assert k == len(p)
    if sizes == near_sizes:
        assert repr(got["near"]) == repr(got["all"])
    assert readings(near) == readings(ref)
    return ref, near


def split(total: int, rng: np.random.Generator) -> list[int]:
    """total ticks as calls of 1 to 5 ticks."""
    sizes = []
    while total > 0:
        sizes.append(min(total, int(rng.integers(1, 6))))
        total -= sizes[-1]
    return sizes


def random_parent(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.array([-1] + [int(rng.integers(0, i)) for i in range(1, n)])


# ---- the same readings -----------------------------------------------------------------------


@settings(deadline=None, max_examples=120, database=None)
@given(st.integers(2, 40), st.integers(0, 2**32 - 1), st.booleans())
def test_on_a_lattice_the_backends_agree(n: int, seed: int, batched: bool) -> None:
    """Positions on a lattice of step r/4 (exact binary fractions): pairs exactly r apart, at
    the same place, and many equal closest pairs at once, crossing in and out of r."""
    rng = np.random.default_rng(seed)
    r, side = 0.5, max(2, round(n ** (1 / 3)) + 1)
    p = rng.integers(0, 4 * side, (int(rng.integers(1, 12)), n, 3)) * (r / 4)
    sizes = split(len(p), rng) if batched else None
    both(random_parent(n, rng), r, p, sizes)


@settings(deadline=None, max_examples=60, database=None)
@given(st.integers(2, 30), st.integers(0, 2**32 - 1))
def test_pairs_within_an_ulp_of_r_agree(n: int, seed: int) -> None:
    """Agents placed r from another along random directions: pair_distances gives r, or a hair
    above or below it, and the tree's own distance may differ from it in the last bits."""
    rng = np.random.default_rng(seed)
    r = float(rng.uniform(0.1, 2.0))
    p = rng.uniform(-2, 2, (6, n, 3))
    for k in range(len(p)):
        for i in range(1, n):
            if rng.random() < 0.6:
                u = rng.normal(size=3)
                p[k, i] = p[k, int(rng.integers(0, i))] + r * u / np.linalg.norm(u)
    both(random_parent(n, rng), r, p, split(len(p), rng))


@pytest.mark.parametrize("n", [2, 3, 17, 300])
@pytest.mark.parametrize("per_call", ["one", "several"])
def test_moving_agents_agree(n: int, per_call: str) -> None:
    """Agents in a box drifting, so that pairs come within r and leave again, N from 2 to a
    few hundred, ticks checked one per call or several."""
    rng = np.random.default_rng(n)
    box = max(0.6, (n / 4) ** (1 / 3) * 0.3)
    start = rng.uniform(-box, box, (n, 3))
    p = start + np.cumsum(rng.normal(0, 0.05, (40, n, 3)), axis=0)
    ref, _ = both(random_parent(n, rng), 0.3, p, split(len(p), rng) if per_call == "several"
                  else None)
    if n > 2:
        kinds = {a.kind for a in ref.alerts}
        assert "pair" in kinds  # something to agree on: pairs crossed in
        left = [a for a in ref.alerts if a.kind == "pair"]
        assert len(left) > len({tuple(a.ids) for a in left}) or n < 17  # and out, and in again


def test_a_call_of_many_ticks_reads_as_ticks_one_by_one() -> None:
    """The reference over whole chunks (check_trajectory's way) against the spatial backend a
    tick at a time: the same readings."""
    rng = np.random.default_rng(7)
    n = 150
    p = rng.uniform(-1.5, 1.5, (30, n, 3)) + np.cumsum(rng.normal(0, 0.05, (30, n, 3)), axis=0)
    both(random_parent(n, rng), 0.3, p, sizes=[30], near_sizes=[1] * 30)


def test_neighbours_inside_r_are_edge_alerts_only() -> None:
    """A chain with neighbours 0.2 apart (r = 0.3): every edge alerts; of the pairs only the
    ones two links apart (0.4, 0.2 at the tick they close up) are pairs, and both backends say
    so."""
    n = 8
    parent = np.arange(-1, n - 1)
    line = np.zeros((3, n, 3))
    line[0, :, 0] = np.arange(n) * 1.0  # apart
    line[1, :, 0] = np.arange(n) * 0.25  # neighbours inside r, the next but one at 0.5
    line[2, :, 0] = np.arange(n) * 0.125  # the next but one at 0.25: inside r too
    ref, near = both(parent, 0.3, line)
    edges = [a for a in ref.alerts if a.kind == "edge"]
    pairs = [a for a in ref.alerts if a.kind == "pair"]
    assert {a.tick for a in edges} == {1} and len(edges) == n - 1
    assert [a.ids for a in pairs] == [[i + 1, i + 3] for i in range(n - 2)]
    assert {a.tick for a in pairs} == {2}
    assert all(abs(a.ids[0] - a.ids[1]) > 1 for a in near.alerts if a.kind == "pair")


def test_a_pair_exactly_r_apart_is_inside_in_both() -> None:
    """Two non-neighbours exactly r apart (the rule is inclusive): a pair alert of value 0."""
    parent = np.array([-1, 0, 0])
    p = np.array([[[0.0, 0, 0], [2.0, 0, 0], [-2.0, 0, 0]],
                  [[0.0, 0, 0], [2.0, 0, 0], [2.0, 0.5, 0]],
                  [[0.0, 0, 0], [2.0, 0, 0], [2.0, 0.5 + 2**-52, 0]]])
    ref, near = both(parent, 0.5, p)
    assert [(a.kind, a.ids, a.tick, a.value) for a in near.alerts] == [("pair", [2, 3], 1, 0.0)]
    assert safety.verdict(near, complete=True)["non_neighbour_pairs_inside_r"] == {
        "count": 1, "pairs": [[2, 3]], "min_distance": 0.5}


def test_of_equal_closest_pairs_the_first_tick_and_pair_in_triu_order() -> None:
    """The closest distance reached by several pairs at once and again at a later tick: the
    earliest tick's first pair in (i, j) order, as np.argmin over (tick, pair) takes it."""
    parent = np.arange(-1, 5)
    far = np.array([[0.0, 0, 0], [3, 0, 0], [6, 0, 0], [9, 0, 0], [12, 0, 0], [15, 0, 0]])
    p = np.stack([far, far.copy(), far.copy()])
    p[1, 3] = p[1, 5] + [0, 1.0, 0]  # (4, 6) one apart
    p[1, 4] = p[1, 0] + [1.0, 0, 0]  # (1, 5) one apart: first in triu order
    p[2, 1] = p[2, 0] + [0, 0, 1.0]  # (1, 2), a tick later: not the first
    for sizes in ([1, 1, 1], [3], [2, 1]):
        ref, near = both(parent, 0.3, p, sizes)
        assert near.min_pair == 1.0 and near.min_pair_at == (1, 0.01, 1, 5)


def test_agents_at_the_same_place() -> None:
    """Agents on top of each other (distance 0, the tree's nearest may be either)."""
    rng = np.random.default_rng(3)
    p = np.repeat(rng.uniform(-1, 1, (5, 1, 3)), 6, axis=1).reshape(5, 6, 3)
    p[:, ::2] += 0.2
    both(random_parent(6, rng), 0.3, p, [2, 3])


@pytest.mark.filterwarnings("ignore:(invalid value|overflow):RuntimeWarning")  # numpy's, on them
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e200])
@pytest.mark.parametrize("per_call", ["one", "several"])
def test_coordinates_the_tree_refuses_read_as_the_reference(bad: float, per_call: str) -> None:
    """A tick with a NaN, an inf or a coordinate too large for the tree: the spatial backend
    hands it, and the ticks after, to the reference, with the readings so far; the readings are
    the reference's (a NaN distance poisons its pair's minimum, as there)."""
    rng = np.random.default_rng(11)
    n = 20
    p = rng.uniform(-0.6, 0.6, (12, n, 3))
    p[6, 3, 1] = bad
    p[7, 3:5] = bad
    ref, near = both(random_parent(n, rng), 0.3, p, split(len(p), rng) if per_call == "several"
                     else None)
    assert near.pairs._reference is not None
    assert safety.verdict(near, complete=True)["non_neighbour_pairs_inside_r"]["count"] > 0


# ---- one place picks the backend ----------------------------------------------------------------


@pytest.mark.parametrize("n", [2, safety.SPATIAL_FROM - 1, safety.SPATIAL_FROM, 400])
def test_the_backend_is_picked_by_n_in_one_place(n: int) -> None:
    parent = np.arange(-1, n - 1)
    want = "near" if n >= safety.SPATIAL_FROM else "all"
    assert safety.pair_backend(n) == want
    mon = SafetyMonitor(parent, 0.3)
    assert mon.backend == want and mon.pairs.name == want
    p = np.zeros((1, n, 3))
    p[0, :, 0] = np.arange(n)
    assert safety.check_trajectory(parent, 0.3, np.zeros(1), p).backend == want
    for name in ("all", "near"):
        assert SafetyMonitor(parent, 0.3, backend=name).pairs.name == name


def test_an_unknown_backend_is_refused() -> None:
    with pytest.raises(ValueError, match="backend: expected one of 'all', 'near' or None, got "
                                         "'kd'"):
        SafetyMonitor(np.array([-1, 0]), 0.3, backend="kd")


def test_a_small_run_imports_no_scipy() -> None:
    """The spatial backend imports scipy when it is built, so a small run never pays for it."""
    code = ("import sys, numpy as np; from swarm.safety import check_trajectory, verdict; "
            "m = check_trajectory(np.array([-1, 0, 1]), 0.3, np.zeros(2), np.zeros((2, 3, 3)));"
            " verdict(m, True); assert 'scipy' not in sys.modules, 'scipy imported'")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
