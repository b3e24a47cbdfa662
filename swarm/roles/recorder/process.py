"""The recorder process of ``swarm up``: a RecorderRole appending every frame the world
publishes to the run's journal (Journal), out of the world's hot loop."""

from __future__ import annotations

from swarm.roles.recorder.recorder import Journal, RecorderRole
from swarm.runtime.process import Context, Hosting
from swarm.wire import keys


class RecorderHosting(Hosting):
    role = "recorder"

    def open(self, ctx: Context):
        assert ctx.args.out is not None
        role = RecorderRole(ctx.scenario, ctx.bus, ctx.args.run_id, Journal(ctx.args.out),
                            ctx.node.wire_errors, acks=True)
        return role, {}, {keys.frame(ctx.args.run_id)}, set()

    def run(self, ctx: Context, role: RecorderRole) -> dict:
        try:
            return super().run(ctx, role)
        finally:
            role.sink.close()


HOSTING = RecorderHosting()
