"""network.namespaces: every agent behind a kernel link of its own (swarm.engines.processes.
netns), the kernel dropping packets on it; lockstep still equals the in-process run bit for
bit, and nothing of the run's network is left after it, after Ctrl-C, after a SIGKILL of the
supervisor.

Skipped, with the reason, when not root or without the tools. Every address is inside the
namespaces the run makes (and its uplink's end), in a /16 of 10.0.0.0/8 no route uses."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from deadlines import deadline

from cli_checks import one_line, run_main
from swarm import config, engines
from swarm.engines.processes.supervisor import EXIT_FAILED

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def _needs_namespaces(*more: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    for tool in ("ip", "nft", "setpriv", "unshare", "nsenter", *more):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (.ci/run installs nftables and iptables)")


def _links() -> set[str]:
    out = subprocess.run(["ip", "-br", "link"], capture_output=True, text=True).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    try:  # a zombie of ours is gone as a namespace holder
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _network(out: Path) -> dict:
    """The run's "network" event: its subnet, its namespaces' holders, its delay hold."""
    events = [json.loads(line) for line in (out / "events.jsonl").read_text().splitlines()]
    (net,) = [e for e in events if e["event"] == "network"]
    return net


def _left_behind(out: Path, before: set[str]) -> list[str]:
    """What of the run's network is still here, waiting (with a deadline) for the kernel,
    which frees a namespace a moment after its last process."""
    net = _network(out)
    end = time.monotonic() + deadline(30)
    while True:
        left = [f"holder {pid}" for pid in net["holders"] if not _gone(pid)]
        left += [f"delay hold {net['hold']}"] if net.get("hold") and not _gone(net["hold"]) \
            else []
        left += sorted(_links() - before)
        if not left or time.monotonic() > end:
            return left
        time.sleep(0.05)  # polling the kernel's cleanup, which has no event to wait on


def _against_in_process(tmp_path: Path, sets: list[str]):
    """A lockstep run across namespaces with ``sets`` (run.duration first), and the in-process
    run of the same scenario; their trajectories equal bit for bit. Returns both outcomes."""
    outcome = engines.get("processes").run(config.load(PAPER, sets), tmp_path / "net")
    assert outcome.code == 0, outcome.summary.get("failure")
    ref = engines.get("inprocess").run(config.load(PAPER, sets[:1]), tmp_path / "ref")
    with np.load(tmp_path / "net" / "trajectory.npz") as a, \
            np.load(tmp_path / "ref" / "trajectory.npz") as b:
        for key in ("p", "v", "u"):
            np.testing.assert_array_equal(a[key], b[key])
    return outcome, ref


def test_lockstep_across_lossy_kernel_links_equals_in_process(tmp_path) -> None:
    _needs_namespaces()
    before = _links()
    sets = ["run.duration=0.3", "network.namespaces=true", "network.loss=0.1",
            "network.rto_min=0.005"]
    outcome, ref = _against_in_process(tmp_path, sets)
    s = outcome.summary
    assert s["network"]["agents"]["3"]["loss"] == 0.1 and s["verdict"] == ref.summary["verdict"]
    assert s["endpoints"]["hub"][0].startswith("tcp/10.")
    for ident, link in s["network"]["agents"].items():  # the kernel's own counts
        p = link["packets"]
        for way in ("from_agent", "to_agent"):
            assert p[way] > 500, (ident, p)  # a few thousand: the share is near 10 %
            assert 0.05 < p[f"{way}_dropped"] / p[way] < 0.15, (ident, p)
    assert _left_behind(tmp_path / "net", before) == []


def test_kernel_loss_is_on_the_way_never_in_the_senders_own_stack(tmp_path) -> None:
    """A packet its own host drops is local congestion to TCP, retried after 200 ms whatever
    rto_min says: network.loss drops in the run's bridge, as a lossy radio would, on the
    agent's port only, both ways; nothing is filtered inside any process's namespace."""
    from swarm.engines.processes.netns import RunNetwork

    _needs_namespaces()
    net = RunNetwork(config.load(PAPER, ["network.namespaces=true",
                                         "agents[1].network.loss=0.25"]))
    net.up()
    try:
        inside = {name: subprocess.run([*net.holders[name].enter, "nft", "list", "ruleset"],
                                       capture_output=True, text=True, check=True).stdout
                  for name in ("core", "agent1", "agent2", "agent3", "agent4")}
        bridge = subprocess.run([*net.holders["run"].enter, "nft", "list", "ruleset"],
                                capture_output=True, text=True, check=True).stdout
        counted = net.packets()
    finally:
        net.down()
    assert all(not shown.strip() for shown in inside.values()), inside
    drops = [re.sub(r"counter packets \d+ bytes \d+", "counter", line.strip())
             for line in bridge.splitlines() if line.strip().endswith("drop")]
    assert drops == ['iifname "p2" numgen random mod 1000000 < 250000 counter drop',
                     'oifname "p2" numgen random mod 1000000 < 250000 counter drop'], bridge
    assert set(counted) == {"1", "2", "3", "4"}  # every agent's port is counted
    for c in counted.values():
        assert c["from_agent_dropped"] <= c["from_agent"] and c["to_agent_dropped"] <= \
            c["to_agent"], counted


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["ctrl-c", "sigkill"])
def test_nothing_is_left_after_an_interrupt_or_a_sigkill(tmp_path, sig) -> None:
    _needs_namespaces("iptables")
    before = _links()
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--no-plots", "--no-live", "--set", "run.duration=600", "--set",
                             "network.namespaces=true", "--set", "network.loss=0.01",
                             "--set", "agents[1].network.delay=0.001"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        started = out / "events.jsonl"
        end = time.monotonic() + deadline(120)
        while not (started.exists() and '"started"' in started.read_text()):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < end, "the run did not start"
            time.sleep(0.05)
        if sig == signal.SIGINT:  # as a terminal's Ctrl-C: to the whole process group
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        proc.communicate(timeout=deadline(60))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert isinstance(_network(out)["hold"], int)  # the delay hold ran, and must go too
    if sig == signal.SIGINT:  # the namespaces and the hold outlived the Ctrl-C to the stop
        summary = json.loads((out / "summary.json").read_text())
        assert summary["network"]["hold"]["released"] > 0, summary["network"]
        assert all("packets" in a for a in summary["network"]["agents"].values())
    assert _left_behind(out, before) == []


def test_what_cannot_run_across_namespaces_is_refused_in_one_line(tmp_path) -> None:
    _needs_namespaces()
    cfg = config.load(PAPER, ["network.namespaces=true"])
    path = tmp_path / "ns.toml"
    path.write_text(config.dumps(cfg))
    for engine in ("inprocess", "batch"):
        with pytest.raises(engines.Refused, match="network.namespaces = true needs the "
                                                  "processes engine"):
            engines.get(engine).check(cfg)
    proc = run_main(["up", path, "--engine", "inprocess", "--out", tmp_path / "a"])
    one_line(proc, 2, "network.namespaces = true needs the processes engine")
    proc = run_main(["up", path, "--external", "agent:2", "--out", tmp_path / "b"])
    one_line(proc, 2, "--external with network.namespaces = true")
    assert not any((tmp_path / d).exists() for d in "ab")


def _realtime(out: Path, *sets: str) -> dict:
    """The summary of 1.5 s of the paper's scenario in realtime across namespaces."""
    base = ["run.duration=1.5", "run.mode=realtime", "network.namespaces=true"]
    outcome = engines.get("processes").run(config.load(PAPER, [*base, *sets]), out)
    assert outcome.code == 0, outcome.summary.get("failure")
    return outcome.summary


