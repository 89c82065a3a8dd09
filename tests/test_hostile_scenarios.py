"""Hostile scenarios and scenario replies: each is one clear error (or a reply rejected and counted), never a
hang, a traceback, a file outside the run directory or a wrong scenario taken.

Issue 14, items 12 (scenario files and --set) and 5 (replies to the ``scenario`` query).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from formation.bus.keys import Keys, check_run_id
from formation.bus.recording import Recording
from formation.bus.scenario import ScenarioError, apply_override, parse_scenario, read_scenario
from formation.bus.session import client_options, fetch_scenario, open_session, router_options
from formation.tools.cli import main
from formation.tools.launcher import ChildFailed, Launcher, free_port

from conftest import SCENARIOS, leftover_children, scenario_data

FORMATION = SCENARIOS / "formation.toml"
MAX_FILE_BYTES = 16 << 20  # the stated limits (bus.scenario), literal here so that the tests run on old code too
MAX_STEPS = 10_000_000


def _data(**top: object) -> dict:
    data = copy.deepcopy(scenario_data("formation"))
    data.update(top)
    return data


def _error(capsys: pytest.CaptureFixture[str]) -> str:
    """The one error line a command printed."""
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    return err


# -- item 12: scenario files and --set -----------------------------------------------------------

def test_a_run_of_more_steps_than_the_bound_is_refused() -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(dt=1e-300), "s.toml")
    assert str(err.value).startswith("s.toml: dt: step 1e-300 s makes 2e+301 steps") and "10,000,000" in str(err.value)
    from formation.bus import scenario

    assert (scenario.MAX_STEPS, scenario.MAX_FILE_BYTES) == (MAX_STEPS, MAX_FILE_BYTES)
    assert "(10^7) steps" in scenario.__doc__ and "(16 MiB" in scenario.__doc__, "the limits are documented"
    assert parse_scenario(_data(duration=50_000.0, dt=0.005), "s.toml").steps == MAX_STEPS  # the bound itself
    with pytest.raises(ScenarioError, match="a run is at most 10,000,000 steps"):
        parse_scenario(_data(duration=50_000.0, dt=0.0049999), "s.toml")


def test_sim_of_a_tiny_step_ends_at_once_with_one_line(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "formation.tools.cli", "sim", str(FORMATION), "--set", "dt=1e-300",
                        "-o", str(tmp_path / "run"), "-q"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: --set 'dt=1e-300': dt: step 1e-300 s"), r.stderr
    assert not (tmp_path / "run").exists()


def _limited(*argv: str) -> subprocess.CompletedProcess:
    """``formation`` with at most 1 GiB of address space: a file read whole would fail with MemoryError."""
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))

    return subprocess.run([sys.executable, "-m", "formation.tools.cli", *argv], capture_output=True, text=True,
                          timeout=120, preexec_fn=limit)


def test_dev_zero_and_a_big_file_are_refused_by_size(tmp_path: Path) -> None:
    r = _limited("sim", "/dev/zero", "-q", "--record", "none")
    assert r.returncode == 2 and r.stderr.strip() == "error: /dev/zero: larger than 16 MiB, too large to be a " \
                                                     "scenario file", r.stderr
    big = tmp_path / "big.toml"
    with open(big, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 1)  # sparse: no disk used
    with pytest.raises(ScenarioError, match="big.toml: larger than 16 MiB"):
        read_scenario(big)


def test_a_fifo_is_read_with_the_same_bound(tmp_path: Path) -> None:
    fifo = tmp_path / "endless.toml"
    os.mkfifo(fifo)
    stop = threading.Event()

    def endless() -> None:  # 4 times the limit, so that an unbounded read ends too (and fails the test)
        try:
            with open(fifo, "wb") as f:
                for _ in range(4 * MAX_FILE_BYTES // 65536):
                    if stop.is_set():
                        break
                    f.write(b"#" * 65535 + b"\n")
        except BrokenPipeError:
            pass

    writer = threading.Thread(target=endless, daemon=True)
    writer.start()
    try:
        with pytest.raises(ScenarioError, match="larger than 16 MiB"):
            read_scenario(fifo)
    finally:
        stop.set()
        writer.join(timeout=10)
    good = tmp_path / "good.toml"
    os.mkfifo(good)
    feeder = threading.Thread(target=lambda: Path(good).write_bytes(FORMATION.read_bytes()), daemon=True)
    feeder.start()
    assert read_scenario(good)[0].name == "formation", "a FIFO holding a scenario is fine (e.g. <(...))"
    feeder.join(timeout=10)


def test_deep_nesting_and_binary_files_are_one_error(tmp_path: Path) -> None:
    deep = tmp_path / "deep.toml"
    deep.write_text('name = "x"\nd = ' + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(ScenarioError, match="deep.toml: nested too deeply"):
        read_scenario(deep)
    with pytest.raises(ScenarioError, match="nested too deeply"):
        read_scenario(FORMATION, ["gains.K=" + "[" * 50_000 + "]" * 50_000])
    nested: list = []
    for _ in range(50_000):
        nested = [nested]
    with pytest.raises(ScenarioError):
        parse_scenario(_data(formation={"d": nested}), "deep")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b'name = "\xff\xfe"\n')
    with pytest.raises(ScenarioError, match=r"binary.toml: not UTF-8 text \(byte 8\)"):
        read_scenario(binary)


@pytest.mark.parametrize("value", ["20", "twenty", "2e1", ""])
def test_a_string_is_never_a_number(value: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(duration=value), "s.toml")
    assert str(err.value).startswith(f"s.toml: duration: Expected `float`, got `str` {value!r}"), str(err.value)
    with pytest.raises(ScenarioError, match=r"formation.leader: Expected `int \| null`, got `str` .1. \(a number is written without quotes\)"):
        parse_scenario(_data(formation={**scenario_data("formation")["formation"], "leader": "1"}), "s.toml")
    assert parse_scenario(_data(duration=20), "s.toml").duration == 20.0, "an integer is a number"


def test_an_overflowing_number_is_not_infinity(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", str(FORMATION), "--set", "sensing.radius=1e400", "-o", str(tmp_path / "run"), "-q"]) == 2
    assert _error(capsys) == ("error: --set 'sensing.radius=1e400': 1e400 is beyond the float range: give a finite "
                              "number (inf where the key allows it)")
    big = tmp_path / "big.toml"
    big.write_text(FORMATION.read_text().replace("radius = 5.0 ", "radius = -1e400 "))
    with pytest.raises(ScenarioError, match=r"big.toml: sensing.radius: -1e400 is beyond the float range"):
        read_scenario(big)
    assert read_scenario(FORMATION, ["sensing.radius=inf"])[0].sensing.radius == float("inf"), "inf is a value"
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("assignment,message", [
    ("gains.k_p=-1", "--set 'gains.k_p=-1': gains.k_p: Expected `float` > 0.0, got -1"),
    ("gains.k_p=twenty", "--set 'gains.k_p=twenty': gains.k_p: Expected `float`, got `str` 'twenty'"),
    ("gains={k_p=0}", "--set 'gains={k_p=0}': gains.k_p: Expected `float` > 0.0, got 0"),
    ("robots=[]", "--set 'robots=[]': robots: no robots"),
    ("gains.k_p=[1,2", "--set 'gains.k_p=[1,2': '[1,2' is not a valid TOML value (Unclosed array); expected "
                       "KEY=VALUE with a TOML value, e.g. gains.k_v=0.5"),
    ("gains.k_p", "--set 'gains.k_p': expected KEY=VALUE with a TOML value"),
])
def test_an_error_of_an_override_names_the_override(assignment: str, message: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", str(FORMATION), "--set", assignment, "-o", str(tmp_path / "run"), "-q"]) == 2
    err = _error(capsys)
    assert err.startswith(f"error: {message}"), err
    assert not (tmp_path / "run").exists()


def test_an_error_the_file_and_overrides_make_together_names_both(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ScenarioError) as err:
        read_scenario(FORMATION, ["duration=1e6"])
    assert str(err.value).startswith(f"{FORMATION} with --set 'duration=1e6': dt: step 0.005 s makes 2e+08 steps")
    data: dict = {}
    apply_override(data, "controller.ddphi=filtered")  # a bare word is still a string
    assert data == {"controller": {"ddphi": "filtered"}}


BAD_NAMES = ["../../x", "[bold]x", ".hidden", "a b", "x/y", "", "a" * 65, "*", "é"]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_a_name_is_a_run_name(name: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario(_data(name=name), "s.toml")
    assert str(err.value) == (f"s.toml: name: {name!r} is not a run name: use 1-64 letters, digits, '_', '.' or "
                              "'-', not starting with '.'")


def test_a_name_never_leaves_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    cwd = tmp_path / "a" / "b"
    cwd.mkdir(parents=True)
    monkeypatch.chdir(cwd)
    assert main(["sim", str(FORMATION), "--set", 'name="../../x"', "--set", "duration=0.05", "-q", "--no-plots"]) == 2
    assert "name: '../../x' is not a run name" in _error(capsys)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == ["a", "a/b"]
    assert main(["run", str(FORMATION), "--set", 'name="[bold]x"', "-q", "--no-plots"]) == 2
    assert "name: '[bold]x' is not a run name" in _error(capsys)
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == ["a", "a/b"]
