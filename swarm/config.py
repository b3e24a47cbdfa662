"""Run configuration: TOML in, one validated and fully defaulted dict out.

Everything a run needs is checked here, once, before any process starts. A mistake raises
:class:`ConfigError` with the key path, what was expected and what was found, e.g.
``agents[2].gains.kp: expected a number > 0, got -3``. ``agents[k]`` is the k-th ``[[agents]]``
table counted from 0, so agents[0] is agent 1 (the leader).
"""

from __future__ import annotations

import ipaddress
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import tomli_w

from swarm.text import ECHO_MAX, clip, clip_path  # noqa: F401  (what config errors echo)

REQUIRED = object()
LINK_CLASSES = ("sense", "command", "peer")


class ConfigError(ValueError):
    """A user mistake in a config, a sweep file or an override; str() is the whole message."""

    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}" if path else message)


def _finite(x: Any) -> bool:
    """math.isfinite that also says no to integers too large for a float."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def _show(value: Any) -> str:
    if isinstance(value, str):
        return clip(repr(value))
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, bool):
        return str(value).lower()
    text = str(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer"
    return text if len(text) <= 60 else text[:57] + "..."


# ---- names and endpoints: what becomes part of a Zenoh key, a path or a socket address --------

#: A run's name: part of its Zenoh keys (swarm/<name>-<hex>/...) and of its default folder
#: (runs/<name>-<time>), so neither a key wildcard (* $ ? #), nor a path separator, nor a
#: leading '.' ('..', hidden folders).
NAME_MAX = 64
#: A run id (--run-id): the name and 9 characters more (swarm up's default, <name>-<8 hex>).
RUN_ID_MAX = 80
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


def name_problem(value: Any, limit: int = NAME_MAX) -> str | None:
    """What is wrong with a run name or run id (None if nothing): 'expected ..., got ...'."""
    if isinstance(value, str) and len(value) <= limit and _NAME.fullmatch(value):
        return None
    return (f"expected a name of letters, digits, '.', '_' or '-', not starting with '.', "
            f"at most {limit} characters, got {_show(value)}")


def run_name(path: str, value: Any) -> str:
    problem = name_problem(value)
    if problem:
        raise ConfigError(path, problem)
    return value


ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "unixsock-stream")
_LABEL = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?")


def _host_ok(host: str) -> bool:
    """An IP literal (IPv6 in brackets) or a host name (RFC 1123 labels)."""
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
            return True
        except ValueError:
            return False
    labels = host.split(".")
    if labels[-1].isascii() and labels[-1].isdigit():  # numeric: it must be an IPv4 address
        try:
            ipaddress.IPv4Address(host)
            return True
        except ValueError:
            return False
    return len(host) <= 253 and all(_LABEL.fullmatch(label) for label in labels)


def endpoint_problem(value: Any, dial: bool = False) -> str | None:
    """What is wrong with a Zenoh endpoint (None if nothing), as 'expected ..., got ...':
    ``<protocol>/<host>:<port>`` (protocol tcp, udp, tls or quic; the host an IP address,
    IPv6 in brackets, or a name; the port 0-65535, 1-65535 to dial) or
    ``unixsock-stream/<path>``, each optionally followed by ``?metadata`` and ``#config``."""
    got = f", got {_show(value)}"
    if not isinstance(value, str):
        return "expected an endpoint string such as tcp/127.0.0.1:7447" + got
    address = value.split("#", 1)[0].split("?", 1)[0]
    proto, sep, rest = address.partition("/")
    if not sep or proto not in ENDPOINT_PROTOCOLS:
        return (f"expected an endpoint <protocol>/<host>:<port> such as tcp/127.0.0.1:7447, "
                f"the protocol one of {', '.join(ENDPOINT_PROTOCOLS)}" + got)
    if proto == "unixsock-stream":
        return None if rest and "\0" not in rest else (
            "expected unixsock-stream/<path of the socket>" + got)
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        return f"expected an endpoint {proto}/<host>:<port> (a port is needed)" + got
    if not _host_ok(host):
        return (f"expected a host that is an IP address (IPv6 in brackets, [::1]) or a host "
                f"name in the endpoint" + got)
    low = 1 if dial else 0
    if not (port.isascii() and port.isdigit() and len(port) <= 5 and
            low <= int(port) <= 65535):
        return (f"expected a port {low}-65535 in the endpoint"
                + (" (0 picks a free port when listening, it cannot be dialled)" if dial
                   else "") + got)
    return None


