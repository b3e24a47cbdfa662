"""Property tests of swarm.config: whatever the document or override, the only failure is a
ConfigError whose message starts with a key path; a valid config survives a TOML round trip.

The generators include the inputs that used to crash (see test_config_cli.py and the regression
tests at the end of this file): integers beyond 64 bits and beyond a float, floats whose ratio
control_dt / dt overflows, non-decimal Unicode digits in an index, integers with more digits
than int(str) accepts, and values nested deeper than tomllib's recursion limit.
"""

from __future__ import annotations

import copy
import datetime as dt_mod
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from swarm import config
from swarm.config import ConfigError

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
PAPER_DOC = tomllib.loads(PAPER.read_text(encoding="utf-8"))

FAST = settings(deadline=None, max_examples=150, database=None,
                suppress_health_check=[HealthCheck.too_slow])

SCHEMA_KEYS = sorted({
    "run", "name", "duration", "dt", "control_dt", "seed", "mode", "controller", "nominal",
    "barrier", "r", "eta", "d_floor", "a_max", "leader", "trajectory", "start", "velocity",
    "center", "radius", "omega", "phase", "climb", "formation", "sensing", "position_noise",
    "velocity_noise", "links", "sense", "command", "peer", "latency", "jitter", "jitter_dist",
    "dropout", "burst", "p_good_to_bad", "p_bad_to_good", "loss_good", "loss_bad", "metrics",
    "settle_tol", "transport", "listen", "connect", "agents", "p0", "v0", "parent", "edge",
    "c", "g", "gains", "kp", "kv", "ko",
})

# ---- strategies -------------------------------------------------------------------------------

# TOML integers are 64-bit, but a document may come from elsewhere: integers beyond 64 bits
# and beyond a float (10**400: math.isfinite raises OverflowError) are in.
ints = st.one_of(
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.integers(),
    st.sampled_from([2**63, -(2**63) - 1, 2**64, 10**30, 10**308, 10**309, 10**400, -(10**400)]),
)
# Every float: ratios of two of them overflow (control_dt / dt = inf), nan, inf, subnormals.
floats = st.one_of(
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
    st.floats(),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, float("nan"), float("inf"), float("-inf"),
                     0.001, 0.3, 1.0, 2.0, 1e308, 1.7976931348623157e308]),
)
scalars = st.one_of(
    st.booleans(), ints, floats, st.text(max_size=8), st.sampled_from(SCHEMA_KEYS[:10]),
    st.datetimes(), st.dates(), st.times(),
)
keys = st.one_of(st.sampled_from(SCHEMA_KEYS), st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,6}",
                                                              fullmatch=True))
values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(keys, inner, max_size=4)),
    max_leaves=12,
)
documents = st.dictionaries(keys, values, max_size=8)

PATH_RE = re.compile(r"[A-Za-z0-9_]+(\[\d+\])*(\.[A-Za-z0-9_]+(\[\d+\])*)*")


def _parts(path: str) -> list[str | int]:
    out: list[str | int] = []
    for chunk in path.split("."):
        name, *idx = chunk.replace("]", "").split("[")
        out.append(name)
        out.extend(int(i) for i in idx)
    return out


def check_error(exc: ConfigError, doc: Any) -> None:
    """The message starts with a key path that names a place in the document."""
    message = str(exc)
    assert exc.path, message  # validate() always names a key (file messages come from load)
    assert message.startswith(exc.path + ": "), message
    assert message[len(exc.path) + 2:].strip(), message
    assert PATH_RE.fullmatch(exc.path), exc.path
    # every component but the last exists in the document (the last may be the missing key)
    node = doc
    for part in _parts(exc.path)[:-1]:
        if isinstance(part, int):
            assert isinstance(node, list) and part < len(node), (exc.path, message)
        else:
            assert isinstance(node, dict) and part in node, (exc.path, message)
        node = node[part]


def validate_or_config_error(doc: Any) -> dict | None:
    before = copy.deepcopy(doc)
    try:
        cfg = config.validate(doc)
    except ConfigError as exc:
        check_error(exc, before)
        return None
    return cfg


