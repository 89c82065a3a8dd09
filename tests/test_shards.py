"""A fleet in shards on threads (tools.shards) gives the bits of the fleet in one batch; the kernels let the GIL go."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from formation.agent.controller import load_kernel
from formation.bus.recording import TRUTH_TOPIC, Recording
from formation.bus.scenario import read_scenario
from formation.plant import sensing
from formation.plant.world import World
from formation.tools import shards
from formation.tools.cli import main
from formation.tools.shards import Fleet, default_threads
from formation.tools.sim import run_sim

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _messages(path: Path) -> dict[str, list[bytes]]:
    """The truth, perceptions and controls of a recording, as their bytes (log times differ from run to run)."""
    rec = Recording(path)
    topics = [t for t in rec.topics if t == TRUTH_TOPIC or t.endswith(("/perception", "/control"))]
    out: dict[str, list[bytes]] = {}
    for _, channel, message in rec.raw_messages(topics):
        out.setdefault(channel.topic, []).append(bytes(message.data))
    return out


@pytest.mark.parametrize("name,sets,threads", [
    ("obstacle", ["duration=3"], 3),  # 2-3 robots a shard, obstacle edges split between them
    ("flocking", ["duration=2"], 2),
    ("lattice", ["formation.lattice.count=300", "duration=0.5"], 2),  # the Verlet list's candidate subsets
])
def test_shards_give_the_bits_of_one_batch(name: str, sets: list[str], threads: int, tmp_path: Path) -> None:
    sc, _ = read_scenario(SCENARIOS / f"{name}.toml", sets)
    one = run_sim(sc, tmp_path / "one.mcap", threads=1)
    many = run_sim(sc, tmp_path / "many.mcap", threads=threads)
    assert one.state.tobytes() == many.state.tobytes()
    a, b = _messages(tmp_path / "one.mcap"), _messages(tmp_path / "many.mcap")
    assert a.keys() == b.keys() and len(a) >= 1 + 2 * sc.n
    for topic in a:
        assert a[topic] == b[topic], topic


LATTICE_WITH_AN_OBSTACLE = (SCENARIOS / "lattice.toml").read_text() + """
[[obstacles]]
center = [6.3, 7.1]
radius = 1.2
"""


@pytest.mark.parametrize("sets,threads", [
    (["formation.lattice.count=300", "duration=1.5"], 2),  # neighbour lists rebuilt and changed as the robots move
    (["formation.lattice.count=250", "duration=1"], 3),
    (["formation.lattice.count=3", "duration=0.2"], 2),  # all pairs: the fleet sensed whole, then split
])
@pytest.mark.parametrize("obstacle", [False, True])
def test_shards_sensing_their_own_robots_give_the_bits_of_one_batch(sets: list[str], threads: int, obstacle: bool,
                                                                   tmp_path: Path) -> None:
    """With nothing but the truth recorded, each shard senses its own robots (World.sensing_by_rows)."""
    path = tmp_path / "lattice.toml"
    path.write_text(LATTICE_WITH_AN_OBSTACLE if obstacle else (SCENARIOS / "lattice.toml").read_text())
    sc, _ = read_scenario(path, sets)
    one = run_sim(sc, tmp_path / "one.mcap", threads=1, record="truth")
    many = run_sim(sc, tmp_path / "many.mcap", threads=threads, record="truth")
    assert one.state.tobytes() == many.state.tobytes()
    assert _messages(tmp_path / "one.mcap") == _messages(tmp_path / "many.mcap")
    if sc.n > 64:
        assert many.search.rebuilds >= 2, "the test should see the neighbour list rebuilt"


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("record", ["truth", "all"])
def test_each_thread_stepping_several_shards_gives_the_bits_of_one_batch(threads: int, record: str, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A thread takes its robots SHARD_ROBOTS at a time (its shards in turn), the Verlet rebuilds in parts on the
    threads; perceptions and controls recorded (``all``: the fleet sensed whole, then split) or each shard sensing
    its own robots (``truth``)."""
    path = tmp_path / "lattice.toml"
    path.write_text(LATTICE_WITH_AN_OBSTACLE)
    sc, _ = read_scenario(path, ["formation.lattice.count=300", "duration=1"])
    one = run_sim(sc, tmp_path / "one.mcap", threads=1, record=record)
    monkeypatch.setattr(shards, "SHARD_ROBOTS", 40)
    monkeypatch.setattr(sensing, "GRID_PART_ROBOTS", 50)  # the Verlet rebuilds in parts on the threads too
    fleet = Fleet(sc, World(sc), threads)
    fleet.close()
    assert fleet.world.search.threads == threads
    assert len(fleet.shards) == threads * (8 // threads)  # 300 robots: ceil(300 / (threads * 40)) shards a thread
    assert [s.a for s in fleet.shards[1:]] == [s.b for s in fleet.shards[:-1]] and fleet.shards[-1].b == 300
    many = run_sim(sc, tmp_path / "many.mcap", threads=threads, record=record)
    assert one.state.tobytes() == many.state.tobytes()
    assert _messages(tmp_path / "one.mcap") == _messages(tmp_path / "many.mcap")
    assert many.search.rebuilds >= 2
    assert len(many.search._parts) == (len(fleet.shards) if record == "truth" else 0)  # which way they sensed


def test_sense_rows_are_the_rows_of_the_fleets_perception() -> None:
    """plant.sensing.sense_rows of robots [a, b) equals tools.shards' rows of World.sense's batch, array for array,
    step after step, and keeps its arrays while its pairs stay the same (the controller caches by them)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "lattice.toml"
        path.write_text(LATTICE_WITH_AN_OBSTACLE)
        sc, _ = read_scenario(path, ["formation.lattice.count=200", "duration=1"])
    world, whole = World(sc), World(sc)
    fleet = Fleet(sc, world, 3)
    try:
        kept = 0
        last: list = [None] * 3
        for k in range(sc.steps):
            p = whole.sense()
            rows = world.sensing_by_rows()
            assert rows is not None
            for i, shard in enumerate(fleet.shards):
                want, got = shard.perception(p), rows(shard.a, shard.b)
                for name in ("robots", "state", "nb_owner", "nb_robot", "nb_pos", "ob_owner", "ob_obstacle", "ob_pos"):
                    assert getattr(got, name).tobytes() == getattr(want, name).tobytes(), (k, i, name)
                for name in ("cand_owner", "cand_robot", "keep"):
                    assert getattr(got.nb_subset, name).tobytes() == getattr(want.nb_subset, name).tobytes()
                same = got.nb_owner.tobytes() + got.nb_robot.tobytes()
                if last[i] is not None and last[i][:2] == (same, world.search.rebuilds):
                    assert got.nb_robot is last[i][2]  # the same pairs since the rebuild: the same array
                    kept += 1
                last[i] = (same, world.search.rebuilds, got.nb_robot)
            res = fleet.step(p, integrate=True)
            world.commit(res.state)
            whole.commit(res.state.copy())
        assert kept > 0 and world.search.rebuilds >= 2
    finally:
        fleet.close()


def test_a_finished_run_leaves_no_cycle_holding_its_arrays() -> None:
    """A big fleet's arrays go when its world does, not at the garbage collector's next pass (a cycle between the
    neighbour search and its parts held 93 MB of a 100,000-robot run after it had ended)."""
    import gc
    import weakref

    sc, _ = read_scenario(SCENARIOS / "lattice.toml", ["formation.lattice.count=300", "duration=0.2"])
    gc.collect()
    gc.disable()
    try:
        world = run_sim(sc, None, record="none", threads=2)
        assert world.search.rebuilds >= 1 and world.search._parts  # the shards sensed their own robots
        search = weakref.ref(world.search)
        del world
        assert search() is None
    finally:
        gc.enable()


def test_a_failing_shard_raises_in_the_caller_and_the_fleet_goes_on(monkeypatch: pytest.MonkeyPatch) -> None:
    sc, _ = read_scenario(SCENARIOS / "lattice.toml", ["formation.lattice.count=20"])
    world = World(sc)
    fleet = Fleet(sc, world, 2)
    try:
        def boom(*args: object) -> None:
            raise RuntimeError("boom in shard 1")

        monkeypatch.setattr(fleet.shards[1], "step", boom)
        with pytest.raises(RuntimeError, match="boom in shard 1"):
            fleet.step(world.sense(), integrate=True)
        monkeypatch.undo()
        res = fleet.step(world.sense(), integrate=True)  # the thread waits for the next step again
        assert res.state is not None and np.isfinite(res.state).all()
    finally:
        fleet.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("shard-")]
    with pytest.raises(RuntimeError, match="closed"):
        fleet.step(world.sense(), integrate=True)


def test_threads_by_default_one_per_core_with_enough_robots_each(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(shards, "cores", lambda: 2)
    assert default_threads(7) == 1 and default_threads(1999) == 1
    assert default_threads(2000) == 2 and default_threads(100_000) == 2
    monkeypatch.setattr(shards, "cores", lambda: 8)
    assert default_threads(5000) == 5
    for bad in (0, shards.MAX_THREADS + 1):
        with pytest.raises(ValueError, match="threads"):
            Fleet(*_lattice(5), threads=bad)


def _lattice(n: int) -> tuple:
    sc, _ = read_scenario(SCENARIOS / "lattice.toml", [f"formation.lattice.count={n}"])
    return sc, World(sc)


def test_the_kernels_let_the_gil_go_while_they_run() -> None:
    """Python code of another thread runs while a kernel works (agent.compiled builds them releasing the GIL)."""
    k = load_kernel()
    n = 2_000_000  # an RK4 step of 2 M robots: tens of milliseconds on any machine
    state, f, ones, out = np.random.default_rng(0).random((n, 5)), np.ones(n), np.ones(n), np.empty((n, 5))
    started, done, counts = threading.Event(), threading.Event(), []

    def count() -> None:
        i = 0
        started.wait()
        while not done.is_set():
            i += 1
        counts.append(i)

    t = threading.Thread(target=count)
    t.start()
    started.set()
    k.rk4(state, f, f, 0.005, ones, ones, ones, out)  # holding the GIL, this would stop the counter dead
    done.set()
    t.join()
    assert counts[0] > 10_000, counts


def test_formation_sim_threads_option(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["sim", str(SCENARIOS / "lattice.toml"), "--set", "formation.lattice.count=20", "--record", "none",
                 "--threads", "0", "-q"]) == 2
    assert "--threads 0" in capsys.readouterr().err
    assert main(["sim", str(SCENARIOS / "lattice.toml"), "--record", "none", "--threads", "1000000", "-q"]) == 2
    assert "--threads 1000000: give 1 to 256" in capsys.readouterr().err
    assert main(["sim", str(SCENARIOS / "lattice.toml"), "--set", "formation.lattice.count=20", "--set",
                 "duration=0.1", "--record", "none", "--threads", "2", "-q"]) == 0


def test_closing_right_after_a_step_was_started_ends_every_thread() -> None:
    """Ctrl-C between a step's go and the shards waking: close() neither fails nor leaves a thread."""
    sc, world = _lattice(20)
    fleet = Fleet(sc, world, 3)
    for go in fleet._go[1:]:  # what Fleet.step does first; then the caller is interrupted
        go.release()
    fleet._job = None
    fleet.close()
    fleet.close()
    assert not any(w.is_alive() for w in fleet._workers)
