"""The exceptions that cross layers."""

from __future__ import annotations


class RunFailure(RuntimeError):
    """An expected way for a run to fail (not a bug): reported in one line, no traceback."""

    #: summary.json as written with what was recorded, where the engine got that far
    summary: dict | None = None


class RunInterrupted(KeyboardInterrupt):
    """A run cut short by an interrupt (Ctrl-C, or SIGTERM where it is made one) after what it
    had recorded was written: ``summary`` is its summary.json, ``signum`` the signal's number
    where the run noted it (None: a KeyboardInterrupt)."""

    def __init__(self, summary: dict, signum: int | None = None):
        super().__init__("interrupted")
        self.summary = summary
        self.signum = signum


#: What stopped being finite, in the order a tick meets them (ties between records of one tick
#: are broken in this order, then by agent id).
QUANTITIES = ("measurement", "command", "position", "velocity")


class Diverged(Exception):
    """A state, measurement or command stopped being finite: the run's verdict 'diverged'
    (swarm.safety), not a failure. ``record``: {agent, tick, t, quantity}; the ticks from
    ``tick`` on are not recorded."""

    def __init__(self, agent: int, tick: int, t: float, quantity: str):
        super().__init__(f"{quantity} of agent {agent} not finite at tick {tick}")
        self.record = {"agent": int(agent), "tick": int(tick), "t": float(t),
                       "quantity": quantity}


def first_divergence(records: list[dict]) -> dict | None:
    """The earliest of several divergence records (tick, then QUANTITIES' order, then agent):
    every engine names the same one whatever order its processes found them in."""
    if not records:
        return None
    return min(records, key=lambda r: (r["tick"], QUANTITIES.index(r["quantity"]), r["agent"]))
