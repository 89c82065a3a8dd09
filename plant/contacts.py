"""Contact detection: overlapping discs are counted and reported, never passed through silently."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..agent.potential import FloatArray
from .sensing import close_pairs


@dataclass(frozen=True, slots=True)
class Contacts:
    """Overlaps at one instant: robot pairs (i < j) and (robot, obstacle) pairs, with depths."""

    robot_pairs: np.ndarray      # (C, 2) 0-based robot indices
    robot_depth: FloatArray      # (C,) overlap in metres
    obstacle_pairs: np.ndarray   # (D, 2) robot index, obstacle index
    obstacle_depth: FloatArray   # (D,)

    @property
    def count(self) -> int:
        """Number of overlapping pairs."""
        return len(self.robot_pairs) + len(self.obstacle_pairs)


def detect(pos: FloatArray, robot_radius: FloatArray, centers: FloatArray, radii: FloatArray,
           pairs: tuple[np.ndarray, np.ndarray] | None = None) -> Contacts:
    """All robot-robot and robot-obstacle overlaps (distance < sum of radii).

    ``pairs``: the ordered pairs within twice the largest radius, if already known.
    """
    if pairs is None:
        reach = 2.0 * float(robot_radius.max()) if len(robot_radius) else 0.0
        pairs = close_pairs(pos, reach)
    i, j = pairs
    keep = i < j
    i, j = i[keep], j[keep]
    if len(i):
        d = pos.take(j, axis=0) - pos.take(i, axis=0)  # = pos[j] - pos[i]
        depth = robot_radius.take(i) + robot_radius.take(j) - np.hypot(d[:, 0], d[:, 1])
        hit = depth > 0
        rp, depth = _pairs(i[hit], j[hit]), depth[hit]
    else:  # no robots within reach (most steps): none of the arithmetic on empty arrays
        rp = np.zeros((0, 2), dtype=np.promote_types(i.dtype, j.dtype))
        depth = np.zeros(0, dtype=np.result_type(robot_radius, pos))
    if len(centers):
        rel = pos.T[:, :, None] - centers.T[:, None, :]  # rel[c, i, k] = pos[i, c] - centers[k, c]
        od = radii[None, :] + robot_radius[:, None] - np.hypot(rel[0], rel[1])
        flat = (od > 0).ravel().nonzero()[0]
        op, odep = _pairs(*np.divmod(flat, od.shape[1])), od.ravel().take(flat)
    else:
        op, odep = np.zeros((0, 2), dtype=np.intp), np.zeros(0)
    return Contacts(rp, depth, op, odep)


def _pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The (len(a), 2) array of the columns a and b: np.stack([a, b], axis=1) without its checks."""
    out = np.empty((len(a), 2), dtype=np.promote_types(a.dtype, b.dtype))
    out[:, 0] = a
    out[:, 1] = b
    return out
