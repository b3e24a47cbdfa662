"""Emulated links: latency, jitter, dropout and Gilbert-Elliott burst loss, decided by a seeded
schedule, and the receiver that holds the freshest message that has arrived.

A link carries one message per control period, numbered by its sequence number ``seq``
(message ``seq`` is sent at tick ``seq * period``). Its fate is a pure function of the run seed,
the link and ``seq``: dropped, or delivered ``delay`` ticks after it was sent, where

    delay [s] = latency + jitter sample,  jitter ~ U(0, jitter) ("uniform") or
                                              Exp(mean = jitter) ("exponential")
    delay [ticks] = ceil(delay / dt)      (a message is usable at the first tick at or after
                                           its arrival time)
    dropped = U < dropout  or  burst loss (Gilbert-Elliott: in state good a message is lost with
              probability loss_good, in state bad with loss_bad; after each message the chain
              moves good -> bad with p_good_to_bad, bad -> good with p_bad_to_good)

Because the schedule is known in advance, a lockstep receiver knows which message it must hold at
tick j before that message has arrived, and waits for exactly that one: this is what makes the
process engine equal the in-process engine bit for bit, whatever the real transport does.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from swarm.quantiles import named
from swarm.wire.arrivals import Arrivals
from swarm.wire.protocol import longest_delay

LINK_CLASS_INDEX = {"sense": 1, "command": 2, "peer": 3}
_BLOCK = 1024


def link_rng(seed: int, link_class: str, agent_id: int) -> np.random.Generator:
    """The random stream of one link: independent of every other link and of the sensor noise."""
    return np.random.default_rng(np.random.SeedSequence([seed, LINK_CLASS_INDEX[link_class],
                                                         agent_id]))


def delay_ticks(delay: Any, dt: float) -> Any:
    """A delay [s] (a float or an array) in whole ticks of ``dt``: the first tick at or after
    it, ceil(delay / dt) with 1e-9 of a tick of slack (a delay of a whole number of ticks,
    up to rounding, is that number), never below 0. An int for a float, int64 for an array.
    The one rounding of delays to ticks: the links' schedules and agents.predict use it."""
    ticks = np.maximum(np.ceil(np.asarray(delay) / dt - 1e-9), 0).astype(np.int64)
    return ticks if ticks.ndim else int(ticks)


def longest_link_delay(params: dict, duration: float) -> float:
    """The longest delay [s] a link's schedule can give a message in a run of ``duration``
    s: its own (latency and jitter, swarm.wire.protocol.longest_delay) and, on a reliable
    link, every retransmission the model counts (MAX_RETRANSMISSIONS, the timeouts doubling;
    head-of-line blocking holds a message no longer than the one ahead of it); never more
    than the run, after which nothing is delivered."""
    own = longest_delay(params["latency"], params["jitter"], params["jitter_dist"])
    if params.get("model", "lossy") == "reliable" and (params["dropout"] > 0
                                                      or params.get("burst") is not None):
        own += (params.get("fast_retransmit", 0.001)
                + params.get("rto", 0.2) * (2.0 ** LinkModel.MAX_RETRANSMISSIONS - 1))
    return min(own, duration)


