"""The JSON bodies of the control plane: what a Report's or a Control's ``info`` says.

codec.decode checks a Report or a Control as a message (its fields are strings of at most
MAX_TEXT characters); this module checks the text inside, which every reader of the control
plane must do before it uses any of it (the supervisor, every child's node, the monitor, a
restarted agent). A body is parsed as JSON (at most MAX_BODY characters, at most MAX_DEPTH
levels deep) and held to the schema of its kind; anything else raises WireError naming what is
wrong ('malformed'; 'oversized' past MAX_BODY; 'wrong_sender' for a kind its role never
sends, or an error report that names another process), and the reader drops and counts it.

The schema (``float`` accepts an int; ``finite`` rejects NaN and infinities):

- Control ``start``: exactly ``{t0: finite float, config_digest: str}``.
- Report ``wired``: empty text.
- Report ``wiring`` (not wired yet): exactly ``{waits_for: str}``.
- Report ``done``: an object (the process's statistics) whose known fields (DONE_FIELDS) have
  their types; other fields are kept as they are (a newer process may say more). Statistics
  may be infinite (a distance never measured) but are numbers.
- Report ``error``: exactly ``{role: str, id: int, type: str, message: str, traceback: str}``,
  role and id those of the report.
- Report ``event`` (the world only): exactly ``{event, agent: int, tick: int, t: finite
  float}`` plus the fields of its kind (EVENTS).
- Report ``rejoined`` (an agent only): exactly ``{first_seq: int, world_tick: int,
  measurements_resent: int}``.

This module is a leaf of the wire layer: it imports swarm.wire.messages only.
"""

from __future__ import annotations

import json
import math
from typing import Any, Callable

from swarm.errors import QUANTITIES
from swarm.wire.arrivals import Sent
from swarm.wire.messages import MAX_TEXT, Control, Report, WireError

#: Characters a body may have (a done report of a run of hundreds of agents fits).
MAX_BODY = MAX_TEXT
#: Nesting levels a body may have (a done report has 5; json and the writers of summary.json
#: recurse, so a deeply nested forgery would otherwise raise RecursionError in them).
MAX_DEPTH = 10

#: The events the world reports live, each with the fields of its kind: (required, optional).
EVENTS: dict[str, tuple[dict[str, str], dict[str, str]]] = {
    "agent_down": ({"meanwhile": "str"}, {}),
    "agent_rejoined": ({"seq": "int"}, {}),
    "agent_lost": ({"policy": "str"}, {"why": "str"}),
}
_EVENT_BASE = {"event": "str", "agent": "int", "tick": "int", "t": "finite"}

#: Which roles send which report kinds (wired, done and error: every role).
_SENDERS = {"event": {"world"}, "rejoined": {"agent"}}


def _clip(v: Any) -> str:
    """A value of a body in an error message: it is logged, so never more than 40
    characters of what a sender wrote."""
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_int(v: Any) -> bool:
    return type(v) is int


def _is_number(v: Any) -> bool:
    return type(v) in (int, float)


def _is_finite(v: Any) -> bool:
    return type(v) is int or type(v) is float and math.isfinite(v)


