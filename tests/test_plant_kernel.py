"""The plant's compiled kernels (plant.kernel) give the bits of a plain numpy reference on random inputs.

The references are the numpy code the kernels replaced: RK4 of Eq. 1 as whole-array
operations, numpy's clip and the CAN frame's quantization as numpy ufuncs, the Verlet list's
largest displacement and its distance test. Both ways of
running the kernels (agent.compiled: the ahead-of-time module, numba's JIT) are checked,
on random states and on the edge cases: no robot, one robot, robots at the same point,
robots exactly at the sensing radius, NaN and infinite values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from formation.agent import controller
from formation.bus.can_frames import force_quantum, quantize_force
from formation.plant import dynamics, motor, sensing
from formation.plant.kernel import BLOCK
from formation.plant.world import World


ROOT = Path(__file__).resolve().parent.parent


def _sin_cos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The kernels' sine and cosine of every x (agent.trig)."""
    s, c = np.empty_like(x), np.empty_like(x)
    (controller._kernel or controller.load_kernel()).sin_cos(x, s, c)
    return s, c


def reference_step(state, f1, f2, dt, mass, inertia, wheel_base):
    """RK4 as numpy did it before plant.kernel, stage by stage over every robot at once, with agent.trig's sine and
    cosine (libm's before)."""
    u, tau = f1 + f2, wheel_base * (f1 - f2)
    a, alpha = u / mass, tau / inertia
    th, v, om = state[:, 2], state[:, 3], state[:, 4]
    stages = [(th, v, om)]
    for c in (0.5 * dt, 0.5 * dt, dt):
        stages.append((th + c * stages[-1][2], v + c * a, om + c * alpha))
    trig = [_sin_cos(ts) for ts, _, _ in stages]
    k = [np.stack([vs * cos, vs * sin, oms, np.broadcast_to(a, vs.shape),
                   np.broadcast_to(alpha, vs.shape)]) for (ts, vs, oms), (sin, cos) in zip(stages, trig)]
    acc = k[0] + k[1] * 2.0
    acc = acc + k[2] * 2.0
    acc = acc + k[3]
    return state + (acc * (dt / 6.0)).T


def _bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)
odd = st.one_of(finite, st.sampled_from([0.0, -0.0, np.inf, -np.inf, -np.nan, 1e300, -1e-300, 5e-324]))


@settings(max_examples=150, deadline=None)
@given(n=st.integers(0, 40), data=st.data(), dt=st.sampled_from([0.005, 0.1, 1.7]),
       special=st.booleans())
def test_rk4_gives_the_bits_of_the_numpy_reference(kernel, n: int, data, dt: float, special: bool) -> None:
    el = odd if special else finite
    state = data.draw(hnp.arrays(np.float64, (n, 5), elements=el))
    f1, f2 = (data.draw(hnp.arrays(np.float64, n, elements=el)) for _ in range(2))
    mass, inertia, base = (data.draw(hnp.arrays(np.float64, n, elements=st.floats(0.05, 5.0))) for _ in range(3))
    with np.errstate(all="ignore"):
        want = reference_step(state, f1, f2, dt, mass, inertia, base)
        got = dynamics.step(state, f1, f2, dt, mass, inertia, base)
    assert got.shape == want.shape and got.dtype == want.dtype
    if special:  # NaNs of several payloads: which one an operation returns is no result of the law's
        want, got = np.where(np.isnan(want), np.nan, want), np.where(np.isnan(got), np.nan, got)
    assert _bits(got) == _bits(want)


