"""Scenario files load, and a bad file gives one clear error naming the key and the problem."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from formation.bus.scenario import ScenarioError, apply_override, load_scenario, parse_scenario, read_scenario

from conftest import SCENARIOS, scenario_data


@pytest.mark.parametrize("name", ["formation", "flocking", "obstacle"])
def test_shipped_scenarios_load(name: str) -> None:
    sc = load_scenario(SCENARIOS / f"{name}.toml")
    assert sc.n == 5 and sc.dt == 0.005
    assert sc.initial_poses().shape == (5, 3)


def _broken(change) -> dict:
    data = copy.deepcopy(scenario_data("obstacle"))
    change(data)
    return data


CASES = [
    ("unknown key", lambda d: d["gains"].update(Kp=3.0), "gains.Kp: unknown key"),
    ("unknown table", lambda d: d.update(sensor={"radius": 1.0}), "sensor: unknown key"),
    ("wrong type", lambda d: d["robot"].update(mass="heavy"), "robot.mass: Expected `float`, got `str`"),
    ("negative radius", lambda d: d["robot"].update(radius=-0.1), "robot.radius: Expected `float` >= 0.0, got -0.1"),
    ("negative obstacle radius", lambda d: d["obstacles"][0].update(radius=-1.0),
     "obstacles[0].radius: Expected `float` > 0.0"),
    ("d not symmetric", lambda d: d["formation"]["d"][1].__setitem__(2, 1.5),
     "formation.d: must be symmetric, [1][2] is 1.5 but [2][1] is 1.414"),
    ("d wrong size", lambda d: d["formation"]["d"].pop(), "formation.d: must be 5 x 5 (one row and column per robot), got 4 rows of 5 entries"),
    ("d row short", lambda d: d["formation"]["d"][0].pop(), "formation.d: must be 5 x 5 (one row and column per robot), got 5 rows of 4 or 5 entries"),
    ("d diagonal", lambda d: d["formation"]["d"][3].__setitem__(3, 0.5), "formation.d: diagonal must be 0"),
    ("leader out of range", lambda d: d["formation"].update(leader=9),
     "formation.leader: must be a robot number 1..5, got 9"),
    ("target without leader", lambda d: d["formation"].pop("leader"), "target: a target needs a leader"),
    ("robots count", lambda d: d["robots"].pop(), "formation.d: must be 4 x 4"),
    ("pose length", lambda d: d["robots"][2].update(pose=[1.0, 2.0]), "robots[2].pose: Expected `array` of length 3"),
    ("missing d", lambda d: d["formation"].pop("d"), "formation.d: required key is missing"),
    ("K not symmetric", lambda d: d["gains"].update(K=[[0, 1, 1, 1, 1], [2, 0, 1, 1, 1], [1, 1, 0, 1, 1],
                                                       [1, 1, 1, 0, 1], [1, 1, 1, 1, 0]]),
     "gains.K: must be symmetric"),
    ("nan gain", lambda d: d["gains"].update(k_v=float("nan")), "gains.k_v: Expected `float` > 0.0, got nan"),
    ("bad ddphi mode", lambda d: d.update(controller={"ddphi": "magic"}),
     "controller.ddphi: Invalid enum value 'magic'"),
    ("poses and box", lambda d: d.update(initial={"box": [0, 0, 1, 1]}), "initial: give either [[robots]]"),
]


@pytest.mark.parametrize("label,change,message", CASES, ids=[c[0] for c in CASES])
def test_bad_scenario_names_key_and_problem(label: str, change, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_broken(change), "bad.toml")
    text = str(err.value)
    assert text.startswith("bad.toml: ") and message in text, text
    assert "\n" not in text


def test_unreadable_and_invalid_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError, match="bad.toml: not valid TOML"):
        load_scenario(bad)


def test_overrides_and_random_start() -> None:
    sc, text = read_scenario(SCENARIOS / "formation.toml",
                             ["gains.k_v=0.5", "robots=[]", "initial.box=[0, 0, 4, 4]", "seed=7"])
    assert sc.gains.k_v == 0.5 and sc.seed == 7 and "star" in text
    poses = sc.initial_poses()
    assert poses.shape == (5, 3) and (poses[:, :2] >= 0).all() and (poses[:, :2] <= 4).all()
    assert (poses == sc.initial_poses()).all()  # the seed makes it repeatable
    data: dict = {}
    apply_override(data, "name=abc")
    assert data == {"name": "abc"}
    with pytest.raises(ScenarioError, match="expected KEY=VALUE"):
        apply_override(data, "gains.k_v")