def test_realtime_over_a_lossy_kernel_link_shows_in_the_arrival_ages(tmp_path) -> None:
    """What the real stack did to each message, per class: 10 % kernel loss on agent 3's
    link changes its measurements' ages on arrival (TCP resends what was lost: late, or
    missing) against those of agents 2 and 4 on clean links in the same run (the same load
    of the machine on all three)."""
    _needs_namespaces()
    summary = _realtime(tmp_path / "run", "agents[2].network.loss=0.1")
    for cls in ("sense", "command"):
        assert "age_s" in summary["links"][cls]["3"]["arrival"]
    got = {a: summary["links"]["sense"][a]["arrival"] for a in ("2", "3", "4")}
    lossy = got.pop("3")
    assert (lossy["age_s"]["p99"] > 2 * max(c["age_s"]["p99"] for c in got.values())
            or lossy["missing_fraction"] > max(c["missing_fraction"] for c in got.values())
            + 0.02), (got, lossy)


def test_realtime_over_udp_carries_the_data_as_datagrams_that_loss_loses(tmp_path) -> None:
    """network.protocol = 'udp': the measurements and commands cross the bridge as UDP (its
    counters), so 10 % kernel loss on agent 3's link loses about that share of its
    measurements instead of delaying them, and agent 1 on a clean link loses next to none."""
    _needs_namespaces()
    summary = _realtime(tmp_path / "udp", "network.protocol=udp", "agents[2].network.loss=0.1")
    for ident in ("1", "3"):
        packets = summary["network"]["agents"][ident]["packets"]
        # every measurement the agent received and every command of its the world received
        # crossed its port as a datagram (counted before the bridge drops any); the probes
        # and the control plane are TCP, as many as the start is long: not a share
        sense = summary["links"]["sense"][ident]["arrival"]["received"]
        command = summary["links"]["command"][ident]["arrival"]["received"]
        # (how many: as many as a realtime world on this machine sends, half of its ticks'
        # once on a loaded one; the datagrams are the point)
        assert sense > 0 and command > 0, (sense, command)
        assert packets["to_agent_udp"] >= sense, (packets, sense)
        assert packets["from_agent_udp"] >= command, (packets, command)
    lossy = summary["links"]["sense"]["3"]["arrival"]
    clean = summary["links"]["sense"]["1"]["arrival"]
    # lost, not late: over TCP the same loss left 0 to 2.3 % of them missing (docs/network.md)
    assert lossy["missing_fraction"] > 0.04, lossy
    assert lossy["missing_fraction"] > clean["missing_fraction"] + 0.03, (clean, lossy)
    refused = run_main(["up", PAPER, "--set", "network.namespaces=true", "--set",
                        "network.protocol=udp", "--out", tmp_path / "lockstep"])
    one_line(refused, 2, "network.protocol: 'udp' needs run.mode = 'realtime'")
    refused = run_main(["up", PAPER, *(x for kv in ("run.mode=realtime",
                                                    "network.namespaces=true",
                                                    "network.protocol=udp",
                                                    "transport.topology=mesh")
                                       for x in ("--set", kv)), "--out", tmp_path / "mesh"])
    one_line(refused, 2, "network.protocol = 'udp' dials every udp/ link after its tcp/ one")
    refused = run_main(["calibrate", PAPER, "--out", tmp_path / "x.toml", *(
        x for kv in ("run.mode=realtime", "network.namespaces=true", "network.protocol=udp")
        for x in ("--set", kv))])
    one_line(refused, 2, "swarm calibrate fits the reliable model of links over TCP")
    assert not any((tmp_path / d).exists() for d in ("lockstep", "mesh"))


