"""Range-limited sensing (Eq. 4-5): which robots and obstacle projections each robot sees."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..agent import controller
from ..agent.perception import EdgeSubset, PerceptionBatch
from ..agent.potential import FloatArray, IntArray

DENSE_LIMIT = 64  # below this many robots all pairs are cheaper than a k-d tree
GRID_CELLS = 4  # cells per robot up to which grid_pairs bins the robots (beyond, a k-d tree: no empty cells to scan)
GRID_SIDE = 2 ** 22  # cells a side up to which the grid's rounding is covered (grid_pairs); beyond, the k-d tree
SKIN = 0.1  # share of the radius added to the cached candidate pairs of NeighbourSearch
BANDS = 8  # bands of distance from the reach the candidates are kept in (NeighbourSearch)
# Robots a thread takes at least of grid_pairs' count and fill (below, one thread: a hand-off costs about 0.1 ms,
# a 10,000-robot rebuild about 4 ms).
GRID_PART_ROBOTS = 5000


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


# obstacle_points' answer without obstacles, read-only: (robot, obstacle) pairs and projections, none
_NO_OBSTACLES = (_frozen(np.zeros(0, dtype=np.intp)), _frozen(np.zeros(0, dtype=np.intp)), _frozen(np.zeros((0, 2))))


def _kernel():
    """The compiled kernels (plant.kernel's with agent.kernel's, agent.compiled)."""
    return controller._kernel or controller.load_kernel()


def close_pairs(pos: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """All ordered pairs (i, j), i != j, with |r_i - r_j| <= radius, sorted by (i, j).

    Symmetric by construction: (i, j) is listed exactly when (j, i) is.
    """
    n = len(pos)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty
    if n <= DENSE_LIMIT or not math.isfinite(radius):
        return _pairs_within(_distances(pos), radius)
    i, j, _ = grid_pairs(pos, radius)
    return i, j


def _distances(pos: FloatArray) -> FloatArray:
    """(N, N) distances of all pairs, [i, j] = |r_j - r_i|, NaN on the diagonal (within no radius): close_pairs'
    all-pairs path."""
    xy = pos.T
    diff = xy[:, None, :] - xy[:, :, None]  # diff[c, i, j] = pos[j, c] - pos[i, c]
    dist = np.hypot(diff[0], diff[1])
    dist.ravel()[:: len(pos) + 1] = np.nan  # np.fill_diagonal's own way, without its checks
    return dist


def _pairs_within(dist: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """The pairs (i, j), i != j, of a :func:`_distances` array within ``radius``, sorted by (i, j)."""
    return (dist <= radius).nonzero()


def grid_pairs(pos: FloatArray, radius: float, threads: int = 1) -> tuple[IntArray, IntArray, FloatArray]:
    """Ordered pairs (i, j), i != j, with dx^2 + dy^2 <= radius^2, sorted by (i, j), and each pair's dx^2 + dy^2
    (those of :func:`_squared_distances`, bit for bit): :func:`close_pairs` above DENSE_LIMIT robots.

    The robots in square cells a little wider than ``radius``, so that a pair within it is in one
    cell or two that touch: plant.kernel's grid_cells, grid_count and grid_fill, 2-4 times faster
    than the k-d tree for a lattice (docs/bench.md, issue 19 eleventh session). Robots spread over
    more than GRID_CELLS cells per robot (or positions that are not finite) go to the k-d tree. On
    ``threads`` threads the robots' rows are counted and filled in parts of at least GRID_PART_ROBOTS, the same
    pairs in the same places.
    """
    n = len(pos)
    x, y = np.ascontiguousarray(pos[:, 0], dtype=np.float64), np.ascontiguousarray(pos[:, 1], dtype=np.float64)
    if n < 2:
        empty = np.zeros(0, dtype=np.intp)
        return empty, empty, np.zeros(0)
    x0, y0 = float(x.min()), float(y.min())
    # Cells 1e-8 wider than the radius. A robot's cell coordinate (x - x0) / width is off by up to ~3.3e-16 of it:
    # up to GRID_SIDE cells a side, two robots' by less than 3e-9 of a cell together, so no pair within the radius
    # (at most 1 - 1e-8 cells apart) falls 2 cells apart.
    width = radius * (1.0 + 1e-8)
    if 0.0 < width < math.inf:
        span_x, span_y = (float(x.max()) - x0) / width, (float(y.max()) - y0) / width  # NaN or inf if a robot is
        if (span_x + 1.0) * (span_y + 1.0) <= GRID_CELLS * n + 64 and max(span_x, span_y) < GRID_SIDE:  # not NaN
            ncx, ncy = int(span_x) + 1, int(span_y) + 1
            return _grid(x, y, x0, y0, 1.0 / width, ncx, ncy, radius * radius, threads)
    i, j = _kd_tree_pairs(pos, radius)
    return i, j, _squared_distances(pos, i, j)


def _grid(x: FloatArray, y: FloatArray, x0: float, y0: float, inv_w: float, ncx: int, ncy: int,
          r2: float, threads: int = 1) -> tuple[IntArray, IntArray, FloatArray]:
    """grid_pairs in ncx x ncy cells of width 1 / inv_w from (x0, y0), rows in parts on ``threads`` threads."""
    k = _kernel()
    n = len(x)
    cell, order, counts = np.empty(n, dtype=np.intp), np.empty(n, dtype=np.intp), np.empty(n, dtype=np.intp)
    xs, ys = np.empty(n), np.empty(n)
    start = np.empty(ncx * ncy + 1, dtype=np.intp)
    k.grid_cells(x, y, x0, y0, inv_w, ncy, cell, start, order, xs, ys)
    parts = max(1, min(threads, n // GRID_PART_ROBOTS))
    bounds = [round(p * n / parts) for p in range(parts + 1)]
    totals = _in_parts(bounds, lambda a, b, _: k.grid_count(x, y, r2, ncy, cell, start, xs, ys, a, b, counts))
    firsts = np.concatenate([[0], np.cumsum(totals)]).tolist()  # where each part's pairs begin
    ci, cj, d2 = np.empty(firsts[-1], dtype=np.intp), np.empty(firsts[-1], dtype=np.intp), np.empty(firsts[-1])
    room = 9 * int(np.diff(start).max())  # the most robots 3 x 3 cells can hold
    _in_parts(bounds, lambda a, b, p: k.grid_fill(x, y, r2, ncy, cell, start, order, xs, ys, room, a, b, firsts[p],
                                                  ci, cj, d2))
    return ci, cj, d2


def _in_parts(bounds: list[int], work: Callable[[int, int, int], object]) -> list:
    """``work(a, b, p)`` of each part p, rows [a, b) = bounds[p:p + 2]: the first on this thread, the others on
    the pool's at once (the kernels let the GIL go); their results in order, once all are done."""
    if len(bounds) <= 2:
        return [work(bounds[0], bounds[-1], 0)]
    others = [_pool().submit(work, a, b, p) for p, (a, b) in enumerate(zip(bounds[1:-1], bounds[2:]), start=1)]
    try:
        first = work(bounds[0], bounds[1], 0)
    finally:
        results = [f.result() for f in others]  # every part done (or raised) before the arrays are handed on
    return [first, *results]


