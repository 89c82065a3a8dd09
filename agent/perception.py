"""What a batch of robots knows at one step: their own states and what their sensors report.

The plant produces it (plant.sensing), the controller consumes it (agent.controller). The
same structure carries one robot (a distributed agent) or all N robots (``formation
sim``); edges are kept sorted by (owner, neighbour) so sums run in one order in both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .potential import FloatArray, IntArray

# Columns of a state array.
X, Y, THETA, V, OMEGA = range(5)


@dataclass(slots=True)  # not frozen: made whenever the pairs in range change, and frozen fields cost 0.2 us each
class EdgeSubset:
    """Neighbour edges given as part of a longer candidate list: ``owner, robot = cand_owner[keep], cand_robot[keep]``.

    In-process only (``formation sim``, plant.sensing's Verlet list): per-edge constants can
    then be computed once per candidate list and gathered with ``keep`` at every step.
    """

    cand_owner: IntArray
    cand_robot: IntArray
    keep: IntArray


@dataclass(slots=True)  # not frozen: made every step, and frozen fields cost 0.2 us each to set
class PerceptionBatch:
    """Own states of B robots plus the neighbour and obstacle points each one perceives.

    ``robots``: 0-based robot indices (B,). ``state``: (B, 5) x, y, theta, v, omega.
    ``nb_owner``/``nb_robot``/``nb_pos``: per neighbour edge, the batch row of the observer,
    the 0-based index of the robot seen, and its position. ``ob_owner``/``ob_obstacle``/
    ``ob_pos``: per obstacle edge, the observer, the obstacle index and the projection of
    the observer onto that obstacle's surface (Sec. IV-B). ``nb_subset``: where the
    neighbour edges came from, if they are a subset of a candidate list (never on the wire).
    """

    robots: IntArray
    state: FloatArray
    nb_owner: IntArray
    nb_robot: IntArray
    nb_pos: FloatArray
    ob_owner: IntArray
    ob_obstacle: IntArray
    ob_pos: FloatArray
    nb_subset: EdgeSubset | None = None

    @property
    def size(self) -> int:
        """Number of robots in the batch."""
        return len(self.robots)

    def select(self, row: int) -> "PerceptionBatch":
        """The batch of one robot (row ``row`` of this batch)."""
        nb = self.nb_owner == row
        ob = self.ob_owner == row
        return PerceptionBatch(
            robots=self.robots[row : row + 1],
            state=self.state[row : row + 1],
            nb_owner=np.zeros(int(nb.sum()), dtype=np.intp),
            nb_robot=self.nb_robot[nb],
            nb_pos=self.nb_pos[nb],
            ob_owner=np.zeros(int(ob.sum()), dtype=np.intp),
            ob_obstacle=self.ob_obstacle[ob],
            ob_pos=self.ob_pos[ob],
        )
