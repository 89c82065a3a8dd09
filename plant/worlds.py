"""Many independent worlds of one scenario in one state array: a sweep's starts run as one batch.

Each world is the scenario from its own seed's start. The robots of all worlds are rows of
one (W * N, 5) state, so the controller and the dynamics (batch functions over robots) run
every world at once, while sensing and contacts never cross from one world to another. Per
robot the arithmetic is that of :class:`plant.world.World` (the same functions on the same
numbers in the same order), so each world's run equals ``formation sim`` of its seed, bit for
bit (tests/test_batch_sweep.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import msgspec
import numpy as np

from ..agent import controller
from ..agent.perception import PerceptionBatch
from ..agent.potential import FloatArray, IntArray
from ..bus.scenario import Scenario
from . import contacts, dynamics, motor, sensing


class Worlds:
    """``len(seeds)`` worlds of ``sc``, world ``w`` started from ``seed=seeds[w]``; robot i of world w is row w*N+i."""

    def __init__(self, sc: Scenario, seeds: Sequence[int]) -> None:
        if sc.n > sensing.DENSE_LIMIT:
            raise ValueError(f"batched worlds are for fleets of up to {sensing.DENSE_LIMIT} robots, not {sc.n}")
        if sc.lattice_links() is not None:
            raise ValueError("batched worlds need a formation given by its distance matrix, not a lattice")
        self.scenario = sc
        self.seeds = [int(s) for s in seeds]
        self.n, self.count = sc.n, len(self.seeds)
        self.dt = sc.dt
        tile = self._tile
        self.mass, self.inertia = tile(sc.robot_param("mass")), tile(sc.robot_param("inertia"))
        self.wheel_base, self.force_limit = tile(sc.robot_param("wheel_base")), tile(sc.robot_param("force_limit"))
        self.radius = sc.robot_param("radius")  # of one world's robots
        self.contact_reach = 2.0 * float(self.radius.max()) if len(self.radius) else 0.0
        self.sensing_radius = float(sc.sensing.radius)
        self.obstacle_centers = np.array([o.center for o in sc.obstacles], dtype=float).reshape(-1, 2)
        self.obstacle_radii = np.array([o.radius for o in sc.obstacles], dtype=float)
        self.state = np.zeros((self.count * self.n, 5))
        for w, seed in enumerate(self.seeds):
            self.state[w * self.n:(w + 1) * self.n, :3] = msgspec.structs.replace(sc, seed=seed).initial_poses()
        self.step_index = 0
        controller.load_kernel()  # the compiled dynamics and sensing: now, not in the first step's deadline
        self._dist: tuple[bytes, FloatArray] | None = None

    def _tile(self, per_robot: FloatArray) -> FloatArray:
        return np.tile(per_robot, self.count)

    @property
    def time(self) -> float:
        """Simulated time of the current state, in seconds."""
        return self.step_index * self.dt

    def positions(self) -> FloatArray:
        """(W, N, 2) robot positions of every world (a view of the state)."""
        return self.state[:, :2].reshape(self.count, self.n, 2)

    def distances(self) -> FloatArray:
        """(W, N, N) distances within each world, [w, i, j] = |r_j - r_i|, NaN on the diagonals.

        As plant.sensing's all-pairs distances of each world alone (the same subtraction and
        hypot of the same numbers); kept while the positions are the same bits.
        """
        pos = self.state[:, :2]
        key = pos.tobytes()
        if self._dist is None or self._dist[0] != key:
            xy = self.positions().transpose(2, 0, 1)  # xy[c, w, i]
            diff = xy[:, :, None, :] - xy[:, :, :, None]  # diff[c, w, i, j] = pos[w, j, c] - pos[w, i, c]
            dist = np.hypot(diff[0], diff[1])
            dist.reshape(self.count, -1)[:, :: self.n + 1] = np.nan
            self._dist = key, dist
        return self._dist[1]

    def _pairs(self, reach: float) -> tuple[IntArray, IntArray, IntArray]:
        """Pairs within ``reach`` in every world as (world, i, j), sorted by (world, i, j)."""
        return (self.distances() <= reach).nonzero()

    def sense(self) -> PerceptionBatch:
        """What every robot of every world perceives; ``nb_robot`` is the neighbour's index in its own world."""
        w, i, j = self._pairs(self.sensing_radius)
        pos = self.state[:, :2]
        owner = w * self.n + i
        if len(self.obstacle_centers):
            proj, gap = sensing.obstacle_projections(pos, self.obstacle_centers, self.obstacle_radii)
            ob_owner, ob_id = (gap <= self.sensing_radius).nonzero()
            ob_pos = proj[ob_owner, ob_id]
        else:
            ob_owner, ob_id = np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
            ob_pos = np.zeros((0, 2))
        return PerceptionBatch(robots=np.arange(len(pos), dtype=np.intp), state=self.state.copy(), nb_owner=owner,
                               nb_robot=j, nb_pos=pos.take(owner - i + j, axis=0), ob_owner=ob_owner,
                               ob_obstacle=ob_id, ob_pos=ob_pos)

    def touching(self) -> np.ndarray:
        """(W,) bool: worlds where some robot may overlap another robot or an obstacle (check with :meth:`contacts`)."""
        d = self.distances()
        near = np.zeros(self.count, dtype=bool)
        if self.n > 1:
            near = np.fmin.reduce(d.reshape(self.count, -1), axis=1) < self.contact_reach
        if len(self.obstacle_centers):
            pos = self.state[:, :2]
            rel = pos[:, None, :] - self.obstacle_centers[None]
            gap = np.hypot(rel[..., 0], rel[..., 1]) - self.obstacle_radii[None]
            near |= (gap.reshape(self.count, -1) < float(self.radius.max())).any(axis=1)
        return near

    def contacts(self, world: int) -> contacts.Contacts:
        """Overlaps in world ``world`` now: plant.world.World.contacts of that world alone."""
        i, j = (self.distances()[world] <= self.contact_reach).nonzero()  # that world's pairs, sorted as _pairs's
        return contacts.detect(self.positions()[world], self.radius, self.obstacle_centers, self.obstacle_radii, (i, j))

    def apply_commands(self, f1: FloatArray, f2: FloatArray) -> tuple[FloatArray, FloatArray]:
        """What the motor drivers apply of the wheel forces they received (clipped to the limit)."""
        return motor.apply(f1, f2, self.force_limit)

    def advance(self, f1: FloatArray, f2: FloatArray) -> None:
        """Integrate one step of every world with the applied wheel forces held."""
        self.state = dynamics.step(self.state, f1, f2, self.dt, self.mass, self.inertia, self.wheel_base)
        self.step_index += 1