class LinkModel:
    """The seeded schedule of one link. ``fate(seq)`` is None (dropped) or the delay in ticks."""

    def __init__(self, params: dict, dt: float,
                 rng: np.random.Generator | Callable[[], np.random.Generator], period: int = 1):
        """``rng``: the link's random stream, or a function that makes it when the first draw
        is needed (a link with neither jitter nor loss never draws: a process whose links are
        all like that never imports numpy.random, which loads OpenSSL, 4 MB of RSS).
        ``period``: ticks between two messages (the reliable model's head-of-line blocking
        needs their send times)."""
        self.latency = params["latency"]
        self.jitter = params["jitter"]
        self.exponential = params["jitter_dist"] == "exponential"
        self.dropout = params["dropout"]
        self.burst = params.get("burst")
        #: "lossy" (a lost message is gone: datagrams) or "reliable" (a lost transmission is
        #: sent again after rto, doubling, and holds back the messages behind it: TCP)
        self.reliable = params.get("model", "lossy") == "reliable"
        self.rto = params.get("rto", 0.2)
        #: reliable: the share of lost transmissions sent again after fast_retransmit s (TCP's
        #: fast retransmit), not after rto; 0: every one waits for rto (and draws nothing more)
        self.fast_share = params.get("fast_share", 0.0) if self.reliable else 0.0
        self.fast_retransmit = params.get("fast_retransmit", 0.001)
        #: reliable: the most messages that wait behind a late one (held back by it, head of
        #: line); the next are lost until one arrives on its own time. None: no bound
        self.queue = params.get("queue") if self.reliable else None
        self._waiting = 0  # reliable, queue: how many wait behind the late one now
        self.period = period
        self._sent = 0  # reliable: the seq of the next message _block() draws
        self._arrival = -np.inf  # reliable: when the message before it arrives [s]
        self.dt = dt
        self._rng = rng
        self.bad = False  # the burst chain's state after the last message drawn
        self._fates: list[int | None] = []
        self._base = 0  # the seq of _fates[0]: older fates are forgotten (see fate())
        # fates drawn (a block at a time) and not yet handed out, the next one last
        self._ahead: list[int | None] = []
        # fixed: every message has the same delay, so no draw is needed (the draws of
        # _block() would not change any fate); perfect: that delay is 0
        self.fixed = self.jitter == 0 and self.dropout == 0 and self.burst is None
        self.perfect = self.fixed and self.latency == 0
        self._fixed_delay = delay_ticks(self.latency, dt)

    @property
    def rng(self) -> np.random.Generator:
        if callable(self._rng):  # (not isinstance: that would import numpy.random)
            self._rng = self._rng()
        return self._rng

    #: fate() keeps at least this many fates below the newest one asked for; older ones are
    #: forgotten, so that a long run's links take constant memory. Receivers ask in increasing
    #: order (the newest messages), and a message that old is never waited for.
    KEEP = 8192

    def fate(self, seq: int) -> int | None:
        """Dropped (None) or the delay in ticks of message seq. A seq older than KEEP below
        the newest asked for is forgotten: it counts as dropped."""
        i = seq - self._base
        if i < 0:
            return None
        fates = self._fates
        if len(fates) <= i:
            if len(fates) == i and self._ahead:  # the usual case: the next one
                fates.append(self._ahead.pop())
            else:
                fates.extend(self._take(i + 1 - len(fates)))
            if len(fates) > 2 * self.KEEP:
                del fates[:self.KEEP]
                self._base += self.KEEP
                i -= self.KEEP
        return fates[i]

    def schedule(self, n: int) -> np.ndarray:
        """The fates of messages 0 .. n-1 at once, as fate() gives them one by one: delay in
        ticks, -1 for dropped."""
        if self._base:
            raise RuntimeError("schedule() after fate() forgot old fates: use a fresh model")
        done = len(self._fates)
        if n > done:
            self._fates.extend(self._take(n - done))
        return np.array([-1 if f is None else f for f in self._fates[:n]], dtype=np.int64)

    def _take(self, count: int) -> list[int | None]:
        """The fates of the next ``count`` messages (after every one handed out before)."""
        ahead = self._ahead
        while len(ahead) < count:
            ahead[:0] = self._block()[::-1]
        rest = len(ahead) - count
        out = ahead[rest:][::-1]
        del ahead[rest:]
        return out

    def _block(self) -> list[int | None]:
        """The fates of the next _BLOCK messages, from the next _BLOCK rows of 4 uniform draws
        (u_drop, u_loss, u_step, u_jitter) of the link's stream: the one definition of a
        message's fate, vectorized; the burst chain carries its state from block to block.
        A fixed link draws nothing."""
        if self.fixed:
            return [self._fixed_delay] * _BLOCK
        u = self.rng.random((_BLOCK, 4 + self.reliable + (self.fast_share > 0)))
        lost = u[:, 0] < self.dropout
        p_lost = np.full(_BLOCK, float(self.dropout))
        if self.burst is not None:
            b = self.burst
            bad = self._burst_states(u[:, 2])
            p_burst = np.where(bad, b["loss_bad"], b["loss_good"])
            lost |= u[:, 1] < p_burst
            p_lost = 1 - (1 - p_lost) * (1 - p_burst)
        if self.exponential:
            jitter = -self.jitter * np.log1p(-u[:, 3])
        else:
            jitter = self.jitter * u[:, 3]
        if self.reliable:
            return self._retransmitted(self.latency + jitter, lost, p_lost, u[:, 4],
                                       u[:, 5] if self.fast_share > 0 else None)
        delay = delay_ticks(self.latency + jitter, self.dt)
        return [None if x else d for x, d in zip(lost.tolist(), delay.tolist())]

    #: The most retransmissions of one message the reliable model counts (rto * (2^12 - 1)
    #: after the first: 819 s at rto = 0.2 s, beyond any run's end)
    MAX_RETRANSMISSIONS = 12

    def _retransmitted(self, delay: np.ndarray, lost: np.ndarray, p_lost: np.ndarray,
                       u_again: np.ndarray, u_fast: np.ndarray | None = None
                       ) -> list[int | None]:
        """The reliable model's delays [ticks] of a block: a message whose first transmission
        is lost (``lost``) is sent again after rto, each retransmission lost again with the
        same probability (``p_lost``; their count beyond the first is geometric, from
        ``u_again``) and its timeout doubled (TCP's backoff); and it arrives no earlier than
        the message before it (one connection, in order: head-of-line blocking). With
        ``u_fast`` (fast_share > 0), a lost message for which ``u_fast < fast_share`` is sent
        again after fast_retransmit instead of its first rto, the later ones as before."""
        with np.errstate(divide="ignore", invalid="ignore"):
            again = np.where(p_lost > 0, np.floor(np.log(u_again) / np.log(p_lost)), 0)
        # a sure loss (a burst state's loss of 1) loses every retransmission too: as many as
        # are counted, far beyond any run (log(p_lost) = 0 gave none)
        again = np.where(p_lost >= 1, self.MAX_RETRANSMISSIONS - 1, again)
        tries = np.where(lost, 1 + np.minimum(again, self.MAX_RETRANSMISSIONS - 1), 0)
        own = delay + self.rto * (2.0 ** tries - 1)
        if u_fast is not None:  # the first wait fast_retransmit, the backoff one step less
            fast = lost & (u_fast < self.fast_share)
            own = np.where(fast, delay + self.fast_retransmit
                           + self.rto * (2.0 ** (tries - 1) - 1), own)
        sent = (self._sent + np.arange(_BLOCK)) * self.period * self.dt
        self._sent += _BLOCK
        if self.queue is not None:
            return self._queued(sent, sent + own)
        arrival = np.maximum.accumulate(np.maximum(sent + own, self._arrival))
        self._arrival = float(arrival[-1])
        return delay_ticks(arrival - sent, self.dt).tolist()

    def _queued(self, sent: np.ndarray, own: np.ndarray) -> list[int | None]:
        """The delays [ticks] of a block whose messages would arrive at ``own`` [s] on
        their own, with at most ``queue`` of them waiting behind a late one: a message due
        before one ahead of it has arrived waits for it, if fewer than ``queue`` wait
        already, else it is lost (None); one due at or after every message ahead of it
        arrives on its own time and ends the wait. A sender that drops or skips messages
        while its link is stalled (Zenoh's congestion control ``DROP``, an agent that
        answers its freshest measurement). What holds a message back is the latest arrival
        ahead of it, a running maximum (waiting and lost ones arrive no later than it); a
        wait's messages are counted from the last one on its own time."""
        ahead = np.maximum.accumulate(np.concatenate(([self._arrival], own)))
        waits = own < ahead[:-1]
        i = np.arange(len(own))
        free = np.maximum.accumulate(np.where(waits, -1, i))  # the last on its own time
        place = np.where(free >= 0, i - free, i + 1 + self._waiting)  # in its wait, from 1
        kept = ~waits | (place <= self.queue)
        self._arrival = float(ahead[-1])
        self._waiting = int(place[-1]) if waits[-1] else 0
        delay = delay_ticks(np.where(waits, ahead[:-1], own) - sent, self.dt)
        return [d if k else None for k, d in zip(kept.tolist(), delay.tolist())]

    def _burst_states(self, u_step: np.ndarray) -> np.ndarray:
        """The Gilbert-Elliott state (True: bad) in which each message of a block is sent,
        from ``self.bad`` on; leaves ``self.bad`` at the state after the last. After message k
        the chain goes to bad if u_step[k] < p_good_to_bad (from good) or u_step[k] >=
        p_bad_to_good (from bad): where both tests agree the next state is that whatever the
        state was, elsewhere it flips (from good and from bad alike) or stays. So the state
        after k is the one set at the last message m <= k where the tests agreed (or the
        block's first state), flipped once per flip since m: a scan done with cumulative sums."""
        b = self.burst
        assert b is not None
        to_bad = u_step < b["p_good_to_bad"]
        stays_bad = u_step >= b["p_bad_to_good"]
        set_here = to_bad == stays_bad
        flips = np.cumsum(to_bad & ~stays_bad)
        last_set = np.maximum.accumulate(np.where(set_here, np.arange(len(u_step)), -1))
        was_set = last_set >= 0
        start = np.where(was_set, to_bad[last_set], self.bad)
        since = flips - np.where(was_set, flips[last_set], 0)
        after = start ^ (since % 2 == 1)  # the state after each message
        before = np.concatenate(([self.bad], after[:-1]))
        self.bad = bool(after[-1])
        return before

    def lookahead(self) -> int:
        """The smallest delay in ticks any message can have (what PDES calls lookahead)."""
        return 0 if self.perfect else self._fixed_delay


