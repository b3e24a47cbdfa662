"""Recording: frames into arrays, and the files every run leaves.

A run directory holds ``config.toml`` (resolved), ``trajectory.npz``, ``summary.json`` and the
figures, each named in its manifest (swarm.files) before it is written. The recorder process (swarm/roles/recorder/process.py) appends every Frames message to
``frames.msgpack`` as it arrives (flushed), so an interrupted run still leaves a readable
trajectory up to its last tick: :func:`read_journal` turns it back into arrays.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import msgpack
import numpy as np

from swarm import config as config_mod
from swarm.files import claim
from swarm.runtime.drive import Acks
from swarm.wire import keys
from swarm.wire.codec import decode, end_tick, next_frames
from swarm.wire.messages import MAX_MESSAGE_BYTES, Frame, Frames, Payload, WireError
from swarm import safety, strict_json
from swarm.metrics import edge_gaps, summarize
from swarm.scenario import Scenario

JOURNAL = "frames.msgpack"
TRAJECTORY = "trajectory.npz"
SUMMARY = "summary.json"


#: The figures of summarize() that describe the end of a run: absent from the summary of a
#: run whose record does not reach its last tick (diverged, failed, interrupted, or frames
#: lost there), where a settling time or set points would be read from where it stopped.
END_FIGURES = ("final_tracking_error", "final_tracking_error_per_agent", "settling_time",
               "set_points")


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

    def add_frames(self, frames: Frames) -> None:
        """A checked batch of frames (swarm.wire.codec.next_frames), as add() of each."""
        k, c, n = frames.tick, frames.count, self.s.n
        if 0 <= k and k + c <= self.s.ticks and not self.seen[k:k + c].any():
            self.t[k:k + c] = frames.t
            self.p[k:k + c] = np.reshape(frames.p, (c, n, 3))
            self.v[k:k + c] = np.reshape(frames.v, (c, n, 3))
            self.u[k:k + c] = np.reshape(frames.u, (c, n, 3))
            self.seen[k:k + c] = True
            self.count += c
        else:  # out of range or repeated ticks: each as add() takes it
            for frame in frames.split():
                self.add(frame)

    def take(self, payload: Payload, frames: Frames) -> None:
        """RecorderRole's sink in process: the frames into the arrays."""
        self.add_frames(frames)

    def flush(self) -> None:
        """(Nothing is buffered.)"""

    @property
    def recorded(self) -> int:
        """How many ticks from the first are recorded without a gap (all, or the prefix that a
        run cut short left)."""
        return int(np.argmin(self.seen)) if not self.seen.all() else self.s.ticks

    def arrays(self, upto: int | None = None) -> dict[str, np.ndarray]:
        """The recorded ticks before ``upto`` (all of them, a prefix if the run was cut short,
        or, in realtime, the ticks a consumer did not miss), with derived d, phi, p*."""
        if upto is None:
            upto = self.recorded
        if self.seen[:upto].all():
            t, p, v, u = self.t[:upto], self.p[:upto], self.v[:upto], self.u[:upto]
        else:  # realtime: frames the world dropped for the recorder leave gaps
            kept = np.nonzero(self.seen[:upto])[0]
            t, p, v, u = self.t[kept], self.p[kept], self.v[kept], self.u[kept]
        r = self.s.cfg["controller"]["r"]
        d, phi = edge_gaps(p, v, self.s.parent, r)
        return {"t": t, "p": p, "v": v, "u": u, "d": d, "phi": phi,
                "p_star": self.s.formation.desired_positions(t),
                "parent": self.s.parent, "r": np.array(r)}

    def _state_at(self, diverged: dict | None, state: Any) -> np.ndarray | None:
        """The positions (N, 3) at the tick where a law's measurement or command stopped
        being finite, if they are known and finite (finish()); None otherwise."""
        if diverged is None or diverged["quantity"] not in ("measurement", "command"):
            return None  # (a state that is not finite is not judged)
        k = int(diverged["tick"])
        if not 0 <= k < self.s.ticks:
            return None
        if self.seen[k]:
            at = self.p[k]
        elif state is not None:
            at = np.asarray(state, dtype=float)
            if at.shape != (self.s.n, 3):
                return None
        else:
            return None
        return at if np.all(np.isfinite(at)) else None

    def finish(self, out: Path, extra: dict[str, Any], diverged: dict | None = None,
               state: Any = None) -> dict:
        """Write trajectory.npz and summary.json; returns the summary. ``diverged``: where the
        run stopped being finite ({agent, tick, t, quantity}): the ticks from there on are not
        recorded. The verdict (swarm.safety) is the monitor's rule over the recorded ticks,
        ``complete`` when they are every tick of the run (up to the divergence), and over the
        state at the divergence where it was finite (a law's measurement or command was not):
        the frame of that tick where it was recorded (realtime), else ``state``, the
        positions there (N x 3) of a world that stopped at that tick (lockstep). A law that
        gives no number where the state collided (a log barrier at d_i < 0) is judged
        collided."""
        limit = self.s.ticks if diverged is None else int(diverged["tick"])
        with np.errstate(over="ignore", invalid="ignore"):  # finite but huge: inf figures
            arrays = self.arrays(limit)
            t, p = arrays["t"], arrays["p"]
            t_judged, p_judged = t, p
            last = self._state_at(diverged, state)
            if last is not None and len(t) == limit:
                t_judged = np.append(t, limit * self.s.dt)
                p_judged = np.concatenate([p, last[None]])
            mon = safety.check_trajectory(self.s.parent, self.s.cfg["controller"]["r"],
                                          t_judged, p_judged)
        np.savez_compressed(claim(out / TRAJECTORY), **arrays)
        seen = (extra.get("monitor") or {}).get("first_edge_alert")
        live = bool(seen) and 0 <= seen.get("tick", -1) < limit
        summary: dict[str, Any] = {"ticks": int(len(t)), "ticks_expected": self.s.ticks}
        summary.update(safety.verdict(mon, len(t) == limit, diverged, live))
        # the last tick whose state was judged (-1: none): a diverged run's is the divergence's
        # where that state was finite, the one before otherwise
        summary["last_tick_judged"] = (int(round(t_judged[-1] / self.s.dt)) if len(t_judged)
                                       else -1)
        if len(t):
            with np.errstate(over="ignore", invalid="ignore"):
                figures = summarize(self.s, t, p, arrays["u"], arrays["p_star"])
            ended = (diverged is None and not extra.get("failure")
                     and not extra.get("interrupted")
                     and int(round(t[-1] / self.s.dt)) == self.s.ticks - 1)
            if not ended:  # what the formation did at the end is not known: no figure of it
                for key in END_FIGURES:
                    del figures[key]
            summary.update(figures)
        summary.update(extra)
        summary["config"] = self.s.cfg
        write_summary(out, summary)
        return summary


