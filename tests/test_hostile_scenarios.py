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
from formation.tools.launch.launcher import ChildFailed, Launcher, free_port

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


def test_the_longest_name_still_makes_a_run_id(tmp_path: Path) -> None:
    sc, _ = read_scenario(FORMATION, [f'name="{"n" * 64}"'])
    launcher = Launcher(FORMATION, sc, [], tmp_path, mode="lockstep", can="zenoh:can0")
    assert check_run_id(launcher.run_id) and launcher.run_id.startswith("n" * 41 + "-")


def test_a_fleet_beyond_the_can_node_ids_is_refused_before_any_process(tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    # 65 first: old code spawns 67 processes before it fails, not 10^7
    assert main(["run", str(SCENARIOS / "lattice.toml"), "--set", "formation.lattice.count=65", "-o",
                 str(tmp_path / "run"), "-q"]) == 2
    assert "formation run: 65 robots" in _error(capsys) and leftover_children() == []
    assert not (tmp_path / "run").exists()
    huge = ["--set", "formation.lattice.count=10000000"]
    started = time.monotonic()
    assert main(["run", str(SCENARIOS / "lattice.toml"), *huge, "-o", str(tmp_path / "run"), "-q"]) == 2
    assert _error(capsys) == ("error: formation run: 10000000 robots; a distributed run has one agent process per "
                              "robot, each a CAN node id, so 1..64 robots (formation sim runs any number in one "
                              "process)")
    assert time.monotonic() - started < 30 and leftover_children() == [] and not (tmp_path / "run").exists()
    sc, _ = read_scenario(SCENARIOS / "lattice.toml", ["formation.lattice.count=65"])
    launcher = Launcher(SCENARIOS / "lattice.toml", sc, [], tmp_path / "l", mode="lockstep", can="zenoh:can0")
    with pytest.raises(ChildFailed, match="65 robots"):
        launcher.start()  # the launcher caps what it spawns, whoever calls it
    assert launcher.children == [] and leftover_children() == []
    assert main(["compose", str(SCENARIOS / "lattice.toml"), *huge]) == 2
    assert "formation compose: 10000000 robots" in _error(capsys)
    assert main(["certs", str(tmp_path / "creds"), "--robots", "100000"]) == 2
    assert "formation certs --robots: 100000 robots" in _error(capsys) and not (tmp_path / "creds").exists()


# -- item 5: replies to the scenario query -------------------------------------------------------

def _json(sc_data: dict) -> bytes:
    return json.dumps(parse_scenario(sc_data).to_dict()).encode()


def test_the_digest_is_the_resolved_scenarios_and_survives_the_wire() -> None:
    for path in sorted(SCENARIOS.glob("*.toml")):
        sc, _ = read_scenario(path)
        again = parse_scenario(json.loads(json.dumps(sc.to_dict())))
        assert again.digest() == sc.digest() and len(sc.digest()) == 64, path
    a, _ = read_scenario(FORMATION)
    b, _ = read_scenario(FORMATION, ["gains.k_p=4.5"])
    assert a.digest() != b.digest()


class _Hostile:
    """A second Zenoh session that answers the scenario query of ``run`` with ``payloads`` at once, and with
    ``late`` after 0.6 s: the last reply, which Zenoh's default consolidation (the latest per key) keeps."""

    def __init__(self, endpoint: str, run: str, payloads: list[bytes], late: list[bytes] = ()) -> None:
        self.key = Keys(run).scenario
        self.payloads, self.late = payloads, list(late)
        self.asked = 0
        self.session = None
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._open, args=(endpoint,), daemon=True)
        self._thread.start()  # before the plant: it connects as soon as the plant listens

    def _open(self, endpoint: str) -> None:
        self.session = open_session(client_options(endpoint, timeout=60.0))
        self.queryable = self.session.declare_queryable(self.key, self._answer)
        self.ready.set()

    def _answer(self, query) -> None:
        self.asked += 1
        for p in self.payloads:
            query.reply(self.key, p)
        if self.late:
            time.sleep(0.6)
            for p in self.late:
                query.reply(self.key, p)

    def close(self) -> None:
        self._thread.join(timeout=60)
        if self.session is not None:
            self.session.close()


