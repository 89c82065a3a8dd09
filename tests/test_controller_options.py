"""The controller options beyond the paper ([controller] safety, escape): off they change nothing, on they keep
robots apart and out of the swap minimum, through the one kernel."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from formation.agent.controller import ControllerConfig, ControllerState, control_step
from formation.bus.scenario import read_scenario
from formation.plant.world import World
from formation.tools.sweeps.batch import run_worlds
from formation.tools.logs.metrics import compute_report
from formation.tools.sweeps.outcomes import minimum_kind, result_of

from conftest import SCENARIOS

RANDOM = ["robots=[]", "initial.box=[0,0,4,4]"]
OPTIONS = ["controller.safety=true", "controller.escape=true"]


def _pulled_together(*extra: str):
    """Two robots whose link wants them 5 cm apart, centre to centre: closer than their 0.2 m bodies allow."""
    sc, _ = read_scenario(SCENARIOS / "formation.toml", ["duration=10", *extra])
    data = msgspec.to_builtins(sc)
    data["formation"]["d"] = [[0.0, 0.05], [0.05, 0.0]]
    data["robots"] = [{"pose": [0.0, 0.0, 0.0]}, {"pose": [2.0, 0.0, 3.1]}]
    return msgspec.convert(data, type(sc))


def test_safety_keeps_robots_apart_that_the_formation_pulls_into_each_other() -> None:
    without, with_safety = (compute_report(run_worlds(_pulled_together(*x), [0])[0])
                            for x in ([], ["controller.safety=true"]))
    assert without.contacts >= 1 and without.min_robot_distance < 0.15
    assert with_safety.contacts == 0 and with_safety.min_robot_distance > 0.2


def test_escape_leaves_the_swap_and_the_paper_law_does_not() -> None:
    """V-A from random starts 1, 2 and 10 ends in the swap (2-3 / 4-5) under the paper's law; with the options each forms."""
    paper, _ = read_scenario(SCENARIOS / "formation.toml", [*RANDOM, "duration=30"])
    options, _ = read_scenario(SCENARIOS / "formation.toml", [*RANDOM, "duration=30", *OPTIONS])
    for s in run_worlds(paper, [1, 2, 10]):
        assert result_of(compute_report(s)) == "local_minimum"
        assert minimum_kind(paper, s.positions[-1]) == "swap 2-3 / 4-5"
    for s in run_worlds(options, [1, 2, 10]):
        r = compute_report(s)
        assert result_of(r) == "formed" and r.contacts == 0, s.scenario.seed


def test_escape_state_is_the_robots_own_and_times_out() -> None:
    """A stuck robot counts stuck_time, escapes for escape_time, flags it, and its memory carries both timers."""
    sc, _ = read_scenario(SCENARIOS / "formation.toml", [*RANDOM, "seed=1", *OPTIONS])
    world = World(sc)
    cfg = ControllerConfig.from_scenario(sc)
    mem = ControllerState.initial(sc.n)
    assert mem.values.shape == (5, sc.n)
    escaping = np.zeros((sc.steps + 1, sc.n), dtype=bool)
    for k in range(sc.steps + 1):
        out, mem = control_step(cfg, mem, world.sense())
        escaping[k] = out.escaping
        world.advance(*world.apply_commands(out.f1, out.f2))
    assert escaping.any(), "someone escaped"
    runs = np.diff(np.concatenate([[0], escaping[:, escaping.any(axis=0)][:, 0].astype(int), [0]]))
    starts, ends = np.flatnonzero(runs == 1), np.flatnonzero(runs == -1)
    assert np.all(ends - starts <= round(sc.controller.escape_time / sc.dt) + 1)


def test_options_off_is_the_paper_law() -> None:
    """The options' keys at their defaults (off) give the paper's runs bit for bit, whatever their other values."""
    sc, _ = read_scenario(SCENARIOS / "obstacle.toml", ["duration=5"])
    tuned, _ = read_scenario(SCENARIOS / "obstacle.toml", ["duration=5", "controller.safety_gain=3",
                                                         "controller.escape_force=9", "controller.stuck_time=0.1"])
    a, b = run_worlds(sc, [0])[0], run_worlds(tuned, [0])[0]
    assert np.array_equal(a.x, b.x) and np.array_equal(a.theta, b.theta)


@pytest.mark.parametrize("key, value", [("controller.safety_gap", "0"), ("controller.escape_time", "-1"),
                                        ("controller.safety", "3")])
def test_bad_option_values_are_one_clear_error(key: str, value: str) -> None:
    from formation.bus.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=key.split(".")[1]):
        read_scenario(SCENARIOS / "formation.toml", [f"{key}={value}"])
