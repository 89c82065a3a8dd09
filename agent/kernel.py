"""The control law's arithmetic per robot and edge, compiled with numba: the one implementation of Eq. 2-3, 11-14.

agent.controller prepares a batch's arrays (edge constants, gains) and calls these
kernels; ``tanh`` runs between them as numpy's own (its SIMD code gives other bits than
libm's), so every bit is what the numpy law gave: products and quotients, sums in edge
order from +0 (as ``numpy.bincount``), ``sqrt`` and libm's ``fmod``, ``maximum``/``minimum``
with NaN propagated (tests/test_control_reference.py); except ``atan2``, ``cos`` and ``sin``,
which are agent.trig's (vectorized, the same bits on every CPU), not libm's.
A batch of one robot (an agent) and of N robots (``formation sim``) give the same bits per
robot. The entry points are plain functions compiled for one set of argument types each
(:data:`SIGNATURES`, any memory layout) by agent.compiled, ahead of time into an extension
module that processes load without numba, or by numba's JIT where that cannot be built.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

from .controller import (DDPHI, DDPHI_ALPHA, DDPHI_LIMIT, DPHI, DPHI_ALPHA, DPHI_LIMIT, E, ESCAPE, ESCAPE_FORCE,
                         ESCAPE_SIGN, ESCAPE_TIME, ESCAPING, F1, F2, HELD, HOLD, INERTIA, K_D, K_V, LIMIT, MASS,
                         NEG_DDPHI_LIMIT, NEG_DPHI_LIMIT, NEG_K_P, OBSTACLE_CONTACT, PHI, ROBOT_CONTACT, SAFETY_BRAKE,
                         SAFETY_DECEL, SAFETY_GAIN, SAFETY_GAP, SATURATED, STUCK, STUCK_SPEED, STUCK_TANH, STUCK_TIME,
                         TAU, TRACKING, U, WHEEL_BASE)
from .trig import atan2_into, sincos, sincos_into

_PI = math.pi
_TWO_PI = 2.0 * math.pi
BLOCK = 256  # robots whose law runs as one block (_law), edges whose force terms are formed at once (_add_forces)
MIN_GAP = 1e-3  # m: the safety repulsion's gap never counts as less (at and past contact: its largest push)


# Argument types: inputs read-only (writable arrays pass too), any memory layout, so that one compiled
# version serves every caller; outputs (the O types) writable.
_F1, _F2 = types.Array(types.float64, 1, "A", readonly=True), types.Array(types.float64, 2, "A", readonly=True)
_I1 = types.Array(types.intp, 1, "A", readonly=True)
_B1 = types.Array(types.boolean, 1, "A", readonly=True)
_OF1, _OF2 = types.Array(types.float64, 1, "A"), types.Array(types.float64, 2, "A")
_OB1, _OB2 = types.Array(types.boolean, 1, "A"), types.Array(types.boolean, 2, "A")
_CB1, _OCB2 = types.Array(types.boolean, 1, "C", readonly=True), types.Array(types.boolean, 2, "C")
# The edge passes' arrays are C-contiguous (every caller's are): numba vectorizes no loop over an any-layout array.
_C1, _C2 = types.Array(types.float64, 1, "C", readonly=True), types.Array(types.float64, 2, "C", readonly=True)
_CI1 = types.Array(types.intp, 1, "C", readonly=True)
_OC1, _OC2 = types.Array(types.float64, 1, "C"), types.Array(types.float64, 2, "C")
_BOOL, _FLOAT = types.boolean, types.float64


def _sig(*args: types.Type) -> types.Type:
    return types.void(*args)


@njit(inline="always")
def _maximum(a: float, b: float) -> float:
    return a if (a >= b or a != a) else b  # numpy.maximum: NaN propagates, the first operand on a tie


@njit(inline="always")
def _minimum(a: float, b: float) -> float:
    return a if (a <= b or a != a) else b


@njit(inline="always")
def _wrap(a: float) -> float:
    """agent.controller.wrap_angle of one angle: pi - mod(pi - a, 2 pi), mod as numpy's (npy_divmod)."""
    x = _PI - a
    m = x if abs(x) < _TWO_PI else np.fmod(x, _TWO_PI)  # fmod(x, y) is x itself where |x| < |y| (NaN: not <)
    if m != 0.0:
        if m < 0.0:
            m += _TWO_PI
    else:
        m = 0.0
    return _PI - m