def _dict_of(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda v: type(v) is dict and all(check(x) for x in v.values())


def _list_of(check: Callable[[Any], bool]) -> Callable[[Any], bool]:
    return lambda v: type(v) is list and all(check(x) for x in v)


def _event_record(v: Any) -> bool:
    try:
        check_event(v)
    except WireError:
        return False
    return True


def _sent(v: Any) -> bool:
    """An agent's count of what it sent on its command link and, if it has followers, its
    peer link (swarm.wire.arrivals.Sent.summary): a count, and at most that many and at most
    Sent.TAIL seqs, increasing, from 0."""
    return type(v) is dict and "command" in v and set(v) <= {"command", "peer"} and all(
        type(s) is dict and set(s) == {"count", "last_seqs"} and _is_int(s["count"])
        and _list_of(_is_int)(s["last_seqs"])
        and len(s["last_seqs"]) <= min(s["count"], Sent.TAIL)
        and all(a < b for a, b in zip(s["last_seqs"], s["last_seqs"][1:]))
        and (not s["last_seqs"] or s["last_seqs"][0] >= 0) for s in v.values())


_CHECKS: dict[str, Callable[[Any], bool]] = {
    "str": lambda v: type(v) is str,
    "int": _is_int,
    "number": _is_number,
    "finite": _is_finite,
    "bool": lambda v: type(v) is bool,
    "dict": lambda v: type(v) is dict,
    "list": lambda v: type(v) is list,
}

#: The fields of a done report that the supervisor reads (from the world, the agents, the
#: monitor and the recorder: world/process.py, agents/process.py, swarm/roles/*/process.py),
#: with the check of each.
DONE_FIELDS: dict[str, Callable[[Any], bool]] = {
    "mode": _CHECKS["str"],
    "wall_time": _is_number,
    "ticks_per_second": lambda v: v is None or _is_number(v),
    "lateness_s": _dict_of(_is_number),
    "late_ticks": _is_int,
    "late_ticks_fraction": _is_number,
    "lateness_by_tenth": _list_of(_dict_of(_is_number)),
    "links": _dict_of(_CHECKS["dict"]),
    "agent_losses": _list_of(_event_record),
    "agent_events": _list_of(_event_record),
    "controller": _dict_of(_is_number),
    "monitor": _CHECKS["dict"],  # and its fields, MONITOR_FIELDS
    "frames_written": _is_int,
    "frames_missing": _is_int,
    "frames_dropped": _is_int,
    "diverged": lambda v: v is None or (isinstance(v, dict) and bool(check_diverged(v))),
    "ended_at": _is_int,
    "sent": _sent,
    # the positions where a law diverged, if the world stopped there (WorldRole.state_at)
    "state_at_divergence": lambda v: v is None or _list_of(
        lambda row: type(row) is list and len(row) == 3 and all(map(_is_finite, row)))(v),
    "wire_errors": _dict_of(_is_int),
    "rss_mb": _is_number,
    "peak_rss_mb": _is_number,
    "pss_mb": _is_number,
}

#: The fields of the monitor's verdict (done["monitor"]).
MONITOR_FIELDS: dict[str, Callable[[Any], bool]] = {
    "agent_presence": _list_of(_CHECKS["dict"]),
    "ticks_checked": _is_int,
    "frames_missing": _is_int,
    "ended_at": _is_int,
    "alerts": _is_int,
    "edge_alerts": _is_int,
    "pair_alerts": _is_int,
    "first_alerts": _list_of(_CHECKS["dict"]),
    "first_edge_alert": lambda v: v is None or isinstance(v, dict),
    "stopped": _CHECKS["str"],
}


def parse(text: str, what: str) -> Any:
    """A body's JSON value; raises WireError if it is too long, too deep or not JSON."""
    if type(text) is not str:
        raise WireError("malformed", f"{what}: expected text")
    if len(text) > MAX_BODY:
        raise WireError("oversized", f"{what}: {len(text)} characters > {MAX_BODY}")
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as exc:  # RecursionError: nested too deep for json
        raise WireError("malformed", f"{what}: not JSON ({type(exc).__name__})") from None
    _check_depth(value, what)
    return value


def _check_depth(value: Any, what: str) -> None:
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if type(v) is dict:
            v = v.values()
        elif type(v) is not list:
            continue
        if depth > MAX_DEPTH:
            raise WireError("malformed", f"{what}: nested more than {MAX_DEPTH} levels")
        stack.extend((x, depth + 1) for x in v)


def _object(value: Any, what: str) -> dict:
    if type(value) is not dict:
        raise WireError("malformed", f"{what}: expected a JSON object, got "
                                     f"{type(value).__name__}")
    return value


def _exactly(value: Any, what: str, required: dict[str, str],
             optional: dict[str, str] | None = None) -> dict:
    """``value`` as an object with exactly the fields ``required`` (and any of ``optional``),
    each of its kind (a key of _CHECKS)."""
    obj = _object(value, what)
    optional = optional or {}
    missing = [name for name in required if name not in obj]
    if missing:
        raise WireError("malformed", f"{what}: missing {', '.join(missing)}")
    extra = [name for name in obj if name not in required and name not in optional]
    if extra:
        raise WireError("malformed", f"{what}: unknown field {_clip(extra[0])}")
    for name, v in obj.items():
        kind = required.get(name) or optional[name]
        if not _CHECKS[kind](v):
            raise WireError("malformed", f"{what}.{name}: expected {_KIND_NAMES[kind]}")
    return obj


_KIND_NAMES = {"str": "a string", "int": "an integer", "number": "a number",
               "finite": "a finite number", "bool": "true or false", "dict": "an object",
               "list": "a list"}


def check_start(info: Any) -> dict:
    """The run's start information as a dict ({t0, config_digest}); raises WireError."""
    return _exactly(info, "start", {"t0": "finite", "config_digest": "str"})


def start_body(ctl: Control) -> dict:
    """The body of a Control 'start' (parsed and checked); raises WireError."""
    return check_start(parse(ctl.info, "start"))


def check_diverged(info: Any) -> dict:
    """A divergence record {agent, tick, t, quantity} (swarm.errors.Diverged); raises
    WireError."""
    body = _exactly(info, "diverged", {"agent": "int", "tick": "int", "t": "finite",
                                       "quantity": "str"})
    if body["quantity"] not in QUANTITIES:
        raise WireError("malformed", f"diverged.quantity: unknown {_clip(body['quantity'])}")
    return body


def check_end(info: Any) -> dict:
    """The world's end of a run before its last tick: {tick} (no frame, no measurement from
    that tick on); raises WireError."""
    return _exactly(info, "end", {"tick": "int"})


def check_event(info: Any) -> dict:
    """One of the world's event records ({event, agent, tick, t, ...}); raises WireError."""
    obj = _object(info, "event")
    kind = obj.get("event")
    if type(kind) is not str or kind not in EVENTS:
        raise WireError("malformed", f"event: unknown event {_clip(kind)}")
    required, optional = EVENTS[kind]
    return _exactly(obj, f"event {kind}", {**_EVENT_BASE, **required}, optional)


def check_done(info: Any) -> dict:
    """A process's end-of-run statistics; raises WireError."""
    obj = _object(info, "done")
    for name, check in DONE_FIELDS.items():
        if name in obj and not check(obj[name]):
            raise WireError("malformed", f"done.{name}: not of its type")
    verdict = obj.get("monitor")
    if verdict is not None:
        for name, check in MONITOR_FIELDS.items():
            if name in verdict and not check(verdict[name]):
                raise WireError("malformed", f"done.monitor.{name}: not of its type")
    return obj


def report_body(rep: Report) -> dict:
    """The body of a Report, parsed and checked against the schema of its kind ({} for
    'wired'); raises WireError."""
    what = rep.what
    senders = _SENDERS.get(what)
    if senders is not None and rep.role not in senders:
        raise WireError("wrong_sender", f"a {what!r} report from {_clip(rep.role)} {rep.ident}")
    if what == "wired":
        if rep.info:
            raise WireError("malformed", "wired: expected no body")
        return {}
    if what == "done":
        return check_done(parse(rep.info, "done"))
    if what == "error":
        body = _exactly(parse(rep.info, "error"), "error",
                        {"role": "str", "id": "int", "type": "str", "message": "str",
                         "traceback": "str"})
        if (body["role"], body["id"]) != (rep.role, rep.ident):
            raise WireError("wrong_sender", f"an error of {_clip(body['role'])} {body['id']} "
                                            f"reported by {_clip(rep.role)} {rep.ident}")
        return body
    if what == "event":
        return check_event(parse(rep.info, "event"))
    if what == "wiring":  # not wired yet: what it waits for
        return _exactly(parse(rep.info, "wiring"), "wiring", {"waits_for": "str"})
    if what == "rejoined":
        return _exactly(parse(rep.info, "rejoined"), "rejoined",
                        {"first_seq": "int", "world_tick": "int",
                         "measurements_resent": "int"})
    raise WireError("malformed", f"report: unknown kind {_clip(what)}")