class Journal:
    """RecorderRole's sink in a process of its own: each Frames message appended to
    ``out/frames.msgpack`` as it came (checked), flushed once per batch of messages; the
    supervisor turns it into trajectory.npz (read_journal)."""

    def __init__(self, out: Path):
        self.file = open(claim(out / JOURNAL), "ab")

    def take(self, payload: Payload, frames: Frames) -> None:
        self.file.write(payload)

    def flush(self) -> None:
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class RecorderRole:
    """Every frame the world publishes, into a sink (Journal or Recorder), in tick order.
    Realtime may skip ticks (the world drops what a consumer cannot take): they are counted
    missing. ``acks``: it acknowledges the frames it took (lockstep over Zenoh)."""

    def __init__(self, scenario: Scenario, bus: Any, run_id: str, sink: Journal | Recorder,
                 on_wire_error: Callable[[WireError], None] = lambda err: None,
                 acks: bool = False):
        self.s, self.sink, self.on_wire_error = scenario, sink, on_wire_error
        self.realtime = scenario.cfg["run"]["mode"] == "realtime"
        self.inbox = bus.inbox([keys.frame(run_id)])
        self.acks = Acks(bus, run_id, "recorder", acks and not self.realtime)
        self.written = 0  # ticks taken, or skipped (counted in missing)
        self.missing = 0
        self.ended = scenario.ticks  # the world's 'end', where it ended the run early

    @property
    def done(self) -> bool:
        return self.written >= self.ended

    def handle(self, key: str, payload: Payload) -> None:
        try:
            end = end_tick(payload)
            if end is not None:
                self.ended = end
                return
            frames = next_frames(payload, self.written, self.s.n, gaps=self.realtime)
        except WireError as err:
            self.on_wire_error(err)
            return
        self.missing += frames.tick - self.written
        self.sink.take(payload, frames)
        self.written = frames.tick + frames.count

    def progress(self) -> bool:
        self.sink.flush()
        self.acks(self.written)
        return False

    def stats(self) -> dict:
        return {"frames_written": self.written - self.missing, "frames_missing": self.missing}


