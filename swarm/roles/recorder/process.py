"""The recorder process of ``swarm up``: it appends every frame the world publishes to the
run's journal, out of the world's hot loop."""

from __future__ import annotations

import time
from pathlib import Path

from swarm.bus.security import zenoh_settings
from swarm.bus.zenoh_bus import ZenohBus
from swarm.files import claim
from swarm.roles.recorder.recorder import JOURNAL
from swarm.runtime.node import POLL, Node, Stop
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire import codec
from swarm.wire.codec import encode, end_tick, next_frames
from swarm.wire.messages import WireError
from swarm.wire.protocol import FLUSH_GRACE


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
        realtime = cfg["run"]["mode"] == "realtime"
        ack = None if realtime else bus.publisher(keys.ack(run_id, "recorder"))
        written = 0  # ticks journaled, or skipped (realtime drops them: counted in missing)
        missing = 0
        ended = ticks  # the world's 'end', where it ended the run before its last tick

        def take(payload: bytes) -> None:
            nonlocal written, missing, ended
            try:
                end = end_tick(payload)
                if end is not None:
                    ended = end
                    return
                frames = next_frames(payload, written, n, gaps=realtime)
                missing += frames.tick - written
                journal.write(payload)  # as it came: it was checked
                written = frames.tick + frames.count
            except WireError as err:
                node.wire_errors(err)

        def take_all(item: tuple | None) -> None:
            while item is not None and written < ended:
                if isinstance(item[1], bytes):
                    take(item[1])
                item = pending.pop(0) if pending else inbox.get_nowait()
            journal.flush()

        try:
            while written < ended:
                took = written
                take_all(pending.pop(0) if pending else inbox.get(timeout=POLL))
                if ack is not None and written > took:
                    ack(encode(codec.ack(written)))
                node.poll_control()
        except Stop:
            # stopped early: the world flushes the frames it computed, then its 'end'
            deadline = time.monotonic() + FLUSH_GRACE
            while written < ended and time.monotonic() < deadline:
                take_all(inbox.get(timeout=POLL))
        stats = {"frames_written": written - missing, "frames_missing": missing,
                 "wire_errors": node.wire_errors.counts}
        node.report("done", stats)
        return stats