def test_rk4_over_several_blocks_of_stage_angles(kernel) -> None:
    """Fleets beyond plant.kernel.BLOCK robots (their angles in several vectorized passes, the last one short), with
    odd values and angles beyond agent.trig.SMALL among them."""
    rng = np.random.default_rng(9)
    n = 2 * BLOCK + 37
    state = rng.normal(size=(n, 5)) * [5.0, 5.0, 40.0, 2.0, 20.0]
    state[::53, 2] = [1e7, -3e6, np.inf, -np.nan, -0.0, 1e300, 2e6, 5e-324, 1.5, -1e9, 0.0][: len(state[::53])]
    f1, f2 = rng.normal(size=n) * 10, rng.normal(size=n) * 10
    mass, inertia, base = rng.uniform(0.5, 3, n), rng.uniform(0.1, 1, n), rng.uniform(0.2, 0.8, n)
    with np.errstate(all="ignore"):
        want = reference_step(state, f1, f2, 0.005, mass, inertia, base)
        got = dynamics.step(state, f1, f2, 0.005, mass, inertia, base)
    assert _bits(got) == _bits(want)


def test_rk4_takes_any_layout_and_scalar_parameters(kernel) -> None:
    rng = np.random.default_rng(4)
    state = np.asfortranarray(rng.normal(size=(7, 5)))
    f1, f2 = rng.normal(size=14)[::2], rng.normal(size=7)
    want = reference_step(np.ascontiguousarray(state), f1.copy(), f2, 0.005, np.full(7, 1.5), np.full(7, 0.3),
                          np.full(7, 0.5))
    assert _bits(dynamics.step(state, f1, f2, 0.005, 1.5, 0.3, np.float64(0.5))) == _bits(want)
    out = np.zeros((7, 10))[:, ::2]  # strided: the kernel writes a contiguous array, then its values go here
    assert dynamics.step(state, f1, f2, 0.005, 1.5, 0.3, np.float64(0.5), out=out) is out
    assert _bits(np.ascontiguousarray(out)) == _bits(want)


def reference_quantize(f: np.ndarray) -> np.ndarray:
    """The CAN frame's quantization as numpy ufuncs did it before plant.kernel (clip, then cantools' round)."""
    offset, scale, low, top = force_quantum()
    x = np.clip(f, low, top)
    return np.rint((x - offset) / scale) * scale + offset


# Forces on the limits and halfway between two quanta (cantools rounds half to even), besides the odd values.
forces = st.one_of(odd, st.sampled_from([20.0, -20.0, 10.0, 0.0005, -0.0005, 0.0015, 1.2345, 40.0, -40.0]))
limits = st.sampled_from([20.0, 10.0, 0.0, -0.0, np.inf, np.nan, 1e-300])


@settings(max_examples=150, deadline=None)
@given(n=st.integers(0, 30), data=st.data())
def test_quantize_and_clip_give_the_bits_of_numpy(kernel, n: int, data) -> None:
    f1, f2 = (data.draw(hnp.arrays(np.float64, n, elements=forces)) for _ in range(2))
    lim = data.draw(hnp.arrays(np.float64, n, elements=limits))
    with np.errstate(all="ignore"):
        assert _bits(quantize_force(f1)) == _bits(reference_quantize(f1))
        got = motor.apply(f1, f2, lim)
        want = (np.clip(f1, -lim, lim), np.clip(f2, -lim, lim))
    assert _bits(got[0]) == _bits(want[0]) and _bits(got[1]) == _bits(want[1])


def test_clip_ties_and_signed_zeros_are_numpys(kernel) -> None:
    """Every pair of a force and a limit from the odd values: ties at the bounds give the bound, as numpy's clip."""
    values = np.array([0.0, -0.0, 20.0, -20.0, 10.0, np.inf, -np.inf, np.nan, 5e-324])
    f, lim = (a.ravel() for a in np.meshgrid(values, np.abs(values)))
    with np.errstate(all="ignore"):
        got = motor.apply(f, -f, lim)
        want = np.clip(f, -lim, lim), np.clip(-f, -lim, lim)
        assert _bits(got[0]) == _bits(want[0]) and _bits(got[1]) == _bits(want[1])
        assert _bits(quantize_force(f)) == _bits(reference_quantize(f))


