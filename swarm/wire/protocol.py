"""Rules of the run protocol that every process applies alike: how far ahead a message may be,
how long presence may run ahead of data, how much history the world keeps for a rejoin."""

from __future__ import annotations

from swarm.wire.messages import WireError

#: A message more than this many periods ahead of its receiver is refused: nothing legitimate
#: runs that far ahead, and buffering it would let a flood of forged messages grow memory.
WINDOW = 1000

#: Seconds a vanished process has to show its last message before its loss is applied:
#: presence (liveliness) and data travel apart, so a process that sent its last message and
#: left can be seen leaving first.
LOSS_GRACE = 0.1

#: Control periods of measurements the world keeps (with run.restart = 'on-failure', in
#: lockstep) to send again to a restarted agent: those it missed while it was down.
HISTORY = 2048


def check_window(seq: int, tick: int, period: int, now_tick: int, realtime: bool = False
                 ) -> None:
    """Raise WireError unless seq is not absurdly far ahead and, in lockstep, tick == seq *
    period (in realtime a command's tick is when it was computed, after its measurement's)."""
    if seq < 0 or tick < 0 or (not realtime and tick != seq * period):
        raise WireError("malformed", f"seq {seq} does not match tick {tick}")
    if seq > now_tick // period + WINDOW:
        raise WireError("out_of_window", f"seq {seq} is more than {WINDOW} periods ahead")
