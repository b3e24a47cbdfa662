"""Every config mistake through the CLI's console entry (``swarm.apps.cli.main``, the function
the ``swarm`` command runs), each case in this process, and the accepted runs and a few mistakes
as `python -m swarm up ...` subprocesses, the whole way a user's shell goes.

A mistake must exit 2 with exactly one line on stderr, starting with "error:", naming the key
path and what was expected, with no traceback, and before anything is started or written.
A mistake in the file is prefixed with the file's path; a mistake in a --set override is not:
a bad --set reads "error: --set <item>: ...", and a validation error on a key that --set wrote
reads "error: <key>: ... (from --set <item>)".
"""

from __future__ import annotations

import os
import subprocess
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pytest
import tomli_w

from cli_checks import run_main, swarm
from swarm.config import ECHO_MAX, clip

pytestmark = pytest.mark.slow  # the module's fixture runs every case: not the fast tier

#: The mistakes that also go through a subprocess (a file's, an override's, the file system's).
BY_SUBPROCESS = ("file-unknown-top-level-key", "set-unknown-top-level-key", "missing-file",
                 "deeply-nested-value-in-file", "set-deeply-nested-value")

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
PAPER_TEXT = PAPER.read_text(encoding="utf-8")


def paper() -> dict:
    return tomllib.loads(PAPER_TEXT)


def up_args(config: Path, out: Path, *extra: str) -> list[str]:
    return ["up", str(config), "--engine", "inprocess", "--out", str(out), "--no-plots", *extra]


