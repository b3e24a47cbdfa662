"""The leader's reference trajectories and the desired formation: velocity and acceleration are
the derivatives of position (checked by central differences), and the formation follows eq. (6)
along the tree."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.reference import Formation, helix, leader_trajectory, line, rotate, static

H = 1e-5


def _check_derivatives(traj, times) -> None:
    for t in times:
        v_fd = (traj.position(t + H) - traj.position(t - H)) / (2 * H)
        a_fd = (traj.velocity(t + H) - traj.velocity(t - H)) / (2 * H)
        assert np.allclose(traj.velocity(t), v_fd, atol=1e-6), t
        assert np.allclose(traj.acceleration(t), a_fd, atol=1e-5), t


@pytest.mark.parametrize("traj", [
    static([1.0, 2.0, 3.0]),
    line([0.0, 0.0, 1.0], [0.3, -0.2, 0.1]),
    helix([1.0, -1.0, 0.5], 2.0, 0.4, 0.0, 0.3),   # circle
    helix([0.0, 0.0, 0.0], 1.5, -0.7, 0.2, 1.0),   # helix
])
def test_velocity_and_acceleration_are_derivatives(traj) -> None:
    _check_derivatives(traj, [0.0, 0.37, 2.5, 11.0])


def test_trajectories_broadcast_over_time_arrays() -> None:
    t = np.linspace(0, 3, 7)
    for traj in (static([1.0, 0, 0]), line([0, 0, 0], [1.0, 0, 0]), helix([0, 0, 0], 1, 1, 1, 0)):
        for f in (traj.position, traj.velocity, traj.acceleration):
            out = f(t)
            assert out.shape == (7, 3)
            assert np.allclose(out[3], f(float(t[3])))


def test_helix_geometry() -> None:
    traj = helix([1.0, 2.0, 3.0], 2.0, 0.5, 0.25, 0.0)
    for t in (0.0, 1.0, 4.0):
        p = traj.position(t)
        assert np.isclose(np.hypot(p[0] - 1.0, p[1] - 2.0), 2.0)
        assert np.isclose(p[2], 3.0 + 0.25 * t)


def test_leader_trajectory_from_config_table() -> None:
    assert np.allclose(leader_trajectory({"trajectory": "static"}, [1, 2, 3]).position(5.0),
                       [1, 2, 3])
    moving = leader_trajectory({"trajectory": "line", "velocity": [1.0, 0, 0]}, [0, 0, 0])
    assert np.allclose(moving.position(2.0), [2, 0, 0])


def test_rotate_is_rodrigues() -> None:
    assert np.allclose(rotate([0, 0, np.pi / 2], [1.0, 0, 0]), [0, 1, 0])
    assert np.allclose(rotate([0, 0, 0], [1.0, 2.0, 3.0]), [1, 2, 3])
    w = np.array([0.3, -0.2, 0.5])
    x = np.array([1.0, 0.5, -0.3])
    assert np.isclose(np.linalg.norm(rotate(w, x)), np.linalg.norm(x))


def test_formation_positions_follow_the_tree_and_rotate(desired_velocities) -> None:
    parent = (-1, 0, 1, 1)
    c = np.array([0.0, 1.0, 2.0, 0.5])
    g0 = np.array([[0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    omega = np.array([[0, 0, 0], [0, 0, 0.5], [0, 0, 0.5], [0, 0, 0.5]])
    f = Formation(parent, c, g0, omega, static([0.0, 0.0, 0.0]))
    t = 1.3
    p = f.desired_positions(t)
    for i in range(1, 4):
        assert np.allclose(p[i] - p[parent[i]], f.edge(i, t))
        assert np.isclose(np.linalg.norm(f.edge(i, t)), c[i])
    # nu*_i and u*_{e_i} are the derivatives of e*_i; u*_i sums them along the path
    for i in range(1, 4):
        e_fd = (f.edge(i, t + H) - f.edge(i, t - H)) / (2 * H)
        assert np.allclose(f.edge_velocity(i, t), e_fd, atol=1e-6)
        v_fd = (f.edge_velocity(i, t + H) - f.edge_velocity(i, t - H)) / (2 * H)
        assert np.allclose(f.edge_acceleration(i, t), v_fd, atol=1e-5)
    assert np.allclose(f.desired_input(3, t), f.edge_acceleration(1, t) + f.edge_acceleration(3, t))
    v = desired_velocities(f, t)
    v_fd = (f.desired_positions(t + H) - f.desired_positions(t - H)) / (2 * H)
    assert np.allclose(v, v_fd, atol=1e-6)


@pytest.mark.parametrize("leader, constant", [
    (static([1.0, 2.0, 3.0]), True),
    (line([0.0, 0.0, 0.0], [0.5, -1.0, 0.0]), True),
    (helix([0.0, 0.0, 0.0], 1.0, 0.5, 0.1, 0.0), False),
])
def test_constant_input_is_the_same_bits_at_every_time(leader, constant) -> None:
    """Agents evaluate u*_{i-1} once when constant_input says it never changes: it must then
    be the same bits at every t (and a rotating edge on the path makes it change)."""
    parent = (-1, 0, 1, 2)
    c = np.array([0.0, 1.0, 1.0, 1.0])
    g0 = np.array([[0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0]])
    omega = np.array([[0, 0, 0], [0, 0, 0], [0, 0, 0.5], [0, 0, 0]])  # agent 3's edge rotates
    f = Formation(parent, c, g0, omega, leader)
    assert leader.constant_acceleration == constant
    assert [f.constant_input(i) for i in range(4)] == [constant, constant, False, False]
    for i in range(4):
        if f.constant_input(i):
            once = f.desired_input(i, 0.0).tobytes()
            assert all(f.desired_input(i, t).tobytes() == once
                       for t in (0.001, 0.5, 1.7, 20.0, 1234.5))
        else:
            assert len({f.desired_input(i, t).tobytes() for t in (0.1, 0.5, 1.7)}) > 1