@njit(inline="always")
def _translation_first(u: float, tau: float, L: float, lim: float) -> tuple[float, float]:
    """u kept whole while |u| <= 2 limit; tau limited to the authority that remains, L (2 limit - |u|)."""
    twice = 2.0 * lim
    u_c = _minimum(_maximum(u, -twice), twice)
    room = L * (twice - abs(u_c))
    return u_c, _minimum(_maximum(tau, -room), room)


@njit(inline="always")
def _wheels(u: float, tau: float, L: float, lim: float, translation_first: bool) -> tuple[float, float, bool]:
    """Eq. 2-3, f1 = (u + tau/L)/2 and f2 = (u - tau/L)/2, within +-limit; and whether the limit changed them."""
    t = tau / L
    w1 = (u + t) * 0.5
    w2 = (u - t) * 0.5
    saturated = (abs(w1) > lim) | (abs(w2) > lim)
    u_c, tau_c = _translation_first(u, tau, L, lim)  # selected, not branched on: the law's loop runs in SIMD lanes
    t_c = tau_c / L
    w1 = (u_c + t_c) * 0.5 if translation_first else w1
    w2 = (u_c - t_c) * 0.5 if translation_first else w2
    # In translation_first, rounding may leave a wheel an ulp above the limit: clipped as in "clip".
    return _minimum(_maximum(w1, -lim), lim), _minimum(_maximum(w2, -lim), lim), saturated


@njit(inline="always")
def _lengths(diff, d, one_sided, dist, q):
    """dist = |diff| and q = dist - d (one-sided: min(dist - d, 0)) of edges whose vectors are ``diff`` (2 n, flat)."""
    for i in range(len(d)):
        dx, dy = diff[2 * i], diff[2 * i + 1]
        r = math.sqrt(dx * dx + dy * dy)
        dist[i] = r
        q[i] = _minimum(r - d[i], 0.0) if one_sided else r - d[i]


def edge_errors(state, nb_owner, nb_pos, nb_d, lead, lead_target, lead_d, ob_owner, ob_pos, ob_d,
                diff, dist, q):
    """Per edge (neighbours, the leaders' targets, obstacles, in that order): its vector, length and error q.

    Obstacle edges are one-sided: q = min(|diff| - d, 0). Two passes per group: the vectors
    (a gather of the owners' positions, which keeps a loop scalar), then the lengths in SIMD
    lanes (a square root per edge: most of the time, where it ran in the scalar loop).
    """
    own, width, flat = state.reshape(-1), state.shape[1], diff.reshape(-1)
    k = 0
    for group in range(3):
        owner, pos, d = (nb_owner, nb_pos, nb_d) if group == 0 else (
            (lead, lead_target, lead_d) if group == 1 else (ob_owner, ob_pos, ob_d))
        n = len(owner)
        to, vec = pos.reshape(-1), flat[2 * k: 2 * (k + n)]
        for i in range(n):
            o = owner[i] * width
            vec[2 * i] = to[2 * i] - own[o]
            vec[2 * i + 1] = to[2 * i + 1] - own[o + 1]
        _lengths(vec, d, group == 2, dist[k: k + n], q[k: k + n])
        k += n


