"""The batch engine: many lockstep runs of one formation at once, for sweeps.

Runs whose configs differ only in their seed, their links and their sensor noise (the usual
robustness sweep) share every array operation: the state is (B, N, 3) for B runs, and each
tick costs one pass over the agents whatever B is. It computes exactly what the in-process
engine computes, bit for bit (a test checks it): the same control-law functions (agents.control
broadcasts over the run axis), the same dynamics, the same seeded link schedules
(LinkModel.schedule draws what LinkModel.fate would), the same noise streams.

How the links become arrays: a receiver holds, at tick j, the freshest message m whose delivery
tick m P + delay(m) is <= j (P the control period). That is a running maximum over a scatter
of the schedule, computed once per link before the loop; the loop then only copies a message
into the held state when its receiver's held seq changes. Messages wait in ring buffers as long
as the longest delay of the group.

The CBF-QP (a QP per agent and tick) and a user's law (controller.law, a Python call per agent
and tick) are not batched: group_key() says so, and sweeps run those points in process.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from agents import control, predict
from swarm import safety
from swarm.engines.base import Capabilities, Engine, Outcome, RunOptions, prepare
from swarm.roles.recorder.recorder import Recorder
from swarm.scenario import Scenario
from swarm.wire.links import LinkStats, held_seqs
from world import dynamics
from world.sensing import Sensor, relative_measurements


def group_key(cfg: dict) -> str | None:
    """Configs with the same key can share a batch; None if the config cannot be batched."""
    ctl = cfg["controller"]
    if ctl["barrier"] == "cbf_qp" or ctl["law"] != "builtin" or cfg["run"]["mode"] != "lockstep":
        return None  # the CBF-QP and a user's law (a call per agent and tick) run in process
    c = copy.deepcopy(cfg)
    if ctl["predict"] == "model":  # the runs' command histories must keep the same times
        c["predict_delays"] = [predict.parameters(cfg, i)[0] for i in range(len(cfg["agents"]))]
    for key in ("seed", "name"):
        c["run"].pop(key, None)
    c.pop("links", None)
    c.pop("sensing", None)
    for k, a in enumerate(c["agents"]):
        a.pop("links", None)
        a.pop("v0", None)
        if k:  # followers' starts are per-run state; the leader's may anchor its reference
            a.pop("p0", None)
    return json.dumps(c, sort_keys=True)


class Batch:
    def __init__(self, cfgs: list[dict]):
        self.cfgs = cfgs
        self.scenarios = [Scenario.from_config(c) for c in cfgs]
        s = self.s = self.scenarios[0]
        self.B, self.N, self.T, self.P, self.dt = len(cfgs), s.n, s.ticks, s.period, s.dt
        self.M = (self.T - 1) // self.P + 1  # messages per link
        ctl = s.cfg["controller"]
        self.ctl = ctl
        self.r, self.eta, self.d_floor = ctl["r"], ctl["eta"], ctl["d_floor"]
        self.a_max = ctl.get("a_max")
        self.communicated = ctl["nominal"] == "communicated"
        self.range_rate = ([control.RangeRate((self.B,), ctl["flow_filter_tau"], self.dt)
                            for _ in range(self.N)] if ctl["flow_source"] == "range" else None)
        self.predict = ctl["predict"] == "constant_velocity"
        self.histories = ([predict.batch_history(cfgs, i) for i in range(self.N)]
                          if ctl["predict"] == "model" else None)
        agents = s.cfg["agents"]
        self.kp = [a["gains"]["kp"] for a in agents]
        self.kv = [a["gains"]["kv"] for a in agents]
        self.ko = [a["gains"]["ko"] if ctl["barrier"] == "divergent_flow" else 0.0
                   for a in agents]
        self._schedules()

    def _schedules(self) -> None:
        B, N = self.B, self.N
        self.held = {}
        self.fates = {}
        longest = 0
        for cls in ("sense", "command", "peer"):
            if cls == "peer" and not self.communicated:
                continue
            held = np.empty((B, N, self.T), dtype=np.int64)
            fates = np.empty((B, N, self.M), dtype=np.int64)
            for b, sc in enumerate(self.scenarios):
                for i in range(N):
                    fates[b, i] = sc.receiver(cls, i).model.schedule(self.M)
                    held[b, i] = held_seqs(fates[b, i], self.P, self.T)
            self.held[cls], self.fates[cls] = held, fates
            longest = max(longest, int(fates.max(initial=0)))
        # ring size in messages: the longest delay's, or every message of the run (no slot
        # is reused then; a delay of an hour needs no more)
        self.W = min(longest // self.P + 2, self.M)

    def run(self) -> tuple[list[dict[str, np.ndarray]], float]:
        """Simulate every run; returns per-run arrays (t, p, v, u) and the wall time."""
        B, N, T, P, dt, W = self.B, self.N, self.T, self.P, self.dt, self.W
        start = time.perf_counter()
        p = np.empty((B, N, 3))
        v = np.empty((B, N, 3))
        for b, sc in enumerate(self.scenarios):
            p[b], v[b] = sc.initial_state()
        u_applied = np.zeros((B, N, 3))
        rec_p = np.empty((T, B, N, 3))
        rec_v = np.empty((T, B, N, 3))
        rec_u = np.empty((T, B, N, 3))
        sensors = [Sensor(sc.parent, sc.cfg["sensing"]["position_noise"],
                          sc.cfg["sensing"]["velocity_noise"], sc.noise_rng())
                   for sc in self.scenarios]
        ring_e = np.zeros((W, B, N, 3))
        ring_nu = np.zeros((W, B, N, 3))
        ring_u = np.zeros((W, B, N, 3))
        cur_e = np.zeros((B, N, 3))
        cur_nu = np.zeros((B, N, 3))
        cur_seq = np.full((B, N), -1, dtype=np.int64)
        cmd_seq = np.full((B, N), -1, dtype=np.int64)
        peer_u = np.zeros((B, N, 3))
        peer_seq = np.full((B, N), -1, dtype=np.int64)
        bi = np.arange(B)
        # runs where a measurement or a command stopped being finite (the state: below)
        unfinite = np.zeros(B, dtype=bool)
        hs, hc = self.held["sense"], self.held["command"]
        hp = self.held.get("peer")
        for k in range(T):
            if k % P == 0:
                m = k // P
                slot = m % W
                e, nu = relative_measurements(p, v, self.s.parent)
                for b in range(B):
                    e[b], nu[b] = sensors[b].add_noise(e[b], nu[b])
                unfinite |= ~(np.isfinite(e).all(axis=(1, 2)) & np.isfinite(nu).all(axis=(1, 2)))
                ring_e[slot], ring_nu[slot] = e, nu
                t = k * dt
                for i in range(N):
                    new = hs[:, i, k]
                    changed = new > cur_seq[:, i]
                    if changed.any():
                        src = new[changed] % W
                        cur_e[changed, i] = ring_e[src, bi[changed], i]
                        cur_nu[changed, i] = ring_nu[src, bi[changed], i]
                        cur_seq[changed, i] = new[changed]
                    u = self._act(i, k, t, cur_e[:, i], cur_nu[:, i], cur_seq[:, i], hp,
                                  ring_u, peer_u, peer_seq)
                    unfinite |= ~np.isfinite(u).all(axis=-1)
                    ring_u[slot, :, i] = u
            for i in range(N):
                new = hc[:, i, k]
                changed = new > cmd_seq[:, i]
                if changed.any():
                    u_applied[changed, i] = ring_u[new[changed] % W, bi[changed], i]
                    cmd_seq[changed, i] = new[changed]
            rec_p[k], rec_v[k], rec_u[k] = p, v, u_applied
            if k + 1 < T:
                p, v = dynamics.step(p, v, u_applied, dt)
        wall = time.perf_counter() - start
        t_axis = np.arange(T) * dt
        state = (0, 2, 3)  # (T, B, N, 3): per run
        unfinite |= ~(np.isfinite(rec_p).all(axis=state) & np.isfinite(rec_v).all(axis=state))
        out = [{"t": t_axis, "p": rec_p[:, b], "v": rec_v[:, b], "u": rec_u[:, b],
                "finite": not unfinite[b]} for b in range(B)]
        return out, wall

    def _act(self, i: int, k: int, t: float, e: np.ndarray, nu: np.ndarray, seq: np.ndarray,
             hp, ring_u, peer_u, peer_seq) -> np.ndarray:
        """Agent i's command in every run at control tick k: the functions Agent._act calls,
        in its order, over the run axis (docs/architecture.md says where the two differ)."""
        f = self.s.formation
        have = seq >= 0
        hist = None if self.histories is None else self.histories[i]
        measured = seq * self.P  # the tick of each run's measurement
        t_m, now = measured * self.dt, k * self.dt
        if i == 0:
            e, nu = control.carried(e, nu, None, False, hist, t_m, now, np.zeros(3))
            u = control.leader_input(e, nu, f.leader.position(t), f.leader.velocity(t),
                                     f.leader.acceleration(t), self.kp[0], self.kv[0])
        else:
            if self.communicated:
                new = hp[:, i, k]
                changed = new > peer_seq[:, i]
                if changed.any():
                    src = new[changed] % self.W
                    peer_u[changed, i] = ring_u[src, np.nonzero(changed)[0], self.s.parent[i]]
                    peer_seq[changed, i] = new[changed]
                u_nb = np.where((peer_seq[:, i] >= 0)[:, None], peer_u[:, i],
                                f.desired_input(int(self.s.parent[i]), t))
            else:
                u_nb = f.desired_input(int(self.s.parent[i]), t)
            e, nu = control.carried(e, nu, (k - measured) * self.dt, self.predict, hist, t_m,
                                    now, u_nb)
            e = np.where(have[:, None], e, 1.0)  # rows without a measurement: unused
            d_dot = None
            if self.range_rate is not None:
                d_dot = self.range_rate[i].measure(measured, e, self.r, have)
            omega = f.omega[i] if f.rotating(i) else None
            u, phi = control.follower_input(e, nu, f.edge(i, t), omega,
                                          None if omega is None else np.zeros(3), u_nb,
                                          self.kp[i], self.kv[i], self.ko[i], self.eta, self.r,
                                          self.d_floor, None, d_dot)
        u = control.saturate(np.where(have[:, None], u, 0.0), self.a_max)
        if i > 0:  # a phi_i not finite is a command not finite (Agent._act): the run diverged
            u = np.where((have & ~np.isfinite(phi))[:, None], np.nan, u)
        if hist is not None:
            hist.record(k * self.dt, u)
        return u

    def stats(self, b: int) -> dict:
        """Link statistics of run b, as the in-process engine reports them."""
        ctl_ticks = np.arange(0, self.T, self.P)
        every = np.arange(self.T)
        links: dict[str, dict] = {"command": {}, "sense": {}, "peer": {}}
        for i in range(self.N):
            ident = str(i + 1)
            for cls, takes in (("command", every), ("sense", ctl_ticks), ("peer", ctl_ticks)):
                if cls == "peer" and not (self.communicated and i > 0):
                    continue
                links[cls][ident] = LinkStats.from_schedule(
                    self.held[cls][b, i], self.fates[cls][b, i], self.P, takes).summary(self.dt)
        return links


def run(cfgs: list[dict], outs: list[Path]) -> list[dict | None]:
    """Run a batch and write every run's directory as `swarm up --engine inprocess` would.

    A run in which a measurement, a command or the state stopped being finite is not written
    and its summary is None: the caller runs it in process, where the roles find where it
    diverged (the verdict 'diverged' has one definition, the roles', not a batched copy)."""
    batch = Batch(cfgs)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # see inprocess.run
        arrays, wall = batch.run()
    summaries: list[dict | None] = []
    for b, (sc, arr, out) in enumerate(zip(batch.scenarios, arrays, outs)):
        if not arr["finite"]:
            summaries.append(None)
            continue
        rec = Recorder(sc)
        rec.t[:], rec.p[:], rec.v[:], rec.u[:] = arr["t"], arr["p"], arr["v"], arr["u"]
        rec.seen[:] = True
        extra = {"engine": "batch", "batch_size": batch.B, "wall_time": wall / batch.B,
                 "ticks_per_second": sc.ticks * batch.B / wall if wall > 0 else None,
                 "links": batch.stats(b),
                 "monitor": safety.check_trajectory(sc.parent, sc.cfg["controller"]["r"],
                                                    arr["t"], arr["p"]).live()}
        summaries.append(rec.finish(out, extra))
    return summaries


class BatchEngine(Engine):
    """Runs sharing a group_key run as one Batch; the others, and a run that stopped being
    finite, go to the reference engine (through the registry), which runs them alone."""

    name = "batch"
    summary = ("runs that differ only in seed, links and noise share one vectorized "
               "simulation (the same results as inprocess)")
    capabilities = Capabilities(frozenset({"lockstep"}))

    def _run(self, cfg: dict, out: Path, options: RunOptions) -> Outcome:
        return self._many([cfg], [out], options)[0]

    def share_key(self, cfg: dict) -> str | None:
        return group_key(cfg)

    def run_many(self, cfgs: list[dict], outs: list[Path],
                 options: RunOptions = RunOptions()) -> list[Outcome]:
        for cfg, out in zip(cfgs, outs):
            self.check(cfg, options)
            prepare(out, cfg)
        return self._many(cfgs, outs, options)

    def _many(self, cfgs: list[dict], outs: list[Path], options: RunOptions) -> list[Outcome]:
        from swarm import engines

        groups: dict[str, list[int]] = {}
        alone: list[int] = []
        for j, cfg in enumerate(cfgs):
            key = group_key(cfg)
            (alone if key is None else groups.setdefault(key, [])).append(j)
        done: dict[int, Outcome] = {}
        for members in groups.values():
            summaries = run([cfgs[j] for j in members], [outs[j] for j in members])
            for j, summary in zip(members, summaries):
                if summary is None:  # it diverged: the reference says where
                    alone.append(j)
                else:
                    done[j] = Outcome(summary)
        reference = engines.get(engines.REFERENCE)
        for j in sorted(alone):
            done[j] = reference.run(cfgs[j], outs[j], options)
        return [done[j] for j in range(len(cfgs))]


ENGINE = BatchEngine()