@settings(max_examples=100, deadline=None)
@given(n=st.integers(1, 30), data=st.data(), integrate=st.booleans())
def test_drive_is_quantize_then_the_drivers_then_rk4(kernel, n: int, data, integrate: bool) -> None:
    """World.drive (one kernel call, formation sim's shards) equals its three steps done one after another."""
    world = World(_robots(n))
    world.state = data.draw(hnp.arrays(np.float64, (n, 5), elements=finite))
    world.force_limit = data.draw(hnp.arrays(np.float64, n, elements=limits))
    c1, c2 = (data.draw(hnp.arrays(np.float64, n, elements=forces)) for _ in range(2))
    f1, f2 = np.full(n, 7.0), np.full(n, 7.0)
    out = np.full((n, 5), 7.0) if integrate else None
    with np.errstate(all="ignore"):
        w1, w2 = world.apply_commands(quantize_force(c1), quantize_force(c2))
        want = np.empty_like(world.state)
        world.integrate(w1, w2, want)
        world.drive(c1, c2, f1, f2, out)
    assert _bits(f1) == _bits(w1) and _bits(f2) == _bits(w2)
    if integrate:
        assert _bits(out) == _bits(want)


def test_forces_of_other_lengths_are_refused_not_read_past(kernel) -> None:
    """The kernels check no bounds: motor.apply and World.drive refuse arrays that do not fit, with one error."""
    world = World(_robots(3))
    with pytest.raises(ValueError, match="wheel forces"):
        motor.apply(np.zeros(3), np.zeros(2), np.ones(3))
    with pytest.raises(ValueError, match="wheel forces"):
        motor.apply(np.zeros((3, 1)), np.zeros((3, 1)), np.ones(3))
    with pytest.raises(ValueError, match="3 robots"):
        world.drive(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(2), None)
    with pytest.raises(ValueError, match="3 robots"):
        world.drive(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((2, 5)))


def test_drive_reads_strided_commands_and_refuses_strided_outputs(kernel) -> None:
    """The kernel takes C-contiguous arrays only and does not check: World.drive copies strided inputs and refuses
    strided outputs (a copy of those would lose what the kernel writes)."""
    world = World(_robots(4))
    c = np.array([[1.0, 9.0], [-2.5, 9.0], [30.0, 9.0], [0.25, 9.0]])
    f1, f2, want1, want2 = (np.empty(4) for _ in range(4))
    world.drive(c[:, 0], c[:, 0] * 2, f1, f2, None)
    world.drive(c[:, 0].copy(), c[:, 0] * 2, want1, want2, None)
    assert _bits(f1) == _bits(want1) and _bits(f2) == _bits(want2)
    with pytest.raises(ValueError, match="C-contiguous"):
        world.drive(c[:, 0], c[:, 0], np.empty(8)[::2], f2, None)
    with pytest.raises(ValueError, match="C-contiguous"):
        world.drive(c[:, 0], c[:, 0], f1, f2, np.empty((4, 10))[:, ::2])


def _robots(n: int):
    """A scenario of n robots (the lattice's), for a World."""
    from formation.bus.scenario import read_scenario

    return read_scenario(ROOT / "scenarios" / "lattice.toml", [f"formation.lattice.count={n}"])[0]