@njit(inline="always")
def _add_forces(force, owner, K, diff, dist, tanh_q, k, part):
    """Add edges k.. of ``owner`` to ``force``: K tanh(q) diff / |diff| (0 for coincident points); the next k.

    BLOCK edges at a time: their terms in SIMD lanes into ``part`` (2, BLOCK), then added
    to their owners' sums one by one, in edge order. An owner's sum stays in a register
    while its edges follow one another (they do: sorted by owner), not stored and loaded
    again for each edge; the same additions in the same order.
    """
    total, sums, flat = len(owner), force.reshape(-1), diff.reshape(-1)
    px, py = part[0], part[1]
    o = -1
    sx = sy = 0.0
    for start in range(0, total, BLOCK):
        m = min(BLOCK, total - start)
        e = k + start
        vec, r, t, gain = flat[2 * e: 2 * (e + m)], dist[e: e + m], tanh_q[e: e + m], K[start: start + m]
        for i in range(m):
            s = t[i] * gain[i] / r[i] if r[i] > 0.0 else 0.0
            px[i] = vec[2 * i] * s
            py[i] = vec[2 * i + 1] * s
        rows = owner[start: start + m]
        for i in range(m):
            if rows[i] != o:
                if o >= 0:
                    sums[2 * o], sums[2 * o + 1] = sx, sy
                o = rows[i]
                sx, sy = sums[2 * o], sums[2 * o + 1]
            sx += px[i]
            sy += py[i]
    if o >= 0:
        sums[2 * o], sums[2 * o + 1] = sx, sy
    return k + total


# Rows of the law's block (_law): a block of BLOCK robots' inputs, intermediates and results, all in one array.
_FX, _FY, _ANGLE, _THETA, _SIN, _COS, _V, _OMEGA, _E, _TURN, _PHI, _HELD, _TRACKED, _DPHI0, _DDPHI0 = range(15)
_GAINS = (HOLD, DPHI_ALPHA, NEG_DPHI_LIMIT, DPHI_LIMIT, DDPHI_ALPHA, NEG_DDPHI_LIMIT, DDPHI_LIMIT, K_V, INERTIA,
          NEG_K_P, K_D, WHEEL_BASE, LIMIT)  # the gains rows the law reads, copied into the block's rows _HOLD ...
_G = 15
(_HOLD, _DPHI_ALPHA, _NEG_DPHI_LIMIT, _DPHI_LIMIT, _DDPHI_ALPHA, _NEG_DDPHI_LIMIT, _DDPHI_LIMIT, _K_V, _INERTIA,
 _NEG_K_P, _K_D, _WHEEL_BASE, _LIMIT) = range(_G, _G + len(_GAINS))
_DPHI, _DDPHI, _U, _TAU, _W1, _W2, _SATURATED = range(_G + len(_GAINS), _G + len(_GAINS) + 7)
_ROWS = _SATURATED + 1
_MEMORY, _REMEMBERED = (PHI, DPHI, DDPHI), (_PHI, _DPHI0, _DDPHI0)  # the memory's rows, and the block's
_OUTS, _RESULTS = (PHI, DPHI, DDPHI, E, U, TAU, F1, F2), (_PHI, _DPHI, _DDPHI, _E, _U, _TAU, _W1, _W2)
_FOUR_PI = 4.0 * math.pi


@njit(inline="always")
def _wrap_near(a: float) -> float:
    """_wrap where |pi - a| < 4 pi, without a branch: fmod(x, 2 pi) is x - 2 pi or x + 2 pi there, exactly
    (Sterbenz: x within a factor of two of 2 pi), so the same bits; elsewhere (and NaN) the law calls _wrap."""
    x = _PI - a
    m = x if abs(x) < _TWO_PI else (x - _TWO_PI if x > 0.0 else x + _TWO_PI)
    m = (m + _TWO_PI if m < 0.0 else m) if m != 0.0 else 0.0
    return _PI - m


