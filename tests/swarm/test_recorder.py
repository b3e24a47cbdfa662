"""The journal the recorder writes and the supervisor reads back (frames.msgpack)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from swarm import config
from swarm.wire.codec import encode
from swarm.wire.messages import Frame, Frames
from swarm.roles.recorder.recorder import read_journal
from swarm.scenario import Scenario

ROOT = Path(__file__).resolve().parents[2]


def _scenario(duration: float) -> Scenario:
    cfg = config.load(ROOT / "configs" / "paper.toml", [f"run.duration={duration}"])
    return Scenario.from_config(cfg)


def _frames(s: Scenario) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [Frame(k, k * s.dt, rng.normal(size=(s.n, 3)), rng.normal(size=(s.n, 3)),
                  rng.normal(size=(s.n, 3))) for k in range(s.ticks)]


def test_a_journal_larger_than_the_read_buffer_is_read_whole(tmp_path: Path) -> None:
    """Streamed: a long run's journal (hundreds of MB) is more than msgpack's default buffer;
    here the buffer is made small instead of the file large."""
    s = _scenario(0.5)
    frames = _frames(s)
    path = tmp_path / "frames.msgpack"
    records = [encode(Frames.join(frames[i:i + 32])) for i in range(0, len(frames), 32)]
    path.write_bytes(b"".join(records))
    biggest = max(len(r) for r in records)
    assert path.stat().st_size > 10 * biggest
    rec = read_journal(path, s, buffer_bytes=2 * biggest)
    got = rec.arrays()
    assert rec.seen.all()
    np.testing.assert_array_equal(got["p"], np.array([f.p for f in frames]))
    np.testing.assert_array_equal(got["u"], np.array([f.u for f in frames]))


def test_a_torn_last_record_is_ignored(tmp_path: Path) -> None:
    s = _scenario(0.1)
    frames = _frames(s)
    whole = encode(Frames.join(frames[:50]))
    torn = encode(Frames.join(frames[50:]))
    path = tmp_path / "frames.msgpack"
    path.write_bytes(whole + torn[: len(torn) // 2])
    rec = read_journal(path, s)
    assert rec.seen[:50].all() and not rec.seen[50:].any()
