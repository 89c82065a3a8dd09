"""control_step takes numpy's tanh of the edges with a gain only, and gives the bits of the law that takes it of all.

(It takes it of all where numpy's tanh is cheap, agent.controller._tanh_of_every_edge: the
tests here make it take the linked edges' only, and compare that with taking all.)

An edge with K = 0 adds +-0 (or NaN) to F whatever its tanh(q) (agent.kernel.put_linked); the
plain reference here is control_step as it was, tanh over every edge, on random perceptions:
empty neighbourhoods, one robot, robots at the same point and at the sensing radius, lattice
pairs in range but not linked (K = 0), obstacles without a gain, the controller options, and
perceived points at infinity or NaN.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from formation.agent import controller
from formation.agent.controller import FLAGS, OUTPUTS, ControllerConfig, ControllerState, control_step
from formation.plant import sensing

sys.path.insert(0, str(Path(__file__).resolve().parent))
from conftest import make_scenario  # noqa: E402


def reference(cfg: ControllerConfig, mem: ControllerState, p) -> list[np.ndarray]:
    """control_step with numpy's tanh over every edge's q."""
    k, edges, dv = controller._kernel, cfg.edges(p), cfg.derived
    b, n = p.size, len(p.nb_owner) + edges.n_extra
    diff, dist, q = np.empty((n, 2)), np.empty(n), np.empty(n)
    state, nb_owner, nb_pos, ob_owner, ob_pos = map(np.ascontiguousarray,  # as the edge kernels take them
                                                    (p.state, p.nb_owner, p.nb_pos, p.ob_owner, p.ob_pos))
    k.edge_errors(state, nb_owner, nb_pos, edges.d, dv.lead, dv.lead_target, dv.lead_d, ob_owner, ob_pos,
                  edges.ob_d, diff, dist, q)
    np.tanh(q, out=q)
    force, out, flags = np.empty((b, 2)), np.empty((OUTPUTS, b)), np.empty((FLAGS, b), dtype=bool)
    k.control(state, nb_owner, edges.K, dv.lead, dv.lead_K, ob_owner, edges.ob_K, diff, dist, q, mem.values,
              mem.tracking, dv.gains, cfg.use_ddphi, dv.translation_first, cfg.use_safety, cfg.use_escape, cfg.dt,
              force, out, flags)
    return [force, out, flags]


@pytest.fixture(scope="module", autouse=True)
def linked_only():
    """control_step taking tanh of the linked edges only, whatever numpy's tanh costs on this CPU."""
    saved = controller._tanh_of_every_edge
    controller._tanh_of_every_edge = False
    yield
    controller._tanh_of_every_edge = saved


def _canon(a: np.ndarray) -> bytes:
    return (np.where(np.isnan(a), np.nan, a) if a.dtype.kind == "f" else a).tobytes()


@settings(max_examples=80, deadline=None)
@given(n=st.integers(1, 30), data=st.data(), radius=st.sampled_from([0.5, 1.0, 2.0, np.inf]),
       k_obstacle=st.sampled_from([0.0, 1.5]), safety=st.booleans(), escape=st.booleans(),
       odd=st.sampled_from([None, np.inf, -np.inf, np.nan]))
