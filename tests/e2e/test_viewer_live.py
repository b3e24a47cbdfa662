"""The live view end to end: ``swarm up --view URL`` against a real, headless Rerun server on
loopback (``rerun --serve-grpc --save FILE``), under both engines. The recording the server
saved is read back with Rerun's own reader, the viewer's counts are in summary.json, the run
equals its twin without --view bit for bit, and no process is left behind."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
from deadlines import deadline, wait_for

pytest.importorskip("rerun")

from rerun_env import analytics_off  # noqa: E402  (tests/rerun_env.py)
from swarm.apps.view import Sink, end, rerun_command, spawn  # noqa: E402
from swarm.bus.zenoh_bus import free_port  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
SETS = ["--set", "run.duration=2.5"]  # 2501 ticks, 77 samples at 30 Hz, the pair alert


def quiet_env(tmp_path: Path) -> dict:
    """The environment of a Rerun process a test starts: its analytics off (a config of its
    own, so that it reaches nothing beyond loopback whatever this machine's setting)."""
    return analytics_off(tmp_path / "xdg")


def entity_ticks(path: Path) -> dict[str, list[int]]:
    """Per entity of a recording the server is still writing, the ticks of its rows."""
    import warnings

    import rerun as rr

    out: dict[str, list[int]] = {}
    with warnings.catch_warnings():  # a file being written has no footer yet: it says so
        warnings.simplefilter("ignore")
        reader = rr.chunk.RrdReader(path)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        if "tick" in batch.schema.names:
            out.setdefault(chunk.entity_path, []).extend(batch.column("tick").to_pylist())
    return out


@pytest.fixture
def rerun_server(tmp_path: Path):
    """A headless Rerun gRPC server on 127.0.0.1 saving what it receives; yields (url,
    file); stopped (its whole session) at the end."""
    rrd = tmp_path / "server.rrd"
    port = free_port()
    proc = spawn(rerun_command("--serve-grpc", "--port", str(port), "--save", str(rrd)),
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=quiet_env(tmp_path))
    sink = Sink(f"rerun+http://127.0.0.1:{port}/proxy", proc)
    try:
        sink.wait_listening(port)
        yield sink.url, rrd
    finally:
        sink.stop()
    assert not psutil.pid_exists(proc.pid) or \
        psutil.Process(proc.pid).status() == psutil.STATUS_ZOMBIE


def swarm_up(out: Path, engine: str, extra: list[str]) -> dict:
    done = subprocess.run([sys.executable, "-m", "swarm", "up", str(PAPER), *SETS, "--engine",
                           engine, "--out", str(out), "--no-plots", "--no-live", *extra],
                          capture_output=True, text=True, timeout=deadline(240),
                          env={**os.environ, "COLUMNS": "80"})
    assert done.returncode == 0, done.stderr
    return json.loads((out / "summary.json").read_text())


def wait_for_samples(rrd: Path, samples: int, timeout: float = 30.0) -> dict[str, list[int]]:
    """The server's recording once it holds every sample of /world/agents (it writes what
    it receives as it comes)."""
    until = time.monotonic() + deadline(timeout)
    while True:
        ticks = entity_ticks(rrd) if rrd.exists() else {}
        if len(ticks.get("/world/agents", [])) >= samples or time.monotonic() > until:
            return ticks
        time.sleep(0.2)  # the poll period of the condition above


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["inprocess", "processes"])
def test_live_view_streams_to_a_rerun_server_and_changes_nothing(
        tmp_path: Path, rerun_server, engine: str) -> None:
    url, rrd = rerun_server
    viewed = swarm_up(tmp_path / "viewed", engine, ["--view", url])
    twin = swarm_up(tmp_path / "twin", engine, [])
    view = viewed["view"]
    assert view["ticks_seen"] == 2501 and view["stride_ticks"] == 33
    assert view["samples_logged"] + view["samples_dropped"] == 77  # 0, 33, ..., 2475, 2500
    assert view["samples_logged"] > 0
    assert "view" not in twin
    # the run is the same bits with and without the view
    with np.load(tmp_path / "viewed" / "trajectory.npz") as a, \
            np.load(tmp_path / "twin" / "trajectory.npz") as b:
        assert a.files == b.files
        for k in a.files:
            assert np.array_equal(a[k], b[k]), k
    assert viewed["monitor"]["alerts"] == twin["monitor"]["alerts"]
    ticks = wait_for_samples(rrd, view["samples_logged"])
    for entity in ("/world/agents", "/world/edges", "/series/d", "/series/phi", "/series/u",
                   "/series/error"):
        assert len(ticks[entity]) == view["samples_logged"], entity
        assert ticks[entity] == sorted(ticks[entity])
    if view["samples_dropped"] == 0:
        assert ticks["/world/agents"] == [*range(0, 2501, 33), 2500]
    if engine == "processes":
        assert viewed["processes"]["viewer"]["exit_code"] == 0
        assert viewed["rss_mb"]["viewer"] > 0
    # every alert the monitor raised is in the recording, at its tick
    assert viewed["monitor"]["alerts"] == 1  # pair 1-3 at t = 2.257 s
    assert ticks.get("/events/alerts") == [viewed["monitor"]["first_alerts"][0]["tick"]]


