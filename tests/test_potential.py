"""The forces are the negative gradient of the potentials, and obstacle forces are one-sided."""

from __future__ import annotations

import numpy as np
import pytest

from formation.agent.controller import ControllerConfig, synthesized_force
from formation.agent.perception import PerceptionBatch
from formation.agent.potential import edge_forces, edge_potentials, log_cosh
from formation.plant.sensing import sense

from conftest import make_scenario


def test_log_cosh_is_stable_and_exact() -> None:
    q = np.array([-800.0, -3.0, -1e-8, 0.0, 0.5, 3.0, 800.0])
    expected = np.where(np.abs(q) < 20, np.log(np.cosh(np.clip(q, -20, 20))), np.abs(q) - np.log(2))
    assert np.allclose(log_cosh(q), expected, rtol=1e-12, atol=1e-15)
    assert np.all(np.isfinite(log_cosh(q)))


@pytest.mark.parametrize("one_sided", [False, True])
def test_edge_force_is_negative_gradient(one_sided: bool) -> None:
    rng = np.random.default_rng(1)
    owner = rng.uniform(-2, 2, size=(200, 2))
    point = rng.uniform(-2, 2, size=(200, 2))
    d = rng.uniform(0.2, 2.0, size=200)
    K = rng.uniform(0.1, 3.0, size=200)
    h = 1e-6
    grad = np.zeros_like(owner)
    for axis in range(2):
        step = np.zeros(2)
        step[axis] = h
        up = edge_potentials(point - (owner + step), d, K, one_sided)
        down = edge_potentials(point - (owner - step), d, K, one_sided)
        grad[:, axis] = (up - down) / (2 * h)
    assert np.allclose(edge_forces(point - owner, d, K, one_sided), -grad, atol=1e-7)


def test_force_attracts_when_far_and_repels_when_near() -> None:
    K, d = np.array([1.0, 1.0]), np.array([1.0, 1.0])
    diff = np.array([[2.0, 0.0], [0.5, 0.0]])  # neighbour at +x, too far / too near
    f = edge_forces(diff, d, K)
    assert f[0, 0] > 0 and f[1, 0] < 0


def test_obstacle_force_zero_outside_d_safe_and_repulsive_inside() -> None:
    d_safe, K = np.full(3, 0.7), np.full(3, 2.0)
    diff = np.array([[0.71, 0.0], [3.0, 0.0], [0.3, 0.0]])  # projection point at +x
    f = edge_forces(diff, d_safe, K, one_sided=True)
    assert np.all(f[:2] == 0.0)
    assert f[2, 0] < 0 and f[2, 1] == 0.0
    assert np.all(edge_potentials(diff[:2], d_safe[:2], K[:2], one_sided=True) == 0.0)


def _total_potential(cfg: ControllerConfig, p: PerceptionBatch, row: int, r: np.ndarray) -> float:
    """U_i of robot ``row`` if it were at ``r``, with what it perceives held fixed."""
    nb = p.nb_owner == row
    U = edge_potentials(p.nb_pos[nb] - r, cfg.d[row, p.nb_robot[nb]], cfg.K[row, p.nb_robot[nb]]).sum()
    U += edge_potentials((cfg.target[row] - r)[None], np.zeros(1), cfg.K_target[row : row + 1]).sum()
    return float(U)


def test_synthesized_force_is_negative_gradient_of_robot_potential() -> None:
    sc = make_scenario("flocking")
    cfg = ControllerConfig.from_scenario(sc)
    state = np.zeros((sc.n, 5))
    state[:, :3] = sc.initial_poses()
    p = sense(state, sc.sensing.radius, np.zeros((0, 2)), np.zeros(0))
    F = synthesized_force(cfg, p)
    h = 1e-6
    for row in range(sc.n):
        r = state[row, :2]
        grad = [(_total_potential(cfg, p, row, r + e) - _total_potential(cfg, p, row, r - e)) / (2 * h)
                for e in (np.array([h, 0.0]), np.array([0.0, h]))]
        assert np.allclose(F[row], -np.array(grad), atol=1e-7), row
    assert cfg.K_target[0] > 0 and np.all(cfg.K_target[1:] == 0)


def test_obstacle_projection_force_is_gradient_of_clearance_potential() -> None:
    """With the projection recomputed from the moved robot, F_obs = -grad V_obs."""
    center, R = np.array([0.0, 0.0]), 1.0
    r = np.array([1.4, 0.3])
    d_safe, K = np.array([0.7]), np.array([2.0])

    def V(pos: np.ndarray) -> float:
        proj = center + R * (pos - center) / np.linalg.norm(pos - center)
        return float(edge_potentials((proj - pos)[None], d_safe, K, one_sided=True)[0])

    proj = center + R * (r - center) / np.linalg.norm(r - center)
    f = edge_forces((proj - r)[None], d_safe, K, one_sided=True)[0]
    h = 1e-6
    grad = np.array([(V(r + e) - V(r - e)) / (2 * h) for e in (np.array([h, 0]), np.array([0, h]))])
    assert np.linalg.norm(f) > 0.1
    assert np.allclose(f, -grad, atol=1e-7)
