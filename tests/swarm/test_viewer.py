"""The viewer's logic without a viewer: which ticks it samples, what it drops and counts, what
it refuses off the wire, the view table's checks and the CLI's one-line refusals; then the
replay's .rrd read back with Rerun's own reader and the MCAP export read back with mcap's (those
two run whole short runs: slow)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from swarm.bus.memory import MemoryBus, MemoryNetwork

from cli_checks import group_alive, run_main
from swarm import config as config_mod
from swarm.apps.cli import bare_view
from swarm.config import ConfigError
from swarm.roles.viewer.viewer import QUEUE, ViewerRole, alert_body, gap_colour, sampled, stride
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import encode
from swarm.wire.messages import Frame, Frames, WireError

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"


def scenario(*sets: str) -> Scenario:
    return Scenario.from_config(config_mod.load(PAPER, list(sets)))


class FakeScene:
    """What a ViewerRole hands its Scene, recorded."""

    def __init__(self) -> None:
        self.samples: list[int] = []
        self.alerts: list[dict] = []
        self.logged = 0

    def sample(self, tick, t, p, v, u) -> None:
        assert p.shape == v.shape == u.shape
        self.samples.append(tick)
        self.logged += 1

    def alert(self, alert: dict) -> None:
        self.alerts.append(alert)


def frames(s: Scenario, tick: int, count: int) -> bytes:
    n = s.n
    rng = np.random.default_rng(tick)
    fs = [Frame(tick + j, (tick + j) * s.dt, rng.normal(size=3 * n), rng.normal(size=3 * n),
                rng.normal(size=3 * n)) for j in range(count)]
    return encode(Frames.join(fs))


def test_sampled_ticks_are_the_multiples_of_the_stride_and_the_last_tick() -> None:
    assert sampled(0, 10, 3, 100) == [0, 3, 6, 9]
    assert sampled(10, 10, 3, 100) == [2, 5, 8]  # ticks 12, 15, 18
    assert sampled(95, 5, 3, 100) == [1, 4]  # ticks 96 and the last, 99
    assert sampled(90, 10, 5, 100) == [0, 5, 9]
    # batches of any size give the same ticks as one whole pass
    whole = sampled(0, 1000, 7, 1000)
    pieces = [t + off for t in range(0, 1000, 32) for off in sampled(t, min(32, 1000 - t), 7,
                                                                      1000)]
    assert pieces == whole


def test_stride_follows_view_rate_in_sim_time() -> None:
    assert stride(scenario()) == 33  # 30 Hz at dt = 1 ms
    assert stride(scenario("view.rate=100")) == 10
    assert stride(scenario("view.rate=120", "run.dt=0.01")) == 1  # faster than the ticks


def test_view_table_is_checked_like_every_key() -> None:
    for bad, expected in (("view.rate=0", "view.rate: expected a number > 0 and <= 120"),
                          ("view.rate=1000", "view.rate: expected a number > 0 and <= 120"),
                          ("view.trail=-1", "view.trail: expected a number >= 0 and <= 60"),
                          ("view.rate='fast'", "view.rate: expected a number"),
                          ("view.speed=2", "view.speed: unknown key")):
        with pytest.raises(ConfigError, match=expected.replace("(", r"\(")):
            config_mod.load(PAPER, [bad])
    assert config_mod.load(PAPER)["view"] == {"rate": 30.0, "trail": 2.0}


def test_view_table_is_not_in_the_config_digest() -> None:
    from swarm.runtime.node import config_digest

    base = config_mod.load(PAPER)
    assert config_digest(base) == config_digest(config_mod.load(PAPER, ["view.rate=60"]))
    assert config_digest(base) != config_digest(config_mod.load(PAPER, ["run.seed=2"]))


def test_viewer_samples_frames_and_logs_them_in_order() -> None:
    s = scenario("run.duration=0.2")  # 201 ticks, a sample every 33
    scene = FakeScene()
    errors: list[WireError] = []
    role = ViewerRole(s, MemoryBus(MemoryNetwork()), "r", scene, errors.append)
    key = keys.frame("r")
    for tick in range(0, s.ticks, 32):
        role.handle(key, frames(s, tick, min(32, s.ticks - tick)))
        while role.pump():
            pass
    assert role.done and not errors
    assert scene.samples == [0, 33, 66, 99, 132, 165, 198, 200]
    assert role.stats()["view"]["samples_dropped"] == 0
    assert role.stats()["view"]["ticks_seen"] == s.ticks


def test_viewer_drops_the_oldest_samples_it_cannot_log_and_counts_them() -> None:
    s = scenario("run.duration=1.0", "view.rate=120")  # stride 8: 126 samples
    scene = FakeScene()
    role = ViewerRole(s, MemoryBus(MemoryNetwork()), "r", scene, lambda err: None, queue=10)
    key = keys.frame("r")
    for tick in range(0, s.ticks, 32):  # the whole run arrives before a single log
        role.handle(key, frames(s, tick, min(32, s.ticks - tick)))
    expected = [t + o for t in range(0, s.ticks, 32)
                for o in sampled(t, min(32, s.ticks - t), 8, s.ticks)]
    assert role.dropped == len(expected) - 10
    while role.pump():
        pass
    assert scene.samples == expected[-10:]  # the newest ones are kept
    assert role.stats()["view"]["samples_dropped"] + role.stats()["view"]["samples_logged"] == len(expected)
    assert QUEUE >= 10


def test_viewer_refuses_what_does_not_follow_and_counts_it() -> None:
    s = scenario("run.duration=0.2")
    scene = FakeScene()
    errors: list[WireError] = []
    role = ViewerRole(s, MemoryBus(MemoryNetwork()), "r", scene, errors.append)
    key = keys.frame("r")
    role.handle(key, frames(s, 32, 4))  # not the first ticks
    role.handle(key, b"\x93garbage")
    role.handle(keys.alerts("r"), b"{not json")
    role.handle(keys.alerts("r"), json.dumps({"kind": "edge", "ids": [2, 1], "t": 0.1,
                                              "tick": 100, "value": float("nan")}).encode())
    role.handle("swarm/r/else", b"x")
    assert [e.kind for e in errors][0] == "out_of_order"
    assert len(errors) == 5 and scene.samples == [] and scene.alerts == []
    role.handle(keys.alerts("r"), json.dumps({"kind": "pair", "ids": [1, 3], "t": 2.257,
                                              "tick": 2257, "value": -0.001}).encode())
    assert scene.alerts == [{"kind": "pair", "ids": [1, 3], "t": 2.257, "tick": 2257,
                             "value": -0.001}]


@pytest.mark.parametrize("body", [[], {"kind": "edge"}, {"kind": "x", "ids": [1, 2], "t": 0,
                                                          "tick": 0, "value": 0},
                                  {"kind": "edge", "ids": [1, True], "t": 0, "tick": 0,
                                   "value": 0},
                                  {"kind": "edge", "ids": [1, 2], "t": 0, "tick": -1,
                                   "value": 0},
                                  {"kind": "edge", "ids": [1, 2], "t": 0, "tick": 0,
                                   "value": 0, "extra": 1}])
def test_alert_bodies_are_checked(body) -> None:
    with pytest.raises(WireError):
        alert_body(json.dumps(body).encode())


def test_gap_colours_run_from_green_to_red_and_mark_collisions() -> None:
    c = gap_colour(np.array([0.7, 0.35, 0.0001, -0.1]), np.full(4, 0.7))
    assert tuple(c[0][:3]) == (0, 200, 40)  # at the desired gap
    assert tuple(c[1][:3]) == (255, 200, 40)  # half way: yellow
    assert c[2][0] == 255 and c[2][1] == 0  # about to touch: red
    assert tuple(c[3][:3]) == (160, 0, 200)  # collided


def test_a_bare_view_flag_means_native() -> None:
    assert bare_view(["up", "c.toml", "--view"]) == ["up", "c.toml", "--view=native"]
    assert bare_view(["up", "--view", "c.toml"]) == ["up", "--view=native", "c.toml"]
    assert bare_view(["up", "c.toml", "--view", "--force"]) == ["up", "c.toml",
                                                                "--view=native", "--force"]
    assert bare_view(["up", "c.toml", "--view", "web"]) == ["up", "c.toml", "--view", "web"]
    url = "rerun+http://127.0.0.1:9876/proxy"
    assert bare_view(["up", "c.toml", "--view", url]) == ["up", "c.toml", "--view", url]
    # anything else after it is its value, for check_view to name: not an extra argument
    assert bare_view(["up", "c.toml", "--view", "bogus"]) == ["up", "c.toml", "--view", "bogus"]


def _swarm(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """The CLI in a fresh interpreter."""
    return subprocess.run([sys.executable, "-m", "swarm", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120, env={**os.environ, "COLUMNS": "80"})


def _main(args: list[str], capsys, monkeypatch) -> tuple[int, list[str]]:
    """The CLI's main() in this process: (exit code, lines on stderr)."""
    done = run_main(args)
    return done.returncode, done.stderr.strip().splitlines()


