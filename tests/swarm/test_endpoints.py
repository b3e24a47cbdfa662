"""Zenoh endpoints from the command line (--listen, --connect) and the config
(transport.listen, transport.connect): checked before anything starts, exit 2 and one line.
`--listen tcp/999.1.1.1:1` and `--listen foo` ended in tracebacks (socket.gaierror,
zenoh.ZError). Only 127.0.0.1 is contacted here: the bind probes never send anything."""

from __future__ import annotations

import socket
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from cli_checks import one_line, swarm
from swarm import config


ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"

GOOD = ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:0", "udp/127.0.0.1:7447", "tls/host-a:7447",
        "quic/[::1]:7447", "tcp/[::1]:0", "tcp/[fe80::1%eth0]:7447", "tcp/localhost:1",
        "tcp/a.b-c.example:65535", "tcp/127.0.0.1:7447#retry_period_init_ms=20",
        "tcp/127.0.0.1:7447?prio=1-7#x=1", "unixsock-stream//tmp/swarm.sock"]
BAD = {
    "foo": "expected an endpoint <protocol>/<host>:<port>",
    "http/127.0.0.1:80": "the protocol one of tcp, udp, tls, quic, unixsock-stream",
    "tcp/999.1.1.1:1": "expected a host that is an IP address",
    "tcp/1.2.3:1": "expected a host that is an IP address",
    "tcp/::1:7447": "expected a host that is an IP address (IPv6 in brackets, [::1])",
    "tcp/[::g]:7447": "expected a host",
    "tcp/a_b:1": "expected a host",
    "tcp/-a:1": "expected a host",
    "tcp/" + "a" * 64 + ":1": "expected a host",
    "tcp/host": "(a port is needed)",
    "tcp/:7447": "(a port is needed)",
    "tcp/127.0.0.1:65536": "expected a port 0-65535",
    "tcp/127.0.0.1:-1": "expected a port 0-65535",
    "tcp/127.0.0.1:http": "expected a port 0-65535",
    "tcp/127.0.0.1:\u0661": "expected a port 0-65535",  # an Arabic-Indic digit
    "unixsock-stream/": "expected unixsock-stream/<path of the socket>",
}


@pytest.mark.parametrize("endpoint", GOOD)
def test_endpoints_that_are_accepted(endpoint: str) -> None:
    assert config.endpoint_problem(endpoint) is None


@pytest.mark.parametrize("endpoint", list(BAD))
def test_endpoints_that_are_refused(endpoint: str) -> None:
    problem = config.endpoint_problem(endpoint)
    assert problem and BAD[endpoint] in problem, problem
    assert problem.endswith(f", got {config.clip(repr(endpoint))}")


def test_port_zero_cannot_be_dialled() -> None:
    assert config.endpoint_problem("tcp/127.0.0.1:0", dial=False) is None
    assert "expected a port 1-65535" in config.endpoint_problem("tcp/127.0.0.1:0", dial=True)


def test_not_a_string() -> None:
    assert "expected an endpoint string" in config.endpoint_problem(7)








def _check_cases(tmp_path: Path, cases: list[tuple[list[str], str]]) -> None:
    """Run ``swarm <command> PAPER <args>`` for each case at once: each must fail with one
    line holding its fragment, and leave no run directory."""
    def run(k: int) -> subprocess.CompletedProcess:
        command, *args = cases[k][0]
        out = ["--out", str(tmp_path / f"out{k}")] if command == "up" else []
        return swarm(command, str(PAPER), *args, *out)

    with ThreadPoolExecutor(max_workers=len(cases)) as pool:
        procs = list(pool.map(run, range(len(cases))))
    for (_, fragment), proc in zip(cases, procs):
        one_line(proc, 2, fragment)
    assert list(tmp_path.iterdir()) == []  # nothing started, no run directory


@pytest.mark.slow
def test_cli_endpoints_are_checked_before_the_start(tmp_path: Path) -> None:
    with socket.socket() as taken:  # a port in use on loopback
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        _check_cases(tmp_path, [
            (["up", "--listen", "tcp/999.1.1.1:1"], "--listen: expected a host"),
            (["up", "--listen", "foo"], "--listen: expected an endpoint"),
            (["up", "--listen", f"tcp/127.0.0.1:{port}"],
             f"--listen: cannot listen on 'tcp/127.0.0.1:{port}' (Address already in use)"),
        ])