@njit(nogil=True, error_model="numpy")  # its own function, not inlined: numba's inlining of a loop slowed it 2x
def _law(state, force, mem, mem_tracking, gains, use_ddphi, translation_first, dt, out, flags):
    """Every robot's heading estimate, Eq. 13-14 and wheel forces, from its synthesized force.

    Below the hold force the angle of F is noise: phi is held (the heading where none was
    known yet) and its derivatives restart at zero; dphi and ddphi are low-passed, clipped
    differences (issue 1's gating, NOTES.md). BLOCK robots at a time, in SIMD lanes: their
    inputs and gains copied into one block array, the angles of F and the sines and cosines
    of theta in vectorized passes (agent.trig), then phi and the angle errors, then the rest
    of the law, each a loop over that one array (over a few dozen arrays LLVM would need a
    run-time overlap check for each pair, and left such a test loop scalar: 2.3x the time),
    and the results copied out. The options selected rather than branched on; the angles whose
    wrap needs fmod (|pi - a| >= 4 pi, NaN) wrapped again by _wrap. The same bits as the
    scalar loop it replaced (tests/test_control_reference.py).
    """
    b = len(state)
    blk = np.empty(_ROWS * BLOCK)
    st, fo = state.reshape(-1), force.reshape(-1)
    B = BLOCK
    for start in range(0, b, B):
        m = min(B, b - start)
        end = start + m
        for k in range(m):
            j = start + k
            blk[_FX * B + k], blk[_FY * B + k] = fo[2 * j], fo[2 * j + 1]
            blk[_THETA * B + k], blk[_V * B + k], blk[_OMEGA * B + k] = st[5 * j + 2], st[5 * j + 3], st[5 * j + 4]
        atan2_into(blk[_FY * B: _FY * B + m], blk[_FX * B: _FX * B + m], blk[_ANGLE * B: _ANGLE * B + B])
        sincos_into(blk[_THETA * B: _THETA * B + m], blk[_SIN * B: _SIN * B + B], blk[_COS * B: _COS * B + B])
        # Rows copied by index (_MEMORY, _GAINS, _OUTS): over a tuple of (row, array) pairs, or as slice
        # assignments, the copies took a third of the law's time.
        for r in range(len(_MEMORY)):
            src, row = mem[_MEMORY[r], start: end], _REMEMBERED[r]
            for k in range(m):
                blk[row * B + k] = src[k]
        for r in range(len(_GAINS)):
            src = gains[_GAINS[r], start: end]
            for k in range(m):
                blk[(_G + r) * B + k] = src[k]
        tracked = mem_tracking[start: end]
        for k in range(m):
            blk[_TRACKED * B + k] = 1.0 if tracked[k] else 0.0
        far = 0  # counted, not branched on: a branch would keep the loop scalar
        for k in range(m):
            fx, fy, theta = blk[_FX * B + k], blk[_FY * B + k], blk[_THETA * B + k]
            held = math.sqrt(fx * fx + fy * fy) < blk[_HOLD * B + k]
            last_phi = blk[_PHI * B + k]
            fallback = theta if last_phi != last_phi else last_phi
            phi = fallback if held else blk[_ANGLE * B + k]
            blk[_E * B + k] = _wrap_near(theta - phi)
            blk[_TURN * B + k] = _wrap_near(phi - fallback)
            far += 0 if (abs(_PI - (theta - phi)) < _FOUR_PI and abs(_PI - (phi - fallback)) < _FOUR_PI) else 1
            blk[_PHI * B + k], blk[_ANGLE * B + k], blk[_HELD * B + k] = phi, fallback, 1.0 if held else 0.0
        if far:
            for k in range(m):
                blk[_E * B + k] = _wrap(blk[_THETA * B + k] - blk[_PHI * B + k])
                blk[_TURN * B + k] = _wrap(blk[_PHI * B + k] - blk[_ANGLE * B + k])
        for k in range(m):
            held = blk[_HELD * B + k] != 0.0
            continuing = (not held) & (blk[_TRACKED * B + k] != 0.0)
            e, last = blk[_E * B + k], blk[_DPHI0 * B + k]
            dphi = last + blk[_DPHI_ALPHA * B + k] * (blk[_TURN * B + k] / dt - last)
            dphi = _minimum(_maximum(dphi if continuing else 0.0, blk[_NEG_DPHI_LIMIT * B + k]),
                            blk[_DPHI_LIMIT * B + k])
            last_dd = blk[_DDPHI0 * B + k]
            ddphi = last_dd + blk[_DDPHI_ALPHA * B + k] * ((dphi - last) / dt - last_dd)
            ddphi = _minimum(_maximum(ddphi if continuing else 0.0, blk[_NEG_DDPHI_LIMIT * B + k]),
                             blk[_DDPHI_LIMIT * B + k])
            ddphi = ddphi if use_ddphi else 0.0
            u = (blk[_FX * B + k] * blk[_COS * B + k] + blk[_FY * B + k] * blk[_SIN * B + k]
                 - blk[_K_V * B + k] * blk[_V * B + k])
            tau = blk[_INERTIA * B + k] * (blk[_NEG_K_P * B + k] * e - blk[_K_D * B + k] * (
                blk[_OMEGA * B + k] - dphi) + ddphi)
            f1, f2, saturated = _wheels(u, tau, blk[_WHEEL_BASE * B + k], blk[_LIMIT * B + k], translation_first)
            blk[_DPHI * B + k], blk[_DDPHI * B + k], blk[_U * B + k], blk[_TAU * B + k] = dphi, ddphi, u, tau
            blk[_W1 * B + k], blk[_W2 * B + k], blk[_SATURATED * B + k] = f1, f2, 1.0 if saturated else 0.0
        for r in range(len(_OUTS)):
            dst, row = out[_OUTS[r], start: end], _RESULTS[r]
            for k in range(m):
                dst[k] = blk[row * B + k]
        held_, saturated_, tracking_ = (flags[HELD, start: end], flags[SATURATED, start: end],
                                        flags[TRACKING, start: end])
        for k in range(m):
            held_[k] = blk[_HELD * B + k] != 0.0
            tracking_[k] = blk[_HELD * B + k] == 0.0
            saturated_[k] = blk[_SATURATED * B + k] != 0.0


