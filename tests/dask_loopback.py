"""A Dask scheduler and workers as real processes on 127.0.0.1, for the cluster tests and
benchmarks (tests/swarm/test_cluster.py, benchmarks/bench_cluster.py). Every process it starts,
it stops by pid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import distributed
from deadlines import deadline, wait_for

ROOT = Path(__file__).resolve().parents[1]
#: The environment of every process started here: this tree's swarm first.
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}


class DaskCluster:
    """`dask scheduler` and `dask worker` processes on 127.0.0.1 (dashboards too)."""

    def __init__(self, tmp: Path, tls: dict[str, Path] | None = None):
        """``tls``: {"ca", "cert", "key"} PEM files: every process speaks tls:// with them."""
        self.tmp = tmp
        self.tls = tls
        tmp.mkdir(parents=True, exist_ok=True)
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []
        self.client = None

    def start(self, workers: int = 2) -> None:
        tmp = self.tmp
        sched_file = tmp / "scheduler.json"
        self._start("scheduler", "scheduler", "--host", "127.0.0.1", "--port", "0",
                    "--no-dashboard", "--dashboard-address", "127.0.0.1:0",
                    "--scheduler-file", sched_file,
                    *([] if self.tls is None else ["--protocol", "tls"]), *self._tls_args())
        def written() -> bool:
            assert self.procs[0].poll() is None, self.log("scheduler")
            return sched_file.is_file() and bool(sched_file.read_text().strip())

        wait_for(written, 60, "the scheduler's address file")
        self.address = json.loads(sched_file.read_text())["address"]
        scheme = "tcp" if self.tls is None else "tls"
        assert self.address.startswith(f"{scheme}://127.0.0.1:"), self.address
        self.workers = 0
        for _ in range(workers):
            self.add_worker()
        security = None if self.tls is None else distributed.security.Security(
            tls_ca_file=str(self.tls["ca"]), tls_client_cert=str(self.tls["cert"]),
            tls_client_key=str(self.tls["key"]), require_encryption=True)
        self.client = distributed.Client(self.address, timeout=deadline(30),
                                         set_as_default=False,
                                         security=security)
        if workers:
            self.client.wait_for_workers(workers, timeout=deadline(60))

    def add_worker(self) -> None:
        """One more `dask worker --nthreads 1 --no-nanny` (its registration is not waited for)."""
        k = self.workers
        self.workers += 1
        self._start(f"worker{k}", "worker", self.address, "--host", "127.0.0.1",
                    "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--nthreads",
                    "1", "--no-nanny", "--local-directory", self.tmp / f"worker{k}",
                    "--name", f"w{k}", *self._tls_args())

    def _tls_args(self) -> list:
        return [] if self.tls is None else [
            "--tls-ca-file", self.tls["ca"], "--tls-cert", self.tls["cert"], "--tls-key",
            self.tls["key"]]

    def _start(self, name: str, *args) -> None:
        log = open(self.tmp / f"{name}.log", "w")
        self.logs.append(log)
        self.procs.append(subprocess.Popen([sys.executable, "-m", "dask", *map(str, args)],
                                           stdout=log, stderr=subprocess.STDOUT, cwd=self.tmp,
                                           env=ENV, start_new_session=True))

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()[-3000:]

    def worker_pids(self) -> dict[str, int]:
        """Worker address -> pid."""
        return self.client.run(os.getpid)

    def stop(self) -> None:
        if self.client is not None:
            self.client.close()
        # The workers first, each ended before the scheduler is: a worker whose scheduler
        # went first hangs on trying to reach it (then, after deadline(5) s, SIGKILL).
        workers, scheduler = self.procs[1:], self.procs[:1]
        for group in (workers, scheduler):
            for p in group:
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in group:
                try:
                    p.wait(timeout=deadline(5))
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        for log in self.logs:
            log.close()
        left = [p.pid for p in self.procs if alive(p.pid)]
        assert not left, f"processes left: {left}"


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


