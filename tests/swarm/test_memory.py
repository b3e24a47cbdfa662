"""A process's memory as the runs report it (swarm.runtime.node.memory_mb)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from swarm.runtime.node import memory_mb


def test_a_process_says_its_resident_peak_and_proportional_memory() -> None:
    m = memory_mb(proportional=True)
    if "pss_mb" not in m:
        pytest.skip("this kernel has no /proc/self/smaps_rollup")
    assert 0 < m["pss_mb"] <= m["rss_mb"] <= m["peak_rss_mb"]
    assert "pss_mb" not in memory_mb()  # a page-table walk, asked for only where it is used


def test_shared_pages_count_once_in_the_proportional_share() -> None:
    """Two processes that share this one's pages (forked children would): their RSS counts
    those pages whole, their PSS only in part."""
    child = subprocess.Popen([sys.executable, "-c",
                              "import sys; print('ready', flush=True); sys.stdin.read()"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "ready\n"  # started, and now waits: it holds still
        other = memory_mb(child.pid, proportional=True)
        assert other and other["rss_mb"] > 0
        if "pss_mb" in other:
            assert other["pss_mb"] < other["rss_mb"]  # libpython's pages, shared with us
    finally:
        child.communicate("")


def test_a_process_that_is_gone_has_no_reading() -> None:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert memory_mb(child.pid) == memory_mb(child.pid, proportional=True) == {}