@settings(max_examples=150, deadline=None)
@given(n=st.integers(1, 30), data=st.data(), nan=st.booleans())
def test_moved_sq_is_numpys_largest_displacement(kernel, n: int, data, nan: bool) -> None:
    pos = data.draw(hnp.arrays(np.float64, (n, 2), elements=finite))
    ref = data.draw(hnp.arrays(np.float64, (n, 2), elements=finite))
    if nan:
        pos[data.draw(st.integers(0, n - 1)), data.draw(st.integers(0, 1))] = np.nan
    moved = pos - ref
    want = float(np.max(moved[:, 0] ** 2 + moved[:, 1] ** 2))
    got = kernel.moved_sq(pos, ref)
    assert np.float64(got).tobytes() == np.float64(want).tobytes() or (np.isnan(got) and np.isnan(want))


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 25), data=st.data(), reach=st.sampled_from([0.0, 0.5, 1.0, 2.0]))
def test_verlet_update_is_the_numpy_distance_test(kernel, n: int, data, reach: float) -> None:
    """verlet_update makes the last answer (the rebuild's flags, the first ``checked`` candidates tested when) the
    rebuild's with the first ``count`` tested now, more or fewer than before, and says whether it changed."""
    # positions on a 0.5 grid: robots at the same point and exactly at the reach, besides random ones
    grid = st.integers(-4, 4).map(lambda k: 0.5 * k)
    pos = data.draw(hnp.arrays(np.float64, (n, 2), elements=st.one_of(grid, finite.map(lambda x: x / 300.0))))
    pairs = [(a, b) for a in range(n) for b in range(n) if a != b]
    ci = np.array([a for a, _ in pairs], dtype=np.intp)
    cj = np.array([b for _, b in pairs], dtype=np.intp)
    c = len(ci)
    base = data.draw(hnp.arrays(np.bool_, c))
    order = np.array(data.draw(st.permutations(range(c))), dtype=np.intp).reshape(-1)
    count, checked = data.draw(st.integers(0, c)), data.draw(st.integers(0, c))
    i, j = ci.take(order), cj.take(order)
    want = base.copy()
    want[order[:count]] = sensing._squared_distances(pos, i[:count], j[:count]) <= reach * reach
    last = base.copy()
    last[order[:checked]] = data.draw(hnp.arrays(np.bool_, checked))  # what they were when last tested
    inside = last.copy()
    changed = kernel.verlet_update(pos, i, j, order, count, checked, reach * reach, base, inside)
    assert np.array_equal(inside, want)
    assert changed == (not np.array_equal(last, want))


@pytest.mark.parametrize("n", [65, 300])
def test_neighbour_search_after_robots_move_back(kernel, n: int) -> None:
    """Robots that move away and come back (fewer candidates checked than at the last step): the pairs are
    close_pairs' at every step, the same arrays while they are the same pairs."""
    rng = np.random.default_rng(n)
    start = rng.uniform(0.0, 0.8 * np.sqrt(n), size=(n, 2))  # pairs at every distance from the reach
    search = sensing.NeighbourSearch(1.0)  # skin 0.1: rebuilt when a robot has moved 0.049
    push = rng.uniform(-0.7, 0.7, size=start.shape) * (np.arange(n) % 4 == 0)[:, None]  # |push| < 1
    last = None
    for step, a in enumerate([0.0, 0.02, 0.045, 0.01, 0.0, 0.03, 0.0, 0.0]):  # out, back, out, back
        pos = start + a * push
        i, j = search.pairs(pos)
        want = sensing.close_pairs(pos, 1.0)
        assert np.array_equal(i, want[0]) and np.array_equal(j, want[1]), step
        if last is not None and np.array_equal(last[0], i) and np.array_equal(last[1], j):
            assert i is last[0] and j is last[1], step
        last = (i, j)
    assert search.rebuilds == 1  # every step within the skin of the first: the bands did the work


def _numpy_bands(d2: np.ndarray, reach: float, skin: float, ci: np.ndarray, cj: np.ndarray) -> tuple:
    """plant.sensing._Bands.of as numpy did it before the band kernels: a stable argsort by band."""
    width = skin / sensing.BANDS
    band = np.minimum(np.floor(np.abs(np.sqrt(d2) - reach) * (1.0 / width)), sensing.BANDS).astype(np.int8)
    order = np.argsort(band, kind="stable")
    ends = np.searchsorted(band[order], np.arange(1, sensing.BANDS + 1))
    index = order[: ends[-1]]
    return d2 <= reach * reach, index, ci.take(index), cj.take(index), ends


@settings(max_examples=200, deadline=None)
@given(data=st.data(), c=st.integers(0, 300), reach=st.sampled_from([0.0, 0.5, 1.0, 2.0]),
       skin=st.sampled_from([0.05, 0.1, 0.2]))