def held_seqs(fates: np.ndarray, period: int, ticks: int) -> np.ndarray:
    """The seq a lockstep receiver holds at each tick 0 .. ticks-1 by its link's fates
    (``fates[seq]``: delay in ticks, -1 dropped; LinkModel.schedule): the freshest message
    whose delivery tick seq * period + delay is at or before the tick, -1 before the first.
    A running maximum over a scatter of the schedule."""
    best = np.full(ticks, -1, dtype=np.int64)
    seqs = np.nonzero(fates >= 0)[0]
    due = seqs * period + fates[seqs]
    ok = due < ticks
    np.maximum.at(best, due[ok], seqs[ok])
    return np.maximum.accumulate(best)


@dataclass
class LinkStats:
    """What a receiver saw. The ages of the held message (in ticks, one per take) are kept as a
    histogram, so that a long run's statistics take constant memory."""

    sent: int = 0
    dropped: int = 0
    delivered: int = 0
    age_counts: dict[int, int] = field(default_factory=dict)
    last_age: int | None = None
    n_ages: int = 0

    @classmethod
    def from_schedule(cls, held: np.ndarray, fates: np.ndarray, period: int,
                      takes: np.ndarray) -> LinkStats:
        """What a lockstep Receiver counts after take() at each tick of ``takes`` (increasing),
        from its link's fates (``fates[seq]``: delay in ticks, -1 dropped; LinkModel.schedule)
        and the seq it holds at every tick (``held[j]``, -1 before the first): how the batch
        engine, which computes both as arrays, reports its links."""
        last = int(takes[-1])
        n = last // period + 1  # the messages sent by the last take
        f = fates[:n]
        sent_ticks = np.arange(n) * period
        stats = cls(sent=n, dropped=int(np.sum(f < 0)),
                    delivered=int(np.sum((f >= 0) & (sent_ticks + f <= last))))
        h = held[takes]
        have = h >= 0
        stats.add_ages(takes[have] - h[have] * period)
        return stats

    def add_age(self, age: int) -> None:
        self.age_counts[age] = self.age_counts.get(age, 0) + 1
        self.last_age = age
        self.n_ages += 1

    def add_ages(self, ages: np.ndarray) -> None:
        if len(ages):
            for age, count in zip(*np.unique(ages, return_counts=True)):
                self.age_counts[int(age)] = self.age_counts.get(int(age), 0) + int(count)
            self.last_age = int(ages[-1])
            self.n_ages += len(ages)

    #: what reached the receiver over the real transport (realtime: Arrivals), or None
    arrivals: Arrivals | None = None

    def arrived(self, seq: int, age: float, late_after: float) -> None:
        """Message ``seq`` came over the real transport ``age`` s after it was sent."""
        if self.arrivals is None:
            self.arrivals = Arrivals(late_after)
        self.arrivals.add(seq, age)

    def summary(self, dt: float) -> dict:
        out: dict[str, Any] = {"sent": self.sent, "dropped": self.dropped,
                               "delivered": self.delivered}
        if self.age_counts:
            ticks = np.fromiter(self.age_counts.keys(), dtype=float)
            counts = np.fromiter(self.age_counts.values(), dtype=np.int64)
            out["age_s"] = named(ticks * dt, counts=counts)
            out["age_s"]["max"] = float((ticks[counts > 0] * dt).max())
        if self.arrivals is not None:
            out["arrival"] = self.arrivals.summary()
        return out