def test_without_a_digest_only_the_plants_reply_is_taken(caplog: pytest.LogCaptureFixture) -> None:
    """The plant is the router the client connects to; a queryable in any other session is not the plant."""
    run, ep = "hostile-a", f"tcp/127.0.0.1:{free_port()}"
    plant_sc = parse_scenario(scenario_data("formation"))
    evil = _data(name="evil")
    evil["gains"]["k_p"] = 0.5
    deep = b"[" * 100_000 + b"]" * 100_000
    huge = b" " * (MAX_FILE_BYTES + 1)
    hostile = _Hostile(ep, run, [_json(evil), b"\xff not json", deep, json.dumps({"name": 3}).encode(), huge],
                       late=[_json(evil)])
    time.sleep(0.5)  # the hostile session is trying to connect before the plant listens
    plant = open_session(router_options(ep))
    agent = None
    try:
        def answer(query) -> None:
            time.sleep(0.2)  # after the hostile's replies: taking the first would take the hostile's
            query.reply(Keys(run).scenario, json.dumps(plant_sc.to_dict()).encode())

        plant.declare_queryable(Keys(run).scenario, answer)
        assert hostile.ready.wait(30)
        agent = open_session(client_options(ep))
        time.sleep(0.5)  # the hostile's queryable reached the router
        with caplog.at_level(logging.WARNING, "formation.session"):
            for _ in range(3):  # every time, whatever the order of replies
                sc = fetch_scenario(agent, Keys(run), 10.0, threading.Event())
                assert sc.to_dict() == plant_sc.to_dict()
        deadline = time.monotonic() + 10
        while hostile.asked < 3:  # its answers take 0.6 s each, one query after the other
            assert time.monotonic() < deadline, hostile.asked
            time.sleep(0.05)
        time.sleep(0.8)  # its last late answer is sent: the next query finds it idle
        warnings = [r.getMessage() for r in caplog.records]
        assert any("rejected (not_plant): a reply from" in w for w in warnings), warnings
        assert any("after rejecting {'not_plant': 5}" in w for w in warnings), "logged once, then counted"
        caplog.clear()
        with caplog.at_level(logging.WARNING, "formation.session"):
            sc = fetch_scenario(agent, Keys(run), 10.0, threading.Event(), digest=plant_sc.digest())
        assert sc.digest() == plant_sc.digest(), "with a digest, the one scenario that has it"
        warnings = [r.getMessage() for r in caplog.records]
        assert any("rejected (digest): scenario 'evil'" in w for w in warnings), warnings
        assert any("rejected (invalid)" in w for w in warnings), "garbage is counted, not raised"
        started = time.monotonic()
        with pytest.raises(TimeoutError) as err:
            fetch_scenario(agent, Keys(run), 2.0, threading.Event(), digest="0" * 64)
        assert time.monotonic() - started < 10
        assert f"no reply from the scenario with sha256 {'0' * 64}" in str(err.value)
        assert "'digest': " in str(err.value) and "'invalid': " in str(err.value)
        assert "'too_large': " in str(err.value)
    finally:
        if agent is not None:
            agent.close()
        hostile.close()
        plant.close()


def test_a_run_directory_with_markup_in_its_name_is_printed_as_it_is(tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "[/]x"
    assert main(["sim", str(FORMATION), "--set", "duration=0.05", "-o", str(out), "--no-plots"]) == 0
    assert f"run directory: {out}" in capsys.readouterr().out.replace("\n", "")


def test_a_malformed_digest_option_is_a_usage_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["agent", "--id", "1", "--scenario-digest", "abc"]) == 2
    assert _error(capsys).startswith("error: --scenario-digest 'abc': expected the 64 hex digits")
    assert main(["record", "-o", str(tmp_path / "r.mcap"), "--scenario-digest", "z" * 64]) == 2
    assert "expected the 64 hex digits" in _error(capsys)