@pytest.mark.slow
def test_view_web_serves_on_loopback_and_stops_with_the_run(tmp_path: Path) -> None:
    """swarm up --view web starts Rerun's web viewer on 127.0.0.1, says where, and stops it
    (its whole session) when the run ends."""
    done = subprocess.run([sys.executable, "-m", "swarm", "up", str(PAPER), "--set",
                           "run.duration=0.5", "--engine", "inprocess", "--view", "web",
                           "--out", str(tmp_path / "run"), "--no-plots"],
                          capture_output=True, text=True, timeout=deadline(240),
                          env={**quiet_env(tmp_path), "COLUMNS": "80"})
    assert done.returncode == 0, done.stderr
    pages = [line for line in done.stderr.splitlines() if line.startswith("web viewer: ")]
    assert len(pages) == 1 and pages[0].startswith("web viewer: http://127.0.0.1:")
    port = pages[0].split("%3A")[-1].split("%2F")[0]  # the gRPC port, in the page's url=
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["view"]["samples_logged"] == 17  # ticks 0, 33, ..., 495, 500
    left = [p.info["pid"] for p in psutil.process_iter(["pid", "cmdline"])
            if "--serve-web" in (p.info["cmdline"] or []) and port in (p.info["cmdline"] or [])]
    assert left == []
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", int(port))) != 0  # nobody listens there any more


@pytest.mark.slow
def test_a_viewer_that_goes_away_mid_run_costs_the_run_nothing(tmp_path: Path) -> None:
    """The Rerun server killed while the run goes on: the viewer process says so once, counts
    it (view.sink_error) and reports its end; the run ends with exit 0, complete."""
    port = free_port()
    server = Sink(f"rerun+http://127.0.0.1:{port}/proxy",
                  spawn(rerun_command("--serve-grpc", "--port", str(port)),
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                        env=quiet_env(tmp_path)))
    out = tmp_path / "run"
    up = None
    try:
        server.wait_listening(port)
        up = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--set",
                               "run.duration=6.0", "--out", str(out), "--no-plots", "--no-live",
                               "--view", server.url], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
        def started() -> bool:
            assert up.poll() is None, "swarm up ended before the start"
            events = out / "events.jsonl"
            return events.exists() and '"started"' in events.read_text()

        try:
            wait_for(started, 120, "the start")
        finally:
            server.stop()  # mid-run (or at once, if the start failed)
        _, err = up.communicate(timeout=deadline(240))
    finally:
        if up is not None and up.poll() is None:
            up.kill()
            up.wait()
        server.stop()
    assert up.returncode == 0, err
    assert "[viewer] the Rerun viewer went away" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ticks"] == 6001 and summary["view"]["ticks_seen"] == 6001
    assert "sink_error" in summary["view"]


@pytest.mark.slow
def test_a_viewer_started_by_hand_joins_the_run(tmp_path: Path, rerun_server) -> None:
    """swarm up --external viewer waits for a viewer started by hand (swarm viewer), which
    finds the run over Zenoh (mesh) and streams it like a spawned one."""
    url, rrd = rerun_server
    hub = f"tcp/127.0.0.1:{free_port()}"
    sets = ["--set", "run.duration=1.0"]
    out = tmp_path / "run"
    env = {**os.environ, "COLUMNS": "80"}
    up = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), *sets, "--run-id",
                           "byhand", "--external", "viewer", "--listen", hub, "--out", str(out),
                           "--no-plots", "--no-live"], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, env=env)
    try:
        viewer = subprocess.run([sys.executable, "-m", "swarm", "viewer", str(PAPER), *sets,
                                 "--run-id", "byhand", "--connect", hub, "--view", url],
                                capture_output=True, text=True, timeout=deadline(240),
                                env=env)
        _, err = up.communicate(timeout=deadline(240))
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert viewer.returncode == 0, viewer.stderr
    assert up.returncode == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["processes"]["viewer"]["external"] is True
    assert summary["view"]["ticks_seen"] == 1001
    logged = summary["view"]["samples_logged"]
    assert logged + summary["view"]["samples_dropped"] == 32
    assert len(wait_for_samples(rrd, logged)["/world/agents"]) == logged


@pytest.fixture
def x_display():
    """A virtual X display (Xvfb, software rendering) for the native viewer; skipped where
    Xvfb is not installed (Debian: apt-get install xvfb). Stopped at the end."""
    import shutil

    if shutil.which("Xvfb") is None:
        pytest.skip("no Xvfb on this machine (apt-get install xvfb)")
    r, w = os.pipe()
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x800x24",
                             "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(w)
    try:
        with os.fdopen(r) as f:
            number = f.readline().strip()  # Xvfb writes it once it is ready
        assert number.isdigit(), "Xvfb did not start"
        yield f":{number}"
    finally:
        end(xvfb, grace=10.0)


@pytest.mark.slow
def test_the_native_viewer_opens_and_closes_with_the_run(tmp_path: Path, x_display) -> None:
    """swarm up --view: Rerun's native window (under Xvfb here) gets the run and is stopped
    with it when no terminal holds it open."""
    done = subprocess.run([sys.executable, "-m", "swarm", "up", str(PAPER), "--set",
                           "run.duration=0.5", "--engine", "inprocess", "--view", "--out",
                           str(tmp_path / "run"), "--no-plots"], capture_output=True,
                          text=True, timeout=deadline(240), stdin=subprocess.DEVNULL,
                          env={**quiet_env(tmp_path), "COLUMNS": "80", "DISPLAY": x_display})
    assert done.returncode == 0, done.stderr
    view = json.loads((tmp_path / "run" / "summary.json").read_text())["view"]
    assert view["samples_logged"] == 17 and "sink_error" not in view
    left = [p.info["pid"] for p in psutil.process_iter(["pid", "environ", "cmdline"])
            if (p.info["cmdline"] or [""])[0].endswith("rerun")
            and (p.info["environ"] or {}).get("DISPLAY") == x_display]
    assert left == []
