"""W_trans = sum V_ij + sum m v^2/2 never rises without saturation (NOTES.md), and the metric sees rises."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from formation.tools.report import analyse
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
    assert report.lyapunov_rises == 0
    assert W[-1] < 1e-3 * W[0]


def test_lyapunov_rises_are_detected_when_saturation_clips_damping(tmp_path: Path) -> None:
    """Independent wheel clipping under a tight limit cuts k_v v and W_trans rises."""
    W, report = _lyapunov(tmp_path, robot={"force_limit": 1.0}, controller={"saturation": "clip"}, duration=12.0)
    assert report.saturated_fraction > 0.05
    assert report.lyapunov_rises > 0


def test_translation_first_keeps_lyapunov_decrease_under_saturation(tmp_path: Path) -> None:
    """Giving u precedence over tau keeps the translational law, so W_trans still never rises."""
    W, report = _lyapunov(tmp_path, robot={"force_limit": 1.0}, duration=12.0)
    assert report.saturated_fraction > 0.05
    assert report.lyapunov_rises == 0
