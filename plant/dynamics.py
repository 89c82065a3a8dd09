"""Robot dynamics (Eq. 1) driven by wheel forces held constant over a step."""

from __future__ import annotations

import numpy as np

from ..agent import controller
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
         inertia: FloatArray, wheel_base: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Advance every robot by ``dt`` with its wheel forces held (classical RK4, zero-order hold).

    v, omega and theta are polynomial in time under held forces, so RK4 is exact for them;
    only the position integral carries (fourth-order) error. The stages are those of
    ``k_s = derivative(state + c_s k_{s-1})``; only theta, v and omega of a stage state enter
    Eq. 1, and dv/dt, domega/dt are the same in every stage, so x and y of the stage states
    are never formed. The arithmetic is plant.kernel's ``rk4``, compiled (agent.compiled),
    one robot at a time with no temporaries: the bits of the numpy form it replaced. Into ``out``
    (an (N, 5) array, not ``state``) where given.
    """
    n = len(state)
    state = np.ascontiguousarray(state)  # the kernel's arrays are C-contiguous (plant.kernel): else a copy
    into = np.empty_like(state) if out is None or not out.flags.c_contiguous else out
    (controller._kernel or controller.load_kernel()).rk4(
        state, _per_robot(f1, n), _per_robot(f2, n), float(dt), _per_robot(mass, n), _per_robot(inertia, n),
        _per_robot(wheel_base, n), into)
    if out is None:
        return into
    if into is not out:
        out[...] = into
    return out


def _per_robot(x: FloatArray, n: int) -> FloatArray:
    """``x`` as n contiguous float64 values (itself where it is that already)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,) and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), (n,)))