def write_summary(out: Path, summary: dict) -> None:
    """``out/summary.json`` in strict JSON (swarm.strict_json: a non-finite float is null)."""
    claim(out / SUMMARY).write_text(strict_json.dumps(summary, indent=2))


def reserve(out: Path) -> None:
    """Name the files that Recorder.finish writes in ``out``'s manifest now, as the run starts
    (the folder is the run's: a file that appears under one of those names meanwhile is
    replaced at the end)."""
    for name in (TRAJECTORY, SUMMARY):
        claim(out / name)


def write_config(out: Path, cfg: dict) -> None:
    """``out/config.toml``, whole or not at all: written aside, then renamed into place (a run
    directory's config.toml is the sign that a run started there, to its user and the tests)."""
    part = claim(out / "config.toml.part")
    part.write_text(config_mod.dumps(cfg))
    part.replace(claim(out / "config.toml"))


def read_journal(path: Path, scenario: Scenario, buffer_bytes: int = 2 * MAX_MESSAGE_BYTES,
                 strict: bool = False) -> Recorder:
    """Rebuild a Recorder from frames.msgpack, streamed (a long run's journal is hundreds of
    MB; ``buffer_bytes`` bounds what is held at once, at least one record); a torn last record
    (a crash mid-write) is ignored. A record that is not a batch of frames (the recorder
    journals only those) means the file is damaged: the frames before it are kept, or with
    ``strict`` a ValueError names the file and the record."""
    rec = Recorder(scenario)
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, max_buffer_size=buffer_bytes,
                                    read_size=min(buffer_bytes, 1 << 20))
        k = 0
        while True:
            k += 1
            try:
                body = next(unpacker)
            except StopIteration:  # the end, or a torn last record
                break
            except (msgpack.UnpackException, ValueError, TypeError):
                if strict:  # (msgpack's errors are ValueErrors; their text means nothing here)
                    raise ValueError(f"{config_mod.clip_path(path)}: not a readable frame "
                                     f"journal (record {k} is not msgpack)") from None
                break
            try:
                frames = decode(msgpack.packb(body), Frames)
                if frames.check() != 3 * scenario.n:
                    raise WireError("malformed", f"frames of {frames.check() // 3} agents, "
                                                 f"the config has {scenario.n}")
            except (WireError, TypeError, ValueError) as err:
                if strict:
                    why = f": {config_mod.clip(str(err))}" if isinstance(err, WireError) else ""
                    raise ValueError(f"{config_mod.clip_path(path)}: not a readable frame "
                                     f"journal (record {k} is not a batch of frames"
                                     f"{why})") from None
                break
            rec.add_frames(frames)
    return rec
