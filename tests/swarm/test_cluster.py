"""Tests of swarm/apps/cluster.py: `swarm sweep --cluster` on Dask distributed.

* Fast: the address check, the one-line errors of the CLI (a bad address, --jobs with
  --cluster, Dask not installed), and a work unit run by hand on this process: a failing run in
  a batch chunk is named alone and the others keep their files.
* Slow, real processes on loopback only: `dask scheduler` on 127.0.0.1 and two `dask worker`
  processes; a sweep with --cluster gives the local results.csv (every column but wall time),
  also with --keep-runs summary; a worker killed mid-task costs no row and writes none twice;
  an interrupted client resumes with only what is missing. Every process started here is
  stopped by its pid at the end, and checked gone.
* Slow, in process: a run that raises on a worker is reported once with its point and seed,
  and the sweep goes on (Dask's LocalCluster with thread workers, so that the test can make a
  run fail).
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from swarm.apps import cluster as cluster_mod
from swarm.apps import sweep as sweep_mod

distributed = pytest.importorskip("distributed")

from dask_loopback import ENV, DaskCluster, alive  # noqa: E402  (tests/dask_loopback.py)
from deadlines import deadline, wait_for as _wait_for  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
LAT, DROP = "links.sense.latency", "links.sense.dropout"

#: Batch runs (one group) and CBF-QP runs (one by one): both kinds of work unit.
MIXED = f"""base = "{PAPER.as_posix()}"
duration = 0.3
repeats = 2
[set]
"controller.a_max" = 20.0
[grid]
"{LAT}" = [0.0, 0.02]
"controller.barrier" = ["divergent_flow", "cbf_qp"]
"""


def write(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(body, encoding="utf-8")
    return path


def swarm(*args, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm", *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, env={**ENV, "COLUMNS": "80"},
                          timeout=deadline(timeout))


def one_error_line(proc: subprocess.CompletedProcess, code: int, *fragments: str) -> str:
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


def rows(out: Path) -> list[dict]:
    with open(out / "results.csv", newline="") as f:
        return list(csv.DictReader(f))


def without_wall_time(table: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in table]


def done_runs(out: Path) -> dict[str, int]:
    """Run directory name -> summary.json's mtime, of every run done in ``out``."""
    if not (out / "runs").is_dir():
        return {}
    return {d.name: (d / "summary.json").stat().st_mtime_ns for d in (out / "runs").iterdir()
            if (d / "done").is_file() and (d / "summary.json").is_file()}


# ---- fast: checks before anything starts -----------------------------------------------------


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tls://10.0.0.1:8786",
                                     "tcp://[::1]:8786", "tcp://node-7:8786/"])
def test_good_addresses(address):
    assert cluster_mod.address_problem(address) is None


@pytest.mark.parametrize("address", ["127.0.0.1:8786", "http://127.0.0.1:8786", "tcp://:8786",
                                     "tcp://127.0.0.1", "tcp://127.0.0.1:x", "tcp://h:99999",
                                     "tcp://h:1/path", "tcp://h:1?q", "", "inproc://x"])
def test_bad_addresses(address):
    assert "tcp://HOST:PORT" in cluster_mod.address_problem(address)


@pytest.mark.slow  # two CLI processes: the checks themselves are the fast tests above
def test_cli_bad_address_and_jobs(tmp_path):
    sweep_file = write(tmp_path, MIXED)
    one_error_line(swarm("sweep", sweep_file, "--out", tmp_path / "o", "--cluster",
                         "http://127.0.0.1:8786"), 2, "--cluster http://127.0.0.1:8786",
                   "tcp://HOST:PORT")
    one_error_line(swarm("sweep", sweep_file, "--out", tmp_path / "o", "--cluster",
                         "tcp://127.0.0.1:8786", "--jobs", "2"), 2, "--jobs and --cluster")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_cli_without_dask_says_how_to_install(tmp_path):
    sweep_file = write(tmp_path, MIXED)
    code = ("import sys; sys.modules['distributed'] = None; from swarm.apps.cli import main; "
            f"sys.argv = ['swarm', 'sweep', {str(sweep_file)!r}, '--out', "
            f"{str(tmp_path / 'o')!r}, '--cluster', 'tcp://127.0.0.1:8786']; main()")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=deadline(60))
    one_error_line(proc, 2, "--cluster needs Dask distributed", "pip install 'swarm[cluster]'",
                   ".[cluster]")
    assert not (tmp_path / "o").exists()