def test_without_rerun_view_says_how_to_install_it_and_starts_nothing(
        tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # as if rerun-sdk were not installed
    monkeypatch.setitem(sys.modules, "mcap", None)
    out = tmp_path / "run"
    for args in (["up", str(PAPER), "--view", "--out", str(out)],
                 ["up", str(PAPER), "--view", "web", "--engine", "inprocess", "--out", str(out)],
                 ["view", str(tmp_path), "--save", str(tmp_path / "x.rrd")],
                 ["view", str(tmp_path)],
                 ["export", str(tmp_path), "--mcap", str(tmp_path / "x.mcap")]):
        code, lines = _main(args, capsys, monkeypatch)
        assert code == 2 and len(lines) == 1 and "pip install -e '.[view]'" in lines[0], lines
        assert not out.exists()


@pytest.mark.parametrize("args, expected", [
    (["up", str(PAPER), "--view", "http://example.com:1/proxy"], "--view: expected native, web"),
    (["up", str(PAPER), "--view", "rerun+http://10.0.0.1:9876/proxy"], "on this machine"),
    (["up", str(PAPER), "--view", "rerun+http://127.0.0.1:1/proxy"], "nothing listens on"),
    (["view", "nowhere"], "expected a run directory"),
    (["view", "nowhere", "--rate", "0"], "--rate: expected a number > 0"),
    (["export", "nowhere", "--mcap", "x.mcap"], "expected a run directory"),
])
def test_view_mistakes_get_one_line_and_exit_2(tmp_path: Path, capsys, monkeypatch, args,
                                               expected) -> None:
    if importlib.util.find_spec("rerun") is None or importlib.util.find_spec("mcap") is None:
        pytest.skip("the view extra is not installed")
    monkeypatch.chdir(tmp_path)
    code, lines = _main(args + (["--out", str(tmp_path / "r")] if args[0] == "up" else []),
                        capsys, monkeypatch)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("error: ") and expected in lines[0], lines
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("option, suffix", [("--save", ".rrd"), ("--mcap", ".mcap")])
def test_the_file_to_write_is_checked_before_the_run_is_read(tmp_path: Path, option, suffix,
                                                             capsys, monkeypatch) -> None:
    """swarm view --save and swarm export --mcap: the name, its folder, a folder of that name,
    a file already there (without --force); nothing of the run is read before."""
    if importlib.util.find_spec("rerun") is None or importlib.util.find_spec("mcap") is None:
        pytest.skip("the view extra is not installed")
    run = tmp_path / "run"  # a run directory by its files' names: empty, never read
    run.mkdir()
    for name in ("config.toml", "trajectory.npz", f"there{suffix}"):
        (run / name).touch()
    (run / f"folder{suffix}").mkdir()
    command = "view" if option == "--save" else "export"
    for target, expected in [
            (run / "x.txt", f"expected a file name ending in {suffix}"),
            (tmp_path / "nowhere" / f"x{suffix}", "its folder does not exist"),
            (run / f"folder{suffix}", "is a folder; expected the name of the file to write"),
            (run / f"there{suffix}", "already exists (use --force to overwrite)")]:
        code, lines = _main([command, str(run), option, str(target)], capsys, monkeypatch)
        assert code == 2 and lines == [f"error: {option} {target}: {expected}"], lines


def test_native_view_without_a_display_says_so(tmp_path: Path, capsys, monkeypatch) -> None:
    if importlib.util.find_spec("rerun") is None:
        pytest.skip("the view extra is not installed")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code, lines = _main(["up", str(PAPER), "--view", "--out", str(tmp_path / "r")], capsys,
                        monkeypatch)
    assert code == 2 and lines == [
        "error: --view: the native viewer needs a display (DISPLAY is not set): use --view "
        "web and open its page in a browser"]
    assert not (tmp_path / "r").exists()


# ---- read back: the .rrd with Rerun's reader, the .mcap with mcap's --------------------------

@pytest.fixture(scope="module")
def short_run(tmp_path_factory) -> Path:
    """A 1 s in-process run of the paper's scenario with its nominal-only twin beside it."""
    from swarm.engines import inprocess
    from swarm.roles.recorder.recorder import write_config

    out = tmp_path_factory.mktemp("runs")
    for name, sets in (("paper", ["run.duration=1.0"]),
                       ("nominal", ["run.duration=1.0", "controller.barrier=none"])):
        cfg = config_mod.load(PAPER, sets)
        (out / name).mkdir()
        write_config(out / name, cfg)
        inprocess.run(cfg, out / name)
    return out


def rrd_rows(path: Path) -> dict[str, dict]:
    """Per entity of a .rrd: the tick values it has rows at, and its last row's columns."""
    import rerun as rr

    ents: dict[str, dict] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        e = ents.setdefault(chunk.entity_path, {"ticks": [], "columns": {}})
        if "tick" in batch.schema.names:
            e["ticks"] += batch.column("tick").to_pylist()
        for name in batch.schema.names:
            if ":" in name:
                e["columns"][name] = batch.column(name).to_pylist()
    return ents


@pytest.mark.slow
def test_a_saved_replay_reads_back_with_rerun(short_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rrd = tmp_path / "paper.rrd"
    done = _swarm(["view", str(short_run / "paper"), "--save", str(rrd), "--overlay",
                   str(short_run / "nominal")], tmp_path)
    assert done.returncode == 0, done.stderr
    assert "run: 32 samples of 1001 ticks, 0 alerts" in done.stdout
    ents = rrd_rows(rrd)
    s = scenario("run.duration=1.0")
    ticks = sampled(0, s.ticks, stride(s), s.ticks)
    assert len(ticks) == 32
    for prefix in ("", "/overlay"):
        for entity in ("world/agents", "world/edges", "world/desired", "world/safety",
                       "series/d", "series/phi", "series/u", "series/error"):
            assert sorted(ents[f"{prefix}/{entity}"]["ticks"]) == ticks, entity
        agents = ents[f"{prefix}/world/agents"]["columns"]
        assert agents["Points3D:labels"][-1] == ["1 (leader)", "2", "3", "4"]
        assert len(agents["Points3D:positions"][-1]) == s.n
        assert len(ents[f"{prefix}/series/d"]["columns"]["Scalars:scalars"][-1]) == s.n - 1
        assert "SeriesLines:names" in ents[f"{prefix}/series/d"]["columns"]
        assert "TextDocument:text" in ents[f"{prefix}/run/config"]["columns"]
    # the logged gaps are the run's: d_i at the last sampled tick, from trajectory.npz
    with np.load(short_run / "paper" / "trajectory.npz") as z:
        d_last = z["d"][ticks[-1]]
    assert np.array_equal(ents["/series/d"]["columns"]["Scalars:scalars"][-1], d_last)
    # the nominal-only twin collides: the monitor's edge alerts are in the recording
    with np.load(short_run / "nominal" / "trajectory.npz") as z:
        collided = bool((z["d"] <= 0).any())
    assert ("/overlay/events/alerts" in ents) == collided


@pytest.mark.slow
def test_the_mcap_export_reads_back_with_mcap(short_run: Path, tmp_path: Path) -> None:
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    path = tmp_path / "paper.mcap"
    done = _swarm(["export", str(short_run / "nominal"), "--mcap", str(path)], tmp_path)
    assert done.returncode == 0, done.stderr
    again = _swarm(["export", str(short_run / "nominal"), "--mcap", str(path)], tmp_path)
    assert again.returncode == 2 and "already exists" in again.stderr
    s = scenario("run.duration=1.0")
    with np.load(short_run / "nominal" / "trajectory.npz") as z:
        traj = {k: z[k] for k in z.files}
    from swarm.safety import SafetyMonitor

    alerts = SafetyMonitor(s.parent, 0.3).check_positions(0, traj["t"], traj["p"])
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding,
                             summary.schemas[ch.schema_id].encoding,
                             summary.statistics.channel_message_counts[cid])
                  for cid, ch in summary.channels.items()}
        assert summary.statistics.message_start_time == 0
        assert summary.statistics.message_end_time == round(traj["t"][-1] * 1e9)
        for i in range(1, s.n + 1):
            assert topics[f"/agents/{i}"] == ("swarm.AgentState", "json", "jsonschema", s.ticks)
        for i in range(2, s.n + 1):
            assert topics[f"/edges/{i}"] == ("swarm.Edge", "json", "jsonschema", s.ticks)
        assert topics["/alerts"][:3] == ("swarm.Alert", "json", "jsonschema")
        assert topics["/alerts"][3] == len(alerts) > 0
        assert topics["/config"][3] == 1
        assert topics["/scene"][0] == "foxglove.SceneUpdate"
        assert topics["/scene"][3] == len(sampled(0, s.ticks, stride(s), s.ticks))
        for schema in summary.schemas.values():
            assert json.loads(schema.data)["title"] == schema.name
        seen = {}
        for _, channel, message in reader.iter_messages(topics=["/agents/3", "/edges/2",
                                                                "/alerts"]):
            body = json.loads(message.data)
            assert message.log_time == message.publish_time == round(body["t"] * 1e9)
            seen.setdefault(channel.topic, []).append(body)
    k = 500
    assert seen["/agents/3"][k]["p"] == traj["p"][k, 2].tolist()  # exact: JSON keeps floats
    assert seen["/agents/3"][k]["u"] == traj["u"][k, 2].tolist()
    assert seen["/edges/2"][k]["d"] == float(traj["d"][k, 0])
    assert seen["/alerts"] == [a.as_dict() for a in alerts]
    # Rerun opens it too: every topic, every message (as raw JSON)
    rr = pytest.importorskip("rerun")
    rows: dict[str, int] = {}
    for chunk in rr.chunk.McapReader(path).stream():
        if not chunk.is_static:
            rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    assert {t: rows.get(t) for t in topics} == {t: c for t, (_, _, _, c) in topics.items()}