def test_bands_are_numpys_stable_sort_by_band(kernel, data, c: int, reach: float, skin: float) -> None:
    """A rebuild's bands (plant.sensing._Bands.of: band_count, band_fill) on squared distances at the reach, at
    band edges, at zero, beyond the skin and random: the same bands, order and ends as the numpy code."""
    width = skin / sensing.BANDS
    edges = st.integers(0, sensing.BANDS + 2).map(lambda k: (reach + k * width) ** 2)
    inner = st.integers(0, sensing.BANDS + 2).map(lambda k: max(reach - k * width, 0.0) ** 2)
    d2 = data.draw(hnp.arrays(np.float64, c, elements=st.one_of(edges, inner, st.floats(0.0, 9.0))))
    ci = np.array(data.draw(st.lists(st.integers(0, 50), min_size=c, max_size=c)), dtype=np.intp)
    cj = (ci + 1 + np.arange(c)) % 97
    got = sensing._Bands.of(d2, reach, skin, ci, cj)
    inside, index, i, j, ends = _numpy_bands(d2, reach, skin, ci, cj)
    assert np.array_equal(got.inside, inside) and np.array_equal(got.index, index)
    assert np.array_equal(got.i, i) and np.array_equal(got.j, j) and np.array_equal(got.ends, ends)
    assert got.index.dtype == got.i.dtype == got.j.dtype == np.intp


