"""Recording: frames into arrays, and the files every run leaves.

A run directory holds ``config.toml`` (resolved), ``trajectory.npz``, ``summary.json`` and the
figures. The recorder process appends every Frames message to ``frames.msgpack`` as it arrives
(flushed), so an interrupted run still leaves a readable trajectory up to its last tick:
:func:`read_journal` turns it back into arrays.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from swarm import config as config_mod
from swarm.messages import MAX_MESSAGE_BYTES, Frame, Frames, WireError, decode
from swarm.metrics import edge_gaps, summarize
from swarm.scenario import Scenario

JOURNAL = "frames.msgpack"


class Recorder:
    """Frames into (T, N, 3) arrays, in tick order (a repeated or out-of-range tick is ignored)."""

    def __init__(self, scenario: Scenario):
        self.s = scenario
        t, n = scenario.ticks, scenario.n
        self.t = np.zeros(t)
        self.p = np.zeros((t, n, 3))
        self.v = np.zeros((t, n, 3))
        self.u = np.zeros((t, n, 3))
        self.seen = np.zeros(t, dtype=bool)
        self.count = 0

    def add(self, frame: Frame) -> None:
        k = frame.tick
        if not 0 <= k < self.s.ticks or self.seen[k]:
            return
        n = self.s.n
        self.t[k] = frame.t
        self.p[k] = np.reshape(frame.p, (n, 3))
        self.v[k] = np.reshape(frame.v, (n, 3))
        self.u[k] = np.reshape(frame.u, (n, 3))
        self.seen[k] = True
        self.count += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded ticks (a prefix if the run was cut short), with derived d, phi, p*."""
        upto = int(np.argmin(self.seen)) if not self.seen.all() else self.s.ticks
        t, p, v, u = self.t[:upto], self.p[:upto], self.v[:upto], self.u[:upto]
        r = self.s.cfg["controller"]["r"]
        d, phi = edge_gaps(p, v, self.s.parent, r)
        return {"t": t, "p": p, "v": v, "u": u, "d": d, "phi": phi,
                "p_star": self.s.formation.desired_positions(t),
                "parent": self.s.parent, "r": np.array(r)}

    def finish(self, out: Path, extra: dict[str, Any]) -> dict:
        """Write trajectory.npz and summary.json; returns the summary."""
        arrays = self.arrays()
        np.savez_compressed(out / "trajectory.npz", **arrays)
        summary: dict[str, Any] = {"ticks": int(len(arrays["t"])),
                                   "ticks_expected": self.s.ticks}
        if len(arrays["t"]):
            summary.update(summarize(self.s, arrays["t"], arrays["p"], arrays["v"],
                                     arrays["u"], arrays["d"], arrays["p_star"]))
        summary.update(extra)
        summary["config"] = self.s.cfg
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json))
        return summary


def _json(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x).__name__)


def write_config(out: Path, cfg: dict) -> None:
    (out / "config.toml").write_text(config_mod.dumps(cfg))


def read_journal(path: Path, scenario: Scenario, buffer_bytes: int = 2 * MAX_MESSAGE_BYTES
                 ) -> Recorder:
    """Rebuild a Recorder from frames.msgpack, streamed (a long run's journal is hundreds of
    MB; ``buffer_bytes`` bounds what is held at once, at least one record); a torn last record
    (a crash mid-write) is ignored."""
    rec = Recorder(scenario)
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=buffer_bytes,
                                    read_size=min(buffer_bytes, 1 << 20))
        for body in unpacker:
            try:
                for frame in decode(msgpack.packb(body), Frames).split():
                    rec.add(frame)
            except WireError:
                break
    return rec


# ---- the recorder process ---------------------------------------------------------------------


def main(cfg: dict, run_id: str, out: Path, listen: list[str], connect: list[str],
         holder: list, wire_timeout: float = 60.0) -> dict:
    """Append every frame the world publishes to out/frames.msgpack as it arrives, out of the
    world's hot loop; the supervisor turns the journal into trajectory.npz at the end."""
    from swarm import keys, security
    from swarm.bus.zenoh_bus import ZenohBus
    from swarm.node import POLL, Node, Stop

    scenario = Scenario.from_config(cfg)
    ticks, n = scenario.ticks, scenario.n
    settings = security.zenoh_settings(cfg, "recorder", 0)
    with ZenohBus(listen=listen, connect=connect, extra=settings) as bus, \
            open(out / JOURNAL, "ab") as journal:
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