def chunk(sweep: sweep_mod.Sweep, out: Path) -> tuple:
    """The batch chunk of the sweep's divergent-flow runs, as the client sends it."""
    todo = sweep_mod.pending(sweep, out, "batch")
    items = [i for i in sweep_mod.plan(todo, "batch", 1) if i[0] == "chunk"]
    assert len(items) == 1 and len(items[0][1]) == 4
    return cluster_mod._portable(items[0])


def test_a_failing_run_in_a_chunk_is_named_alone(tmp_path, monkeypatch):
    """The work unit of a worker, run here: the chunk fails as a whole, is run again one run
    at a time, and only the run that fails comes back as an error."""
    from swarm.engines import batch

    sweep = sweep_mod.load(write(tmp_path, MIXED.replace("duration = 0.3", "duration = 0.02")))
    item = chunk(sweep, tmp_path / "out")
    real = batch.run

    def run(cfgs, outs):
        if any(c["run"]["seed"] == 2 and c["links"]["sense"]["latency"] == 0.02 for c in cfgs):
            raise ValueError("a bug that only this run meets")
        return real(cfgs, outs)

    monkeypatch.setattr(batch, "run", run)
    result = cluster_mod.task(item, "all")
    assert [name for name, _, _ in result] == [name for _, name in item[1]]
    failed = [(name, err) for name, files, err in result if err is not None]
    assert len(failed) == 1
    name, err = failed[0]
    run_ = {r.dirname: r for r in sweep.runs}[name]
    assert (run_.seed, dict(run_.point)[LAT]) == (2, 0.02)
    assert err.startswith("ValueError: a bug that only this run meets (at test_cluster.py:")
    for _, files, err in result:
        if err is None:
            assert sorted(files) == ["config.toml", "summary.json", "trajectory.npz"]
            assert json.loads(files["summary.json"])["engine"] == "batch"
    monkeypatch.setattr(batch, "run", real)
    summary_only = cluster_mod.task(item, "summary")
    assert all(sorted(files) == ["config.toml", "summary.json"] for _, files, _ in summary_only)


# ---- slow: a scheduler and two workers on 127.0.0.1 ------------------------------------------


@pytest.fixture
def dask_cluster(tmp_path):
    c = DaskCluster(tmp_path / "cluster")
    try:
        c.start()
        yield c
    finally:
        c.stop()


@pytest.fixture(scope="module")
def local_mixed(tmp_path_factory):
    """The MIXED sweep run locally, one job: (sweep file, out dir)."""
    tmp = tmp_path_factory.mktemp("local")
    sweep_file = write(tmp, MIXED)
    p = swarm("sweep", sweep_file, "--out", tmp / "out", "--jobs", "1", "--no-report")
    assert p.returncode == 0, p.stderr
    return sweep_file, tmp / "out"


@pytest.mark.slow
def test_cluster_sweep_equals_local(dask_cluster, local_mixed, tmp_path):
    sweep_file, local = local_mixed
    out = tmp_path / "cluster"
    p = swarm("sweep", sweep_file, "--out", out, "--cluster", dask_cluster.address)
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert "8 runs done now, 0 already done; results:" in p.stdout
    assert "report:" in p.stdout
    assert without_wall_time(rows(out)) == without_wall_time(rows(local))
    assert len({r["run"] for r in rows(out)}) == 8
    for d in (local / "runs").iterdir():
        there = out / "runs" / d.name
        assert sorted(f.name for f in there.iterdir()) == sorted(f.name for f in d.iterdir())
        assert (there / "config.toml").read_text() == (d / "config.toml").read_text()
        assert (there / "trajectory.npz").stat().st_size > 0
    # only the summaries: the same table, smaller run directories
    small = tmp_path / "summary"
    p = swarm("sweep", sweep_file, "--out", small, "--cluster", dask_cluster.address,
              "--keep-runs", "summary", "--no-report")
    assert p.returncode == 0, p.stderr
    assert without_wall_time(rows(small)) == without_wall_time(rows(local))
    for d in (small / "runs").iterdir():
        assert sorted(f.name for f in d.iterdir()) == [".swarm-files", "config.toml", "done",
                                                       "summary.json"]
    # a sweep done on the cluster is done for a local sweep too
    p = swarm("sweep", sweep_file, "--out", small, "--jobs", "1", "--no-report")
    assert p.returncode == 0, p.stderr
    assert "0 runs done now, 8 already done" in p.stdout


#: 8 runs of 1 s in one batch group: two chunks of 4, one per worker, seconds each.
KILL = f"""base = "{PAPER.as_posix()}"
duration = 1.0
repeats = 2
[grid]
"{LAT}" = [0.0, 0.02]
"{DROP}" = [0.0, 0.2]
"""


