"""The engines through their one protocol (swarm.engines): found by name, refusing what they
cannot run with one line before anything is written, the same line through the Python API and
the CLI, and running a config into a run directory they make."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import pytest
import tomli_w

from cli_checks import one_line, run_main
from swarm import config as config_mod
from swarm import engines
from swarm.apps import new

ROOT = Path(__file__).resolve().parents[2]


def small(n: int = 3, **run) -> dict:
    """A short line formation; ``run``: run.* keys, or dotted paths (``transport.topology``)."""
    cfg = new.make(n, "line", duration=0.02)
    for key, value in run.items():
        config_mod.set_path(cfg, key if "." in key else f"run.{key}", value)
    return config_mod.validate(cfg)


def test_every_engine_is_found_by_name_and_an_unknown_name_is_refused() -> None:
    for name in engines.NAMES:
        assert engines.get(name).name == name
    with pytest.raises(engines.Refused, match="engine 'turbo': expected one of inprocess, "
                                              "batch, processes"):
        engines.get("turbo")


#: (engine, config changes, options, CLI arguments, the one line) of every refusal a
#: capability implies; each is refused through the API and the CLI with the same line.
REFUSALS = [
    ("inprocess", {"mode": "realtime"}, {}, [],
     "run.mode = 'realtime' needs the processes engine (the inprocess engine runs lockstep "
     "only)"),
    ("batch", {"mode": "realtime"}, {}, [],
     "run.mode = 'realtime' needs the processes engine (the batch engine runs lockstep only)"),
    ("inprocess", {}, {"external": ("agent:2",)}, ["--external", "agent:2"],
     "--external needs the processes engine (the inprocess engine does not take it)"),
    ("inprocess", {}, {"run_id": "mine"}, ["--run-id", "mine"],
     "--run-id needs the processes engine (the inprocess engine does not take it)"),
    ("inprocess", {}, {"connect": ("tcp/127.0.0.1:7447",)}, ["--connect", "tcp/127.0.0.1:7447"],
     "--connect needs the processes engine (the inprocess engine does not take it)"),
    ("processes", {}, {"external": ("agent:9",)}, ["--external", "agent:9"],
     "--external 'agent:9': expected agent:<id> or agent:<first>-<last> (an agent host) with "
     "ids in 1..3"),
    ("processes", {}, {"external": ("agent:2-9",)}, ["--external", "agent:2-9"],
     "--external 'agent:2-9': expected agent:<id> or agent:<first>-<last>"),
    ("processes", {"agents_per_process": 2, "transport.topology": "sparse"}, {}, [],
     "run.agents_per_process = 2: transport.topology = 'sparse' dials each agent's process by "
     "its id; hosts, few processes, run in the mesh: expected 'auto' or 'mesh'"),
    ("processes", {"agents_per_process": 2, "network.namespaces": True}, {}, [],
     "run.agents_per_process = 2: network.namespaces gives each agent a namespace of its own"),
    ("processes", {}, {"run_id": "a/b"}, ["--run-id", "a/b"], "--run-id: "),
]


@pytest.mark.parametrize("engine, run, options, args, line", REFUSALS)
def test_a_refusal_is_one_line_from_the_api_and_from_the_cli(tmp_path, engine, run, options,
                                                              args, line) -> None:
    cfg = small(**run)
    out = tmp_path / "api"
    with pytest.raises(engines.Refused) as refused:
        engines.get(engine).run(cfg, out, engines.RunOptions(**options))
    assert str(refused.value).startswith(line), str(refused.value)
    assert not out.exists()  # refused before anything was written
    if engine == "batch":
        return  # swarm up has no batch engine: swarm sweep's refusal is below
    path = tmp_path / "run.toml"
    path.write_text(tomli_w.dumps(cfg))
    proc = run_main(["up", path, "--engine", engine, "--out", tmp_path / "cli", "--no-plots",
                     "--no-live", *args])
    assert one_line(proc, 2) == f"error: {refused.value}"
    assert not (tmp_path / "cli").exists()


@pytest.mark.slow
def test_too_many_agents_for_processes_is_refused_and_the_sweep_names_the_run(tmp_path) -> None:
    from swarm.apps import sweep as sweep_mod
    from swarm.engines.processes.engine import MAX_AGENTS

    cfg = small(MAX_AGENTS + 1)
    with pytest.raises(engines.Refused, match=f"agents: {MAX_AGENTS + 1} agents at "
                                              f"run.agents_per_process = 1 are {MAX_AGENTS + 1} "
                                              f"agent processes, more than the processes "
                                              f"engine is tested with"):
        engines.get("processes").check(cfg)
    engines.get("processes").check(small(MAX_AGENTS + 1, agents_per_process=2))  # hosts
    base = tmp_path / "base.toml"
    base.write_text(tomli_w.dumps(cfg))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{base}"\n[grid]\n"run.seed" = [1, 2]\n')
    sw = sweep_mod.load(sweep_file)
    with pytest.raises(engines.Refused) as refused:
        sweep_mod.check_engine(sw, "processes")
    assert str(refused.value).startswith(f"run {sw.runs[0].dirname} (point {{'run.seed': 1}}): "
                                         f"agents: {MAX_AGENTS + 1} agents")
    proc = run_main(["sweep", sweep_file, "--out", tmp_path / "s", "--engine", "processes",
                     "--no-report"])
    assert one_line(proc, 2) == f"error: {refused.value}"
    assert not (tmp_path / "s").exists()


def test_more_agents_than_the_processes_engine_hosts_is_refused() -> None:
    from swarm.engines.processes.engine import MAX_HOSTED

    doc = new.make(new.MAX_AGENTS, "line", duration=0.02)  # and more, further along the line
    last = doc["agents"][-1]
    doc["agents"] += [{**last, "p0": [last["p0"][0] - 2.0 * (j + 1), *last["p0"][1:]],
                       "parent": len(doc["agents"]) + j}
                      for j in range(MAX_HOSTED + 1 - len(doc["agents"]))]
    doc["run"]["agents_per_process"] = 64
    with pytest.raises(engines.Refused, match=f"agents: {MAX_HOSTED + 1} agents is more than "
                                              f"the processes engine is tested with \\(at "
                                              f"most {MAX_HOSTED}\\)"):
        engines.get("processes").check(config_mod.validate(doc))


def test_a_realtime_sweep_in_the_batch_engine_is_refused_not_run_in_lockstep(tmp_path) -> None:
    base = tmp_path / "base.toml"
    base.write_text(tomli_w.dumps(small(mode="realtime")))
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'base = "{base}"\n[grid]\n"run.seed" = [1]\n')
    proc = run_main(["sweep", sweep_file, "--out", tmp_path / "s", "--no-report"])
    one_line(proc, 2, "run.mode = 'realtime' needs the processes engine (the batch engine")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("engine", ["inprocess", "batch"])
def test_a_run_into_a_folder_not_there_makes_it(tmp_path, engine) -> None:
    out = tmp_path / "not" / "yet"
    outcome = engines.get(engine).run(small(), out)
    assert outcome.code == engines.DONE and outcome.failure is None
    assert outcome.summary == json.loads((out / "summary.json").read_text())
    assert outcome.summary["verdict"] == "safe"
    assert (out / "config.toml").is_file() and (out / "trajectory.npz").is_file()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a read-only folder")
def test_a_folder_that_cannot_be_written_is_refused_before_the_run(tmp_path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(engines.Refused, match="cannot write the run directory there"):
            engines.get("inprocess").run(small(), locked / "run")
    finally:
        locked.chmod(0o700)


def test_a_file_in_the_way_is_refused_before_the_run(tmp_path) -> None:
    (tmp_path / "file").write_text("")
    with pytest.raises(engines.Refused, match="cannot write the run directory there"):
        engines.get("inprocess").run(small(), tmp_path / "file" / "run")


def test_batch_and_inprocess_give_the_same_run_and_the_batch_hands_what_it_cannot_batch(
        tmp_path) -> None:
    import numpy as np

    plain, cbf = small(), small()
    cbf["controller"].update(barrier="cbf_qp", a_max=20.0)
    cbf = config_mod.validate(cbf)
    batch = engines.get("batch")
    assert batch.share_key(plain) is not None and batch.share_key(cbf) is None
    outs = [tmp_path / "b0", tmp_path / "b1"]
    got = batch.run_many([plain, cbf], outs)
    assert [o.summary["engine"] for o in got] == ["batch", "inprocess"]
    ref = engines.get("inprocess").run(plain, tmp_path / "ref")
    a, b = (np.load(d / "trajectory.npz") for d in (outs[0], tmp_path / "ref"))
    assert np.array_equal(a["p"], b["p"]) and ref.summary["min_d"] == got[0].summary["min_d"]


def test_a_run_that_fails_to_open_its_session_gives_the_callers_signals_back(tmp_path,
                                                                             monkeypatch):
    """The supervisor notes SIGINT and SIGTERM during a run; a run that fails at its hub's
    session (an endpoint taken since it was checked) is a failed outcome with the caller's
    handlers back, not a process that ignores Ctrl-C from then on."""
    import signal

    import zenoh

    from swarm.engines.processes import supervisor

    def taken(*args, **kwargs):
        raise zenoh.ZError("Can not create a new TCP listener bound to tcp/127.0.0.1:1 at /x")

    monkeypatch.setattr(supervisor, "ZenohBus", taken)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    said: list[str] = []
    outcome = engines.get("processes").run(small(), tmp_path / "run",
                                           engines.RunOptions(say=said.append))
    assert outcome.code == engines.FAILED
    assert said == [f"error: {outcome.failure}"] and "the transport failed" in outcome.failure
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_kernel_impairment_without_namespaces_is_a_config_error() -> None:
    for sets in (["network.loss=0.1"], ["agents[2].network.rate=1e6"]):
        with pytest.raises(config_mod.ConfigError, match="a kernel impairment needs "
                                                         "network.namespaces = true"):
            config_mod.load(ROOT / "configs" / "paper.toml", sets)


@pytest.mark.parametrize("sets, needs", [
    ([], "network.namespaces = true"),
    (["network.namespaces=true"], "run.mode = 'realtime'"),
    (["network.namespaces=true", "run.mode=realtime", "transport.tls.ca='ca.pem'",
      "transport.tls.cert='c.pem'", "transport.tls.key='k.pem'"], "no [transport.tls]"),
])
def test_udp_is_refused_where_it_cannot_carry_the_run(sets: list[str], needs: str) -> None:
    """network.protocol = 'udp' runs a realtime run's data across the run's namespaces,
    unencrypted: anything else is one config error naming what it needs."""
    with pytest.raises(config_mod.ConfigError, match=re.escape(f"'udp' needs {needs}")):
        config_mod.load(ROOT / "configs" / "paper.toml", ["network.protocol=udp", *sets])
    assert not config_mod.datagrams(config_mod.load(ROOT / "configs" / "paper.toml"))
    cfg = config_mod.load(ROOT / "configs" / "paper.toml", ["network.protocol=udp",
                                                            "network.namespaces=true",
                                                            "run.mode=realtime"])
    assert config_mod.datagrams(cfg)
    # the control plane's TCP floor: lowered unless set, the kernel's own in a tcp run
    assert cfg["network"]["rto_min"] == config_mod.UDP_RTO_MIN
    assert config_mod.load(ROOT / "configs" / "paper.toml")["network"]["rto_min"] == 0.0
    assert config_mod.load(ROOT / "configs" / "paper.toml", [
        "network.protocol=udp", "network.namespaces=true", "run.mode=realtime",
        "network.rto_min=0"])["network"]["rto_min"] == 0.0


@pytest.mark.parametrize("sets, resolved", [
    ([], 0.0),  # loopback: nothing to recover
    (["network.namespaces=true"], 0.0),  # kernel links that lose nothing
    (["network.namespaces=true", "network.loss=0.1"], config_mod.RESEND_AFTER),
    (["network.namespaces=true", "agents[2].network.loss=0.1"], config_mod.RESEND_AFTER),
    (["network.namespaces=true", "network.loss=0.1", "network.resend_after=0"], 0.0),
    (["network.resend_after=0.004"], 0.004),  # set: whatever the links
])
def test_resend_after_is_on_where_the_kernel_loses_packets_unless_set(sets, resolved):
    cfg = config_mod.load(ROOT / "configs" / "paper.toml", sets)
    assert cfg["network"]["resend_after"] == resolved


def test_a_resend_after_out_of_range_is_a_config_error() -> None:
    for value in ("-0.001", "2.0", "'soon'"):
        with pytest.raises(config_mod.ConfigError, match="network.resend_after"):
            config_mod.load(ROOT / "configs" / "paper.toml", [f"network.resend_after={value}"])
