"""controller.predict = "model" (agents/predict.py): the measurement carried forward by the
double-integrator model over the commands the agent sent.

* Exact (to rounding) against the world's own integration when the model's inputs are the true
  ones: any measurement age, command delay and control period.
* One agent and a batch of runs give the same bits; memory stays bounded; a window older than
  the memory takes the oldest command remembered.
* Zero latency: a run with it equals the run without it, bit for bit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.predict import InputHistory, expected_delay, parameters
from swarm import config
from swarm.engines import inprocess
from world import dynamics

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "configs" / "paper.toml"
DT = 0.001


def world_run(delay_ticks: int, period: int, ticks: int, seed: int = 0):
    """A double integrator driven by random commands that act ``delay_ticks`` after they are
    sent, as the world applies them; returns (p, v per tick, commands by tick)."""
    rng = np.random.default_rng(seed)
    p, v = np.zeros(3), np.array([0.3, -0.1, 0.0])
    cmds: dict[int, np.ndarray] = {}
    ps, vs = [], []
    applied = np.zeros(3)
    for k in range(ticks):
        ps.append(p)
        vs.append(v)
        if k % period == 0:
            cmds[k] = rng.normal(size=3) * 5
        due = k - delay_ticks
        if due >= 0 and due % period == 0:
            applied = cmds[due]
        p, v = dynamics.step(p, v, applied, DT)
    return ps, vs, cmds


@pytest.mark.parametrize("delay_ticks, period, age", [(0, 1, 30), (7, 1, 0), (7, 2, 40),
                                                      (25, 3, 96)])
def test_exact_against_the_world(delay_ticks, period, age):
    ps, vs, cmds = world_run(delay_ticks, period, 500)
    k = 300
    h = InputHistory((), delay_ticks * DT, 200)
    for c in sorted(cmds):
        if c < k:
            h.record(c * DT, cmds[c])
    e, nu = h.predict(ps[k - age], vs[k - age], (k - age) * DT, k * DT, np.zeros(3))
    assert np.max(np.abs(e - ps[k + delay_ticks])) < 1e-12
    assert np.max(np.abs(nu - vs[k + delay_ticks])) < 1e-12


def test_neighbour_input_is_held_over_the_window():
    h = InputHistory((), 0.0, 10)
    u_nb = np.array([1.0, 0.0, -2.0])
    e, nu = h.predict(np.zeros(3), np.zeros(3), 0.0, 0.1, u_nb)
    assert np.allclose(e, -0.5 * u_nb * 0.01) and np.allclose(nu, -u_nb * 0.1)


def test_empty_window_is_returned_as_it_came():
    h = InputHistory((), 0.0, 10)
    h.record(0.0, np.ones(3))
    e, nu = np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0])
    got = h.predict(e, nu, 0.005, 0.005, np.ones(3))
    assert got[0] is e and got[1] is nu


def test_batch_rows_equal_single_agents():
    """(B,) runs in one history, each its own capacity, against B single histories."""
    rng = np.random.default_rng(3)
    caps = [5, 40, 12]
    batch = InputHistory((3,), 0.004, np.array(caps))
    singles = [InputHistory((), 0.004, c) for c in caps]
    for k in range(400):
        u = rng.normal(size=(3, 3))
        batch.record(k * DT, u)
        for b, s in enumerate(singles):
            s.record(k * DT, u[b])
        if k % 37 == 0:
            e, nu = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
            ages = np.array([3, 30, 90])
            t_m = (k - ages) * DT
            got = batch.predict(e, nu, t_m, k * DT, np.zeros(3))
            for b, s in enumerate(singles):
                want = s.predict(e[b], nu[b], t_m[b], k * DT, np.zeros(3))
                assert np.array_equal(got[0][b], want[0]) and np.array_equal(got[1][b], want[1])


def test_memory_is_bounded_and_old_windows_use_the_oldest_command():
    h = InputHistory((), 0.0, 10)
    size = len(h.starts)
    for k in range(1000):
        h.record(k * DT, np.full(3, float(k)))
    assert len(h.starts) == size == 21 and h.n <= size
    # a window of 500 ticks reaches before the 10 commands remembered (990..999): the oldest
    # remembered, 990, stands for the input before it
    _, nu = h.predict(np.zeros(3), np.zeros(3), 500 * DT, 1000 * DT, np.zeros(3))
    want = 990.0 * (990 - 500) * DT + sum(range(990, 1000)) * DT
    assert np.allclose(nu, want, rtol=1e-12)


def test_parameters_from_the_config():
    cfg = config.load(PAPER, ["links.command.latency=0.0101", "links.command.jitter=0.004",
                              "links.sense.latency=0.1"])
    delay, cap = parameters(cfg, 2)
    assert delay == pytest.approx(0.013)  # 10.1 ms + 2 ms mean jitter, up to whole ticks
    assert cap == 113 + 66
    assert expected_delay(cfg["links"]["command"], None) == pytest.approx(0.0121)


def test_a_window_longer_than_the_run_remembers_no_more_than_the_run_sends():
    """An hour of latency at a 1 us step asked for 3.6e9 commands (MemoryError): a run of
    0.005 s sends 5001."""
    cfg = config.load(PAPER, ["run.duration=0.005", "run.dt=1e-6", "links.sense.latency=3600",
                              "links.command.latency=3600"])
    delay, cap = parameters(cfg, 2)
    assert delay == pytest.approx(3600.0)
    assert cap == 5001 + 66


@pytest.mark.slow
def test_zero_latency_changes_nothing(tmp_path):
    """Perfect links: every window is empty, so the run is the one without prediction, bit
    for bit (the C backend and the reference alike)."""
    outs = []
    for predict in ("none", "model"):
        out = tmp_path / predict
        out.mkdir()
        inprocess.run(config.load(PAPER, ["run.duration=1.0", "controller.a_max=20",
                                          f"controller.predict={predict}"]), out)
        outs.append(np.load(out / "trajectory.npz"))
    for key in ("p", "v", "u"):
        assert np.array_equal(outs[0][key], outs[1][key]), key


@pytest.mark.slow
def test_prediction_helps_at_100ms(tmp_path):
    """The point of it: at 100 ms of sense latency with a_max = 20, divergent flow alone
    collides on configs/paper.toml within 2.5 s; with the model it does not."""
    got = {}
    for predict in ("none", "model"):
        out = tmp_path / predict
        out.mkdir()
        got[predict] = inprocess.run(config.load(PAPER, [
            "run.duration=2.5", "controller.a_max=20", "links.sense.latency=0.1",
            f"controller.predict={predict}"]), out)
    assert got["none"]["collided"] and not got["model"]["collided"]


def test_realtime_uses_the_time_stamps():
    """In realtime the window runs from the measurement's time stamp to the run time now (plus
    the command delay), not from ticks; the command sent then counts from when it acts."""
    from agents import control
    from agents.agent import Agent
    from swarm.scenario import Scenario
    from swarm.wire.messages import Sense

    cfg = config.load(PAPER, ["run.mode=realtime", "controller.predict=model",
                              "links.sense.latency=0.05", "controller.a_max=20"])
    agent = Agent(Scenario.from_config(cfg), 1, realtime=True)
    e, nu = np.array([-1.0, 0.05, 0.0]), np.array([0.2, 0.0, 0.0])
    agent.push_sense(Sense(2, 0, 0, 0.0, e, nu))
    cmd, _ = agent.act_realtime(0.0801)

    def law(e_hat, nu_hat):
        return control.follower_input(e_hat, nu_hat, np.array([1.0, 0.0, 0.0]), None, None,
                                      np.zeros(3), 10.0, 7.0, 7.0, 1.0, 0.3, 1e-6, 20.0)[0]

    assert np.array_equal(cmd.u, law(e + nu * 0.0801, nu))  # nothing sent before: u = 0
    u1 = np.asarray(cmd.u)
    e2, nu2 = np.array([-0.99, 0.05, 0.0]), np.array([0.25, 0.0, 0.0])
    agent.push_sense(Sense(2, 61, 61, 0.0613, e2, nu2))  # stamped 61.3 ms (jitter)
    cmd2, _ = agent.act_realtime(0.1132)
    tau, after = 0.1132 - 0.0613, 0.1132 - 0.0801  # u1 acts over the last `after` seconds
    e_hat = e2 + nu2 * tau + u1 * after ** 2 / 2
    assert np.allclose(cmd2.u, law(e_hat, nu2 + u1 * after), rtol=0, atol=1e-9)
