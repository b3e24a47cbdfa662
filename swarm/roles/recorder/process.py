"""The recorder process of ``swarm up``: it appends every frame the world publishes to the
run's journal, out of the world's hot loop."""

from __future__ import annotations

from pathlib import Path

from swarm.bus.security import zenoh_settings
from swarm.bus.zenoh_bus import ZenohBus
from swarm.files import claim
from swarm.roles.recorder.recorder import JOURNAL
from swarm.runtime.node import POLL, Node, Stop
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import decode
from swarm.wire.messages import Frames, WireError


def main(cfg: dict, run_id: str, out: Path, listen: list[str], connect: list[str],
         holder: list, wire_timeout: float = 60.0) -> dict:
    """Append every frame the world publishes to out/frames.msgpack as it arrives, out of the
    world's hot loop; the supervisor turns the journal into trajectory.npz at the end."""
    scenario = Scenario.from_config(cfg)
    ticks, n = scenario.ticks, scenario.n
    settings = zenoh_settings(cfg, "recorder", 0)
    with ZenohBus(listen=listen, connect=connect, extra=settings) as bus, \
            open(claim(out / JOURNAL), "ab") as journal:
        node = Node(bus, run_id, "recorder", 0, cfg)
        holder.append(node)
        inbox = bus.inbox([keys.frame(run_id)])
        pending = node.wire(inbox, {}, {keys.frame(run_id)}, wire_timeout)
        written = 0  # ticks journaled; they come in order, so a count is the whole record
        try:
            while written < ticks:
                item = pending.pop(0) if pending else inbox.get(timeout=POLL)
                while item is not None:
                    _, payload = item
                    if isinstance(payload, bytes):
                        try:
                            frames = decode(payload, Frames)
                            width = frames.check()  # sizes only: journaled as they came
                        except WireError as err:
                            node.wire_errors(err)
                        else:
                            if frames.tick != written or width != 3 * n:
                                # the world sends every tick once, in order, N agents wide
                                node.wire_errors(WireError("out_of_order", f"frames from tick "
                                                           f"{frames.tick}"))
                            else:
                                journal.write(payload)
                                written += frames.count
                    item = pending.pop(0) if pending else inbox.get_nowait()
                journal.flush()
                node.poll_control()
        except Stop:
            pass
        stats = {"frames_written": written, "wire_errors": node.wire_errors.counts}
        node.report("done", stats)
        return stats