# ---- random documents -------------------------------------------------------------------------


@pytest.mark.slow
@FAST
@given(documents)
def test_random_documents_only_raise_config_error(doc: dict) -> None:
    validate_or_config_error(doc)


@FAST
@given(st.one_of(values.filter(lambda v: not isinstance(v, dict)), st.none()))
def test_random_non_table_roots_only_raise_config_error(doc: Any) -> None:
    try:
        config.validate(doc)
    except ConfigError as exc:
        assert str(exc).startswith(exc.path + ": ") if exc.path else str(exc)
    else:
        raise AssertionError(f"validated {doc!r}")


def _locations(node: Any, prefix: tuple = ()) -> list[tuple]:
    """Every (path to a container, key or index in it) of a document."""
    out = []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(
        node, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_locations(v, prefix + (k,)))
    return out


def _tables(node: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if isinstance(node, dict) else []
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(
        node, list) else ()
    for k, v in items:
        out.extend(_tables(v, prefix + (k,)))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


@st.composite
def mutated_paper(draw) -> dict:
    doc = copy.deepcopy(PAPER_DOC)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "replace", "add"]))
        if op == "add":
            table = draw(st.sampled_from(_tables(doc)))
            _get(doc, table)[draw(keys)] = draw(values)
            continue
        locations = _locations(doc)
        if not locations:
            break
        where = draw(st.sampled_from(locations))
        parent = _get(doc, where[:-1])
        if op == "delete":
            del parent[where[-1]]
        else:
            parent[where[-1]] = draw(values)
    return doc


@FAST
@given(mutated_paper())
def test_mutated_paper_only_raises_config_error(doc: dict) -> None:
    cfg = validate_or_config_error(doc)
    if cfg is not None:  # a harmless mutation: the result is still a resolved config
        assert len(cfg["agents"]) >= 2 and cfg["run"]["control_dt"] >= cfg["run"]["dt"]


@pytest.mark.slow
def test_mutations_reach_many_distinct_errors() -> None:
    """The mutation strategy is not vacuous: it produces valid configs and many error paths.
    About 3 % of mutations are harmless (seen with hypothesis 6.155 and 6.173, whose draws
    differ): 600 examples make "none valid" a 1-in-1e7 event whatever the version draws."""
    seen: set[str] = set()
    valid = 0

    @settings(deadline=None, max_examples=600, database=None, derandomize=True)
    @given(mutated_paper())
    def collect(doc: dict) -> None:
        nonlocal valid
        try:
            config.validate(doc)
            valid += 1
        except ConfigError as exc:
            seen.add(exc.path)

    collect()
    assert valid > 0
    assert len(seen) >= 15, seen


PAPER_LINES = PAPER.read_text(encoding="utf-8").splitlines()
# values that tomllib refuses with ValueError (int max str digits) or RecursionError
TOML_LIMITS = ["1" * 5000, "-" + "9" * 4301, "[" * 5000, "[" * 5000 + "]" * 5000,
               "{ a = " * 3000 + "1" + " }" * 3000]
ASSIGNMENTS = [k for k, line in enumerate(PAPER_LINES) if re.match(r"\w+ *= ", line)]


def _with_value(k: int, value: str) -> bytes:
    """The paper file with the value of its k-th line replaced."""
    lines = list(PAPER_LINES)
    lines[k] = lines[k].split("=")[0] + "= " + value
    return "\n".join(lines).encode("utf-8")


@FAST
@given(st.one_of(st.binary(max_size=200),
                 st.text(max_size=200).map(lambda t: t.encode("utf-8")),
                 st.sampled_from(PAPER_LINES).flatmap(
                     lambda line: st.just((line + "\n" + line).encode("utf-8"))),
                 st.builds(_with_value, st.sampled_from(ASSIGNMENTS),
                           st.sampled_from(TOML_LIMITS)),
                 st.sampled_from(TOML_LIMITS).map(lambda v: f"v = {v}\n".encode())))
