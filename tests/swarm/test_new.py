"""`swarm new`: every shape and topology gives a valid config whose starts already satisfy
what the issue asks (spacings above r, no d_i(0) <= 0, no pair inside r), the same one for a
seed; mistakes are one clear line."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from swarm import config
from swarm.apps import new

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("n", [2, 7, 64])
@pytest.mark.parametrize("topology", ["chain", "tree"])
@pytest.mark.parametrize("shape", new.SHAPES)
def test_every_shape_gives_a_valid_safe_start(shape: str, topology: str, n: int) -> None:
    doc = new.make(n, shape, topology)
    cfg = config.validate(doc)
    agents = cfg["agents"]
    assert len(agents) == n
    r = cfg["controller"]["r"]
    p0 = np.array([a["p0"] for a in agents])
    gaps = [np.linalg.norm(p0[i] - p0[j]) for i in range(n) for j in range(i + 1, n)]
    assert min(gaps) > r  # no pair starts inside r (make() keeps a margin above it)
    q = new.shape_points(shape, n, 1.0)
    for i in range(1, n):
        parent = agents[i]["parent"] - 1
        assert 0 <= parent < i  # a directed spanning tree rooted at the leader
        if topology == "chain":
            assert parent == i - 1
        edge = agents[i]["edge"]
        assert edge["c"] > r  # desired spacing above r
        g = np.array(edge["g"])
        assert abs(np.linalg.norm(g) - 1.0) < 1e-12
        assert np.allclose(edge["c"] * g, q[i] - q[parent], atol=1e-8)  # e*_i = c_i g*_i
        assert np.linalg.norm(p0[i] - p0[parent]) - r > 0  # d_i(0) > 0


def test_tree_follows_the_nearest_earlier_agent() -> None:
    q = new.shape_points("sphere", 20, 1.0)
    par = new.parents(q, "tree")
    for k in range(1, 20):
        dist = np.linalg.norm(q[:k] - q[k], axis=1)
        assert dist[par[k]] == dist.min()


def test_same_seed_same_config_other_seed_other_starts() -> None:
    assert new.make(16, "grid", seed=3) == new.make(16, "grid", seed=3)
    a, b = new.make(16, "grid", seed=3), new.make(16, "grid", seed=4)
    assert [x["p0"] for x in a["agents"][1:]] != [x["p0"] for x in b["agents"][1:]]
    assert [x["edge"] for x in a["agents"][1:]] == [x["edge"] for x in b["agents"][1:]]


@pytest.mark.parametrize("kwargs, message", [
    (dict(n=1, shape="line"), "expected an integer from 2"),
    (dict(n=4, shape="star"), "expected one of line, v, grid, helix, sphere"),
    (dict(n=4, shape="line", topology="ring"), "expected chain or tree"),
    (dict(n=4, shape="line", spacing=0.3), "expected more than r = 0.3"),
])
def test_mistakes_are_named(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        new.make(**kwargs)


def _swarm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


@pytest.mark.slow
def test_cli_writes_a_config_that_runs(tmp_path: Path) -> None:
    path = tmp_path / "v9.toml"
    done = _swarm("new", "--agents", "9", "--shape", "v", "--topology", "tree", "--out",
                  str(path))
    assert done.returncode == 0, done.stderr
    doc = tomllib.loads(path.read_text())
    assert len(doc["agents"]) == 9
    run = _swarm("up", str(path), "--engine", "inprocess", "--out", str(tmp_path / "run"),
                 "--no-plots", "--set", "run.duration=0.2")
    assert run.returncode == 0, run.stderr
    again = _swarm("new", "--agents", "9", "--out", str(path))  # exists, no --force
    assert again.returncode == 2 and "already exists" in again.stderr
    assert "Traceback" not in again.stderr and len(again.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_cli_mistake_is_one_line(tmp_path: Path) -> None:
    done = _swarm("new", "--agents", "4", "--shape", "star", "--out", str(tmp_path / "x.toml"))
    assert done.returncode == 2
    assert done.stderr.startswith("error: --shape 'star'"), done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.toml").exists()


# ---- bounds: every argument, named with its bound ----------------------------------------------

INF, NAN = float("inf"), float("nan")


@pytest.mark.parametrize("kwargs, message", [
    (dict(n=100_000), "--agents 100000: expected an integer from 2 (a leader and a follower) "
                      f"to {new.MAX_AGENTS}"),
    (dict(n=-5), "--agents -5: expected an integer from 2"),
    (dict(n=10**400), "--agents a huge integer: expected an integer from 2"),
    (dict(scatter=1e308), "--scatter 1e+308: expected a number >= 0 and <= 10"),
    (dict(scatter=-0.1), "--scatter -0.1: expected a number >= 0"),
    (dict(scatter=NAN), "--scatter nan: expected a number >= 0 and <= 10"),
    (dict(spacing=1e308), "--spacing 1e+308: expected a number > 0 and <= 10000"),
    (dict(spacing=INF), "--spacing inf: expected"),
    (dict(spacing=NAN), "--spacing nan: expected"),
    (dict(r=INF, spacing=2.0), "--r inf: expected a number > 0 and <= 1000"),
    (dict(r=-1.0), "--r -1: expected a number > 0"),
    (dict(r=0.0), "--r 0: expected a number > 0"),
    (dict(seed=-1), "--seed -1: expected an integer from 0 to 2**63 - 1"),
    (dict(seed=2**64), "--seed 18446744073709551616: expected an integer from 0"),
    (dict(duration=1e308), "--duration 1e+308: expected a number >= 0.001 and <= 100000"),
    (dict(duration=0.0), "--duration 0: expected a number >= 0.001"),
    (dict(duration=NAN), "--duration nan: expected"),
    (dict(shape="x" * 100_000), "--shape 'xxxx"),
])
def test_every_argument_is_bounded(kwargs: dict, message: str) -> None:
    args = dict(n=4, shape="line") | kwargs
    with pytest.raises(ValueError) as exc:
        new.make(**args)
    assert str(exc.value).startswith(message), str(exc.value)
    assert len(str(exc.value)) < 200  # a long value is echoed cut


def test_the_bounds_themselves_are_accepted() -> None:
    config.validate(new.make(new.MAX_AGENTS, "sphere", "tree"))
    config.validate(new.make(3, "line", scatter=0.0, seed=new.MAX_SEED, duration=0.001))
    config.validate(new.make(3, "line", spacing=new.MAX_SPACING, r=new.MAX_R, scatter=0.0))
    config.validate(new.make(3, "line", spacing=1e3, scatter=new.MAX_SCATTER))


def _one_line(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


@pytest.mark.slow
def test_cli_extreme_arguments_are_one_line(tmp_path: Path) -> None:
    """--scatter 1e308 ended in OverflowError, --agents 100000 in MemoryError: now exit 2 with
    the bound; nothing is written."""
    out = tmp_path / "x.toml"
    cases = [(["--agents", "4", "--scatter", "1e308"], "--scatter 1e+308: expected a number"),
             (["--agents", "100000"], f"to {new.MAX_AGENTS}"),
             (["--agents", "1" + "0" * 5000], "Invalid value for '--agents'")]
    with ThreadPoolExecutor(max_workers=len(cases)) as pool:
        procs = list(pool.map(lambda c: _swarm("new", *c[0], "--out", str(out)), cases))
    for (_, fragment), proc in zip(cases, procs):
        line = _one_line(proc, fragment)
        assert len(line) < 300, line  # click's message is cut too
    assert not out.exists()


@pytest.mark.slow
def test_cli_out_that_is_a_folder_or_cannot_be_written(tmp_path: Path) -> None:
    folder = tmp_path / "configs"
    folder.mkdir()
    blocker = tmp_path / "file"
    blocker.write_text("")
    cases = [[str(folder), "--force"], [str(blocker / "x.toml")],
             [str(tmp_path / "typo" / "x.toml")]]
    with ThreadPoolExecutor(max_workers=len(cases)) as pool:
        procs = list(pool.map(lambda c: _swarm("new", "--agents", "3", "--out", *c), cases))
    _one_line(procs[0], "is a folder; expected the name of the config file")
    _one_line(procs[1], "its folder does not exist")
    _one_line(procs[2], "its folder does not exist")
    assert list(folder.iterdir()) == [] and not (tmp_path / "typo").exists()


@pytest.mark.slow
def test_cli_users_is_bounded(tmp_path: Path) -> None:
    proc = _swarm("users", "--agents", "100000000", "--out", str(tmp_path / "u.txt"))
    _one_line(proc, f"--agents 100000000: expected an integer from 2 to {new.MAX_AGENTS}")
    assert not (tmp_path / "u.txt").exists()


def test_a_shape_too_tight_for_its_starts_says_spacing_not_scatter() -> None:
    """--spacing 0.31 with r = 0.3 and --scatter 0 was told to 'lower --scatter'."""
    with pytest.raises(ValueError, match=r"puts two of them 0.31 m apart, within r \+ 0.05 m "
                                         r"= 0.35 m: use a larger --spacing"):
        new.make(4, "line", spacing=0.31, scatter=0.0)


def test_a_swarm_of_millimetres_starts_apart() -> None:
    """The 0.05 m margin past r refused any swarm smaller than that: it is r / 6 below."""
    cfg = config.validate(new.make(4, "line", spacing=1e-3, r=1e-4))
    p = np.array([a["p0"] for a in cfg["agents"]])
    gaps = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(4, 1)]
    assert gaps.min() > 1e-4 + new.start_margin(1e-4) and new.start_margin(0.3) == 0.05
