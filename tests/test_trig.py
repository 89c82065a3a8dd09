"""agent.trig, the compiled kernels' sine, cosine and arctangent, against libm's.

Within 1 ulp of libm's sine and cosine (glibc's are correctly rounded) and 2 ulp of its
atan2, libm's special values (signed zeros, infinities, NaN), the documented reduction of
angles beyond SMALL, and the same bits whether a value is computed in a SIMD pass or alone,
and whatever CPU the kernels are compiled for (the bits of a run must not depend on the host:
lockstep over several hosts equals sim, and a recording verifies anywhere).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from formation.agent import compiled
from formation.agent.trig import SMALL, TWO_PI

ROOT = Path(__file__).resolve().parent.parent
SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, -3.0, math.inf, -math.inf, math.nan, 5e-324, -5e-324,
           2.2250738585072014e-308, 1e-300, 1e308, -1e308]


def sin_cos(kernel, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s, c = np.empty_like(x), np.empty_like(x)
    kernel.sin_cos(np.ascontiguousarray(x, dtype=float), s, c)
    return s, c


def arctan2(kernel, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    kernel.arctan2(np.ascontiguousarray(y, dtype=float), np.ascontiguousarray(x, dtype=float), out)
    return out


def ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    """|got - want| in units of the last place of want."""
    return np.abs(got - want) / np.spacing(np.abs(want))


def libm(f, *args: np.ndarray) -> np.ndarray:
    return np.array([f(*a) for a in zip(*args)])


def bits(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a).tobytes()


@pytest.mark.parametrize("span", [1.0, 10.0, 1e3, 1e5, SMALL])
def test_sine_and_cosine_are_within_one_ulp_of_libm(kernel, span: float) -> None:
    rng = np.random.default_rng(int(math.log10(span) * 10))
    x = rng.uniform(-span, span, 100_000)
    k = rng.integers(-int(span / 1.5) - 1, int(span / 1.5) + 2, 2_000) * (math.pi / 2)  # near zeros of sin or cos
    x = np.concatenate([x, k, np.nextafter(k, np.inf), np.nextafter(k, -np.inf)])
    x = x[np.abs(x) <= SMALL]
    s, c = sin_cos(kernel, x)
    want_s, want_c = libm(math.sin, x), libm(math.cos, x)
    assert ulps(s, want_s).max() <= 1.0
    assert ulps(c, want_c).max() <= 1.0
    assert np.mean(s == want_s) > 0.9 and np.mean(c == want_c) > 0.9  # mostly the correctly rounded value itself


def test_arctangent_is_within_two_ulp_of_libm(kernel) -> None:
    rng = np.random.default_rng(7)
    ys, xs = [], []
    for scale in (1.0, 1e-3, 1e3, 1e-150, 1e150):
        ys.append(rng.normal(size=50_000) * scale)
        xs.append(rng.normal(size=50_000) * scale)
    e = rng.uniform(-70, 70, 50_000)  # ratios from 2^-70 to 2^70, all four quadrants
    ys.append(2.0 ** e * rng.choice([-1.0, 1.0], e.size))
    xs.append(rng.choice([-1.0, 1.0], e.size) * rng.uniform(0.5, 1.0, e.size))
    y, x = np.concatenate(ys), np.concatenate(xs)
    got, want = arctan2(kernel, y, x), libm(math.atan2, y, x)
    assert ulps(got, want).max() <= 2.0
    assert np.mean(got == want) > 0.75


def test_special_values_are_libms(kernel) -> None:
    """Zeros keep their sign, sin(+-inf) and cos(+-inf) are NaN, atan2 of zeros and infinities is libm's."""
    x = np.array(SPECIAL)
    s, c = sin_cos(kernel, x)
    for v, sv, cv in zip(x, s, c):
        if not math.isfinite(v):
            assert math.isnan(sv) and math.isnan(cv), v
        elif abs(v) < 1e-8:  # sin(x) = x there, sign of zero included; cos(x) = 1
            assert bits(np.array(sv)) == bits(np.array(v)) and cv == 1.0, v
    y, xx = (a.ravel() for a in np.meshgrid(SPECIAL, SPECIAL))
    got = arctan2(kernel, y, xx)
    for a, b, g in zip(y, xx, got):
        want = math.atan2(a, b)
        if math.isnan(want):
            assert math.isnan(g), (a, b)
        elif a == 0.0 or b == 0.0 or math.isinf(a) or math.isinf(b):  # exact: 0, +-pi, +-pi/2, +-pi/4, +-3pi/4
            assert bits(np.array(g)) == bits(np.array(want)), (a, b, g, want)
        else:
            assert ulps(np.array(g), np.array(want)) <= 2.0, (a, b, g, want)


