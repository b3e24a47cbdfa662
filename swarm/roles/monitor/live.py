"""The monitor's live view on a terminal (a rich table of each edge's d_i) and, where its
output is not a terminal, a progress line."""

from __future__ import annotations

import numpy as np

from swarm.safety import SafetyMonitor
from swarm.scenario import Scenario


def progress_line(scenario: Scenario, mon: SafetyMonitor) -> str:
    """One line of how far the run is (75 characters at a million ticks and 500 alerts of
    each kind): ticks checked of the run's, the smallest d_i so far, the alerts of each kind
    ('[monitor] tick 3556/12001, min d_i 0.081 m, alerts: 0 edge, 1 pair', the kinds as the
    ALERT lines name them)."""
    done, total = mon.ticks_checked, scenario.ticks
    low = f", min d_i {mon.min_d.min():.3f} m" if done and len(mon.min_d) else ""
    edges, pairs = mon.alert_counts()
    return f"[monitor] tick {done}/{total}{low}, alerts: {edges} edge, {pairs} pair"


def alerts(mon: SafetyMonitor) -> str:
    """The alerts so far, of each kind: 'alerts: 0 edge collisions, 1 non-neighbour pair
    inside r'."""
    edges, pairs = mon.alert_counts()
    return (f"alerts: {edges} edge collision{'s' * (edges != 1)}, {pairs} non-neighbour "
            f"pair{'s' * (pairs != 1)} inside r")


class LiveView:
    """A rich table of each edge's d_i, refreshed a few times a second, in edge order; above
    16 edges it shows the 8 of smallest min d_i (in edge order) and a summary (min/median)
    instead of listing them all."""

    def __init__(self, scenario: Scenario, mon: SafetyMonitor):
        from rich.live import Live

        self.s = scenario
        self.mon = mon
        self.live = Live(self._table(), refresh_per_second=4, transient=False)

    def _table(self):
        from rich.table import Table as RichTable
        from rich.text import Text

        mon = self.mon
        t = RichTable(title=f"swarm monitor: {mon.ticks_checked} of {self.s.ticks} ticks",
                      min_width=64)
        # Text, not markup: as markup "[m]" would be read as a style tag and vanish.
        t.add_column("edge")
        t.add_column(Text("d_i now [m]"), justify="right")
        t.add_column(Text("min d_i [m]"), justify="right")
        order = np.arange(len(mon.min_d))
        # rows in edge order; of a large swarm the closest edges so far, which change rarely
        shown = order if len(order) <= 16 else np.sort(np.argsort(mon.min_d, kind="stable")[:8])
        for j in shown:
            now, low = mon.last_d[j], mon.min_d[j]
            style = "red" if low <= 0 else ("yellow" if low < 0.05 else "green")
            t.add_row(f"{j + 2}->{self.s.parent[j + 1] + 1}", f"{now:.3f}",
                      f"[{style}]{low:.3f}[/{style}]")
        if len(order) > 16:
            t.add_row(f"... {len(order) - 8} more", f"median {np.median(mon.last_d):.3f}",
                      f"min {mon.min_d.min():.3f}")
        t.caption = f"min pair distance {mon.min_pair:.3f} m (r = {mon.r:g}) | {alerts(mon)}"
        return t

    def start(self) -> None:
        self.live.start()

    def update(self) -> None:
        self.live.update(self._table())

    def stop(self) -> None:
        self.update()
        self.live.stop()
