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

    The stages are those of ``k_s = derivative(state + c_s k_{s-1})``, written per column:
    only theta, v and omega of a stage state enter Eq. 1, and dv/dt, domega/dt are the
    same in every stage, so x and y of the stage states and the repeated columns are never
    formed (the same operations on the same numbers: the same bits as the (N, 5) form).
    """
    u, tau = body_forces(f1, f2, wheel_base)
    theta, v, omega = state[:, 2], state[:, 3], state[:, 4]
    a, alpha = u / mass, tau / inertia          # k[:, 3] and k[:, 4] of every stage
    h = 0.5 * dt
    omega2 = omega + h * alpha                  # omega of stages 2 and 3
    v2 = v + h * a                              # v of stages 2 and 3
    theta2, theta3 = theta + h * omega, theta + h * omega2
    theta4, v4, omega4 = theta + dt * omega2, v + dt * a, omega + dt * alpha
    c = dt / 6.0
    out = np.empty_like(state)
    for col, trig in ((0, np.cos), (1, np.sin)):  # x, y: k = v trig(theta) of each stage
        acc = v * trig(theta)
        acc += 2.0 * (v2 * trig(theta2))
        acc += 2.0 * (v2 * trig(theta3))
        acc += v4 * trig(theta4)
        np.add(state[:, col], c * acc, out=out[:, col])
    np.add(theta, c * (omega + 2.0 * omega2 + 2.0 * omega2 + omega4), out=out[:, 2])
    np.add(v, c * (a + 2.0 * a + 2.0 * a + a), out=out[:, 3])
    np.add(omega, c * (alpha + 2.0 * alpha + 2.0 * alpha + alpha), out=out[:, 4])
    return out
