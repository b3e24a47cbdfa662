"""Options that more than one group of commands takes (swarm up and the roles' commands)."""

from __future__ import annotations

from typing import Annotated

import typer

SetOpt = Annotated[list[str], typer.Option("--set", help="Override a key: dotted.key=value "
                                                          "(repeatable), e.g. run.dt=0.002")]
