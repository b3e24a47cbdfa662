"""The viewer process of ``swarm up --view``: a ViewerRole on a Zenoh session, logging the
world's frames and the monitor's alerts to a Rerun viewer or server at a bounded rate."""

from __future__ import annotations

import os
import sys

from swarm import config as config_mod
from swarm.bus.security import zenoh_settings
from swarm.bus.zenoh_bus import ZenohBus
from swarm.roles.viewer.viewer import Scene, ViewerRole, close_stream, open_stream
from swarm.runtime.node import POLL, Node, Stop
from swarm.scenario import Scenario
from swarm.wire import codec, keys
from swarm.wire.codec import encode


def main(cfg: dict, run_id: str, listen: list[str], connect: list[str], holder: list,
         url: str, wire_timeout: float = 60.0) -> dict:
    """Stream the run to the Rerun gRPC proxy at ``url`` until its last tick or a stop;
    returns what was logged and dropped."""
    scenario = Scenario.from_config(cfg)
    rec = open_stream(run_id, url=url)
    stopped = None
    with ZenohBus(listen=listen, connect=connect,
                  extra=zenoh_settings(cfg, "viewer", 0)) as bus:
        node = Node(bus, run_id, "viewer", 0, cfg)
        holder.append(node)
        inbox = bus.inbox([keys.frame(run_id), keys.alerts(run_id)])
        scene = Scene(scenario, rec)
        scene.setup(config_mod.dumps(cfg))
        role = ViewerRole(scenario, run_id, scene, node.wire_errors)
        early = node.wire(inbox, {}, {keys.frame(run_id)}, wire_timeout)
        started = os.times()
        try:
            for item in early:
                role.handle(*item)
            ack = None if role.realtime else bus.publisher(keys.ack(run_id, "viewer"))
            while not role.done:
                # block only when nothing is left to log: frames first, then one sample
                item = inbox.get_nowait() if role.pending else inbox.get(timeout=POLL)
                took = role.ticks_seen
                while item is not None:
                    role.handle(*item)
                    item = inbox.get_nowait()
                if ack is not None and role.ticks_seen > took:
                    ack(encode(codec.ack(role.ticks_seen)))
                role.pump()
                node.poll_control()
        except Stop as why:
            stopped = str(why)
        lost = close_stream(rec)
        if lost:
            print(f"[viewer] the Rerun viewer went away: {lost}", file=sys.stderr, flush=True)
        stats = role.stats()
        if lost:
            stats["sink_error"] = lost
        times = os.times()
        # this process's CPU time in all, and from the start of the run on
        stats["cpu_s"] = round(times.user + times.system, 3)
        stats["cpu_run_s"] = round(times.user + times.system - started.user - started.system, 3)
        if stopped:
            stats["stopped"] = stopped
        report = {"view": stats, "wire_errors": node.wire_errors.counts}
        node.report("done", report)
        return report
