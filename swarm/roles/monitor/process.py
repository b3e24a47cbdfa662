"""The monitor process of ``swarm up``: a MonitorRole on a Zenoh session, checking every frame
the world publishes as it arrives, publishing alerts and showing a live view."""

from __future__ import annotations

import sys
import time

from swarm.roles.monitor.monitor import MonitorRole
from swarm.runtime import drive
from swarm.runtime.process import Context, Hosting
from swarm.safety import Alert
from swarm.wire import keys

#: Seconds between two redraws of the live view.
REDRAW_PERIOD = 0.25
#: Seconds between two progress lines on stderr, where stdout is not a terminal.
PROGRESS_PERIOD = 5.0


def describe(alert: Alert) -> str:
    """One line for an alert, as the monitor prints it: an edge's collision (d_i <= 0, what
    the paper guarantees against) and two agents that are not neighbours inside r (which it
    does not cover) are named apart."""
    a, b = alert.ids
    if alert.kind == "edge":
        return (f"[monitor] ALERT t={alert.t:.3f} s edge {a}-{b} collision: "
                f"d = {alert.value:.4f} m")
    # (under 80 columns: dist - r < 0, said as how far inside r)
    return (f"[monitor] ALERT t={alert.t:.3f} s pair {a}-{b}, not neighbours, inside r by "
            f"{-alert.value:.4f} m")


class MonitorHosting(Hosting):
    """The monitor in a process of its own: alerts and presence on stderr, and the live view
    (a terminal) or a progress line every PROGRESS_PERIOD s (no terminal)."""

    role = "monitor"

    def open(self, ctx: Context):
        def on_alert(alert: Alert) -> None:
            print(describe(alert), file=sys.stderr, flush=True)

        def on_presence(rec: dict) -> None:
            print(f"[monitor] agent {rec['agent']} is {rec['event']} (after tick "
                  f"{rec['after_tick']})", file=sys.stderr, flush=True)

        role = MonitorRole(ctx.scenario, ctx.bus, ctx.args.run_id, on_alert, on_presence,
                           ctx.node.wire_errors, acks=True)
        # Wired only once it has seen every agent's token: a peer learns of the tokens of the
        # peers it is linked to, so an agent that died before its link to the monitor was up
        # would otherwise never be seen going.
        agents = {keys.alive(ctx.args.run_id, "agent", i) for i in range(1, ctx.scenario.n + 1)}
        return role, {}, {keys.frame(ctx.args.run_id)}, agents

    def run(self, ctx: Context, role: MonitorRole) -> dict:
        from swarm.roles.monitor.live import LiveView, progress_line

        live = ctx.args.live
        view = LiveView(ctx.scenario, role.mon) if live and sys.stdout.isatty() else None
        progress = live and view is None
        last = {"draw": time.monotonic(), "line": time.monotonic()}

        def on_turn() -> None:
            now = time.monotonic()
            if view and now - last["draw"] > REDRAW_PERIOD:
                view.update()
                last["draw"] = now
            if progress and now - last["line"] > PROGRESS_PERIOD:
                print(progress_line(ctx.scenario, role.mon), file=sys.stderr, flush=True)
                last["line"] = now

        if view:
            view.start()
        try:
            stopped = drive.consume(ctx.node, role, on_turn)
        finally:
            if view:
                view.stop()
        stats = role.stats()
        if stopped:
            stats["monitor"]["stopped"] = stopped
        return stats


HOSTING = MonitorHosting()
