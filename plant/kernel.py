"""The plant's per-step arithmetic compiled with numba: RK4 of Eq. 1, the wheel forces the drivers apply and the
Verlet list's distance checks.

Compiled into the same extension module as the control law (agent.kernel, agent.compiled
builds both), so the plant process, ``formation sim`` and the batched sweep run this one
code. Every value is what the numpy code it replaced gave, bit for bit (products and sums
one at a time, no fused multiply-add), except for the sines and cosines: agent.trig's, not
libm's (tests/test_plant_bits.py and tests/test_plant_kernel.py).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from ..agent.trig import sincos_into

BLOCK = 256  # robots whose stage angles go through one vectorized sine and cosine pass (in L1 with their results)

_F1, _F2 = types.Array(types.float64, 1, "A", readonly=True), types.Array(types.float64, 2, "A", readonly=True)
_I1 = types.Array(types.intp, 1, "A", readonly=True)
_B1 = types.Array(types.boolean, 1, "A", readonly=True)
_OF1, _OF2 = types.Array(types.float64, 1, "A"), types.Array(types.float64, 2, "A")
_OB1 = types.Array(types.boolean, 1, "A")
_OI1 = types.Array(types.intp, 1, "A")
# C-contiguous only, for an entry point whose one caller always has such arrays and whose loop numba vectorizes
# only over them (select: 8.2 us against 17.6 for 13,800 candidates).
_CB1, _CI1 = types.Array(types.boolean, 1, "C", readonly=True), types.Array(types.intp, 1, "C", readonly=True)
_OCI1, _OCB1 = types.Array(types.intp, 1, "C"), types.Array(types.boolean, 1, "C")
_CI8, _OCI8 = types.Array(types.int8, 1, "C", readonly=True), types.Array(types.int8, 1, "C")
# RK4 and the drivers take C-contiguous arrays (plant.dynamics and plant.world hand them such): their loops
# run in SIMD lanes over them and not over any-layout ones. The module does not check: a strided array is
# read wrong.
_C1, _C2 = types.Array(types.float64, 1, "C", readonly=True), types.Array(types.float64, 2, "C", readonly=True)
_OC1, _OC2 = types.Array(types.float64, 1, "C"), types.Array(types.float64, 2, "C")


@njit(inline="always")
def _rk4(state, f1, f2, dt, mass, inertia, wheel_base, out):
    """plant.dynamics.step into ``out``: classical RK4 under held wheel forces, robot by robot.

    Stage s's state is theta, v, omega of the start plus c_s times stage s-1's derivative
    (omega, a, alpha); x and y enter no stage. The increments are (k1 + 2 k2 + 2 k3 + k4),
    summed left to right, times dt / 6. BLOCK robots at a time: their states' columns copied
    into one contiguous block, their stage angles formed and their sines and cosines taken in
    one vectorized pass (agent.trig), then the stages summed; every loop over contiguous rows
    of one array runs in SIMD lanes (over the (N, 5) arrays themselves it did not: 13.3 us
    against 8.1 for 1,000 robots). A block of m robots has its four stage angles m apart, so
    that the pass takes only theirs: over the whole buffer it also took the sines of what the
    rest held, uninitialised memory whose NaNs and huge values went to fmod (7 % of a 5-robot
    plant's CPU).
    """
    half, full, sixth = 0.5 * dt, dt, dt / 6.0
    n = len(state)
    angle, sin, cos = np.empty(4 * BLOCK), np.empty(4 * BLOCK), np.empty(4 * BLOCK)
    cols = np.empty(5 * BLOCK)  # x, y, theta, v, omega of the block's robots, column after column
    src, dst = state.reshape(-1), out.reshape(-1)
    for start in range(0, n, BLOCK):
        m = min(BLOCK, n - start)
        rows = src[5 * start: 5 * (start + m)]
        for k in range(m):
            for c in range(5):
                cols[c * BLOCK + k] = rows[5 * k + c]
        w1, w2 = f1[start: start + m], f2[start: start + m]
        base, mass_, inertia_ = wheel_base[start: start + m], mass[start: start + m], inertia[start: start + m]
        for k in range(m):
            alpha = (base[k] * (w1[k] - w2[k])) / inertia_[k]
            th, om = cols[2 * BLOCK + k], cols[4 * BLOCK + k]
            angle[k] = th
            angle[m + k] = th + half * om
            angle[2 * m + k] = th + half * (om + half * alpha)
            angle[3 * m + k] = th + full * (om + half * alpha)
        sincos_into(angle[:4 * m], sin, cos)
        new = dst[5 * start: 5 * (start + m)]
        for k in range(m):
            u = w1[k] + w2[k]
            tau = base[k] * (w1[k] - w2[k])
            a = u / mass_[k]
            alpha = tau / inertia_[k]
            th, v, om = cols[2 * BLOCK + k], cols[3 * BLOCK + k], cols[4 * BLOCK + k]
            v2, om2 = v + half * a, om + half * alpha
            v3, om3 = v + half * a, om + half * alpha
            v4, om4 = v + full * a, om + full * alpha
            dx = v * cos[k] + (v2 * cos[m + k]) * 2.0
            dx = dx + (v3 * cos[2 * m + k]) * 2.0
            dx = dx + v4 * cos[3 * m + k]
            dy = v * sin[k] + (v2 * sin[m + k]) * 2.0
            dy = dy + (v3 * sin[2 * m + k]) * 2.0
            dy = dy + v4 * sin[3 * m + k]
            dth = ((om + om2 * 2.0) + om3 * 2.0) + om4
            dv = ((a + a * 2.0) + a * 2.0) + a
            dom = ((alpha + alpha * 2.0) + alpha * 2.0) + alpha
            new[5 * k] = cols[k] + dx * sixth
            new[5 * k + 1] = cols[BLOCK + k] + dy * sixth
            new[5 * k + 2] = th + dth * sixth
            new[5 * k + 3] = v + dv * sixth
            new[5 * k + 4] = om + dom * sixth


def rk4(state, f1, f2, dt, mass, inertia, wheel_base, out):
    """plant.dynamics.step into ``out`` (see _rk4)."""
    _rk4(state, f1, f2, dt, mass, inertia, wheel_base, out)


@njit(inline="always")
def _quantized(x, offset, scale, low, top):
    """A force as a CAN frame carries it (bus.can_frames.quantize_force): clipped to [low, top], then
    round((x - offset) / scale) * scale + offset, half to even as cantools' round."""
    x = _clip(x, low, top)
    return np.rint((x - offset) / scale) * scale + offset


@njit(inline="always")
def _clip(x, low, high):
    """numpy's clip of one number: max(x, low), then min(that, high); a NaN x is kept, a tie gives the bound."""
    m = x if (x != x or x > low) else low
    return m if (m != m or m < high) else high


@njit(inline="always")
def _clipped(x, limit):
    """A force as a motor driver applies it (plant.motor.apply): within +-limit."""
    return _clip(x, -limit, limit)


def quantize(x, offset, scale, low, top, out):
    """bus.can_frames.quantize_force of every element of ``x`` into ``out``."""
    for i in range(len(x)):
        out[i] = _quantized(x[i], offset, scale, low, top)


def clip_forces(f1, f2, limit, o1, o2):
    """plant.motor.apply: both wheels' forces within each robot's +-limit, into o1 and o2."""
    for i in range(len(f1)):
        o1[i] = _clipped(f1[i], limit[i])
        o2[i] = _clipped(f2[i], limit[i])


def drivers_apply(forces, received, enable, limit, now, watchdog, events, codes, f1, f2, faults):
    """plant.motor.DriverBank.applied: each driver's forces at ``now`` (its last command's within +-limit while
    fresh and enabled, else 0) into f1, f2, and its Fault bits (``events`` | ``codes`` of fresh, enabled, beyond
    the limit) into faults. One call where a dozen numpy calls for a fleet of a few robots took 35 us a step."""
    for i in range(len(limit)):
        lim = limit[i]
        a1, a2 = forces[0, i], forces[1, i]
        fresh = now - received[i] <= watchdog
        on = fresh and enable[i]
        f1[i] = _clipped(a1 if on else 0.0, lim)
        f2[i] = _clipped(a2 if on else 0.0, lim)
        beyond = abs(a1) > lim or abs(a2) > lim
        faults[i] = events[i] | codes[(1 if fresh else 0) + (2 if enable[i] else 0) + (4 if beyond else 0)]


def drive(c1, c2, offset, scale, low, top, limit, state, dt, mass, inertia, wheel_base, integrate, f1, f2, out):
    """The commanded wheel forces c1, c2 as their CAN frame carries them and the drivers apply them, into f1, f2
    (quantize, then clip_forces); then, if ``integrate``, rk4 under them into ``out``. One call for the three:
    formation sim's shards run it between two kernel calls of the control law (tools.shards)."""
    for i in range(len(c1)):
        lim = limit[i]
        f1[i] = _clipped(_quantized(c1[i], offset, scale, low, top), lim)
        f2[i] = _clipped(_quantized(c2[i], offset, scale, low, top), lim)
    if integrate:
        _rk4(state, f1, f2, dt, mass, inertia, wheel_base, out)


def moved_sq(pos, ref):
    """The largest dx^2 + dy^2 of a robot from ``ref`` to ``pos`` (NaN if any is NaN, as numpy.max)."""
    top = -math.inf
    for r in range(len(pos)):
        dx = pos[r, 0] - ref[r, 0]
        dy = pos[r, 1] - ref[r, 1]
        d2 = dx * dx + dy * dy
        if d2 != d2:
            return d2
        if d2 > top:
            top = d2
    return top


def verlet_update(pos, i, j, index, count, checked, reach_sq, base, inside):
    """``inside``, the last answer (``base`` with the first ``checked`` of ``index`` tested), made ``base`` with the
    first ``count`` tested at ``pos``: inside[index[t]] = (|pos[j[t]] - pos[i[t]]|^2 <= reach_sq) for t < count,
    and base's again for count <= t < checked; whether any changed. Only those are touched, not every candidate
    (NeighbourSearch's arrays, all but ``pos`` contiguous)."""
    changed = False
    for t in range(count):
        dx = pos[j[t], 0] - pos[i[t], 0]
        dy = pos[j[t], 1] - pos[i[t], 1]
        now = dx * dx + dy * dy <= reach_sq
        r = index[t]
        if inside[r] != now:
            inside[r] = now
            changed = True
    for t in range(count, checked):
        r = index[t]
        if inside[r] != base[r]:
            inside[r] = base[r]
            changed = True
    return changed


def select(inside, ci, cj, keep, i, j):
    """The candidates inside, in order: their indices into ``keep``, their pairs into ``i``, ``j``.

    Written without a branch (each candidate is written, the count advances if it is inside):
    the outputs need one element more than there are candidates inside. Contiguous arrays only
    (SIGNATURES: NeighbourSearch.within's are).
    """
    m = 0
    for t in range(len(inside)):
        keep[m] = t
        i[m] = ci[t]
        j[m] = cj[t]
        m += 1 if inside[t] else 0


def band_count(d2, reach, inv_width, bands, band, inside, counts):
    """NeighbourSearch's bands of a rebuild's candidates (plant.sensing._Bands): for each candidate of squared
    distance ``d2`` its band, floor(|sqrt(d2) - reach| * inv_width), or ``bands`` from there on (and for NaN:
    never checked), and whether it is within the reach; ``counts`` (``bands`` + 1 long, zeros) the candidates of
    each band and, last, beyond. numpy's np.minimum(np.floor(gap * inv_width), bands) and d2 <= reach^2, the same
    bits. The first loop has no branch and no scatter, so that it runs in SIMD lanes (8 -> ns a candidate)."""
    reach_sq = reach * reach
    top = float(bands)
    for t in range(len(d2)):
        q = d2[t]
        b = np.floor(abs(math.sqrt(q) - reach) * inv_width)
        band[t] = np.int8(b if b < top else top)
        inside[t] = q <= reach_sq
    for t in range(len(band)):
        counts[band[t]] += 1


def band_fill(band, ci, cj, starts, index, i, j):
    """The candidates of band_count's bands, band by band and in index order within one (a stable sort by band;
    ``starts``: where each band begins, consumed), into ``index`` and their pairs into ``i``, ``j``."""
    bands = len(starts)
    for t in range(len(band)):
        k = band[t]
        if k < bands:
            e = starts[k]
            index[e] = t
            i[e] = ci[t]
            j[e] = cj[t]
            starts[k] = e + 1


def gather_rows(pos, index, out):
    """out[t] = pos[index[t]] of an (N, 2) array (numpy's pos.take(index, axis=0))."""
    for t in range(len(index)):
        r = index[t]
        out[t, 0] = pos[r, 0]
        out[t, 1] = pos[r, 1]


def grid_cells(x, y, x0, y0, inv_w, ncy, cell, start, order, xs, ys):
    """The points in square cells of width 1 / inv_w from (x0, y0), ncy to a column: each point's ``cell``, the
    points cell by cell in ``order`` (a cell's in index order), their x and y so in ``xs``, ``ys``, and where each
    cell's begin in ``start`` (one more than there are cells, the last the count). x - x0, y - y0 >= 0
    (plant.sensing.grid_pairs)."""
    ncell = len(start) - 1
    ncx = ncell // ncy
    for c in range(ncell + 1):
        start[c] = 0
    for i in range(len(x)):
        cx = min(int((x[i] - x0) * inv_w), ncx - 1)
        cy = min(int((y[i] - y0) * inv_w), ncy - 1)
        cell[i] = cx * ncy + cy
        start[cell[i] + 1] += 1
    for c in range(ncell):
        start[c + 1] += start[c]
    fill = start[:ncell].copy()
    for i in range(len(x)):
        t = fill[cell[i]]
        order[t] = i
        xs[t] = x[i]
        ys[t] = y[i]
        fill[cell[i]] += 1


# grid_count and grid_fill scan the 3 x 3 cells around a point with the loop written out in each: as an inlined
# helper the same loop took twice as long (numba's inlining; 1.2 against 0.6 ms for 10,000 robots).
def grid_count(x, y, r2, ncy, cell, start, xs, ys, a, b, counts):
    """``counts[i]``: the points j != i with dx^2 + dy^2 <= r2 from point i (after grid_cells), for the points
    a <= i < b; their total.

    The 3 x 3 cells around a point's: each column's three cells are one run of the cell order.
    """
    ncx = (len(start) - 1) // ncy
    total = 0
    for i in range(a, b):
        cx, cy = cell[i] // ncy, cell[i] % ncy
        lo_y, hi_y = max(cy - 1, 0), min(cy + 2, ncy)
        xi, yi = x[i], y[i]
        m = 0
        for gx in range(max(cx - 1, 0), min(cx + 2, ncx)):
            for t in range(start[gx * ncy + lo_y], start[gx * ncy + hi_y]):
                dx = xs[t] - xi
                dy = ys[t] - yi
                m += dx * dx + dy * dy <= r2  # a bool added: no branch (a conditional expression is one)
        counts[i] = m - 1  # not i itself
        total += m - 1
    return total


def grid_fill(x, y, r2, ncy, cell, start, order, xs, ys, room, a, b, e, ci, cj, d2):
    """The pairs grid_count counted for the points a <= i < b, sorted by (i, j), into ``ci``, ``cj`` from ``e``
    on, with their dx^2 + dy^2 (dx = x[j] - x[i]) into ``d2``; ``room``: the most points in any 3 x 3 cells (each
    is written, kept or not)."""
    ncx = (len(start) - 1) // ncy
    buf = np.empty(room + 1, dtype=np.intp)
    for i in range(a, b):
        cx, cy = cell[i] // ncy, cell[i] % ncy
        lo_y, hi_y = max(cy - 1, 0), min(cy + 2, ncy)
        xi, yi = x[i], y[i]
        m = 0
        for gx in range(max(cx - 1, 0), min(cx + 2, ncx)):
            for t in range(start[gx * ncy + lo_y], start[gx * ncy + hi_y]):
                dx = xs[t] - xi
                dy = ys[t] - yi
                buf[m] = order[t]
                m += dx * dx + dy * dy <= r2
        for u in range(1, m):  # insertion sort: a few tens of neighbours
            v = buf[u]
            w = u - 1
            while w >= 0 and buf[w] > v:
                buf[w + 1] = buf[w]
                w -= 1
            buf[w + 1] = v
        for u in range(m):
            j = buf[u]
            if j != i:
                dx = x[j] - xi
                dy = y[j] - yi
                ci[e] = i
                cj[e] = j
                d2[e] = dx * dx + dy * dy
                e += 1


# The entry points and the one set of argument types each is compiled for (agent.compiled).
SIGNATURES = {
    "rk4": types.void(_C2, _C1, _C1, types.float64, _C1, _C1, _C1, _OC2),
    "quantize": types.void(_F1, types.float64, types.float64, types.float64, types.float64, _OF1),
    "clip_forces": types.void(_F1, _F1, _F1, _OF1, _OF1),
    "drivers_apply": types.void(_C2, _C1, _CB1, _C1, types.float64, types.float64, _CI1, _CI1, _OC1, _OC1, _OCI1),
    "drive": types.void(_C1, _C1, types.float64, types.float64, types.float64, types.float64, _C1, _C2, types.float64,
                        _C1, _C1, _C1, types.boolean, _OC1, _OC1, _OC2),
    "moved_sq": types.float64(_F2, _F2),
    "verlet_update": types.boolean(_F2, _CI1, _CI1, _CI1, types.intp, types.intp, types.float64, _CB1, _OCB1),
    "select": types.void(_CB1, _CI1, _CI1, _OCI1, _OCI1, _OCI1),
    "band_count": types.void(_C1, types.float64, types.float64, types.intp, _OCI8, _OCB1, _OCI1),
    "band_fill": types.void(_CI8, _CI1, _CI1, _OCI1, _OCI1, _OCI1, _OCI1),
    "gather_rows": types.void(_F2, _I1, _OF2),
    "grid_cells": types.void(_C1, _C1, types.float64, types.float64, types.float64, types.intp, _OCI1, _OCI1, _OCI1,
                             _OC1, _OC1),
    "grid_count": types.intp(_C1, _C1, types.float64, types.intp, _CI1, _CI1, _C1, _C1, types.intp, types.intp,
                             _OCI1),
    "grid_fill": types.void(_C1, _C1, types.float64, types.intp, _CI1, _CI1, _CI1, _C1, _C1, types.intp, types.intp,
                            types.intp, types.intp, _OCI1, _OCI1, _OC1),
}