def run_up(config: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return swarm(*up_args(config, out, *extra))


def write_doc(tmp_path: Path, doc: dict, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path


def assert_config_error(proc: subprocess.CompletedProcess, out: Path, *fragments: str,
                        start: str = "error:", end: str = "") -> str:
    """The contract for a config mistake; returns the single error line."""
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert line.startswith("error:"), line
    assert line.startswith(start), (start, line)
    assert line.endswith(end), (end, line)
    for fragment in fragments:
        assert fragment in line, (fragment, line)
    # Nothing was started or written.
    assert not (out / "trajectory.npz").exists()
    assert not (out / "config.toml").exists()
    assert not (out / "summary.json").exists()
    return line


@dataclass
class Want:
    """What a config mistake's error line must be: its beginning, its end, and fragments."""

    fragments: list[str]
    start: str = "error:"
    end: str = ""


# ---- mistakes in the file ---------------------------------------------------------------------


def _set(path: list[Any], value: Any) -> Callable[[dict], None]:
    def edit(doc: dict) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return edit


def _delete(path: list[Any]) -> Callable[[dict], None]:
    def edit(doc: dict) -> None:
        node = doc
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return edit


def _circle_without_radius(doc: dict) -> None:
    doc["leader"] = {"trajectory": "circle", "center": [0.0, 0.0, 0.0], "omega": 0.5}


def _start_on_parent(doc: dict) -> None:
    # agent 3 starts where agent 2 is: d_3(0) = 0 - r < 0
    doc["agents"][2]["p0"] = list(doc["agents"][1]["p0"])


def _start_just_inside(doc: dict) -> None:
    # agent 2 starts 0.2 m from the leader with r = 0.3: d_2(0) = -0.1
    doc["agents"][1]["p0"] = [-0.2, 0.0, 0.0]


NAME_RULE = ("expected a name of letters, digits, '.', '_' or '-', not starting with '.', at "
             "most 64 characters")
CONTROL_DT = ("expected a whole multiple of run.dt = 0.001 (at least run.dt, at most "
              "run.duration)")

# (id, edit, fragments the error line must contain: the key path and what was expected)
FILE_CASES = [
    ("unknown-top-level-key", _set(["colour"], "red"), ["colour", "unknown key", "known keys"]),
    ("unknown-nested-key", _set(["controller", "barier"], "none"),
     ["controller.barier", "unknown key", "barrier"]),
    ("unknown-agent-key", _set(["agents", 1, "gainz"], {"kp": 1.0}),
     ["agents[1].gainz", "unknown key"]),
    ("wrong-type-dt", _set(["run", "dt"], "fast"), ["run.dt", "expected a number >= 1e-06 and <= 1e+06", "'fast'"]),
    ("wrong-type-vector", _set(["agents", 1, "p0"], [1.0, 2.0]),
     ["agents[1].p0", "expected a list of 3 finite numbers"]),
    ("missing-gains", _delete(["agents", 1, "gains"]), ["agents[1].gains", "missing"]),
    ("missing-kp", _delete(["agents", 2, "gains", "kp"]), ["agents[2].gains.kp", "missing"]),
    ("missing-run-dt", _delete(["run", "dt"]), ["run.dt", "missing"]),
    ("missing-controller", _delete(["controller"]), ["controller", "missing"]),
    ("r-zero", _set(["controller", "r"], 0.0), ["controller.r", "expected a number > 0"]),
    ("r-negative", _set(["controller", "r"], -0.3), ["controller.r", "expected a number > 0",
                                                      "-0.3"]),
    ("dt-zero", _set(["run", "dt"], 0.0), ["run.dt", "expected a number >= 1e-06 and <= 1e+06, got 0"]),
    ("dt-negative", _set(["run", "dt"], -0.001), ["run.dt", "expected a number >= 1e-06 and <= 1e+06, got -0.001"]),
    ("c-equal-r", _set(["agents", 1, "edge", "c"], 0.3),
     ["agents[1].edge.c", "expected a desired distance c > r"]),
    ("c-below-r", _set(["agents", 3, "edge", "c"], 0.1),
     ["agents[3].edge.c", "expected a desired distance c > r", "0.1"]),
    ("start-on-parent", _start_on_parent,
     ["agents[2].p0: agent 3 starts 0 m from its neighbour, agent 2: expected more than "
      "r = 0.3 m (d_3(0) > 0)"]),
    ("start-inside-r", _start_just_inside,
     ["agents[1].p0: agent 2 starts 0.2 m from its neighbour, agent 1: expected more than "
      "r = 0.3 m (d_2(0) > 0)"]),
    ("parent-own-id", _set(["agents", 2, "parent"], 3),
     ["agents[2].parent", "expected the id of an agent before this one", "got 3"]),
    ("parent-later-id", _set(["agents", 1, "parent"], 4), ["agents[1].parent", "expected", "4"]),
    ("parent-zero", _set(["agents", 1, "parent"], 0),
     ["agents[1].parent", "expected the id of an agent before this one (1..1)", "got 0"]),
    ("parent-negative", _set(["agents", 2, "parent"], -1),
     ["agents[2].parent", "expected the id of an agent before this one (1..2)", "got -1"]),
    ("leader-with-parent", _set(["agents", 0, "parent"], 1), ["agents[0].parent", "leader"]),
    ("control-dt-not-multiple", _set(["run", "control_dt"], 0.0015),
     ["run.control_dt", CONTROL_DT, "got 0.0015"]),
    ("control-dt-below-dt", _set(["run", "control_dt"], 0.0005),
     ["run.control_dt", CONTROL_DT, "got 0.0005"]),
    ("control-dt-above-duration", _set(["run", "control_dt"], 100.0),
     ["run.control_dt", CONTROL_DT, "got 100"]),
    ("control-dt-a-step-above-duration", _set(["run", "control_dt"], 20.001),  # was let by
     ["run.control_dt", CONTROL_DT, "got 20.001"]),
    ("control-dt-huge", _set(["run", "control_dt"], 1e308),  # control_dt / dt was inf
     ["run.control_dt: expected a number >= 1e-06 and <= 1e+06, got 1e+308"]),
    ("dt-below-the-least", _set(["run", "dt"], 1e-12), ["run.dt: expected a number >= 1e-06 and <= 1e+06, got 1e-12"]),
    ("dt-tiny", lambda doc: doc["run"].update(duration=1000.0, dt=1e-6),
     ["run.dt: expected a step giving at most 1e+08 steps over run.duration = 1000 s, "
      "got 1e-06"]),
    ("huge-integer", _set(["run", "duration"], 10**400),  # too large for a float
     ["run.duration: expected a number > 0 and <= 1e+06, got a huge integer"]),
    ("huge-integer-in-vector", _set(["agents", 1, "p0"], [10**400, 0, 0]),
     ["agents[1].p0: expected a list of 3 finite numbers"]),
    ("circle-without-radius", _circle_without_radius, ["leader.radius", "missing", "'circle'"]),
    ("unknown-enum", _set(["controller", "barrier"], "magic"),
     ["controller.barrier", "expected one of", "'divergent_flow'", "'none'", "'magic'"]),
    ("unknown-enum-jitter", _set(["links", "sense", "jitter_dist"], "gauss"),
     ["links.sense.jitter_dist", "expected one of"]),
    ("unknown-topology", lambda doc: doc.__setitem__("transport", {"topology": "star"}),
     ["transport.topology", "expected one of", "'mesh'", "'sparse'", "'star'"]),
    ("dropout-one", _set(["links", "peer", "dropout"], 1.0),
     ["links.peer.dropout", "expected a number >= 0 and < 1"]),
    ("one-agent", lambda doc: doc.__setitem__("agents", doc["agents"][:1]),
     ["agents", "expected at least 2 agents"]),
    # run.name becomes part of Zenoh keys and of the default folder's name
    ("name-wildcard", _set(["run", "name"], "a*b"), ["run.name: " + NAME_RULE + ", got 'a*b'"]),
    ("name-escapes-runs", _set(["run", "name"], "../../escaped"),
     ["run.name: " + NAME_RULE + ", got '../../escaped'"]),
    ("name-absolute", _set(["run", "name"], "/tmp/abs"), ["run.name", "got '/tmp/abs'"]),
    ("name-dot", _set(["run", "name"], ".."), ["run.name", "not starting with '.'", "got '..'"]),
    ("name-hidden", _set(["run", "name"], ".paper"), ["run.name", "got '.paper'"]),
    ("name-space", _set(["run", "name"], "my run"), ["run.name", "got 'my run'"]),
    ("name-key-chars", _set(["run", "name"], "a$b?c#d"), ["run.name", "got 'a$b?c#d'"]),
    ("name-non-ascii", _set(["run", "name"], "caf\u00e9"), ["run.name", "got 'caf\u00e9'"]),
    ("name-too-long", _set(["run", "name"], "x" * 65), ["run.name", "at most 64 characters"]),
    ("name-empty", _set(["run", "name"], ""), ["run.name", "got ''"]),
    ("name-not-text", _set(["run", "name"], 7), ["run.name", "got 7"]),
    # one step longer than the run would run past its end
    ("dt-above-duration", _set(["run", "dt"], 30.0),
     ["run.dt: expected a step of at most run.duration = 20 s, got 30"]),
    ("listen-not-an-endpoint", lambda doc: doc.__setitem__("transport", {"listen": ["foo"]}),
     ["transport.listen[0]: expected an endpoint <protocol>/<host>:<port>", "got 'foo'"]),
    ("connect-bad-ip", lambda doc: doc.__setitem__("transport",
                                                   {"connect": ["tcp/999.1.1.1:1"]}),
     ["transport.connect[0]: expected a host that is an IP address", "got 'tcp/999.1.1.1:1'"]),
    ("connect-port-zero", lambda doc: doc.__setitem__("transport",
                                                      {"connect": ["tcp/127.0.0.1:0"]}),
     ["transport.connect[0]: expected a port 1-65535"]),
    ("listen-not-a-list", lambda doc: doc.__setitem__("transport", {"listen": "tcp/a:1"}),
     ["transport.listen: expected a list of endpoint strings"]),
]


def syntax(item: str, *fragments: str) -> Want:
    """A --set item that cannot be applied: named with --set, not with the file (an item
    longer than ECHO_MAX is echoed cut, with '...')."""
    return Want([*fragments], start=f"error: --set {clip(item)}: ")


def blamed(item: str, path: str, *fragments: str) -> Want:
    """A validation error on a key that --set wrote: the key, then the item; no file."""
    return Want([*fragments], start=f"error: {path}: ", end=f" (from --set {clip(item)})")


HUGE = "1" + "0" * 400
DIGITS = "1" * 5000  # beyond Python's 4300-digit limit of int(str)
NESTED = "[" * 5000  # beyond the recursion limit of tomllib
LONG = "x" * 100_000  # a 100 KB value

# (id, --set items, what the error line must be)
SET_CASES = [
    ("no-equals", ["run.dt"],
     Want(["expected dotted.key=value"], start="error: --set run.dt: ")),
    ("empty-key", ["=0.1"], Want(["expected dotted.key=value"], start="error: --set =0.1: ")),
    ("agent-index-out-of-range", ["agents[9].gains.kp=1.0"],
     syntax("agents[9].gains.kp=1.0", "agents[9]: no such entry", "there are 4")),
    ("bad-index", ["agents[x].gains.kp=1.0"],
     syntax("agents[x].gains.kp=1.0", "agents[x].gains.kp: expected an index")),
    ("superscript-index", ["agents[\u00b2].gains.kp=1.0"],  # '\u00b2'.isdigit() is True
     syntax("agents[\u00b2].gains.kp=1.0", "expected an index like agents[1]")),
    ("long-index", ["agents[1234567].p0=1"],
     syntax("agents[1234567].p0=1", "expected an index like agents[1]")),
    ("name-after-index", ["agents[1]gains.kp=1"],
     syntax("agents[1]gains.kp=1", "expected a '.' or '[' after an index")),
    ("empty-part", ["run..dt=0.002"], syntax("run..dt=0.002", "run..dt: expected a dotted key")),
    ("trailing-dot", ["run.=1"], syntax("run.=1", "expected a dotted key")),
    ("into-scalar", ["run.dt.x=1"], syntax("run.dt.x=1", "run.dt: expected a table")),
    ("unknown-key", ["controller.barier=none"],
     blamed("controller.barier=none", "controller.barier", "unknown key")),
    ("unknown-top-level-key", ["colour=1"], blamed("colour=1", "colour", "unknown key")),
    ("wrong-type", ["run.dt=fast"],
     blamed("run.dt=fast", "run.dt", "expected a number >= 1e-06 and <= 1e+06", "'fast'")),
    ("bad-enum", ["controller.barrier=magic"],
     blamed("controller.barrier=magic", "controller.barrier", "expected one of")),
    ("control-dt", ["run.control_dt=0.0015"],
     blamed("run.control_dt=0.0015", "run.control_dt", CONTROL_DT, "got 0.0015")),
    ("control-dt-huge", ["run.control_dt=1e308"],
     blamed("run.control_dt=1e308", "run.control_dt", "expected a number >= 1e-06 and <= 1e+06, got 1e+308")),
    ("dt-tiny", ["run.duration=1000", "run.dt=1e-6"],
     blamed("run.dt=1e-6", "run.dt", "expected a step giving at most 1e+08 steps", "got 1e-06")),
    ("parent-zero", ["agents[1].parent=0"],
     blamed("agents[1].parent=0", "agents[1].parent",
            "expected the id of an agent before this one", "got 0")),
    ("table-missing-key", ["agents[1].gains={ kp = 1.0 }"],
     blamed("agents[1].gains={ kp = 1.0 }", "agents[1].gains.kv", "missing")),
    ("huge-integer", [f"run.duration={HUGE}"],
     blamed(f"run.duration={HUGE}", "run.duration", "expected a number > 0 and <= 1e+06, got a huge integer")),
    # tomllib refuses the digits (ValueError): the value is then taken as a string
    ("integer-over-4300-digits", [f"run.seed={DIGITS}"],
     blamed(f"run.seed={DIGITS}", "run.seed", "expected an integer >= 0")),
    # tomllib hits its recursion limit: the value is then taken as a string
    ("deeply-nested-value", [f"agents[1].p0={NESTED}"],
     blamed(f"agents[1].p0={NESTED}", "agents[1].p0", "expected a list of 3 finite numbers")),
    # of several items, the one that wrote the bad key is named
    ("second-item", ["run.duration=0.05", "run.dt=-1"],
     blamed("run.dt=-1", "run.dt", "expected a number >= 1e-06 and <= 1e+06, got -1")),
    # of two items of one key the later wins: it is the one named (the first was)
    ("one-key-twice", ["run.dt=0.002", "run.dt=-1"],
     blamed("run.dt=-1", "run.dt", "expected a number >= 1e-06 and <= 1e+06, got -1")),
    # an overflow in the receive window's arithmetic (swarm.wire.protocol.horizon) once
    ("latency-past-its-bound", ["links.sense.latency=1e308"],
     blamed("links.sense.latency=1e308", "links.sense.latency",
            "expected a number >= 0 and <= 3600, got 1e+308")),
    ("agent-latency-past-its-bound", ["agents[2].links.command.jitter=3601"],
     blamed("agents[2].links.command.jitter=3601", "agents[2].links.command.jitter",
            "expected a number >= 0 and <= 3600, got 3601")),
    ("name-wildcard", ["run.name=a*b"], blamed("run.name=a*b", "run.name", NAME_RULE)),
    ("name-escapes-runs", ["run.name=../../escaped"],
     blamed("run.name=../../escaped", "run.name", "got '../../escaped'")),
    ("dt-above-duration", ["run.dt=30"],
     blamed("run.dt=30", "run.dt", "expected a step of at most run.duration = 20 s, got 30")),
    # an error inside a list that --set wrote is the item's, not the file's
    ("listen-item", ['transport.listen=["tcp/999.1.1.1:1"]'],
     blamed('transport.listen=["tcp/999.1.1.1:1"]', "transport.listen[0]",
            "expected a host that is an IP address")),
    ("agents-item", ["agents=[{p0 = [0, 0, 0]}, {p0 = [1, 0, 0]}]"],
     blamed("agents=[{p0 = [0, 0, 0]}, {p0 = [1, 0, 0]}]", "agents[1].edge", "missing")),
    # a 100 KB value is echoed once and cut, in the value and in the item
    ("huge-string", [f"run.name={LONG}"], blamed(f"run.name={LONG}", "run.name", NAME_RULE)),
    ("huge-key", [f"{LONG}=1"], blamed(f"{LONG}=1", clip(LONG), "unknown key")),
    ("huge-index-key", [f"agents[1].{LONG}.kp=1"],
     blamed(f"agents[1].{LONG}.kp=1", "agents[1]." + clip(LONG), "unknown key")),
]


def _file_case(edit: Callable[[dict], None]) -> Callable[[Path], tuple[Path, list[str]]]:
    def prepare(tmp: Path) -> tuple[Path, list[str]]:
        doc = paper()
        edit(doc)
        return write_doc(tmp, doc), []

    return prepare


def _text_case(name: str, data: bytes) -> Callable[[Path], tuple[Path, list[str]]]:
    def prepare(tmp: Path) -> tuple[Path, list[str]]:
        path = tmp / name
        path.write_bytes(data)
        return path, []

    return prepare


def _set_case(*sets: str) -> Callable[[Path], tuple[Path, list[str]]]:
    return lambda tmp: (PAPER, [a for s in sets for a in ("--set", s)])


def _file_and_set_case(edit: Callable[[dict], None], *sets: str
                       ) -> Callable[[Path], tuple[Path, list[str]]]:
    def prepare(tmp: Path) -> tuple[Path, list[str]]:
        path, _ = _file_case(edit)(tmp)
        return path, [a for s in sets for a in ("--set", s)]

    return prepare


BROKEN_SYNTAX = PAPER_TEXT.replace("dt = 0.001", "dt = = 0.001").encode()
BOM = b"\xef\xbb\xbf"  # UTF-8's byte-order mark: read as if it were not there
LATIN1 = PAPER_TEXT.replace('name = "paper"', 'name = "caf\u00e9"').encode("latin-1")
HUGE_INT_FILE = PAPER_TEXT.replace("seed = 1", "seed = " + DIGITS).encode()
NESTED_FILE = PAPER_TEXT.replace("seed = 1", "seed = " + NESTED).encode()
FILE_START = "error: {config}: "

# id -> (prepare(tmp) -> (config path, extra args), what the error line must be;
#        "{config}" stands for the config's path)
CASES: dict[str, tuple[Callable[[Path], tuple[Path, list[str]]], Want]] = {
    **{f"file-{name}": (_file_case(edit), Want(fragments, start=FILE_START))
       for name, edit, fragments in FILE_CASES},
    "toml-syntax-error": (_text_case("broken.toml", BROKEN_SYNTAX),
                          Want(["not valid TOML", "line"], start=FILE_START)),
    "missing-file": (lambda tmp: (tmp / "nope.toml", []), Want(["no such file"], FILE_START)),
    "bom-file-with-a-mistake": (_text_case("bom.toml", BOM + PAPER_TEXT.replace(
        "r = 0.3", "r = -0.3").encode()), Want(["controller.r: expected a number > 0 and <= "
                                                  "1e+06, got -0.3"], start=FILE_START)),
    "non-utf8-file": (_text_case("latin1.toml", LATIN1),
                      Want(["expected a UTF-8 TOML file"], start=FILE_START)),
    "directory-as-config": (lambda tmp: (tmp, []), Want(["cannot read"], start=FILE_START)),
    # tomllib raises ValueError (int max str digits) and RecursionError on these
    "integer-over-4300-digits-in-file": (_text_case("huge.toml", HUGE_INT_FILE),
                                         Want(["not valid TOML"], start=FILE_START)),
    "deeply-nested-value-in-file": (_text_case("nested.toml", NESTED_FILE),
                                    Want(["not valid TOML"], start=FILE_START)),
    # a mistake in the file is still the file's when --set wrote other keys
    "file-mistake-with-unrelated-set": (
        _file_and_set_case(_set(["controller", "r"], -0.3), "run.duration=0.05",
                           "agents[1].gains.kp=3"),
        Want(["controller.r: expected a number > 0 and <= 1e+06, got -0.3"], start=FILE_START)),
    # ... and a --set that writes the bad key takes the blame from the file
    "set-over-file-mistake": (
        _file_and_set_case(_set(["controller", "r"], -0.3), "controller.r=-0.5"),
        blamed("controller.r=-0.5", "controller.r", "expected a number > 0 and <= 1e+06, got -0.5")),
    **{f"set-{name}": (_set_case(*sets), want) for name, sets, want in SET_CASES},
}

OK_RUNS = {
    "ok-name": ["--set", "run.duration=0.05", "--set", "run.name=Paper_2.v-1"],
    "ok-overrides": ["--set", "run.duration=0.05", "--set", "controller.barrier=none",
                     "--set", "agents[1].p0=[-1.0, 0.2, 0.0]", "--set", "agents[3].gains.kp=20"],
    "ok-plain": ["--set", "run.duration=0.05"],
}
#: Accepted runs of a config file other than the paper's: (name, its bytes, extra args).
OK_FILES = {"ok-bom": (BOM + PAPER_TEXT.encode(), ["--set", "run.duration=0.05"])}


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path, Path]]:
    """Every case run once: the mistakes through main() in this process, the accepted runs and
    BY_SUBPROCESS as subprocesses, concurrently (each in its own dir); a mistake run both ways
    must give the same exit code and output both ways."""
    results = {}
    jobs = []
    for name, (prepare, _) in CASES.items():
        tmp = tmp_path_factory.mktemp(name)
        config, extra = prepare(tmp)
        results[name] = (run_main(up_args(config, tmp / "out", *extra)), config, tmp / "out")
        if name in BY_SUBPROCESS:
            jobs.append((f"{name}/subprocess", config, tmp / "out", extra))
    for name, extra in OK_RUNS.items():
        tmp = tmp_path_factory.mktemp(name)
        jobs.append((name, PAPER, tmp / "out", extra))
    for name, (data, extra) in OK_FILES.items():
        tmp = tmp_path_factory.mktemp(name)
        (tmp / "config.toml").write_bytes(data)
        jobs.append((name, tmp / "config.toml", tmp / "out", extra))
    with ThreadPoolExecutor(max_workers=max(2, 2 * (os.cpu_count() or 1))) as pool:
        procs = list(pool.map(lambda job: run_up(job[1], job[2], *job[3]), jobs))
    results.update({name: (proc, config, out)
                    for (name, config, out, _), proc in zip(jobs, procs)})
    return results


