"""Artificial potentials of the paper (Eq. 6-10, Sec. IV) and the forces they exert.

Every interaction is an *edge*: an owner robot at ``r`` and a point ``p`` it perceives
(a neighbour, the leader's target, or its projection onto an obstacle) with a desired
distance ``d`` and a gain ``K``. With ``q = |p - r| - d`` the potential is
``V = K ln cosh(q)`` and the force on the owner is its negative gradient
``f = K tanh(q) (p - r)/|p - r|`` (NOTES.md: the paper's "gradient" is the negative one).
Obstacle edges are one-sided: ``q`` is replaced by ``min(q, 0)`` so they only repel.

These numpy functions are the formulas for analysis (energy, Lyapunov functions, tests);
the controller's forces are summed per owner in agent.kernel, in the order of the edges,
which callers pass sorted by (owner, neighbour) so that a batch of N robots and N batches
of one robot sum in the same order and give the same bits.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

_LOG2 = float(np.log(2.0))
_ZERO = np.array(0.0)  # a 0-d array operand: no conversion of a Python float at every call
_ONE = np.array(1.0)


def log_cosh(q: FloatArray) -> FloatArray:
    """ln(cosh(q)) without overflow for large |q|."""
    a = np.abs(q)
    return a + np.log1p(np.exp(-2.0 * a)) - _LOG2


def norm(v: FloatArray) -> FloatArray:
    """Length of each row of ``v`` (K, 2): ``sqrt(x*x + y*y)``.

    Not ``np.hypot``, which is six times slower here (over 100,000 edges: 1.6 ms against
    0.25 ms); lengths in metres and newtons are far from where x*x overflows.
    """
    x, y = v[:, 0], v[:, 1]
    out = x * x
    yy = y * y
    out += yy  # one step in place: over many edges a third array costs more than numpy's in-place overhead
    return np.sqrt(out, out=yy)


def _error(dist: FloatArray, d: FloatArray, one_sided: bool, out: FloatArray | None = None) -> FloatArray:
    if not one_sided:
        return np.subtract(dist, d, out)
    return np.minimum(np.subtract(dist, d), _ZERO, out=out)


def edge_error(diff: FloatArray, d: FloatArray, one_sided: bool = False) -> tuple[FloatArray, FloatArray]:
    """Distance ``|diff|`` and distance error ``q`` (clipped at 0 from above if one-sided)."""
    dist = norm(diff)
    return dist, _error(dist, d, one_sided)


def force_scale(diff: FloatArray, d: FloatArray, K: FloatArray, one_sided: bool = False) -> FloatArray:
    """Per edge, the factor ``K tanh(q) / |diff|`` that makes ``diff`` its force; 0 for coincident points."""
    dist = norm(diff)
    scale = np.tanh(_error(dist, d, one_sided))
    scale *= K
    return _over_distance(scale, dist)


def _over_distance(scale: FloatArray, dist: FloatArray) -> FloatArray:
    """``scale / dist`` (in place where no distance is 0), 0 where it is 0 (or NaN)."""
    nonzero = dist > _ZERO
    if np.count_nonzero(nonzero) == len(dist):
        scale /= dist
        return scale
    return np.where(nonzero, scale / np.where(nonzero, dist, _ONE), _ZERO)


def edge_forces(diff: FloatArray, d: FloatArray, K: FloatArray, one_sided: bool = False) -> FloatArray:
    """Force on each edge's owner, shape (E, 2); zero for coincident points (no direction)."""
    return diff * force_scale(diff, d, K, one_sided)[:, None]


def edge_potentials(diff: FloatArray, d: FloatArray, K: FloatArray, one_sided: bool = False) -> FloatArray:
    """Potential energy of each edge, shape (E,)."""
    _, q = edge_error(diff, d, one_sided)
    return K * log_cosh(q)
