"""What the real transport did to a link's messages, in realtime: each one's age on arrival or
its absence at the receiver (:class:`Arrivals`), what the sender put on the link
(:class:`Sent`), and the two joined (:func:`lost_in_transit`): of the messages sent, the share
the transport lost, apart from those never sent (a realtime agent answers only the freshest
measurement, so it sends no command for one it skipped)."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from swarm.quantiles import named


class Arrivals:
    """Each message as the real transport brought it (realtime): its age on arrival (the
    receiver's run clock minus the sender's time stamp, before any emulated delay), or never.
    A message is late when it arrives more than ``late_after`` s after it was sent (one
    control period: its successor was already on its way). Messages are resolved in seq
    order, a seq not there WINDOW messages after a newer one counting as missing (lost on the
    way, or never sent: a realtime agent sends no command for a measurement it skipped), so
    that a long run's record takes constant memory (ages in a histogram of 0.1 ms bins)."""

    WINDOW = 256
    BIN = 1e-4  # s

    def __init__(self, late_after: float):
        self.late_after = late_after
        self.bins: dict[int, int] = {}
        self.late: dict[int, bool] = {}  # seq -> late, of the unresolved messages that came
        self.next = 0  # the oldest unresolved seq
        self.newest = -1
        self.arrived = self.missing = self.run = self.longest = 0
        self.max_age = 0.0

    def add(self, seq: int, age: float) -> None:
        """Message ``seq`` arrived ``age`` s after it was sent (a repeat is ignored)."""
        if seq < self.next or seq in self.late:
            return
        age = max(age, 0.0)  # (two processes' clocks: never below 0)
        self.late[seq] = age > self.late_after
        self.arrived += 1
        self.max_age = max(self.max_age, age)
        b = int(age / self.BIN)
        self.bins[b] = self.bins.get(b, 0) + 1
        self.newest = max(self.newest, seq)
        self._resolve(self.newest - self.WINDOW)

    def _resolve(self, upto: int) -> None:
        while self.next <= upto:
            late = self.late.pop(self.next, None)
            if late is None:
                self.missing += 1
            bad = late is None or late
            self.run = self.run + 1 if bad else 0
            self.longest = max(self.longest, self.run)
            self.next += 1

    def summary(self, sent: int | None = None) -> dict:
        """p50, p90, p99 and max of the ages [s], the fraction of seqs missing and the longest
        run of late or missing messages, up to seq ``sent`` - 1 (default: the newest seen)."""
        self._resolve((self.newest if sent is None else sent - 1))
        out: dict[str, Any] = {"received": self.arrived, "newest_seq": self.newest,
                               "missing": self.missing,
                               "missing_fraction": self.missing / self.next if self.next
                               else 0.0,
                               "longest_late_or_missing": self.longest,
                               "late_after_s": self.late_after}
        if self.bins:
            keys = np.fromiter(self.bins.keys(), dtype=float)
            out["age_s"] = named((keys + 0.5) * self.BIN,
                                 counts=np.fromiter(self.bins.values(), dtype=np.int64))
            out["age_s"]["max"] = self.max_age
        return out


class Sent:
    """The messages a sender put on one link (realtime): how many, and the seqs of the last
    TAIL (in increasing order), which may still have been in flight when the receiver
    ended."""

    TAIL = 512

    def __init__(self) -> None:
        self.count = 0
        self.last: deque[int] = deque(maxlen=self.TAIL)

    def add(self, seq: int) -> None:
        self.count += 1
        self.last.append(seq)

    def summary(self) -> dict:
        return {"count": self.count, "last_seqs": list(self.last)}


def lost_in_transit(arrival: dict, sent: dict) -> dict:
    """``arrival`` (Arrivals.summary) with what its sender said it sent (Sent.summary):
    ``sender_sent``, the messages sent up to the newest seq the receiver saw (later ones were
    in flight when it ended), and ``lost_fraction``, the share of those that never came. Both
    None where that cannot be told: nothing sent up to there, more in flight than the last
    Sent.TAIL, or more received than sent (the two counts are not of the same messages)."""
    received, newest = arrival.get("received"), arrival.get("newest_seq")
    unknown = {**arrival, "sender_sent": None, "lost_fraction": None}
    if type(received) is not int or type(newest) is not int:
        return unknown
    last = sent["last_seqs"]
    after = sum(1 for seq in last if seq > newest)
    if after == len(last) and sent["count"] > len(last):  # the whole tail in flight
        return unknown
    upto = sent["count"] - after
    if upto <= 0 or received > upto:
        return unknown
    return {**arrival, "sender_sent": upto, "lost_fraction": (upto - received) / upto}
