"""The monitor's checks: on every tick, d_i > 0 for every edge and every pair's distance > r.

:class:`SafetyMonitor` is pure logic over frames; the monitor process (``swarm.roles.monitor``)
feeds it from the bus, shows it live and publishes its alerts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.messages import Frame, Frames


@dataclass
class Alert:
    """An edge (``kind`` 'edge', ``ids`` [i, parent]) or a pair ('pair') that crossed r."""

    kind: str
    ids: list[int]
    t: float
    tick: int
    value: float  # d_i for an edge, distance - r for a pair [m]

    def as_dict(self) -> dict:
        return {"kind": self.kind, "ids": self.ids, "t": self.t, "tick": self.tick,
                "value": self.value}


@dataclass
class SafetyMonitor:
    parent: np.ndarray
    r: float
    ticks_checked: int = 0
    alerts: list[Alert] = field(default_factory=list)
    #: agents seen leaving (their liveliness token vanished) or coming back, with the last
    #: tick checked then: {"agent", "event": "gone" | "back", "after_tick"}
    presence: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        n = len(self.parent)
        self.n = n
        self.iu, self.ju = np.triu_indices(n, 1)
        self.min_d = np.full(n - 1, np.inf)
        self.last_d = np.full(n - 1, np.inf)
        self.min_pair = np.inf
        self._edge_in = np.zeros(n - 1, dtype=bool)  # currently at or below r
        self._pair_in = np.zeros(len(self.iu), dtype=bool)
        self.last_tick = -1

    def check(self, frame: Frame) -> list[Alert]:
        """Check one tick; returns the alerts it raised (a crossing into d <= 0 or dist <= r)."""
        p = np.reshape(frame.p, (self.n, 3))
        self.ticks_checked += 1
        self.last_tick = max(self.last_tick, frame.tick)
        d = np.linalg.norm(p[1:] - p[self.parent[1:]], axis=1) - self.r
        self.last_d = d
        np.minimum(self.min_d, d, out=self.min_d)
        dist = np.linalg.norm(p[self.iu] - p[self.ju], axis=1)
        self.min_pair = min(self.min_pair, float(dist.min()))
        new: list[Alert] = []
        inside = d <= 0
        for j in np.nonzero(inside & ~self._edge_in)[0]:
            new.append(Alert("edge", [int(j) + 2, int(self.parent[j + 1]) + 1], frame.t,
                             frame.tick, float(d[j])))
        self._edge_in = inside
        pair_inside = dist <= self.r
        for q in np.nonzero(pair_inside & ~self._pair_in)[0]:
            new.append(Alert("pair", [int(self.iu[q]) + 1, int(self.ju[q]) + 1], frame.t,
                             frame.tick, float(dist[q] - self.r)))
        self._pair_in = pair_inside
        self.alerts.extend(new)
        return new

    def check_frames(self, frames: Frames) -> list[Alert]:
        """check() of every frame of a batch (ticks in order, each N agents wide), in one set
        of array operations instead of one per frame: the same alerts in the same order, and
        the same minima, bit for bit (tests compare it with the loop)."""
        count, n = frames.count, self.n
        p = np.reshape(frames.p, (count, n, 3))
        d = np.linalg.norm(p[:, 1:] - p[:, self.parent[1:]], axis=2) - self.r
        dist = np.linalg.norm(p[:, self.iu] - p[:, self.ju], axis=2)
        self.ticks_checked += count
        self.last_tick = max(self.last_tick, frames.tick + count - 1)
        self.last_d = d[-1]
        np.minimum(self.min_d, d.min(axis=0), out=self.min_d)
        self.min_pair = min(self.min_pair, float(dist.min()))
        inside, pair_inside = d <= 0, dist <= self.r
        # a crossing: inside now, not inside at the frame before (the last batch's for the first)
        edge_new = inside & ~np.vstack([self._edge_in[None], inside[:-1]])
        pair_new = pair_inside & ~np.vstack([self._pair_in[None], pair_inside[:-1]])
        self._edge_in, self._pair_in = inside[-1], pair_inside[-1]
        found = []  # (frame, 0 edge / 1 pair, index): the order check() raises them in
        found += [(int(f), 0, int(j)) for f, j in zip(*np.nonzero(edge_new))]
        found += [(int(f), 1, int(q)) for f, q in zip(*np.nonzero(pair_new))]
        new: list[Alert] = []
        for f, kind, j in sorted(found):
            t, tick = float(frames.t[f]), frames.tick + f
            if kind == 0:
                new.append(Alert("edge", [j + 2, int(self.parent[j + 1]) + 1], t, tick,
                                 float(d[f, j])))
            else:
                new.append(Alert("pair", [int(self.iu[j]) + 1, int(self.ju[j]) + 1], t, tick,
                                 float(dist[f, j] - self.r)))
        self.alerts.extend(new)
        return new

    def agent_presence(self, agent_id: int, what: str) -> dict | None:
        """An agent's token vanished ('delete') or came back ('put', after a 'delete')."""
        last = next((p["event"] for p in reversed(self.presence) if p["agent"] == agent_id),
                    "back")
        gone = last == "gone"
        if what == "delete" and not gone:
            event = "gone"
        elif what == "put" and gone:
            event = "back"
        else:
            return None
        rec = {"agent": agent_id, "event": event, "after_tick": self.last_tick}
        self.presence.append(rec)
        return rec

    def verdict(self) -> dict:
        return {
            "agent_presence": self.presence,
            "ticks_checked": self.ticks_checked,
            "collided": bool(np.any(self.min_d <= 0)),
            "min_d": {str(j + 2): float(self.min_d[j]) for j in range(self.n - 1)},
            "min_pair_distance": float(self.min_pair),
            "pair_below_r": bool(self.min_pair <= self.r),
            "alerts": len(self.alerts),
            "first_alerts": [a.as_dict() for a in self.alerts[:20]],
        }


