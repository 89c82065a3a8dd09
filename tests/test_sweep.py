"""Batched sweeps: many seeds as one batch of worlds, equal to formation sim of each seed; classes; grids; Dask."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

from formation.bus.scenario import read_scenario
from formation.plant.worlds import Worlds
from formation.tools.sweeps.batch import run_worlds
from formation.tools.cli import main
from formation.tools.launch.launcher import free_port
from formation.tools.logs.metrics import compute_report
from formation.tools.sweeps.outcomes import minimum_kind, result_of, summary, wilson
from formation.tools.logs.report import analyse, report_dict
from formation.tools.sim import run_sim
from formation.tools.sweeps.sweep import chunks, parse_grid, sweep

from conftest import SCENARIOS, leftover_children

RANDOM = ["robots=[]", "initial.box=[0,0,4,4]"]


@pytest.mark.parametrize("name, extra", [("formation", ["duration=6"]), ("obstacle", ["duration=4"]),
                                         ("flocking", ["duration=4"])])
def test_batch_equals_formation_sim_of_each_seed(name: str, extra: list[str], tmp_path: Path) -> None:
    """Each world of a batch: the same truth, saturation flags, contacts and report as formation sim of its seed."""
    sc, _ = read_scenario(SCENARIOS / f"{name}.toml", [*RANDOM, *extra])
    seeds = [8, 1, 3]  # 8 touches (V-A), 1 ends in a swap
    series = run_worlds(sc, seeds)
    for seed, s in zip(seeds, series):
        run_sim(msgspec.structs.replace(sc, seed=seed), tmp_path / f"{seed}.mcap")
        a = analyse(tmp_path / f"{seed}.mcap")
        for col in ("x", "y", "theta", "v", "omega", "f1", "f2", "saturated"):
            assert np.array_equal(getattr(a.series, col), getattr(s, col)), (name, seed, col)
        assert a.series.contacts == s.contacts
        assert report_dict(a.report) == report_dict(compute_report(s))
    if name == "formation":
        assert any(s.contacts[k] for k in range(len(s.t)) for s in series[:1])  # the contact path is exercised


def test_worlds_never_sense_across_worlds() -> None:
    """Two worlds started on top of each other: each robot perceives the N-1 robots of its own world only."""
    sc, _ = read_scenario(SCENARIOS / "formation.toml", RANDOM)
    w = Worlds(sc, [4, 4])  # the same start twice: every robot has a twin in the other world at 0 m
    p = w.sense()
    assert len(p.nb_owner) == 2 * sc.n * (sc.n - 1)
    assert np.array_equal(p.nb_owner // sc.n, np.repeat([0, 1], sc.n * (sc.n - 1)))
    assert not w.touching().any()  # twins do not touch: they are in different worlds
    assert set(p.nb_robot.tolist()) == set(range(sc.n))


def test_worlds_refuse_what_they_cannot_batch() -> None:
    sc, _ = read_scenario(SCENARIOS / "lattice.toml", [])
    with pytest.raises(ValueError, match="lattice|robots"):
        Worlds(sc, [0])


def test_classes_of_known_seeds() -> None:
    """V-A from random starts: seed 8 overlaps (a contact, though it forms), seed 1 is the 2-3 / 4-5 swap, 3 forms."""
    sc, _ = read_scenario(SCENARIOS / "formation.toml", RANDOM)
    series = dict(zip([8, 1, 3], run_worlds(sc, [8, 1, 3])))
    reports = {k: compute_report(s) for k, s in series.items()}
    assert reports[8].outcome == "formed" and reports[8].contacts >= 1
    assert result_of(reports[8]) == "contact"
    assert result_of(reports[1]) == "local_minimum"
    assert minimum_kind(sc, series[1].positions[-1]) == "swap 2-3 / 4-5"
    assert result_of(reports[3]) == "formed"
    formed = series[3].positions[-1]
    assert minimum_kind(sc, formed) == "other"  # nothing to exchange in a formed star


def test_wilson_interval() -> None:
    lo, hi = wilson(505, 1000)
    assert lo == pytest.approx(0.4741, abs=1e-4) and hi == pytest.approx(0.5359, abs=1e-4)
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0 and wilson(0, 0) is None


def test_summary_lists_failed_seeds_by_kind() -> None:
    rows = [{"seed": s, "result": r, "minimum": m, "outcome": o, "contacts": c} for s, r, m, o, c in [
        (0, "formed", None, "formed", 0), (1, "local_minimum", "swap 2-3", "local_minimum", 0),
        (2, "contact", None, "formed", 1), (3, "local_minimum", "swap 2-3", "local_minimum", 0)]]
    s = summary(rows)
    assert s["results"] == {"formed": 1, "local_minimum": 2, "contact": 1}
    assert s["failed_seeds"] == {"contact": [2], "local_minimum: swap 2-3": [1, 3]}
    assert s["success_rate"] == 0.25 and s["contacts"] == 1


def test_seeds_are_bounded() -> None:
    from formation.tools.sweeps.sweep import MAX_SEEDS, parse_seeds

    assert len(parse_seeds(f"0-{MAX_SEEDS - 1}")) == MAX_SEEDS
    with pytest.raises(ValueError, match="seeds in one sweep"):
        parse_seeds("0-99999999999999")
    with pytest.raises(ValueError, match="seeds in one sweep"):
        parse_seeds(f"0-{MAX_SEEDS - 1},5")


def test_long_runs_make_smaller_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """A chunk holds at most CHUNK_BYTES of series: long runs go in fewer worlds per batch, with the same rows."""
    import formation.tools.sweeps.sweep as sw

    sizes = []
    real = sw.run_chunk
    monkeypatch.setattr(sw, "run_chunk", lambda sc, part: sizes.append(len(part)) or real(sc, part))
    monkeypatch.setattr(sw, "CHUNK_BYTES", 2 * 401 * 5 * sw.SERIES_BYTES)  # two worlds of 2 s
    rows = sw.sweep(str(SCENARIOS / "formation.toml"), [*RANDOM, "duration=2"], list(range(5)), jobs=1)
    assert sizes == [2, 2, 1] and [r["seed"] for r in rows] == list(range(5))


def test_chunks_cover_the_seeds_in_order() -> None:
    seeds = list(range(1000))
    parts = chunks(seeds, 2)
    assert [s for p in parts for s in p] == seeds and max(map(len, parts)) <= 100 and len(parts) >= 8
    assert chunks([5, 6], 2) == [[5, 6]]
    assert chunks(list(range(10)), 2, size=3) == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9]]  # --chunk is the most


def test_sweep_batched_equals_per_seed_recorded(tmp_path: Path) -> None:
    """The batch path and the recorded per-seed path (--keep-runs) give the same rows."""
    sets = [*RANDOM, "duration=5"]
    batched = sweep(str(SCENARIOS / "formation.toml"), sets, [0, 1, 2], jobs=1)
    recorded = sweep(str(SCENARIOS / "formation.toml"), sets, [0, 1, 2], jobs=1, keep_dir=tmp_path)
    assert batched == recorded
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seed-0", "seed-1", "seed-2"]


def test_sweep_cli_writes_summary_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = ["sweep", str(SCENARIOS / "formation.toml"), "--seeds", "0-11", "-o", str(tmp_path), "-j", "2",
            *(x for s in RANDOM for x in ("--set", s))]
    assert main(args) == 0
    out = capsys.readouterr().out
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert [r["seed"] for r in data["runs"]] == list(range(12))
    s = data["summary"]
    assert s["runs"] == 12 and s["failed_seeds"]["contact"] == [8]
    assert "success rate" in out and "95 % interval" in out and "seeds 8" in out
    for png in ("starts.png", "time_to_form.png"):
        assert (tmp_path / "plots" / png).stat().st_size > 10_000
    assert not leftover_children()


def test_grid_sweep_table_and_heatmap(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = ["sweep", str(SCENARIOS / "formation.toml"), "--seeds", "0-3", "-o", str(tmp_path), "-j", "1",
            "--grid", "gains.k_p=[2,4]", "--grid", "gains.k_v=[1,2]", "--set", "duration=4",
            *(x for s in RANDOM for x in ("--set", s))]
    assert main(args) == 0
    data = json.loads((tmp_path / "sweep.json").read_text())
    assert [g["set"] for g in data["grid"]] == [{"gains.k_p": 2, "gains.k_v": 1}, {"gains.k_p": 2, "gains.k_v": 2},
                                                {"gains.k_p": 4, "gains.k_v": 1}, {"gains.k_p": 4, "gains.k_v": 2}]
    assert all(g["summary"]["runs"] == 4 for g in data["grid"])
    assert (tmp_path / "sweep-gains.k_p=4-gains.k_v=2.json").exists()
    assert (tmp_path / "plots" / "grid.png").stat().st_size > 10_000
    assert "gains.k_p" in capsys.readouterr().out


def test_grid_values_make_safe_file_names(tmp_path: Path) -> None:
    """A grid value with '/' or spaces (here a run name) names its sweep-<point>.json without them."""
    args = ["sweep", str(SCENARIOS / "formation.toml"), "--seeds", "0", "-o", str(tmp_path), "-q", "-j", "1",
            "--grid", 'description=["a/b c", "d"]', "--set", "duration=0.5"]
    assert main(args) == 0
    assert sorted(p.name for p in tmp_path.glob("sweep-*.json")) == ["sweep-description=a_b_c.json",
                                                                      "sweep-description=d.json"]


@pytest.mark.parametrize("spec, problem", [("gains.k_p", "expected KEY"), ("gains.k_p=3", "non-empty list"),
                                           ("gains.k_p=[", "not a TOML list"), ("a=[1]", None)])
def test_grid_specs(spec: str, problem: str | None) -> None:
    if problem is None:
        assert parse_grid([spec]) == [("a", [1])]
        with pytest.raises(ValueError, match="twice"):
            parse_grid([spec, spec])
        with pytest.raises(ValueError, match="combinations"):
            parse_grid([f"k{i}=[1,2,3]" for i in range(6)])
    else:
        with pytest.raises(ValueError, match=problem):
            parse_grid([spec])


def test_keep_runs_does_not_go_with_a_scheduler(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "formation.tools.cli", "sweep", str(SCENARIOS / "formation.toml"),
                        "--seeds", "0-1", "-o", str(tmp_path / "s"), "--keep-runs", "--scheduler",
                        "tcp://127.0.0.1:1", "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--keep-runs" in r.stderr and "Traceback" not in r.stderr


def test_bad_grid_value_is_one_clear_error(tmp_path: Path) -> None:
    """A grid value the scenario refuses fails before any run, naming the key."""
    r = subprocess.run([sys.executable, "-m", "formation.tools.cli", "sweep", str(SCENARIOS / "formation.toml"),
                        "--seeds", "0-1", "-o", str(tmp_path / "s"), "--grid", "gains.k_v=[1,-2]", "-q"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "k_v" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "s" / "sweep.json").exists()


@pytest.fixture
def dask_cluster(tmp_path: Path):
    """A real Dask scheduler and two workers on loopback (dashboards on loopback too), stopped after the test."""
    pytest.importorskip("distributed")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    logs = [open(tmp_path / f"dask-{k}.log", "w") for k in range(3)]
    procs = [subprocess.Popen([*dask, "--host", "127.0.0.1", "--port", str(port), "--dashboard-address",
                               "127.0.0.1:0"], stdout=logs[0], stderr=subprocess.STDOUT)]
    try:
        for k in (1, 2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--host", "127.0.0.1", "--nthreads",
                 "1", "--no-nanny", "--dashboard-address", "127.0.0.1:0", "--name", f"w{k}"],
                stdout=logs[k], stderr=subprocess.STDOUT))
        from distributed import Client

        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for p in reversed(procs):  # the workers first, while their scheduler is there to let them go at once
            p.terminate()
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs:
            f.close()


def test_dask_sweep_equals_in_process(dask_cluster: str, tmp_path: Path) -> None:
    """--scheduler sends the batches to a real cluster: the same sweep.json rows and summary as in-process."""
    common = ["sweep", str(SCENARIOS / "formation.toml"), "--seeds", "0-23", "-q", "--set", "duration=8",
              *(x for s in RANDOM for x in ("--set", s))]
    t0 = time.monotonic()
    assert main([*common, "-o", str(tmp_path / "dask"), "--scheduler", dask_cluster, "--chunk", "5"]) == 0
    took = time.monotonic() - t0
    assert main([*common, "-o", str(tmp_path / "here")]) == 0
    remote = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    local = json.loads((tmp_path / "here" / "sweep.json").read_text())
    assert remote["runs"] == local["runs"] and remote["summary"] == local["summary"]
    assert remote["scheduler"] == dask_cluster and local["scheduler"] is None
    logs = " ".join((tmp_path / f"dask-{k}.log").read_text() for k in (1, 2))
    assert logs.count("Starting Worker") == 2, logs[-2000:]
    assert took < 120
