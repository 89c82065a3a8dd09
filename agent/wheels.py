"""Wheel forces from the translational force and torque (Eq. 2-3), within the motor limit.

The arithmetic is agent.kernel's (the control step computes wheel forces there, per
robot); these functions give it to numpy callers, a batch of robots at a time.
"""

from __future__ import annotations

import numpy as np

from .controller import load_kernel
from .potential import FloatArray


def _f(x: FloatArray) -> FloatArray:
    return np.ascontiguousarray(x, dtype=float)


def command(u: FloatArray, tau: FloatArray, wheel_base: FloatArray, limit: FloatArray,
            mode: str) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Wheel forces for (u, tau) within the limit, by ``mode`` ("translation_first" or "clip").

    Returns f1, f2 and a flag per robot saying whether the limit changed the command.
    """
    u, tau, wheel_base, limit = np.broadcast_arrays(_f(u), _f(tau), _f(wheel_base), _f(limit))
    f1, f2, saturated = np.empty(len(u)), np.empty(len(u)), np.empty(len(u), dtype=bool)
    load_kernel().wheels(u, tau, wheel_base, limit, mode != "clip", f1, f2, saturated)  # any layout will do
    return f1, f2, saturated


def wheel_forces(u: FloatArray, tau: FloatArray, wheel_base: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Eq. 2-3: f1 = (u + tau/L)/2, f2 = (u - tau/L)/2 (no limit)."""
    f1, f2, _ = command(u, tau, wheel_base, np.full(np.shape(u), np.inf), "clip")
    return f1, f2


def translation_first(u: FloatArray, tau: FloatArray, wheel_base: FloatArray,
                      limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Limit (u, tau) so both wheels stay within +-limit, giving u precedence over tau.

    u is kept whole while |u| <= 2 limit and tau gets the remaining authority
    |tau| <= L (2 limit - |u|). The translational law, which carries the damping k_v v and
    the Lyapunov decrease of W_trans, then survives saturation; only turning slows down.
    """
    u, tau, wheel_base, limit = np.broadcast_arrays(_f(u), _f(tau), _f(wheel_base), _f(limit))
    u_c, tau_c = np.empty(len(u)), np.empty(len(u))
    load_kernel().translation_first(u, tau, wheel_base, limit, u_c, tau_c)
    return u_c, tau_c
