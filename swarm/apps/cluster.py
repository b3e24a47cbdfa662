"""Sweeps on a Dask cluster: ``swarm sweep SWEEP.toml --out DIR --cluster tcp://HOST:8786``.

The work units are the local path's (``sweep.plan``: a batch group split in as many chunks as
the cluster has worker threads, at most MAX_BATCH runs each; a single run for what the batch
engine does not cover), sent to a running Dask scheduler as one task each. A task runs its
unit in a temporary directory of its worker and returns the files of each run (or, with
``--keep-runs summary``, only ``config.toml`` and ``summary.json``); the client alone writes
``DIR/runs/*/`` as results stream back and ``DIR/results.csv`` at the end, so a run directory
is done exactly as a local sweep leaves it and resume works the same on the cluster or locally.

A worker that dies mid-task costs only time: the scheduler runs the task again on another
worker (up to ``distributed.scheduler.allowed-failures`` times), and the client writes each run
once, from the one result it gets. A run that raises is reported once, with its point and
seed, and the others go on: a failed chunk is run again one run at a time on its worker to
tell which run failed.

Dask distributed is the optional extra ``cluster``; nothing here imports it before a sweep
asks for a cluster.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import threading
import traceback
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from swarm.apps import sweep as sweep_mod
from swarm.apps.results import write_results
from swarm.files import MANIFEST, claim, clear

INSTALL = "pip install 'swarm[cluster]' (in a clone: pip install -e '.[cluster]')"
#: Seconds to reach the scheduler before giving up (swarm sweep --connect-timeout), and to
#: close the client at the end.
CONNECT_TIMEOUT = 10.0
#: The longest --connect-timeout taken [s].
MAX_CONNECT_TIMEOUT = 3600.0
#: Seconds between two refreshes of the in-flight and worker counts of the progress bar.
REFRESH = 1.0
#: Seconds to wait for a result that died with its worker to be computed again (the
#: scheduler notices a worker that vanished without closing its connections within
#: distributed.scheduler.worker-ttl, 5 minutes by default).
LOST_RESULT_WAIT = 600.0
#: An error text from a worker longer than this is cut.
ERROR_MAX = 300


class ClusterError(Exception):
    """A cluster problem, said in one line."""


def address_problem(address: str) -> str | None:
    """What is wrong with a scheduler address, or None."""
    expected = "expected a Dask scheduler's address, tcp://HOST:PORT or tls://HOST:PORT"
    try:
        parts = urlsplit(address)
        port = parts.port
    except ValueError:
        return expected
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or port is None or \
            parts.path not in ("", "/") or parts.query or parts.fragment:
        return expected
    return None


def _distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ClusterError(f"--cluster needs Dask distributed, which is not installed: "
                           f"{INSTALL}") from None
    return distributed


def connect(address: str, timeout: float = CONNECT_TIMEOUT) -> Any:
    """A Dask client of the scheduler at ``address``; ClusterError if it cannot be reached
    within ``timeout`` seconds.
    A tls:// address takes its certificates from Dask's configuration (distributed.comm.tls)."""
    import asyncio

    distributed = _distributed()
    from distributed.comm import connect as comm_connect

    security = distributed.security.Security()  # from Dask's configuration

    async def probe() -> None:
        comm = await comm_connect(address, timeout=timeout,
                                  **security.get_connection_args("client"))
        await comm.close()

    # A Client that fails to start lingers and, collected at exit, prints a traceback while it
    # times out closing: a bare connection (with Dask's handshake) first says what is wrong.
    try:
        asyncio.run(probe())
        return distributed.Client(address, timeout=timeout, set_as_default=False,
                                  security=security)
    except (OSError, TimeoutError, ValueError, TypeError) as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        hint = ("; tls:// takes its certificates from Dask's configuration: "
                "distributed.comm.tls.ca-file, .client.cert, .client.key (docs/cluster.md)"
                if address.startswith("tls://") and not security.tls_ca_file else
                "; start one with 'dask scheduler' (README, Sweeps on a cluster)")
        raise ClusterError(f"--cluster {address}: cannot reach a Dask scheduler there "
                           f"({reason[:ERROR_MAX]}){hint}") from None


# ---- the worker's side -----------------------------------------------------------------------


def _portable(item: tuple) -> tuple:
    """A work item with each run directory reduced to its name (the worker's own disk)."""
    kind, payload = item
    if kind == "chunk":
        return kind, [(text, Path(d).name) for text, d in payload]
    text, d, engine = payload
    return kind, (text, Path(d).name, engine)


