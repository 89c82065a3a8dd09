"""W_trans = sum V_ij + sum m v^2/2 never rises without saturation (NOTES.md), and the metric sees rises."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from formation.plant.world import World
from formation.tools.logs.metrics import LYAPUNOV_RISE_TOLERANCE, lyapunov_rises
from formation.tools.logs.report import analyse
from formation.tools.sim import run_sim

from conftest import make_scenario


def _lyapunov(tmp_path: Path, **changes) -> tuple[np.ndarray, object]:
    sc = make_scenario("formation", **changes)
    run_sim(sc, tmp_path / "run.mcap")
    a = analyse(tmp_path)
    return a.lyapunov, a.report


def test_lyapunov_never_rises_unsaturated_with_symmetric_gains(tmp_path: Path) -> None:
    W, report = _lyapunov(tmp_path, robot={"force_limit": 1e4}, duration=12.0)
    assert report.saturated_fraction == 0.0
    rises = np.diff(W) > 1e-8 * W[0]
    assert not rises.any(), f"W_trans rose at steps {np.flatnonzero(rises)[:5]}"
    assert report.lyapunov_rises == 0 and report.lyapunov_max_rise < 1 + 1e-6
    assert W[-1] < 1e-3 * W[0]


def test_lyapunov_rises_are_detected_when_saturation_clips_damping(tmp_path: Path) -> None:
    """Independent wheel clipping under a tight limit cuts k_v v and W_trans rises."""
    W, report = _lyapunov(tmp_path, robot={"force_limit": 1.0}, controller={"saturation": "clip"}, duration=12.0)
    assert report.saturated_fraction > 0.05
    assert report.lyapunov_rises > 0 and report.lyapunov_max_rise > 1 + LYAPUNOV_RISE_TOLERANCE


def test_translation_first_keeps_lyapunov_decrease_under_saturation(tmp_path: Path) -> None:
    """Giving u precedence over tau keeps the translational law, so W_trans still never rises."""
    W, report = _lyapunov(tmp_path, robot={"force_limit": 1.0}, duration=12.0)
    assert report.saturated_fraction > 0.05
    assert report.lyapunov_rises == 0 and report.lyapunov_max_rise < 1 + LYAPUNOV_RISE_TOLERANCE


def test_a_slow_rise_of_small_steps_is_one_climb() -> None:
    """A climb to 2.2x made of 2,100 steps, each far below 1e-8 of W(0) (what V-B does late), counts."""
    fall = np.geomspace(14.0, 1e-5, 1000)
    W = np.r_[fall, np.linspace(1e-5, 2.2e-5, 2101)[1:]]
    assert np.diff(W).max() < 1e-8 * W[0]
    rises, max_rise = lyapunov_rises(W)
    assert rises == 1 and max_rise == pytest.approx(2.2)
    assert lyapunov_rises(fall) == (0, 1.0)
    assert lyapunov_rises(np.zeros(10)) == (0, 1.0)


def test_climbs_end_at_a_new_low_and_ripples_below_the_tolerance_do_not_count() -> None:
    ripple = 1.0 + 0.3 * LYAPUNOV_RISE_TOLERANCE
    assert lyapunov_rises(np.array([4.0, 2.0, 2.0 * ripple, 1.0]))[0] == 0
    rises, max_rise = lyapunov_rises(np.array([4.0, 2.0, 3.0, 2.5, 3.0, 1.0, 1.5, 0.5]))
    assert rises == 2 and max_rise == pytest.approx(1.5)


def test_without_the_force_quantization_v_b_never_climbs(tmp_path: Path, monkeypatch) -> None:
    """The late climb of W_trans in V-B (test_experiments) is the 0.001 N wheel-force quantization:
    with the forces passed on unquantized the same run's W_trans only falls (docs/lyapunov.md)."""
    def unquantized(world: World, c1, c2, f1, f2, out, rows=slice(None)) -> None:
        """World.drive without the CAN frame's quantization: the drivers' clip, then RK4."""
        f1[:], f2[:] = world.apply_commands(c1, c2, rows)
        if out is not None:
            world.integrate(f1, f2, out, rows)

    monkeypatch.setattr(World, "drive", unquantized)
    run_sim(make_scenario("flocking"), tmp_path / "run.mcap", record="truth")
    report = analyse(tmp_path).report
    assert report.outcome == "reached"
    assert report.lyapunov_rises == 0 and report.lyapunov_max_rise < 1 + 1e-6