def test_random_files_only_raise_config_error(tmp_path_factory, data: bytes) -> None:
    path = tmp_path_factory.mktemp("file") / "random.toml"
    path.write_bytes(data)
    try:
        config.load(path)
    except ConfigError as exc:
        # a file message names the file; a key message gets the file from the CLI
        assert str(exc).startswith(f"{path}: ") if not exc.path else str(exc).startswith(
            exc.path + ": "), str(exc)
    else:
        raise AssertionError(f"loaded {data!r}")


# ---- overrides --------------------------------------------------------------------------------

# Any text but lone surrogates, non-decimal Unicode digits ('\u00b2', '\u2460') included.
set_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=30)
index = st.one_of(st.integers(0, 6).map(str), st.integers(0, 10**9).map(str),
                  st.sampled_from(["\u00b2", "\u00b9", "\u2460", "\u0663", "1\u00b2", "x", "",
                                   "-1", " 1"]))
dotted = st.lists(
    st.one_of(keys, st.builds(lambda k, i: f"{k}[{i}]", keys, index), set_text),
    min_size=1, max_size=4).map(".".join)
toml_values = st.one_of(
    set_text,
    st.sampled_from(["0.02", "-1", "true", "nan", "inf", "[1, 0, 0]", "[-1.0, 0.2, 0.0]",
                     '"x"', "none", "{ kp = 1.0, kv = 2.0 }", "[", "1979-05-27", "[[1]]", "",
                     "{}", "[]", "1e308", "1" + "0" * 400, "[1" + "0" * 400 + ", 0, 0]",
                     *TOML_LIMITS]),
)
overrides = st.lists(st.one_of(set_text, st.builds(lambda k, v: f"{k}={v}", dotted, toml_values)),
                     max_size=4)


@FAST
@given(overrides)
def test_random_overrides_only_raise_config_error(items: list[str]) -> None:
    doc = copy.deepcopy(PAPER_DOC)
    try:
        config.apply_overrides(doc, items)
    except ConfigError as exc:
        assert exc.path and str(exc).startswith(exc.path + ": "), str(exc)
        return
    try:  # keys came from the override text, so the path is free text: check only the shape
        config.validate(doc)
    except ConfigError as exc:
        assert exc.path and str(exc).startswith(exc.path + ": "), str(exc)


@FAST
@given(overrides)
@example(["agents[0]="])  # an array element that is not a table: blamed on agents[0]
def test_load_blames_the_override_that_wrote_the_bad_key(items: list[str]) -> None:
    """Through load(): a bad item is named "--set <item>: ..."; a validation error on a key an
    item wrote ends with "(from --set <item>)"; any other error is the file's (a key path)."""
    try:
        config.load(PAPER, items)
    except config.OverrideError as exc:
        blamed = [i for i in items if str(exc).endswith(f" (from --set {config.clip(i)})")]
        assert blamed, str(exc)
        key = blamed[0].partition("=")[0].strip()
        assert str(exc).startswith(exc.path + ": ")
        assert (exc.path == key or exc.path.startswith(key + ".")
                or key.startswith(exc.path + ".")), (key, str(exc))
    except ConfigError as exc:
        message = str(exc)
        assert exc.path and message.startswith(exc.path + ": "), message
        if exc.path.startswith("--set"):
            # the item as an error echoes it: cut at config.ECHO_MAX characters
            assert exc.path == "--set" or exc.path[len("--set "):] in map(config.clip, items), \
                message
        else:  # the file's key: not one that an item wrote
            assert "(from --set" not in message, message


