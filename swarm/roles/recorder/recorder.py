"""Recording: frames into arrays, and the files every run leaves.

A run directory holds ``config.toml`` (resolved), ``trajectory.npz``, ``summary.json`` and the
figures, each named in its manifest (swarm.files) before it is written. The recorder process (swarm/roles/recorder/process.py) appends every Frames message to
``frames.msgpack`` as it arrives (flushed), so an interrupted run still leaves a readable
trajectory up to its last tick: :func:`read_journal` turns it back into arrays.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from swarm import config as config_mod
from swarm.files import claim
from swarm.wire.codec import decode
from swarm.wire.messages import MAX_MESSAGE_BYTES, Frame, Frames, WireError
from swarm.metrics import edge_gaps, summarize
from swarm.scenario import Scenario

JOURNAL = "frames.msgpack"
TRAJECTORY = "trajectory.npz"
SUMMARY = "summary.json"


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

    @property
    def recorded(self) -> int:
        """How many ticks from the first are recorded without a gap (all, or the prefix that a
        run cut short left)."""
        return int(np.argmin(self.seen)) if not self.seen.all() else self.s.ticks

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded ticks (a prefix if the run was cut short), with derived d, phi, p*."""
        upto = self.recorded
        t, p, v, u = self.t[:upto], self.p[:upto], self.v[:upto], self.u[:upto]
        r = self.s.cfg["controller"]["r"]
        d, phi = edge_gaps(p, v, self.s.parent, r)
        return {"t": t, "p": p, "v": v, "u": u, "d": d, "phi": phi,
                "p_star": self.s.formation.desired_positions(t),
                "parent": self.s.parent, "r": np.array(r)}

    def finish(self, out: Path, extra: dict[str, Any]) -> dict:
        """Write trajectory.npz and summary.json; returns the summary."""
        arrays = self.arrays()
        np.savez_compressed(claim(out / TRAJECTORY), **arrays)
        summary: dict[str, Any] = {"ticks": int(len(arrays["t"])),
                                   "ticks_expected": self.s.ticks}
        if len(arrays["t"]):
            summary.update(summarize(self.s, arrays["t"], arrays["p"], arrays["v"],
                                     arrays["u"], arrays["d"], arrays["p_star"]))
        summary.update(extra)
        summary["config"] = self.s.cfg
        claim(out / SUMMARY).write_text(json.dumps(summary, indent=2, default=_json))
        return summary


def reserve(out: Path) -> None:
    """Name the files that Recorder.finish writes in ``out``'s manifest now, as the run starts
    (the folder is the run's: a file that appears under one of those names meanwhile is
    replaced at the end)."""
    for name in (TRAJECTORY, SUMMARY):
        claim(out / name)


def _json(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x).__name__)


def write_config(out: Path, cfg: dict) -> None:
    """``out/config.toml``, whole or not at all: written aside, then renamed into place (a run
    directory's config.toml is the sign that a run started there, to its user and the tests)."""
    part = claim(out / "config.toml.part")
    part.write_text(config_mod.dumps(cfg))
    part.replace(claim(out / "config.toml"))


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
