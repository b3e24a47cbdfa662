"""swarm.wire.links (the seeded link schedule and the receiver) and the memory bus key matching.

Every random test uses a fixed seed, so the statistical bounds (5 sigma) cannot flake: a
failure means the schedule's distribution is wrong, not bad luck."""

from __future__ import annotations

import math
from pathlib import Path
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.bus.memory import MemoryBus, MemoryNetwork, key_matches
from swarm.wire.links import (LINK_CLASS_INDEX, LinkModel, Receiver, delay_ticks, held_seqs,
                              link_rng)

N = 20000
DT = 0.001


def params(**kw) -> dict:
    p = {"latency": 0.0, "jitter": 0.0, "jitter_dist": "uniform", "dropout": 0.0}
    p.update(kw)
    return p


def model(seed: int = 1, link: str = "sense", agent: int = 2, dt: float = DT, **kw) -> LinkModel:
    return LinkModel(params(**kw), dt, link_rng(seed, link, agent))


def fates(m: LinkModel, n: int = N) -> list[int | None]:
    return [m.fate(s) for s in range(n)]


def binomial_ok(k: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    return abs(k - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


# ---- LinkModel --------------------------------------------------------------------------------


def test_perfect_link_delivers_everything_at_once() -> None:
    rng = link_rng(3, "command", 1)
    before = rng.bit_generator.state
    m = LinkModel(params(), DT, rng)
    assert m.perfect
    assert fates(m, 5000) == [0] * 5000
    assert m.lookahead() == 0
    assert rng.bit_generator.state == before  # a perfect link draws nothing


def test_zero_latency_with_jitter_is_not_perfect() -> None:
    m = model(jitter=0.002)
    assert not m.perfect
    assert all(f is not None and 0 <= f <= 2 for f in fates(m, 2000))
    assert {1, 2} <= set(fates(m, 2000))


def test_same_seed_same_fates_in_any_query_order() -> None:
    kw = dict(latency=0.002, jitter=0.004, dropout=0.3,
              burst={"p_good_to_bad": 0.1, "p_bad_to_good": 0.3, "loss_good": 0.0,
                     "loss_bad": 1.0})
    forward = fates(model(seed=7, **kw), 3000)
    m = model(seed=7, **kw)
    backward = [m.fate(s) for s in reversed(range(3000))][::-1]
    assert forward == backward
    assert forward == fates(model(seed=7, **kw), 3000)
    assert None in forward and len(set(forward)) > 3


@pytest.mark.parametrize("other", [dict(seed=8), dict(link="command"), dict(link="peer"),
                                   dict(agent=3), dict(agent=1)],
                         ids=["seed", "command", "peer", "agent3", "agent1"])
def test_streams_differ_per_seed_link_and_agent(other: dict) -> None:
    kw = dict(jitter=0.01, dropout=0.5)
    base = fates(model(**kw), 2000)
    changed = fates(model(**{**dict(seed=1, link="sense", agent=2), **other}, **kw), 2000)
    agree = sum(a == b for a, b in zip(base, changed))
    # independent streams agree about as often as chance (drop/drop 1/4 + equal delays)
    assert agree < 0.5 * len(base)
    assert base != changed


def test_link_rng_streams_are_distinct() -> None:
    draws = {(seed, link, agent): tuple(link_rng(seed, link, agent).random(4))
             for seed in (0, 1) for link in LINK_CLASS_INDEX for agent in (1, 2, 3)}
    assert len(set(draws.values())) == len(draws)
    assert tuple(link_rng(0, "sense", 1).random(4)) == draws[(0, "sense", 1)]


@pytest.mark.parametrize("p", [0.01, 0.2, 0.5, 0.9])
def test_dropout_rate(p: float) -> None:
    f = fates(model(dropout=p))
    dropped = sum(x is None for x in f)
    assert binomial_ok(dropped, N, p), (dropped, N * p)
    assert all(x == 0 for x in f if x is not None)  # no latency: delivered at once


@pytest.mark.parametrize("lat, jit", [(0.003, 0.005), (0.0025, 0.0042), (0.0, 0.0105)])
def test_latency_with_uniform_jitter(lat: float, jit: float) -> None:
    m = model(latency=lat, jitter=jit)
    d = np.array(fates(m), dtype=float)
    lo, hi = math.ceil(lat / DT - 1e-9), math.ceil((lat + jit) / DT - 1e-9)
    assert d.min() >= lo and d.max() <= hi
    assert set(range(lo + 1, hi + 1)) <= set(d.astype(int))  # every value in between occurs
    assert m.lookahead() == lo
    # E[ceil(X)] for X ~ U(a, b): each k gets the length of (k - 1, k] inside [a, b]
    a, b = lat / DT, (lat + jit) / DT
    expected = sum(k * max(0.0, min(b, k) - max(a, k - 1)) for k in range(lo, hi + 1)) / (b - a)
    assert abs(d.mean() - expected) <= 5 * d.std() / math.sqrt(N), (d.mean(), expected)


@pytest.mark.parametrize("lat, mean", [(0.0, 0.003), (0.002, 0.0015), (0.004, 0.01)])
def test_latency_with_exponential_jitter(lat: float, mean: float) -> None:
    m = model(latency=lat, jitter=mean, jitter_dist="exponential")
    d = np.array(fates(m), dtype=float)
    base = round(lat / DT)
    assert d.min() >= base and m.lookahead() == base
    # ceil(J / dt) for J ~ Exp(mean) is geometric: E = 1 / (1 - exp(-dt / mean))
    expected = base + 1.0 / (1.0 - math.exp(-DT / mean))
    assert abs(d.mean() - expected) <= 5 * d.std() / math.sqrt(N), (d.mean(), expected)
    # the tail: P(delay > base + k) = exp(-k dt / mean)
    k = max(1, round(mean / DT))
    tail = int(np.sum(d > base + k))
    assert binomial_ok(tail, N, math.exp(-k * DT / mean)), tail
    assert d.max() > base + 5 * mean / DT  # unbounded jitter: a long tail


def _runs(lost: list[bool], value: bool) -> list[int]:
    runs, n = [], 0
    for x in lost:
        if x == value:
            n += 1
        elif n:
            runs.append(n)
            n = 0
    if n:
        runs.append(n)
    return runs


def _markov_sigma(pi: float, lam: float, n: int) -> float:
    """Standard deviation of the mean of a stationary two-state chain's indicator."""
    return math.sqrt(pi * (1 - pi) * (1 + lam) / (1 - lam) / n)


def test_gilbert_elliott_burst_loss() -> None:
    p_gb, p_bg = 0.05, 0.25
    m = model(burst={"p_good_to_bad": p_gb, "p_bad_to_good": p_bg, "loss_good": 0.0,
                     "loss_bad": 1.0})
    lost = [x is None for x in fates(m)]
    pi_bad = p_gb / (p_gb + p_bg)
    rate = sum(lost) / N
    assert abs(rate - pi_bad) <= 5 * _markov_sigma(pi_bad, 1 - p_gb - p_bg, N), rate
    loss_runs, good_runs = _runs(lost, True), _runs(lost, False)
    # with loss_bad = 1 and loss_good = 0 a loss run is a stay in the bad state: geometric
    mean_loss_run = float(np.mean(loss_runs))
    sd = math.sqrt(1 - p_bg) / p_bg / math.sqrt(len(loss_runs))
    assert abs(mean_loss_run - 1 / p_bg) <= 5 * sd, mean_loss_run
    sd = math.sqrt(1 - p_gb) / p_gb / math.sqrt(len(good_runs))
    assert abs(float(np.mean(good_runs)) - 1 / p_gb) <= 5 * sd
    # bursty: independent losses at the same rate would give runs of 1 / (1 - rate) = 1.2
    assert mean_loss_run > 2.5 / (1 - rate)


def test_gilbert_elliott_with_losses_in_both_states() -> None:
    p_gb, p_bg, l_good, l_bad = 0.02, 0.1, 0.05, 0.7
    m = model(burst={"p_good_to_bad": p_gb, "p_bad_to_good": p_bg, "loss_good": l_good,
                     "loss_bad": l_bad})
    lost = [x is None for x in fates(m)]
    pi_bad = p_gb / (p_gb + p_bg)
    expected = pi_bad * l_bad + (1 - pi_bad) * l_good
    rate = sum(lost) / N
    # the state is hidden; bound by the state-mean variance plus the within-state coin flips
    sigma = math.sqrt((l_bad - l_good) ** 2 * _markov_sigma(pi_bad, 1 - p_gb - p_bg, N) ** 2
                      + expected * (1 - expected) / N)
    assert abs(rate - expected) <= 5 * sigma, (rate, expected)


def test_burst_and_dropout_combine() -> None:
    d, p_gb, p_bg = 0.1, 0.05, 0.2
    m = model(dropout=d, burst={"p_good_to_bad": p_gb, "p_bad_to_good": p_bg, "loss_good": 0.0,
                                "loss_bad": 1.0})
    rate = sum(x is None for x in fates(m)) / N
    pi_bad = p_gb / (p_gb + p_bg)
    expected = 1 - (1 - d) * (1 - pi_bad)
    sigma = math.sqrt(_markov_sigma(pi_bad, 1 - p_gb - p_bg, N) ** 2 + d * (1 - d) / N)
    assert abs(rate - expected) <= 5 * sigma, (rate, expected)


def test_burst_that_never_ends_loses_everything_after_entering() -> None:
    m = model(burst={"p_good_to_bad": 1.0, "p_bad_to_good": 1e-300, "loss_good": 0.0,
                     "loss_bad": 1.0})
    f = fates(m, 500)
    assert f[0] == 0  # the chain starts good
    assert all(x is None for x in f[1:])


def test_delay_ticks_rounds_up_to_whole_ticks() -> None:
    """The one rounding of a delay to ticks: up, with slack for a delay of whole ticks that
    division leaves a hair above (0.003 / 0.001 is 2.9999999999999996, 0.007 / 0.001 is
    7.000000000000001), never below 0; an array rounds as each of its values."""
    assert delay_ticks(0.003, 0.001) == 3 and type(delay_ticks(0.003, 0.001)) is int
    assert delay_ticks(0.007, 0.001) == 7
    assert delay_ticks(0.0031, 0.001) == 4
    assert delay_ticks(0.0, 0.001) == 0 and delay_ticks(-0.002, 0.001) == 0
    x = np.random.default_rng(2).uniform(-0.001, 0.02, 500)
    assert delay_ticks(x, DT).tolist() == [delay_ticks(float(v), DT) for v in x]


def _fates_one_by_one(p: dict, seed: int, n: int) -> list[int | None]:
    """The definition of the fates, message by message, from the link's stream: rows of 4
    uniform draws (u_drop, u_loss, u_step, u_jitter), 1024 rows at a time; the burst chain
    starts good and moves after each message."""
    rng = link_rng(seed, "sense", 2)
    u = np.concatenate([rng.random((1024, 4)) for _ in range(n // 1024 + 1)])[:n]
    jitter = p["jitter"] * (-np.log1p(-u[:, 3]) if p["jitter_dist"] == "exponential"
                            else u[:, 3])
    delays = np.maximum(np.ceil((p["latency"] + jitter) / DT - 1e-9), 0).astype(int).tolist()
    out, bad, b = [], False, p["burst"]
    for (u_drop, u_loss, u_step, _), delay in zip(u.tolist(), delays):
        lost = u_drop < p["dropout"]
        if b is not None:
            lost = lost or u_loss < (b["loss_bad"] if bad else b["loss_good"])
            bad = (u_step >= b["p_bad_to_good"]) if bad else (u_step < b["p_good_to_bad"])
        out.append(None if lost else delay)
    return out


@settings(max_examples=60, deadline=None)
@given(p_gb=st.sampled_from([0.0, 0.02, 0.3, 0.5, 0.97, 1.0]),
       p_bg=st.sampled_from([1e-300, 0.05, 0.5, 0.99, 1.0]),
       l_good=st.sampled_from([0.0, 0.1]), l_bad=st.sampled_from([0.6, 1.0]),
       dropout=st.sampled_from([0.0, 0.2]), dist=st.sampled_from(["uniform", "exponential"]),
       seed=st.integers(0, 50))
def test_vectorized_fates_follow_the_chain_message_by_message(
        p_gb: float, p_bg: float, l_good: float, l_bad: float, dropout: float, dist: str,
        seed: int) -> None:
    """The fates are drawn a block at a time, the burst chain scanned over the block: the
    same fates as the chain stepped message by message, across blocks, asked one by one
    or all at once."""
    burst = {"p_good_to_bad": p_gb, "p_bad_to_good": p_bg, "loss_good": l_good,
             "loss_bad": l_bad}
    p = params(latency=0.002, jitter=0.003, jitter_dist=dist, dropout=dropout, burst=burst)
    want = _fates_one_by_one(p, seed, 3000)
    assert fates(model(seed=seed, **p), 3000) == want
    sched = model(seed=seed, **p).schedule(3000)
    assert sched.tolist() == [-1 if f is None else f for f in want]


def test_schedule_of_a_long_run_with_burst_loss() -> None:
    """schedule() of more messages than fate() keeps (2 KEEP) gives every one of them, with
    burst loss as without (it once stepped fate() and lost the oldest half)."""
    n = 2 * LinkModel.KEEP + 3000
    p = params(latency=0.002, jitter=0.003, burst={"p_good_to_bad": 0.05,
                                                   "p_bad_to_good": 0.3, "loss_good": 0.0,
                                                   "loss_bad": 1.0})
    sched = model(**p).schedule(n)
    one = model(**p)
    assert sched.tolist() == [-1 if f is None else f for f in (one.fate(s) for s in range(n))]


# ---- Receiver ---------------------------------------------------------------------------------


def expected_held(oracle: LinkModel, period: int, j: int) -> int | None:
    """The freshest seq sent by tick j whose scheduled delivery tick has come (None if none)."""
    best = None
    for seq in range(j // period + 1):
        f = oracle.fate(seq)
        if f is not None and seq * period + f <= j:
            best = seq
    return best


@pytest.mark.parametrize("period", [1, 3])
def test_due_at_and_held_seqs_name_the_freshest_delivered(period: int) -> None:
    """held_seqs() (the batch engine's held message at every tick) and Receiver.due_at() (a
    rejoin's first measurement) are the one running maximum: at each tick the freshest seq
    whose scheduled delivery has come, -1 before the first."""
    kw = dict(seed=4, latency=0.002, jitter=0.006, dropout=0.3)
    oracle, ticks = model(**kw), 400
    want = [expected_held(oracle, period, j) for j in range(ticks)]
    want = [-1 if w is None else w for w in want]
    held = held_seqs(model(**kw).schedule((ticks - 1) // period + 1), period, ticks)
    assert held.tolist() == want
    rx = Receiver(model(**kw), period)
    assert [rx.due_at(j) for j in range(ticks)] == want
    assert -1 in want and len(set(want)) > 50


def test_take_is_none_before_the_first_delivery() -> None:
    rx = Receiver(model(latency=0.005), period=1)
    for j in range(5):
        rx.push(j, f"m{j}")
        assert rx.waiting_for(j) is None
        assert rx.take(j) is None
    rx.push(5, "m5")
    assert rx.take(5) == "m0"
    assert rx.stats.age_counts == {5: 1}


def test_waiting_for_names_the_due_message_until_it_is_pushed() -> None:
    rx = Receiver(model(latency=0.002), period=1)
    assert rx.waiting_for(0) is None and rx.take(0) is None
    assert rx.waiting_for(1) is None and rx.take(1) is None
    assert rx.waiting_for(2) == 0
    with pytest.raises(RuntimeError, match="0"):
        rx.take(2)
    rx.push(1, "m1")  # a later one arriving first does not satisfy the due one
    assert rx.waiting_for(2) == 0
    rx.push(0, "m0")
    assert rx.waiting_for(2) is None
    assert rx.take(2) == "m0"
    assert rx.waiting_for(3) is None  # m1 is already here
    assert rx.take(3) == "m1"
    assert rx.waiting_for(4) == 2
    rx.push(2, "m2")
    assert rx.waiting_for(4) is None and rx.take(4) == "m2"


def test_perfect_link_serves_each_message_at_its_own_tick() -> None:
    rx = Receiver(model(), period=1)
    for j in range(100):
        assert rx.waiting_for(j) == j
        rx.push(j, j)
        assert rx.take(j) == j
    assert rx.stats.age_counts == {0: 100}
    assert (rx.stats.sent, rx.stats.dropped, rx.stats.delivered) == (100, 0, 100)


def test_period_larger_than_one_tick() -> None:
    rx = Receiver(model(latency=0.001), period=5)  # sends at 0, 5, 10, ...; 1 tick of latency
    served = []
    for j in range(23):
        if j % 5 == 0:
            rx.push(j // 5, j // 5)
        served.append(rx.take(j))
    assert served == [None] + [0] * 5 + [1] * 5 + [2] * 5 + [3] * 5 + [4] * 2
    assert rx.stats.age_counts == {1: 5, 2: 5, 3: 4, 4: 4, 5: 4}
    assert rx.stats.sent == 5 and rx.stats.delivered == 5


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("period", [1, 3])
def test_receiver_holds_the_freshest_due_message(seed: int, period: int) -> None:
    kw = dict(seed=seed, latency=0.002, jitter=0.008, dropout=0.3,
              burst={"p_good_to_bad": 0.05, "p_bad_to_good": 0.3, "loss_good": 0.0,
                     "loss_bad": 1.0})
    rx, oracle = Receiver(model(**kw), period), model(**kw)
    ticks = 3000
    sent = list(range(ticks // period + 1))
    random.Random(seed).shuffle(sent)  # the transport delivers in any order, all of it early
    for seq in sent:
        rx.push(seq, ("payload", seq))
    dropped = {q for q in sent if oracle.fate(q) is None}
    assert dropped
    arrivals: dict[int, list[int]] = {}  # delivery tick -> seqs, from the oracle's schedule
    for q in sent:
        if oracle.fate(q) is not None:
            arrivals.setdefault(q * period + oracle.fate(q), []).append(q)
    want = None  # the freshest seq whose delivery tick has come
    ages_seen = 0
    for j in range(ticks):
        if j in arrivals:
            want = max(arrivals[j] + ([want] if want is not None else []))
        assert rx.waiting_for(j) is None
        got = rx.take(j)
        if want is None:
            assert got is None
            continue
        assert got == ("payload", want)  # never a dropped one, never an older one
        assert want not in dropped
        ages_seen += 1
        assert rx.stats.last_age == j - want * period
    assert rx.stats.n_ages == ages_seen
    s = rx.stats
    due = [q for q in range((ticks - 1) // period + 1)]
    assert s.sent == len(due)
    assert s.dropped == sum(oracle.fate(q) is None for q in due)
    assert s.delivered == sum(oracle.fate(q) is not None and q * period + oracle.fate(q) < ticks
                              for q in due)
    assert s.sent >= s.dropped + s.delivered  # the rest are still in flight
    summary = s.summary(DT)
    assert summary["sent"] == s.sent and summary["dropped"] == s.dropped
    assert 0 <= summary["age_s"]["p50"] <= summary["age_s"]["p99"] <= summary["age_s"]["max"]


@pytest.mark.slow
@pytest.mark.timeout(120)  # each was quadratic in the messages of the run: hours here
def test_a_latency_longer_than_the_run_costs_a_constant_per_message() -> None:
    """Every message of a run in flight on one link (a latency longer than the run) was
    scanned at every tick, and on the link back every message a sender sent ahead (it waits
    for nothing) at every take: 10^5 messages are 10^10 steps that way."""
    n = 100_000
    late = Receiver(model(latency=3600.0, jitter=1.0), period=1)  # nothing ever falls due
    ahead = Receiver(model(), period=1)  # a perfect link, its whole run pushed first
    for seq in range(n):
        ahead.push(seq, seq)
    for j in range(n):
        late.push(j, j)
        assert late.waiting_for(j) is None and late.take(j) is None
        assert ahead.waiting_for(j) is None and ahead.take(j) == j
    assert (late.stats.sent, late.stats.delivered) == (n, 0)
    assert not ahead._buffer  # nothing superseded is kept


@pytest.mark.parametrize("kw", [{}, {"latency": 0.003}, {"jitter": 0.003, "dropout": 0.2},
                                {"latency": 0.002, "jitter": 0.006, "dropout": 0.2}])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_buffer_keeps_exactly_what_is_not_superseded(kw: dict, seed: int) -> None:
    """Messages arriving one at a time (one buffered, the lockstep case), in bursts ahead, out
    of order and twice: each take serves the freshest delivered one, and the buffer holds the
    arrived messages fresher than it, no other."""
    rx, oracle, period = Receiver(model(seed=seed, **kw), 2), model(seed=seed, **kw), 2
    rnd = random.Random(seed)
    pushed: set[int] = set()
    nxt = 0  # the first seq not pushed yet
    for j in range(600):
        if nxt * period <= j:  # every message arrives by its send tick: nothing is missing
            burst = rnd.choice([1, 1, 1, 2, 5, 12])
            seqs = list(range(nxt, nxt + burst))
            rnd.shuffle(seqs)
            for seq in seqs + rnd.sample(seqs, rnd.choice([0, 0, 1])):  # (a duplicate)
                rx.push(seq, ("payload", seq))
                pushed.add(seq)
            nxt += burst
        assert rx.waiting_for(j) is None
        want = expected_held(oracle, period, j)
        assert rx.take(j) == (None if want is None else ("payload", want))
        assert set(rx._buffer) == {q for q in pushed if q > rx.held_seq}, j


def test_late_older_message_is_ignored() -> None:
    """seq s has a long delay and s + 1 a short one: s + 1 is held first, and s, arriving
    (and falling due) later, never replaces it."""
    kw = dict(seed=5, jitter=0.02)
    oracle = model(**kw)
    s = next(q for q in range(1000) if oracle.fate(q) > oracle.fate(q + 1) + 1)
    due_s = s + oracle.fate(s)
    rx = Receiver(model(**kw), period=1)
    for q in range(due_s + 3):
        if q != s:
            rx.push(q, q)
    for j in range(due_s + 3):
        if j == due_s:
            rx.push(s, s)  # arrives late, when it falls due
        want = expected_held(oracle, 1, j)
        assert rx.waiting_for(j) is None
        got = rx.take(j)
        assert got == want
        assert j < s + 1 + oracle.fate(s + 1) or (got is not None and got > s)


def test_best_effort_link_holds_the_freshest_and_counts_what_arrives() -> None:
    """After its sender restarted, a link is best effort (eager): never waited for, the
    freshest message pushed is held, and its statistics go on counting the arrivals."""
    rx = Receiver(model(jitter=0.01, dropout=0.3), period=1)
    for q in range(5):
        rx.push(q, q)
        rx.take(q)
    before = (rx.stats.sent, rx.stats.delivered)
    rx.eager = True
    assert rx.waiting_for(100) is None
    for q in (40, 42, 41):  # out of order, some missing: nothing is waited for
        rx.push(q, q)
    assert rx.take(43) == 42
    rx.push(42, 42)  # copies (network.resend_after): taken for nothing, counted once
    rx.push(45, 45)
    rx.push(45, 45)
    assert rx.take(44) == 45
    assert (rx.stats.sent, rx.stats.delivered) == (before[0] + 4, before[1] + 4)


def test_all_dropped_link_never_holds_anything() -> None:
    rx = Receiver(model(burst={"p_good_to_bad": 1.0, "p_bad_to_good": 1e-300, "loss_good": 1.0,
                               "loss_bad": 1.0}), period=1)
    for j in range(300):
        rx.push(j, j)
        assert rx.waiting_for(j) is None
        assert rx.take(j) is None
    assert rx.stats.sent == 300 and rx.stats.dropped == 300 and rx.stats.delivered == 0
    assert rx.stats.age_counts == {} and "age_s" not in rx.stats.summary(DT)


# ---- memory bus key matching ------------------------------------------------------------------

MATCHES = [
    ("swarm/r/agent/3/sense", "swarm/r/agent/3/sense", True),
    ("swarm/r/agent/*/sense", "swarm/r/agent/3/sense", True),
    ("swarm/r/agent/*/sense", "swarm/r/agent/3/4/sense", False),
    ("swarm/r/agent/*/sense", "swarm/r/agent/sense", False),
    ("swarm/r/agent/*", "swarm/r/agent", False),
    ("swarm/*/agent/*/cmd", "swarm/x/agent/12/cmd", True),
    ("swarm/*/agent/*/cmd", "swarm/x/agent/12/sense", False),
    ("*", "swarm", True),
    ("*", "swarm/r", False),
    ("swarm/**", "swarm", True),
    ("swarm/**", "swarm/r", True),
    ("swarm/**", "swarm/r/agent/3/sense", True),
    ("swarm/**", "swarmx/r", False),
    ("swarm/**/sense", "swarm/sense", True),
    ("swarm/**/sense", "swarm/r/agent/3/sense", True),
    ("swarm/**/sense", "swarm/r/agent/3/sensex", False),
    ("swarm/**/sense", "swarm/r/agent/3/sense/x", False),
    ("**/sense", "sense", True),
    ("**/sense", "a/b/sense", True),
    ("**", "a/b/c", True),
    ("swarm/**/agent/*/sense", "swarm/r/q/agent/2/sense", True),
    ("swarm/**/agent/*/sense", "swarm/agent/2/sense", True),
    ("swarm/**/agent/*/sense", "swarm/r/agent/sense", False),
    ("a/**/**/b", "a/b", True),
    ("a/**/**/b", "a/x/y/z/b", True),
    ("swarm/r", "swarm/r/agent", False),
    ("swarm/r/agent", "swarm/r", False),
]


@pytest.mark.parametrize("expr, key, want", MATCHES, ids=[f"{e} ~ {k}" for e, k, _ in MATCHES])
def test_key_matches(expr: str, key: str, want: bool) -> None:
    assert key_matches(expr, key) is want


chunk = st.text(st.sampled_from("abc"), min_size=1, max_size=2)
keys = st.lists(chunk, min_size=1, max_size=5).map("/".join)


@settings(deadline=None, max_examples=200, database=None)
@given(keys, st.data())
def test_key_matches_wildcards_of_a_key(key: str, data) -> None:
    parts = key.split("/")
    assert key_matches(key, key) and key_matches("**", key)
    # replacing any chunk by '*' still matches; any run of chunks by '**' too
    i = data.draw(st.integers(0, len(parts) - 1))
    assert key_matches("/".join(parts[:i] + ["*"] + parts[i + 1:]), key)
    j = data.draw(st.integers(i, len(parts)))
    assert key_matches("/".join(parts[:i] + ["**"] + parts[j:]), key)
    # a '*' demands exactly one chunk
    assert not key_matches("/".join(parts + ["*"]), key)
    assert not key_matches(key + "/x", key)


def test_memory_bus_routes_by_key_expression() -> None:
    net = MemoryNetwork()
    a, b = MemoryBus(net), MemoryBus(net)
    sense = b.inbox(["swarm/r/agent/*/sense"])
    every = b.inbox(["swarm/r/**"])
    put3 = a.publisher("swarm/r/agent/3/sense")
    put3(b"x")
    a.publisher("swarm/r/world/frame")(b"f")
    assert sense.get_nowait() == ("swarm/r/agent/3/sense", b"x") and sense.get_nowait() is None
    assert [every.get_nowait(), every.get_nowait(), every.get_nowait()] == [
        ("swarm/r/agent/3/sense", b"x"), ("swarm/r/world/frame", b"f"), None]
    late = a.inbox(["swarm/*/agent/3/sense"])  # a new subscription is routed to at once
    put3(b"y")
    assert late.get_nowait() == ("swarm/r/agent/3/sense", b"y")
    assert sense.get_nowait() == ("swarm/r/agent/3/sense", b"y")
    b.close()
    put3(b"z")
    assert sense.get_nowait() is None and late.get_nowait() == ("swarm/r/agent/3/sense", b"z")


def test_age_histogram_gives_the_percentiles_of_every_age() -> None:
    from swarm.wire.links import LinkStats

    ages = np.random.default_rng(3).integers(0, 40, 5000)
    one, many = LinkStats(), LinkStats()
    for a in ages:
        one.add_age(int(a))
    many.add_ages(ages)
    want = {f"p{q}": float(np.percentile(ages * DT, q)) for q in (50, 90, 99)}
    want["max"] = float(ages.max() * DT)
    assert one.summary(DT)["age_s"] == many.summary(DT)["age_s"]
    assert one.summary(DT)["age_s"] == pytest.approx(want, rel=1e-12)
    assert one.n_ages == many.n_ages == 5000 and one.last_age == many.last_age == ages[-1]


def test_fates_of_a_long_run_take_constant_memory() -> None:
    """fate() forgets fates far below the newest one asked for (a 10-minute realtime run
    grew by 8 bytes per message and link otherwise); what it returns is unchanged."""
    params = {"latency": 0.002, "jitter": 0.003, "jitter_dist": "uniform", "dropout": 0.1}
    one = LinkModel(params, DT, link_rng(1, "sense", 2))
    ref = LinkModel(params, DT, link_rng(1, "sense", 2)).schedule(50_000)
    got = np.array([-1 if f is None else f for f in (one.fate(s) for s in range(50_000))])
    np.testing.assert_array_equal(got, ref)
    assert len(one._fates) <= 2 * LinkModel.KEEP
    assert one.fate(10) is None  # forgotten: counts as dropped
    with pytest.raises(RuntimeError, match="fresh model"):
        one.schedule(10)


def test_a_link_without_jitter_or_loss_never_makes_its_random_stream() -> None:
    def no_stream():
        raise AssertionError("a fixed link drew a random number")

    for latency in (0.0, 0.0025):
        m = LinkModel(params(latency=latency), DT, no_stream)
        assert m.fixed and m.perfect == (latency == 0.0)
        want = math.ceil(latency / DT - 1e-9)
        assert fates(m, 3000) == [want] * 3000
        assert list(LinkModel(params(latency=latency), DT, no_stream).schedule(3000)) \
            == [want] * 3000
    # the same fates as a model that draws its numbers (what every link did before)
    drawn = model(latency=0.0025)
    drawn.fixed = False
    assert fates(drawn, 3000) == [3] * 3000


def test_a_link_with_jitter_makes_its_stream_on_the_first_draw() -> None:
    made = []

    def stream():
        made.append(1)
        return link_rng(1, "sense", 2)

    m = LinkModel(params(latency=0.002, jitter=0.001), DT, stream)
    assert not made
    assert fates(m, 10) == fates(model(latency=0.002, jitter=0.001), 10)
    assert made == [1]


@pytest.mark.parametrize("period", [1, 3])
@pytest.mark.parametrize("seed", [1, 2])
def test_perfect_fast_path_equals_the_general_schedule(seed: int, period: int) -> None:
    """A perfect link's receiver skips fates and the schedule; it must serve, wait and count
    exactly as the general path does, whatever order messages arrive in and however often
    it is asked."""
    fast, general = Receiver(model(seed=seed), period), Receiver(model(seed=seed), period)
    assert fast._perfect
    general._perfect = False
    rnd = random.Random(seed)
    pending = list(range(600 // period + 1))
    rnd.shuffle(pending)
    for j in range(600):
        for _ in range(rnd.randrange(3)):  # a few arrivals, in any order
            if pending:
                seq = pending.pop()
                fast.push(seq, ("payload", seq))
                general.push(seq, ("payload", seq))
        for _ in range(rnd.randrange(1, 3)):
            assert fast.waiting_for(j) == general.waiting_for(j)
        if fast.waiting_for(j) is None:
            assert fast.take(j) == general.take(j)
            assert fast.held_seq == general.held_seq
        assert fast.stats == general.stats
    assert fast.stats.sent == general.stats.sent == 599 // period + 1


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_perfect_take_equals_the_general_take_with_gaps_floors_and_early_takes(seed: int
                                                                               ) -> None:
    """take() on a perfect link (whose schedule is counted, not drawn): with messages that
    never come, a floor below which nothing is waited for, and takes while a message is still
    due, it must hold, raise and count as on the general schedule."""
    fast, general = Receiver(model(seed=seed), 1), Receiver(model(seed=seed), 1)
    general._perfect = False
    rnd = random.Random(seed)
    gone = set(rnd.sample(range(300), 40))  # never pushed
    pending = [s for s in range(300) if s not in gone]
    rnd.shuffle(pending)
    raised = 0
    for j in range(300):
        if rnd.random() < 0.05:
            floor = j + rnd.randrange(3)
            fast.skip_before(floor)
            general.skip_before(floor)
        for _ in range(rnd.randrange(3)):
            if pending:
                seq = pending.pop()
                fast.push(seq, ("payload", seq))
                general.push(seq, ("payload", seq))
        outcome = []
        for rx in (fast, general):
            try:
                outcome.append(("held", rx.take(j)))
            except RuntimeError as err:
                outcome.append(("raised", str(err)))
        assert outcome[0] == outcome[1], j
        raised += outcome[0][0] == "raised"
        assert fast.held_seq == general.held_seq and fast.stats == general.stats
        assert fast.newest_seq == general.newest_seq
    assert 0 < raised < 300  # both outcomes were exercised


class _LooksEveryTime(Receiver):
    """A Receiver whose take() always checks what is missing (no memo of the last look)."""

    def take(self, j: int):
        self._complete_at = -1
        return super().take(j)


@pytest.mark.parametrize("kw", [{}, {"latency": 0.002, "dropout": 0.2},
                                {"latency": 0.001, "jitter": 0.003}])
@pytest.mark.parametrize("seed", [1, 2])
def test_take_after_a_complete_look_equals_a_take_that_looks_again(kw: dict, seed: int
                                                                    ) -> None:
    """take(j) right after waiting_for(j) found nothing missing skips the second look; in any
    order of looks at this or later ticks, arrivals and takes (also of an older tick after a
    look ahead, and while a message is due) it holds, raises and counts as a take that looks."""
    memo, looks = Receiver(model(seed=seed, **kw), 1), _LooksEveryTime(model(seed=seed, **kw), 1)
    rnd = random.Random(seed)
    pending = list(range(200))
    raised = skipped = 0
    for k in range(200):
        ops = [("push", k)] * rnd.choice([0, 1, 1, 2])  # arrivals keep up, with gaps
        for _ in range(rnd.randrange(4)):
            j = k + rnd.choice([-1, 0, 0, 1, 2])
            op = rnd.choice(["push", "look", "take", "look and take"])
            ops += [("look", j), ("take", j)] if op == "look and take" else [(op, j)]
        for op, j in ops:
            if j < 0:
                continue
            if op == "push":
                if pending:
                    seq = pending.pop(rnd.randrange(min(3, len(pending))))
                    memo.push(seq, seq)
                    looks.push(seq, seq)
                continue
            outcome = []
            for rx in (memo, looks):
                if op == "look":
                    outcome.append(rx.waiting_for(j))
                    continue
                skipped += rx is memo and rx._complete_at == j
                try:
                    outcome.append(("held", rx.take(j)))
                except RuntimeError as err:
                    outcome.append(("raised", str(err)))
            assert outcome[0] == outcome[1], (k, op, j)
            raised += op == "take" and outcome[0][0] == "raised"
            assert memo.held_seq == looks.held_seq and memo.stats == looks.stats
    assert raised > 0 and skipped > 0  # both the memo and the refusals were exercised


# ---- the reliable model (links.<class>.model = "reliable") ------------------------------------


def reliable(rto: float = 0.05, **kw) -> LinkModel:
    p = {**params(**kw), "model": "reliable", "rto": rto}
    return LinkModel(p, DT, link_rng(7, "command", 3), period=2)


def test_a_reliable_link_loses_nothing_delivers_in_order_and_retransmits_after_rto() -> None:
    m = reliable(latency=0.002, dropout=0.2, rto=0.05)
    fates = m.schedule(20_000)
    assert (fates >= 0).all()  # nothing lost: a lost transmission is sent again
    arrival = np.arange(len(fates)) * 2 + fates
    assert (np.diff(arrival) >= 0).all()  # head of line: never before the one ahead of it
    base = delay_ticks(0.002, DT)
    rto = delay_ticks(0.05, DT)
    late = fates >= base + rto  # held back by a retransmission, its own or one ahead of it
    assert 0.2 < late.mean() < 1.0
    assert fates.min() == base  # and the others keep the link's own delay


def test_a_reliable_link_without_loss_keeps_its_delay_and_its_order() -> None:
    """No loss, no jitter: the lossy link's fates. With jitter: in order (a message that
    drew less jitter than the one before it waits for it), never earlier than its own."""
    lossy = LinkModel(params(latency=0.003), DT, link_rng(7, "command", 3), period=2)
    assert np.array_equal(reliable(latency=0.003).schedule(3000), lossy.schedule(3000))
    fates = reliable(latency=0.001, jitter=0.006).schedule(3000)
    arrival = np.arange(3000) * 2 + fates
    assert (np.diff(arrival) >= 0).all() and fates.min() >= delay_ticks(0.001, DT)
    assert fates.max() <= delay_ticks(0.007, DT)


def test_a_reliable_links_fates_one_by_one_are_its_schedule() -> None:
    """fate(seq) in order, across blocks (the head of line carries from one to the next), is
    schedule(n): the receivers and the batch engine see the same link."""
    kw = {"latency": 0.002, "jitter": 0.001, "dropout": 0.05}
    one = reliable(**kw)
    assert [one.fate(s) for s in range(5000)] == list(reliable(**kw).schedule(5000))


def test_a_fast_retransmit_resends_a_share_of_the_losses_after_its_own_delay() -> None:
    """fast_share of the lost transmissions are sent again after fast_retransmit, the rest
    after rto: messages 20 ticks apart and a timeout of 15, so that one retransmission holds
    back nobody."""
    def link(share: float) -> np.ndarray:
        p = {**params(latency=0.0, dropout=0.1), "model": "reliable", "rto": 0.015,
             "fast_share": share, "fast_retransmit": 0.003}
        return LinkModel(p, DT, link_rng(7, "command", 3), period=20).schedule(40_000)

    for share in (0.0, 0.7, 1.0):
        fates = link(share)
        # 10 % lost, and a few held back by one lost twice (15 + 30 ticks) just ahead
        assert 0.09 < (fates > 0).mean() < 0.14
        # resent fast and not lost again: 0.1 * share * 0.9
        fast = fates == delay_ticks(0.003, DT)
        assert abs(fast.mean() - 0.09 * share) < 0.01, fast.mean()
        # waited for a timeout: the rest of the lost (and the few held back)
        timeouts = fates >= delay_ticks(0.015, DT)
        assert abs(timeouts.mean() - 0.1 * (1 - 0.9 * share)) < 0.025, timeouts.mean()


def _queued_by_hand(own: list[float], queue: int) -> list[float | None]:
    """links.<class>.queue as its docstring says it, one message at a time: each arrives at
    its own time if no message ahead of it arrives later, else with the latest of them if
    fewer than ``queue`` wait already, else it is lost."""
    out: list[float | None] = []
    last, waiting = -np.inf, 0
    for due in own:
        if due >= last:
            last, waiting = due, 0
            out.append(due)
        elif waiting < queue:
            waiting += 1
            out.append(last)
        else:
            out.append(None)
    return out


@pytest.mark.parametrize("queue", [0, 1, 3, 50])
def test_a_queue_keeps_at_most_that_many_behind_a_late_message(queue: int) -> None:
    """_queued, vectorised, block after block, is the rule applied one message at a time."""
    rng = np.random.default_rng(queue)
    sent = np.arange(3000) * 0.002
    # mostly on time, a few stalls of up to 80 ms
    own = sent + 0.001 + np.where(rng.random(3000) < 0.05, rng.random(3000) * 0.08, 0.0)
    m = reliable(dropout=0.1)
    m.queue = queue
    got = [f for i in range(0, 3000, 1000)
           for f in m._queued(sent[i:i + 1000], own[i:i + 1000])]
    want = [None if a is None else delay_ticks(a - s, DT)
            for a, s in zip(_queued_by_hand(own.tolist(), queue), sent.tolist())]
    assert got == want
    lost = sum(f is None for f in got)
    assert (0 < lost < 3000) if queue < 10 else lost == 0  # (50 never fill up here)


def test_a_reliable_link_with_a_queue_loses_what_would_wait_behind_too_many() -> None:
    """queue: the messages that would wait behind a retransmitted one are delivered with it,
    up to queue of them, the rest lost; those on their own time keep their delay. Unset (or
    too large to fill), the link loses nothing and its fates are the unbounded link's."""
    kw = {"latency": 0.002, "dropout": 0.02, "rto": 0.05}
    held = reliable(**kw).schedule(20_000)
    lost = []
    for queue in (0, 3):
        m = reliable(**kw)
        m.queue = queue
        fates = m.schedule(20_000)
        kept = fates >= 0
        lost.append(1 - kept.mean())
        arrival = (np.arange(20_000) * 2 + fates)[kept]
        assert (np.diff(arrival) >= 0).all()  # still in order
        assert (fates[kept] <= held[kept]).all()  # never later than with every one waiting
    assert 0.1 < lost[1] < lost[0] < 0.9, lost  # a longer queue loses fewer
    big = reliable(**kw)
    big.queue = 10**6
    assert np.array_equal(big.schedule(20_000), held)
    unset = LinkModel({**params(**kw), "model": "reliable", "queue": None}, DT,
                      link_rng(7, "command", 3), period=2)
    assert np.array_equal(unset.schedule(20_000), held)


def test_a_queue_on_a_lossy_link_changes_nothing() -> None:
    lossy = LinkModel({**params(latency=0.002, dropout=0.2), "queue": 0}, DT,
                      link_rng(7, "command", 3), period=2)
    plain = LinkModel(params(latency=0.002, dropout=0.2), DT, link_rng(7, "command", 3),
                      period=2)
    assert lossy.queue is None
    assert np.array_equal(lossy.schedule(5000), plain.schedule(5000))


def test_a_reliable_link_without_a_fast_share_draws_as_before() -> None:
    """fast_share = 0 (the default) draws nothing more: the fates of a config written before
    the fast retransmit existed do not change."""
    kw = {"latency": 0.002, "jitter": 0.001, "dropout": 0.05}
    before = reliable(**kw).schedule(5000)
    p = {**params(**kw), "model": "reliable", "rto": 0.05, "fast_share": 0.0,
         "fast_retransmit": 0.004}
    assert np.array_equal(LinkModel(p, DT, link_rng(7, "command", 3), period=2).schedule(5000),
                          before)
    one = LinkModel({**p, "fast_share": 0.5}, DT, link_rng(7, "command", 3), period=2)
    many = LinkModel({**p, "fast_share": 0.5}, DT, link_rng(7, "command", 3), period=2)
    assert [one.fate(s) for s in range(5000)] == list(many.schedule(5000))


# ---- what the real transport brought (realtime: LinkStats.arrived) ----------------------------


def test_arrivals_count_ages_late_and_missing_messages_in_seq_order() -> None:
    from swarm.wire.arrivals import Arrivals

    a = Arrivals(late_after=0.01)
    ages = {s: 0.002 for s in range(1000)}
    for s in (100, 101, 102):  # three late in a row
        ages[s] = 0.05
    for s in (500, 501, 502, 503):  # four missing in a row, then one late
        del ages[s]
    ages[504] = 0.02
    order = sorted(ages)
    order[10], order[11] = order[11], order[10]  # one reordered pair: neither is missing
    for s in order:
        a.add(s, ages[s])
    a.add(5, 0.9)  # a repeat is ignored
    out = a.summary(sent=1000)
    assert out["received"] == 996 and out["missing"] == 4
    assert out["missing_fraction"] == pytest.approx(4 / 1000)
    assert out["longest_late_or_missing"] == 5
    assert out["age_s"]["p50"] == pytest.approx(0.002, abs=Arrivals.BIN)
    assert out["age_s"]["max"] == 0.05


def test_a_reliable_link_in_a_burst_that_loses_everything_delivers_nothing_in_time() -> None:
    """loss_bad = 1 (the README's burst): every transmission in the bad state is lost, and
    so is every retransmission, so its messages are held back for as long as the model
    counts; they were once delivered at once (log(1) = 0 gave no retransmission at all)."""
    burst = {"p_good_to_bad": 0.01, "p_bad_to_good": 0.2, "loss_good": 0.0, "loss_bad": 1.0}
    m = reliable(latency=0.001, rto=0.05, burst=burst)
    fates = m.schedule(20_000)
    assert (fates >= 0).all()
    held = delay_ticks(0.05 * (2 ** LinkModel.MAX_RETRANSMISSIONS - 1), DT)
    assert fates.max() >= held  # a message lost in the bad state waits every timeout
    assert (fates >= held - 2 * 20_000).mean() > 0.5  # and from the first on, all behind it


# ---- how far ahead a message may be (swarm.wire.protocol.horizon) -----------------------------


def test_a_reliable_links_longest_delay_counts_its_retransmissions_within_the_run() -> None:
    from swarm.wire.links import longest_link_delay

    p = {**params(latency=0.002, jitter=0.001, dropout=0.2), "model": "reliable", "rto": 0.3,
         "fast_share": 0.5, "fast_retransmit": 0.004}
    assert longest_link_delay(p, 1e6) == pytest.approx(
        0.003 + 0.004 + 0.3 * (2 ** LinkModel.MAX_RETRANSMISSIONS - 1))
    assert longest_link_delay(p, 20.0) == 20.0  # nothing is delivered after the run
    assert longest_link_delay({**p, "model": "lossy"}, 20.0) == 0.003
    assert longest_link_delay({**p, "dropout": 0.0}, 20.0) == 0.003  # nothing to resend


@pytest.mark.parametrize("engine", ["inprocess", "batch",
                                    pytest.param("processes", marks=pytest.mark.slow)])
def test_retransmissions_longer_than_the_window_run_to_the_end(tmp_path, engine) -> None:
    """A measurement and a command held back by timeouts of 0.3, 0.6, 1.2 s...: the world and
    an agent drift more than WINDOW periods apart, which a lossy link's delays never allowed;
    the run goes on to its end (it once stopped on an out_of_window error)."""
    from swarm import config, engines

    sets = ["run.duration=4", "links.sense.model=reliable", "links.sense.dropout=0.3",
            "links.sense.rto=0.3", "links.command.model=reliable",
            "links.command.dropout=0.3", "links.command.rto=0.3"]
    cfg = config.load(Path(__file__).resolve().parents[2] / "configs" / "paper.toml", sets)
    outcome = engines.get(engine).run(cfg, tmp_path / engine)
    assert outcome.code == 0, outcome.summary.get("failure")
    assert outcome.summary["ticks"] == outcome.summary["ticks_expected"] == 4001