@njit(inline="always")
def _repel(extra, owner, state, diff, dist, gains, contact, k):
    """Add edges k.. of ``owner``: a push away from the point; the next k.

    gap = |diff| - contact (the owner's ``contact`` gains row: its diameter for robots, its
    radius for obstacle surfaces), at least MIN_GAP. The push is k (1/gap - 1/safety_gap)
    while gap < safety_gap, growing without bound as the gap closes, plus, while the robot
    closes in at speed c and gap < safety_gap + c^2 / (2 safety_decel), safety_brake m c^2 / (2 gap):
    safety_brake times the force that stops it within the gap.
    """
    for i in range(len(owner)):
        o = owner[i]
        r = dist[k]
        if r > 0.0:
            gap0 = gains[SAFETY_GAP, o]
            gap = _maximum(r - gains[contact, o], MIN_GAP)
            ex, ey = diff[k, 0] / r, diff[k, 1] / r
            sin_o, cos_o = sincos(state[o, 2])
            c = state[o, 3] * (cos_o * ex + sin_o * ey)
            push = gains[SAFETY_GAIN, o] * (1.0 / gap - 1.0 / gap0) if gap < gap0 else 0.0
            if c > 0.0 and gap < gap0 + c * c / (2.0 * gains[SAFETY_DECEL, o]):
                push += gains[SAFETY_BRAKE, o] * gains[MASS, o] * c * c / (2.0 * gap)
            extra[o, 0] -= ex * push
            extra[o, 1] -= ey * push
        k += 1
    return k