@functools.cache
def _pool() -> ThreadPoolExecutor:
    """The threads grid_pairs' parts run on (started as needed, idle between rebuilds)."""
    return ThreadPoolExecutor(max_workers=64, thread_name_prefix="grid")


def _kd_tree_pairs(pos: FloatArray, radius: float) -> tuple[IntArray, IntArray]:
    """The k-d tree's pairs within ``radius`` in both orders, sorted by (i, j).

    Sorted as one key i * n + j (unique per pair): the order of a lexsort by (i, j), five
    times faster.
    """
    from scipy.spatial import cKDTree  # here, not at the top: agents and small fleets never need it (0.3 s to import)

    n = len(pos)
    pairs = cKDTree(pos).query_pairs(radius, output_type="ndarray").astype(np.intp, copy=False)
    key = np.concatenate([pairs[:, 0] * n + pairs[:, 1], pairs[:, 1] * n + pairs[:, 0]])
    key.sort()
    return np.divmod(key, n)


def _squared_distances(pos: FloatArray, i: IntArray, j: IntArray) -> FloatArray:
    """dx * dx + dy * dy of the pairs (i, j), with 1-D gathers (the fast ones)."""
    x, y = pos[:, 0].copy(), pos[:, 1].copy()
    dx = x.take(j)
    dx -= x.take(i)
    dy = y.take(j)
    dy -= y.take(i)
    np.multiply(dx, dx, out=dx)
    dx += np.multiply(dy, dy, out=dy)
    return dx