@FAST
@given(st.sampled_from(["run.dt", "controller.r", "agents[1].gains.kp", "leader.omega",
                        "links.sense.latency"]),
       st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_numeric_override_is_parsed_as_a_number(key: str, value: float) -> None:
    doc = copy.deepcopy(PAPER_DOC)
    config.apply_overrides(doc, [f"{key} = {value!r}"])
    node: Any = doc
    for part in config.parse_path(key):
        node = node[part]
    assert node == value and isinstance(node, float)


@FAST
@given(st.from_regex(r"[A-Za-z][A-Za-z_]{0,10}", fullmatch=True))
def test_bare_word_override_is_a_string(word: str) -> None:
    assume(word not in {"true", "false", "nan", "inf"})
    doc = copy.deepcopy(PAPER_DOC)
    config.apply_overrides(doc, [f"run.name={word}"])
    assert doc["run"]["name"] == word


# ---- round trip -------------------------------------------------------------------------------

AXES = [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0],
        [0.0, 0.0, -1.0]]
vec = st.lists(st.floats(-10, 10), min_size=3, max_size=3)
pos = st.floats(min_value=1e-3, max_value=1e3)
prob = st.floats(min_value=0.0, max_value=1.0)


@st.composite
def link_table(draw, full: bool) -> dict:
    t: dict[str, Any] = {}
    if full or draw(st.booleans()):
        t["latency"] = draw(st.floats(0, 0.1))
    if full or draw(st.booleans()):
        t["jitter"] = draw(st.floats(0, 0.1))
    if draw(st.booleans()):
        t["jitter_dist"] = draw(st.sampled_from(["uniform", "exponential"]))
    if draw(st.booleans()):
        t["dropout"] = draw(st.floats(0, 0.99))
    if draw(st.booleans()):
        burst = {"p_good_to_bad": draw(prob), "p_bad_to_good": draw(st.floats(0.01, 1.0))}
        if draw(st.booleans()):
            burst["loss_good"] = draw(prob)
        if draw(st.booleans()):
            burst["loss_bad"] = draw(prob)
        t["burst"] = burst
    return t


