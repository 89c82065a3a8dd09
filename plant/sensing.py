"""Range-limited sensing (Eq. 4-5): which robots and obstacle projections each robot sees."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..agent.perception import PerceptionBatch
from ..agent.potential import FloatArray, IntArray

DENSE_LIMIT = 64  # below this many robots all pairs are cheaper than a k-d tree


def close_pairs(pos: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """All ordered pairs (i, j), i != j, with |r_i - r_j| <= radius, sorted by (i, j).

    Symmetric by construction: (i, j) is listed exactly when (j, i) is.
    """
    n = len(pos)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    if n <= DENSE_LIMIT or not np.isfinite(radius):
        diff = pos[None, :, :] - pos[:, None, :]
        dist = np.hypot(diff[..., 0], diff[..., 1])
        mask = dist <= radius
        np.fill_diagonal(mask, False)
        i, j = np.nonzero(mask)
        return i.astype(np.intp), j.astype(np.intp)
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.lexsort((j, i))
    return i[order].astype(np.intp), j[order].astype(np.intp)


def obstacle_projections(pos: FloatArray, centers: FloatArray,
                         radii: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Projection of every robot onto every obstacle surface (N, M, 2) and its distance (N, M).

    p = O + R (r - O)/|r - O| (NOTES.md reading of Eq. 24); the distance is |p - r|.
    """
    rel = pos[:, None, :] - centers[None, :, :]
    dist = np.hypot(rel[..., 0], rel[..., 1])
    unit = rel / np.where(dist > 0, dist, 1.0)[..., None]
    proj = centers[None, :, :] + radii[None, :, None] * unit
    return proj, np.abs(dist - radii[None, :])


def sense(state: FloatArray, radius: float, centers: FloatArray, radii: FloatArray) -> PerceptionBatch:
    """What every robot perceives: its own state, neighbours and obstacle points within range."""
    pos = state[:, :2]
    n = len(state)
    owner, nb = close_pairs(pos, radius)
    if len(centers):
        proj, gap = obstacle_projections(pos, centers, radii)
        ob_owner, ob_id = np.nonzero(gap <= radius)
        ob_pos = proj[ob_owner, ob_id]
    else:
        ob_owner = ob_id = np.zeros(0, dtype=np.intp)
        ob_pos = np.zeros((0, 2))
    return PerceptionBatch(
        robots=np.arange(n, dtype=np.intp),
        state=state.copy(),
        nb_owner=owner,
        nb_robot=nb,
        nb_pos=pos[nb],
        ob_owner=ob_owner.astype(np.intp),
        ob_obstacle=ob_id.astype(np.intp),
        ob_pos=ob_pos,
    )