@contextlib.contextmanager
def sweep_process(*args: str):
    """`swarm sweep ARGS` in its own session; killed with its group if still running at the
    end of the block."""
    proc = subprocess.Popen([sys.executable, "-m", "swarm", "sweep", *map(str, args)], cwd=ROOT,
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def wait_for(condition, proc: subprocess.Popen, what: str, seconds: float = 60) -> None:
    """Poll ``condition`` until it holds, while the sweep ``proc`` runs."""
    def check() -> bool:
        if condition():
            return True
        assert proc.poll() is None, proc.communicate()
        return False

    _wait_for(check, seconds, what, step=0.02)


@pytest.mark.slow
def test_a_worker_killed_mid_task_costs_no_row(dask_cluster, tmp_path):
    sweep_file = write(tmp_path, KILL)
    out = tmp_path / "out"
    pids = dask_cluster.worker_pids()
    held: dict = {}

    def both_hold_a_chunk() -> bool:
        held.update(dask_cluster.client.processing())
        return sum(1 for keys in held.values() if keys) == 2

    with sweep_process(sweep_file, "--out", out, "--cluster", dask_cluster.address,
                       "--no-report") as proc:
        wait_for(both_hold_a_chunk, proc, "the workers got no task")
        victim = sorted(held)[0]  # killed in the middle of its chunk
        assert not done_runs(out), "a chunk finished before the kill"
        os.kill(pids[victim], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=deadline(120))
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    assert "8 runs done now, 0 already done" in stdout
    assert list(dask_cluster.client.nthreads()) == [a for a in pids if a != victim]
    table = rows(out)
    sweep = sweep_mod.load(sweep_file)
    assert [r["run"] for r in table] == [r.dirname for r in sweep.runs]  # each once, in order
    assert len(done_runs(out)) == 8
    local = tmp_path / "local"
    p = swarm("sweep", sweep_file, "--out", local, "--jobs", "1", "--no-report")
    assert p.returncode == 0, p.stderr
    assert without_wall_time(table) == without_wall_time(rows(local))


#: 8 runs one by one (inprocess): they finish one at a time.
INTERRUPT = f"""base = "{PAPER.as_posix()}"
duration = 0.5
repeats = 2
[grid]
"{LAT}" = [0.0, 0.02]
"{DROP}" = [0.0, 0.2]
"""


@pytest.mark.slow
def test_an_interrupted_client_resumes(dask_cluster, tmp_path):
    sweep_file = write(tmp_path, INTERRUPT)
    out = tmp_path / "out"
    args = [sweep_file, "--out", out, "--cluster", dask_cluster.address, "--engine",
            "inprocess", "--no-report"]
    with sweep_process(*args) as proc:
        wait_for(lambda: done_runs(out), proc, "no run finished")
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=deadline(60))
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1] == "error: interrupted", stderr
    assert not alive(proc.pid)
    done = done_runs(out)
    assert 1 <= len(done) < 8, "the interrupt came after the sweep had finished"
    assert len(rows(out)) == len(done)  # results.csv has what was done
    p = swarm("sweep", *args)
    assert p.returncode == 0, p.stderr
    assert f"{8 - len(done)} runs done now, {len(done)} already done" in p.stdout
    after = done_runs(out)
    assert len(after) == 8
    assert {k: after[k] for k in done} == done  # not run again
    sweep = sweep_mod.load(sweep_file)
    assert [r["run"] for r in rows(out)] == [r.dirname for r in sweep.runs]


@pytest.mark.slow
def test_a_sweep_waits_for_its_first_worker(tmp_path):
    c = DaskCluster(tmp_path / "cluster")
    try:
        c.start(workers=0)
        sweep_file = write(tmp_path, MIXED.replace("duration = 0.3", "duration = 0.05"))
        with sweep_process(sweep_file, "--out", tmp_path / "out", "--cluster", c.address,
                           "--no-report") as proc:
            line = proc.stderr.readline()  # said before it waits
            assert line == f"waiting for a Dask worker to join {c.address} (Ctrl-C to stop)\n"
            assert proc.poll() is None
            c.add_worker()
            stdout, stderr = proc.communicate(timeout=deadline(120))
        assert proc.returncode == 0, stderr
        assert "8 runs done now, 0 already done" in stdout
    finally:
        c.stop()