@st.composite
def valid_configs(draw) -> dict:
    n = draw(st.integers(2, 5))
    r = draw(st.floats(0.01, 1.0))
    dt = draw(st.sampled_from([0.001, 0.002, 0.01, 0.005]))
    run: dict[str, Any] = {"duration": draw(st.floats(0.01, 100.0)), "dt": dt}
    if draw(st.booleans()):  # at least run.dt, at most run.duration
        run["control_dt"] = dt * draw(st.integers(1, max(1, min(10, int(run["duration"] / dt)))))
    if draw(st.booleans()):
        run["name"] = draw(st.from_regex(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,11}", fullmatch=True))
    if draw(st.booleans()):
        run["seed"] = draw(st.integers(0, 2**63 - 1))
    if draw(st.booleans()):
        run["mode"] = draw(st.sampled_from(["lockstep", "realtime"]))
    controller: dict[str, Any] = {"r": r}
    for key, strat in [("nominal", st.sampled_from(["distributed", "communicated"])),
                       ("barrier", st.sampled_from(["divergent_flow", "none"])),
                       ("eta", pos), ("d_floor", pos), ("a_max", pos)]:
        if draw(st.booleans()):
            controller[key] = draw(strat)
    trajectory = draw(st.sampled_from(["static", "line", "circle", "helix"]))
    leader: dict[str, Any] = {"trajectory": trajectory}
    for key in config.LEADER_NEEDS.get(trajectory, ()):
        leader[key] = draw({"velocity": vec, "center": vec, "radius": pos,
                            "omega": st.floats(-5, 5)}[key])
    if draw(st.booleans()):
        leader["phase"] = draw(st.floats(-3, 3))
    agents: list[dict] = [{"p0": [0.0, 0.0, 0.0]}]
    for i in range(2, n + 1):
        parent = draw(st.integers(1, i - 1))
        # far from everyone: distance to any earlier agent >= 5 > r
        agent = {"p0": [-5.0 * (i - 1), draw(st.floats(-1, 1)), draw(st.floats(-1, 1))],
                 "edge": {"c": r + draw(st.floats(0.01, 3.0)), "g": draw(st.sampled_from(AXES))},
                 "gains": {"kp": draw(pos), "kv": draw(pos)}}
        if draw(st.booleans()):
            agent["parent"] = parent
        if draw(st.booleans()):
            agent["edge"]["omega"] = draw(vec)
        if draw(st.booleans()):
            agent["v0"] = draw(vec)
        if draw(st.booleans()):
            agent["links"] = {cls: draw(link_table(False))
                              for cls in draw(st.lists(st.sampled_from(config.LINK_CLASSES),
                                                       unique=True))}
        agents.append(agent)
    doc = {"run": run, "controller": controller, "leader": leader, "agents": agents}
    if draw(st.booleans()):
        doc["links"] = {cls: draw(link_table(True)) for cls in config.LINK_CLASSES}
    if draw(st.booleans()):
        doc["sensing"] = {"position_noise": draw(st.floats(0, 1))}
    if draw(st.booleans()):
        doc["transport"] = {"listen": draw(st.lists(st.sampled_from(
            ["tcp/127.0.0.1:0", "tcp/[::1]:7447", "udp/localhost:9000", "tls/127.0.0.1:7448",
             "unixsock-stream/swarm.sock"]), max_size=2))}
    return doc


@FAST
@given(valid_configs())
def test_valid_config_round_trips(doc: dict) -> None:
    cfg = config.validate(doc)
    text = config.dumps(cfg)
    again = config.validate(tomllib.loads(text))
    assert again == cfg
    assert tomllib.loads(config.dumps(again)) == tomllib.loads(text)
    # the resolved config is complete: every link class has every parameter
    for k in range(len(cfg["agents"])):
        for cls in config.LINK_CLASSES:
            params = config.link_params(cfg, cls, k)
            assert {"latency", "jitter", "jitter_dist", "dropout"} <= set(params)


def test_paper_config_round_trips() -> None:
    cfg = config.load(PAPER)
    assert config.validate(tomllib.loads(config.dumps(cfg))) == cfg


def test_round_trip_with_a_diagonal_direction() -> None:
    # regression: unit_vec3 used to renormalize an already unit g, moving its last bit
    doc = copy.deepcopy(PAPER_DOC)
    doc["agents"][1]["edge"]["g"] = [1.0, 1.0, 0.0]
    cfg = config.validate(doc)
    assert config.validate(tomllib.loads(config.dumps(cfg))) == cfg


# ---- the known crashes, in process ------------------------------------------------------------

# (edit of the paper document, the key path the error must name)
CRASHES = [
    # math.isfinite(10**400) used to raise OverflowError
    pytest.param(lambda d: d["run"].__setitem__("duration", 10**400), "run.duration",
                 id="int-beyond-float"),
    pytest.param(lambda d: d["agents"][1].__setitem__("p0", [10**400, 0, 0]), "agents[1].p0",
                 id="int-in-vec3"),
    pytest.param(lambda d: d["run"].__setitem__("seed", 2**64), "run.seed",
                 id="int-beyond-64-bits"),
    # round(control_dt / dt = inf) used to raise OverflowError
    pytest.param(lambda d: d["run"].__setitem__("control_dt", 1e308), "run.control_dt",
                 id="control-dt-overflow"),
    pytest.param(lambda d: d["run"].__setitem__("dt", 5e-324), "run.dt", id="dt-subnormal"),
    # '\u00b2'.isdigit() is True and int('\u00b2') used to raise ValueError
    pytest.param(lambda d: config.apply_overrides(d, ["agents[\u00b2].p0=1"]),
                 "--set agents[\u00b2].p0=1", id="superscript"),
    # tomllib's RecursionError and ValueError used to escape parse_value: taken as a string now
    pytest.param(lambda d: config.apply_overrides(d, ["run.dt=" + "[" * 5000]), "run.dt",
                 id="nested-set"),
    pytest.param(lambda d: config.apply_overrides(d, ["run.seed=" + "1" * 5000]), "run.seed",
                 id="digits-set"),
]


@pytest.mark.parametrize("edit, path", CRASHES)
def test_known_crashes_raise_config_error(edit, path: str) -> None:
    doc = copy.deepcopy(PAPER_DOC)
    with pytest.raises(ConfigError) as info:
        edit(doc)
        config.validate(doc)
    assert info.value.path == path, str(info.value)
    assert str(info.value).startswith(path + ": ")


@pytest.mark.parametrize("text, name", [("1" * 5000, "ValueError"), ("[" * 5000, "RecursionError")],
                         ids=["digits", "nested"])
def test_toml_limits_in_a_file_raise_config_error(tmp_path, text: str, name: str) -> None:
    path = tmp_path / "limit.toml"
    path.write_text(PAPER.read_text(encoding="utf-8").replace("seed = 1", f"seed = {text}"),
                    encoding="utf-8")
    with pytest.raises(ConfigError, match=f"^{re.escape(str(path))}: not valid TOML: {name}$"):
        config.load(path)


def test_datetime_values_are_rejected_cleanly() -> None:
    doc = copy.deepcopy(PAPER_DOC)
    doc["run"]["dt"] = dt_mod.datetime(1979, 5, 27)
    with pytest.raises(ConfigError, match=r"^run\.dt: expected a number >= 1e-06 and <= 1e\+06, "
                                          r"got 1979-05-27"):
        config.validate(doc)


# ---- every number has a bound ------------------------------------------------------------------


def _leaves(table: config.Table, path: str = "") -> list[tuple[str, Any]]:
    out = []
    for key, (check, _) in table.fields.items():
        sub = f"{path}.{key}" if path else key
        out += _leaves(check, sub) if isinstance(check, config.Table) else [(sub, check)]
    return out


#: Every leaf of the schema, an agent's (its link overrides too) as agents[1]'s.
LEAVES = [(p, c) for p, c in _leaves(config.SCHEMA) if p != "agents"] + \
    [(f"agents[1].{p}", c) for p, c in _leaves(config.AGENT)]


@pytest.mark.parametrize("path, check", LEAVES, ids=[p for p, _ in LEAVES])
def test_no_key_takes_the_largest_floats(path: str, check: Any) -> None:
    """Every number a config takes is bounded (README, Configs), far from where the tick,
    delay and state arithmetic overflows: a latency of 1e308 s was an OverflowError in
    swarm.wire.protocol.horizon. Only a direction (edge.g, normalized) is scale-free."""
    values: list[Any] = [1e308, -1e308, [1e308, 1e308, 1e308], [-1e308, 0.0, 0.0]]
    if path == "agents[1].edge.g":
        assert check(path, values[2]) == pytest.approx([3 ** -0.5] * 3)
        return
    for value in values:
        with pytest.raises(ConfigError) as info:
            check(path, value)
        assert str(info.value).startswith(path), str(info.value)  # (lists: path[k])


def test_a_direction_of_huge_components_is_normalized() -> None:
    """Its squares overflowed to inf and g came out (0, 0, 0): accepted, as no direction."""
    doc = copy.deepcopy(PAPER_DOC)
    doc["agents"][1]["edge"]["g"] = [1e300, -1e300, 0.0]
    g = config.validate(doc)["agents"][1]["edge"]["g"]
    assert g == pytest.approx([2 ** -0.5, -(2 ** -0.5), 0.0])


BOUNDS = [  # (dotted key, the largest value taken, the bound the message names)
    ("links.sense.latency", 3600.0, ">= 0 and <= 3600"),
    ("links.peer.jitter", 3600.0, ">= 0 and <= 3600"),
    ("agents[2].links.command.latency", 3600.0, ">= 0 and <= 3600"),
    ("run.end_timeout", 3600.0, "> 0 and <= 3600"),
    ("controller.eta", 1e6, "> 0 and <= 1e+06"),
    ("controller.a_max", 1e12, "> 0 and <= 1e+12"),
    ("controller.gamma", 1e6, "> 0 and <= 1e+06"),
    ("controller.d_floor", 1e6, ">= 1e-12 and <= 1e+06"),
    ("controller.flow_filter_tau", 1e6, ">= 0 and <= 1e+06"),
    ("leader.phase", 1e6, ">= -1e+06 and <= 1e+06"),
    ("leader.climb", 1e4, ">= -10000 and <= 10000"),
    ("sensing.position_noise", 1e6, ">= 0 and <= 1e+06"),
    ("sensing.velocity_noise", 1e4, ">= 0 and <= 10000"),
    ("metrics.settle_tol", 1e6, "> 0 and <= 1e+06"),
    ("agents[1].gains.kp", 1e6, "> 0 and <= 1e+06"),
    ("agents[3].gains.ko", 1e6, ">= 0 and <= 1e+06"),
    ("run.seed", 2**63 - 1, ">= 0 and <= 9223372036854775807"),
]


@pytest.mark.parametrize("key, largest, bound", BOUNDS, ids=[k for k, _, _ in BOUNDS])
def test_a_bound_is_taken_and_what_is_past_it_named(key: str, largest: float, bound: str) -> None:
    assert config.load(PAPER, [f"{key}={largest!r}"]) is not None
    past = largest + 1 if isinstance(largest, int) else largest * 1.5
    with pytest.raises(config.OverrideError) as info:
        config.load(PAPER, [f"{key}={past!r}"])
    what = "an integer" if isinstance(largest, int) else "a number"
    assert str(info.value).startswith(f"{key}: expected {what} {bound}, got "), str(info.value)


#: Configs at the bounds, together (README, Configs): each validates, and runs to its end in
#: every engine (tests/e2e/test_extreme_links.py).
EXTREMES = {
    "hour-long-delays-at-the-smallest-step": [
        "run.duration=0.005", "run.dt=1e-6", "controller.nominal=communicated",
        "controller.predict=model",
        *[f"links.{c}.{k}=3600.0" for c in config.LINK_CLASSES for k in ("latency", "jitter")],
        "links.sense.jitter_dist=exponential", "links.command.jitter_dist=exponential"],
    "the-longest-run": ["run.duration=1e6", "run.dt=1e4", "run.end_timeout=3600",
                        "links.sense.latency=3600", "controller.predict=model"],
    "reliable-links-at-their-bounds": [
        "run.duration=0.5", "controller.nominal=communicated",
        *[f"links.{c}.{k}" for c in config.LINK_CLASSES for k in (
            "model=reliable", "dropout=0.99", "rto=3600.0", "fast_retransmit=3600.0")],
        "links.sense.fast_share=1.0", "links.command.fast_share=0.5"],
    "the-largest-states-and-gains": [
        "run.duration=0.5", "controller.r=1.0", "controller.eta=1e6", "controller.d_floor=1e-12",
        "agents[0].p0=[1e6, 1e6, 1e6]", "agents[1].p0=[-1e6, 1e6, -1e6]",
        "agents[2].p0=[1e6, -1e6, 1e6]", "agents[3].p0=[-1e6, -1e6, -1e6]",
        "agents[1].v0=[1e4, -1e4, 1e4]", "agents[2].v0=[-1e4, 1e4, -1e4]",
        "agents[3].v0=[1e4, 1e4, 1e4]",
        *[f"agents[{i}].gains={{kp = 1e6, kv = 1e6, ko = 1e6}}" for i in (1, 2, 3)],
        *[f"agents[{i}].edge.c=1e6" for i in (1, 2, 3)]],
}


@pytest.mark.parametrize("sets", EXTREMES.values(), ids=EXTREMES)
def test_the_extremes_validate(sets: list[str]) -> None:
    assert config.load(PAPER, sets)["agents"]


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("sets", EXTREMES.values(), ids=EXTREMES)
def test_the_extremes_run_to_the_end_in_every_engine(tmp_path, sets: list[str]) -> None:
    """In process, as processes and in the batch engine (a sweep): every tick recorded and
    checked, the same trajectory. An hour of latency at a 1 us step was a ring buffer (batch)
    and a command history (model prediction) of billions of entries: MemoryError."""
    from cli_checks import swarm

    setargs = [a for item in sets for a in ("--set", item)]
    runs = {}
    for engine in ("inprocess", "processes"):
        proc = swarm("up", PAPER, "--engine", engine, "--out", tmp_path / engine, "--no-plots",
                     "--no-live", *setargs)
        assert proc.returncode == 0, proc.stderr
        runs[engine] = tmp_path / engine
    fixed = dict(item.split("=", 1) for item in sets)
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(tomli_w.dumps({"base": str(PAPER), "grid": {"run.seed": [1]},
                                    "set": {k: config.parse_value(v) for k, v in fixed.items()}}))
    proc = swarm("sweep", sweep, "--out", tmp_path / "batch", "--engine", "batch", "--jobs", "1",
                 "--no-report")
    assert proc.returncode == 0, proc.stderr
    [runs["batch"]] = (tmp_path / "batch" / "runs").iterdir()
    with np.load(runs["inprocess"] / "trajectory.npz") as z:
        ref = {k: z[k] for k in ("t", "p", "v", "u")}
    for engine, out in runs.items():
        s = json.loads((out / "summary.json").read_text())
        assert s["ticks"] == s["ticks_expected"] == s["monitor"]["ticks_checked"], engine
        with np.load(out / "trajectory.npz") as z:
            for k, want in ref.items():
                assert np.array_equal(z[k], want, equal_nan=True), (engine, k)


# ---- overrides and files --------------------------------------------------------------------------


def test_of_two_overrides_of_a_key_the_later_wins_and_takes_the_blame() -> None:
    assert config.load(PAPER, ["run.dt=-1", "run.dt=0.002"])["run"]["dt"] == 0.002
    with pytest.raises(config.OverrideError) as info:
        config.load(PAPER, ["run.dt=0.002", "run.dt=-1"])
    assert str(info.value).endswith("got -1 (from --set run.dt=-1)"), str(info.value)
    with pytest.raises(config.OverrideError) as info:  # a table, then a key of it
        config.load(PAPER, ["agents[1].gains={kp = 1.0, kv = 1.0}", "agents[1].gains.kp=-2"])
    assert str(info.value).endswith("(from --set agents[1].gains.kp=-2)"), str(info.value)


def test_a_utf8_file_with_a_byte_order_mark_reads_as_without(tmp_path) -> None:
    """Windows editors write one: it was "Invalid statement (line 1, column 1)"."""
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + PAPER.read_bytes())
    assert config.load(path) == config.load(PAPER)


