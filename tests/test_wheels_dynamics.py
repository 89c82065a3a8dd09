"""Wheel-force mapping (Eq. 2-3), the motor limit, and the plant integration (Eq. 1)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from formation.agent.wheels import command, translation_first, wheel_forces
from formation.plant import dynamics, motor

reals = st.floats(-50, 50, allow_nan=False)


@given(reals, reals, st.floats(0.05, 2.0))
def test_wheel_mapping_round_trips(u: float, tau: float, L: float) -> None:
    f1, f2 = wheel_forces(np.array([u]), np.array([tau]), np.array([L]))
    u2, tau2 = dynamics.body_forces(f1, f2, np.array([L]))
    assert np.allclose([u2[0], tau2[0]], [u, tau], rtol=1e-12, atol=1e-12)


@given(reals, reals, st.floats(0.05, 2.0), st.floats(0.5, 30.0))
def test_translation_first_respects_limit_and_keeps_u(u: float, tau: float, L: float, limit: float) -> None:
    a = lambda x: np.array([x])  # noqa: E731
    f1, f2, saturated = command(a(u), a(tau), a(L), a(limit), "translation_first")
    assert abs(f1[0]) <= limit and abs(f2[0]) <= limit
    uc, tc = translation_first(a(u), a(tau), a(L), a(limit))
    if abs(u) <= 2 * limit:
        assert uc[0] == u
    if not saturated[0]:
        assert np.allclose([f1[0], f2[0]], [x[0] for x in wheel_forces(a(u), a(tau), a(L))])


def test_clip_mode_clips_each_wheel() -> None:
    f1, f2, sat = command(np.array([30.0]), np.array([0.0]), np.array([0.5]), np.array([10.0]), "clip")
    assert (f1[0], f2[0], sat[0]) == (10.0, 10.0, True)


def test_motor_clips_to_its_limit() -> None:
    f1, f2 = motor.apply(np.array([0.12345, 99.0]), np.array([-0.00049, -99.0]), np.array([20.0, 20.0]))
    assert f1.tolist() == [0.12345, 20.0] and f2.tolist() == [-0.00049, -20.0]


def test_rk4_exact_for_speed_heading_and_matches_fine_integration() -> None:
    state = np.array([[0.0, 0.0, 0.3, 0.5, -0.2]])
    m, J, L = np.array([2.0]), np.array([0.5]), np.array([0.4])
    f1, f2 = np.array([1.5]), np.array([0.5])
    u, tau = dynamics.body_forces(f1, f2, L)
    dt = 0.005
    out = dynamics.step(state, f1, f2, dt, m, J, L)
    assert np.isclose(out[0, 3], 0.5 + u[0] / m[0] * dt, rtol=0, atol=1e-15)
    assert np.isclose(out[0, 4], -0.2 + tau[0] / J[0] * dt, rtol=0, atol=1e-15)
    assert np.isclose(out[0, 2], 0.3 - 0.2 * dt + 0.5 * tau[0] / J[0] * dt**2, rtol=0, atol=1e-15)
    fine = state.copy()
    for _ in range(1000):  # Euler at dt/1000 as an independent reference
        fine = fine + (dt / 1000) * dynamics.derivative(fine, u, tau, m, J)
    assert np.allclose(out[0, :2], fine[0, :2], atol=1e-8)


def test_nonholonomic_no_sideways_motion() -> None:
    state = np.array([[1.0, 2.0, np.pi / 3, 0.7, 0.0]])
    one = np.ones(1)
    out = dynamics.step(state, np.zeros(1), np.zeros(1), 0.01, one, one, one)
    moved = out[0, :2] - state[0, :2]
    heading = np.array([np.cos(np.pi / 3), np.sin(np.pi / 3)])
    assert np.isclose(heading[0] * moved[1] - heading[1] * moved[0], 0.0, atol=1e-15)
    assert np.isclose(moved @ heading, 0.007, rtol=1e-12)