def test_calibrate_measures_the_kernel_links_and_writes_a_loadable_fragment(tmp_path) -> None:
    """swarm calibrate: what it writes is [links.*] tables of the reliable model that a
    config takes as they are (the benchmark, not this test, compares their ages)."""
    import tomllib

    _needs_namespaces()
    out = tmp_path / "fragment.toml"
    proc = run_main(["calibrate", PAPER, "--out", out, "--duration", "1", "--runs", "2",
                     "--set", "network.namespaces=true", "--set", "network.loss=0.05"])
    assert proc.returncode == 0, proc.stderr
    fragment = tomllib.loads(out.read_text())
    assert set(fragment["links"]) >= {"sense", "command"}
    for table in fragment["links"].values():
        assert table["model"] == "reliable" and table["dropout"] == 0.05 and table["rto"] > 0
    doc = config.read_toml(PAPER)
    doc.setdefault("links", {}).update(fragment["links"])
    cfg = config.validate(doc)
    assert cfg["links"]["sense"]["model"] == "reliable"
    ran = engines.get("inprocess").run(cfg, tmp_path / "emulated")
    assert ran.code == 0
    refused = run_main(["calibrate", PAPER, "--out", tmp_path / "x.toml"])
    one_line(refused, 2, "expected network.namespaces = true")
    refused = run_main(["calibrate", PAPER, "--out", tmp_path / "x.toml", "--runs", "0",
                        "--set", "network.namespaces=true"])
    one_line(refused, 2, "--runs 0: expected a number of runs from 1 to 100")


