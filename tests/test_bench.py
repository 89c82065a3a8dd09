"""Lattice formations (declared, sparse), the Verlet neighbour search, big-fleet sim recording modes and
``formation bench``: parsed and validated, equal to the dense formulation, no N x N arrays, bench.json written.

No timing assertions: these machines are shared and noisy; the bench itself reports ratios.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from formation.agent.controller import ControllerConfig, ControllerState, control_step
from formation.bus.can_frames import database
from formation.bus.recording import Recording
from formation.bus.scenario import ScenarioError, lattice_slots, parse_scenario, read_scenario
from formation.plant import sensing
from formation.plant.energy import Lyapunov, linked_pairs
from formation.plant.world import World
from formation.tools.cli import main
from formation.tools.logs.report import analyse
from formation.tools.sim import run_sim

from conftest import SCENARIOS

LATTICE = SCENARIOS / "lattice.toml"


def _lattice(count: int = 9, kind: str = "square", **top: object) -> dict:
    data = {"name": "lattice", "duration": 0.5, "dt": 0.005, "sensing": {"radius": 2.0},
            "formation": {"lattice": {"spacing": 1.0, "kind": kind, "count": count}}}
    data.update(top)
    return data


def _dense_twin(sc) -> object:
    """The same scenario with the lattice written out as dense d and K matrices and the start as poses."""
    data = sc.to_dict()
    data["formation"] = {"d": sc.distance_matrix().tolist(), "leader": sc.formation.leader}
    data["gains"]["K"] = sc.gain_matrix().tolist()
    data["robots"] = [{"pose": p} for p in sc.initial_poses().tolist()]
    data["initial"] = None
    return parse_scenario(data, "dense twin")


def test_lattice_parses_with_slots_links_and_a_default_start() -> None:
    sc = parse_scenario(_lattice(9), "lat.toml")
    assert sc.n == 9 and sc.formation.d is None
    slots = lattice_slots("square", 1.0, 9)
    assert slots.tolist() == [[0, 0], [1, 0], [2, 0], [0, 1], [1, 1], [2, 1], [0, 2], [1, 2], [2, 2]]
    poses = sc.initial_poses()
    assert poses.shape == (9, 3) and np.abs(poses[:, :2] - slots).max() <= 0.25
    assert (poses == sc.initial_poses()).all()  # the seed makes it repeatable
    i, j = linked_pairs(sc)
    assert len(i) == 12 + 8  # 3 x 3: six horizontal, six vertical, eight diagonal links
    K = sc.gain_matrix()
    dense_pairs = [(a, b) for a in range(9) for b in range(a + 1, 9) if K[a, b] > 0]
    assert list(zip(i.tolist(), j.tolist())) == dense_pairs
    hexa = parse_scenario(_lattice(9, "hex"), "hex.toml")
    hi, hj = linked_pairs(hexa)
    d = hexa.pair_terms(hi, hj)[0]
    assert len(hi) == 16 and np.allclose(d, 1.0)  # every hex link is one spacing long
    assert parse_scenario(_lattice(None, robots=[{"pose": [0, 0, 0]}, {"pose": [1, 0, 0]}]), "r").n == 2


@pytest.mark.parametrize("change,message", [
    (lambda d: d["formation"].update(d=[[0.0]]), "formation: give exactly one of d (N x N desired distances) or"),
    (lambda d: d["formation"].pop("lattice"), "formation.d: required key is missing"),
    (lambda d: d["formation"]["lattice"].pop("count"), "formation.lattice.count: required without [[robots]]"),
    (lambda d: d.update(robots=[{"pose": [0, 0, 0]}]), "formation.lattice.count: is 9 but 1 [[robots]] are listed"),
    (lambda d: d.update(gains={"K": [[0.0] * 9] * 9}), "gains.K: a lattice formation takes a scalar K"),
    (lambda d: d["formation"]["lattice"].update(kind="triangle"), "formation.lattice.kind: Invalid enum value"),
    (lambda d: d["formation"]["lattice"].update(spacing=0), "formation.lattice.spacing: Expected `float` > 0.0"),
])
def test_lattice_or_d_one_clear_error(change, message: str) -> None:
    data = copy.deepcopy(_lattice(9))
    change(data)
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data, "bad.toml")
    text = str(err.value)
    assert text.startswith("bad.toml: ") and message in text and "\n" not in text, text


@pytest.mark.parametrize("kind", ["square", "hex"])
def test_lattice_controller_equals_the_dense_matrices_bit_for_bit(kind: str) -> None:
    lat = parse_scenario(_lattice(9, kind, duration=0.25, target={"position": [6.0, 5.0]},
                                  formation={"lattice": {"spacing": 1.0, "kind": kind, "count": 9}, "leader": 5}),
                         "lat")
    dense = _dense_twin(lat)
    assert lat.lattice_links() is not None and dense.lattice_links() is None
    worlds = [World(lat), World(dense)]
    cfgs = [ControllerConfig.from_scenario(lat), ControllerConfig.from_scenario(dense)]
    assert cfgs[0].d.shape == (9, 0) and cfgs[1].d.shape == (9, 9)  # the lattice carries no matrix
    singles = [(ControllerConfig.from_scenario(lat, [r]), ControllerState.initial(1)) for r in range(9)]
    mems = [ControllerState.initial(9), ControllerState.initial(9)]
    for _ in range(lat.steps):
        outs = []
        for k in range(2):
            p = worlds[k].sense()
            out, mems[k] = control_step(cfgs[k], mems[k], p)
            outs.append(out)
            if k == 0:  # each robot alone, as its agent runs it, gives the same bits
                for r, (cfg, mem) in enumerate(singles):
                    one, mem = control_step(cfg, mem, p.select(r))
                    singles[r] = (cfg, mem)
                    assert one.f1[0] == out.f1[r] and one.f2[0] == out.f2[r]
            worlds[k].advance(out.f1, out.f2)
        for name in ("force", "phi", "e", "u", "tau", "f1", "f2"):
            assert np.array_equal(getattr(outs[0], name), getattr(outs[1], name)), name
    assert np.array_equal(worlds[0].state, worlds[1].state)
    pos = worlds[0].state[None, :, :2]
    v = worlds[0].state[None, :, 3]
    assert Lyapunov(lat)(pos, v)[0] == pytest.approx(Lyapunov(dense)(pos, v)[0], rel=1e-12)


def test_neighbour_search_equals_close_pairs_as_robots_move() -> None:
    rng = np.random.default_rng(7)
    pos = rng.uniform(0, 30, size=(400, 2))
    search = sensing.NeighbourSearch(2.0)
    for _ in range(60):
        pos = pos + rng.normal(0, 0.02, size=pos.shape)
        i, j = search.pairs(pos)
        ei, ej = sensing.close_pairs(pos, 2.0)
        assert np.array_equal(i, ei) and np.array_equal(j, ej)
        sub = search.subset(2.0)  # the kept candidates, as the controller gathers its terms from them
        assert np.array_equal(sub.cand_owner[sub.keep], i) and np.array_equal(sub.cand_robot[sub.keep], j)
        for reach in (0.3, 1.85):  # contacts ask a shorter reach; 1.85 is inside radius - skin
            got, want = search.within(pos, reach), sensing.close_pairs(pos, reach)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), reach
    assert 1 <= search.rebuilds < 60  # the candidate list is reused between rebuilds
    small = sensing.NeighbourSearch(2.0)
    few = pos[:30]
    assert all(np.array_equal(a, b) for a, b in zip(small.pairs(few), sensing.close_pairs(few, 2.0)))
    assert small.rebuilds == 0  # below DENSE_LIMIT all pairs, as before


def test_terms_gathered_from_the_candidates_give_the_same_bits() -> None:
    """The sim's controller takes d_ij, K_ij of its edges from the Verlet candidates' (nb_subset); an agent
    computes them from its own edges: the outputs must be the same bits, step after step."""
    import dataclasses

    sc, _ = read_scenario(LATTICE, ["formation.lattice.count=300", "duration=0.5"])
    world = World(sc)
    cfgs = [ControllerConfig.from_scenario(sc), ControllerConfig.from_scenario(sc)]
    mems = [ControllerState.initial(sc.n), ControllerState.initial(sc.n)]
    changes, last = 0, None
    for _ in range(sc.steps):
        p = world.sense()
        assert p.nb_subset is not None
        changes, last = changes + (p.nb_owner is not last), p.nb_owner
        with_subset, mems[0] = control_step(cfgs[0], mems[0], p)
        without, mems[1] = control_step(cfgs[1], mems[1], dataclasses.replace(p, nb_subset=None))
        for name in ("force", "phi", "u", "tau", "f1", "f2"):
            assert np.array_equal(getattr(with_subset, name), getattr(without, name)), name
        world.advance(with_subset.f1, with_subset.f2)
    assert changes > 10 and world.search.rebuilds >= 2  # the neighbour list changed (55 times), the candidates too


def test_sim_of_1000_robots_records_truth_and_builds_no_n_by_n_array(tmp_path: Path) -> None:
    sc, text = read_scenario(LATTICE, ["formation.lattice.count=1000", "duration=0.02"])
    n = sc.n
    database()  # the DBC (3 MB of parsed objects) is loaded once per process, not per run
    run_sim(read_scenario(LATTICE, ["formation.lattice.count=1000", "duration=0.005"])[0], None, record="none")
    tracemalloc.start()
    try:
        world = run_sim(sc, tmp_path / "run.mcap", source_text=text, record="truth", record_every=2)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert world.step_index == sc.steps == 4
    assert peak < 8 * n * n / 2, f"peak {peak / 1e6:.1f} MB: something of N x N floats (8 MB) was built"
    rec = Recording(tmp_path / "run.mcap")
    assert [t for t in rec.topics if not t.startswith("viz/")] == ["plant/truth"]
    steps = [r.message.step for r in rec.messages(["plant/truth"])]
    assert steps == [0, 2, 4]  # every second step and the last
    report = analyse(tmp_path / "run.mcap").report
    assert report.robots == n and report.formation_error_final is not None and report.contacts == 0


def test_sim_record_modes(tmp_path: Path, capsys) -> None:
    sc, _ = read_scenario(LATTICE, ["formation.lattice.count=100", "duration=0.02"])
    assert run_sim(sc, None, record="none").step_index == sc.steps
    with pytest.raises(ValueError, match="record_every"):
        run_sim(sc, tmp_path / "x.mcap", record="all", record_every=2)
    assert main(["sim", str(LATTICE), "--set", "formation.lattice.count=100", "--set", "duration=0.02",
                 "--record", "none", "-o", str(tmp_path / "none")]) == 0
    assert "nothing recorded" in capsys.readouterr().out and not (tmp_path / "none").exists()
    assert main(["sim", str(LATTICE), "--record-every", "3", "-o", str(tmp_path / "bad"), "-q"]) == 2


def test_bench_scale_quick_writes_figures_with_baselines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "bench.json"
    # A Zenoh runtime setting is said in the machine's record (the sim opens no session: it changes nothing here).
    monkeypatch.setenv("ZENOH_RUNTIME", "(rx: (handover: app))")
    assert main(["bench", "--only", "scale", "--quick", "--sizes", "30,80,2000", "-o", str(out), "-q"]) == 0
    result = json.loads(out.read_text())
    assert result["items"] == ["scale"] and result["errors"] == {}
    machine = result["machine"]
    assert len(machine["loadavg_before"]) == 3 and machine["zenoh_runtime"] == "(rx: (handover: app))"
    assert machine["zenoh"].split(".")[0].isdigit()
    figures = result["figures"]
    assert {f["item"] for f in figures} == {"scale"} and len(figures) >= 7
    for f in figures:
        assert {"value", "baseline", "baseline_name", "ratio", "goal", "met"} <= set(f)
        assert f["baseline"] is not None and f["ratio"] is not None
    rates = [f for f in figures if f["name"].startswith("sim steps/s,")]
    assert [f["detail"]["edges"] > 0 for f in rates] == [True, True, True]
    # 2,000 robots run in shards wherever there are two cores, against one thread alternating
    threads = rates[-1]["detail"]["threads"]
    assert [f["detail"]["threads"] for f in rates[:2]] == [1, 1]
    on_threads = [f for f in figures if f["name"] == f"sim steps/s on {threads} threads, 2000 robots"]
    assert len(on_threads) == (threads > 1) and all(f["baseline_name"].startswith("the same sim on one")
                                                    for f in on_threads)
    # the figure of the runs, beside bench.json
    png = tmp_path / "bench-scale.png"
    assert result["extra"]["scale"]["figure"] == str(png) and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # docs/bench.md's table of a bench.json, as the document shows the command
    r = subprocess.run([sys.executable, "-m", "formation.tools.bench", "_markdown", out.name], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("| item |") and "sim steps/s, 30 robots" in r.stdout
    assert main(["bench", "--only", "scale,warp", "-o", str(out)]) == 2


@pytest.mark.distributed
def test_bench_lockstep_quick_measures_rate_cpu_and_start_up_against_the_bare_round_trip(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--only", "lockstep", "--quick", "--agents", "2", "-o", str(out), "-q"]) == 0
    result = json.loads(out.read_text())
    assert result["errors"] == {}
    figures = {f["name"]: f for f in result["figures"]}
    assert set(figures) == {"lockstep steps/s, 2 agents", "lockstep CPU per step, all processes, 2 agents",
                            "start-up, launcher to first step, 2 agents",
                            "start-up, launcher to first step, 2 agents forked",
                            "CPU of a 1 s run, start to exit, all processes, 2 agents forked"}
    for f in figures.values():
        assert f["value"] > 0 and f["baseline"] > 0 and f["ratio"] > 0, f
    cpu = figures["lockstep CPU per step, all processes, 2 agents"]["detail"]["by_process"]
    assert set(cpu) == {"plant", "recorder", "agents", "total"} and all(v > 0 for v in cpu.values())
    assert 0.5 < figures["start-up, launcher to first step, 2 agents"]["value"] < 60
    detail = figures["lockstep CPU per step, all processes, 2 agents"]["detail"]
    assert detail["pairs"] == 1 and detail["total_all"] == [cpu["total"]] and len(detail["ratio_all"]) == 1
    # Every process wakes at least once a step (its perception, its frames, the recorder's polls)
    switches, bare = detail["switches_per_step"], detail["bare_switches_per_step"]
    assert set(switches) == {"plant", "recorder", "agents", "total"} and all(v >= 1 for v in switches.values())
    assert set(bare) == {"driver", "echoes", "total"} and all(v >= 1 for v in bare.values())
    # Forked from the fork server, the run's processes skip their imports: less CPU than fresh interpreters
    # (measured 0.38x for 5 agents), whatever the machine's load does to the times.
    whole = figures["CPU of a 1 s run, start to exit, all processes, 2 agents forked"]
    assert whole["value"] < whole["baseline"], whole


def test_every_profiled_method_exists() -> None:
    """`formation bench --profile` wraps these by name: a renamed method made the profiled plant exit at start."""
    from formation.tools.bench.lockstep import PROFILE_TARGETS
    from formation.tools.bench.profiled import resolve

    for process, targets in PROFILE_TARGETS.items():
        for target in targets.split(","):
            cls, meth = resolve(target)
            assert callable(getattr(cls, meth, None)), (process, target)


@pytest.mark.distributed
def test_bench_live_quick_compares_realtime_with_and_without_a_live_view(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    assert main(["bench", "--only", "live", "--quick", "-o", str(out), "-q"]) == 0
    result = json.loads(out.read_text())
    assert result["errors"] == {}
    figures = {f["name"]: f for f in result["figures"]}
    missed = figures["missed 5 ms deadlines with --live, 5 agents"]
    assert missed["met"] in (True, False) and missed["value"] >= 0 and missed["baseline"] >= 0
    # the client really was subscribed: it received every channel the live view serves
    assert missed["detail"]["topics_received"] == [22] and missed["detail"]["messages_received"][0] > 100
    cpu = figures["live view CPU per step, 5 agents"]
    assert 0 < cpu["value"] < cpu["baseline"]
    assert "live" in cpu["detail"]["with_live_by_process"] and "live" not in cpu["detail"]["without_by_process"]


def test_repeated_runs_are_summarised_by_their_medians_per_process() -> None:
    from formation.tools.bench import _median_by_key

    rows = [{"plant": 1.0, "total": 3.0}, {"plant": 2.0, "recorder": 1.0, "total": 5.0}, {"plant": 9.0, "total": 4.0}]
    assert _median_by_key(rows) == {"plant": 2.0, "total": 4.0, "recorder": 1.0}


def test_the_dbc_codec_is_measured_against_cantools() -> None:
    """formation bench --only can has the codec's frames/s beside cantools' for the same signals."""
    from formation.tools.bench import codec_rate

    rates = codec_rate(2000)
    assert rates["codec"] > 0 and rates["cantools"] > 0