def test_tanh_of_the_linked_edges_gives_the_law_of_all(kernel, n: int, data, radius: float, k_obstacle: float,
                                                       safety: bool, escape: bool, odd: float | None) -> None:
    sc = make_scenario("lattice", formation={"lattice": {"spacing": 1.0, "kind": "square", "count": n, "jitter": 0.0}},
                       gains={"K": 1.0, "K_obstacle": k_obstacle}, sensing={"radius": float(radius)},
                       obstacles=[{"center": [0.5, 0.5], "radius": 0.2}],
                       controller={"safety": safety, "escape": escape})
    cfg = ControllerConfig.from_scenario(sc)
    # positions on a 0.5 grid (robots at one point, at the radius) or anywhere near
    grid = st.integers(-2, 8).map(lambda k: 0.5 * k)
    pos = data.draw(hnp.arrays(np.float64, (n, 2), elements=st.one_of(grid, st.floats(-1, 5))))
    state = np.zeros((n, 5))
    state[:, :2] = pos
    state[:, 2:] = data.draw(hnp.arrays(np.float64, (n, 3), elements=st.floats(-3, 3)))
    p = sensing.sense(state, radius, np.array([[0.5, 0.5]]), np.array([0.2]))
    if odd is not None and len(p.nb_pos):
        p.nb_pos = p.nb_pos.copy()
        p.nb_pos[data.draw(st.integers(0, len(p.nb_pos) - 1))] = odd
    mem = ControllerState.initial(n)
    mem.values[:] = data.draw(hnp.arrays(np.float64, mem.values.shape, elements=st.floats(-1, 1)))
    mem.tracking[:] = data.draw(hnp.arrays(np.bool_, n))
    with np.errstate(all="ignore"):
        want = reference(cfg, mem, p)
        out, _ = control_step(cfg, mem, p)
    assert _canon(out.force) == _canon(want[0])
    assert _canon(out.phi.base) == _canon(want[1])  # the (OUTPUTS, B) block the output's rows are views of
    assert out.phi_held.base.tobytes() == want[2].tobytes()


@pytest.mark.parametrize("n", [0, 1])
def test_no_robot_and_one_robot_without_neighbours(kernel, n: int) -> None:
    sc = make_scenario("lattice", formation={"lattice": {"spacing": 1.0, "kind": "square", "count": max(n, 1)}})
    cfg = ControllerConfig.from_scenario(sc, np.arange(n))
    state = np.zeros((n, 5))
    p = sensing.sense(state, 2.0, np.zeros((0, 2)), np.zeros(0))
    mem = ControllerState.initial(n)
    want = reference(cfg, mem, p)
    out, _ = control_step(cfg, mem, p)
    assert out.force.tobytes() == want[0].tobytes() and len(out.f1) == n


@settings(max_examples=100, deadline=None)
@given(data=st.data(), n=st.integers(1, 20))
def test_the_kernels_wrap_is_numpys_for_any_heading(kernel, data, n: int) -> None:
    """e = wrap(theta - phi) of the law against wrap_angle: agent.kernel._wrap_near where |pi - (theta - phi)| < 4 pi
    (fmod as x -+ 2 pi), _wrap (fmod skipped where |x| < 2 pi) beyond, both in one block of robots."""
    sc = make_scenario("lattice", formation={"lattice": {"spacing": 1.0, "kind": "square", "count": n}})
    cfg = ControllerConfig.from_scenario(sc)
    edges = [k * np.pi + d for k in (-5, -4, -3, -2, -1, 1, 2, 3, 4, 5) for d in (0.0, 1e-15, -1e-15, 1e-9, -1e-9)]
    angles = st.one_of(st.floats(-1e6, 1e6), st.floats(-20.0, 20.0), st.sampled_from(
        [0.0, -0.0, np.pi, -np.pi, 2 * np.pi, -2 * np.pi, 3 * np.pi, np.nextafter(2 * np.pi, 0),
         np.nextafter(4 * np.pi, 0), np.nextafter(-4 * np.pi, 0), np.inf, np.nan, *edges]))
    state = np.zeros((n, 5))
    state[:, 2] = data.draw(hnp.arrays(np.float64, n, elements=angles))
    force = data.draw(hnp.arrays(np.float64, (n, 2), elements=st.floats(-5, 5)))
    mem = ControllerState.initial(n)
    out, flags = np.empty((OUTPUTS, n)), np.empty((FLAGS, n), dtype=bool)
    dv = cfg.derived
    with np.errstate(all="ignore"):
        kernel.law(state, force, mem.values, mem.tracking, dv.gains, cfg.use_ddphi, dv.translation_first, cfg.dt,
                   out, flags)
        want = controller.wrap_angle(state[:, 2] - out[controller.PHI])
    assert _canon(out[controller.E]) == _canon(want)
