"""The controller is decentralized: each robot's output depends on its own perception only."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from formation.agent.controller import (FLAGS, MEMORY, OUTPUTS, ControllerConfig, ControllerState, control_step,
                                        estimate_heading, wrap_angle)
from formation.plant.world import World

from conftest import make_scenario


def _fields(out) -> list[np.ndarray]:
    return [out.force, out.phi, out.dphi, out.ddphi, out.e, out.u, out.tau, out.f1, out.f2]


def test_batch_of_n_equals_n_batches_of_one_bit_for_bit() -> None:
    """What ``formation sim`` computes for all robots at once, one agent computes alone."""
    sc = make_scenario("obstacle")
    world = World(sc)
    cfg_all = ControllerConfig.from_scenario(sc)
    mem_all = ControllerState.initial(sc.n)
    singles = [(ControllerConfig.from_scenario(sc, [i]), ControllerState.initial(1)) for i in range(sc.n)]
    for _ in range(400):
        p = world.sense()
        out, mem_all = control_step(cfg_all, mem_all, p)
        for i, (cfg, mem) in enumerate(singles):
            one, mem = control_step(cfg, mem, p.select(i))
            singles[i] = (cfg, mem)
            for a, b in zip(_fields(out), _fields(one)):
                assert np.array_equal(a[i], b[0]), i
        world.advance(*world.apply_commands(out.f1, out.f2))


def test_robot_out_of_range_has_no_influence() -> None:
    sc = make_scenario("formation", sensing={"radius": 2.0})
    world = World(sc)
    p = world.sense()
    far = [j for j in range(1, sc.n) if j not in p.select(0).nb_robot.tolist()]
    assert far, "test needs a robot out of robot 1's range"
    out, _ = control_step(ControllerConfig.from_scenario(sc, [0]), ControllerState.initial(1), p.select(0))
    world.state[far[0], :2] += 0.3  # still out of range of robot 1
    p2 = world.sense()
    assert far[0] not in p2.select(0).nb_robot.tolist()
    out2, _ = control_step(ControllerConfig.from_scenario(sc, [0]), ControllerState.initial(1), p2.select(0))
    assert np.array_equal(out.f1, out2.f1) and np.array_equal(out.f2, out2.f2)


def test_wrap_angle_range() -> None:
    a = np.linspace(-20, 20, 1001)
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert wrap_angle(np.array([-np.pi]))[0] == np.pi


def test_phi_is_held_when_force_vanishes_and_derivatives_restart() -> None:
    sc = make_scenario("formation")
    cfg = ControllerConfig.from_scenario(sc, [0])
    mem = ControllerState.initial(1)
    theta = np.array([0.4])
    phi, held, dphi, _, mem = estimate_heading(cfg, mem, np.array([[0.0, 0.0]]), theta)
    assert held[0] and phi[0] == 0.4 and dphi[0] == 0.0      # nothing known: keep the heading
    phi, held, dphi, _, mem = estimate_heading(cfg, mem, np.array([[0.0, 1.0]]), theta)
    assert not held[0] and np.isclose(phi[0], np.pi / 2) and dphi[0] == 0.0  # restart: no spike
    phi, held, dphi, _, mem = estimate_heading(cfg, mem, np.array([[-0.01, 1.0]]), theta)
    assert 0 < dphi[0] <= cfg.dphi_limit[0]
    phi2, held, dphi, ddphi, mem = estimate_heading(cfg, mem, np.array([[1e-5, -1e-5]]), theta)
    assert held[0] and phi2[0] == phi[0] and dphi[0] == 0.0 and ddphi[0] == 0.0


def test_controller_uses_eq13_and_eq14() -> None:
    """With ddphi off and no derivative history, u and tau are exactly Eq. 13-14."""
    sc = make_scenario("formation", robot={"force_limit": 1e6, "inertia": 2.5})
    world = World(sc)
    world.state[:, 3] = 0.3
    world.state[:, 4] = -0.1
    p = world.sense()
    out, _ = control_step(ControllerConfig.from_scenario(sc), ControllerState.initial(sc.n), p)
    th = world.state[:, 2]
    u = out.force[:, 0] * np.cos(th) + out.force[:, 1] * np.sin(th) - sc.gains.k_v * 0.3
    e = wrap_angle(th - np.arctan2(out.force[:, 1], out.force[:, 0]))
    tau = 2.5 * (-sc.gains.k_p * e - sc.gains.k_d * (-0.1 - 0.0))
    assert np.allclose(out.u, u) and np.allclose(out.e, e) and np.allclose(out.tau, tau)
    L = sc.robot.wheel_base
    assert np.allclose(out.f1, (u + tau / L) / 2) and np.allclose(out.f2, (u - tau / L) / 2)


@settings(max_examples=100, deadline=None)
@given(data=st.data(), b=st.integers(1, 12), n=st.integers(0, 80))
def test_the_kernels_force_sums_are_numpys_in_edge_order_for_owners_in_any_order(kernel, data, b: int,
                                                                                  n: int) -> None:
    """agent.kernel.control's F: each edge's K tanh(q) diff / |diff| (0 where |diff| = 0) summed per owner in edge
    order from +0, as numpy.bincount sums them, also where an owner's edges do not follow one another (the kernel
    keeps a sum in a register while they do)."""
    owner = np.array(data.draw(st.lists(st.integers(0, b - 1), min_size=n, max_size=n)), dtype=np.intp)
    real = st.floats(-1e3, 1e3)
    diff = data.draw(hnp.arrays(np.float64, (n, 2), elements=real))
    if n and data.draw(st.booleans()):
        diff[: n // 3] = 0.0  # coincident points
    K, t = (data.draw(hnp.arrays(np.float64, n, elements=real)) for _ in range(2))
    dist = np.hypot(diff[:, 0], diff[:, 1])
    with np.errstate(over="ignore", invalid="ignore"):  # the kernel's quotients overflow as numpy's do
        s = np.where(dist > 0.0, t * K / np.where(dist > 0.0, dist, 1.0), 0.0)
        want = np.stack([np.bincount(owner, diff[:, c] * s, minlength=b) for c in range(2)], axis=1)
    state, none, gains = np.zeros((b, 5)), np.zeros(0, dtype=np.intp), np.ones((26, b))
    force, out, flags = np.empty((b, 2)), np.empty((OUTPUTS, b)), np.empty((FLAGS, b), dtype=bool)
    mem, tracking = np.zeros((MEMORY, b)), np.zeros(b, dtype=bool)
    kernel.control(state, owner, K, none, np.zeros(0), none, np.zeros(0), np.ascontiguousarray(diff), dist, t, mem,
                   tracking, gains, False, False, False, False, 0.005, force, out, flags)
    assert force.tobytes() == want.tobytes()
