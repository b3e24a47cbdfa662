"""The viewer process of ``swarm up --view``: a ViewerRole on a Zenoh session, logging the
world's frames and the monitor's alerts to a Rerun viewer or server at a bounded rate."""

from __future__ import annotations

import os
import sys

from swarm import config as config_mod
from swarm.roles.viewer.viewer import Scene, ViewerRole, close_stream, open_stream
from swarm.runtime.process import Context, Hosting
from swarm.wire import keys


class ViewerHosting(Hosting):
    role = "viewer"

    def open(self, ctx: Context):
        assert ctx.args.view_url is not None
        rec = open_stream(ctx.args.run_id, url=ctx.args.view_url)
        scene = Scene(ctx.scenario, rec)
        scene.setup(config_mod.dumps(ctx.cfg))
        role = ViewerRole(ctx.scenario, ctx.bus, ctx.args.run_id, scene, ctx.node.wire_errors,
                          acks=True)
        return role, {}, {keys.frame(ctx.args.run_id)}, set()

    def run(self, ctx: Context, role: ViewerRole) -> dict:
        started = os.times()
        try:
            stats = super().run(ctx, role)
        finally:
            lost = close_stream(role.scene.rec)
        view = stats["view"]
        if "stopped" in stats:
            view["stopped"] = stats.pop("stopped")
        if lost:
            print(f"[viewer] the Rerun viewer went away: {lost}", file=sys.stderr, flush=True)
            view["sink_error"] = lost
        times = os.times()
        # this process's CPU time in all, and from the start of the run on
        view["cpu_s"] = round(times.user + times.system, 3)
        view["cpu_run_s"] = round(times.user + times.system - started.user - started.system, 3)
        return stats


HOSTING = ViewerHosting()
