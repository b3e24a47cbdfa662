"""The monitor process of ``swarm up``: a MonitorRole on a Zenoh session, checking every frame
the world publishes as it arrives, publishing alerts and showing a live view."""

from __future__ import annotations

import json
import sys
import time

from swarm.bus.security import zenoh_settings
from swarm.bus.zenoh_bus import ZenohBus
from swarm.roles.monitor.monitor import MonitorRole
from swarm.safety import Alert
from swarm.runtime.node import POLL, Node, Stop
from swarm.scenario import Scenario
from swarm.wire import codec, keys
from swarm.wire.protocol import FLUSH_GRACE
from swarm.wire.codec import encode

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
    return (f"[monitor] ALERT t={alert.t:.3f} s pair {a}-{b} (not neighbours) inside r: "
            f"dist - r = {alert.value:.4f} m")


def main(cfg: dict, run_id: str, listen: list[str], connect: list[str], holder: list,
         live: bool = False, wire_timeout: float = 60.0) -> dict:
    """Check every frame until the run's last tick or a stop; returns the verdict (partial if
    the run is stopped early)."""
    scenario = Scenario.from_config(cfg)
    with ZenohBus(listen=listen, connect=connect,
                  extra=zenoh_settings(cfg, "monitor", 0)) as bus:
        node = Node(bus, run_id, "monitor", 0, cfg)
        holder.append(node)
        inbox = bus.inbox([keys.frame(run_id), keys.report(run_id, "agent", "*")])
        pub_alert = bus.publisher(keys.alerts(run_id))

        def on_alert(alert: Alert) -> None:
            pub_alert(json.dumps(alert.as_dict()).encode())
            print(describe(alert), file=sys.stderr, flush=True)

        def on_presence(rec: dict) -> None:
            print(f"[monitor] agent {rec['agent']} is {rec['event']} (after tick "
                  f"{rec['after_tick']})", file=sys.stderr, flush=True)

        role = MonitorRole(scenario, run_id, on_alert, on_presence, node.wire_errors)
        # The agents' presence is watched from before the start, and the monitor is wired only
        # once it has seen every agent's token: a peer learns of the tokens of the peers it is
        # linked to, so an agent that died before its link to the monitor was up, in the run's
        # first moments, would otherwise never be seen going.
        bus.watch(keys.alive(run_id, "agent", "*"), inbox)
        agents = {keys.alive(run_id, "agent", i) for i in range(1, scenario.n + 1)}
        early = node.wire(inbox, {}, {keys.frame(run_id)}, wire_timeout, alive=agents)
        view = None
        from swarm.roles.monitor.live import LiveView, progress_line

        if live and sys.stdout.isatty():
            view = LiveView(scenario, role.mon)
        progress = live and view is None  # no terminal: a line every PROGRESS_PERIOD s
        stopped = None
        try:
            if view:
                view.start()
            for item in early:
                role.handle(*item)
            last_draw = last_line = time.monotonic()
            ack = None if role.realtime else bus.publisher(keys.ack(run_id, "monitor"))
            while not role.done:
                item = inbox.get(timeout=POLL)
                took = role.next_tick
                while item is not None:
                    role.handle(*item)
                    item = inbox.get_nowait()
                if ack is not None and role.next_tick > took:
                    ack(encode(codec.ack(role.next_tick)))
                role.check_suspects()
                node.poll_control()
                if view and time.monotonic() - last_draw > REDRAW_PERIOD:
                    view.update()
                    last_draw = time.monotonic()
                if progress and time.monotonic() - last_line > PROGRESS_PERIOD:
                    print(progress_line(scenario, role.mon), file=sys.stderr, flush=True)
                    last_line = time.monotonic()
        except Stop as why:
            stopped = str(why)
            # stopped early: the world flushes the frames it computed, then its 'end'
            deadline = time.monotonic() + FLUSH_GRACE
            while not role.done and time.monotonic() < deadline:
                item = inbox.get(timeout=POLL)
                while item is not None:
                    role.handle(*item)
                    item = inbox.get_nowait()
        finally:
            if view:
                view.stop()
        verdict = role.live()
        if stopped:
            verdict["stopped"] = stopped
        stats = {"monitor": verdict, "wire_errors": node.wire_errors.counts}
        node.report("done", stats)
        return stats