@njit(inline="always")
def _escape(j, state, stuck_err, centre, linked, mem, gains, dt, extra, out, flags):
    """Robot j's local-minimum escape: stuck while slow with a link error large for stuck_time, then
    escape_time s of a push around the centre of its linked neighbours (clockwise for odd robot numbers)."""
    escaping = mem[ESCAPE, j] > 0.0
    stuck = abs(state[j, 3]) < gains[STUCK_SPEED, j] and stuck_err[j] > gains[STUCK_TANH, j] and not escaping
    t_stuck = mem[STUCK, j] + dt if stuck else 0.0
    if t_stuck >= gains[STUCK_TIME, j]:
        left = gains[ESCAPE_TIME, j]
        t_stuck = 0.0
    else:
        left = _maximum(mem[ESCAPE, j] - dt, 0.0)
    out[STUCK, j], out[ESCAPE, j] = t_stuck, left
    flags[ESCAPING, j] = left > 0.0
    if left > 0.0 and linked[j] > 0:
        rx = -centre[j, 0] / linked[j]  # from the centre to the robot: minus the mean of its edges' vectors
        ry = -centre[j, 1] / linked[j]
        r = math.sqrt(rx * rx + ry * ry)
        if r > 0.0:
            push = gains[ESCAPE_FORCE, j] * gains[ESCAPE_SIGN, j] / r
            extra[j, 0] -= ry * push
            extra[j, 1] += rx * push


@njit(inline="always")
def _options(state, nb_owner, nb_K, ob_owner, diff, dist, tanh_q, n_nb, n_ob_from, mem, gains, use_safety, use_escape,
             dt, force, out, flags):
    """The controller options (scenario [controller] safety, escape), added to F after the paper's terms."""
    b = len(state)
    extra = np.zeros((b, 2))
    if use_safety:
        _repel(extra, nb_owner, state, diff, dist, gains, ROBOT_CONTACT, 0)
        _repel(extra, ob_owner, state, diff, dist, gains, OBSTACLE_CONTACT, n_ob_from)
    if use_escape:
        stuck_err = np.zeros(b)  # largest |tanh q| of a linked neighbour (tanh is monotonic: |q| compared)
        centre = np.zeros((b, 2))
        linked = np.zeros(b, dtype=np.intp)
        for i in range(n_nb):
            if nb_K[i] > 0.0:
                o = nb_owner[i]
                stuck_err[o] = _maximum(stuck_err[o], abs(tanh_q[i]))
                centre[o, 0] += diff[i, 0]
                centre[o, 1] += diff[i, 1]
                linked[o] += 1
        for j in range(b):
            _escape(j, state, stuck_err, centre, linked, mem, gains, dt, extra, out, flags)
    force += extra


@njit(inline="always")
def _no_escape(out, flags):
    for j in range(out.shape[1]):
        out[STUCK, j], out[ESCAPE, j] = 0.0, 0.0
        flags[ESCAPING, j] = False


def control(state, nb_owner, nb_K, lead, lead_K, ob_owner, ob_K, diff, dist, tanh_q, mem, mem_tracking, gains,
            use_ddphi, translation_first, use_safety, use_escape, dt, force, out, flags):
    """A control step from the edges' tanh(q) (edge_errors, then numpy's tanh): F, then every robot's law.

    F sums the neighbour edges, adds the leaders' target edges, then the sum of the obstacle
    edges (the order of the numpy law: numpy.bincount per group); then the options' terms
    (off by default: the paper's law, bit for bit).
    """
    b = len(state)
    force[:, :] = 0.0
    part = np.empty((2, BLOCK))
    k = _add_forces(force, nb_owner, nb_K, diff, dist, tanh_q, 0, part)
    k = _add_forces(force, lead, lead_K, diff, dist, tanh_q, k, part)
    if len(ob_owner):  # without obstacle edges nothing is added (+0 would turn a -0 into +0)
        ob_sum = np.zeros((b, 2))
        _add_forces(ob_sum, ob_owner, ob_K, diff, dist, tanh_q, k, part)
        force += ob_sum
    if not use_escape:
        _no_escape(out, flags)
    if use_safety or use_escape:
        _options(state, nb_owner, nb_K, ob_owner, diff, dist, tanh_q, len(nb_owner), k, mem, gains, use_safety,
                 use_escape, dt, force, out, flags)
    _law(state, force, mem, mem_tracking, gains, use_ddphi, translation_first, dt, out, flags)


