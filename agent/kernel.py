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
BLOCK = 256  # robots whose heading angles go through one vectorized pass (agent.trig) before their law
MIN_GAP = 1e-3  # m: the safety repulsion's gap never counts as less (at and past contact: its largest push)


# Argument types: inputs read-only (writable arrays pass too), any memory layout, so that one compiled
# version serves every caller; outputs (the O types) writable.
_F1, _F2 = types.Array(types.float64, 1, "A", readonly=True), types.Array(types.float64, 2, "A", readonly=True)
_I1 = types.Array(types.intp, 1, "A", readonly=True)
_B1 = types.Array(types.boolean, 1, "A", readonly=True)
_OF1, _OF2 = types.Array(types.float64, 1, "A"), types.Array(types.float64, 2, "A")
_OB1, _OB2 = types.Array(types.boolean, 1, "A"), types.Array(types.boolean, 2, "A")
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
    saturated = abs(w1) > lim or abs(w2) > lim
    if translation_first:
        u, tau = _translation_first(u, tau, L, lim)
        t = tau / L
        w1 = (u + t) * 0.5
        w2 = (u - t) * 0.5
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


@njit(inline="always")
def _law(state, force, mem, mem_tracking, gains, use_ddphi, translation_first, dt, out, flags):
    """Every robot's heading estimate, Eq. 13-14 and wheel forces, from its synthesized force.

    Below the hold force the angle of F is noise: phi is held (the heading where none was
    known yet) and its derivatives restart at zero; dphi and ddphi are low-passed, clipped
    differences (issue 1's gating, NOTES.md). The loop over the robots is here, not in the
    callers: numba's code for this body inlined once per robot took 2.3x the time. The angles
    of F and the sines and cosines of theta of BLOCK robots come first, in vectorized passes
    (agent.trig).
    """
    b = len(state)
    block = np.empty((6, BLOCK))  # F's x, y and angle, theta and its sine and cosine: contiguous, for SIMD
    fx_, fy_, angle, theta_, theta_sin, theta_cos = block[0], block[1], block[2], block[3], block[4], block[5]
    for start in range(0, b, BLOCK):
        m = min(BLOCK, b - start)
        for k in range(m):
            fx_[k], fy_[k], theta_[k] = force[start + k, 0], force[start + k, 1], state[start + k, 2]
        atan2_into(fy_[:m], fx_[:m], angle)
        sincos_into(theta_[:m], theta_sin, theta_cos)
        for k in range(m):
            j = start + k
            fx, fy, theta = fx_[k], fy_[k], theta_[k]
            held = math.sqrt(fx * fx + fy * fy) < gains[HOLD, j]
            last_phi = mem[PHI, j]
            fallback = theta if last_phi != last_phi else last_phi
            phi = fallback if held else angle[k]
            continuing = not held and mem_tracking[j]
            e = _wrap(theta - phi)
            last = mem[DPHI, j]
            dphi = last + gains[DPHI_ALPHA, j] * (_wrap(phi - fallback) / dt - last) if continuing else 0.0
            dphi = _minimum(_maximum(dphi, gains[NEG_DPHI_LIMIT, j]), gains[DPHI_LIMIT, j])
            ddphi = 0.0
            if use_ddphi:
                last_dd = mem[DDPHI, j]
                ddphi = last_dd + gains[DDPHI_ALPHA, j] * ((dphi - last) / dt - last_dd) if continuing else 0.0
                ddphi = _minimum(_maximum(ddphi, gains[NEG_DDPHI_LIMIT, j]), gains[DDPHI_LIMIT, j])
            u = fx * theta_cos[k] + fy * theta_sin[k] - gains[K_V, j] * state[j, 3]
            tau = gains[INERTIA, j] * (gains[NEG_K_P, j] * e - gains[K_D, j] * (state[j, 4] - dphi) + ddphi)
            f1, f2, saturated = _wheels(u, tau, gains[WHEEL_BASE, j], gains[LIMIT, j], translation_first)
            out[PHI, j], out[DPHI, j], out[DDPHI, j], out[E, j] = phi, dphi, ddphi, e
            out[U, j], out[TAU, j], out[F1, j], out[F2, j] = u, tau, f1, f2
            flags[HELD, j], flags[SATURATED, j], flags[TRACKING, j] = held, saturated, not held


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
    "control": _sig(_F2, _CI1, _C1, _CI1, _C1, _CI1, _C1, _C2, _C1, _C1, _F2, _B1, _F2, _BOOL, _BOOL, _BOOL, _BOOL,
                    _FLOAT, _OC2, _OF2, _OB2),
    "pick_linked": types.intp(_F1, _F1, _F1, _F1, _OF1),
    "put_linked": _sig(_OF1, _F1, _F1, _F1, _F1),
    "law": _sig(_F2, _F2, _F2, _B1, _F2, _BOOL, _BOOL, _FLOAT, _OF2, _OB2),
    "take_two": _sig(_C1, _C1, _CI1, _OC1, _OC1),
    "wheels": _sig(_F1, _F1, _F1, _F1, _BOOL, _OF1, _OF1, _OB1),
    "translation_first": _sig(_F1, _F1, _F1, _F1, _OF1, _OF1),
}