@dataclass(frozen=True, slots=True)
class _Bands:
    """The candidates of one reach at the rebuild: which were inside, and the others that could cross it.

    Those within ``skin`` of the reach, in BANDS bands of their distance from it, nearest
    first: the first ``reaching(g)`` of them are all candidates within ``g`` of the reach.
    """

    inside: np.ndarray      # (C,) bool: within the reach at the rebuild
    index: IntArray         # candidates within skin of the reach, band by band
    i: IntArray
    j: IntArray
    ends: IntArray          # (BANDS,) end of each band in ``index``
    width: float            # of a band
    limits: tuple[int, ...]  # ends as Python ints (read every step, where a numpy scalar costs more)

    @classmethod
    def of(cls, d2: FloatArray, reach: float, skin: float, ci: IntArray, cj: IntArray) -> "_Bands":
        width = skin / BANDS
        c = len(d2)
        band, inside, counts = np.empty(c, dtype=np.int8), np.empty(c, dtype=bool), np.zeros(BANDS + 1, dtype=np.intp)
        k = _kernel()
        # floor(gap / width) as a product: where rounding puts a candidate one band higher, the margin of _inside's
        # reach (1e-9 of it) still takes that band in. Band BANDS: beyond the skin, never checked.
        k.band_count(np.ascontiguousarray(d2, dtype=np.float64), reach, 1.0 / width, BANDS, band, inside, counts)
        counts = counts[:BANDS]
        ends = np.cumsum(counts)
        index, i, j = (np.empty(int(ends[-1]), dtype=np.intp) for _ in range(3))
        k.band_fill(band, np.ascontiguousarray(ci), np.ascontiguousarray(cj), ends - counts, index, i, j)
        return cls(inside, index, i, j, ends, width, tuple(ends.tolist()))

    def reaching(self, gap: float) -> int:
        """How many of ``index`` to check so that every candidate within ``gap`` of the reach is."""
        return self.limits[min(int(gap // self.width), BANDS - 1)]


class _Candidates:
    """Candidate pairs of a :class:`NeighbourSearch` since its rebuild (all of them, or those of some robots' rows),
    with their bands and the last answer per reach: what :meth:`NeighbourSearch.within` works on."""

    def __init__(self, ci: IntArray, cj: IntArray, ref_d2: FloatArray, owner: IntArray, skin: float) -> None:
        self.ci, self.cj, self.ref_d2 = ci, cj, ref_d2  # pairs (fleet indices) and their d^2 at the rebuild
        self.skin = skin
        self.owner = owner  # ci as the answers name it: fleet indices, or rows of a part
        self._bands: dict[float, _Bands] = {}  # per reach
        # per reach, the last answer: which candidates are inside, their pairs, their subset, how many were checked
        self._kept: dict[float, list] = {}

    def _bands_of(self, reach: float) -> _Bands:
        bands = self._bands.get(reach)
        if bands is None:
            bands = self._bands[reach] = _Bands.of(self.ref_d2, reach, self.skin, self.ci, self.cj)
        return bands

    def answer(self, pos: FloatArray, reach: float, gap: float) -> tuple[IntArray, IntArray, EdgeSubset]:
        """The candidates within ``reach`` (<= radius) at ``pos`` as (owner, j), sorted, and which of the candidates
        they are; the same arrays while they are the same. Those within ``gap`` of the reach at the rebuild are
        checked (NeighbourSearch.gap): the others are as they were at the rebuild."""
        last = self._kept.get(reach)
        bands = self._bands_of(reach)
        kernel = _kernel()
        k = bands.reaching(gap)
        # inside = the rebuild's, the first k of the bands checked again: dx^2 + dy^2 <= reach^2 (_squared_distances)
        if last is None:
            inside = bands.inside.copy()
            kernel.verlet_update(pos, bands.i, bands.j, bands.index, k, 0, reach * reach, bands.inside, inside)
        else:
            inside = last[0]  # updated where it changes: only the last answer reads it
            changed = kernel.verlet_update(pos, bands.i, bands.j, bands.index, k, last[4], reach * reach,
                                           bands.inside, inside)
            last[4] = k  # (beyond the checked ones the flags are the rebuild's: this keeps the next reset short)
            if not changed:
                return last[1], last[2], last[3]  # the same pairs as before: the same arrays (callers cache by them)
        count = int(np.count_nonzero(inside))
        out = np.empty((3, count + 1), dtype=np.intp)  # one more: kernel.select writes before it counts
        kernel.select(inside, self.owner, self.cj, out[0], out[1], out[2])  # flatnonzero(inside), owner, cj by it
        keep, i, j = out[0, :count], out[1, :count], out[2, :count]
        subset = EdgeSubset(self.owner, self.cj, keep)
        self._kept[reach] = [inside, i, j, subset, k]
        return i, j, subset

    def within(self, pos: FloatArray, reach: float, gap: float) -> tuple[IntArray, IntArray]:
        """The candidates within ``reach`` at ``pos`` as (owner, j), sorted; the same arrays while they are the same."""
        i, j, _ = self.answer(pos, reach, gap)
        return i, j

    def subset(self, reach: float) -> EdgeSubset | None:
        """Which candidates the last :meth:`within` for ``reach`` kept (None before one)."""
        last = self._kept.get(reach)
        return None if last is None else last[3]


class NeighbourSearch:
    """:func:`close_pairs` for a fleet that moves a little each step: a Verlet list.

    Above DENSE_LIMIT robots :func:`grid_pairs` lists the candidate pairs within ``radius +
    skin`` once, sorted, and they are listed again when some robot has moved more than ``skin / 2``
    since, so no pair within ``radius`` can be missing. While no robot has moved more than
    ``m`` since the rebuild, no pair's distance has changed by more than ``2 m``: only the
    pairs whose distance at the rebuild was within ``2 m`` of the reach can have crossed it,
    and only theirs are checked (they are kept in bands of that distance, so the check
    starts with a few pairs after each rebuild and grows as the robots move). Pairs are
    those with dx^2 + dy^2 <= r^2, grid_pairs' test. While the pairs within a reach stay
    the same, :meth:`within` returns the same arrays, so that per-edge constants computed
    from them can be kept (agent.controller). :meth:`part` answers for some robots' rows
    alone (their candidates are a slice: sorted by owner), so that parts of a fleet can be
    sensed at once, on threads (tools.shards), after one :meth:`update`.
    """

    def __init__(self, radius: float, skin: float | None = None) -> None:
        self.radius = float(radius)
        self.skin = SKIN * self.radius if skin is None else float(skin)
        self.rebuilds = 0
        self.threads = 1  # a rebuild's (grid_pairs): those a big fleet steps on (tools.shards.Fleet)
        self._ref: FloatArray | None = None
        self._moved = 0.0  # largest distance a robot has moved since the rebuild (at the last update)
        empty = np.zeros(0, dtype=np.intp)
        self._all = _Candidates(empty, empty, np.zeros(0), empty, self.skin)
        self._parts: dict[tuple[int, int], _Candidates] = {}  # robots [a, b): their candidates, since the rebuild
        self._dense: tuple[bytes, FloatArray] | None = None  # a small fleet's positions (bytes) and distances

    def update(self, pos: FloatArray) -> bool:
        """Make the candidates valid for ``pos``; True if they were listed (again)."""
        if self._ref is not None and self._ref.shape == pos.shape and len(pos):
            moved2 = _kernel().moved_sq(pos, self._ref)  # max over robots of dx^2 + dy^2 (NaN if any is)
            # 0.49, not 0.5: room for rounding in grid_pairs' own distance test.
            if moved2 <= (0.49 * self.skin) ** 2:
                self._moved = moved2 ** 0.5
                return False
        ci, cj, d2 = grid_pairs(pos, self.radius + self.skin, self.threads)
        self._ref = pos.copy()
        self._moved = 0.0
        self._all = _Candidates(ci, cj, d2, ci, self.skin)
        self._parts = {}
        self.rebuilds += 1
        return True

    def gap(self) -> float:
        """How far from a reach a pair's distance at the rebuild may be for it to have crossed it since."""
        # Rounding room: distances here are computed to ~1e-16 relative, the margin is 1e-9.
        return 2.0 * self._moved + 1e-9 * (self.radius + self.skin)

    def within(self, pos: FloatArray, reach: float) -> tuple[IntArray, IntArray]:
        """Ordered pairs (i, j) with |r_i - r_j| <= reach (<= radius), sorted; after :meth:`update`."""
        return self._all.within(pos, reach, self.gap())

    def sensed(self, pos: FloatArray) -> tuple[IntArray, IntArray, EdgeSubset | None]:
        """:meth:`pairs` and, where they are from the candidates (:meth:`covers`), which of them (:meth:`subset`)."""
        if len(pos) <= DENSE_LIMIT or not math.isfinite(self.radius):
            i, j = self.near(pos, self.radius)
            return i, j, None
        self.update(pos)
        return self._all.answer(pos, self.radius, self.gap())

    def subset(self, reach: float) -> EdgeSubset | None:
        """Which candidates the last :meth:`within` for ``reach`` kept (None before one)."""
        return self._all.subset(reach)

    def part(self, a: int, b: int) -> _Candidates:
        """The candidates of robots [a, b), owners as rows from a: their ``within`` (with :meth:`gap`) answers for
        those robots (a slice of :meth:`within`'s pairs, owner - a) and ``subset`` as their own; after
        :meth:`update`. (No reference back to the search: a cycle would keep a big fleet's arrays until the
        garbage collector's next pass.)"""
        part = self._parts.get((a, b))
        if part is None:
            every = self._all
            ca, cb = np.searchsorted(every.ci, (a, b))
            ci = every.ci[ca:cb]
            part = self._parts[(a, b)] = _Candidates(ci, every.cj[ca:cb], every.ref_d2[ca:cb], ci - a, self.skin)
        return part

    def pairs(self, pos: FloatArray) -> tuple[IntArray, IntArray]:
        """What :func:`close_pairs` (pos, radius) gives, sorted by (i, j)."""
        i, j, _ = self.sensed(pos)
        return i, j

    def near(self, pos: FloatArray, reach: float) -> tuple[IntArray, IntArray]:
        """What :func:`close_pairs` (pos, reach) gives; up to DENSE_LIMIT robots from the distances of the
        last call while the positions are the same bits (a step's sensing, then its contacts)."""
        n = len(pos)
        if n < 2 or n > DENSE_LIMIT:
            return close_pairs(pos, reach)
        key = pos.tobytes()
        if self._dense is None or self._dense[0] != key:
            self._dense = key, _distances(pos)
        return _pairs_within(self._dense[1], reach)

    def covers(self, n: int, reach: float) -> bool:
        """Whether :meth:`within` can answer ``reach`` for n robots (after :meth:`pairs`)."""
        return n > DENSE_LIMIT and math.isfinite(self.radius) and reach <= self.radius


def _rows(pos: FloatArray, index: IntArray) -> FloatArray:
    """pos[index] of an (N, 2) array, compiled for big fleets (numpy's take costs less below a few hundred rows)."""
    if len(index) < 512:
        return pos.take(index, axis=0)  # = pos[index], three times faster for (N, 2)
    out = np.empty((len(index), 2))
    _kernel().gather_rows(pos, index, out)
    return out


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


def obstacle_points(pos: FloatArray, radius: float, centers: FloatArray,
                    radii: FloatArray) -> tuple[IntArray, IntArray, FloatArray]:
    """The obstacle points each robot perceives: (robot, obstacle) with the projection within ``radius``, sorted,
    and the projections."""
    if len(centers):
        proj, gap = obstacle_projections(pos, centers, radii)
        ob_owner, ob_id = (gap <= radius).nonzero()  # intp, fresh
        return ob_owner, ob_id, proj[ob_owner, ob_id]
    return _NO_OBSTACLES  # the same arrays every step: the controller keeps its edge constants by them


@functools.lru_cache(maxsize=64)
def _robots(a: int, b: int) -> IntArray:
    """Robot indices a .. b-1, read-only: made once, not every step."""
    return _frozen(np.arange(a, b, dtype=np.intp))


def sense(state: FloatArray, radius: float, centers: FloatArray, radii: FloatArray,
          search: NeighbourSearch | None = None) -> PerceptionBatch:
    """What every robot perceives: its own state, neighbours and obstacle points within range.

    ``search`` (for ``radius``) keeps the neighbour candidates from one step to the next.
    """
    pos = state[:, :2]
    n = len(state)
    if search is None:
        owner, nb = close_pairs(pos, radius)
        subset = None
    else:
        owner, nb, subset = search.sensed(pos)
    ob_owner, ob_id, ob_pos = obstacle_points(pos, radius, centers, radii)
    return PerceptionBatch(
        robots=_robots(0, n),
        state=state.copy(),
        nb_owner=owner,
        nb_robot=nb,
        nb_pos=_rows(pos, nb),
        ob_owner=ob_owner,
        ob_obstacle=ob_id,
        ob_pos=ob_pos,
        nb_subset=subset,
    )


def sense_rows(state: FloatArray, radius: float, centers: FloatArray, radii: FloatArray, search: NeighbourSearch,
               a: int, b: int) -> PerceptionBatch:
    """What robots [a, b) perceive (owners as rows from a): the rows of :func:`sense`'s batch, bit for bit.

    After ``search.update`` for ``state``'s positions (a search that :meth:`NeighbourSearch.covers` the
    radius); parts of a fleet can be sensed so at once, on threads (tools.shards).
    """
    pos = state[:, :2]
    owner, nb, subset = search.part(a, b).answer(pos, radius, search.gap())
    ob_owner, ob_id, ob_pos = obstacle_points(pos[a:b], radius, centers, radii)
    return PerceptionBatch(robots=_robots(a, b), state=state[a:b].copy(), nb_owner=owner,
                           nb_robot=nb, nb_pos=_rows(pos, nb), ob_owner=ob_owner, ob_obstacle=ob_id, ob_pos=ob_pos,
                           nb_subset=subset)
