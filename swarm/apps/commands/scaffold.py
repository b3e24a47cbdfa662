"""swarm new and swarm users: the files a run starts from (a config of N agents, the users
file of [transport.auth])."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from swarm import config as config_mod
from swarm.apps.console import fail
from swarm.config import ConfigError, clip, clip_path


def new(
    agents: Annotated[int, typer.Option("--agents", help="Number of agents, the leader included")],
    out: Annotated[Path, typer.Option("--out", help="The config file to write")],
    shape: Annotated[str, typer.Option(help="line | v | grid | helix | sphere")] = "line",
    topology: Annotated[str, typer.Option(help="chain (i follows i-1) | tree (i follows the "
                                               "nearest agent before it)")] = "chain",
    spacing: Annotated[float, typer.Option(help="Distance between neighbours [m]")] = 1.0,
    r: Annotated[float, typer.Option(help="Safety distance [m]")] = 0.3,
    scatter: Annotated[float, typer.Option(help="Start offsets, in spacings")] = 0.35,
    seed: Annotated[int, typer.Option(help="Seed of the starts and of the run")] = 1,
    duration: Annotated[float, typer.Option(help="run.duration [s]")] = 20.0,
    force: Annotated[bool, typer.Option(help="Overwrite --out")] = False,
) -> None:
    """Write a valid config for a formation of N agents (try large swarms without writing N
    tables by hand)."""
    from swarm.apps import new as new_mod

    try:
        new_mod.check_args(agents, shape, topology, spacing, r, scatter, seed, duration)
    except ValueError as exc:
        fail(str(exc))
    if out.is_dir():
        fail(f"--out {clip_path(out)}: is a folder; expected the name of the config file to "
             f"write, such as grid-16.toml")
    if out.exists() and not force:
        fail(f"--out {clip_path(out)}: already exists (use --force to overwrite)")
    if not out.parent.is_dir():  # (as for every file swarm writes: a typo makes no folders)
        fail(f"--out {clip_path(out)}: its folder does not exist")
    try:
        doc = new_mod.make(agents, shape, topology, spacing, r, scatter, seed, duration)
        cfg = config_mod.validate(doc)
    except (ValueError, ConfigError) as exc:
        fail(str(exc))
    header = (f"# Written by: swarm new --agents {agents} --shape {shape} --topology {topology} "
              f"--spacing {spacing:g} --r {r:g} --scatter {scatter:g} --seed {seed} "
              f"--duration {duration:g}\n")
    import tomli_w

    try:
        out.write_text(header + tomli_w.dumps(doc))
    except OSError as exc:
        fail(f"--out {clip_path(out)}: cannot write it ({exc.strerror})")
    typer.echo(f"{out}: {len(cfg['agents'])} agents, {shape}, {topology}")


def users(agents: Annotated[int, typer.Option("--agents", help="Agents in the run")],
          out: Annotated[Path, typer.Option("--out", help="The users file to write")]
          ) -> None:
    """Write a users file (user:password, fresh random passwords) for [transport.auth]: one
    line per process of a run of AGENTS agents. Copy the same file to every machine."""
    from swarm.apps.new import MAX_AGENTS

    if not 2 <= agents <= MAX_AGENTS:
        fail(f"--agents {clip(str(agents))}: expected an integer from 2 to {MAX_AGENTS}")
    from swarm.bus import security

    if os.path.lexists(out):
        fail(f"--out {clip_path(out)}: it exists; remove it first (it may hold passwords in "
             f"use)")
    try:
        fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(security.make_users(agents))
    except OSError as exc:
        fail(f"--out {clip_path(out)}: cannot write it ({exc.strerror})")
    typer.echo(f"{out}: {agents + 4} users (supervisor, world, monitor, recorder, agent-1.."
               f"agent-{agents}), readable by you only")
