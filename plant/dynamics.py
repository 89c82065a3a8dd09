"""Robot dynamics (Eq. 1) driven by wheel forces held constant over a step."""

from __future__ import annotations

import functools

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

    The stages are those of ``k_s = derivative(state + c_s k_{s-1})``: only theta, v and
    omega of a stage state enter Eq. 1, and dv/dt, domega/dt are the same in every stage,
    so x and y of the stage states are never formed. Each stage's numbers are rows of one
    array, so that one numpy call does a step of every stage, column or both wheels at
    once: the same operations on the same numbers in the same order (the same bits as the
    (N, 5) form) in about 25 calls instead of 70, in one (4, 7, N) array and the result.
    """
    u, tau = body_forces(f1, f2, wheel_base)
    n = len(state)
    half, full, two, sixth = _constants(dt)
    # b[s], stage s: theta, v, omega of its state, then its d/dt of theta (omega), v (a), omega (alpha), x, y
    b = np.empty((4, 7, n))
    y1 = b[0, :3]
    y1[...] = state[:, 2:].T
    np.divide(u, mass, out=b[0, 3])
    np.divide(tau, inertia, out=b[0, 4])
    b[1:, 3:5] = b[0, 3:5]
    for s, c in ((1, half), (2, half), (3, full)):
        y = b[s, :3]
        np.multiply(c, b[s - 1, 2:5], out=y)  # c_s k_{s-1} ...
        np.add(y1, y, out=y)                  # ... + the state: the stage state
    np.cos(b[:, 0], out=b[:, 5])
    np.sin(b[:, 0], out=b[:, 6])
    np.multiply(b[:, 1:2], b[:, 5:7], out=b[:, 5:7])  # v_s cos(theta_s), v_s sin(theta_s)
    k = b[:, 2:]                              # k[s]: d/dt of theta, v, omega, x, y in stage s
    k[1:3] *= two
    acc = k[0]                                # k1 + 2 k2 + 2 k3 + k4, left to right, in stage 1's rows
    acc += k[1]
    acc += k[2]
    acc += k[3]
    acc *= sixth
    b[0, :2] = b[0, 5:]                       # b[0, :5]: the increments of x, y, theta, v, omega
    out = np.empty_like(state)
    np.add(state.T, b[0, :5], out=out.T)
    return out


@functools.lru_cache(maxsize=8)
def _constants(dt: float) -> tuple[FloatArray, ...]:
    """dt / 2, dt, 2 and dt / 6 as read-only 0-d arrays (a Python float costs numpy a conversion per call)."""
    out = tuple(np.array(x) for x in (0.5 * dt, dt, 2.0, dt / 6.0))
    for x in out:
        x.flags.writeable = False
    return out
