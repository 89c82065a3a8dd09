"""The shipped scenarios reproduce the paper's three experiments through ``formation sim``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from formation.bus.can_frames import FORCE_SCALE
from formation.tools.cli import main
from formation.tools.logs.plots import heading_spread, relative_headings, snapshot_places
from formation.tools.logs.report import Analysis, analyse
from formation.tools.logs.timeseries import RunSeries

from conftest import SCENARIOS

PLOTS = ["trajectories.png", "velocities.png", "orientations.png", "formation_error.png", "lyapunov.png"]


def _sim(name: str, out: Path, *extra: str) -> dict:
    assert main(["sim", str(SCENARIOS / f"{name}.toml"), "-o", str(out), "-q", *extra]) == 0
    for png in PLOTS:
        data = (out / "plots" / png).read_bytes()
        assert data.startswith(b"\x89PNG") and len(data) > 10_000, png
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def runs(paper_sims: dict[str, Path]) -> dict[str, tuple[Path, dict]]:
    out = {}
    for name, d in paper_sims.items():
        for png in PLOTS:
            data = (d / "plots" / png).read_bytes()
            assert data.startswith(b"\x89PNG") and len(data) > 10_000, png
        out[name] = (d, json.loads((d / "report.json").read_text()))
    return out


@pytest.fixture(scope="module")
def analyses(runs) -> dict[str, Analysis]:
    """Each paper run's series and W_trans, read back from its recording."""
    return {name: analyse(d) for name, (d, _) in runs.items()}


def test_v_a_formation_forms_within_15s(runs) -> None:
    r = runs["formation"][1]
    assert r["outcome"] == "formed" and not r["local_minimum"]
    assert r["time_to_form"] is not None and r["time_to_form"] < 15.0
    assert r["formation_error_final"] < 0.05
    assert r["contacts"] == 0 and r["leader_target_distance_final"] is None


def test_v_b_flocking_reaches_target_and_reforms(runs) -> None:
    r = runs["flocking"][1]
    assert r["outcome"] == "reached"
    assert r["leader_target_distance_final"] < 0.1 and r["time_to_reach"] is not None
    assert r["formation_error_final"] < 0.05
    assert r["time_to_form"] is not None and r["time_to_form"] < 60.0
    assert r["contacts"] == 0


def test_v_c_obstacle_passed_with_clearance_and_target_reached(runs) -> None:
    r = runs["obstacle"][1]
    assert r["min_obstacle_clearance"] > 0 and r["contacts"] == 0
    assert r["outcome"] == "reached" and r["leader_target_distance_final"] < 0.1
    assert r["formation_error_final"] < 0.05