def pick_linked(q, nb_K, lead_K, ob_K, t):
    """The q of the edges with a gain (K != 0) into t, in edge order; how many. t has one element more.

    Only their tanh(q) enters the law (see put_linked), so numpy's tanh runs on these alone.
    Without a branch per edge: each q is written, the count advances where K != 0.
    """
    m = 0
    e = 0
    for group in range(3):
        K = nb_K if group == 0 else (lead_K if group == 1 else ob_K)
        for i in range(len(K)):
            t[m] = q[e]
            m += 1 if K[i] != 0.0 else 0
            e += 1
    return m


def put_linked(q, nb_K, lead_K, ob_K, t):
    """q of every edge as control reads it: tanh(q) from t (pick_linked's order) where K != 0, else 0 (NaN kept).

    An edge with K = 0 adds K tanh(q) diff / |diff| = +-0 to F (or NaN, where tanh(q) or diff is
    not finite), which leaves F as it was: 0 in place of tanh(q) gives the same F, bit for bit,
    and so does a NaN q kept as it is; nothing else reads tanh(q) of such an edge.
    """
    m = 0
    e = 0
    for group in range(3):
        K = nb_K if group == 0 else (lead_K if group == 1 else ob_K)
        for i in range(len(K)):
            x = q[e]
            linked = K[i] != 0.0
            q[e] = t[m] if linked else (0.0 if x == x else x)
            m += 1 if linked else 0
            e += 1


def take_two(a, b, index, out_a, out_b):
    """out_a, out_b = a[index], b[index] in one pass: the kept candidates' d_ij and K_ij (agent.controller
    neighbour_terms; numpy's take twice read the indices twice). The indices are the caller's, unchecked."""
    for t in range(len(index)):
        k = index[t]
        out_a[t] = a[k]
        out_b[t] = b[k]


def law(state, force, mem, mem_tracking, gains, use_ddphi, translation_first, dt, out, flags):
    """The law of every robot of a batch from given synthesized forces (agent.controller.estimate_heading)."""
    _no_escape(out, flags)
    _law(state, force, mem, mem_tracking, gains, use_ddphi, translation_first, dt, out, flags)


def wheels(u, tau, wheel_base, limit, translation_first, f1, f2, saturated):
    """Wheel forces of (u, tau) per robot within the limit (agent.wheels.command)."""
    for j in range(len(u)):
        f1[j], f2[j], saturated[j] = _wheels(u[j], tau[j], wheel_base[j], limit[j], translation_first)


def translation_first(u, tau, wheel_base, limit, u_c, tau_c):
    """(u, tau) limited so both wheels stay within the limit, u first (agent.wheels.translation_first)."""
    for j in range(len(u)):
        u_c[j], tau_c[j] = _translation_first(u[j], tau[j], wheel_base[j], limit[j])


# The entry points and the one set of argument types each is compiled for (agent.compiled).
SIGNATURES = {
    "edge_errors": _sig(_C2, _CI1, _C2, _C1, _CI1, _C2, _C1, _CI1, _C2, _C1, _OC2, _OC1, _OC1),
    "control": _sig(_C2, _CI1, _C1, _CI1, _C1, _CI1, _C1, _C2, _C1, _C1, _C2, _CB1, _C2, _BOOL, _BOOL, _BOOL, _BOOL,
                    _FLOAT, _OC2, _OC2, _OCB2),
    "pick_linked": types.intp(_F1, _F1, _F1, _F1, _OF1),
    "put_linked": _sig(_OF1, _F1, _F1, _F1, _F1),
    "law": _sig(_C2, _C2, _C2, _CB1, _C2, _BOOL, _BOOL, _FLOAT, _OC2, _OCB2),
    "take_two": _sig(_C1, _C1, _CI1, _OC1, _OC1),
    "wheels": _sig(_F1, _F1, _F1, _F1, _BOOL, _OF1, _OF1, _OB1),
    "translation_first": _sig(_F1, _F1, _F1, _F1, _OF1, _OF1),
}