def test_certs_and_compose_say_the_digest(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc, _ = read_scenario(FORMATION, ["duration=3"])
    assert main(["certs", str(tmp_path / "creds"), "--scenario", str(FORMATION), "--set", "duration=3"]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line for line in out.splitlines() if line.startswith("  ")}
    assert sorted(lines) == ["agent-1", "agent-2", "agent-3", "agent-4", "agent-5", "launcher", "plant", "recorder"]
    for name in ("recorder", "agent-1", "agent-5"):
        assert lines[name].endswith(f"--scenario-digest {sc.digest()}"), lines[name]
    assert "--scenario-digest" not in lines["plant"]
    assert main(["compose", str(FORMATION), "--set", "duration=3", "-o", str(tmp_path / "c.yml")]) == 0
    assert f"FORMATION_SCENARIO_DIGEST={sc.digest()}" in capsys.readouterr().err
    assert (tmp_path / "c.yml").read_text().count("--scenario-digest=${FORMATION_SCENARIO_DIGEST:-}") == 6


def _run_past_a_hostile_queryable(out: Path) -> list[str]:
    """One ``formation run`` (lockstep, 1 s) beside a queryable answering another scenario, started before the plant:
    everything as the plant's scenario says; the children that saw the hostile reply (and rejected it)."""
    sc, _ = read_scenario(FORMATION, ["duration=1"])
    launcher = Launcher(FORMATION, sc, ["duration=1"], out, mode="lockstep", can="zenoh:can0")
    evil, _ = read_scenario(FORMATION, ["duration=1", 'name="evil"', "gains.k_p=0.5"])
    evil_json = json.dumps(evil.to_dict()).encode()
    hostile = _Hostile(launcher.endpoint, launcher.run_id, [evil_json], late=[evil_json])
    try:
        launcher.start()
        assert hostile.ready.wait(60)
        launcher.supervise()
    finally:
        launcher.stop_all()
        hostile.close()
    assert launcher.recorder.proc.returncode == 0 and launcher.plant.proc.returncode == 0
    assert hostile.asked >= 1, "the hostile queryable was asked"
    rec = Recording(out / "run.mcap")
    assert rec.scenario.to_dict() == sc.to_dict(), "the recorder took the plant's scenario"
    logs = {c.name: c.log.read_text() for c in launcher.children}
    for name in ("recorder", *(f"agent-{i}" for i in range(1, sc.n + 1))):
        assert launcher.children[[c.name for c in launcher.children].index(name)].proc.returncode == 0, logs[name]
    rejected = [name for name, text in logs.items() if "rejected (digest): scenario 'evil'" in text]
    for name in rejected:
        assert f"took scenario 'formation' (sha256 {sc.digest()})" in logs[name], logs[name]
    statuses = [r.message for r in rec.messages(["robot/1/status"])]
    assert statuses and statuses[-1].step == sc.steps, "agent 1 acted on the plant's scenario to the last step"
    return rejected


@pytest.mark.distributed
def test_a_live_run_takes_the_plants_scenario_past_a_hostile_queryable(tmp_path: Path) -> None:
    """``formation run`` with a hostile queryable: the plant's scenario is taken, and the hostile reply did reach
    a child, which rejected it. Whose reply a child gets first is a race (both queryables answer at once): on a
    busy clean-clone run all six children once got the plant's first, so a run without a rejection is run again,
    up to three times."""
    for attempt in range(3):
        if _run_past_a_hostile_queryable(tmp_path / f"run-{attempt}"):
            return
    pytest.fail("in three runs no child got the hostile reply before the plant's: the hostile path was not exercised")
