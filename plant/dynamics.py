"""Robot dynamics (Eq. 1) driven by wheel forces held constant over a step."""

from __future__ import annotations

import numpy as np

from ..agent.potential import FloatArray


def body_forces(f1: FloatArray, f2: FloatArray, wheel_base: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Inverse of Eq. 2-3: translational force u = f1 + f2, torque tau = L (f1 - f2)."""
    return f1 + f2, wheel_base * (f1 - f2)


def derivative(state: FloatArray, u: FloatArray, tau: FloatArray, mass: FloatArray,
               inertia: FloatArray) -> FloatArray:
    """Eq. 1: d/dt [x, y, theta, v, omega] for every robot, shape (N, 5)."""
    theta, v, omega = state[:, 2], state[:, 3], state[:, 4]
    out = np.empty_like(state)  # written column by column: no five temporaries and a stack per call
    np.multiply(v, np.cos(theta), out=out[:, 0])
    np.multiply(v, np.sin(theta), out=out[:, 1])
    out[:, 2] = omega
    np.divide(u, mass, out=out[:, 3])
    np.divide(tau, inertia, out=out[:, 4])
    return out


def step(state: FloatArray, f1: FloatArray, f2: FloatArray, dt: float, mass: FloatArray,
         inertia: FloatArray, wheel_base: FloatArray) -> FloatArray:
    """Advance every robot by ``dt`` with its wheel forces held (classical RK4, zero-order hold).

    v, omega and theta are polynomial in time under held forces, so RK4 is exact for them;
    only the position integral carries (fourth-order) error.
    """
    u, tau = body_forces(f1, f2, wheel_base)
    k1 = derivative(state, u, tau, mass, inertia)
    k2 = derivative(state + 0.5 * dt * k1, u, tau, mass, inertia)
    k3 = derivative(state + 0.5 * dt * k2, u, tau, mass, inertia)
    k4 = derivative(state + dt * k3, u, tau, mass, inertia)
    return state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
