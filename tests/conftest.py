"""Shared fixtures: the shipped scenarios and small scenario builders."""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from formation.bus.scenario import Scenario, parse_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


def scenario_data(name: str) -> dict:
    """Plain data of a shipped scenario, to modify in a test."""
    with open(SCENARIOS / f"{name}.toml", "rb") as f:
        return tomllib.load(f)


def make_scenario(name: str, **changes: dict) -> Scenario:
    """A shipped scenario with some tables updated, e.g. robot={"force_limit": 1e3}."""
    data = copy.deepcopy(scenario_data(name))
    for table, values in changes.items():
        if isinstance(values, dict):
            data.setdefault(table, {}).update(values)
        else:
            data[table] = values
    return parse_scenario(data, f"{name}(modified)")


@pytest.fixture
def star() -> Scenario:
    """The Sec. V-A scenario as shipped."""
    return make_scenario("formation")


PAPER_SCENARIOS = ("formation", "flocking", "obstacle")


@pytest.fixture(scope="session")
def paper_sims(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """``formation sim`` of the paper's three scenarios as shipped (report and plots), once per session.

    Read only: the experiments check them, the distributed tests compare their runs to them.
    """
    from formation.tools.cli import main

    out = {}
    for name in PAPER_SCENARIOS:
        out[name] = tmp_path_factory.mktemp(f"sim-{name}")
        assert main(["sim", str(SCENARIOS / f"{name}.toml"), "-o", str(out[name]), "-q"]) == 0
    return out


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A Zenoh router (the plant's role in a run) on a free loopback port, for a test module's clients."""
    from formation.bus.session import open_session, router_options
    from formation.tools.launcher import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_session(router_options(ep))
    try:
        yield ep
    finally:
        router.close()


def leftover_children() -> list:
    """This test process's live children, except multiprocessing's resource tracker.

    ``formation sweep`` runs its pool with the spawn context, which starts the
    interpreter-wide resource tracker; it lives until the test process exits and is not a
    process of ours.
    """
    import psutil

    out = []
    for child in psutil.Process().children(recursive=True):
        try:
            if child.status() == psutil.STATUS_ZOMBIE or "multiprocessing.resource_tracker" in " ".join(child.cmdline()):
                continue
        except psutil.NoSuchProcess:
            continue
        out.append(child)
    return out


def pytest_configure(config: pytest.Config) -> None:
    """Register the markers used by the tests."""
    config.addinivalue_line(
        "markers", "vcan: needs a real SocketCAN vcan0; runs inside user-mode Linux "
        "(FORMATION_INSIDE_UML=1), started by tests/test_vcan.py on the host")
    config.addinivalue_line(
        "markers", "distributed: starts plant, recorder and agent processes (formation run); slow")
    config.addinivalue_line(
        "markers", "container: builds the project image and runs containers on a private dockerd "
        "(tests/test_containers.py); FORMATION_REQUIRE_CONTAINERS=1 makes it fail instead of skip")
