"""A big fleet's control and integration on several threads: the robots in contiguous shards, one thread each.

A robot's control depends only on its own perception, and its integration only on its own
state and wheel forces. So a shard of robots runs what the whole fleet would:
agent.controller's ``control_step``, the CAN quantization, the motor drivers and
plant.dynamics, on its own rows: the same functions on fewer rows, and the same bits (the
distributed runtime runs them one robot per process). The compiled kernels and numpy's
elementwise functions let the GIL go while they work (agent.compiled), so the shards run at
once, one per core. Each shard senses its own robots too (World.sensing_by_rows: their rows of
the fleet's perception), unless the caller hands the fleet's perception in (it records it). A
thread takes its robots SHARD_ROBOTS at a time, so that a shard's edges stay in the core's cache
from one pass of the step to the next instead of going through memory between them.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..agent.controller import ControllerConfig, ControllerState, ControlOutput, control_step
from ..agent.perception import EdgeSubset, PerceptionBatch
from ..agent.potential import FloatArray
from ..bus.can_frames import force_quantum
from ..bus.scenario import Scenario
from ..plant.world import World

# Robots per shard below which another thread costs more than it takes (docs/bench.md: a 1,000-robot lattice
# ran 25 % slower in two shards, 2,000 robots 14 % faster).
MIN_SHARD_ROBOTS = 1000
# Robots a thread steps at a time, so that their edges stay in the cache from one pass of the step to the next: a
# 100,000-robot lattice ran up to 25 % faster in shards of 5,000 than in one a thread while the machine was
# contended, as fast while it was quiet; in shards of 2,500 about 4 % slower than of 5,000, from each shard's Python
# (docs/bench.md, issue 19 eleventh session).
SHARD_ROBOTS = 5000
MAX_THREADS = 256  # more shards than any machine has cores would only cost hand-offs (and threads)


def cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def default_threads(n: int) -> int:
    """Threads for a fleet of n robots: one per core, as long as each shard keeps MIN_SHARD_ROBOTS."""
    return max(1, min(cores(), n // MIN_SHARD_ROBOTS))


@dataclass
class StepResult:
    """What a step of the fleet commanded and applied; the next state, if it was integrated."""

    f1: FloatArray                # applied wheel forces, every robot
    f2: FloatArray
    output: ControlOutput | None  # the control law's output (kept only when asked for)
    state: FloatArray | None      # the next state, for World.commit


class _Shard:
    """Robots ``rows`` of a fleet: their controller configuration and memory, and their part of a perception."""

    def __init__(self, sc: Scenario, a: int, b: int, whole: bool) -> None:
        self.a, self.b, self.rows, self.whole = a, b, slice(a, b), whole
        self.robots = np.arange(a, b, dtype=np.intp)
        self.cfg = ControllerConfig.from_scenario(sc, None if whole else self.robots)
        self.mem = ControllerState.initial(b - a)
        self._nb: tuple = (None, None, None)  # the whole batch's neighbour arrays, and this shard's part of them
        self._ob: tuple = (None, None)
        self._cand: tuple = (None, None)

    def perception(self, p: PerceptionBatch) -> PerceptionBatch:
        """This shard's robots' part of the fleet's perception (edges are sorted by owner: a slice).

        Its index arrays are the same arrays while the fleet's are, and a neighbour list that
        is a subset of the Verlet candidates stays one of this shard's candidates (the
        controller keeps the edges' constants by them).
        """
        if self.whole:
            return p
        a, b = self.a, self.b
        if self._nb[0] is not p.nb_owner or self._nb[1] is not p.nb_robot:
            ea, eb = np.searchsorted(p.nb_owner, (a, b))
            subset = p.nb_subset
            if subset is not None:
                cand = self._candidates(subset)
                subset = EdgeSubset(cand[2], cand[3], subset.keep[ea:eb] - cand[4])
            self._nb = (p.nb_owner, p.nb_robot, (p.nb_owner[ea:eb] - a, p.nb_robot[ea:eb], slice(ea, eb), subset))
        if self._ob[0] is not p.ob_owner:
            oa, ob = np.searchsorted(p.ob_owner, (a, b))
            self._ob = (p.ob_owner, (p.ob_owner[oa:ob] - a, slice(oa, ob)))
        nb_owner, nb_robot, edges, subset = self._nb[2]
        ob_owner, obstacles = self._ob[1]
        return PerceptionBatch(self.robots, p.state[self.rows], nb_owner, nb_robot, p.nb_pos[edges],
                               ob_owner, p.ob_obstacle[obstacles], p.ob_pos[obstacles], subset)

    def _candidates(self, subset: EdgeSubset) -> tuple:
        """The fleet's candidate arrays, this shard's part of them (owners as its rows) and where that part starts."""
        cand = self._cand
        if cand[0] is not subset.cand_owner or cand[1] is not subset.cand_robot:
            ca, cb = np.searchsorted(subset.cand_owner, (self.a, self.b))
            cand = self._cand = (subset.cand_owner, subset.cand_robot, subset.cand_owner[ca:cb] - self.a,
                                 subset.cand_robot[ca:cb], ca)
        return cand

    def step(self, world: World, p: PerceptionBatch | Callable[[int, int], PerceptionBatch], res: StepResult,
             keep_output: bool) -> ControlOutput | None:
        """Control, command and (if ``res.state`` is there) integrate this shard's robots into ``res``'s rows.

        ``p``: the fleet's perception, or a function that senses robots [a, b) (World.sensing_by_rows).
        """
        mine = self.perception(p) if isinstance(p, PerceptionBatch) else p(self.a, self.b)
        out, self.mem = control_step(self.cfg, self.mem, mine)
        if self.whole:  # the step's arrays themselves, not views of all their rows
            world.drive(out.f1, out.f2, res.f1, res.f2, res.state)
        else:
            rows = self.rows
            world.drive(out.f1, out.f2, res.f1[rows], res.f2[rows], res.state, rows)
        return out if keep_output else None


class Fleet:
    """Every robot of a world, controlled and integrated a step at a time, on ``threads`` threads.

    The robots are in shards of at most SHARD_ROBOTS, each thread stepping as many consecutive
    shards in turn. The first thread is the calling one, each other waits for the next step;
    :meth:`close` ends them.
    """

    def __init__(self, sc: Scenario, world: World, threads: int = 1) -> None:
        if not 1 <= threads <= MAX_THREADS:
            raise ValueError(f"threads: {threads} (1 to {MAX_THREADS})")
        n = sc.n
        threads = max(1, min(threads, n))
        per = max(1, -(-n // (threads * SHARD_ROBOTS)))  # shards per thread
        parts = threads * per
        bounds = [round(i * n / parts) for i in range(parts + 1)]
        self.world = world
        self.shards = [_Shard(sc, a, b, whole=parts == 1) for a, b in zip(bounds, bounds[1:])]
        self.threads = threads
        world.search.threads = threads  # the Verlet rebuild, a serial part of each step it comes in, on as many
        self._per = per
        self._single = self.shards[0] if parts == 1 else None
        self._job: tuple | None = None
        self._outputs: list[ControlOutput | None] = [None] * parts
        self._errors: list[BaseException | None] = [None] * threads
        self._go = [threading.Lock() for _ in range(threads)]
        self._done = [threading.Lock() for _ in range(threads)]
        self._closed = False
        for lock in (*self._go[1:], *self._done[1:]):
            lock.acquire()
        if threads > 1:
            force_quantum()  # the DBC's numbers loaded and cached here, not by two threads at once
        self._workers = [threading.Thread(target=self._serve, args=(i,), name=f"shard-{i}", daemon=True)
                         for i in range(1, threads)]
        for w in self._workers:
            w.start()

    def _serve(self, i: int) -> None:
        go, done = self._go[i], self._done[i]
        while True:
            go.acquire()
            if self._closed:
                return
            try:
                self._run(i, *self._job)
            except BaseException as err:  # noqa: BLE001 - handed to the calling thread, raised there
                self._errors[i] = err
            done.release()

    def step(self, p: PerceptionBatch | None, integrate: bool, keep_output: bool = False) -> StepResult:
        """One step of every robot from the fleet's perception ``p``; the world is not changed (World.commit).

        ``p`` None: every shard senses its own robots, at once (World.sensing_by_rows; the same bits as
        World.sense's batch), or the world is sensed whole here where it cannot be sensed so.
        """
        if self._closed:
            raise RuntimeError("the fleet's threads are closed")
        world = self.world
        if p is None:
            p = (world.sensing_by_rows() if len(self.shards) > 1 else None) or world.sense()
        n = len(world.state)
        res = StepResult(np.empty(n), np.empty(n), None, np.empty_like(world.state) if integrate else None)
        if self._single is not None:  # one shard, this thread: nothing to hand out or wait for
            res.output = self._single.step(world, p, res, keep_output)
            return res
        self._job = (p, res, keep_output)
        for go in self._go[1:]:
            go.release()
        try:
            self._run(0, p, res, keep_output)
        finally:
            for done in self._done[1:]:
                done.acquire()
            self._job = None
        for i, err in enumerate(self._errors):
            if err is not None:
                self._errors[i] = None
                raise err
        if keep_output:
            res.output = self._outputs[0] if len(self._outputs) == 1 else ControlOutput.joined(self._outputs)
        return res

    def _run(self, i: int, p: PerceptionBatch | Callable[[int, int], PerceptionBatch], res: StepResult,
             keep_output: bool) -> None:
        """Thread i's shards, one after the other."""
        for s in range(i * self._per, (i + 1) * self._per):
            self._outputs[s] = self.shards[s].step(self.world, p, res, keep_output)

    def close(self) -> None:
        """End the shards' threads (a no-op the second time)."""
        if self._closed:
            return
        self._closed = True
        for go in self._go[1:]:
            if go.locked():  # else a step's go (Ctrl-C right after it) wakes the shard, which then sees closed
                go.release()
        for w in self._workers:
            w.join()

    def __enter__(self) -> "Fleet":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
