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
    reach = 2.0 * float(robot_radius.max()) if len(robot_radius) else 0.0
    i, j = close_pairs(pos, reach) if pairs is None else pairs
    keep = i < j
    i, j = i[keep], j[keep]
    depth = robot_radius[i] + robot_radius[j] - np.hypot(*(pos[j] - pos[i]).T)
    hit = depth > 0
    rp = np.stack([i[hit], j[hit]], axis=1)
    if len(centers):
        rel = pos[:, None, :] - centers[None, :, :]
        od = radii[None, :] + robot_radius[:, None] - np.hypot(rel[..., 0], rel[..., 1])
        oi, oj = np.nonzero(od > 0)
        op, odep = np.stack([oi, oj], axis=1), od[oi, oj]
    else:
        op, odep = np.zeros((0, 2), dtype=np.intp), np.zeros(0)
    return Contacts(rp, depth[hit], op, odep)
