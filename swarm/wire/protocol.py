"""Rules of the run protocol that every process applies alike: how far ahead a message may be,
how long presence may run ahead of data, how much history the world keeps for a rejoin."""

from __future__ import annotations

import math

from swarm.wire.messages import WireError

#: Periods of slack, beyond what the links' delays allow, that a message may run ahead of its
#: receiver (see horizon()).
WINDOW = 1000

#: Means of an exponential jitter counted as its bound: the chance of a longer one is e^-50.
EXPONENTIAL_TAIL = 50.0

#: Seconds a vanished process has to show its last message before its loss is applied:
#: presence (liveliness) and data travel apart, so a process that sent its last message and
#: left can be seen leaving first.
LOSS_GRACE = 0.1

#: Control periods of measurements the world keeps (with run.restart = 'on-failure', in
#: lockstep) to send again to a restarted agent: those it missed while it was down.
HISTORY = 2048


#: Bytes of frames the lockstep world may have sent that a frame consumer has not taken: kept
#: well inside what the kernel's socket buffers and Zenoh's queues hold, so that the world's
#: blocking put never waits (a put blocked for 5 s makes Zenoh close the link and lose what
#: it held), and a consumer that stalls, however long, only holds the run back.
FRAME_WINDOW_BYTES = 1 << 20

#: Seconds a frame consumer still takes frames after a stop, until the world's 'end' (the world
#: flushes what it computed before it leaves, so a run stopped early keeps every tick it made);
#: within the supervisor's grace before SIGTERM (3 s).
FLUSH_GRACE = 1.5

#: Who takes the world's frames and so paces a lockstep run (a viewer, when there is one, too).
FRAME_CONSUMERS = ("monitor", "recorder")


def frame_window(n: int) -> int:
    """Ticks of frames of n agents in FRAME_WINDOW_BYTES (a frame is 1 + 9 n float64 of about
    9 bytes each on the wire), at least 128 (four batches of 32)."""
    return max(128, FRAME_WINDOW_BYTES // (9 * (1 + 9 * n)))


def horizon(delays: list[float], control_dt: float) -> int:
    """How many control periods a legitimate message may run ahead of its receiver: in lockstep
    a process runs ahead of another by at most the delays of the links between them, so the sum
    of the longest delay [s] of each link class, in periods, plus WINDOW of slack. Anything
    further ahead is refused: buffering it would let a flood of forged messages grow memory."""
    return WINDOW + math.ceil(sum(delays) / control_dt)


def longest_delay(latency: float, jitter: float, jitter_dist: str) -> float:
    """The longest delay [s] a link's schedule can give a message (an exponential jitter's
    tail cut at EXPONENTIAL_TAIL means)."""
    return latency + jitter * (EXPONENTIAL_TAIL if jitter_dist == "exponential" else 1.0)


def check_window(seq: int, tick: int, period: int, now_tick: int, horizon: int,
                 last_seq: int, realtime: bool = False) -> None:
    """Raise WireError unless message seq lies within the run (0 .. last_seq), is at most
    ``horizon`` periods ahead of the receiver's tick ``now_tick``, and, in lockstep, has tick ==
    seq * period (in realtime a command's tick is when it was computed, after its
    measurement's)."""
    if seq < 0 or tick < 0 or (not realtime and tick != seq * period):
        raise WireError("malformed", f"seq {seq} does not match tick {tick}")
    if seq > last_seq:
        raise WireError("out_of_window", f"seq {seq} is past the run's last, {last_seq}")
    if seq > now_tick // period + horizon:
        raise WireError("out_of_window", f"seq {seq} is more than {horizon} periods ahead")
