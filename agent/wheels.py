"""Wheel forces from the translational force and torque (Eq. 2-3), within the motor limit."""

from __future__ import annotations

import numpy as np

from .potential import FloatArray


def wheel_forces(u: FloatArray, tau: FloatArray, wheel_base: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Eq. 2-3: f1 = (u + tau/L)/2, f2 = (u - tau/L)/2."""
    t = tau / wheel_base
    return 0.5 * (u + t), 0.5 * (u - t)


def clip_wheels(f1: FloatArray, f2: FloatArray, limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Clip each wheel force to +-limit independently."""
    low = -limit
    return np.minimum(np.maximum(f1, low), limit), np.minimum(np.maximum(f2, low), limit)  # = np.clip, no wrapper


def translation_first(u: FloatArray, tau: FloatArray, wheel_base: FloatArray,
                      limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Limit (u, tau) so both wheels stay within +-limit, giving u precedence over tau.

    u is kept whole while |u| <= 2 limit and tau gets the remaining authority
    |tau| <= L (2 limit - |u|). The translational law, which carries the damping k_v v and
    the Lyapunov decrease of W_trans, then survives saturation; only turning slows down.
    """
    twice = 2.0 * limit
    u_c = np.minimum(np.maximum(u, -twice), twice)  # = np.clip, without its wrapper
    room = wheel_base * (twice - np.abs(u_c))
    return u_c, np.minimum(np.maximum(tau, -room), room)


def command(u: FloatArray, tau: FloatArray, wheel_base: FloatArray, limit: FloatArray,
            mode: str) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Wheel forces for (u, tau) within the limit, by ``mode`` ("translation_first" or "clip").

    Returns f1, f2 and a flag per robot saying whether the limit changed the command.
    """
    f1, f2 = wheel_forces(u, tau, wheel_base)
    saturated = (np.abs(f1) > limit) | (np.abs(f2) > limit)
    if mode == "clip":
        f1, f2 = clip_wheels(f1, f2, limit)
    else:
        f1, f2 = wheel_forces(*translation_first(u, tau, wheel_base, limit), wheel_base)
        # Rounding in the mapping may leave a wheel an ulp above the limit.
        f1, f2 = clip_wheels(f1, f2, limit)
    return f1, f2, saturated
