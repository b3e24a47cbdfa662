"""Run configuration: TOML in, one validated and fully defaulted dict out.

Everything a run needs is checked here, once, before any process starts. A mistake raises
:class:`ConfigError` with the key path, what was expected and what was found, e.g.
``agents[2].gains.kp: expected a number > 0, got -3``. ``agents[k]`` is the k-th ``[[agents]]``
table counted from 0, so agents[0] is agent 1 (the leader).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import tomli_w

# the checkers the schema is built of; those other modules use through swarm.config too
from swarm.checkers import (NAME_MAX, REQUIRED, RUN_ID_MAX, ConfigError, Table,  # noqa: F401
                            _endpoints, _finite, _join, _show, boolean, choice,
                            endpoint_problem, law_spec, name_problem, number, run_name, text,
                            unit_vec3, vec3)
from swarm.text import ECHO_MAX, clip, clip_path  # noqa: F401  (what config errors echo)

LINK_CLASSES = ("sense", "command", "peer")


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
MAX_HOSTED = 4096  # run.agents_per_process
MAX_RATE_BPS = 1e11  # bit/s: network.rate
MAX_QUEUE = 1_000_000  # messages: links.<class>.queue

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
        # lossy: a lost message is gone (datagrams); reliable: it is sent again after rto,
        # doubling, and holds back those behind it (TCP; swarm calibrate measures rto); of
        # the lost, fast_share are sent again after fast_retransmit instead (TCP's fast
        # retransmit, once later segments are acknowledged), the rest after rto
        "model": (choice("lossy", "reliable"), d("lossy")),
        "rto": (number(0.0, high=MAX_DELAY), d(0.2)),
        "fast_share": (PROBABILITY, d(0.0)),
        "fast_retransmit": (DELAY, d(0.001)),
        # reliable: at most queue messages wait behind a late one, the next are lost until
        # one arrives on its own time (a sender that drops or skips while stalled); unset:
        # every one waits
        "queue": (number(0, strict=False, high=MAX_QUEUE, integer=True), None),
    })


def _network(defaults: bool) -> dict:
    """A kernel link's impairments (network.namespaces): each direction of an agent's veth."""
    d = (lambda v: v) if defaults else (lambda v: None)
    return {
        "loss": (number(0.0, strict=False, high=1.0, high_strict=True), d(0.0)),
        "rate": (number(0.0, strict=False, high=MAX_RATE_BPS), d(0.0)),  # bit/s, 0: none
        "delay": (DELAY, d(0.0)),
        "jitter": (DELAY, d(0.0)),
    }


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
    "network": (Table(_network(False)), None),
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
        # the processes engine: agents in one process (an agent host), each still its own
        # participant on the wire (docs/architecture.md)
        "agents_per_process": (number(1, strict=False, high=MAX_HOSTED, integer=True), 1),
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
    # runs across real kernel network stacks (docs/network.md)
    "network": (Table({"namespaces": (boolean, False),
                       # s: TCP's retransmission floor on the run's routes (0: the kernel's,
                       # 200 ms on Linux), with quick ACKs when set; unset: 0, or
                       # UDP_RTO_MIN with protocol 'udp'
                       "rto_min": (number(0.0, strict=False, high=1.0), None),
                       # s: in lockstep, a process that waited this long for its next
                       # input sends its last messages again (0: never); unset: RESEND_AFTER
                       # across namespaces with kernel loss, else 0
                       "resend_after": (number(0.0, strict=False, high=1.0), None),
                       # what carries a realtime run's data: tcp, or udp datagrams (the
                       # control plane stays on tcp)
                       "protocol": (choice("tcp", "udp"), "tcp"),
                       **_network(True)}), {}),
    "agents": (lambda path, value: value, REQUIRED),
})

LEADER_NEEDS = {"line": ("velocity",), "circle": ("center", "radius", "omega"),
                "helix": ("center", "radius", "omega")}


def _agents(agents_raw: list, r: float) -> list[dict]:
    """The [[agents]] tables checked: the leader without a neighbour, each follower with its
    edge (c > r), gains and a parent before it, every follower starting more than r from its
    neighbour."""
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
    return agents


def _check_network(cfg: dict) -> None:
    """A kernel impairment is applied on an agent's own link: it needs its namespaces. UDP
    carries a realtime run's data, across namespaces, unencrypted."""
    if datagrams(cfg):
        needs = [(not cfg["network"]["namespaces"], "network.namespaces = true",
                  "the kernel links it runs over"),
                 (cfg["run"]["mode"] != "realtime", "run.mode = 'realtime'",
                  "lockstep waits for every message, which a lost datagram never brings"),
                 (bool(cfg["transport"].get("tls")), "no [transport.tls]",
                  "datagrams are not encrypted")]
        for unmet, need, why in needs:
            if unmet:
                raise ConfigError("network.protocol", f"'udp' needs {need} ({why}): expected "
                                                      f"'tcp' or {need}")
    if cfg["network"]["namespaces"]:
        return
    tables = [("network", cfg["network"])] + [(f"agents[{k}].network", a["network"])
                                              for k, a in enumerate(cfg["agents"])
                                              if a.get("network")]
    for path, table in tables:
        for key in ("loss", "rate", "delay", "jitter"):
            if table.get(key):
                raise ConfigError(f"{path}.{key}", "a kernel impairment needs network.namespaces "
                                                   "= true (each agent on a link of its own)")


#: s: network.rto_min when unset in a run with protocol 'udp', whose sessions keep Zenoh's
#: 10 s lease (swarm.bus.zenoh_bus.DATAGRAM_LEASE_MS): at 30 % loss 4 of 10 such runs started
#: with the kernel's 200 ms floor, 9 of 13 with 2 ms (docs/network.md).
UDP_RTO_MIN = 0.002


