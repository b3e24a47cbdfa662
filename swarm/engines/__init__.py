"""The engines, by name: the one way the apps (and a user's script) start a run.

    from swarm import config, engines
    outcome = engines.get("inprocess").run(config.load("configs/paper.toml"), Path("out"))

Each engine module is imported only when it is asked for (the processes engine loads Zenoh);
engines never import each other (an import-linter contract), and one that hands a run to
another asks this registry for it.
"""

from __future__ import annotations

from importlib import import_module

from swarm.engines.base import (DONE, FAILED, INTERRUPTED, TERMINATED, Capabilities, Engine,
                                Outcome, Refused, RunOptions)

__all__ = ["DONE", "FAILED", "INTERRUPTED", "TERMINATED", "Capabilities", "Engine", "Outcome",
           "Refused", "RunOptions", "NAMES", "REFERENCE", "get"]

#: Engine name -> the module whose ``ENGINE`` it is.
_MODULES = {
    "inprocess": "swarm.engines.inprocess",
    "batch": "swarm.engines.batch",
    "processes": "swarm.engines.processes.engine",
}
NAMES = tuple(_MODULES)
#: The engine the others must equal, bit for bit, and to which they hand what they cannot do.
REFERENCE = "inprocess"


def get(name: str) -> Engine:
    """The engine called ``name``; Refused (one line) if there is none."""
    module = _MODULES.get(name)
    if module is None:
        raise Refused(f"engine {name!r}: expected one of {', '.join(NAMES)}")
    return import_module(module).ENGINE
