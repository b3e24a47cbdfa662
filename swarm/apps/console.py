"""What the commands print of their own: the one line of a mistake or of a run that cannot
finish (fail), and a run's final lines (summary_lines, laid out for the terminal's width;
docs/console.md)."""

from __future__ import annotations

import errno
from pathlib import Path

import typer

from swarm.config import clip_path

#: An error line longer than this (a value no check clipped) loses its middle.
LINE_MAX = 1000


def fail(message: str, code: int = 2) -> None:
    """One line on stderr, ``error: message``, and exit ``code`` (2: a mistake, before
    anything starts; 4: a run that cannot finish)."""
    message = " ".join(str(message).split("\n"))
    if len(message) > LINE_MAX:
        message = message[:600] + " ... " + message[-(LINE_MAX - 605):]
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def cannot_finish(directory: Path, exc: OSError, what: str = "the run") -> str:
    """The one line of ``what`` failing as it writes ``directory`` (or with another OSError)."""
    why = exc.strerror or type(exc).__name__
    where = clip_path(directory)
    if exc.filename:
        return f"cannot write {clip_path(exc.filename)} ({why}); {what} in {where} is incomplete"
    if exc.errno in (errno.EFBIG, errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM,
                     errno.EROFS, errno.EIO):
        return f"cannot write in {where} ({why}); {what} there is incomplete"
    return f"{what} in {where} failed: {why}"


#: A realtime run whose late ticks pass this fraction gets a warning at its end.
LATE_WARN = 0.01


def lay_out(fields: list[str], width: int, sep: str = "  |  ") -> list[str]:
    """Fields joined by ``sep`` into lines of at most ``width`` characters, a field never cut
    (one longer than the width has a line of its own)."""
    lines: list[str] = []
    for f in fields:
        if lines and len(lines[-1]) + len(sep) + len(f) <= width:
            lines[-1] += sep + f
        else:
            lines.append(f)
    return lines


def _metres(v: float) -> str:
    """A distance of the final lines: 3 decimals, and 3 significant figures where those would
    read 0.000 (a gap of 2e-05 m is no collision, and -1e-06 m is one)."""
    return f"{v:.3f}" if abs(v) >= 0.0005 or v == 0 else f"{v:.3g}"


def summary_lines(s: dict, width: int) -> list[str]:
    """The final lines of a run, laid out for a terminal ``width`` wide: the verdict on the
    edges (a collision is some d_i <= 0) and, apart, the pairs of agents that are not
    neighbours and came within r (the paper does not cover them); tracking; the run's speed,
    how far an interrupted run got; a realtime run's timing. A run that failed (``failure``)
    has no verdict: it says so, and what was recorded."""
    if s.get("failure"):
        failed = (f"FAILED: the run did not finish, {s['ticks']} of {s['ticks_expected']} "
                  f"ticks recorded (no verdict)")
        return lay_out([failed], width)
    ordered = sorted(s["min_d"].items(), key=lambda kv: kv[1])
    mins = ", ".join(f"d{k} {_metres(v)}" for k, v in (ordered if len(ordered) <= 6
                                                     else ordered[:3]))
    if len(ordered) > 6:
        mins += f" (smallest 3 of {len(ordered)})"
    hit = s.get("collided_edges", [])
    verdict = s.get("verdict")
    if verdict == "collided":
        head = f"COLLISION: {len(hit)} of {len(ordered)} edges reached d_i <= 0"
    elif verdict == "safe":
        head = "no collision: every edge kept d_i > 0"
    elif verdict == "diverged":
        judged = s.get("last_tick_judged", s["diverged"]["tick"] - 1)
        head = (f"DIVERGED: no collision up to tick {judged}, the last judged" if judged >= 0
                else "DIVERGED: no tick judged")
    else:
        head = (f"NO VERDICT: {s['ticks']} of {s['ticks_expected']} ticks recorded, "
                f"none collided")
    fields = [head]
    between = s.get("inside_r_between_ticks") or {}
    if between:
        edge, t = min(between.items(), key=lambda kv: kv[1])
        which = f"edge {edge}" if len(between) == 1 else f"{len(between)} edges"
        fields.append(f"WARNING: {which} inside r between ticks (t = {t:.3f} s): run.dt too "
                      f"coarse")  # (the verdict checks the ticks: summary.json says which)
    div = s.get("diverged")
    if div:
        fields.append(f"{div['quantity']} of agent {div['agent']} not finite at tick "
                      f"{div['tick']} (t = {div['t']:.3f} s): the run ended there")
    partial = "" if s.get("complete", True) else f" (of {s['ticks']} ticks)"
    if ordered:
        fields.append(f"min {mins}{partial}")
    pairs = s.get("non_neighbour_pairs_inside_r")
    if pairs and pairs["count"]:
        shown = ", ".join(f"{a}-{b}" for a, b in pairs["pairs"][:3])
        more = ", ..." if pairs["count"] > 3 else ""
        fields.append(f"{pairs['count']} non-neighbour pair{'s' * (pairs['count'] > 1)} "
                      f"inside r ({shown}{more}; closest {_metres(pairs['min_distance'])} m)")
    elif s.get("min_pair_distance") is not None:
        fields.append(f"min pair distance {_metres(s['min_pair_distance'])} m")
    if "final_tracking_error" in s:
        fields.append(f"final tracking error {s['final_tracking_error']:.2e} m")
    speed = s.get("ticks_per_second")
    speed = f"{speed:.0f} ticks/s" if speed and s["ticks"] else "speed unknown"
    if s.get("interrupted"):
        fields.append(f"interrupted at tick {s['ticks']} of {s['ticks_expected']}, {speed}")
    else:
        fields.append(f"{s['ticks']} ticks at {speed}")
    if "late_ticks_fraction" in s:
        fields.append(f"realtime: {100 * s['late_ticks_fraction']:.1f} % of ticks late, "
                      f"lateness p99 {1e3 * s['lateness_s']['p99']:.3g} ms")
    return lay_out(fields, width)


def print_summary(directory: Path, s: dict) -> None:
    from rich.console import Console

    con = Console(stderr=False, highlight=False)
    if not s.get("ticks") and not s.get("diverged"):
        con.print(f"no trajectory recorded -> {directory}", style="red", markup=False)
        return
    for line in summary_lines(s, con.width):
        style = "red" if line.startswith(("COLLISION", "DIVERGED", "NO VERDICT", "FAILED")) \
            else "green" if line.startswith("no collision") else None
        con.print(line, style=style, markup=False, soft_wrap=True)
    con.print(f"run directory: {directory}", markup=False, soft_wrap=True)
    late = s.get("late_ticks_fraction")
    if late is not None and late > LATE_WARN:
        # within 80 columns: the machine did not keep the clock, so the run's delays were not
        # the emulated links' alone
        typer.echo(f"warning: {100 * late:.1f} % of ticks late (over {100 * LATE_WARN:g} %): "
                   f"real delays added to the emulated ones", err=True)