# ---- the monitor process ----------------------------------------------------------------------


def main(cfg: dict, run_id: str, listen: list[str], connect: list[str], holder: list,
         live: bool = False, wire_timeout: float = 60.0) -> dict:
    """Check every frame the world publishes as it arrives, publish alerts, show a live view;
    returns the verdict (partial if the run is stopped early)."""
    import json
    import sys
    import time

    from swarm import keys, security
    from swarm.bus.zenoh_bus import ZenohBus
    from swarm.messages import Frames, Report, WireError, decode
    from swarm.node import POLL, Node, Stop
    from swarm.scenario import Scenario
    from world.world import LOSS_GRACE

    scenario = Scenario.from_config(cfg)
    mon = SafetyMonitor(scenario.parent, cfg["controller"]["r"])
    with ZenohBus(listen=listen, connect=connect,
                  extra=security.zenoh_settings(cfg, "monitor", 0)) as bus:
        node = Node(bus, run_id, "monitor", 0, cfg)
        holder.append(node)
        inbox = bus.inbox([keys.frame(run_id), keys.report(run_id, "agent", "*")])
        pub_alert = bus.publisher(keys.alerts(run_id))
        # The agents' presence is watched from before the start, and the monitor is wired only
        # once it has seen every agent's token: a peer learns of the tokens of the peers it is
        # linked to, so an agent that died before its link to the monitor was up, in the run's
        # first moments, would otherwise never be seen going.
        bus.watch(keys.alive(run_id, "agent", "*"), inbox)
        agents = {keys.alive(run_id, "agent", i) for i in range(1, scenario.n + 1)}
        early = node.wire(inbox, {}, {keys.frame(run_id)}, wire_timeout, alive=agents)
        view = LiveView(scenario, mon) if live and sys.stdout.isatty() else None
        stopped = None

        # An agent whose token vanishes is gone unless its 'done' report shows up within the
        # grace period (presence and reports travel apart; in lockstep agents leave at the end).
        suspects: dict[int, float] = {}
        done_agents: set[int] = set()
        report_prefix = keys.report(run_id, "agent", "")

        def note(rec: dict | None) -> None:
            if rec:
                print(f"[monitor] agent {rec['agent']} is {rec['event']} (after tick "
                      f"{rec['after_tick']})", file=sys.stderr, flush=True)

        def check(item: tuple) -> None:
            key, payload = item
            if isinstance(payload, str):  # an agent's liveliness token (alive/agent/<id>)
                ident = key.rsplit("/", 1)[-1]
                if not ident.isdigit() or int(ident) in done_agents:
                    return
                if payload == "delete":
                    suspects[int(ident)] = time.monotonic()
                elif not suspects.pop(int(ident), None):
                    note(mon.agent_presence(int(ident), payload))
                return
            if key.startswith(report_prefix):
                try:
                    rep = decode(payload, Report)
                except WireError as err:
                    node.wire_errors(err)
                    return
                if rep.what == "done":
                    done_agents.add(rep.ident)
                    suspects.pop(rep.ident, None)
                return
            if not isinstance(payload, bytes):
                return
            try:
                batch = decode(payload, Frames)
                batch.check()
            except WireError as err:
                node.wire_errors(err)
                return
            # The world sends every tick once, in order, N agents wide: the usual batch is
            # checked at once, anything else frame by frame (what is not the world's is an
            # error).
            if batch.tick == mon.ticks_checked and len(batch.p) == batch.count * 3 * scenario.n:
                alerts = mon.check_frames(batch)
            else:
                alerts = []
                for frame in batch.split():
                    if frame.tick != mon.ticks_checked or len(frame.p) != 3 * scenario.n:
                        node.wire_errors(WireError("out_of_order", f"frame of tick "
                                                   f"{frame.tick}, expected {mon.ticks_checked}"))
                        continue
                    alerts.extend(mon.check(frame))
            for alert in alerts:
                pub_alert(json.dumps(alert.as_dict()).encode())
                print(f"[monitor] ALERT t={alert.t:.3f} s {alert.kind} "
                      f"{alert.ids[0]}-{alert.ids[1]}: "
                      f"{'d' if alert.kind == 'edge' else 'dist - r'} = "
                      f"{alert.value:.4f} m", file=sys.stderr, flush=True)

        try:
            if view:
                view.start()
            for item in early:
                check(item)
            last_draw = 0.0
            while mon.ticks_checked < scenario.ticks:
                item = inbox.get(timeout=POLL)
                while item is not None:
                    check(item)
                    item = inbox.get_nowait()
                for ident, since in list(suspects.items()):
                    if time.monotonic() - since >= LOSS_GRACE:
                        del suspects[ident]
                        note(mon.agent_presence(ident, "delete"))
                node.poll_control()
                if view and time.monotonic() - last_draw > 0.25:
                    view.update()
                    last_draw = time.monotonic()
        except Stop as why:
            stopped = str(why)
        finally:
            if view:
                view.stop()
        verdict = mon.verdict()
        if stopped:
            verdict["stopped"] = stopped
        stats = {"monitor": verdict, "wire_errors": node.wire_errors.counts}
        node.report("done", stats)
        return stats


