"""What every role derives from a validated config: sizes, the tree, the formation, the links."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm.reference import Formation, leader_trajectory
from swarm.config import link_params
from swarm.wire.links import LinkModel, Receiver, link_rng, longest_link_delay
from swarm.wire.protocol import horizon



def tick_count(duration: float, dt: float) -> int:
    """How many ticks a run of ``duration`` s at step ``dt`` has: t = 0 and each step."""
    return int(round(duration / dt)) + 1

@dataclass(frozen=True)
class Scenario:
    cfg: dict
    n: int
    dt: float
    period: int  # ticks per control period
    ticks: int  # number of ticks, t_k = k dt for k = 0 .. ticks - 1
    parent: np.ndarray  # (N,) index of each agent's neighbour, -1 for the leader
    formation: Formation
    horizon: int  # periods a message may run ahead of its receiver (swarm.wire.protocol)
    last_seq: int  # the seq of a link's last message (the one of the run's last control tick)

    @classmethod
    def from_config(cls, cfg: dict) -> "Scenario":
        agents = cfg["agents"]
        n = len(agents)
        dt = cfg["run"]["dt"]
        parent = np.array([-1] + [a["parent"] - 1 for a in agents[1:]])
        default_omega = cfg["formation"]["omega"]
        c = np.zeros(n)
        g0 = np.zeros((n, 3))
        omega = np.zeros((n, 3))
        for i, a in enumerate(agents[1:], start=1):
            c[i] = a["edge"]["c"]
            g0[i] = a["edge"]["g"]
            omega[i] = a["edge"].get("omega", default_omega)
        formation = Formation(tuple(int(x) for x in parent), c, g0, omega,
                              leader_trajectory(cfg["leader"], agents[0]["p0"]))
        duration = cfg["run"]["duration"]
        delays = [max(longest_link_delay(link_params(cfg, cls_, i), duration)
                      for i in range(n))
                  for cls_ in ("sense", "command", "peer")]
        period = int(round(cfg["run"]["control_dt"] / dt))
        ticks = tick_count(cfg["run"]["duration"], dt)
        return cls(cfg=cfg, n=n, dt=dt, period=period, ticks=ticks, parent=parent,
                   formation=formation, horizon=horizon(delays, cfg["run"]["control_dt"]),
                   last_seq=(ticks - 1) // period)

    def children(self, i: int) -> list[int]:
        return [j for j in range(self.n) if self.parent[j] == i]

    def receiver(self, link_class: str, i: int) -> Receiver:
        """The receiving end of agent index i's link of a class (sense: world -> i; command:
        i -> world; peer: parent(i) -> i), with its own seeded schedule."""
        seed = self.cfg["run"]["seed"]
        model = LinkModel(link_params(self.cfg, link_class, i), self.dt,
                          lambda: link_rng(seed, link_class, i + 1), self.period)
        return Receiver(model, self.period)

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        p = np.array([a["p0"] for a in self.cfg["agents"]], dtype=float)
        v = np.array([a["v0"] for a in self.cfg["agents"]], dtype=float)
        return p, v

    def noise_rng(self) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence([self.cfg["run"]["seed"], 0]))
