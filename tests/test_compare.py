"""formation compare: per-robot trajectory differences of two recordings and their reports side by side."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from formation.bus.scenario import parse_scenario
from formation.tools.cli import main
from formation.tools.logs.compare import compare_runs
from formation.tools.logs.report import analyse, report_dict
from formation.tools.sim import run_sim

from conftest import make_scenario, scenario_data


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Short formation runs: a, a again, a changed gain, a shorter one, and a 3-robot one."""
    root = tmp_path_factory.mktemp("compare")
    three = scenario_data("formation")
    three["robots"] = three["robots"][:3]
    three["formation"]["d"] = [row[:3] for row in three["formation"]["d"][:3]]
    three["duration"] = 1.0
    scenarios = {
        "a": make_scenario("formation", duration=1.0),
        "again": make_scenario("formation", duration=1.0),
        "gain": make_scenario("formation", duration=1.0, gains={"k_p": 3.0}),
        "short": make_scenario("formation", duration=0.5),
        "three": parse_scenario(three, "three robots"),
    }
    out = {}
    for name, sc in scenarios.items():
        out[name] = root / f"{name}.mcap"
        run_sim(sc, out[name])
    return out


def _compare(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, dict, str]:
    code = main(["compare", *map(str, args), "--json"])
    out, err = capsys.readouterr()
    return code, json.loads(out) if out else {}, err


def test_identical_runs_differ_by_exactly_zero(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, c, err = _compare(capsys, runs["a"], runs["again"], "--tolerance", "0")
    assert code == 0 and c["within_tolerance"] and c["notes"] == [] and err == ""
    assert c["common_steps"] == 201 and c["max_position_difference"] == 0.0
    for r in c["robots"]:
        assert r["max_position"] == r["mean_position"] == r["final_position"] == r["max_heading"] == 0.0
    assert all(row["a"] == row["b"] for row in c["metrics"].values())
    assert all(row["delta"] == 0 for row in c["metrics"].values() if row["delta"] is not None)


def test_a_changed_gain_differs_and_the_metric_delta_is_b_minus_a(runs: dict[str, Path],
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code, c, _ = _compare(capsys, runs["a"], runs["gain"])
    assert code == 0 and "within_tolerance" not in c
    assert all(r["max_position"] > 0 and r["mean_position"] > 0 and r["max_heading"] > 0 for r in c["robots"])
    assert all(0 <= r["time_of_max"] <= 1.0 for r in c["robots"])
    assert all(r["max_position"] >= r["final_position"] and r["max_position"] >= r["mean_position"]
               for r in c["robots"])
    ra, rb = report_dict(analyse(runs["a"]).report), report_dict(analyse(runs["gain"]).report)
    numeric = [k for k, v in ra.items() if isinstance(v, (int, float)) and not isinstance(v, bool)
               and isinstance(rb[k], (int, float))]
    assert "lyapunov_final" in numeric and "formation_error_final" in numeric
    for key in numeric:
        assert c["metrics"][key] == {"a": ra[key], "b": rb[key], "delta": rb[key] - ra[key]}, key
    assert c["metrics"]["lyapunov_final"]["delta"] != 0
    assert c["metrics"]["outcome"]["delta"] is None and c["metrics"]["time_to_form"]["delta"] is None


def test_tolerance_sets_the_exit_status(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    biggest = compare_runs(runs["a"], runs["gain"]).max_position
    code, c, err = _compare(capsys, runs["a"], runs["gain"], "--tolerance", biggest / 2)
    assert code == 1 and not c["within_tolerance"] and "exceeded: position difference" in err
    code, c, _ = _compare(capsys, runs["a"], runs["gain"], "--tolerance", biggest)
    assert code == 0 and c["within_tolerance"]
    assert main(["compare", str(runs["a"]), str(runs["again"]), "--tolerance", "-1"]) == 2


def test_the_figure_is_written(runs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "figs" / "compare.png"
    assert main(["compare", str(runs["a"]), str(runs["gain"]), "-o", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000
    text = capsys.readouterr().out
    text = text.replace("\n", "")  # a long path wraps at the terminal width
    assert "max |dr| m" in text and "lyapunov_final" in text and "compare.png" in text


def test_common_steps_of_runs_of_different_length(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    code, c, err = _compare(capsys, runs["a"], runs["short"])
    assert code == 0 and c["common_steps"] == 101 and (c["first_step"], c["last_step"]) == (0, 100)
    assert c["max_position_difference"] == 0.0, "the same run, aligned step by step"
    assert "steps differ (A 201 steps 0..200, B 101 steps 0..100)" in c["notes"][0] and "note:" in err


def test_different_robot_counts_are_one_clear_error(runs: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", str(runs["a"]), str(runs["three"])]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.strip() == f"error: cannot compare: {runs['a']} has 5 robots, {runs['three']} has 3"
