"""The world emulator: robots as discs under Eq. 1, obstacles, range-limited sensing, contacts."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..agent import controller
from ..agent.perception import PerceptionBatch
from ..agent.potential import FloatArray
from ..bus.can_frames import force_quantum
from ..bus.scenario import Scenario
from . import contacts, dynamics, motor, sensing

ALL = slice(None)  # every robot


class World:
    """Ground truth of a run: the state of every robot, advanced one control step at a time."""

    def __init__(self, sc: Scenario) -> None:
        self.scenario = sc
        self.dt = sc.dt
        self.mass = sc.robot_param("mass")
        self.inertia = sc.robot_param("inertia")
        self.wheel_base = sc.robot_param("wheel_base")
        self.radius = sc.robot_param("radius")
        self.contact_reach = 2.0 * float(self.radius.max()) if len(self.radius) else 0.0  # robots closer may touch
        self.force_limit = sc.robot_param("force_limit")
        self._kept_constants: dict[tuple, tuple] = {}  # per rows: see _constants
        self.sensing_radius = float(sc.sensing.radius)
        self.search = sensing.NeighbourSearch(self.sensing_radius)
        self.obstacle_centers = np.array([o.center for o in sc.obstacles], dtype=float).reshape(-1, 2)
        self.obstacle_radii = np.array([o.radius for o in sc.obstacles], dtype=float)
        self.state = np.zeros((sc.n, 5))
        self.state[:, :3] = sc.initial_poses()
        self.step_index = 0
        controller.load_kernel()  # the compiled dynamics and sensing: now, not in the first step's deadline

    @property
    def time(self) -> float:
        """Simulated time of the current state, in seconds."""
        return self.step_index * self.dt

    def sense(self) -> PerceptionBatch:
        """What every robot perceives in the current state."""
        return sensing.sense(self.state, self.sensing_radius, self.obstacle_centers, self.obstacle_radii,
                             self.search)

    def sensing_by_rows(self) -> Callable[[int, int], PerceptionBatch] | None:
        """What robots [a, b) perceive in the current state, as a function that parts of the fleet can call at once
        (on threads: tools.shards), each getting the rows of :meth:`sense`; None where the fleet is only sensed
        whole (up to sensing.DENSE_LIMIT robots, or an infinite radius). The neighbour search is updated here."""
        pos = self.state[:, :2]
        if not self.search.covers(len(pos), self.sensing_radius):
            return None
        self.search.update(pos)
        state, radius, centers, radii, search = (self.state, self.sensing_radius, self.obstacle_centers,
                                                 self.obstacle_radii, self.search)
        return lambda a, b: sensing.sense_rows(state, radius, centers, radii, search, a, b)

    def contacts(self) -> contacts.Contacts:
        """Overlaps in the current state (robot pairs from the sensing candidates where they cover the reach)."""
        pos = self.state[:, :2]
        reach = self.contact_reach
        if self.search.covers(len(pos), reach):
            self.search.update(pos)
            pairs = self.search.within(pos, reach)
        else:
            pairs = self.search.near(pos, reach)  # what contacts.detect finds without pairs
        return contacts.detect(pos, self.radius, self.obstacle_centers, self.obstacle_radii, pairs)

    def apply_commands(self, f1: FloatArray, f2: FloatArray, rows: slice = ALL) -> tuple[FloatArray, FloatArray]:
        """What the motor drivers of robots ``rows`` apply of the wheel forces they received (clipped to the limit)."""
        return motor.apply(f1, f2, self.force_limit[rows])

    def integrate(self, f1: FloatArray, f2: FloatArray, out: FloatArray, rows: slice = ALL) -> None:
        """The next state of robots ``rows`` (their applied wheel forces held for a step) into those rows of ``out``.

        Robots move independently, so rows can be integrated apart (on threads: tools.shards);
        :meth:`commit` then makes ``out`` the state.
        """
        dynamics.step(self.state[rows], f1, f2, self.dt, self.mass[rows], self.inertia[rows], self.wheel_base[rows],
                      out=out[rows])

    def drive(self, c1: FloatArray, c2: FloatArray, f1: FloatArray, f2: FloatArray, out: FloatArray | None,
              rows: slice = ALL) -> None:
        """Robots ``rows``, commanded wheel forces c1, c2: what their CAN frames carry and their drivers apply, into
        f1 and f2 (quantize_force, then :meth:`apply_commands`), and, into ``out``'s rows unless it is None, their
        next state (:meth:`integrate`). One kernel call for the three (plant.kernel.drive), the same bits."""
        offset, scale, low, top = force_quantum()
        c = np.ascontiguousarray  # the kernel reads C-contiguous arrays only (plant.kernel): else a copy
        state = c(self.state[rows])
        n = len(state)
        limit, mass, inertia, wheel_base = self._constants(rows)
        into = state if out is None else out[rows]  # not written where out is None (nothing integrated)
        if not (len(c1) == len(c2) == len(f1) == len(f2) == n and into.shape == state.shape):
            # the kernel checks no bounds
            raise ValueError(f"drive: {n} robots, wheel forces of {len(c1)}, {len(c2)}, {len(f1)}, {len(f2)}")
        if not (f1.flags.c_contiguous and f2.flags.c_contiguous and into.flags.c_contiguous):
            raise ValueError("drive: f1, f2 and out must be C-contiguous arrays (the kernel writes them as such)")
        (controller._kernel or controller.load_kernel()).drive(
            c(c1), c(c2), offset, scale, low, top, limit, state, self.dt, mass, inertia, wheel_base, out is not None,
            f1, f2, into)

    def _constants(self, rows: slice) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Force limit, mass, inertia and wheel base of robots ``rows`` as the kernel reads them (C-contiguous), made
        once per rows while those arrays are the same (a step's drive takes the same rows every step)."""
        key = (rows.start, rows.stop, rows.step)
        kept = self._kept_constants.get(key)
        if kept is not None:
            limit, mass, inertia, wheel_base = kept[0]
            if (limit is self.force_limit and mass is self.mass and inertia is self.inertia
                    and wheel_base is self.wheel_base):
                return kept[1]
        source = (self.force_limit, self.mass, self.inertia, self.wheel_base)
        kept = self._kept_constants[key] = (source, tuple(np.ascontiguousarray(a[rows]) for a in source))
        return kept[1]

    def commit(self, state: FloatArray) -> None:
        """Move to the next step, whose state :meth:`integrate` wrote into ``state``."""
        self.state = state
        self.step_index += 1

    def advance(self, f1: FloatArray, f2: FloatArray) -> None:
        """Integrate one step with the applied wheel forces held."""
        out = np.empty_like(self.state)
        self.integrate(f1, f2, out)
        self.commit(out)
