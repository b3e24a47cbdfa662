"""The viewer: a run in 3-D in Rerun, live or replayed.

:class:`Scene` logs one sampled tick of a run to a Rerun recording stream (the agents with
their ids and trails, the leader marked, the desired positions p*_i, each edge coloured by d_i
with the safety distance r drawn around the neighbour, and the time series of d_i, phi_i, |u_i|
and the tracking error), on the ``tick`` and ``sim_time`` timelines; the monitor's alerts go
in as text events at their tick, the config as a text document. :class:`ViewerRole` feeds it
from a bus's items (the world's frames, the monitor's alerts) at a bounded rate: it samples
every ``stride`` ticks (``view.rate`` samples per second of sim time), keeps at most
``QUEUE`` samples it has not logged yet, and drops (and counts) the oldest when it cannot
keep up, so that it never holds the world back. The viewer process
(swarm/roles/viewer/process.py) runs a ViewerRole on a Zenoh session; the in-process engine
and ``swarm view`` feed a Scene directly.

``rerun`` (the ``view`` extra) is imported only by :func:`open_stream`, so this module loads
without it.
"""

from __future__ import annotations

import json
import math
from collections import deque
from typing import Any, Callable

import numpy as np

from swarm.metrics import edge_gaps
from swarm.runtime.drive import Acks
from swarm.scenario import Scenario
from swarm.wire import keys
from swarm.wire.codec import end_tick, next_frames
from swarm.wire.messages import Payload, WireError

#: Samples waiting to be logged, at most; past it the oldest is dropped (and counted).
QUEUE = 64
#: The Rerun application id of every recording swarm makes.
APPLICATION = "swarm"
#: The install hint when rerun-sdk is missing.
INSTALL = "pip install -e '.[view]'"

LEADER = (255, 200, 0, 255)
FOLLOWER = (80, 160, 255, 255)
DESIRED = (170, 170, 170, 160)
SAFETY = (255, 90, 90, 90)


def missing() -> str | None:
    """None if rerun-sdk is installed, else the one line that says how to install it (found,
    not imported: importing it takes seconds)."""
    import importlib.util

    if importlib.util.find_spec("rerun") is None:
        return f"the 3-D view needs rerun-sdk, which is not installed: {INSTALL}"
    return None


def stride(scenario: Scenario) -> int:
    """Ticks between two samples: view.rate samples per second of sim time (every tick if
    the rate is above 1 / dt)."""
    return max(1, int(round(1.0 / (scenario.cfg["view"]["rate"] * scenario.dt))))


def sampled(tick: int, count: int, every: int, ticks: int) -> list[int]:
    """The offsets j in 0..count-1 of ticks tick + j that are sampled: multiples of ``every``,
    and the run's last tick."""
    first = -tick % every
    out = list(range(first, count, every))
    last = ticks - 1 - tick
    if 0 <= last < count and (not out or out[-1] != last):
        out.append(last)
    return out


def layout(prefixes: tuple[str, ...] = ("",)) -> Any:
    """The viewer's layout: per run (entity root ``prefix``), the 3-D view above the alerts,
    beside the four time series; the config and summary in tabs."""
    import rerun.blueprint as rrb

    columns = []
    for prefix in prefixes:
        name = prefix.strip("/") or "run"
        series = [rrb.TimeSeriesView(origin=f"{prefix}series/{q}", name=f"{title} ({name})")
                  for q, title in (("d", "d_i [m]"), ("phi", "phi_i [1/s]"),
                                   ("u", "|u_i| [m/s^2]"), ("error", "tracking error [m]"))]
        docs = rrb.Tabs(*(rrb.TextDocumentView(origin=f"{prefix}run/{doc}",
                                               name=f"{doc} ({name})")
                          for doc in ("config", "summary")))
        columns.append(rrb.Vertical(rrb.Spatial3DView(origin=f"{prefix}world", name=name),
                                    rrb.Horizontal(rrb.TextLogView(origin=f"{prefix}events",
                                                                   name=f"alerts ({name})"),
                                                   docs),
                                    row_shares=[3, 1]))
        columns.append(rrb.Vertical(*series))
    return rrb.Blueprint(rrb.Horizontal(*columns),
                         rrb.TimePanel(timeline="sim_time", state="collapsed"),
                         collapse_panels=True)