@pytest.mark.parametrize("n", [65, 300])
def test_neighbour_search_equals_close_pairs_at_the_radius_and_at_one_point(kernel, n: int) -> None:
    """Robots on a unit grid sensing 2.0 (pairs exactly at the radius), some at one point, moving a little."""
    side = int(np.ceil(np.sqrt(n)))
    g = np.arange(n)
    pos = np.stack([g % side, g // side], axis=1).astype(float)
    pos[1] = pos[0]
    pos[5] = pos[0]
    search = sensing.NeighbourSearch(2.0)
    rng = np.random.default_rng(n)
    for step in range(30):
        i, j = search.pairs(pos)
        want = sensing.close_pairs(pos, 2.0)
        assert np.array_equal(i, want[0]) and np.array_equal(j, want[1]), step
        pos = pos + rng.normal(scale=0.004, size=pos.shape) * (g % 3 == 0)[:, None]
    assert search.rebuilds >= 1


@settings(max_examples=100, deadline=None)
@given(data=st.data(), n=st.integers(0, 40))
def test_take_two_is_two_numpy_takes(kernel, data, n: int) -> None:
    """agent.kernel.take_two (the kept candidates' d_ij and K_ij, agent.controller.neighbour_terms) in one pass."""
    a, b = (data.draw(hnp.arrays(np.float64, n, elements=odd)) for _ in range(2))
    index = np.array(data.draw(st.lists(st.integers(0, n - 1), max_size=60)) if n else [], dtype=np.intp)
    got_a, got_b = np.empty(len(index)), np.empty(len(index))
    kernel.take_two(a, b, index, got_a, got_b)
    assert _bits(got_a) == _bits(a.take(index)) and _bits(got_b) == _bits(b.take(index))


def _tree(pos: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scipy's k-d tree's pairs (plant.sensing's fallback) and their dx^2 + dy^2: what grid_pairs must give."""
    i, j = sensing._kd_tree_pairs(pos, radius)
    return i, j, sensing._squared_distances(pos, i, j)


@settings(max_examples=150, deadline=None)
@given(data=st.data(), n=st.integers(2, 200), radius=st.floats(0.01, 30.0))
def test_grid_pairs_are_the_k_d_trees(kernel, data, n: int, radius: float) -> None:
    """plant.sensing.grid_pairs (the Verlet list's rebuild) lists the k-d tree's pairs, sorted, with the same d^2,
    on random fleets: spread or bunched, some at one point, some on a grid at exactly the radius."""
    xy = data.draw(hnp.arrays(np.float64, (n, 2), elements=st.floats(-50, 50)))
    if data.draw(st.booleans()):  # a grid of spacing radius: pairs at exactly it
        g = np.arange(n)
        xy = np.stack([g % 7, g // 7], axis=1) * radius + data.draw(st.sampled_from([0.0, 3.3, -1e3]))
    same = data.draw(st.lists(st.integers(0, n - 1), max_size=5))
    xy[same] = xy[0]
    got, want = sensing.grid_pairs(xy, radius), _tree(xy, radius)
    for g, w in zip(got, want):
        assert _bits(g) == _bits(w)


def test_grid_pairs_in_parts_on_threads_are_the_same_bits(kernel, monkeypatch: pytest.MonkeyPatch) -> None:
    """A rebuild's rows counted and filled in parts on threads (NeighbourSearch.threads, set by tools.shards.Fleet)
    lists the same pairs in the same places as one thread: a moved lattice, a bunched random fleet, parts of one
    robot and more threads than rows."""
    rng = np.random.default_rng(11)
    g = np.arange(3000)
    lattice = np.stack([g % 55, g // 55], axis=1) + rng.normal(scale=0.05, size=(3000, 2))
    bunched = rng.normal(scale=2.0, size=(400, 2))
    bunched[5:9] = bunched[4]
    for pos, radius in ((lattice, 1.65), (bunched, 0.7), (lattice[:6], 1.65)):
        want = sensing.grid_pairs(pos, radius)
        assert len(want[0]) and all(_bits(a) == _bits(b) for a, b in zip(want, _tree(pos, radius)))
        for part, threads in ((1000, 2), (7, 3), (1, 5), (1, 64)):
            monkeypatch.setattr(sensing, "GRID_PART_ROBOTS", part)
            got = sensing.grid_pairs(pos, radius, threads)
            assert all(_bits(a) == _bits(b) for a, b in zip(got, want)), (len(pos), part, threads)
    search = sensing.NeighbourSearch(1.5)
    search.threads = 3
    monkeypatch.setattr(sensing, "GRID_PART_ROBOTS", 100)
    assert search.update(lattice) and all(_bits(a) == _bits(b) for a, b in
                                          zip(search.pairs(lattice), sensing.close_pairs(lattice, 1.5)))


def test_grid_pairs_of_a_lattice_and_the_fleets_the_grid_leaves_to_the_tree(kernel,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A 3,000-robot lattice moved a little (in the grid, not the tree); robots spread over far more cells than
    there are robots (the k-d tree's); non-finite positions raise as the tree does; fewer than two robots have no
    pairs."""
    rng = np.random.default_rng(7)
    g = np.arange(3000)
    pos = np.stack([g % 55, g // 55], axis=1) + rng.normal(scale=0.05, size=(3000, 2))
    want = _tree(pos, 1.65)
    with monkeypatch.context() as m:
        m.setattr(sensing, "_kd_tree_pairs", None)  # the grid's own answer
        got = sensing.grid_pairs(pos, 1.65)
    assert all(_bits(a) == _bits(b) for a, b in zip(got, want)) and len(got[0]) > 7 * 3000
    with monkeypatch.context() as m:  # more cells a side than the grid's rounding margin covers: the tree's
        m.setattr(sensing, "GRID_SIDE", 20)
        m.setattr(sensing, "_grid", None)
        assert all(_bits(a) == _bits(b) for a, b in zip(sensing.grid_pairs(pos, 1.65), want))
    sparse = rng.uniform(-1e9, 1e9, size=(300, 2))
    sparse[1] = sparse[0] + 0.5
    assert [a.tolist() for a in sensing.grid_pairs(sparse, 1.0)[:2]] == [[0, 1], [1, 0]]
    for bad in (np.nan, np.inf):
        pos[17, 1] = bad
        with pytest.raises(ValueError, match="finite"):
            sensing.grid_pairs(pos, 1.65)
    for few in (np.zeros((0, 2)), np.zeros((1, 2))):
        assert all(len(a) == 0 for a in sensing.grid_pairs(few, 1.0))
