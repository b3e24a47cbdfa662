"""The monitor's live view on a terminal: a rich table of each edge's d_i."""

from __future__ import annotations

import numpy as np

from swarm.roles.monitor.monitor import SafetyMonitor
from swarm.scenario import Scenario


class LiveView:
    """A rich table of each edge's d_i, refreshed a few times a second; above 16 edges it
    summarizes (closest edges, min/median) instead of listing them all."""

    def __init__(self, scenario: Scenario, mon: SafetyMonitor):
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
