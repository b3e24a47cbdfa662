"""Seeing a run in Rerun: the viewer or server a command starts (a native window, or the web
viewer served on 127.0.0.1), and the replay of a run directory (``swarm view``).

The Rerun processes started here are children of the command: :class:`Sink` stops them
(SIGTERM, then SIGKILL) when the command ends, however it ends.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote, urlsplit

from swarm import config as config_mod
from swarm.apps import rundir
from swarm.apps.rundir import RunDir
from swarm.bus.zenoh_bus import free_port
from swarm.safety import check_trajectory
from swarm.roles.viewer.viewer import Scene, close_stream, open_stream, sampled, stride
from swarm.runtime.node import term_with_parent
from swarm.scenario import Scenario

#: Seconds a Rerun viewer or server has to listen on its port once started.
START_TIMEOUT = 30.0
LOOPBACK = ("127.0.0.1", "::1", "localhost")


def url_problem(url: str, flag: str = "--view") -> str | None:
    """Why ``url`` is not the gRPC proxy of a Rerun viewer or server on this machine
    (rerun+http://127.0.0.1:PORT/proxy), or None; ``flag``: the option of the command that
    was given it, which its hints name."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme != "rerun+http" or parts.hostname not in LOOPBACK or not port \
            or parts.path != "/proxy":
        return (f"expected native, web, or the URL of a Rerun viewer on this machine, "
                f"rerun+http://127.0.0.1:PORT/proxy, got {config_mod.clip(repr(url))}")
    if not _listening(port, parts.hostname):
        alone = "--view alone" if flag == "--view" else f"{flag} native"
        return (f"nothing listens on {config_mod.clip(repr(url))}: start the viewer first "
                f"(rerun --port {port}), or use {alone}")
    return None


def _listening(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections on ``host`` (loopback) ``port`` now."""
    family = socket.AF_INET6 if host == "::1" else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1" if host == "localhost" else host, port)) == 0


@dataclass
class Sink:
    """Where a recording streams to: ``url``, a Rerun gRPC proxy; ``proc``, the Rerun process
    started for it (None for one the user runs); ``page``, the web viewer's address."""

    url: str
    proc: subprocess.Popen | None = None
    page: str | None = None

    def wait_listening(self, port: int) -> None:
        """Return once the started process listens on ``port``; RuntimeError if it exits or
        does not within START_TIMEOUT."""
        deadline = time.monotonic() + START_TIMEOUT
        while not _listening(port):
            if self.proc is not None and self.proc.poll() is not None:
                raise RuntimeError(f"the Rerun viewer exited with code {self.proc.returncode} "
                                   f"before it listened on 127.0.0.1:{port}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the Rerun viewer did not listen on 127.0.0.1:{port} "
                                   f"within {START_TIMEOUT:g} s")
            if self.proc is not None:
                try:
                    self.proc.wait(timeout=0.05)  # wakes at once if it exits
                except subprocess.TimeoutExpired:
                    pass

    def hold(self, always: bool = False) -> None:
        """On a terminal (``always``: wherever the command runs), keep the viewer open until
        its window is closed or Ctrl-C (or SIGTERM); the caller's stop() ends it either way."""
        if self.proc is None or not (always or sys.stdin.isatty()):
            return
        how = (f"the web viewer stays at {self.page}: press Ctrl-C to end it" if self.page
               else "the viewer stays open: close its window or press Ctrl-C to end it")
        print(how, file=sys.stderr, flush=True)
        try:
            self.proc.wait()
        except KeyboardInterrupt:
            pass

    def stop(self) -> None:
        """End the Rerun process started for this sink and whatever it started (its own
        session) and reap it."""
        if self.proc is not None:
            end(self.proc, group=True)


def end(proc: subprocess.Popen, group: bool = False, grace: float = 3.0) -> None:
    """SIGTERM, ``grace`` seconds, SIGKILL; returns once ``proc`` is reaped. ``group``: to
    its whole process group (a process started in a session of its own, and its children)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            if group:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=grace)
            break
        except subprocess.TimeoutExpired:
            pass
    proc.wait()


def rerun_binary() -> list[str]:
    """The Rerun command (its binary ships in rerun-sdk, in the rerun_cli package)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    binary = Path(spec.origin).parent / "rerun" if spec and spec.origin else None
    return [str(binary)] if binary and binary.is_file() else [sys.executable, "-m", "rerun_cli"]


def rerun_command(*args: str) -> list[str]:
    """A Rerun command line that listens on loopback only."""
    return [*rerun_binary(), "--bind", "127.0.0.1", *args]


def spawn(cmd: list[str], **kwargs) -> subprocess.Popen:
    """A Rerun process in a session of its own (Ctrl-C in the terminal reaches the command,
    which stops it; Sink.stop ends the whole session), that dies with the command."""
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True,
                            preexec_fn=term_with_parent, **kwargs)


def start(kind: str, flag: str = "--view") -> Sink:
    """A sink for ``kind``: 'native' (a Rerun window), 'web' (the web viewer, served on
    127.0.0.1) or the URL of a Rerun viewer already running. RuntimeError if it cannot
    start; ``flag``: the option that chose ``kind``, which the hints name."""
    if kind not in ("native", "web"):
        return Sink(kind)
    if kind == "native" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError(f"the native viewer needs a display (DISPLAY is not set): use "
                           f"{flag} web and open its page in a browser")
    port = free_port()
    if kind == "native":
        cmd = rerun_command("--port", str(port), "--expect-data-soon")
        page = None
    else:
        web = free_port()
        while web == port:
            web = free_port()
        cmd = rerun_command("--serve-web", "--port", str(port), "--web-viewer-port", str(web))
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if kind == "web":
        page = f"http://127.0.0.1:{web}/?url={quote(url, safe='')}"
    proc = spawn(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sink = Sink(url, proc, page)
    try:
        sink.wait_listening(port)
    except BaseException:
        sink.stop()
        raise
    return sink


# ---- replays -----------------------------------------------------------------------------------

def load_run(run_dir: Path) -> RunDir:
    """A run directory's resolved config, trajectory arrays (from trajectory.npz, or from
    the journal of a run cut short before it was written) and summary ({} if none), every
    file checked (swarm.apps.rundir; a RunFileError names a damaged one)."""
    return rundir.load(Path(run_dir), config=True)


def log_run(rec: object, run_dir: Path | RunDir, prefix: str = "", view: dict | None = None
            ) -> dict:
    """Log a finished or interrupted run into ``rec`` under ``prefix``: its ticks sampled at
    view.rate, the monitor's alerts (SafetyMonitor over the whole trajectory, the check the
    monitor ran live), the config and the summary; ``view`` overrides keys of the run's view
    table (rate, trail; checked by the caller). Returns what was logged."""
    run = run_dir if isinstance(run_dir, RunDir) else load_run(run_dir)
    cfg, arrays, summary = copy.deepcopy(run.config), run.arrays, run.summary
    cfg["view"].update(view or {})
    scenario = Scenario.from_config(cfg)
    scene = Scene(scenario, rec, prefix)
    extra = {"summary": json.dumps({k: v for k, v in summary.items() if k != "config"},
                                   indent=1)} if summary else {}
    scene.setup(config_mod.dumps(cfg), extra)
    t, p, v, u = arrays["t"], arrays["p"], arrays["v"], arrays["u"]
    for k in sampled(0, len(t), stride(scenario), scenario.ticks):
        scene.sample(k, float(t[k]), p[k], v[k], u[k])
    alerts = check_trajectory(scenario.parent, cfg["controller"]["r"], t, p).alerts
    for alert in alerts:
        scene.alert(alert.as_dict())
    return {"ticks": int(len(t)), "samples": scene.logged, "alerts": len(alerts)}


def replay(run_dir: Path | RunDir, overlay: Path | RunDir | None, save: Path | None,
           url: str | None, view: dict | None = None) -> dict:
    """Log ``run_dir`` (and ``overlay`` under overlay/) to the file ``save`` or the viewer
    at ``url``; returns what was logged per run. Both are read (and checked) before anything
    is logged."""
    runs = {"run": run_dir if isinstance(run_dir, RunDir) else load_run(run_dir)}
    if overlay is not None:
        runs["overlay"] = overlay if isinstance(overlay, RunDir) else load_run(overlay)
    rec = open_stream(f"view-{runs['run'].path.name}", url=url,
                      save=str(save) if save else None,
                      prefixes=("", "overlay/") if overlay is not None else ("",))
    try:
        done = {name: log_run(rec, run, "" if name == "run" else "overlay/", view)
                for name, run in runs.items()}
    finally:
        lost = close_stream(rec, timeout=30.0)
    if lost:
        raise RuntimeError(f"the recording could not be written: {lost}")
    return done
