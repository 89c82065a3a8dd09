"""Wheel forces from the translational force and torque (Eq. 2-3), within the motor limit.

Both wheels of a batch are computed as one (2, B) array, rows f1 and f2, so that each step
of the mapping and of the clipping is one numpy call for both (the per-call overhead is
what a batch of one robot pays); the arithmetic per wheel is that of the formulas. Arrays
of one element per robot are never changed in place: for a batch of one, numpy's in-place
call costs twice a plain one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .potential import FloatArray

_HALF = np.array(0.5)  # a 0-d array operand: no conversion of a Python float at every call


@dataclass(frozen=True, slots=True)
class WheelLimits:
    """A batch's wheel base and force limit and the bounds derived from them, computed once."""

    wheel_base: FloatArray    # (B,)
    limit: FloatArray         # (B,)
    twice: FloatArray         # 2 limit: the largest |u|
    neg_twice: FloatArray
    high: FloatArray          # (2, B): limit of both wheels
    low: FloatArray           # (2, B): -limit

    @classmethod
    def of(cls, wheel_base: FloatArray, limit: FloatArray) -> "WheelLimits":
        """The bounds of wheel base ``wheel_base`` and force limit ``limit`` (B,)."""
        twice = 2.0 * limit
        high = np.stack((limit, limit))
        return cls(wheel_base, limit, twice, -twice, high, -high)


def _pair(u: FloatArray, tau: FloatArray, wheel_base: FloatArray) -> FloatArray:
    """Eq. 2-3 as one (2, B) array: f1 = (u + tau/L)/2, f2 = (u - tau/L)/2."""
    t = tau / wheel_base
    f = np.empty((2, len(t)))
    np.add(u, t, f[0])
    np.subtract(u, t, f[1])
    f *= _HALF
    return f


def _clip(f: FloatArray, low: FloatArray, high: FloatArray) -> FloatArray:
    """``f`` clipped to [low, high] in place (= np.clip, without its wrapper)."""
    np.maximum(f, low, out=f)
    return np.minimum(f, high, out=f)


def wheel_forces(u: FloatArray, tau: FloatArray, wheel_base: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Eq. 2-3: f1 = (u + tau/L)/2, f2 = (u - tau/L)/2."""
    f = _pair(u, tau, wheel_base)
    return f[0], f[1]


def clip_wheels(f1: FloatArray, f2: FloatArray, limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Clip each wheel force to +-limit independently."""
    f = _clip(np.stack((f1, f2)), -limit, limit)
    return f[0], f[1]


def _translation_first(u: FloatArray, tau: FloatArray, w: WheelLimits) -> tuple[FloatArray, FloatArray]:
    u_c = np.minimum(np.maximum(u, w.neg_twice), w.twice)  # = np.clip, without its wrapper
    room = w.wheel_base * (w.twice - np.abs(u_c))
    return u_c, np.minimum(np.maximum(tau, -room), room)


def translation_first(u: FloatArray, tau: FloatArray, wheel_base: FloatArray,
                      limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Limit (u, tau) so both wheels stay within +-limit, giving u precedence over tau.

    u is kept whole while |u| <= 2 limit and tau gets the remaining authority
    |tau| <= L (2 limit - |u|). The translational law, which carries the damping k_v v and
    the Lyapunov decrease of W_trans, then survives saturation; only turning slows down.
    """
    return _translation_first(u, tau, WheelLimits.of(wheel_base, limit))


def command_within(u: FloatArray, tau: FloatArray, w: WheelLimits,
                   mode: str) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """:func:`command` with the bounds computed beforehand (agent.controller keeps them per configuration)."""
    f = _pair(u, tau, w.wheel_base)
    over = np.abs(f) > w.high
    saturated = over[0] | over[1]
    if mode != "clip":
        f = _pair(*_translation_first(u, tau, w), w.wheel_base)
        # Rounding in the mapping may leave a wheel an ulp above the limit: clipped as in "clip".
    _clip(f, w.low, w.high)
    return f[0], f[1], saturated


def command(u: FloatArray, tau: FloatArray, wheel_base: FloatArray, limit: FloatArray,
            mode: str) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """Wheel forces for (u, tau) within the limit, by ``mode`` ("translation_first" or "clip").

    Returns f1, f2 and a flag per robot saying whether the limit changed the command.
    """
    return command_within(u, tau, WheelLimits.of(wheel_base, limit), mode)
