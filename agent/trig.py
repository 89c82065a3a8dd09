"""The sine, cosine and arctangent of every compiled kernel: fdlibm's polynomials in plain IEEE arithmetic.

libm's ``sin``, ``cos`` and ``atan2`` are calls that no compiler vectorizes, and they were
most of RK4's time and a third of the law's (docs/bench.md). These are fdlibm's kernels
(FreeBSD's ``k_sin.c``, ``k_cos.c``, ``s_atan.c``, ``e_atan2.c``) written without a branch
where a loop is to be vectorized: the cases are selected, not jumped to. Products, sums and
quotients one at a time and no fused multiply-add, so a value has the same bits scalar or in
SIMD lanes, on any x86-64 or ARM CPU and with any libm (tests/test_trig.py). Within 1 ulp of
the correctly rounded sine and cosine, 2 ulp of the arctangent (measured there).

Angles beyond :data:`SMALL` (a quarter of a million turns) are first reduced by ``fmod``
with 2 pi as a double (exact arithmetic, so still the same bits everywhere), which costs them
accuracy: about ``|x| 2.4e-16 / 2 pi`` absolute.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numba import njit, types


def _double(bits: int) -> float:
    return struct.unpack("<d", struct.pack("<Q", bits))[0]


# pi/2 in three parts (e_rem_pio2.c): PIO2_1 and PIO2_2 have 33 bits, so n times them is exact for |n| < 2^20.
INV_PIO2 = _double(0x3FE45F306DC9C883)
PIO2_1 = _double(0x3FF921FB54400000)
PIO2_2 = _double(0x3DD0B4611A600000)
PIO2_2T = _double(0x3BA3198A2E037073)
SMALL = 1048576.0 * (math.pi / 2)  # |x| up to which the three-part reduction holds (2^20 pi/2)
TWO_PI = 2.0 * math.pi
S1, S2, S3, S4, S5, S6 = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
                          2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
C1, C2, C3, C4, C5, C6 = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
                          -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
A0, A1, A2, A3, A4, A5, A6, A7, A8, A9, A10 = (
    3.33333333333329318027e-01, -1.99999999998764832476e-01, 1.42857142725034663711e-01,
    -1.11111104054623557880e-01, 9.09088713343650656196e-02, -7.69187620504482999495e-02,
    6.66107313738753120669e-02, -5.83357013379057348645e-02, 4.97687799461593236017e-02,
    -3.65315727442169155270e-02, 1.62858201153657823623e-02)
H0, H1, H2, H3 = (4.63647609000806093515e-01, 7.85398163397448278999e-01, 9.82793723247329054082e-01,
                  1.57079632679489655800e+00)  # atan(0.5), atan(1), atan(1.5), atan(inf), and what they miss:
L0, L1, L2, L3 = (2.26987774529616870924e-17, 3.06161699786838301793e-17, 1.39033110312309984516e-17,
                  6.12323399573676603587e-17)
PI = _double(0x400921FB54442D18)
PI_LO = 1.2246467991473531772e-16
PI_O_4 = _double(0x3FE921FB54442D18)
HUGE_RATIO = 2.0 ** 60  # |y/x| beyond which atan2 is pi/2 whatever the sign of x (e_atan2.c)


@njit(inline="always")
def _sincos_reduced(x: float) -> tuple[float, float]:
    """sin(x), cos(x) for |x| <= SMALL (or NaN), without a branch."""
    fn = np.rint(x * INV_PIO2)
    t = x - fn * PIO2_1
    w = fn * PIO2_2
    r = t - w
    w = fn * PIO2_2T - ((t - r) - w)
    y0 = r - w  # x - fn pi/2 = y0 + y1, to about 118 bits
    y1 = (r - y0) - w
    z = y0 * y0
    zz = z * z
    p = S2 + z * (S3 + z * S4) + z * zz * (S5 + z * S6)
    v = z * y0
    s = y0 - ((z * (0.5 * y1 - v * p) - y1) - v * S1)
    p = z * (C1 + z * (C2 + z * C3)) + zz * zz * (C4 + z * (C5 + z * C6))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + (z * p - y0 * y1))
    quarter = fn - 4.0 * np.floor(fn * 0.25)  # 0, 1, 2 or 3: which quarter of a turn x is in
    odd = quarter == 1.0 or quarter == 3.0
    sine = c if odd else s
    cosine = s if odd else c
    sine = -sine if quarter >= 2.0 else sine
    cosine = -cosine if (quarter == 1.0 or quarter == 2.0) else cosine
    return (x if x == 0.0 else sine), cosine  # sin(-0) = -0


@njit(inline="always")
def sincos(x: float) -> tuple[float, float]:
    """sin(x), cos(x) of one angle (a branch: where a loop is to be vectorized, :func:`sincos_into`)."""
    if not abs(x) <= SMALL:
        x = np.fmod(x, TWO_PI)  # inf and NaN: NaN
    return _sincos_reduced(x)


@njit(nogil=True, error_model="numpy")  # a function of its own, not inlined: numba types and compiles it once
def sincos_into(x, s, c) -> None:
    """s[i], c[i] = sincos(x[i]) for every i: one vectorizable pass, then the rare angles beyond SMALL again.

    A kernel calls it on a block of a few hundred values in contiguous arrays (a loop over
    arrays of any layout is not vectorized)."""
    far = 0  # counted, not branched on, in the pass: a branch there would keep it from being vectorized
    for i in range(len(x)):
        s[i], c[i] = _sincos_reduced(x[i])
        far += 0 if abs(x[i]) <= SMALL else 1
    if far:
        for i in range(len(x)):
            if not abs(x[i]) <= SMALL:
                s[i], c[i] = sincos(x[i])


@njit(inline="always")
def _atan(t: float) -> float:
    """atan(t) for t >= 0 (or NaN): fdlibm's reduction to |t| < 7/16 and its polynomial, the cases selected."""
    if t < 0.6875:
        if t < 0.4375:
            num, den, hi, lo = t, 1.0, 0.0, 0.0
        else:
            num, den, hi, lo = 2.0 * t - 1.0, 2.0 + t, H0, L0
    elif t < 1.1875:
        num, den, hi, lo = t - 1.0, t + 1.0, H1, L1
    elif t < 2.4375:
        num, den, hi, lo = t - 1.5, 1.0 + 1.5 * t, H2, L2
    else:
        num, den, hi, lo = -1.0, t, H3, L3
    x = num / den
    z = x * x
    w = z * z
    s1 = z * (A0 + w * (A2 + w * (A4 + w * (A6 + w * (A8 + w * A10)))))
    s2 = w * (A1 + w * (A3 + w * (A5 + w * (A7 + w * A9))))
    return hi - ((x * (s1 + s2) - lo) - x)