@pytest.mark.slow
def test_cli_endpoints_more_cases(tmp_path: Path) -> None:
    _check_cases(tmp_path, [
        (["up", "--connect", "foo"], "--connect: expected an endpoint"),
        (["up", "--connect", "tcp/127.0.0.1:0"], "--connect: expected a port 1-65535"),
        (["up", "--listen", "tcp/127.0.0.1:0"], "--listen: expected a port 1-65535"),
        (["up", "--listen", "tcp/192.0.2.1:7447"],  # TEST-NET-1: no address of ours
         "--listen: cannot listen on 'tcp/192.0.2.1:7447'"),
        (["up", "--set", 'transport.listen=["tcp/192.0.2.1:0"]'],
         "transport.listen: cannot listen on 'tcp/192.0.2.1:0'"),
        (["agent", "--id", "2", "--run-id", "x", "--connect", "tcp/127.0.0.1:99999"],
         "--connect: expected a port 1-65535"),
        (["world", "--run-id", "x", "--listen", "udp/300.0.0.1:1"], "--listen: expected a host"),
    ])


@pytest.mark.slow
def test_a_long_endpoint_is_echoed_cut() -> None:
    proc = swarm("up", str(PAPER), "--listen", "tcp/" + "9" * 100_000 + ":1")
    one_line(proc, 2, "--listen: expected a host")
    assert len(proc.stderr) < 300


def test_check_listen_accepts_what_can_be_bound() -> None:
    from swarm.bus.endpoints import listen_problem

    assert listen_problem("--listen", ["tcp/127.0.0.1:0", "udp/127.0.0.1:0", "tls/localhost:0",
                                       "unixsock-stream//tmp/x.sock"]) is None


# ---- what a process dials answers -----------------------------------------------------------------


@pytest.fixture
def quick_dial(monkeypatch: pytest.MonkeyPatch) -> float:
    """A probe of half a second (DIAL_WAIT, 10 s, gives a hub started at the same moment time
    to listen)."""
    from swarm.bus import zenoh_bus

    monkeypatch.setattr(zenoh_bus, "DIAL_WAIT", 0.5)
    return 0.5


@pytest.mark.slow
@pytest.mark.parametrize("role", [["up"], ["agent", "--id", "2", "--run-id", "x"],
                                  ["world", "--run-id", "x"], ["monitor", "--run-id", "x"]],
                         ids=lambda r: r[0])
def test_nothing_answering_at_connect_is_said_at_once(tmp_path: Path, quick_dial: float,
                                                      role: list[str]) -> None:
    """swarm up --connect to a dead endpoint waited 60 s and listed unwired processes without
    naming it; a role started by hand waited for a start that never came."""
    from cli_checks import run_main
    from swarm.bus.zenoh_bus import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    proc = run_main([role[0], str(PAPER), *role[1:], "--connect", ep,
                     *(["--out", str(out)] if role[0] == "up" else [])])
    assert one_line(proc, 2) == (f"error: --connect: nothing answers at {ep!r} (Connection "
                                 f"refused; tried for 0.5 s)")
    assert not out.exists()


@pytest.mark.slow
def test_nothing_answering_at_transport_connect_is_said_at_once(tmp_path: Path,
                                                                quick_dial: float) -> None:
    from cli_checks import run_main
    from swarm.bus.zenoh_bus import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = run_main(["agent", str(PAPER), "--id", "3", "--run-id", "x", "--set",
                     f'transport.connect=["{ep}"]'])
    one_line(proc, 2, f"transport.connect: nothing answers at {ep!r}")


@pytest.mark.slow
def test_a_listener_answers_the_probe_even_a_late_one(tmp_path: Path) -> None:
    """The probe retries until its wait is over: a hub started beside the process dialling it
    (examples/join_agent.py) is found once it listens."""
    import threading

    from swarm.bus.zenoh_bus import unreachable

    with socket.socket() as now:
        now.bind(("127.0.0.1", 0))
        now.listen()
        assert unreachable(f"tcp/127.0.0.1:{now.getsockname()[1]}#x=1", 5.0) is None
        assert unreachable(f"tls/127.0.0.1:{now.getsockname()[1]}", 5.0) is None  # its TCP
    late = socket.socket()
    late.bind(("127.0.0.1", 0))
    timer = threading.Timer(0.5, late.listen)
    timer.start()
    try:
        assert unreachable(f"tcp/127.0.0.1:{late.getsockname()[1]}", 30.0) is None
    finally:
        timer.join()
        late.close()
    path = tmp_path / "hub.sock"
    with socket.socket(socket.AF_UNIX) as unix:
        unix.bind(str(path))
        unix.listen()
        assert unreachable(f"unixsock-stream/{path}", 5.0) is None
    assert unreachable("udp/127.0.0.1:1", 0.1) is None  # no connection to probe
