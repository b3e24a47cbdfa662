"""swarm.bus.kernel: the route and namespace settings for lossy links. Through a stand-in for
`ip`, `sysctl` and `test` (the prefix a caller puts before each command), and, as root, in a
network namespace the test makes and deletes."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from swarm.bus import kernel

ROUTE = {"dst": "10.231.7.0/24", "dev": "va", "protocol": "kernel", "scope": "link",
         "prefsrc": "10.231.7.1", "flags": []}

FAKE = """
import json, sys
log, routes, has_rto_max = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
args = sys.argv[4:]
with open(log, "a") as f:
    f.write(json.dumps(args) + "\\n")
if args[:3] == ["ip", "-j", "route"]:
    print(routes)
elif args[0] == "test":
    sys.exit(0 if has_rto_max or not args[-1].endswith("tcp_rto_max_ms") else 1)
"""


def _fake(tmp_path: Path, routes: list[dict], has_rto_max: bool = True) -> tuple[list, Path]:
    script, log = tmp_path / "fake.py", tmp_path / "calls.jsonl"
    script.write_text(FAKE)
    return [sys.executable, str(script), str(log), json.dumps(routes),
            "1" if has_rto_max else "0"], log


def _calls(log: Path) -> list[list[str]]:
    return [json.loads(line) for line in log.read_text().splitlines()]


def test_the_route_keeps_its_attributes_and_gets_the_floor_and_quick_acks() -> None:
    assert kernel.route_command(ROUTE, 2) == [
        "route", "replace", "10.231.7.0/24", "dev", "va", "proto", "kernel", "scope", "link",
        "src", "10.231.7.1", "rto_min", "2ms", "quickack", "1"]
    assert kernel.route_command({**ROUTE, "gateway": "10.231.7.9", "metric": 5}, 5,
                                quickack=False)[3:] == [
        "via", "10.231.7.9", "dev", "va", "proto", "kernel", "scope", "link", "src",
        "10.231.7.1", "metric", "5", "rto_min", "5ms"]
    for bad in (0, 1.5, True, "5"):
        with pytest.raises(ValueError, match="rto_min_ms"):
            kernel.route_command(ROUTE, bad)


def test_tune_route_replaces_the_route_it_finds(tmp_path: Path) -> None:
    prefix, log = _fake(tmp_path, [ROUTE])
    ran = kernel.tune_route(prefix, "10.231.7.0/24", "va")
    assert _calls(log) == [["ip", "-j", "route", "show", "10.231.7.0/24", "dev", "va"],
                           ["ip", *kernel.route_command(ROUTE)]]
    assert ran == [*prefix, "ip", *kernel.route_command(ROUTE)]
    prefix, _ = _fake(tmp_path, [])
    with pytest.raises(RuntimeError, match="no route to 10.231.7.0/24 through va"):
        kernel.tune_route(prefix, "10.231.7.0/24", "va")


@pytest.mark.slow
@pytest.mark.parametrize("has_rto_max", [True, False])
def test_tune_namespace_caps_the_backoff_where_the_kernel_can(tmp_path: Path,
                                                              has_rto_max: bool) -> None:
    prefix, log = _fake(tmp_path, [], has_rto_max)
    kernel.tune_namespace(prefix)
    sets = [c[3] for c in _calls(log) if c[0] == "sysctl"]
    want = [f"{k}={v}" for k, v in kernel.namespace_settings().items()
            if has_rto_max or not k.endswith("rto_max_ms")]
    assert sets == want
    assert "net.ipv4.tcp_syn_retries=20" in sets and "net.ipv4.tcp_synack_retries=20" in sets


@pytest.mark.timeout(60)
def test_in_a_network_namespace_of_its_own(tmp_path: Path) -> None:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2 (ip)")
    ns = f"swk-{secrets.token_hex(3)}"
    if subprocess.run(["ip", "netns", "add", ns], capture_output=True).returncode != 0:
        pytest.skip("cannot create a network namespace")
    prefix = ["ip", "netns", "exec", ns]
    try:
        for cmd in (["ip", "link", "add", "d0", "type", "veth", "peer", "name", "d1"],
                    ["ip", "addr", "add", "10.233.9.1/24", "dev", "d0"],
                    ["ip", "link", "set", "d0", "up"]):
            subprocess.run([*prefix, *cmd], check=True, capture_output=True)
        kernel.tune_route(prefix, "10.233.9.0/24", "d0")
        shown = subprocess.run([*prefix, "ip", "route", "show", "10.233.9.0/24"],
                               capture_output=True, text=True, check=True).stdout
        assert "rto_min lock 2ms quickack 1" in shown and "src 10.233.9.1" in shown
        kernel.tune_namespace(prefix)
        got = subprocess.run([*prefix, "sysctl", "-n", "net.ipv4.tcp_syn_retries"],
                             capture_output=True, text=True, check=True).stdout.strip()
        assert got == "20"
    finally:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
