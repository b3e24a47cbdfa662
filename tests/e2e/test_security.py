"""Runs across machines, secured: TLS and mutual TLS, user/password authentication, and access
control under which a process may publish only on its own keys (swarm/bus/security.py)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import make_certs
from deadlines import deadline

from swarm import config
from swarm.wire import keys
from swarm.bus import security
from swarm.bus.zenoh_bus import ZenohBus, free_port
from swarm.wire.codec import decode, encode
from swarm.wire.messages import Command

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]  # real processes: not the fast tier


def _swarm(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=deadline(timeout))


def _users(tmp: Path, n: int = 4) -> Path:
    path = tmp / "users.txt"
    done = _swarm("users", "--agents", str(n), "--out", str(path))
    assert done.returncode == 0, done.stderr
    return path


def _secured(tmp: Path, *, tls: bool = True, mutual: bool = True, acl: bool = True) -> Path:
    """paper.toml (1 s) with the users file, certificates and access control switched on."""
    text = PAPER.read_text().replace("duration = 20.0", "duration = 1.0")
    assert "duration = 1.0" in text
    users = _users(tmp)
    extra = f'\n[transport.auth]\nusers = "{users.name}"\n'
    if tls:
        certs = make_certs(tmp / "certs")
        extra += (f'\n[transport.tls]\nca = "certs/{certs["ca"].name}"\n'
                  f'cert = "certs/{certs["cert"].name}"\nkey = "certs/{certs["key"].name}"\n'
                  f'mutual = {"true" if mutual else "false"}\n')
    cfg = tmp / "secured.toml"
    body, sep, rest = text.partition("[[agents]]")
    head = body + (f"\n[transport]\naccess_control = {'true' if acl else 'false'}\n" + extra)
    cfg.write_text(head + "\n" + sep + rest)
    return cfg


# ---- the users file and config errors ------------------------------------------------------


def test_users_file_has_every_process_and_is_private(tmp_path: Path) -> None:
    path = _users(tmp_path, 3)
    users = security.read_users(path)
    assert sorted(users) == sorted(["supervisor", "world", "monitor", "recorder", "agent-1",
                                    "agent-2", "agent-3"])
    assert len(set(users.values())) == len(users)  # fresh passwords, not one shared
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    again = _swarm("users", "--agents", "3", "--out", str(path))
    assert again.returncode == 2 and "exists" in again.stderr  # never overwrites passwords


@pytest.mark.parametrize("edit, where", [
    ("access_control_without_auth", "transport.access_control: expected a [transport.auth]"),
    ("users_missing_an_agent", "has no line for agent-4"),
    ("users_not_a_file", "transport.auth.users: cannot read"),
    ("ca_not_pem", "transport.tls.ca"),
])
def test_security_config_mistakes_are_one_line_exit_2(tmp_path: Path, edit: str,
                                                      where: str) -> None:
    cfg = _secured(tmp_path)
    text = cfg.read_text()
    if edit == "access_control_without_auth":
        text = text.replace("[transport.auth]\n", "[transport.unused]\n").replace(
            "[transport.unused]\nusers", "#users")
    elif edit == "users_missing_an_agent":
        users = tmp_path / "users.txt"
        users.write_text("".join(line + "\n" for line in users.read_text().splitlines()
                                 if not line.startswith("agent-4:")))
    elif edit == "users_not_a_file":
        text = text.replace('users = "users.txt"', 'users = "nowhere.txt"')
    elif edit == "ca_not_pem":
        (tmp_path / "certs" / "ca.pem").write_text("not a certificate\n")
    cfg.write_text(text)
    done = _swarm("up", str(cfg), "--out", str(tmp_path / "run"), "--no-plots", "--no-live")
    assert done.returncode == 2, done.stderr
    assert where in done.stderr and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1, done.stderr


def test_a_tls_endpoint_without_tls_settings_is_refused(tmp_path: Path) -> None:
    done = _swarm("up", str(PAPER), "--out", str(tmp_path / "run"), "--no-plots", "--no-live",
                  "--listen", "tls/127.0.0.1:7447")
    assert done.returncode == 2
    assert "expected a [transport.tls] table" in done.stderr and "Traceback" not in done.stderr


# ---- sessions: authentication and access control --------------------------------------------


def _bus(cfg: dict, role: str, ident: int, listen: list[str] | None = None,
         connect: list[str] | None = None, password: str | None = None) -> ZenohBus:
    extra = security.zenoh_settings(cfg, role, ident)
    if password is not None:
        extra["transport/auth/usrpwd"] = dict(extra["transport/auth/usrpwd"], password=password)
    return ZenohBus(listen=listen, connect=connect, extra=extra)


def _command(agent: int, seq: int) -> bytes:
    return encode(Command(agent, seq, seq, 0.0, np.full(3, 7.0), 0.0))


def _collect(inbox, until, deadline_s: float = 20.0) -> list[tuple[str, int]]:
    """Items (key, seq) until ``until(items)`` holds; the deadline only bounds a failure."""
    got: list[tuple[str, int]] = []
    end = time.monotonic() + deadline(deadline_s)
    while not until(got):
        assert time.monotonic() < end, f"only got {got}"
        item = inbox.get(timeout=0.1)
        if item is not None and isinstance(item[1], bytes):
            got.append((item[0], decode(item[1], Command).seq))
    return got


@pytest.mark.parametrize("acl", [True, False])
def test_a_forged_publish_is_refused_under_access_control(tmp_path: Path, acl: bool) -> None:
    """A session signed in as agent 2 publishes a command on agent 3's key, then one on its
    own. With access control the world's session gets only its own; without (the control
    case, showing that the test can fail), it gets both."""
    cfg = config.load(_secured(tmp_path, tls=False, acl=acl))
    port = free_port()
    hub = [f"tcp/127.0.0.1:{port}"]
    run = "acl-test"
    with _bus(cfg, "world", 0, listen=hub) as world, \
            _bus(cfg, "agent", 2, connect=hub) as agent2:
        inbox = world.inbox([keys.cmd(run, "*")])
        own = agent2.publisher(keys.cmd(run, 2))
        forged = agent2.publisher(keys.cmd(run, 3))
        # Routes form asynchronously: repeat own commands until one is heard (a retransmit
        # timer), then send the forged one followed by one more own command.
        seq = 0
        end = time.monotonic() + deadline(20)
        while True:
            own(_command(2, seq))
            item = inbox.get(timeout=0.1)
            if item is not None:
                break
            seq += 1
            assert time.monotonic() < end, "no route from agent 2 to the world"
        forged(_command(3, 1000))
        own(_command(2, 2000))
        got = _collect(inbox, lambda g: any(s == 2000 for _, s in g))
    assert (keys.cmd(run, 3), 1000) in got if not acl else \
        all(k == keys.cmd(run, 2) for k, _ in got)


def test_a_wrong_password_never_joins(tmp_path: Path) -> None:
    cfg = config.load(_secured(tmp_path, tls=False, acl=False))
    hub = [f"tcp/127.0.0.1:{free_port()}"]
    run = "auth-test"
    with _bus(cfg, "world", 0, listen=hub) as world, \
            _bus(cfg, "agent", 3, connect=hub, password="not-the-password") as stranger, \
            _bus(cfg, "agent", 2, connect=hub) as agent2:
        inbox = world.inbox([keys.cmd(run, "*")])
        bad = stranger.publisher(keys.cmd(run, 3))
        good = agent2.publisher(keys.cmd(run, 2))
        seq = 0
        got: list[tuple[str, int]] = []
        end = time.monotonic() + deadline(20)
        while sum(k == keys.cmd(run, 2) for k, _ in got) < 20:
            assert time.monotonic() < end, got
            bad(_command(3, seq))
            good(_command(2, seq))
            seq += 1
            item = inbox.get(timeout=0.05)
            if item is not None:
                got.append((item[0], decode(item[1], Command).seq))
    assert all(k == keys.cmd(run, 2) for k, _ in got), got


# ---- a whole run, secured ------------------------------------------------------------------


@pytest.mark.parametrize("mutual", [True, False])
def test_a_secured_run_equals_its_in_process_twin(tmp_path: Path, mutual: bool) -> None:
    """(Mutual) TLS on every link, every process signed in, access control on: the run goes
    through (nothing legitimate is refused) and equals the in-process run bit for bit."""
    cfg = _secured(tmp_path, mutual=mutual)
    out = tmp_path / "run"
    done = _swarm("up", str(cfg), "--out", str(out), "--no-plots", "--no-live")
    assert done.returncode == 0, done.stderr
    s = json.loads((out / "summary.json").read_text())
    assert all(ep.startswith("tls/") for ep in s["endpoints"]["hub"]), s["endpoints"]
    assert s["ticks"] == s["monitor"]["ticks_checked"] == 1001
    assert s["monitor"]["agent_presence"] == []  # agents leaving at the end are not "gone"
    _assert_equals_in_process(cfg, out, tmp_path / "twin")


def _assert_equals_in_process(cfg: Path, out: Path, twin: Path) -> None:
    done = _swarm("up", str(cfg), "--engine", "inprocess", "--out", str(twin), "--no-plots")
    assert done.returncode == 0, done.stderr
    a, b = np.load(out / "trajectory.npz"), np.load(twin / "trajectory.npz")
    for name in ("p", "v", "u"):
        np.testing.assert_array_equal(a[name], b[name])


def test_the_two_machine_recipe_on_two_loopback_addresses(tmp_path: Path) -> None:
    """The recipe of docs/security.md: machine A (127.0.0.1) runs the supervisor with agents 3 and 4
    external; machine B (127.0.0.2, its own certificate from the same CA) starts them by
    hand. Mutual TLS, authentication and access control on; the run equals in-process."""
    cfg = _secured(tmp_path)
    b = make_certs(tmp_path / "certs", "127.0.0.2")
    hub = f"tls/127.0.0.1:{free_port()}"
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = [subprocess.Popen([sys.executable, "-m", "swarm", "up", str(cfg), "--out", str(out),
                               "--no-plots", "--no-live", "--listen", hub, "--run-id", "recipe",
                               "--external", "agent:3", "--external", "agent:4"],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True)]
    for i in (3, 4):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "swarm", "agent", str(cfg), "--id", str(i), "--run-id",
             "recipe", "--connect", hub, "--listen", "tls/127.0.0.2:0",
             "--set", f"transport.tls.cert={b['cert']}", "--set", f"transport.tls.key={b['key']}"],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    try:
        outs = [p.communicate(timeout=deadline(150)) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert [p.returncode for p in procs] == [0, 0, 0], [o[1][-800:] for o in outs]
    _assert_equals_in_process(cfg, out, tmp_path / "twin")
