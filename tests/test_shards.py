"""A fleet in shards on threads (tools.shards) gives the bits of the fleet in one batch; the kernels let the GIL go."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from formation.agent.controller import load_kernel
from formation.bus.recording import TRUTH_TOPIC, Recording
from formation.bus.scenario import read_scenario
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