def _endpoints(dial: bool) -> Checker:
    def check(path: str, value: Any) -> list[str]:
        if not isinstance(value, list):
            raise ConfigError(path, f"expected a list of endpoint strings such as "
                                    f"[\"tcp/127.0.0.1:7447\"], got {_show(value)}")
        for k, ep in enumerate(value):
            problem = endpoint_problem(ep, dial)
            if problem:
                raise ConfigError(f"{path}[{k}]", problem)
        return list(value)

    return check


# ---- leaf checkers: (path, value) -> normalized value ----------------------------------------

Checker = Callable[[str, Any], Any]


def _bound(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def number(low: float | None = None, *, strict: bool = True, high: float | None = None,
           high_strict: bool = False, integer: bool = False) -> Checker:
    if integer:
        what = "an integer"
    else:
        what = "a number"
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if strict else '>='} {_bound(low)}")
    if high is not None:
        bounds.append(f"{'<' if high_strict else '<='} {_bound(high)}")
    expected = what + (" " + " and ".join(bounds) if bounds else "")

    def check(path: str, value: Any) -> Any:
        ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok_type:
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if not _finite(value) or (integer and abs(value) > 2**63):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if low is not None and (value <= low if strict else value < low):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        if high is not None and (value >= high if high_strict else value > high):
            raise ConfigError(path, f"expected {expected}, got {_show(value)}")
        return int(value) if integer else float(value)

    return check


def choice(*options: str) -> Checker:
    def check(path: str, value: Any) -> Any:
        if value not in options:
            listed = " | ".join(repr(o) for o in options)
            raise ConfigError(path, f"expected one of {listed}, got {_show(value)}")
        return value

    return check


def text(path: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ConfigError(path, f"expected a non-empty string, got {_show(value)}")
    return value


def _vec3(path: str, value: Any, limit: float | None) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in value)
        or not all(_finite(x) for x in value)
        or (limit is not None and not all(abs(x) <= limit for x in value))
    ):
        within = f", each at most {limit:g} in magnitude" if limit is not None else ""
        raise ConfigError(path, f"expected a list of 3 finite numbers{within}, got "
                                f"{_show(value)}")
    return [float(x) for x in value]


def vec3(limit: float) -> Checker:
    """A 3-vector whose every component is at most ``limit`` in magnitude."""
    return lambda path, value: _vec3(path, value, limit)


def unit_vec3(path: str, value: Any) -> list[float]:
    """A direction: any finite non-zero 3-vector, normalized."""
    v = _vec3(path, value, None)
    n = math.sqrt(sum(x * x for x in v))
    if math.isinf(n):  # squares past the largest float (g came out 0): hypot scales them;
        n = math.hypot(*v)  # only here, as its last bit may differ and move every run's g
    if n < 1e-9:
        raise ConfigError(path, f"expected a non-zero direction, got {_show(value)}")
    if abs(n - 1.0) < 1e-12:
        return v  # already unit: normalizing again would move the last bit (not idempotent)
    return [x / n for x in v]


def strings(path: str, value: Any) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(x, str) and x for x in value):
        raise ConfigError(path, f"expected a list of strings, got {_show(value)}")
    return list(value)