def _names(item: tuple) -> list[str]:
    kind, payload = item
    return [Path(d).name for _, d in payload] if kind == "chunk" else [Path(payload[1]).name]


def _located(item: tuple, root: Path) -> tuple:
    kind, payload = item
    if kind == "chunk":
        return kind, [(text, str(root / name)) for text, name in payload]
    text, name, engine = payload
    return kind, (text, str(root / name), engine)


def _error_text(exc: BaseException) -> str:
    """One line: the exception and where it was raised."""
    frames = traceback.extract_tb(exc.__traceback__)
    where = f" (at {Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    if len(text) > ERROR_MAX:
        text = text[:ERROR_MAX - 3] + "..."
    return text + where


def _run_located(item: tuple, root: Path, keep: str) -> dict[str, str]:
    """Run an item under ``root``; returns the error text of each run that failed."""
    try:
        return {Path(d).name: why for d, why in sweep_mod._work(_located(item, root), keep)
                if why is not None}
    except Exception as exc:  # a bug in a run: tell which run, go on with the others
        kind, payload = item
        if kind != "chunk" or len(payload) == 1:
            return {name: _error_text(exc) for name in _names(item)}
    errors: dict[str, str] = {}
    for member in payload:  # one at a time: which of the chunk's runs fails?
        shutil.rmtree(root / member[1], ignore_errors=True)
        errors.update(_run_located(("chunk", [member]), root, keep))
    return errors


def task(item: tuple, keep: str) -> list[tuple[str, dict[str, bytes] | None, str | None]]:
    """Worker: run a portable work item in a temporary directory and return, for each of its
    runs, (run directory name, {file name: bytes} or None, error text or None)."""
    with tempfile.TemporaryDirectory(prefix="swarm-sweep-") as tmp:
        root = Path(tmp)
        errors = _run_located(item, root, keep)
        out = []
        for name in _names(item):
            if name in errors:
                out.append((name, None, errors[name]))
                continue
            files = {f.name: f.read_bytes() for f in sorted((root / name).iterdir())
                     if f.is_file() and f.name not in ("done", MANIFEST)}
            out.append((name, files, None))
        return out


# ---- the client's side -----------------------------------------------------------------------


def write_run(d: Path, files: dict[str, bytes]) -> None:
    """Write a run directory from a task's files, its ``done`` marker last (an interrupted
    write leaves a run that the next sweep runs again)."""
    d.mkdir(parents=True, exist_ok=True)
    clear(d)  # what an earlier, unfinished attempt left
    for name, data in files.items():
        part = claim(d / f".{name}.part")
        part.write_bytes(data)
        os.replace(part, claim(d / name))
    claim(d / "done").write_text("")


class _Counts:
    """What the progress bar shows besides the runs done: failed, in flight, workers."""

    def __init__(self) -> None:
        self.failed = 0
        self.in_flight = 0
        self.workers = 0
        self.threads = 0

    def text(self) -> str:
        return (f"{self.failed} failed, {self.in_flight} in flight, {self.workers} "
                f"worker{'s' if self.workers != 1 else ''}")


def _progress(name: str, counts: _Counts, disable: bool) -> Any:
    """The local sweep's progress bar with a second line: failed, in flight, workers (one line
    of 80 columns holds the bar or the counts, not both)."""
    from rich.progress import Progress
    from rich.text import Text

    class ClusterProgress(Progress):
        def get_renderables(self):
            yield self.make_tasks_table(self.tasks)
            yield Text(f"  on the cluster: {counts.text()}")

    return ClusterProgress(*sweep_mod.progress_columns(name), disable=disable)


def _refresh(client: Any, counts: _Counts, runs_of: dict[str, int]) -> None:
    """Ask the scheduler how many workers it has and which of our tasks they hold."""
    threads = client.nthreads()
    counts.workers, counts.threads = len(threads), sum(threads.values())
    held = client.processing()
    counts.in_flight = sum(runs_of.get(str(k), 0) for keys in held.values() for k in keys)


def _killed_text(exc: Any) -> str:
    """What Dask's KilledWorker means, in one line."""
    tries = getattr(exc, "allowed_failures", None)
    last = getattr(getattr(exc, "last_worker", None), "address", None)
    return (f"every worker that ran its task died while running it"
            f"{f' ({tries + 1} workers' if isinstance(tries, int) else ' ('}"
            f"{f', the last {last}' if last else ''}; distributed.scheduler.allowed-failures): "
            f"see the workers' logs")