_MISSING = object()


class Receiver:
    """The receiving end of one link: it buffers what arrives and holds the freshest message.

    ``period``: ticks between two sends; ``push(seq, payload)``: a message has arrived;
    ``waiting_for(j)``: in lockstep, the seq that must arrive before tick j can be served (None
    if nothing is missing); ``take(j)``: the payload held at tick j (None before the first).
    """

    def __init__(self, model: LinkModel, period: int):
        self.model = model
        self.period = period
        self.stats = LinkStats()
        # A perfect link (no latency, jitter or loss) delivers message seq at tick seq *
        # period: _advance() counts that without drawing fates or scheduling.
        self._perfect = model.perfect
        self._scheduled: list[tuple[int, int]] = []  # heap of (deliver tick, seq) not due
        self._next_seq = 0  # the first seq not yet scheduled
        self._due_seq = -1  # the freshest seq whose delivery tick has come
        self._held_seq = -1
        self._held: Any = None
        self._buffer: dict[int, Any] = {}
        # The seqs of _buffer as a heap, once it holds two or more (empty while it holds at most
        # one, as it does in a lockstep run whose messages arrive before they are due, one at a
        # time): take() drops the superseded ones from the lowest up, not by a scan of the
        # buffer, which holds a whole run of messages sent ahead when a latency is longer
        # than the run.
        self._buffered: list[int] = []
        self.lost = False  # the sender is gone: never wait, serve ``_lost_value``
        self._lost_value: Any = None
        # Best effort: never wait, hold the freshest message pushed (a link whose past
        # messages are gone for good, e.g. after its sender or this receiver restarted).
        self.eager = False
        self._floor = 0  # messages below this seq are never waited for (they are gone)
        # The tick of the last waiting_for() call if it found nothing missing, else -1: only
        # arrivals can happen between it and take() (in lockstep, right after it), and they
        # cannot change that, so take() of that tick need not look again.
        self._complete_at = -1

    def restore(self) -> None:
        """The sender is back (after lose()): serve its messages again."""
        self.lost = False
        self._lost_value = None
        self._complete_at = -1  # it may be waited for again

    def skip_before(self, seq: int) -> None:
        """Never wait for messages below ``seq`` (a receiver that started late)."""
        self._floor = seq

    @property
    def newest_seq(self) -> int:
        """The highest seq that has arrived (held or buffered), -1 before the first."""
        return max(self._held_seq, max(self._buffer, default=-1))

    def lose(self, replacement: Any = None) -> None:
        """The sender died: from now on never wait for it, and serve ``replacement`` (None: keep
        serving the last message held)."""
        self.lost = True
        self._lost_value = replacement if replacement is not None else self._held

    def push(self, seq: int, payload: Any) -> None:
        if self.eager and seq > self._held_seq and seq not in self._buffer:
            # no schedule to count from: what arrives was sent, and is delivered (once: a
            # copy, network.resend_after, is not counted again)
            self.stats.sent += 1
            self.stats.delivered += 1
        if seq > self._held_seq:
            buffer = self._buffer
            if buffer and seq not in buffer:  # a second one: from now on, order them
                order = self._buffered
                if not order:
                    order.extend(buffer)
                heapq.heappush(order, seq)
            buffer[seq] = payload

    def _advance(self, j: int) -> None:
        if self._perfect:  # every message is delivered in the tick it is sent
            last = j // self.period
            if last >= self._next_seq:
                count = last - self._next_seq + 1
                self.stats.sent += count
                self.stats.delivered += count
                self._next_seq = last + 1
                if last > self._due_seq:
                    self._due_seq = last
            return
        while self._next_seq * self.period <= j:
            seq = self._next_seq
            self._next_seq += 1
            self.stats.sent += 1
            delay = self.model.fate(seq)
            if delay is None:
                self.stats.dropped += 1
            else:
                heapq.heappush(self._scheduled, (seq * self.period + delay, seq))
        scheduled = self._scheduled  # a heap: the next delivery first (a latency longer than
        while scheduled and scheduled[0][0] <= j:  # the run keeps every message here)
            _, seq = heapq.heappop(scheduled)
            self.stats.delivered += 1
            if seq > self._due_seq:
                self._due_seq = seq

    @property
    def held_seq(self) -> int:
        """The seq of the message held now (-1 before the first)."""
        return self._held_seq

    def has(self, seq: int) -> bool:
        """Whether message ``seq`` has arrived (held, buffered, or superseded by a later one)."""
        return self._held_seq >= seq or seq in self._buffer

    def waiting_for(self, j: int) -> int | None:
        if self.lost or self.eager:
            return None
        if not (self._perfect and j // self.period < self._next_seq):  # else nothing is new
            self._advance(j)
        due = self._due_seq
        if due > self._held_seq and due not in self._buffer and due >= self._floor:
            self._complete_at = -1
            return due
        self._complete_at = j
        return None

    def take(self, j: int) -> Any:
        if self.lost:
            return self._lost_value
        if self.eager:
            if self._buffer:
                self._due_seq = max(self._due_seq, max(self._buffer))
        elif j != self._complete_at and self.waiting_for(j) is not None:
            raise RuntimeError(f"message {self._due_seq} due at tick {j} has not arrived")
        due = self._due_seq
        if due > self._held_seq:
            buffer = self._buffer
            held = buffer.pop(due, _MISSING)
            if held is not _MISSING:
                self._held_seq, self._held = due, held
                order = self._buffered  # drop what was superseded while it waited (if
                while order and order[0] <= due:  # empty, the buffer held only `due`)
                    buffer.pop(heapq.heappop(order), None)
        if self._held_seq >= 0:
            self.stats.add_age(j - self._held_seq * self.period)
        return self._held

    def take_arrived(self, now: float) -> Any:
        """Realtime: hold the freshest message that has really arrived and whose emulated delay
        has elapsed by run time ``now`` [s], counted from the time it was sent (its ``t``).
        Dropped messages are discarded; statistics count real arrivals."""
        if self.lost:
            return self._lost_value
        dt = self.model.dt
        best = self._held_seq
        for seq, payload in self._buffer.items():
            if seq <= best:
                continue
            delay = self.model.fate(seq)
            if delay is not None and payload.t + delay * dt <= now + 1e-9:
                best = seq
        if best > self._held_seq:
            self._held_seq, self._held = best, self._buffer[best]
            self.stats.delivered += 1
            for seq in [s for s in self._buffer if s <= best]:
                del self._buffer[seq]
        if self._held is not None:
            self.stats.add_age(int(round((now - self._held.t) / dt)))
        return self._held

    def push_arrived(self, seq: int, payload: Any) -> None:
        """Realtime: a message has really arrived; emulated drops are decided here."""
        self.stats.sent += 1
        if seq <= self._held_seq:
            return  # superseded: a fresher message is held already
        if self.model.fate(seq) is None:
            self.stats.dropped += 1
        else:
            self._buffer[seq] = payload

    def due_at(self, j: int) -> int:
        """Lockstep: the seq of the freshest message delivered by tick j per the schedule (-1
        if none), whether or not it has arrived; computed without changing this receiver."""
        return int(held_seqs(self.model.schedule(j // self.period + 1), self.period, j + 1)[j])

    def next_due(self) -> float | None:
        """Realtime: the run time at which the earliest buffered message becomes usable."""
        dt = self.model.dt
        times = [p.t + (self.model.fate(s) or 0) * dt for s, p in self._buffer.items()]
        return min(times) if times else None