def test_rto_min_lowers_tcps_retransmission_floor_on_every_route_of_the_run() -> None:
    from swarm.engines.processes.netns import RunNetwork

    _needs_namespaces()
    net = RunNetwork(config.load(PAPER, ["network.namespaces=true", "network.rto_min=0.005"]))
    net.up()
    try:
        routes = [subprocess.run([*net.holders[name].enter, "ip", "route"], capture_output=True,
                                 text=True).stdout for name in ("core", "agent1", "agent4")]
        routes.append(subprocess.run(["ip", "route", "show", "dev", net.uplink],
                                     capture_output=True, text=True).stdout)
    finally:
        net.down()
    for shown in routes:
        assert f"{net.subnet} " in shown and "rto_min lock 5ms quickack 1" in shown, shown


def _started(out: Path, proc: subprocess.Popen) -> None:
    """Wait for the run's "started" event (its processes wired)."""
    events = out / "events.jsonl"
    end = time.monotonic() + deadline(120)
    while not (events.exists() and '"started"' in events.read_text()):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < end, "the run did not start"
        time.sleep(0.05)  # (events.jsonl is the supervisor's only word: a file to read)


def test_a_kernel_delay_holds_each_packet_of_the_agents_link_both_ways(tmp_path) -> None:
    """network.delay on agent 3's link: the delay hold gives back every packet the bridge
    forwards from or to its port at least 4 ms later, so its measurements and its commands
    arrive at least 4 ms old (each crosses its link once), older than the other agents',
    whose packets are not held."""
    _needs_namespaces("iptables")
    s = _realtime(tmp_path / "run", "agents[2].network.delay=0.004",
                  "agents[2].network.jitter=0.002")
    for cls in ("sense", "command"):
        ages = {a: s["links"][cls][a]["arrival"]["age_s"] for a in ("2", "3", "4")}
        assert ages["3"]["p50"] >= 0.004, (cls, ages)  # never given back early
        assert ages["3"]["p50"] > max(ages["2"]["p50"], ages["4"]["p50"]), (cls, ages)
    packets = {a: link["packets"] for a, link in s["network"]["agents"].items()}
    for way in ("from_agent", "to_agent"):  # (ARP, IPv6 are not held)
        assert packets["3"][f"{way}_held"] > 0.95 * packets["3"][f"{way}_ipv4"], packets["3"]
        assert packets["3"][f"{way}_ipv4"] <= packets["3"][way], packets["3"]
        assert packets["3"][f"{way}_overflow"] == 0, packets["3"]
        assert all(packets[a][f"{way}_held"] == 0 for a in ("1", "2", "4")), packets
    hold = s["network"]["hold"]  # what the hold took of the machine, and how it kept time
    assert hold["cpu_s"] > 0 and hold["released"] >= packets["3"]["from_agent_held"]
    assert 0 <= hold["late_s"]["p50"] <= hold["late_s"]["p99"] <= hold["late_s"]["max"]


def test_lockstep_across_delayed_kernel_links_equals_in_process(tmp_path) -> None:
    _needs_namespaces("iptables")
    sets = ["run.duration=0.2", "network.namespaces=true", "network.delay=0.001",
            "network.jitter=0.001"]
    outcome, _ = _against_in_process(tmp_path, sets)
    assert all(link["packets"]["to_agent_held"] > 0
               for link in outcome.summary["network"]["agents"].values())


def test_a_delay_hold_that_dies_fails_the_run_in_one_line(tmp_path) -> None:
    """Without its hold, a delayed agent's packets are dropped: the run ends, failed, and
    says why, not silently with links that no longer carry anything."""
    _needs_namespaces("iptables")
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "up", str(PAPER), "--out", str(out),
                             "--no-plots", "--no-live", "--mode", "realtime", "--set",
                             "run.duration=600", "--set", "network.namespaces=true", "--set",
                             "agents[3].network.delay=0.001"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        _started(out, proc)
        os.kill(_network(out)["hold"], signal.SIGKILL)
        _, err = proc.communicate(timeout=deadline(120))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == EXIT_FAILED, err
    summary = json.loads((out / "summary.json").read_text())
    assert "the delay hold" in summary["failure"] and "SIGKILL" in summary["failure"], summary
    assert "error: the delay hold" in err and "Traceback" not in err, err
