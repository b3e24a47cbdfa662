"""summary.json's tracking figures (swarm.metrics.summarize): settling is the formation's, edge
by edge, as the set points are judged; the tracking error is each agent's own."""

from __future__ import annotations

import tomllib

import numpy as np

from swarm import config
from swarm.metrics import between_ticks, summarize
from swarm.scenario import Scenario

CHAIN = """
[run]
duration = 0.05
dt = 0.01
[controller]
r = 0.3
[[agents]]
p0 = [0.0, 0.0, 0.0]
gains = { kp = 4.0, kv = 4.0 }
[[agents]]
p0 = [1.03, 0.0, 0.0]
edge = { c = 1.0, g = [1.0, 0.0, 0.0] }
gains = { kp = 10.0, kv = 7.0, ko = 7.0 }
[[agents]]
p0 = [2.06, 0.0, 0.0]
edge = { c = 1.0, g = [1.0, 0.0, 0.0] }
gains = { kp = 10.0, kv = 7.0, ko = 7.0 }
"""


def test_settling_is_every_edge_near_its_place_as_set_points_judge() -> None:
    """Each edge 3 cm long of its place (settle_tol 5 cm): both 'desired', yet settling_time
    was None, taken on agent 3's own error (6 cm: its neighbour's 3 added to its own)."""
    s = Scenario.from_config(config.validate(tomllib.loads(CHAIN)))
    t = np.array([0.0, 0.01, 0.02])
    p = np.broadcast_to(np.array([[0.0, 0.0, 0.0], [1.03, 0.0, 0.0], [2.06, 0.0, 0.0]]),
                        (3, 3, 3)).copy()
    p_star = np.broadcast_to(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
                             (3, 3, 3)).copy()
    m = summarize(s, t, p, np.zeros_like(p), p_star)
    assert m["set_points"] == {"2": "desired", "3": "desired"}
    assert m["settling_time"] == 0.0
    assert np.isclose(m["final_tracking_error_per_agent"]["3"], 0.06)
    p[:2, 2, 1] = 0.2  # edge 3 off its place until t = 0.02
    assert summarize(s, t, p, np.zeros_like(p), p_star)["settling_time"] == 0.02
    p[2, 2, 1] = 0.2  # and at the end too: not settled
    assert summarize(s, t, p, np.zeros_like(p), p_star)["settling_time"] is None


def test_a_follower_through_its_neighbour_in_one_tick_is_seen_between_the_ticks() -> None:
    """At dt = 0.05 s and 20 m/s a follower went from 0.5 m behind its neighbour to 0.5 m
    past it in one tick: both ticks keep d = 0.2 m, the run was 'safe' without a word."""
    parent = np.array([-1, 0])
    t = np.array([0.0, 0.05, 0.1])
    p = np.zeros((3, 2, 3))
    p[:, 1, 0] = [-0.5, 0.5, 1.5]
    assert between_ticks(t, p, parent, 0.3, 0.05) == {"2": 0.0}
    p[:, 1, 1] = 0.31  # passing beside it, 1 cm outside r: nothing
    assert between_ticks(t, p, parent, 0.3, 0.05) == {}
    p[:, 1, 1] = 0.3  # at r exactly: inside, the rule's 0 included
    assert between_ticks(t, p, parent, 0.3, 0.05) == {"2": 0.0}
    p[0, 1] = p[1, 1] = [0.0, 0.2, 0.0]  # already inside at the ticks: the verdict's, not this
    assert between_ticks(t, p, parent, 0.3, 0.05) == {}
    p = np.zeros((3, 2, 3))
    p[:, 1, 0] = [-0.5, 0.5, 1.5]  # through it in the first tick, then a gap in the record
    assert between_ticks(np.array([0.0, 0.05, 5.0]), p, parent, 0.3, 0.05) == {"2": 0.0}
    # rows 100 ticks apart (a realtime record's missing frames): the chord is no path
    q = np.zeros((3, 2, 3))
    q[:, 1] = [[0.35, 0.0, 0.0], [0.35, 0.0, 0.0], [-0.175, 0.303, 0.0]]  # 120 deg around it
    assert between_ticks(np.array([0.0, 0.001, 0.101]), q, parent, 0.3, 0.001) == {}
    assert between_ticks(np.array([0.0, 0.001, 0.002]), q, parent, 0.3, 0.001) == {"2": 0.001}


def test_the_figures_are_the_same_taken_in_chunks_of_ticks(monkeypatch) -> None:
    """A long run of many agents is summarized a chunk of ticks at a time (no array of the
    trajectory's size beside it): the figures equal those of one chunk, NaN included."""
    from swarm import safety

    s = Scenario.from_config(config.validate(tomllib.loads(CHAIN)))
    rng = np.random.default_rng(1)
    t = np.arange(40) * 0.01
    p = rng.normal(size=(40, 3, 3)) * 0.4 + np.array([0.0, 1.0, 2.0])[None, :, None]
    p[21, 1] = p[21, 0] + [-0.6, 0.0, 0.0]  # agent 2 through agent 1 between ticks 21 and 22
    p[22, 1] = p[22, 0] + [0.6, 0.0, 0.0]
    p_star = np.broadcast_to(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]),
                             (40, 3, 3)).copy()
    finite = rng.normal(size=(40, 3, 3))
    whole = summarize(s, t, p, finite, p_star)
    u = finite.copy()
    u[7, 2, 0] = np.nan
    with_nan = summarize(s, t, p, u, p_star)
    for elements in (9, 10, 31):
        monkeypatch.setattr(safety, "CHUNK_ELEMENTS", elements)
        assert summarize(s, t, p, finite, p_star) == whole
        got = summarize(s, t, p, u, p_star)
        assert np.isnan(got["peak_u"]) and np.isnan(with_nan["peak_u"])
        assert {k: v for k, v in got.items() if k != "peak_u"} == \
            {k: v for k, v in with_nan.items() if k != "peak_u"}
    assert whole["inside_r_between_ticks"]["2"] <= t[21]  # (exercised, whatever the noise adds)