@pytest.mark.parametrize("name", BY_SUBPROCESS)
def test_a_subprocess_says_what_the_entry_says(outcomes, name: str) -> None:
    inside, outside = outcomes[name][0], outcomes[f"{name}/subprocess"][0]
    assert (outside.returncode, outside.stdout, outside.stderr) == \
        (inside.returncode, inside.stdout, inside.stderr)


def _check(outcomes, name: str, want: Want) -> None:
    proc, config, out = outcomes[name]
    fill = lambda text: text.replace("{config}", str(config))  # noqa: E731
    line = assert_config_error(proc, out, *map(fill, want.fragments), start=fill(want.start),
                               end=fill(want.end))
    assert not out.exists()  # nothing started: not even the run directory was created
    if not want.start.startswith(FILE_START):  # a --set mistake does not name the file
        assert str(config) not in line and config.name not in line, line
    if not want.end:  # only a key that --set wrote is blamed on --set
        assert "(from --set" not in line, line


@pytest.mark.parametrize("name", list(CASES))
def test_config_mistake(outcomes, name: str) -> None:
    _check(outcomes, name, CASES[name][1])


def test_long_values_are_echoed_once_and_cut(outcomes) -> None:
    """A 100 KB value or key: one short line, the value cut at ECHO_MAX with '...'."""
    for name in ("set-huge-string", "set-huge-key", "set-huge-index-key", "set-huge-integer",
                 "set-integer-over-4300-digits", "set-deeply-nested-value"):
        proc, _, _ = outcomes[name]
        line = proc.stderr.strip()
        assert len(line) < 6 * ECHO_MAX, (name, len(line))
        assert "x" * ECHO_MAX not in line and "1" * ECHO_MAX not in line, name
        assert "..." in line, (name, line)