class LiveView:
    """A rich table of each edge's d_i, refreshed a few times a second; above 16 edges it
    summarizes (closest edges, min/median) instead of listing them all."""

    def __init__(self, scenario, mon: SafetyMonitor):
        from rich.live import Live

        self.s = scenario
        self.mon = mon
        self.live = Live(self._table(), refresh_per_second=4, transient=False)

    def _table(self):
        from rich.table import Table as RichTable

        mon = self.mon
        t = RichTable(title=f"swarm monitor: tick {max(mon.last_tick, 0)} / {self.s.ticks - 1}",
                      min_width=64)
        t.add_column("edge")
        t.add_column("d_i now [m]", justify="right")
        t.add_column("min d_i [m]", justify="right")
        order = np.argsort(mon.last_d)
        shown = order if len(order) <= 16 else order[:8]
        for j in shown:
            now, low = mon.last_d[j], mon.min_d[j]
            style = "red" if low <= 0 else ("yellow" if low < 0.05 else "green")
            t.add_row(f"{j + 2}->{self.s.parent[j + 1] + 1}", f"{now:.3f}",
                      f"[{style}]{low:.3f}[/{style}]")
        if len(order) > 16:
            t.add_row(f"... {len(order) - 8} more", f"median {np.median(mon.last_d):.3f}",
                      f"min {mon.min_d.min():.3f}")
        t.caption = (f"min pair distance {mon.min_pair:.3f} m (r = {mon.r:g}) | "
                     f"alerts {len(mon.alerts)}")
        return t

    def start(self) -> None:
        self.live.start()

    def update(self) -> None:
        self.live.update(self._table())

    def stop(self) -> None:
        self.update()
        self.live.stop()