def test_a_users_file_with_a_byte_order_mark_is_named(tmp_path) -> None:
    """Zenoh reads the users file itself: a mark would be part of the first user's name (it
    said only "has no line for supervisor"), and of a PEM file's BEGIN line."""
    from swarm.bus.security import make_users

    (tmp_path / "users.txt").write_bytes(b"\xef\xbb\xbf" + make_users(4).encode())
    path = tmp_path / "secured.toml"
    path.write_text(PAPER.read_text(encoding="utf-8") + '\n[transport.auth]\nusers = '
                    '"users.txt"\n', encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^transport\.auth\.users: '.*users\.txt' starts "
                                          r"with a byte-order mark, which Zenoh reads as part "
                                          r"of its first line: expected it saved without one$"):
        config.load(path)


# ---- a handful through the CLI ----------------------------------------------------------------


@settings(deadline=None, max_examples=5, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@pytest.mark.slow
@given(mutated_paper())
def test_cli_reports_the_same_message_as_validate(tmp_path_factory, doc: dict) -> None:
    tmp = tmp_path_factory.mktemp("cli")
    path = tmp / "mutated.toml"
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    try:
        config.validate(tomllib.loads(path.read_text(encoding="utf-8")))
    except ConfigError as exc:
        expected = f"error: {path}: {exc}\n"
    else:
        assume(False)  # only mistakes here: a valid mutation would start a 20 s run
    proc = subprocess.run([sys.executable, "-m", "swarm", "up", str(path), "--engine",
                           "inprocess", "--out", str(tmp / "out"), "--no-plots"],
                          capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == expected
    assert not (tmp / "out").exists()