def test_report_recomputed_from_recording_alone(runs, tmp_path: Path, capsys) -> None:
    run_dir, report = runs["obstacle"]
    lone = tmp_path / "copy.mcap"
    lone.write_bytes((run_dir / "run.mcap").read_bytes())  # nothing beside it
    assert main(["report", str(lone), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == report


def test_local_minimum_is_reported(tmp_path: Path) -> None:
    """A random start that settles with two outer robots swapped (NOTES.md) says so."""
    r = _sim("formation", tmp_path, "--set", "robots=[]", "--set", "initial.box=[0, 0, 4, 4]", "--set", "seed=1")
    assert r["outcome"] == "local_minimum" and r["local_minimum"] and r["ended_at_rest"]
    assert 0.5 < r["formation_error_final"] < 0.6


def test_sweep_counts_outcomes_over_seeds(tmp_path: Path) -> None:
    """Seeds 1 and 3 of the random V-A start: one local minimum, one formed (README table)."""
    args = ["sweep", str(SCENARIOS / "formation.toml"), "--seeds", "1,3", "-q", "-o", str(tmp_path),
            "--set", "robots=[]", "--set", "initial.box=[0,0,4,4]", "--set", "duration=14"]
    assert main(args) == 0
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["seed"] for r in data["runs"]] == [1, 3]
    assert [r["outcome"] for r in data["runs"]] == ["local_minimum", "formed"]
    assert [(r["result"], r["minimum"]) for r in data["runs"]] == [("local_minimum", "swap 2-3 / 4-5"), ("formed", None)]
    s = data["summary"]
    assert (s["runs"], s["results"], s["success_rate"]) == (2, {"formed": 1, "local_minimum": 1}, 0.5)
    assert s["failed_seeds"] == {"local_minimum: swap 2-3 / 4-5": [1]}


def _coasting_speeds(s: RunSeries, seconds: float = 1.0) -> np.ndarray:
    """Largest |v| of every stretch of at least ``seconds`` in which a robot's applied wheel forces were both 0."""
    coasting = np.vstack([np.zeros(s.scenario.n, bool), (s.f1 == 0) & (s.f2 == 0), np.zeros(s.scenario.n, bool)])
    speeds = []
    for i in range(s.scenario.n):
        edges = np.flatnonzero(np.diff(coasting[:, i].astype(int)))
        speeds += [np.abs(s.v[a:b, i]).max() for a, b in zip(edges[::2], edges[1::2])
                   if b - a >= seconds / s.scenario.dt]
    return np.array(speeds)


def test_lyapunov_climbs_late_in_v_b_and_v_c_in_steps_too_small_to_see_one_by_one(runs, analyses) -> None:
    """V-B and V-C: after about 64 s and 77 s W_trans climbs to 2.1-2.3x its lowest value, in
    thousands of steps each below 1e-8 of W_trans(0), while the robots coast with both wheel
    forces rounded to 0 (docs/lyapunov.md); V-A's W_trans only falls."""
    for name, low_after in (("flocking", 60.0), ("obstacle", 70.0)):
        r, a = runs[name][1], analyses[name]
        W, t, s = a.lyapunov, a.series.t, a.series
        assert r["lyapunov_rises"] >= 1 and 2.0 < r["lyapunov_max_rise"] < 2.5, name
        k = int(np.argmin(W))
        assert t[k] > low_after and W[-1] > 2.0 * W[k], name
        assert np.diff(W).max() < 1e-8 * W[0], name  # what a per-step threshold would have seen: nothing
        assert ((s.f1[k:] == 0) & (s.f2[k:] == 0)).mean() > 0.9, name
    r = runs["formation"][1]
    assert r["lyapunov_rises"] == 0 and r["lyapunov_max_rise"] < 1 + 1e-6


def test_force_quantization_leaves_speeds_up_to_one_count_over_k_v(analyses) -> None:
    """One count of the wheel forces (0.001 N) can hold the damping k_v v: robots coast at up to
    about 0.001 / k_v (README, docs/lyapunov.md). V-A ends at up to 2.8e-4 m/s (bound 5e-4 m/s);
    V-B and V-C coast for seconds at about 2.1e-3 m/s (bound 2e-3 m/s) and end below 1e-4 m/s."""
    for name in ("formation", "flocking", "obstacle"):
        s = analyses[name].series
        bound = FORCE_SCALE / s.scenario.gains.k_v
        coasting = _coasting_speeds(s)
        assert len(coasting) and 0.4 * bound < coasting.max() < 1.25 * bound, name
    final = np.abs(analyses["formation"].series.v[-1])
    assert 2e-4 < final.max() < FORCE_SCALE / analyses["formation"].series.scenario.gains.k_v
    for name in ("flocking", "obstacle"):
        assert np.abs(analyses[name].series.v[-1]).max() < 1e-4, name


def test_v_b_headings_agree_modulo_two_pi_as_in_fig_8(analyses) -> None:
    """Unwrapped, V-B's final headings are turns apart; relative to their circular mean, in (-pi, pi], they agree."""
    theta = analyses["flocking"].series.theta
    unwrapped = np.unwrap(theta, axis=0)[-1]
    assert np.ptp(unwrapped) > 4 * np.pi
    rel, _ = relative_headings(theta)
    assert (rel > -np.pi).all() and (rel <= np.pi).all()
    arc, std = heading_spread(theta[-1:])
    assert arc[0] < 0.1 and std[0] < 0.05 and np.ptp(rel[-1]) == pytest.approx(arc[0])


def test_heading_spread_is_taken_around_the_circle() -> None:
    theta = np.array([[np.pi - 0.01, -np.pi + 0.01, np.pi], [0.0, 0.5, 1.0]])
    arc, std = heading_spread(theta)
    assert arc == pytest.approx([0.02, 1.0])
    assert (std > 0).all() and std[0] < 0.02
    rel, mean = relative_headings(theta)
    assert np.abs(rel[0]).max() == pytest.approx(0.01) and abs(abs(mean[0]) - np.pi) < 1e-9


def test_trajectory_snapshots_that_overlap_share_one_label(analyses) -> None:
    """V-A's snapshots all cover one place (one label, links once); V-C's last three cover the target."""
    def times(name: str) -> list[list[float]]:
        s = analyses[name].series
        return [[round(float(s.t[m])) for group in place for m in group] for place in snapshot_places(s)]

    assert times("formation") == [[0, 4, 8, 12, 16, 20]]
    assert times("obstacle") == [[0], [18], [36], [54, 72, 90]]