@pytest.mark.slow
def test_keep_runs_summary_locally(tmp_path):
    sweep_file = write(tmp_path, MIXED.replace("duration = 0.3", "duration = 0.05"))
    p = swarm("sweep", sweep_file, "--out", tmp_path / "out", "--jobs", "2", "--keep-runs",
              "summary", "--no-report")
    assert p.returncode == 0, p.stderr
    assert len(rows(tmp_path / "out")) == 8
    for d in (tmp_path / "out" / "runs").iterdir():
        assert sorted(f.name for f in d.iterdir()) == [".swarm-files", "config.toml", "done",
                                                       "summary.json"]


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line(tmp_path):
    sweep_file = write(tmp_path, MIXED)
    p = swarm("sweep", sweep_file, "--out", tmp_path / "o", "--cluster", "tcp://127.0.0.1:9",
              "--connect-timeout", "1")
    one_error_line(p, 2, "--cluster tcp://127.0.0.1:9: cannot reach a Dask scheduler",
                   "dask scheduler")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "3601", "soon"])
def test_a_bad_connect_timeout_is_one_line(tmp_path, value):
    sweep_file = write(tmp_path, MIXED)
    p = swarm("sweep", sweep_file, "--out", tmp_path / "o", "--cluster", "tcp://127.0.0.1:9",
              "--connect-timeout", value)
    one_error_line(p, 2, "--connect-timeout")
    assert not (tmp_path / "o").exists()


# ---- slow, in process: a run that raises -----------------------------------------------------


@pytest.mark.slow
def test_a_failing_run_is_reported_once_and_the_sweep_goes_on(tmp_path, monkeypatch, capsys):
    from swarm.engines import inprocess

    sweep = sweep_mod.load(write(tmp_path, MIXED.replace("duration = 0.3", "duration = 0.05")))
    bad = next(r for r in sweep.runs if dict(r.point)["controller.barrier"] == "cbf_qp")
    real = inprocess.run

    def run(cfg, out, **options):
        if Path(out).name == bad.dirname:
            raise ZeroDivisionError("the bug")
        return real(cfg, out, **options)

    monkeypatch.setattr(inprocess, "run", run)
    # thread workers, in-process transport; their HTTP servers on loopback (None: 0.0.0.0)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address="127.0.0.1:0",
                                  worker_dashboard_address="127.0.0.1:0") as lc:
        client = distributed.Client(lc, set_as_default=False)
        ran, skipped, failed = cluster_mod.execute(sweep, tmp_path / "out", client,
                                                   progress=False)
    assert (ran, skipped, failed) == (7, 0, 1)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "the bug" in line]
    assert lines == [f"error: run {bad.dirname} failed (point {dict(bad.point)}, seed "
                     f"{bad.seed}): ZeroDivisionError: the bug (at test_cluster.py:"
                     f"{run.__code__.co_firstlineno + 2})"], err
    table = rows(tmp_path / "out")
    assert len(table) == 7 and bad.dirname not in {r["run"] for r in table}
    assert not (tmp_path / "out" / "runs" / bad.dirname / "done").exists()


class FakeFuture:
    """What _fetch sees of a Dask future: each result() call takes the next outcome."""

    def __init__(self, *outcomes):
        self.outcomes = list(outcomes)
        self.status = "finished"
        self.calls = 0

    def result(self):
        self.calls += 1
        status, value = self.outcomes.pop(0)
        self.status = status
        if isinstance(value, BaseException):
            raise value
        return value


def test_a_result_lost_with_its_worker_is_fetched_again():
    """A worker that dies after its task finished takes the result along: the fetch fails
    until the scheduler has the task run again; the client then gets the new result."""
    import threading

    ok = [("00000-abc", {"summary.json": b"{}"}, None)]
    fut = FakeFuture(("finished", OSError("Stream is closed")),
                     ("finished", distributed.comm.CommClosedError("in <TCP (closed)>")),
                     ("finished", ok))
    assert cluster_mod._fetch(fut, ["00000-abc"], "tcp://127.0.0.1:1", threading.Event()) == ok
    assert fut.calls == 3


def test_a_task_that_killed_its_workers_fails_its_runs():
    import threading

    from types import SimpleNamespace

    exc = distributed.KilledWorker("swarm-sweep-x", SimpleNamespace(address="tcp://127.0.0.1:2"),
                                   3)
    fut = FakeFuture(("error", exc))
    got = cluster_mod._fetch(fut, ["a", "b"], "tcp://127.0.0.1:1", threading.Event())
    assert got == [(n, None, "every worker that ran its task died while running it (4 workers, "
                             "the last tcp://127.0.0.1:2; distributed.scheduler.allowed-failures):"
                             " see the workers' logs") for n in ("a", "b")]


def test_a_cancelled_sweep_is_one_error():
    import threading

    fut = FakeFuture(("cancelled", distributed.client.FutureCancelledError("k", "lost", None)))
    with pytest.raises(cluster_mod.ClusterError, match="run the same command again"):
        cluster_mod._fetch(fut, ["a"], "tcp://127.0.0.1:1", threading.Event())
