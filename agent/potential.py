"""Artificial potentials of the paper (Eq. 6-10, Sec. IV) and the forces they exert.

Every interaction is an *edge*: an owner robot at ``r`` and a point ``p`` it perceives
(a neighbour, the leader's target, or its projection onto an obstacle) with a desired
distance ``d`` and a gain ``K``. With ``q = |p - r| - d`` the potential is
``V = K ln cosh(q)`` and the force on the owner is its negative gradient
``f = K tanh(q) (p - r)/|p - r|`` (NOTES.md: the paper's "gradient" is the negative one).
Obstacle edges are one-sided: ``q`` is replaced by ``min(q, 0)`` so they only repel.

Forces are accumulated per owner with :func:`numpy.bincount`, which adds the edges in
the order given; callers pass edges sorted by (owner, neighbour) so that a batch of N
robots and N batches of one robot sum in the same order and give the same bits.
"""

from __future__ import annotations

from collections.abc import Sequence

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


EdgeGroup = tuple[int, FloatArray, FloatArray, bool]  # consecutive edges: their count, d, K and one-sidedness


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
    return grouped_force_scale(diff, ((len(diff), d, K, one_sided),))


def grouped_force_scale(diff: FloatArray, groups: Sequence[EdgeGroup]) -> FloatArray:
    """:func:`force_scale` of edges that come in consecutive groups, each with its own d, K and one-sidedness.

    Every edge gets the arithmetic of force_scale; the steps that take no constant of a
    group (the length, tanh, the division) are one call for all groups.
    """
    dist = norm(diff)
    if len(groups) == 1:
        _, d, K, one_sided = groups[0]
        q = _error(dist, d, one_sided)
        scale = np.tanh(q, q)
        scale *= K
        return _over_distance(scale, dist)
    q = np.empty(len(dist))
    start = 0
    for count, d, _, one_sided in groups:
        _error(dist[start : start + count], d, one_sided, q[start : start + count])
        start += count
    scale = np.tanh(q, q)
    start = 0
    for count, _, K, _ in groups:
        part = scale[start : start + count]
        part *= K
        start += count
    return _over_distance(scale, dist)


def _over_distance(scale: FloatArray, dist: FloatArray) -> FloatArray:
    """``scale / dist`` (in place where no distance is 0), 0 where it is 0 (or NaN)."""
    nonzero = dist > _ZERO
    if np.count_nonzero(nonzero) == len(dist):  # the common case, same bits: no masking passes over every edge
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


def accumulate_xy(owner: IntArray, x: FloatArray, y: FloatArray, n_owners: int) -> FloatArray:
    """Sum per-edge components ``x``, ``y`` into per-owner 2-vectors (n_owners, 2), in edge order."""
    out = np.empty((n_owners, 2))
    out[:, 0] = np.bincount(owner, x, n_owners)
    out[:, 1] = np.bincount(owner, y, n_owners)
    return out


def accumulate(owner: IntArray, values: FloatArray, n_owners: int) -> FloatArray:
    """Sum per-edge 2-vectors into per-owner 2-vectors, in edge order."""
    return accumulate_xy(owner, values[:, 0], values[:, 1], n_owners)


def accumulated_forces(owner: IntArray, diff: FloatArray, d: FloatArray, K: FloatArray, n_owners: int,
                       one_sided: bool = False) -> FloatArray:
    """``accumulate(owner, edge_forces(diff, d, K, one_sided), n_owners)``, same bits, no (E, 2) temporary."""
    scale = force_scale(diff, d, K, one_sided)
    return accumulate_xy(owner, diff[:, 0] * scale, diff[:, 1] * scale, n_owners)


def accumulate_scalar(owner: IntArray, values: FloatArray, n_owners: int) -> FloatArray:
    """Sum per-edge scalars into per-owner scalars, in edge order."""
    return np.bincount(owner, weights=values, minlength=n_owners)
