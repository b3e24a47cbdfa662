"""``swarm export RUN_DIR --mcap FILE``: a run as MCAP, which Foxglove, Lichtblick, PlotJuggler
and Rerun open.

Channels, JSON-encoded with JSON schemas, every message stamped with its sim time (log and
publish time, in ns):

| topic | schema | one message per | fields |
|---|---|---|---|
| ``/agents/<id>`` | ``swarm.AgentState`` | tick | t, tick, p, v, u, p_star (3-vectors),
  u_norm, tracking_error |
| ``/edges/<id>`` | ``swarm.Edge`` | tick | t, tick, agent, parent, d, phi |
| ``/alerts`` | ``swarm.Alert`` | alert | the monitor's {kind, ids, t, tick, value} |
| ``/config`` | ``swarm.Config`` | run (at t = 0) | toml: the resolved config; incomplete:
  why the record is not the whole run ('' if it is: swarm.apps.rundir.incomplete) |
| ``/scene`` | ``foxglove.SceneUpdate`` | view.rate sample | spheres at the agents, lines
  along the edges (Foxglove's 3D panel) |

A number that is not finite (phi_i where d_i = 0; a damaged or hand-made trajectory) is null:
JSON has no NaN or infinity.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np

from swarm import config as config_mod, vectors
from swarm.apps import rundir
from swarm.metrics import edge_gaps
from swarm.safety import check_trajectory
from swarm.roles.viewer.viewer import gap_colour, sampled, stride
from swarm.scenario import Scenario

NUMBER = {"type": ["number", "null"]}  # (null: not finite)
VEC3 = {"type": "array", "items": NUMBER, "minItems": 3, "maxItems": 3}
SCHEMAS = {
    "swarm.AgentState": {
        "title": "swarm.AgentState", "type": "object",
        "properties": {"t": {"type": "number"}, "tick": {"type": "integer"},
                       "p": VEC3, "v": VEC3, "u": VEC3, "p_star": VEC3,
                       "u_norm": NUMBER, "tracking_error": NUMBER}},
    "swarm.Edge": {
        "title": "swarm.Edge", "type": "object",
        "properties": {"t": {"type": "number"}, "tick": {"type": "integer"},
                       "agent": {"type": "integer"}, "parent": {"type": "integer"},
                       "d": NUMBER, "phi": NUMBER}},
    "swarm.Alert": {
        "title": "swarm.Alert", "type": "object",
        "properties": {"kind": {"type": "string", "enum": ["edge", "pair"]},
                       "ids": {"type": "array", "items": {"type": "integer"}},
                       "t": {"type": "number"}, "tick": {"type": "integer"},
                       "value": {"type": "number"}}},
    "swarm.Config": {
        "title": "swarm.Config", "type": "object",
        "properties": {"toml": {"type": "string"}, "incomplete": {"type": "string"}}},
}

_XYZ = {"type": "object", "properties": {k: NUMBER for k in "xyz"}}
_COLOR = {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}}
_POSE = {"type": "object", "properties": {
    "position": _XYZ,
    "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"},
                                          "nsec": {"type": "integer"}}}
#: The part of Foxglove's SceneUpdate schema that /scene uses (spheres and lines).
SCENE_SCHEMA = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _TIME, "frame_locked": {"type": "boolean"},
            "spheres": {"type": "array", "items": {"type": "object", "properties": {
                "pose": _POSE, "size": _XYZ, "color": _COLOR}}},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                "scale_invariant": {"type": "boolean"},
                "points": {"type": "array", "items": _XYZ}, "color": _COLOR}}}}}}}}


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _nulls(body: object) -> object:
    """``body`` with every float that is not finite replaced by None."""
    if isinstance(body, float):
        return _finite(body)
    if isinstance(body, dict):
        return {k: _nulls(v) for k, v in body.items()}
    if isinstance(body, list):
        return [_nulls(v) for v in body]
    return body


def _xyz(p: np.ndarray) -> dict:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _rgba(c: np.ndarray) -> dict:
    return {k: float(c[j]) / 255 for j, k in enumerate("rgba")}


IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def scene_update(t: float, p: np.ndarray, parent: np.ndarray, d: np.ndarray,
                 gap: np.ndarray) -> dict:
    """A foxglove.SceneUpdate of one tick: a sphere per agent (the leader larger), a line per
    edge coloured as in the Rerun view."""
    stamp = {"sec": int(t), "nsec": int(round((t - int(t)) * 1e9)) % 1_000_000_000}
    spheres = [{"pose": {**IDENTITY, "position": _xyz(p[i])},
                "size": {k: 0.12 if i == 0 else 0.09 for k in "xyz"},
                "color": {"r": 1.0, "g": 0.78, "b": 0.0, "a": 1.0} if i == 0 else
                {"r": 0.31, "g": 0.63, "b": 1.0, "a": 1.0}} for i in range(len(p))]
    colours = gap_colour(d, gap)
    lines = [{"type": 0, "pose": IDENTITY, "thickness": 0.02, "scale_invariant": False,
              "points": [_xyz(p[j + 1]), _xyz(p[parent[j + 1]])], "color": _rgba(colours[j])}
             for j in range(len(p) - 1)]
    return {"deletions": [], "entities": [{"timestamp": stamp, "frame_id": "world",
                                           "id": "swarm", "lifetime": {"sec": 0, "nsec": 0},
                                           "frame_locked": False, "spheres": spheres,
                                           "lines": lines}]}


def export_mcap(run_dir: Path, path: Path, say: Callable[[str], Any] = lambda line: None
                ) -> dict[str, int]:
    """Write the run in ``run_dir`` to the MCAP file ``path``; returns messages per topic.
    ``say`` gets a warning if the record is not the whole run (rundir.incomplete)."""
    from mcap.writer import Writer

    run = rundir.load(run_dir)  # every file checked: a RunFileError names a damaged one
    if run.incomplete:
        say(rundir.incomplete_warning(run, "its messages hold"))
    cfg, arrays = run.config, run.arrays
    scenario = Scenario.from_config(cfg)
    n, parent, r = scenario.n, scenario.parent, float(cfg["controller"]["r"])
    t, p, v, u = arrays["t"], arrays["p"], arrays["v"], arrays["u"]
    d, phi = edge_gaps(p, v, parent, r)
    p_star = scenario.formation.desired_positions(t)
    speed = vectors.length(u)
    error = vectors.length(p - p_star)
    alerts = check_trajectory(parent, r, t, p).alerts
    gap = np.array([a["edge"]["c"] for a in cfg["agents"][1:]]) - r
    counts: dict[str, int] = {}
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="swarm")
        ids = {name: w.register_schema(name, "jsonschema", json.dumps(schema).encode())
               for name, schema in {**SCHEMAS, "foxglove.SceneUpdate": SCENE_SCHEMA}.items()}

        def channel(topic: str, schema: str) -> int:
            counts[topic] = 0
            return w.register_channel(topic, "json", ids[schema])

        agent_ch = [channel(f"/agents/{i + 1}", "swarm.AgentState") for i in range(n)]
        edge_ch = [channel(f"/edges/{j + 2}", "swarm.Edge") for j in range(n - 1)]
        alert_ch = channel("/alerts", "swarm.Alert")
        config_ch = channel("/config", "swarm.Config")
        scene_ch = channel("/scene", "foxglove.SceneUpdate")
        topics = {c: topic for topic, c in zip(counts, [*agent_ch, *edge_ch, alert_ch,
                                                         config_ch, scene_ch])}

        def put(ch: int, stamp: float, body: dict) -> None:
            topic = topics[ch]
            try:
                data = json.dumps(body, allow_nan=False)
            except ValueError:  # a number not finite: null
                data = json.dumps(_nulls(body), allow_nan=False)
            w.add_message(ch, log_time=_ns(stamp), publish_time=_ns(stamp),
                          data=data.encode(), sequence=counts[topic])
            counts[topic] += 1

        put(config_ch, float(t[0]) if len(t) else 0.0, {"toml": config_mod.dumps(cfg),
                                                         "incomplete": run.incomplete})
        alerts_at: dict[int, list] = {}
        for a in alerts:
            alerts_at.setdefault(a.tick, []).append(a)
        scene_at = set(sampled(0, len(t), stride(scenario), scenario.ticks))
        for k in range(len(t)):
            tk = float(t[k])
            for i in range(n):
                put(agent_ch[i], tk, {"t": tk, "tick": k, "p": p[k, i].tolist(),
                                      "v": v[k, i].tolist(), "u": u[k, i].tolist(),
                                      "p_star": p_star[k, i].tolist(),
                                      "u_norm": float(speed[k, i]),
                                      "tracking_error": float(error[k, i])})
            for j in range(n - 1):
                put(edge_ch[j], tk, {"t": tk, "tick": k, "agent": j + 2,
                                     "parent": int(parent[j + 1]) + 1, "d": float(d[k, j]),
                                     "phi": _finite(phi[k, j])})
            for a in alerts_at.get(k, []):
                put(alert_ch, tk, a.as_dict())
            if k in scene_at:
                put(scene_ch, tk, scene_update(tk, p[k], parent, d[k], gap))
        w.finish()
    tmp.replace(path)
    return counts