def open_stream(recording_id: str, url: str | None = None, save: str | None = None,
                prefixes: tuple[str, ...] = ("",)) -> Any:
    """A Rerun recording stream that streams to ``url`` (a gRPC proxy: a viewer or a server,
    rerun+http://127.0.0.1:PORT/proxy) or writes the file ``save``, with the layout of the
    runs rooted at ``prefixes``."""
    import rerun as rr

    rec = rr.RecordingStream(APPLICATION, recording_id=recording_id)
    if save is not None:
        rec.save(save, default_blueprint=layout(prefixes))
    elif url is not None:
        rec.connect_grpc(url, default_blueprint=layout(prefixes))
    return rec


def close_stream(rec: Any, timeout: float = 5.0) -> str | None:
    """Flush and close a recording stream; None, or why its sink failed (a viewer closed
    while the run went on, a server gone): logging never raises, a flush does."""
    try:
        rec.flush(timeout_sec=timeout)
    except RuntimeError as exc:
        return " ".join(str(exc).split())[:300]
    finally:
        rec.disconnect()
    return None


def gap_colour(d: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """(M, 4) uint8 colours of edges with gaps d and desired gaps ``gap`` = c_i - r: green at
    the desired gap or wider, yellow at half of it, red at 0, purple once collided."""
    x = np.clip(np.where(gap > 0, d / np.where(gap > 0, gap, 1.0), 1.0), 0.0, 1.0)
    red = np.round(255 * np.minimum(1.0, 2 * (1 - x)))
    green = np.round(200 * np.minimum(1.0, 2 * x))
    out = np.stack([red, green, np.full_like(x, 40), np.full_like(x, 255)], axis=-1)
    out[d <= 0] = (160, 0, 200, 255)
    return out.astype(np.uint8)


class Scene:
    """What one run looks like in a Rerun recording. ``prefix`` ('' or 'overlay/', say)
    roots every entity, so that a second run can sit beside the first in one recording."""

    def __init__(self, scenario: Scenario, rec: Any, prefix: str = ""):
        import rerun as rr

        self.rr = rr
        self.s = scenario
        self.rec = rec
        self.prefix = prefix
        self.r = float(scenario.cfg["controller"]["r"])
        self.parent = scenario.parent
        c = np.array([a["edge"]["c"] for a in scenario.cfg["agents"][1:]])
        self.gap = c - self.r
        every = stride(scenario)
        self.trail = max(1, int(round(scenario.cfg["view"]["trail"] / (every * scenario.dt))))
        self.history: deque = deque(maxlen=self.trail)
        self.logged = 0
        n = scenario.n
        self.labels = [f"{i + 1}" + (" (leader)" if i == 0 else "") for i in range(n)]
        self.colours = np.array([LEADER] + [FOLLOWER] * (n - 1), dtype=np.uint8)
        self.radii = np.array([0.06] + [0.045] * (n - 1))
        self.desired_labels = [f"p*_{i + 1}" for i in range(n)]
        self.neighbours = np.unique(self.parent[1:])  # agents some follower follows

    def path(self, *parts: object) -> str:
        return self.prefix + "/".join(str(p) for p in parts)

    def setup(self, config_text: str, extra: dict[str, str] | None = None) -> None:
        """Static parts: the config as a document (and ``extra`` documents: title -> text),
        the world's axes, the style of every series."""
        rr, rec = self.rr, self.rec
        rec.log(self.path("run", "config"),
                rr.TextDocument(f"```toml\n{config_text}\n```", media_type=rr.MediaType.MARKDOWN),
                static=True)
        for title, text in (extra or {}).items():
            rec.log(self.path("run", title), rr.TextDocument(text), static=True)
        rec.log(self.path("world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        edges = range(2, self.s.n + 1)
        agents = range(1, self.s.n + 1)
        for name, names in (("d", [f"d_{i} [m]" for i in edges]),
                            ("phi", [f"phi_{i} [1/s]" for i in edges]),
                            ("u", [f"|u_{i}| [m/s^2]" for i in agents]),
                            ("error", [f"|p_{i} - p*_{i}| [m]" for i in agents])):
            rec.log(self.path("series", name), rr.SeriesLines(names=names), static=True)

    def sample(self, tick: int, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray) -> None:
        """Log one tick: p, v, u (N, 3)."""
        rr, rec, n = self.rr, self.rec, self.s.n
        rec.set_time("tick", sequence=int(tick))
        rec.set_time("sim_time", duration=float(t))
        d, phi = edge_gaps(p, v, self.parent, self.r)
        p_star = self.s.formation.desired_positions(np.array(t))
        self.history.append(p)
        rec.log(self.path("world", "agents"),
                rr.Points3D(p, radii=self.radii, colors=self.colours, labels=self.labels,
                            show_labels=True))
        if len(self.history) > 1:
            trails = np.stack(self.history, axis=1)  # (N, K, 3)
            rec.log(self.path("world", "trails"),
                    rr.LineStrips3D(list(trails), colors=self.colours, radii=0.008))
        rec.log(self.path("world", "desired"),
                rr.Points3D(p_star, radii=0.03, colors=DESIRED, labels=self.desired_labels))
        heads, tails = p[1:], p[self.parent[1:]]
        rec.log(self.path("world", "edges"),
                rr.LineStrips3D(np.stack([heads, tails], axis=1),
                                colors=gap_colour(d, self.gap), radii=0.012,
                                labels=[f"d_{j + 2} = {d[j]:.3f}" for j in range(n - 1)]))
        rec.log(self.path("world", "safety"),  # around each agent some follower follows
                rr.Ellipsoids3D(centers=p[self.neighbours],
                                half_sizes=np.full((len(self.neighbours), 3), self.r),
                                colors=SAFETY, fill_mode=rr.components.FillMode.MajorWireframe))
        # one entity per quantity, one series per edge or agent in it (a call each: a log
        # call costs about as much whatever its size)
        rec.log(self.path("series", "d"), rr.Scalars(d))
        rec.log(self.path("series", "phi"), rr.Scalars(np.where(np.isfinite(phi), phi, np.nan)))
        rec.log(self.path("series", "u"), rr.Scalars(np.linalg.norm(u, axis=1)))
        rec.log(self.path("series", "error"), rr.Scalars(np.linalg.norm(p - p_star, axis=1)))
        self.logged += 1

    def alert(self, alert: dict) -> None:
        """A monitor alert ({kind, ids, t, tick, value}) as a text event at its tick."""
        rr, rec = self.rr, self.rec
        rec.set_time("tick", sequence=int(alert["tick"]))
        rec.set_time("sim_time", duration=float(alert["t"]))
        what = "d" if alert["kind"] == "edge" else "dist - r"
        a, b = alert["ids"]
        rec.log(self.path("events", "alerts"),
                rr.TextLog(f"{alert['kind']} {a}-{b}: {what} = {alert['value']:.4f} m",
                           level=rr.TextLogLevel.WARN))


def alert_body(payload: bytes) -> dict:
    """A monitor alert off the wire, checked: a JSON object {kind: 'edge' | 'pair', ids: two
    agent ids, t, tick, value}; raises WireError('malformed') otherwise."""
    try:
        body = json.loads(payload[:4096].decode("utf-8")) if len(payload) <= 4096 else None
    except (UnicodeDecodeError, ValueError):
        body = None
    ok = (isinstance(body, dict) and set(body) == {"kind", "ids", "t", "tick", "value"}
          and body["kind"] in ("edge", "pair") and isinstance(body["ids"], list)
          and len(body["ids"]) == 2
          and all(isinstance(i, int) and not isinstance(i, bool) for i in body["ids"])
          and isinstance(body["tick"], int) and not isinstance(body["tick"], bool)
          and 0 <= body["tick"] <= 10**15
          and all(isinstance(body[k], (int, float)) and not isinstance(body[k], bool)
                  and math.isfinite(body[k]) for k in ("t", "value")))
    if not ok:
        raise WireError("malformed", "monitor/alerts: not an alert object")
    return body


class ViewerRole:
    """A Scene fed from a bus's items: the world's frames (sampled every ``stride`` ticks,
    queued, the oldest dropped past ``queue``) and the monitor's alerts. ``pump()`` logs one
    queued sample; the process calls it whenever its inbox is empty."""

    def __init__(self, scenario: Scenario, bus: Any, run_id: str, scene: Scene,
                 on_wire_error: Callable[[WireError], None] = lambda err: None,
                 queue: int = QUEUE, acks: bool = False):
        self.s = scenario
        self.scene = scene
        self.on_wire_error = on_wire_error
        self.every = stride(scenario)
        self.pending: deque = deque()
        self.queue = queue
        self.ticks_seen = 0
        self.ended_at: int | None = None  # the world's 'end' before the run's last tick
        self.realtime = scenario.cfg["run"]["mode"] == "realtime"
        self.dropped = 0
        self.alerts = 0
        self.frame_key = keys.frame(run_id)
        self.alert_key = keys.alerts(run_id)
        self.inbox = bus.inbox([self.frame_key, self.alert_key])
        self.acks = Acks(bus, run_id, "viewer", acks and not self.realtime)

    @property
    def done(self) -> bool:
        end = self.s.ticks if self.ended_at is None else self.ended_at
        return self.ticks_seen >= end and not self.pending

    def handle(self, key: str, payload: Payload) -> None:
        if key == self.frame_key:
            self._frames(payload)
        elif key == self.alert_key:
            try:
                body = alert_body(payload)
            except WireError as err:
                self.on_wire_error(err)
                return
            self.alert(body)
        else:
            self.on_wire_error(WireError("unexpected_key", key[:80]))

    def _frames(self, payload: Payload) -> None:
        try:
            end = end_tick(payload)
            if end is not None:
                self.ended_at = end
                return
            batch = next_frames(payload, self.ticks_seen, self.s.n, gaps=self.realtime)
        except WireError as err:
            self.on_wire_error(err)
            return
        n = self.s.n
        self.ticks_seen = batch.tick + batch.count
        offsets = sampled(batch.tick, batch.count, self.every, self.s.ticks)
        if not offsets:
            return
        p = np.reshape(batch.p, (batch.count, n, 3))
        v = np.reshape(batch.v, (batch.count, n, 3))
        u = np.reshape(batch.u, (batch.count, n, 3))
        for j in offsets:
            self.add(batch.tick + j, batch.t[j], p[j], v[j], u[j])

    def add(self, tick: int, t: float, p: np.ndarray, v: np.ndarray, u: np.ndarray) -> None:
        """Queue one sampled tick; past ``queue`` samples the oldest is dropped."""
        if len(self.pending) >= self.queue:
            self.pending.popleft()
            self.dropped += 1
        self.pending.append((tick, t, p, v, u))

    def alert(self, body: dict) -> None:
        """A monitor alert ({kind, ids, t, tick, value}), logged at once (they are rare)."""
        self.scene.alert(body)
        self.alerts += 1

    def progress(self) -> bool:
        """Acknowledge the frames taken and log one queued sample; True if more are queued."""
        self.acks(self.ticks_seen)
        self.pump()
        return bool(self.pending)

    def pump(self) -> bool:
        """Log the oldest queued sample; False if there was none."""
        if not self.pending:
            return False
        self.scene.sample(*self.pending.popleft())
        return True

    def stats(self) -> dict:
        """summary.json's ``view``: what was logged and dropped."""
        return {"view": {"rate": self.s.cfg["view"]["rate"], "stride_ticks": self.every,
                         "ticks_seen": self.ticks_seen, "samples_logged": self.scene.logged,
                         "samples_dropped": self.dropped, "alerts_logged": self.alerts}}