def boolean(path: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(path, f"expected true or false, got {_show(value)}")
    return value


def law_spec(path: str, value: Any) -> str:
    """controller.law: "builtin" or a user's law, loaded here (so that a bad one is a config
    error before the start), its file path made absolute (see swarm.law)."""
    from swarm import law

    if value == law.BUILTIN:
        return value
    if not isinstance(value, str) or not value:
        raise ConfigError(path, f"expected \"builtin\", \"path/to/file.py:function\" or "
                                f"\"package.module:function\", got {_show(value)}")
    spec = law.resolve(value)
    try:
        law.load(spec)
    except ValueError as exc:
        raise ConfigError(path, f"{clip(str(exc), 200)} (got {_show(value)})") from None
    return spec


@dataclass(frozen=True)
class Table:
    """A TOML table with known keys: name -> (checker or Table, default or REQUIRED or None).

    A default of None means optional with no value (the key is absent from the result)."""

    fields: dict[str, tuple[Any, Any]]

    def __call__(self, path: str, value: Any) -> dict:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise ConfigError(path, f"expected a table, got {_show(value)}")
        unknown = sorted(set(value) - set(self.fields))
        if unknown:
            known = ", ".join(self.fields)
            raise ConfigError(_join(path, clip(unknown[0])),
                              f"unknown key (known keys here: {known})")
        out: dict[str, Any] = {}
        for key, (check, default) in self.fields.items():
            sub = _join(path, key)
            if key in value:
                out[key] = check(sub, value[key])
            elif default is REQUIRED:
                raise ConfigError(sub, "missing (this key is required)")
            elif isinstance(check, Table) and isinstance(default, dict):
                out[key] = check(sub, default)
            elif default is not None:
                out[key] = default
        return out


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


# ---- bounds: generous physical limits, far from where the arithmetic of ticks, delays and
# states overflows or a buffer outgrows memory; every number the config takes has one (README,
# Configs) ----------------------------------------------------------------------------------

MAX_DURATION = 1e6  # s: run.duration (11.6 days; and at most MAX_STEPS steps)
MAX_STEPS = 1e8  # run.duration / run.dt
MIN_DT = 1e-6  # s: run.dt
MAX_DELAY = 3600.0  # s: a link's latency and jitter (a message due after the run never arrives)
MAX_TIMEOUT = 3600.0  # s: run.end_timeout
MAX_LENGTH = 1e6  # m: positions, distances, r, c, radius, noise, tolerances
MAX_SPEED = 1e4  # m/s: initial and reference velocities, velocity noise
MAX_RATE = 1e3  # rad/s: angular rates (leader.omega, formation and edge omega)
MAX_ANGLE = 1e6  # rad: leader.phase
MAX_GAIN = 1e6  # kp, kv, ko, eta, gamma
MAX_ACCEL = 1e12  # m/s^2: controller.a_max
MIN_D_FLOOR = 1e-12  # m: controller.d_floor (phi <= |nu| / d_floor stays finite)
MAX_SEED = 2**63 - 1  # run.seed

PROBABILITY = number(0.0, strict=False, high=1.0)
LENGTH = number(0.0, high=MAX_LENGTH)
GAIN = number(0.0, high=MAX_GAIN)
DELAY = number(0.0, strict=False, high=MAX_DELAY)
POSITION = vec3(MAX_LENGTH)
VELOCITY = vec3(MAX_SPEED)
RATES = vec3(MAX_RATE)

BURST = Table({
    "p_good_to_bad": (PROBABILITY, REQUIRED),
    "p_bad_to_good": (number(0.0, high=1.0), REQUIRED),
    "loss_good": (PROBABILITY, 0.0),
    "loss_bad": (PROBABILITY, 1.0),
})


def _link(defaults: bool) -> Table:
    """A link class; per-agent overrides have no defaults so that they inherit the global one."""
    d = (lambda v: v) if defaults else (lambda v: None)
    return Table({
        "latency": (DELAY, d(0.0)),
        "jitter": (DELAY, d(0.0)),
        "jitter_dist": (choice("uniform", "exponential"), d("uniform")),
        "dropout": (number(0.0, strict=False, high=1.0, high_strict=True), d(0.0)),
        "burst": (BURST, None),
    })


LINKS = Table({name: (_link(True), {}) for name in LINK_CLASSES})
AGENT_LINKS = Table({name: (_link(False), None) for name in LINK_CLASSES})

GAINS = Table({
    "kp": (GAIN, REQUIRED),
    "kv": (GAIN, REQUIRED),
    "ko": (number(0.0, strict=False, high=MAX_GAIN), 0.0),
})

EDGE = Table({
    "c": (LENGTH, REQUIRED),
    "g": (unit_vec3, REQUIRED),
    "omega": (RATES, None),
})

AGENT = Table({
    "p0": (POSITION, REQUIRED),
    "v0": (VELOCITY, [0.0, 0.0, 0.0]),
    "parent": (number(integer=True), None),
    "edge": (EDGE, None),
    "gains": (GAINS, None),
    "links": (AGENT_LINKS, None),
})

SCHEMA = Table({
    "run": (Table({
        "name": (run_name, "run"),
        "duration": (number(0.0, high=MAX_DURATION), REQUIRED),
        "dt": (number(MIN_DT, strict=False, high=MAX_DURATION), REQUIRED),
        "control_dt": (number(MIN_DT, strict=False, high=MAX_DURATION), None),
        "seed": (number(0, strict=False, high=MAX_SEED, integer=True), 0),
        "mode": (choice("lockstep", "realtime"), "lockstep"),
        "on_agent_loss": (choice("abort", "hold", "zero"), "abort"),
        "restart": (choice("never", "on-failure"), "never"),
        "max_restarts": (number(0, strict=False, high=100, integer=True), 3),
        "restart_backoff": (number(0.0, strict=False, high=60.0), 0.5),
        "rejoin_timeout": (number(0.0, high=20.0), 10.0),
        "end_timeout": (number(0.0, high=MAX_TIMEOUT), 30.0),
    }), REQUIRED),
    "controller": (Table({
        "nominal": (choice("distributed", "communicated"), "distributed"),
        "barrier": (choice("divergent_flow", "none", "cbf_qp"), "divergent_flow"),
        "r": (LENGTH, REQUIRED),
        "eta": (GAIN, 1.0),
        "d_floor": (number(MIN_D_FLOOR, strict=False, high=MAX_LENGTH), 1e-6),
        "a_max": (number(0.0, high=MAX_ACCEL), None),
        "gamma": (GAIN, 1.0),
        "cbf_braking": (choice("reciprocal", "follower"), "reciprocal"),
        "flow_source": (choice("velocity", "range"), "velocity"),
        "flow_filter_tau": (number(0.0, strict=False, high=MAX_DURATION), 0.02),
        "predict": (choice("none", "constant_velocity", "model"), "none"),
        "law": (law_spec, "builtin"),
    }), REQUIRED),
    "leader": (Table({
        "trajectory": (choice("static", "line", "circle", "helix"), "static"),
        "start": (POSITION, None),
        "velocity": (VELOCITY, None),
        "center": (POSITION, None),
        "radius": (LENGTH, None),
        "omega": (number(-MAX_RATE, strict=False, high=MAX_RATE), None),
        "phase": (number(-MAX_ANGLE, strict=False, high=MAX_ANGLE), 0.0),
        "climb": (number(-MAX_SPEED, strict=False, high=MAX_SPEED), 0.0),
    }), {}),
    "formation": (Table({"omega": (RATES, [0.0, 0.0, 0.0])}), {}),
    "sensing": (Table({
        "position_noise": (number(0.0, strict=False, high=MAX_LENGTH), 0.0),
        "velocity_noise": (number(0.0, strict=False, high=MAX_SPEED), 0.0),
    }), {}),
    "links": (LINKS, {}),
    "metrics": (Table({"settle_tol": (LENGTH, 0.05)}), {}),
    # the 3-D view (swarm up --view, swarm view): samples per second of sim time, seconds of
    # trail behind each agent
    "view": (Table({"rate": (number(0.0, high=120.0), 30.0),
                    "trail": (number(0.0, strict=False, high=60.0), 2.0)}), {}),
    "transport": (Table({
        "listen": (_endpoints(dial=False), []),
        "connect": (_endpoints(dial=True), []),
        "topology": (choice("auto", "mesh", "sparse"), "auto"),
        "access_control": (boolean, False),
        "tls": (Table({
            "ca": (text, REQUIRED),
            "cert": (text, REQUIRED),
            "key": (text, REQUIRED),
            "mutual": (boolean, False),
        }), None),
        "auth": (Table({"users": (text, REQUIRED)}), None),
    }), {}),
    "agents": (lambda path, value: value, REQUIRED),
})

LEADER_NEEDS = {"line": ("velocity",), "circle": ("center", "radius", "omega"),
                "helix": ("center", "radius", "omega")}


def validate(raw: Any) -> dict:
    """Check a parsed TOML document and return the resolved config (defaults filled in)."""
    cfg = SCHEMA("", raw)
    agents_raw = cfg["agents"]
    if not isinstance(agents_raw, list):
        raise ConfigError("agents", f"expected an array of tables [[agents]], got "
                                    f"{_show(agents_raw)}")
    for k, a in enumerate(agents_raw):
        if not isinstance(a, dict):
            raise ConfigError(f"agents[{k}]", f"expected a table (one [[agents]] entry), got "
                                              f"{_show(a)}")
    if len(agents_raw) < 2:
        raise ConfigError("agents", f"expected at least 2 agents (a leader and a follower), "
                                    f"got {len(agents_raw)}")
    r = cfg["controller"]["r"]
    agents = []
    for k, a in enumerate(agents_raw):
        path = f"agents[{k}]"
        agent = AGENT(path, a)
        agent_id = k + 1
        if k == 0:
            for key in ("edge", "parent"):
                if key in agent:
                    raise ConfigError(f"{path}.{key}", "the leader (agent 1) has no neighbour; "
                                                       "remove this key")
            gains = agent.get("gains", {"kp": 4.0, "kv": 4.0, "ko": 0.0})
            agent["gains"] = gains
        else:
            for key in ("edge", "gains"):
                if key not in agent:
                    raise ConfigError(f"{path}.{key}", "missing (every follower needs it)")
            parent = agent.get("parent", agent_id - 1)
            if not 1 <= parent < agent_id:
                raise ConfigError(f"{path}.parent", f"expected the id of an agent before this "
                                                    f"one (1..{agent_id - 1}), got {parent}")
            agent["parent"] = parent
            if agent["edge"]["c"] <= r:
                raise ConfigError(f"{path}.edge.c", f"expected a desired distance c > r = {r:g}, "
                                                    f"got {agent['edge']['c']:g}")
        agents.append(agent)
    for k, agent in enumerate(agents[1:], start=1):
        pp = agents[agent["parent"] - 1]["p0"]
        dist = math.dist(agent["p0"], pp)
        if dist - r <= 0:
            raise ConfigError(f"agents[{k}].p0", f"agent {k + 1} starts {dist:.4g} m from its "
                                                 f"neighbour, agent {agent['parent']}: expected "
                                                 f"more than r = {r:g} m (d_{k + 1}(0) > 0)")
    cfg["agents"] = agents
    run = cfg["run"]
    if run["dt"] > run["duration"]:  # one step would already run past the duration
        raise ConfigError("run.dt", f"expected a step of at most run.duration = "
                                    f"{run['duration']:g} s, got {run['dt']:g}")
    steps = run["duration"] / run["dt"]
    if not steps <= MAX_STEPS:
        raise ConfigError("run.dt", f"expected a step giving at most {MAX_STEPS:g} steps over "
                                    f"run.duration = {run['duration']:g} s, got {run['dt']:g}")
    control_dt = run.get("control_dt", run["dt"])
    ratio = control_dt / run["dt"]
    if not (1 - 1e-9 <= ratio <= steps * (1 + 1e-9)) or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ConfigError("run.control_dt", f"expected a whole multiple of run.dt = "
                                            f"{run['dt']:g} (at least run.dt, at most "
                                            f"run.duration), got {control_dt:g}")
    run["control_dt"] = control_dt
    if cfg["controller"]["law"] != "builtin" and cfg["controller"]["barrier"] == "cbf_qp":
        raise ConfigError("controller.law", "a custom law replaces the follower's whole law: "
                                            "expected controller.barrier 'divergent_flow' or "
                                            "'none' with it, got 'cbf_qp'")
    if cfg["controller"]["barrier"] == "cbf_qp" and "a_max" not in cfg["controller"]:
        raise ConfigError("controller.a_max", "missing (barrier 'cbf_qp' needs the actuator "
                                              "bound a_max of its braking-distance barrier)")
    transport = cfg["transport"]
    if transport["access_control"] and "auth" not in transport:
        raise ConfigError("transport.access_control", "expected a [transport.auth] table too: "
                                                      "access control tells processes apart "
                                                      "by the user they sign in as")
    leader = cfg["leader"]
    for key in LEADER_NEEDS.get(leader["trajectory"], ()):
        if key not in leader:
            raise ConfigError(f"leader.{key}", f"missing (trajectory "
                                               f"{leader['trajectory']!r} needs it)")
    return cfg


# ---- overrides --------------------------------------------------------------------------------


def parse_path(dotted: str) -> list[str | int]:
    """'agents[2].gains.kp' -> ['agents', 2, 'gains', 'kp']."""
    out: list[str | int] = []
    shown = clip(dotted)
    for part in dotted.split("."):
        name, _, rest = part.partition("[")
        if not name and not out or not part:
            raise ConfigError(shown, "expected a dotted key such as run.dt or agents[1].gains.kp")
        if name:
            out.append(name)
        while rest:
            idx, sep, rest = rest.partition("]")
            if not sep or not (idx.isascii() and idx.isdigit()) or len(idx) > 6:
                raise ConfigError(shown, "expected an index like agents[1]")
            out.append(int(idx))
            if rest and not rest.startswith("["):
                raise ConfigError(shown, "expected a '.' or '[' after an index")
            rest = rest[1:]
    if not out or any(p == "" for p in out):
        raise ConfigError(shown, "expected a dotted key such as run.dt or agents[1].gains.kp")
    return out


def parse_value(text_value: str) -> Any:
    """A TOML value ('0.02', '[1, 0, 0]', 'true', '"x"'); anything else is taken as a string."""
    try:
        return tomllib.loads(f"v = {text_value}")["v"]
    except (tomllib.TOMLDecodeError, ValueError, RecursionError):
        return text_value


def set_path(doc: dict, dotted: str, value: Any) -> None:
    """Set a dotted key in a raw document, creating tables on the way."""
    keys = parse_path(dotted)
    node: Any = doc
    where = ""
    for key, nxt in zip(keys, keys[1:] + [None]):
        if isinstance(key, int):
            if not isinstance(node, list) or key >= len(node):
                size = len(node) if isinstance(node, list) else 0
                raise ConfigError(clip(f"{where}[{key}]"), f"no such entry (there are {size})")
            where = f"{where}[{key}]"
        else:
            if not isinstance(node, dict):
                raise ConfigError(clip(where), f"expected a table to hold {clip(repr(key))}")
            where = _join(where, key)
        if nxt is None:
            node[key] = value
            return
        if isinstance(key, str) and key not in node:
            node[key] = [] if isinstance(nxt, int) else {}
        node = node[key]


def apply_overrides(doc: dict, overrides: list[str]) -> None:
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {clip(item)}", "expected dotted.key=value")
        try:
            set_path(doc, key.strip(), parse_value(value.strip()))
        except ConfigError as exc:
            raise ConfigError(f"--set {clip(item)}", str(exc)) from None


class OverrideError(ConfigError):
    """A validation error on a key that a --set override wrote."""


def read_toml(path: Path) -> dict:
    """A TOML file as a dict; UTF-8, with or without a byte-order mark (editors on Windows
    write one); anything else is a ConfigError naming the file."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError("", f"{clip_path(path)}: no such file") from None
    except OSError as exc:
        raise ConfigError("", f"{clip_path(path)}: cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError:
        raise ConfigError("", f"{clip_path(path)}: expected a UTF-8 TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("", f"{clip_path(path)}: not valid TOML: {exc}") from None
    except (ValueError, RecursionError) as exc:  # tomllib's limits (huge ints, deep nesting)
        raise ConfigError("", f"{clip_path(path)}: not valid TOML: "
                              f"{type(exc).__name__}") from None


def load(path: str | Path, overrides: list[str] | None = None) -> dict:
    """Read, override and validate a config file."""
    doc = read_toml(Path(path))
    overrides = overrides or []
    apply_overrides(doc, overrides)
    try:
        return resolve_files(validate(doc), Path(path).parent)
    except ConfigError as exc:
        # the last override of a key is the one in effect (apply_overrides applies them in
        # order): it is the one to blame
        for item in reversed(overrides):
            key = item.partition("=")[0].strip()
            cut = exc.path.endswith("...") and key.startswith(exc.path[:-3])  # a long key
            if cut or exc.path == key or exc.path.startswith((key + ".", key + "[")) \
                    or key.startswith((exc.path + ".", exc.path + "[")):
                raise OverrideError(exc.path, f"{str(exc)[len(exc.path) + 2:]} (from --set "
                                              f"{clip(item)})") from None
        raise


def resolve_files(cfg: dict, base: Path) -> dict:
    """Make the transport's file paths absolute (relative ones are relative to the config
    file's folder) and check that they can be read; the users file must have a line for
    every process of the run."""
    from swarm.bus import security

    t = cfg["transport"]
    files = [("tls", k) for k in ("ca", "cert", "key") if "tls" in t] + \
        ([("auth", "users")] if "auth" in t else [])
    for table, key in files:
        where = f"transport.{table}.{key}"
        path = (base / t[table][key]).resolve()
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            why = exc.strerror if isinstance(exc, OSError) else "not a text file"
            raise ConfigError(where, f"cannot read {str(path)!r} ({why})") from None
        t[table][key] = str(path)
        if text.startswith(("\ufeff", "\xef\xbb\xbf")):  # (as UTF-8 or as Latin-1)
            raise ConfigError(where, f"{str(path)!r} starts with a byte-order mark, which "
                                     f"Zenoh reads as part of its first line: expected it "
                                     f"saved without one")
        if key == "users":
            try:
                users = security.read_users(path)
            except ValueError as exc:
                raise ConfigError(where, f"{str(path)!r} {exc}") from None
            missing = [u for u in security.process_names(len(cfg["agents"])) if u not in users]
            if missing:
                raise ConfigError(where, f"{str(path)!r} has no line for {', '.join(missing)}"
                                         f" (expected user:password lines for every process;"
                                         f" `swarm users --agents N` writes one)")
        elif "BEGIN" not in text:
            raise ConfigError(where, f"{str(path)!r}: expected a PEM file")
    return cfg


def dumps(cfg: dict) -> str:
    """The resolved config as TOML; load(dumps(cfg)) == cfg."""
    return tomli_w.dumps(cfg)


def link_params(cfg: dict, link_class: str, agent_index: int) -> dict:
    """The effective parameters of a link class for one agent: global values, per-agent overrides."""
    merged = dict(cfg["links"][link_class])
    override = cfg["agents"][agent_index].get("links", {}).get(link_class, {})
    merged.update(override)
    return merged
