"""The run's figures stay readable and quick to draw from five robots to a hundred thousand.

A figure with a line and a legend entry per robot took over ten minutes for a lattice of
100,000 robots, and the shipped 1,000-robot lattice's trajectories came out 9,266 pixels
wide, most of it legend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from formation.tools.bench.scale import lattice_scenario
from formation.tools.logs import plots
from formation.tools.logs.timeseries import RunSeries

from conftest import make_scenario


def _series(robots: int, steps: int = 30) -> RunSeries:
    """A lattice of ``robots`` drifting from its slots, as a recording would give it."""
    sc = lattice_scenario(robots, steps)
    rng = np.random.default_rng(robots)
    start = sc.initial_poses()
    t = np.arange(steps) * sc.dt
    drift = rng.normal(scale=0.05, size=(1, robots, 2)) * t[:, None, None]
    x, y = start[:, 0] + drift[..., 0], start[:, 1] + drift[..., 1]
    theta = start[:, 2] + 0.1 * t[:, None]
    v = np.sin(t[:, None] + np.arange(robots))
    zeros = np.zeros((steps, robots))
    return RunSeries(scenario=sc, step=np.arange(steps), t=t, x=x, y=y, theta=theta, v=v, omega=zeros,
                     f1=zeros, f2=zeros, contacts=[[] for _ in range(steps)], saturated=None)


def test_a_small_fleet_draws_every_robot_and_a_large_one_a_spread_with_its_leader() -> None:
    five = make_scenario("formation")
    assert plots.robots_drawn(five).tolist() == list(range(5))
    big = lattice_scenario(1000, 2)
    drawn = plots.robots_drawn(big)
    assert len(drawn) == plots.MAX_ROBOT_LINES and drawn[0] == 0 and drawn[-1] == 999
    assert np.diff(drawn).max() <= 11, "spread over the robot numbers"
    if big.leader_index is not None:
        assert big.leader_index in drawn


@pytest.mark.parametrize("robots", [30, plots.DETAIL_ROBOTS + 1000])
def test_a_large_fleets_figures_are_of_the_usual_size(robots: int, tmp_path: Path) -> None:
    """Past LEGEND_ROBOTS a colour bar stands for the legend, past MAX_ROBOT_LINES a band for the
    robots without a line, past DETAIL_ROBOTS a dot for each robot in the snapshots."""
    paths = plots.make_plots(_series(robots), tmp_path)
    assert {p.name for p in paths} >= {"trajectories.png", "velocities.png", "orientations.png"}
    for path in paths:
        height, width = imread(path).shape[:2]
        assert width < 1400 and height < 1000, (path.name, width, height)
