"""What starts a process makes it die with its parent through one request to the kernel,
swarm.runtime.node.term_with_parent (PR_SET_PDEATHSIG): a Rerun process that a command
started (swarm.apps.view.spawn) gets SIGTERM when the command dies, even by SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys

import psutil
import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="PR_SET_PDEATHSIG is Linux's")

#: A command that starts a long-lived process with view.spawn, prints its pid and waits.
COMMAND = """
import sys, time
from swarm.apps.view import spawn
proc = spawn([sys.executable, "-c", "import time; time.sleep(600)"])
print(proc.pid, flush=True)
time.sleep(600)
"""


@pytest.mark.slow
def test_a_spawned_process_dies_with_the_command_killed() -> None:
    command = subprocess.Popen([sys.executable, "-c", COMMAND], stdout=subprocess.PIPE,
                               text=True)
    child = None
    try:
        child = psutil.Process(int(command.stdout.readline()))
        command.send_signal(signal.SIGKILL)
        command.wait(timeout=60)
        child.wait(timeout=60)  # the kernel's SIGTERM ends it; psutil raises if it does not
    finally:
        command.stdout.close()
        if command.poll() is None:
            command.kill()
            command.wait()
        if child is not None and child.is_running():
            child.kill()