@njit(inline="always")
def atan2(y: float, x: float) -> float:
    """The angle of (x, y), as libm's atan2 for every special value (signed zeros, infinities, NaN)."""
    ax, ay = abs(x), abs(y)
    ratio = ay / ax if ax != 0.0 else (math.inf if ay != 0.0 else 0.0)
    z = _atan(ratio)
    if ax == math.inf and ay == math.inf:
        z = PI_O_4
    if math.copysign(1.0, x) < 0.0 and not ratio > HUGE_RATIO:
        z = PI - (z - PI_LO)
    r = math.copysign(z, y)
    return r if (x == x and y == y) else x + y


@njit(nogil=True, error_model="numpy")
def atan2_into(y, x, out) -> None:
    """out[i] = atan2(y[i], x[i]) for every i, one vectorizable pass (as sincos_into: contiguous blocks)."""
    for i in range(len(x)):
        out[i] = atan2(y[i], x[i])


def sin_cos(x, s, c):
    """s, c = the sine and cosine of every x: the kernels' own, for numpy code and tests that need their bits."""
    sincos_into(x, s, c)


def arctan2(y, x, out):
    """out = the angle of every (x, y), as the kernels' atan2."""
    atan2_into(y, x, out)


_F1 = types.Array(types.float64, 1, "A", readonly=True)
_OF1 = types.Array(types.float64, 1, "A")
# The entry points and the one set of argument types each is compiled for (agent.compiled).
SIGNATURES = {"sin_cos": types.void(_F1, _OF1, _OF1), "arctan2": types.void(_F1, _F1, _OF1)}