def test_a_config_with_a_byte_order_mark_runs(outcomes) -> None:
    """It was "not valid TOML: Invalid statement (at line 1, column 1)"."""
    proc, _, out = outcomes["ok-bom"]
    assert proc.returncode == 0, proc.stderr
    assert (out / "trajectory.npz").is_file()


def test_a_good_name_names_the_run(outcomes) -> None:
    proc, _, out = outcomes["ok-name"]
    assert proc.returncode == 0, proc.stderr
    assert tomllib.loads((out / "config.toml").read_text())["run"]["name"] == "Paper_2.v-1"


# ---- accepted overrides -----------------------------------------------------------------------


def test_set_overrides_are_applied(outcomes) -> None:
    proc, _, out = outcomes["ok-overrides"]
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert (out / "trajectory.npz").is_file()
    resolved = tomllib.loads((out / "config.toml").read_text(encoding="utf-8"))
    assert resolved["controller"]["barrier"] == "none"  # a bare word is taken as a string
    assert resolved["agents"][1]["p0"] == [-1.0, 0.2, 0.0]
    assert resolved["agents"][3]["gains"]["kp"] == 20.0
    assert resolved["run"]["duration"] == 0.05
    base = paper()  # the rest is the paper config, resolved
    assert resolved["agents"][2]["p0"] == base["agents"][2]["p0"]
    assert resolved["agents"][1]["gains"] == base["agents"][1]["gains"]
    assert resolved["run"]["control_dt"] == base["run"]["dt"]


def test_plain_short_run_writes_resolved_config(outcomes) -> None:
    proc, _, out = outcomes["ok-plain"]
    assert proc.returncode == 0, proc.stderr
    assert (out / "trajectory.npz").is_file()
    resolved = tomllib.loads((out / "config.toml").read_text(encoding="utf-8"))
    base = paper()
    assert resolved["controller"]["barrier"] == base["controller"]["barrier"]
    assert [a["p0"] for a in resolved["agents"]] == [a["p0"] for a in base["agents"]]
    assert resolved["agents"][1]["parent"] == 1  # default: the agent before
    assert resolved["agents"][0]["gains"] == {"kp": 4.0, "kv": 4.0, "ko": 0.0}
