"""Hostile input against live runs: no message, token or stall may crash a process, stall the fleet or lose data.

One lockstep V-A run meets a stranger on its Zenoh network who, once the run is going,
declares liveliness tokens of agents that do not exist, publishes messages the schema
accepts but the run cannot (a sequence number MCAP cannot hold, a truth whose lists
disagree, a robot id out of range, a key no one publishes), a perception far in the
future, and 10 MB payloads on an agent's perception key and on the plant's status; and
one agent is stopped (SIGSTOP) for 2.5 s, as a loaded machine would stall it. The run
must still equal ``formation sim`` bit for bit, every refused message must be counted
and kept in the recording's quarantine, and every process's first message recorded.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from formation.bus import checks, schemas
from formation.bus.keys import Keys
from formation.bus.recording import Recording
from formation.bus.scenario import read_scenario
from formation.bus.session import client_options, open_session
from formation.tools.cli import main
from formation.tools.launch.launcher import Launcher
from formation.tools.logs.timeseries import load_series

from conftest import SCENARIOS, make_scenario, stop_and_read
from test_agent_process import FakePlant, _port

SETS = ["duration=3"]
SEQ = struct.Struct("<Q")
BOMB = msgpack.packb([None] * (10 << 20))  # 10 MB of nils: 2.3 s of CPU for msgpack to unpack
STOPPED = 3  # the agent stalled by SIGSTOP
STALL = 2.5  # s, below Zenoh's 10 s lease: a slow agent, not a gone one


def _truth_msg(n: int) -> dict:
    return {"ver": 1, "step": 5, "t": 0.025, "x": [0.0] * n, "y": [0.0] * n, "theta": [0.0] * n, "v": [0.0] * n,
            "omega": [0.0] * n, "f1": [0.0] * n, "f2": [0.0] * n, "contacts": []}


def _status_msg(robot: int) -> dict:
    return {"ver": 1, "id": robot, "state": "running", "reason": "forged", "step": 1, "perceptions": 1,
            "commands": 1, "rejected": {}}


def _perception(robot: int, step: int) -> dict:
    return {"ver": 1, "step": step, "t": step * 0.005, "id": robot,
            "state": {"x": 1.0, "y": 1.0, "theta": 0.0, "v": 0.0, "omega": 0.0}, "neighbours": [], "obstacles": []}


# What the recorder must refuse and keep: (key under formation/<run>/, payload, attachment, kind).
def _refused() -> list[tuple[str, bytes, bytes | None, str]]:
    truth = _truth_msg(5)
    truth["x"] = [0.0] * 4  # one robot short
    return [
        ("robot/2/status", msgpack.packb(_status_msg(2)), SEQ.pack(1 << 32), "bad_sequence"),
        ("plant/truth", msgpack.packb(truth), None, "bad_length"),
        ("robot/99/control", b"\x80", None, "bad_id"),
        ("robot/2/nonsense", msgpack.packb({"a": 1}), None, "unknown_key"),
        ("plant/status", BOMB, None, "too_large"),
    ]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("hostile")
    path = SCENARIOS / "formation.toml"
    sc, _ = read_scenario(path, SETS)
    launcher = Launcher(path, sc, SETS, out, mode="lockstep", can="auto")
    attacked, stalled = threading.Event(), threading.Event()
    timings: dict[str, float] = {}
    keys = Keys(launcher.run_id)
    session = None

    def attack() -> None:
        nonlocal session
        session = open_session(client_options(launcher.endpoint, timeout=10))
        for name in ("agent/99", "agent/0", "agent/007000", "sensor/3"):  # not agents of this run
            session.liveliness().declare_token(f"{keys.root}/alive/{name}")
        for key, payload, att, _ in _refused():
            session.put(f"{keys.root}/{key}", payload, attachment=att, congestion_control=zenoh.CongestionControl.BLOCK)
        session.put(keys.perception(2), msgpack.packb(_perception(2, 1 << 40)))  # beyond the run
        session.put(keys.perception(2), msgpack.packb(_perception(2, sc.steps - 5)))  # in it, but too far ahead
        t0 = time.monotonic()
        for _ in range(3):
            session.put(keys.perception(2), BOMB, congestion_control=zenoh.CongestionControl.BLOCK)
        timings["bombs_put"] = time.monotonic() - t0

    def stall() -> None:
        pid = next(c.proc.pid for c in launcher.children if c.name == f"agent-{STOPPED}")
        os.kill(pid, signal.SIGSTOP)
        time.sleep(STALL)
        os.kill(pid, signal.SIGCONT)

    def on_status(st: schemas.PlantStatus) -> None:
        if st.step > 100 and not attacked.is_set():
            attacked.set()
            threading.Thread(target=attack, daemon=True).start()
        if st.step > 200 and not stalled.is_set():
            stalled.set()
            threading.Thread(target=stall, daemon=True).start()

    launcher.start()
    try:
        launcher.supervise(on_status)
    finally:
        launcher.stop_all()
        if session is not None:
            session.close()
    assert attacked.is_set() and stalled.is_set()
    return {"dir": out, "run_id": launcher.run_id, "timings": timings}


def test_the_run_still_equals_formation_sim(run: dict, tmp_path: Path) -> None:
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "-q", "--no-plots",
                 *(a for s in SETS for a in ("--set", s))]) == 0
    a, b = load_series(Recording(run["dir"])), load_series(Recording(tmp_path))
    assert np.array_equal(np.stack([a.x, a.y, a.theta, a.f1, a.f2]), np.stack([b.x, b.y, b.theta, b.f1, b.f2]))
    stats = next(r.message for r in Recording(run["dir"]).messages(["plant/stats"]))
    assert all(r.timeouts == 0 for r in stats.robots), "no step was given up on"
    assert stats.robots[STOPPED - 1].resent >= 1, "the stalled agent's perception was sent again"


def test_the_recorder_keeps_every_refused_message_in_quarantine(run: dict) -> None:
    rec = Recording(run["dir"])
    invalid = json.loads(rec.metadata["recorder"]["invalid"])
    expected = _refused()
    for _, _, _, kind in expected:
        assert invalid.get(kind, 0) >= 1, (kind, invalid)
    with open(rec.path, "rb") as f:
        kept = [schemas.decode(m.data, schemas.Quarantined)
                for _, ch, m in make_reader(f).iter_messages(topics=["quarantine"])]
    root = Keys(run["run_id"]).root
    for key, payload, att, kind in expected:
        q = next((q for q in kept if q.key == f"{root}/{key}" and q.kind == kind), None)
        assert q is not None, (key, kind, [(q.key, q.kind) for q in kept])
        assert q.size == len(payload) and q.payload == payload[:schemas.QUARANTINE_KEEP]
        assert q.attachment == (att or b"")
    assert int(rec.metadata["recorder"]["quarantined"]) == len(kept)


def test_tokens_of_agents_not_in_the_run_are_ignored_and_counted(run: dict) -> None:
    log = (run["dir"] / "logs" / "plant.log").read_text()
    assert "plant: liveliness tokens: rejected (bad_id)" in log
    live = [r.message.live_agents for r in Recording(run["dir"]).messages(["plant/status"])]
    assert all(set(x) <= {1, 2, 3, 4, 5} for x in live)


def test_a_perception_from_the_future_does_not_freeze_the_agent(run: dict) -> None:
    report = {}
    for r in Recording(run["dir"]).messages(["robot/2/status"]):
        report = r.message.rejected
    assert report.get("bad_step", 0) >= 1 and report.get("implausible_step", 0) >= 1, report
    assert report.get("too_large", 0) >= 3, report
    steps = [r.message.step for r in Recording(run["dir"]).messages(["robot/2/control"])]
    assert steps == list(range(len(steps))) and steps[-1] == Recording(run["dir"]).scenario.steps


def test_big_payloads_cost_nothing_and_stop_no_agent(run: dict) -> None:
    rec = Recording(run["dir"])
    for i in range(1, 6):
        states = {r.message.state for r in rec.messages([f"robot/{i}/status"])}
        assert "safe_stop" not in states, (i, states)
    lim = checks.Limits.of(rec.scenario)
    t0 = time.perf_counter()
    for cls in (schemas.Perception, schemas.PlantStatus, schemas.WorldState):
        with pytest.raises(schemas.MessageError, match="too_large"):
            checks.receive(BOMB, cls, lim)
    assert time.perf_counter() - t0 < 0.05, "refused by its length, before decoding"


def test_every_process_is_recorded_from_its_first_message(run: dict) -> None:
    rec = Recording(run["dir"])
    first = json.loads(rec.metadata["recorder"]["first_sequence"])
    topics = [f"robot/{i}/{what}" for i in range(1, 6) for what in ("status", "control", "perception")]
    assert {t: first.get(t) for t in [*topics, "plant/status", "plant/truth"]} == \
        {t: 0 for t in [*topics, "plant/status", "plant/truth"]}
    for i in range(1, 6):
        states = [r.message.state for r in rec.messages([f"robot/{i}/status"])]
        assert states[0] == "booting", (i, states[:3])


def test_bad_tokens_in_realtime_do_not_crash_the_plant(tmp_path: Path) -> None:
    path = SCENARIOS / "formation.toml"
    sets = ["duration=1"]
    sc, _ = read_scenario(path, sets)
    launcher = Launcher(path, sc, sets, tmp_path, mode="realtime", can="auto")
    launcher.start()
    session = open_session(client_options(launcher.endpoint, timeout=10))
    try:
        keys = Keys(launcher.run_id)
        for name in ("agent/99", "agent/0", "robot/3"):
            session.liveliness().declare_token(f"{keys.root}/alive/{name}")
        launcher.supervise()
    finally:
        launcher.stop_all()
        session.close()
    assert launcher.plant.proc.returncode == 0
    assert "liveliness tokens: rejected (bad_id)" in (tmp_path / "logs" / "plant.log").read_text()
    live = [r.message.live_agents for r in Recording(tmp_path).messages(["plant/status"])]
    assert live and all(set(x) <= {1, 2, 3, 4, 5} for x in live)


def test_an_agent_starved_by_garbage_safe_stops() -> None:
    """Garbage at full rate on its key and no acceptable perception: the agent safe-stops all the same."""
    run_id, endpoint = "agent-garbage", f"tcp/127.0.0.1:{_port()}"
    plant = FakePlant(run_id, endpoint)
    agent = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", "agent", "--id", "3", "--run", run_id,
                              "--connect", endpoint, "--can", "zenoh:can0", "--perception-timeout", "0.3"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        plant.wait_for_agent(60.0)
        answered = []
        for _ in range(20):
            plant.publish()
            answered += [c for c in plant.commands(0.03) if c.enable]
        assert answered, "it runs"
        garbage = msgpack.packb(_perception(3, 0))  # an old step: valid, but never acceptable again
        frames, end = [], time.monotonic() + 1.5
        while time.monotonic() < end:
            for _ in range(200):
                plant.session.put(plant.keys.perception(3), garbage)
            frames += plant.commands(0.005)
        assert any(not c.enable for c in frames), "Enable=0 frames while the garbage went on"
        assert "safe_stop" in plant.states()
        out = stop_and_read(agent)
        assert agent.returncode == 0, out
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
        plant.close()


def test_the_step_bound_allows_what_a_run_can_do() -> None:
    sc = make_scenario("formation")
    assert checks.plausible_ahead(0.0, sc.dt) == 50
    assert checks.plausible_ahead(0.5, sc.dt) >= 50 + 0.5 / sc.dt, "a realtime run, half a second later"
    assert checks.plausible_ahead(2.0, sc.dt) >= 2.0 / sc.dt * 10, "a lockstep run 10x real time after a 2 s gap"


def test_the_step_bound_refuses_a_far_step_soon_after() -> None:
    """An agent kept busy a tenth of a second (a flood of garbage on a loaded machine: seen, 0.12 s)
    takes no step from the end of the run; the attack of the run fixture sends one."""
    sc = make_scenario("formation")
    assert checks.plausible_ahead(0.12, sc.dt) < 100
    assert checks.plausible_ahead(0.99, sc.dt) < sc.steps / 4


def test_a_process_description_of_no_use_is_ignored() -> None:
    """A stranger's info queryable answering garbage: the recorder's ask gives None, config.json keeps text."""
    from formation.bus.meta import ask, config_json
    from formation.bus.session import router_options

    session = open_session(router_options(f"tcp/127.0.0.1:{_port()}"))
    try:
        answers = {"deep": b"[" * 100_000, "huge": b'{"a": "' + b"x" * (1 << 20) + b'"}', "text": b"\xff\xfe"}
        queryables = [session.declare_queryable(f"t/info/{name}", lambda q, d=data: q.reply(q.key_expr, d))
                      for name, data in answers.items()]
        for name in answers:
            assert ask(session, f"t/info/{name}", timeout=1.0) is None, name
        for q in queryables:
            q.undeclare()
    finally:
        session.close()
    assert json.loads(config_json({"agent/1": {"options": "{not json", "zenoh": "[" * 10_000}}))


@pytest.mark.parametrize("role", ["agent", "record"])
def test_sigterm_while_waiting_for_the_plant_is_a_clean_exit(role: str, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{_port()}"
    args = ["--id", "1"] if role == "agent" else ["-o", str(tmp_path / "r.mcap")]
    # A router with no scenario queryable: the child connects and keeps asking.
    from formation.bus.session import router_options
    with open_session(router_options(endpoint)):
        proc = subprocess.Popen([sys.executable, "-m", "formation.tools.cli", role, *args, "--run", "lonely",
                                 "--connect", endpoint], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(3.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "Traceback" not in out, out
    assert "stopped while waiting for the plant's scenario" in out


def test_a_recorded_truth_of_the_wrong_width_is_one_error_line(tmp_path: Path) -> None:
    """A file whose truth passes the schema but not the run (4 robots of 5): every reader names it, no traceback."""
    from formation.bus.recording import Recorder

    sc = make_scenario("formation")
    with Recorder(tmp_path / "run.mcap", sc) as rec:
        for k in range(3):
            truth = _truth_msg(5 if k != 1 else 4)
            truth["step"] = k
            rec.write_encoded("plant/truth", schemas.WorldState, msgpack.packb(truth), 1000 + k)
    r = subprocess.run([sys.executable, "-m", "formation.tools.cli", "report", str(tmp_path / "run.mcap")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "plant/truth" in r.stderr and "bad_length" in r.stderr and len(r.stderr.strip().splitlines()) == 1
