"""Who dials whom (swarm/engines/processes/topology.py): the choice of topology, the sparse
graph, the endpoints each spawned process gets, and the two mistakes the CLI refuses."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from cli_checks import one_line, swarm
from swarm import config
from swarm.bus.endpoints import split_endpoint
from swarm.bus import security
from swarm.engines.processes import topology
from swarm.bus.zenoh_bus import free_port, free_ports

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"


def _cfg(**transport) -> dict:
    cfg = config.load(PAPER)
    cfg["transport"].update(transport)
    return cfg


@pytest.mark.parametrize("asked, external, want", [
    ("auto", set(), "sparse"),
    ("auto", {("agent", 3)}, "mesh"),
    ("mesh", set(), "mesh"),
    ("mesh", {("world", 0)}, "mesh"),
    ("sparse", set(), "sparse"),
])
def test_resolve(asked: str, external: set, want: str) -> None:
    assert topology.resolve(_cfg(topology=asked), external) == want


def test_sparse_with_processes_started_by_hand_is_refused() -> None:
    with pytest.raises(ValueError, match="'sparse' needs every process spawned by swarm up"):
        topology.resolve(_cfg(topology="sparse"), {("agent", 2)})


def test_default_is_auto() -> None:
    assert config.load(PAPER)["transport"]["topology"] == "auto"


def test_dials_distributed_law_chain() -> None:
    got = topology.dials([-1, 0, 1, 2], communicated=False)
    world = ("world", 0)
    assert got[world] == []
    assert all(got[("agent", i)] == [world] for i in range(1, 5))
    assert got[("monitor", 0)] == [world, *(("agent", i) for i in range(1, 5))]
    assert got[("recorder", 0)] == [world]


def test_dials_communicated_law_tree() -> None:
    # 1 leads 2 and 3; 4 follows 2: each follower dials its parent, the leader no one else
    got = topology.dials([-1, 0, 0, 1], communicated=True)
    world = ("world", 0)
    assert got[("agent", 1)] == [world]
    assert got[("agent", 2)] == [world, ("agent", 1)]
    assert got[("agent", 3)] == [world, ("agent", 1)]
    assert got[("agent", 4)] == [world, ("agent", 2)]


NAMES = [("world", 0), ("agent", 1), ("agent", 2), ("agent", 3), ("monitor", 0),
         ("recorder", 0)]


def test_mesh_plan_is_the_hub_and_ephemeral_ports() -> None:
    plan = topology.plan("mesh", NAMES, ["tcp/127.0.0.1:7447"], ["tcp/127.0.0.1:0"],
                         [-1, 0, 1], communicated=True)
    for name in NAMES:
        assert plan.args(name) == ["--listen", "tcp/127.0.0.1:0",
                                   "--connect", "tcp/127.0.0.1:7447"]


@pytest.mark.parametrize("proto", ["tcp", "tls"])
def test_sparse_plan_gives_each_process_its_port_and_whom_to_dial(proto: str) -> None:
    hub = [f"{proto}/127.0.0.1:7447"]
    plan = topology.plan("sparse", NAMES, hub, [f"{proto}/127.0.0.1:0"], [-1, 0, 1],
                         communicated=True)
    listen = {name: plan.listen[name] for name in NAMES}
    ports = [int(eps[0].rsplit(":", 1)[1]) for eps in listen.values()]
    assert len(set(ports)) == len(NAMES) and 0 not in ports  # one fixed port each
    assert all(eps[0].startswith(f"{proto}/127.0.0.1:") for eps in listen.values())
    at = {name: eps[0] + topology.RETRY for name, eps in listen.items()}
    assert plan.connect[("world", 0)] == hub
    assert plan.connect[("agent", 1)] == [*hub, at[("world", 0)]]
    assert plan.connect[("agent", 3)] == [*hub, at[("world", 0)], at[("agent", 2)]]
    assert plan.connect[("monitor", 0)] == [*hub, at[("world", 0)],
                                            *(at[("agent", i)] for i in (1, 2, 3))]
    assert plan.connect[("recorder", 0)] == [*hub, at[("world", 0)]]


def test_datagrams_give_data_processes_a_udp_link_dialled_after_the_tcp_one() -> None:
    """network.protocol = 'udp': the world and the agents listen on udp/ too (same port, their
    own namespace's address); an agent dials each data peer's tcp/ first and waits for it
    (TCP_FIRST), then its udp/; the monitor and recorder carry no data: tcp/ only."""
    hosts = {("world", 0): "10.9.0.2", ("monitor", 0): "10.9.0.2", ("recorder", 0): "10.9.0.2",
             **{("agent", i): f"10.9.0.{10 + i}" for i in (1, 2, 3)}}
    hub = ["tcp/10.9.0.1:7447"]
    plan = topology.plan("sparse", NAMES, hub, ["tcp/127.0.0.1:0"], [-1, 0, 1],
                         communicated=True, host_of=hosts.__getitem__, datagrams=True)
    port = {n: plan.listen[n][0].rsplit(":", 1)[1] for n in NAMES}
    for n in NAMES:
        tcp = f"tcp/{hosts[n]}:{port[n]}"
        udp = [f"udp/{hosts[n]}:{port[n]}"] if n[0] in ("world", "agent") else []
        assert plan.listen[n] == [tcp, *udp]
    retry = topology.RETRY
    hub_ = [hub[0] + retry]  # dialled again after a lost handshake
    tcp = {n: f"tcp/{hosts[n]}:{port[n]}" for n in NAMES}
    udp = {n: f"udp/{hosts[n]}:{port[n]}" for n in NAMES}
    world, a2 = ("world", 0), ("agent", 2)
    assert plan.connect[("agent", 3)] == [*hub_, tcp[world] + retry + topology.TCP_FIRST,
                                          tcp[a2] + retry + topology.TCP_FIRST,
                                          udp[world] + retry, udp[a2] + retry]
    assert plan.connect[world] == hub_
    assert plan.connect[("monitor", 0)] == [*hub_, tcp[world] + retry,
                                            *(tcp[("agent", i)] + retry for i in (1, 2, 3))]
    for shape, host_of in (("mesh", hosts.__getitem__), ("sparse", None)):
        with pytest.raises(ValueError, match="datagrams need the sparse topology"):
            topology.plan(shape, NAMES, hub, ["tcp/10.9.0.1:0"], [-1, 0, 1], True,
                          host_of=host_of, datagrams=True)


def test_sparse_ports_are_distinct_and_not_the_hubs() -> None:
    names = [("agent", i) for i in range(1, 201)]
    hub = free_port()
    plan = topology.plan("sparse", names, [f"tcp/127.0.0.1:{hub}"], ["tcp/127.0.0.1:0"],
                         [-1] + [0] * 199, communicated=False)
    ports = [int(plan.listen[n][0].rsplit(":", 1)[1]) for n in names]
    assert len(set(ports)) == len(ports) and hub not in ports


def test_free_ports_skips_what_it_must_avoid() -> None:
    first = free_ports("127.0.0.1", 5)
    again = free_ports("127.0.0.1", 5, avoid=set(first))
    assert len(set(first)) == 5 and not set(first) & set(again)


def test_reserved_ports_are_kept_from_the_next_run(tmp_path, monkeypatch) -> None:
    registry = tmp_path / "ports.json"
    first = topology.reserve_ports("127.0.0.1", 50, registry=registry)
    asked: list[set] = []

    def fake_free_ports(host: str, count: int, avoid: set = frozenset()) -> list[int]:
        asked.append(set(avoid))
        return free_ports(host, count, avoid)

    monkeypatch.setattr(topology, "free_ports", fake_free_ports)
    second = topology.reserve_ports("127.0.0.1", 50, {7447}, registry=registry)
    assert asked == [set(first) | {7447}]  # the first run's ports are not the OS's to give
    assert not set(first) & set(second)
    assert set(json.loads(registry.read_text())) == {str(p) for p in first + second}


def test_old_and_damaged_reservations_are_dropped(tmp_path) -> None:
    registry = tmp_path / "ports.json"
    registry.write_text("not json")
    topology.reserve_ports("127.0.0.1", 3, registry=registry)  # a damaged file: start afresh
    registry.write_text(json.dumps({"40000": 0.0}))  # picked long ago
    topology.reserve_ports("127.0.0.1", 3, registry=registry)
    assert "40000" not in json.loads(registry.read_text())


@pytest.mark.slow
def test_concurrent_supervisors_never_share_a_port(tmp_path) -> None:
    """Many processes reserving at once, as parallel runs of a sweep start."""
    code = ("import sys, json; from pathlib import Path; from swarm.engines.processes import topology; "
            "print(json.dumps(topology.reserve_ports('127.0.0.1', 20, "
            "registry=Path(sys.argv[1]))))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "ports.json")],
                              stdout=subprocess.PIPE, text=True, cwd=ROOT) for _ in range(6)]
    picks = [json.loads(p.communicate(timeout=60)[0]) for p in procs]
    every = [port for pick in picks for port in pick]
    assert len(every) == 120 and len(set(every)) == 120


@pytest.mark.parametrize("endpoint, want", [
    ("tcp/127.0.0.1:7447", ("tcp", "127.0.0.1", "7447")),
    ("tls/[::1]:0#retry_period_init_ms=20", ("tls", "[::1]", "0")),
    ("tcp/host-a", ("tcp", "host-a", "")),
])
def test_split_endpoint(endpoint: str, want: tuple) -> None:
    assert split_endpoint(endpoint) == want


def test_sparse_plan_on_ipv6_loopback() -> None:
    plan = topology.plan("sparse", NAMES[:2], ["tcp/[::1]:7447"], ["tcp/[::1]:0"], [-1],
                         communicated=False)
    assert plan.listen[("agent", 1)][0].startswith("tcp/[::1]:")


def test_sparse_processes_turn_gossip_off() -> None:
    sparse = security.zenoh_settings(_cfg(topology="sparse"), "agent", 2)
    assert sparse["scouting/gossip/enabled"] is False and sparse["scouting/delay"] == 0
    for asked in ("auto", "mesh"):
        settings = security.zenoh_settings(_cfg(topology=asked), "agent", 2)
        assert "scouting/gossip/enabled" not in settings and "scouting/delay" not in settings








@pytest.mark.slow
def test_cli_refuses_sparse_with_external(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = swarm("up", str(PAPER), "--out", str(out), "--no-live", "--external", "agent:2",
                  "--set", "transport.topology=sparse", cwd=ROOT)
    one_line(proc, 2, "transport.topology = 'sparse'", "expected 'auto' or 'mesh'")
    assert not out.exists()  # refused before anything was started or written


@pytest.mark.slow
def test_cli_refuses_sparse_for_a_process_started_by_hand(tmp_path: Path) -> None:
    proc = swarm("agent", str(PAPER), "--id", "2", "--run-id", "x", "--set",
                  "transport.topology=sparse", cwd=ROOT)
    one_line(proc, 2, "transport.topology = 'sparse'", "expected 'auto' or 'mesh'")


# ---- the port registry: damaged or foreign files, a private folder ------------------------------

DAMAGED = {
    "not-json": b"not json",
    "a-list": b"[40000, 40001]",
    "a-number": b"7",
    "text-times": json.dumps({"40000": "yesterday"}).encode(),
    "null-times": json.dumps({"40000": None}).encode(),
    "bool-times": json.dumps({"40000": True}).encode(),
    "infinite-times": b'{"40000": Infinity}',
    "port-not-a-number": json.dumps({"http": 1.0}).encode(),
    "port-out-of-range": json.dumps({"70000": 1.0}).encode(),
    "port-huge": json.dumps({"9" * 5000: 1.0}).encode(),
    "not-utf8": b"\xff\xfe{",
    "deep": b"[" * 100_000,
}


@pytest.mark.parametrize("content", list(DAMAGED.values()), ids=list(DAMAGED))
def test_a_damaged_registry_is_moved_aside_and_started_afresh(tmp_path, content) -> None:
    registry = tmp_path / "ports.json"
    registry.write_bytes(content)
    ports = topology.reserve_ports("127.0.0.1", 3, registry=registry)
    assert len(set(ports)) == 3
    assert set(json.loads(registry.read_text())) == {str(p) for p in ports}
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("ports.json.damaged-")]
    assert len(aside) == 1 and aside[0].read_bytes() == content  # kept for a look


def test_a_directory_in_place_of_the_registry_or_its_lock(tmp_path) -> None:
    registry = tmp_path / "ports.json"
    registry.mkdir()
    (registry / "x").write_text("")
    registry.with_suffix(".lock").mkdir()
    ports = topology.reserve_ports("127.0.0.1", 2, registry=registry)
    assert registry.is_file() and set(json.loads(registry.read_text())) == {str(p) for p in ports}
    assert registry.with_suffix(".lock").is_file()


def test_a_link_in_place_of_the_registry_is_not_followed(tmp_path) -> None:
    target = tmp_path / "elsewhere.json"
    target.write_text(json.dumps({"40000": 1.0}))
    registry = tmp_path / "ports.json"
    registry.symlink_to(target)
    ports = topology.reserve_ports("127.0.0.1", 2, registry=registry)
    assert target.read_text() == json.dumps({"40000": 1.0})  # untouched
    assert not registry.is_symlink()
    assert set(json.loads(registry.read_text())) == {str(p) for p in ports}


def test_an_unwritable_registry_still_gives_ports(tmp_path, monkeypatch) -> None:
    registry = tmp_path / "ports.json"

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(topology, "_write_registry", lambda path, held: None)
    assert len(topology.reserve_ports("127.0.0.1", 2, registry=registry)) == 2
    monkeypatch.setattr(topology.os, "open", refuse)  # not even the lock file
    assert len(topology.reserve_ports("127.0.0.1", 2, registry=registry)) == 2


def test_the_registry_lives_in_a_private_folder(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(topology.tempfile, "gettempdir", lambda: str(tmp_path))
    folder = topology.registry_dir()
    assert folder == tmp_path / f"swarm-{os.getuid()}"
    st = folder.lstat()
    assert st.st_uid == os.getuid() and stat.S_IMODE(st.st_mode) == 0o700
    topology.reserve_ports("127.0.0.1", 2)
    assert (folder / "ports.json").is_file()
    assert stat.S_IMODE((folder / "ports.json").stat().st_mode) == 0o600
    folder.chmod(0o777)  # loosened: tightened again
    assert topology.registry_dir() == folder and stat.S_IMODE(folder.stat().st_mode) == 0o700


def test_xdg_runtime_dir_is_preferred_when_it_is_ours(tmp_path, monkeypatch) -> None:
    runtime = tmp_path / "runtime"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    monkeypatch.setattr(topology.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    assert topology.registry_dir() == runtime / "swarm"
    monkeypatch.setenv("XDG_RUNTIME_DIR", "relative/path")  # not a usable one: the temp folder
    assert topology.registry_dir() == tmp_path / "tmp" / f"swarm-{os.getuid()}"


def test_a_link_or_a_file_in_place_of_the_folder_is_not_used(tmp_path, monkeypatch) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(topology.tempfile, "gettempdir", lambda: str(tmp_path))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    (tmp_path / f"swarm-{os.getuid()}").symlink_to(elsewhere)
    assert topology.registry_dir() is None
    assert len(topology.reserve_ports("127.0.0.1", 2)) == 2  # picked without the registry
    assert list(elsewhere.iterdir()) == []


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to give a folder to another user")
def test_a_folder_of_another_user_is_not_used(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(topology.tempfile, "gettempdir", lambda: str(tmp_path))
    foreign = tmp_path / f"swarm-{os.getuid()}"
    foreign.mkdir(mode=0o700)
    os.chown(foreign, 65534, 65534)  # made by someone else before us
    assert topology.registry_dir() is None
    assert len(topology.reserve_ports("127.0.0.1", 2)) == 2
    assert list(foreign.iterdir()) == []
    assert "no private folder for the port registry" in capsys.readouterr().err
    runtime = tmp_path / "runtime"  # nor an XDG_RUNTIME_DIR that is not ours
    runtime.mkdir(mode=0o700)
    os.chown(runtime, 65534, 65534)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert topology.registry_dir() is None and not (runtime / "swarm").exists()


@pytest.mark.slow
def test_swarm_up_runs_with_a_damaged_registry(tmp_path: Path) -> None:
    """A damaged registry made every swarm up fail with a traceback; now the run goes on."""
    temp = tmp_path / "tmp"
    folder = temp / f"swarm-{os.getuid()}"
    folder.mkdir(parents=True, mode=0o700)
    (folder / "ports.json").write_text(json.dumps({"40000": "not a time"}))
    (folder / "ports.lock").mkdir()
    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"} | {"TMPDIR": str(temp)}
    proc = subprocess.run([sys.executable, "-m", "swarm", "up", str(PAPER), "--out",
                           str(tmp_path / "run"), "--no-live", "--no-plots", "--set",
                           "run.duration=0.05"], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert (tmp_path / "run" / "trajectory.npz").is_file()
    held = json.loads((folder / "ports.json").read_text())
    assert len(held) == 7 and "40000" not in held  # world, 4 agents, monitor, recorder
