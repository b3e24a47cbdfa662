"""Keys a config gives that its run never reads (swarm.config.unused): a warning each on swarm
up, never an error (a sweep's [set] gives a key to variants that do not read it)."""

from __future__ import annotations

from pathlib import Path

import pytest

from cli_checks import run_main
from swarm import config

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"


def _unused(*sets: str) -> list[str]:
    doc = config.read_toml(PAPER)
    config.apply_overrides(doc, list(sets))
    return config.unused(doc, config.load(PAPER, list(sets)))


@pytest.mark.parametrize("shipped", sorted((ROOT / "configs").glob("*.toml")),
                         ids=lambda p: p.name)
def test_the_shipped_configs_give_only_keys_they_read(shipped: Path) -> None:
    assert config.unused(config.read_toml(shipped), config.load(shipped)) == []


def test_a_runs_own_config_with_every_default_gives_none() -> None:
    """config.toml of a run holds every key with its default (gamma, phase, rto, ...)."""
    import tomllib

    cfg = config.load(PAPER)
    assert config.unused(tomllib.loads(config.dumps(cfg)), cfg) == []


def test_each_key_a_run_never_reads_is_named_with_why() -> None:
    """A leader given a velocity stayed static, the CBF-QP's gamma under the divergent flow
    changed nothing, all without a word."""
    assert _unused("leader.velocity=[1.0, 0.0, 0.0]", "leader.radius=2.0") == [
        "leader.velocity: not read by trajectory 'static' (it reads start)",
        "leader.radius: not read by trajectory 'static' (it reads start)"]
    assert _unused("controller.gamma=2.0") == [
        "controller.gamma: read by barrier 'cbf_qp' only (this run's is 'divergent_flow')"]
    assert _unused("controller.gamma=2.0", "controller.barrier=cbf_qp", "controller.a_max=20") == []
    assert _unused("links.command.rto=0.1") == ["links.command.rto: read by model 'reliable' "
                                                "only"]
    assert _unused("links.command.rto=0.1", "links.command.model=reliable") == []
    assert _unused("links.sense.rto=0.1", "agents[2].links.sense.model=reliable") == []
    assert _unused("agents[0].gains.ko=1.0") == [
        "agents[0].gains.ko: the leader tracks its reference without a barrier"]
    assert _unused("leader.trajectory=line", "leader.velocity=[1.0, 0.0, 0.0]") == []


def test_swarm_up_warns_and_runs(tmp_path: Path) -> None:
    proc = run_main(["up", str(PAPER), "--engine", "inprocess", "--no-plots", "--out",
                     str(tmp_path / "run"), "--set", "run.duration=0.01", "--set",
                     "controller.gamma=2.0"])
    assert proc.returncode == 0, proc.stderr
    assert "warning: controller.gamma: read by barrier 'cbf_qp' only (this run's is " \
           "'divergent_flow')" in proc.stderr.splitlines()


def test_the_warnings_come_from_the_file_as_it_was_validated(tmp_path: Path,
                                                            monkeypatch) -> None:
    """The config is read once: the warnings are about the document the run validated, not a
    second read of a file an editor may have saved in between."""
    from swarm.apps import checks

    path = tmp_path / "mine.toml"
    path.write_text(PAPER.read_text() + "\n")
    reads = []
    real = config.read_toml

    def read_then_edit(p: Path) -> dict:
        reads.append(p)
        doc = real(p)
        path.write_text(PAPER.read_text().replace("[controller]", "[controller]\ngamma = 2.0"))
        return doc

    monkeypatch.setattr(config, "read_toml", read_then_edit)
    cfg = checks.load_config(path, [])
    assert reads == [path]
    assert cfg["controller"]["gamma"] == config.load(PAPER)["controller"]["gamma"]


@pytest.mark.parametrize("shipped", sorted((ROOT / "configs").glob("*.toml")),
                         ids=lambda p: p.name)
def test_the_shipped_configs_give_no_warning(shipped: Path) -> None:
    assert config.warnings(config.read_toml(shipped), config.load(shipped)) == []


@pytest.mark.parametrize("duration, dt, ends", [("0.5", "0.3", "0.6"), ("0.25", "0.1", "0.2")])
def test_a_duration_of_no_whole_number_of_steps_says_where_the_run_ends(
        duration: str, dt: str, ends: str) -> None:
    """A run of 0.5 s at dt = 0.3 s ran to t = 0.6 s, and one of 0.25 s at 0.1 to 0.2 s, without
    a word."""
    sets = [f"run.duration={duration}", f"run.dt={dt}"]
    doc = config.read_toml(PAPER)
    config.apply_overrides(doc, sets)
    assert config.warnings(doc, config.load(PAPER, sets)) == [
        f"run.duration: {duration} s is no whole number of steps of run.dt = {dt} s: the run "
        f"ends at t = {ends} s"]