def test_angles_beyond_small_are_reduced_by_fmod_first(kernel) -> None:
    """Bounded and the same bits everywhere, at an accuracy of about |x| 2.4e-16 / 2 pi (the module's docstring)."""
    far = np.array([np.nextafter(SMALL, np.inf), -2e6, 1e7, -3.3e9, 1e12, 1e300, -1e308])
    s, c = sin_cos(kernel, far)
    rs, rc = sin_cos(kernel, np.fmod(far, TWO_PI))
    assert bits(s) == bits(rs) and bits(c) == bits(rc)
    assert (np.abs(s) <= 1.0).all() and (np.abs(c) <= 1.0).all()
    assert np.allclose(s * s + c * c, 1.0, rtol=0, atol=4e-16)
    near = np.abs(far) <= 1e12
    bound = np.abs(far[near]) * 2.5e-16 / TWO_PI + 1e-16
    assert (np.abs(s[near] - libm(math.sin, far[near])) <= bound).all()
    assert (np.abs(c[near] - libm(math.cos, far[near])) <= bound).all()


def test_a_value_has_the_same_bits_in_a_pass_of_many_as_alone(kernel) -> None:
    """The array pass (SIMD lanes, then the rare far angles again) and a one-element call agree bit for bit."""
    rng = np.random.default_rng(3)
    x = rng.uniform(-20, 20, 1000)
    x[::97] = [1e7, -1e9, math.inf, math.nan, -0.0, 3e6, 1e300, -2e6, 5e-324, 0.0, -math.inf][: len(x[::97])]
    y = rng.normal(size=1000)
    y[::89] = 0.0
    s, c = sin_cos(kernel, x)
    t = arctan2(kernel, y, x)
    for i in range(len(x)):
        si, ci = sin_cos(kernel, x[i:i + 1])
        assert bits(si) + bits(ci) == bits(s[i:i + 1]) + bits(c[i:i + 1]), x[i]
        assert bits(arctan2(kernel, y[i:i + 1], x[i:i + 1])) == bits(t[i:i + 1]), (y[i], x[i])


_PROBE = """
import hashlib, sys
import numpy as np
from numba import njit
from formation.agent import trig
from formation.plant import kernel as plant
rng = np.random.default_rng(11)
x = np.concatenate([rng.uniform(-50, 50, 5000), [1e7, -3e6, 0.0, -0.0, np.inf, np.nan, 1e-310]])
y = rng.normal(size=x.size)
s, c, t = np.empty_like(x), np.empty_like(x), np.empty_like(x)
state = rng.normal(size=(700, 5)) * [1, 1, 30, 2, 3]
f1, f2, out = rng.normal(size=700), rng.normal(size=700), np.empty((700, 5))
jit = lambda f: njit(error_model="numpy")(f) if sys.argv[1] == "jit" else None
if sys.argv[1] == "jit":
    sc, at, rk4 = jit(trig.sin_cos), jit(trig.arctan2), jit(plant.rk4)
else:
    from formation.agent import compiled
    m = compiled._load_aot()
    sc, at, rk4 = m.sin_cos, m.arctan2, m.rk4
sc(x, s, c); at(y, x, t); rk4(state, f1, f2, 0.005, np.full(700, 1.5), np.full(700, 0.3), np.full(700, 0.5), out)
print(hashlib.sha256(s.tobytes() + c.tobytes() + t.tobytes() + out.tobytes()).hexdigest())
"""


def test_the_bits_do_not_depend_on_the_cpu_the_kernels_are_compiled_for() -> None:
    """The module as built here (for this host's CPU: AVX-512 on this machine kind) against numba's JIT for the
    architecture's baseline (x86-64: SSE2, no rounding instruction), for AVX2 and for this host."""
    runs = {}
    for name, cpu, how in (("module", None, "aot"), ("generic", "generic", "jit"), ("avx2", "x86-64-v3", "jit"),
                           ("host", None, "jit")):
        e = dict(os.environ)
        if cpu:  # that CPU's own features only, not the host's as well
            e.update(NUMBA_CPU_NAME=cpu, NUMBA_CPU_FEATURES="")
        out = subprocess.run([sys.executable, "-c", _PROBE, how], cwd=ROOT, env=e, capture_output=True, text=True,
                             timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        runs[name] = out.stdout.split()[-1]
    assert len(set(runs.values())) == 1, runs
    assert compiled.target_cpu() == ("host" if compiled.cpu_key() else "")

