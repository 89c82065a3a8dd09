"""The shipped scenarios reproduce the paper's three experiments through ``formation sim``."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from formation.tools.cli import main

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