def test_a_viewer_process_under_authentication_is_refused(tmp_path: Path, capsys,
                                                          monkeypatch) -> None:
    if importlib.util.find_spec("rerun") is None:
        pytest.skip("the view extra is not installed")
    from swarm.bus.security import make_users

    (tmp_path / "users.txt").write_text(make_users(4))
    config = tmp_path / "secured.toml"
    config.write_text(PAPER.read_text() + '\n[transport]\nauth = { users = "users.txt" }\n')
    for extra in (["--view", "web"], ["--external", "viewer"]):
        code, lines = _main(["up", str(config), *extra, "--out", str(tmp_path / "r")], capsys,
                            monkeypatch)
        assert code == 2 and len(lines) == 1 and "[transport.auth]" in lines[0], lines
        assert not (tmp_path / "r").exists()


def test_swarm_view_hints_name_its_own_flag(tmp_path: Path, capsys, monkeypatch) -> None:
    """swarm view's option is --viewer: its hints name it, not swarm up's --view."""
    if importlib.util.find_spec("rerun") is None:
        pytest.skip("the view extra is not installed")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    (tmp_path / "config.toml").write_text(config_mod.dumps(config_mod.load(PAPER)))
    (tmp_path / "trajectory.npz").write_bytes(b"")
    code, lines = _main(["view", str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and lines == [
        "error: --viewer: the native viewer needs a display (DISPLAY is not set): use "
        "--viewer web and open its page in a browser"], lines
    code, lines = _main(["view", str(tmp_path), "--viewer", "rerun+http://127.0.0.1:1/proxy"],
                        capsys, monkeypatch)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: --viewer: "), lines
    assert "--view " not in lines[0] and "use --viewer native" in lines[0], lines
    # swarm up's spelling is taken too (a user copying from the README)
    code, lines = _main(["view", str(tmp_path), "--view", "rerun+http://127.0.0.1:1/proxy"],
                        capsys, monkeypatch)
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: --viewer: "), lines


@pytest.mark.slow
def test_the_web_viewer_of_a_replay_serves_until_ctrl_c(short_run: Path, tmp_path: Path) -> None:
    """swarm view RUN --viewer web, without a terminal: the address it prints stays served
    (it was dead about 3 s later) until SIGINT, which ends it and its Rerun server, exit 0."""
    import re
    import signal
    import socket
    import time

    pytest.importorskip("rerun")
    from rerun_env import analytics_off  # tests/rerun_env.py

    env = {**analytics_off(tmp_path / "rerun-config"), "PYTHONPATH": str(ROOT)}
    err = tmp_path / "view.err"
    with open(err, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "swarm", "view", str(short_run / "paper"),
                                 "--viewer", "web"], cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=f, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while not (m := re.search(r"web viewer: http://127\.0\.0\.1:(\d+)/", err.read_text())):
            assert proc.poll() is None, err.read_text()
            assert time.monotonic() < deadline, err.read_text()
            time.sleep(0.05)  # polling its output, not a synchronization by delay
        port = int(m.group(1))
        deadline = time.monotonic() + 120
        while "stays at" not in err.read_text():  # the replay is logged: now it only serves
            assert proc.poll() is None, err.read_text()
            assert time.monotonic() < deadline, err.read_text()
            time.sleep(0.05)
        served_since = time.monotonic()
        connects = 0
        while time.monotonic() - served_since < 6.0:  # connect again and again for 6 s
            with socket.create_connection(("127.0.0.1", port), timeout=5):
                connects += 1
            assert proc.poll() is None, err.read_text()
            time.sleep(0.2)
        assert connects >= 5
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == 0, err.read_text()
        deadline = time.monotonic() + 30
        while (left := group_alive(proc.pid, session=True)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not left, left
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_numbers_that_are_not_finite_export_as_null(short_run: Path, tmp_path: Path) -> None:
    """JSON has no NaN: a trajectory holding one (here written in by hand), or lengths past
    float64's squares (a law's 1e160), exports all the same, the number null."""
    import shutil

    from mcap.reader import make_reader

    from swarm.apps.export import export_mcap

    run = tmp_path / "run"
    shutil.copytree(short_run / "paper", run)
    with np.load(run / "trajectory.npz") as z:
        traj = {k: z[k].copy() for k in z.files}
    traj["p"][10, 2, 0] = np.nan
    traj["u"][20, 1] = [1e160, 0.0, 0.0]
    np.savez(run / "trajectory.npz", **traj)
    export_mcap(run, tmp_path / "run.mcap")
    bodies: dict[str, list] = {}
    with open(tmp_path / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/agents/2",
                                                                        "/agents/3"]):
            bodies.setdefault(channel.topic, []).append(json.loads(message.data))
    assert bodies["/agents/3"][10]["p"][0] is None
    assert bodies["/agents/3"][10]["tracking_error"] is None
    assert bodies["/agents/2"][20]["u_norm"] == 1e160