def _fetch(fut: Any, names: list[str], address: str, stop: threading.Event) -> list:
    """A finished task's result, or an error for each of its runs if the task itself failed
    (its worker died too often: KilledWorker). A worker that died after the task finished
    takes the result with it: the scheduler runs the task again once it notices, and the
    client waits for that result (a retry with backoff while the scheduler has not noticed)."""
    import distributed

    delay, waited = 0.1, 0.0
    while True:
        try:
            return fut.result()
        except Exception as exc:
            if fut.status == "error":
                text = _killed_text(exc) if isinstance(exc, distributed.KilledWorker) \
                    else _error_text(exc)
                return [(name, None, text) for name in names]
            if fut.status == "cancelled" or waited > LOST_RESULT_WAIT:
                raise ClusterError(f"the Dask scheduler at {address} lost the sweep's work "
                                   f"({_error_text(exc)}): run the same command again to do "
                                   f"what is missing") from None
        stop.wait(delay)
        waited += delay
        delay = min(2 * delay, 5.0)


def _wait_for_a_worker(client: Any, address: str, counts: _Counts) -> None:
    _refresh(client, counts, {})
    if counts.threads == 0:
        print(f"waiting for a Dask worker to join {address} (Ctrl-C to stop)", file=sys.stderr,
              flush=True)
        client.wait_for_workers(1)
        _refresh(client, counts, {})


def execute(sweep: sweep_mod.Sweep, out: Path, client: Any, engine: str = "batch",
            keep: str = "all", progress: bool = True) -> tuple[int, int, int]:
    """Run every run not yet done in ``out`` on the cluster of ``client`` (which it closes);
    returns (ran now, skipped as done, failed)."""
    distributed = _distributed()
    address = client.scheduler.address
    runs = {run.dirname: run for run in sweep.runs}
    counts = _Counts()
    futures: dict[str, Any] = {}
    stop = threading.Event()
    ticker = None
    ran = 0
    try:
        todo = sweep_mod.pending(sweep, out, engine)
        skipped = len(sweep.runs) - len(todo)
        if not todo:
            return 0, skipped, 0
        _wait_for_a_worker(client, address, counts)
        items = sweep_mod.plan(todo, engine, max(1, counts.threads))
        names_of: dict[str, list[str]] = {}
        for item in items:
            names = _names(item)
            key = f"swarm-sweep-{names[0]}-{uuid.uuid4().hex[:8]}"
            futures[key] = client.submit(task, _portable(item), keep, key=key, pure=False)
            names_of[key] = names
        written: set[str] = set()
        with _progress(sweep.name, counts, not progress) as bar:
            bar_task = bar.add_task("runs", total=len(todo))

            runs_of = {k: len(names) for k, names in names_of.items()}

            def tick() -> None:
                while not stop.wait(REFRESH):
                    try:
                        _refresh(client, counts, runs_of)
                    except Exception:  # the client is closing: the sweep says why
                        return
                    bar.refresh()

            ticker = threading.Thread(target=tick, name="swarm-cluster-progress", daemon=True)
            ticker.start()
            for fut in distributed.as_completed(list(futures.values()), loop=client.loop):
                futures.pop(fut.key, None)
                result = _fetch(fut, names_of[fut.key], address, stop)
                fut.release()
                counts.in_flight = max(0, counts.in_flight - len(names_of[fut.key])) \
                    if futures else 0
                for name, files, error in result:
                    if name in written:
                        continue
                    written.add(name)
                    if error is not None:
                        counts.failed += 1
                        run = runs[name]
                        print(f"error: run {name} failed (point {dict(run.point)}, seed "
                              f"{run.seed}): {error}", file=sys.stderr, flush=True)
                    else:
                        write_run(out / "runs" / name, files)
                        ran += 1
                        bar.advance(bar_task, 1)
                bar.refresh()
        return ran, skipped, counts.failed
    finally:
        stop.set()
        if futures:
            try:
                client.cancel(list(futures.values()))
            except Exception:  # the scheduler is gone: nothing left to cancel
                pass
        client.close(timeout=CONNECT_TIMEOUT)
        if ticker is not None:
            ticker.join(timeout=CONNECT_TIMEOUT)
        write_results(sweep, out)