#: s: network.resend_after when unset in a run across namespaces with kernel loss. Lockstep
#: at 10 % loss (paper.toml, rto_min 1 ms): copies after 1 ms gave a median of 22.4 % of the
#: lossless speed over five rounds, 8 to 11 % without; after 0.5 ms, a median of 239 ticks/s
#: against 213 after 1 ms over seven rounds side by side, faster in six; after 0.25 ms, one
#: round of three fell to 48 (docs/network.md).
RESEND_AFTER = 0.0005


def datagrams(cfg: dict) -> bool:
    """Whether a run's data travels as datagrams: network.protocol = 'udp' (docs/network.md)."""
    return cfg["network"]["protocol"] == "udp"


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
    cfg["agents"] = _agents(agents_raw, cfg["controller"]["r"])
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
    _check_network(cfg)
    if cfg["network"].get("rto_min") is None:
        cfg["network"]["rto_min"] = UDP_RTO_MIN if datagrams(cfg) else 0.0
    if cfg["network"].get("resend_after") is None:
        lossy = cfg["network"]["namespaces"] and (cfg["network"]["loss"] > 0 or any(
            a.get("network", {}).get("loss", 0) > 0 for a in cfg["agents"]))
        cfg["network"]["resend_after"] = RESEND_AFTER if lossy else 0.0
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


#: What each leader trajectory reads of [leader] (swarm.reference.leader_trajectory).
LEADER_USES = {"static": ("start",), "line": ("start", "velocity"),
               "circle": ("center", "radius", "omega", "phase"),
               "helix": ("center", "radius", "omega", "phase", "climb")}
#: The keys of a link class that only the reliable model reads.
RELIABLE_ONLY = ("rto", "fast_share", "fast_retransmit", "queue")


def unused(doc: dict, cfg: dict) -> list[str]:
    """The keys of the raw document ``doc`` (its --set applied) that the modes of ``cfg``, its
    validated config, never read, given a value other than their default (a run's own
    config.toml, which holds every default, gives none), each as 'key: why': a leader key of
    another trajectory, the CBF-QP's keys under another barrier, the reliable model's under
    the lossy one, the leader's ko. Warnings, not errors: a sweep's [set] gives a key to every
    variant, some of which do not read it."""
    def table(d: Any, key: str) -> dict:
        value = d.get(key) if isinstance(d, dict) else None
        return value if isinstance(value, dict) else {}

    def given(values: dict, schema: Table, keys) -> list[str]:  # set, and not to the default
        return [k for k in keys if k in values and values[k] != schema.fields[k][1]]

    out = []
    kind = cfg["leader"]["trajectory"]
    uses = LEADER_USES[kind]
    leader = table(doc, "leader")
    out += [f"leader.{k}: not read by trajectory {kind!r} (it reads {', '.join(uses)})"
            for k in given(leader, SCHEMA.fields["leader"][0],
                           [k for k in leader if k != "trajectory" and k not in uses])]
    barrier = cfg["controller"]["barrier"]
    if barrier != "cbf_qp":
        out += [f"controller.{k}: read by barrier 'cbf_qp' only (this run's is {barrier!r})"
                for k in given(table(doc, "controller"), SCHEMA.fields["controller"][0],
                               ("gamma", "cbf_braking"))]
    for cls, link in table(doc, "links").items():
        models = {cfg["links"][cls]["model"]} | {table(table(a, "links"), cls).get("model")
                                                  for a in cfg["agents"]} \
            if cls in LINKS.fields else set()  # (an agent's link may be reliable alone)
        if isinstance(link, dict) and models and "reliable" not in models:
            out += [f"links.{cls}.{k}: read by model 'reliable' only"
                    for k in given(link, LINKS.fields[cls][0], RELIABLE_ONLY)]
    agents = doc.get("agents")
    if isinstance(agents, list) and agents and table(agents[0], "gains").get("ko", 0.0) != 0.0:
        out.append("agents[0].gains.ko: the leader tracks its reference without a barrier")
    return out


def warnings(doc: dict, cfg: dict) -> list[str]:
    """What a user should hear of a valid config before it runs, each as 'key: why': the keys
    it never reads (:func:`unused`), and a run.duration that is no whole number of steps (the
    run has round(duration / dt) steps, so it ends before or after it)."""
    from swarm.scenario import tick_count

    out = unused(doc, cfg)
    run = cfg["run"]
    end = (tick_count(run["duration"], run["dt"]) - 1) * run["dt"]
    if abs(end - run["duration"]) > 1e-9 * run["duration"]:
        out.append(f"run.duration: {run['duration']:g} s is no whole number of steps of "
                   f"run.dt = {run['dt']:g} s: the run ends at t = {end:g} s")
    return out


def load(path: str | Path, overrides: list[str] | None = None) -> dict:
    """Read, override and validate a config file."""
    return load_document(path, overrides)[0]


def load_document(path: str | Path, overrides: list[str] | None = None) -> tuple[dict, dict]:
    """:func:`load`'s config, and the document it was validated from (the file as read once,
    its overrides applied), for :func:`unused`."""
    doc = read_toml(Path(path))
    overrides = overrides or []
    apply_overrides(doc, overrides)
    try:
        return resolve_files(validate(doc), Path(path).parent), doc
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
    """The effective parameters of a link class for one agent: global values, per-agent
    overrides."""
    merged = dict(cfg["links"][link_class])
    override = cfg["agents"][agent_index].get("links", {}).get(link_class, {})
    merged.update(override)
    return merged
