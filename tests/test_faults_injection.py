"""Faults declared in the scenario's [faults] table are injected, recorded, and their effects counted.

In process: what each action does to sequence numbers and frames, one event per step and
kind, the seeded draws. Distributed (formation run): each short run of V-A injects one
group of faults and checks cause (the FaultEvents, the report's faults_injected) against
effect (the recorder's sequence gaps and reorderings, the agents' rejections, the motor
drivers' rejections, the plant's lockstep timeouts, latency and bus load). Windows are in
run time: W covers steps 100, 101 and 102 (t 0.5-0.51 s).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest

from formation.agent.program import wheel_frame
from formation.bus import schemas
from formation.bus.can_frames import COMMAND_BASE, bus_load
from formation.bus.faults import Injector
from formation.bus.keys import Keys
from formation.bus.publisher import NumberedPublisher
from formation.bus.recording import Recording
from formation.plant.motor import DriverBank
from formation.tools.cli import main
from formation.tools.logs.info import recording_info
from formation.tools.logs.timeseries import load_series

from conftest import SCENARIOS, make_scenario

STEPS_W = [100, 101, 102]
W = "start=0.4975, end=0.5125"


def _run(out: Path, mode: str, duration: float, *faults: str) -> dict:
    """A V-A run with ``faults`` (``--set`` assignments); its report.json."""
    sets = [a for s in (f"duration={duration}", *faults) for a in ("--set", s)]
    # These runs prefer progress to determinism: a lost step is waited out for 1 s, then the plant goes on.
    timeout = ["--lockstep-timeout", "1"] if mode == "lockstep" else []
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(out), "-q", "--no-plots", "--mode", mode,
                 *timeout, *sets]) == 0
    return json.loads((out / "report.json").read_text())


def _events(rec: Recording) -> list[schemas.FaultEvent]:
    return [r.message for r in rec.messages([t for t in rec.topics if t.startswith("faults/")])]


def _injected(events: list[schemas.FaultEvent]) -> Counter[str]:
    out: Counter[str] = Counter()
    for e in events:
        out[e.kind] += e.count
    return out


def _stats(rec: Recording) -> schemas.PlantStats:
    return [r.message for r in rec.messages(["plant/stats"])][0]


def _timeouts(rec: Recording) -> dict[int, int]:
    return {r.id: r.timeouts for r in _stats(rec).robots}


def _missing(out: Path) -> dict[str, int]:
    """Sequence numbers never received, per channel that lost any."""
    return {c["topic"]: c["missing"] for c in recording_info(out)["channels"] if c["missing"]}


def _recorder(rec: Recording, what: str) -> dict[str, int]:
    return json.loads(rec.metadata["recorder"][what])


def _rejected(rec: Recording, robot: int) -> dict[str, int]:
    """Agent ``robot``'s rejected perceptions per kind, from its last status."""
    return [r.message for r in rec.messages([f"robot/{robot}/status"])][-1].rejected


class _FakeZenohPublisher:
    """Stands in for a declared Zenoh publisher: keeps (payload, sequence number) in order of sending."""

    def __init__(self, sent: list) -> None:
        self.sent = sent

    def put(self, payload: bytes, attachment: bytes) -> None:
        self.sent.append((payload, int.from_bytes(attachment, "little")))

    def undeclare(self) -> None:
        pass


class _FakeSession:
    """Just enough of a Zenoh session for NumberedPublisher: what each key got."""

    def __init__(self) -> None:
        self.got: dict[str, list] = {}

    def declare_publisher(self, key: str, **_: object) -> _FakeZenohPublisher:
        return _FakeZenohPublisher(self.got.setdefault(key, []))


def _injector(faults: dict, source: str = "plant", robot: int = 2) -> tuple[Injector, _FakeSession]:
    sc = make_scenario("formation", faults=faults)
    session = _FakeSession()
    keys = Keys("unit")
    inj = Injector.for_plant(sc, session, keys) if source == "plant" else Injector.for_agent(sc, robot, session, keys)
    assert inj is not None
    return inj, session


def _perception(step: int) -> bytes:
    return msgpack.packb({"step": step, "t": step * 0.005})


def test_no_rule_no_wrapper_and_no_injector() -> None:
    assert Injector.for_plant(make_scenario("formation"), _FakeSession(), Keys("unit")) is None
    inj, session = _injector({"zenoh": [{"action": "drop", "robots": [2]}]})
    pub = NumberedPublisher(session, Keys("unit").perception(1))
    assert inj.wrap(pub, "perception", 1) is pub, "robot 1 is not in the rule: its publisher stays as it is"
    assert inj.wrap(pub, "truth") is pub, "the rule is on perceptions only"
    assert Injector.for_agent(make_scenario("formation", faults={"zenoh": [{"action": "drop"}]}), 2,
                              _FakeSession(), Keys("unit")) is None, "perceptions are the plant's to fault"


@pytest.mark.parametrize("action, expected", [
    ("drop", [0, 1, 2, 5]),             # 3 and 4 never sent, their numbers used up
    ("duplicate", [0, 1, 2, 3, 3, 4, 4, 5]),
    ("delay", [0, 1, 2, 5, 3, 4]),      # sent later, with the numbers they were given
    ("reorder", [0, 1, 2, 4, 5, 3]),    # 3 held, 4 (drawn too) overtakes it instead of being held as well
])
def test_zenoh_actions_on_sequence_numbers(action: str, expected: list[int]) -> None:
    inj, session = _injector({"zenoh": [{"action": action, "robots": [2], "start": 0.0149, "end": 0.0249,
                                         "delay": 0.05}]})
    keys = Keys("unit")
    pub = inj.wrap(NumberedPublisher(session, keys.perception(2)), "perception", 2)
    for step in range(6):
        pub.put(_perception(step))
    inj.close()
    assert [seq for _, seq in session.got[keys.perception(2)]] == expected
    events = [schemas.decode(p, schemas.FaultEvent) for p, _ in session.got[keys.faults("plant")]]
    assert [(e.kind, e.step, e.target, e.count) for e in events] == [
        (f"zenoh.{action}", k, "robot/2/perception", 1) for k in ((3,) if action == "reorder" else (3, 4))]


def test_a_step_of_faults_of_one_kind_is_one_event() -> None:
    inj, session = _injector({"zenoh": [{"action": "drop"}]})
    keys = Keys("unit")
    pubs = [inj.wrap(NumberedPublisher(session, keys.perception(i)), "perception", i) for i in (1, 2, 3)]
    for step in range(2):
        for pub in pubs:
            pub.put(_perception(step))
    inj.close()
    events = [schemas.decode(p, schemas.FaultEvent) for p, _ in session.got[keys.faults("plant")]]
    assert [(e.step, e.count, e.target) for e in events] == [
        (k, 3, "robot/1/perception,robot/2/perception,robot/3/perception") for k in (0, 1)]


def test_probabilities_are_drawn_per_rule_from_the_seed() -> None:
    def dropped(seed: int, source: str) -> list[int]:
        inj, session = _injector({"seed": seed, "zenoh": [{"action": "drop", "probability": 0.3,
                                                           "keys": ["control"]}]}, "agent", 2)
        pub = inj.wrap(NumberedPublisher(session, Keys("unit").control(2)), "control", 2)
        for step in range(200):
            pub.put(_perception(step))
        inj.close()
        kept = {seq for _, seq in session.got[Keys("unit").control(2)]}
        return [k for k in range(200) if k not in kept]

    first = dropped(1, "agent")
    assert first == dropped(1, "agent"), "the same seed drops the same messages"
    assert 30 <= len(first) <= 90 and first != dropped(2, "agent")


@pytest.mark.parametrize("action, rejected", [("corrupt", "checksum"), ("wrong_dlc", "dlc"), ("drop", None),
                                              ("stale_alive", "alive_repeat")])
def test_can_actions_are_caught_by_the_drivers(action: str, rejected: str | None) -> None:
    inj, session = _injector({"can": [{"action": action, "robots": [2], "start": 0.0149, "end": 0.0249}]},
                             "agent", 2)
    assert inj.can is not None
    drivers = DriverBank(2, 10.0)
    alive = 0
    for step in range(6):
        alive = (alive + 1) % 16
        frame, alive = inj.can.apply(wheel_frame(2, 1.0, -1.0, step, alive, True), alive, step * 0.005, step)
        if frame is not None:
            drivers.accept(frame, step * 0.005)
    inj.close()
    expected = {rejected: 2} if rejected else {}
    assert drivers.rejected_counts() == expected
    assert int(drivers.step[1]) == 5, "the frames after the window are accepted again"
    events = [schemas.decode(p, schemas.FaultEvent) for p, _ in session.got[Keys("unit").faults("agent/2")]]
    assert [(e.kind, e.step, e.target) for e in events] == [(f"can.{action}", k, "0x202") for k in (3, 4)]


@pytest.mark.distributed
def test_zenoh_drop_of_a_perception_in_lockstep(tmp_path: Path) -> None:
    report = _run(tmp_path, "lockstep", 1.0, f'faults.zenoh=[{{action="drop", robots=[2], {W}}}]')
    rec = Recording(tmp_path)
    events = _events(rec)
    assert {(e.source, e.kind, e.target, e.step) for e in events} == {
        ("plant", "zenoh.drop", "robot/2/perception", k) for k in STEPS_W}
    assert report["faults_injected"] == {"zenoh.drop": 3}
    assert _missing(tmp_path) == {"robot/2/perception": 3}, "exactly the dropped ones, nothing else"
    assert recording_info(tmp_path)["truth"]["missing_steps"] == 0
    assert _timeouts(rec) == {1: 0, 2: 3, 3: 0, 4: 0, 5: 0}, "the plant waited out each lost step"
    controls = [r.message.step for r in rec.messages(["robot/2/control"])]
    assert len(controls) == rec.scenario.steps + 1 - 3 and not set(STEPS_W) & set(controls), "it kept going"


@pytest.mark.distributed
def test_zenoh_drop_for_half_a_second_in_realtime_means_a_safe_stop_and_back(tmp_path: Path) -> None:
    report = _run(tmp_path, "realtime", 1.5,
                  'faults.zenoh=[{action="drop", robots=[2], start=0.4975, end=0.9975}]')
    rec = Recording(tmp_path)
    assert report["faults_injected"] == {"zenoh.drop": 100}
    assert _missing(tmp_path) == {"robot/2/perception": 100}
    states = [r.message.state for r in rec.messages(["robot/2/status"])]
    assert "safe_stop" in states and "running" in states[states.index("safe_stop"):], states


@pytest.mark.distributed
def test_zenoh_delays_and_duplicates_in_lockstep_cost_time_only(tmp_path: Path) -> None:
    faults = ('faults.zenoh=[{action="delay", robots=[3], delay=0.2, start=0.4975, end=0.5225}, '
              f'{{action="duplicate", robots=[2], {W}}}, '
              f'{{action="duplicate", keys=["truth", "control"], robots=[5], {W}}}]')
    report = _run(tmp_path / "run", "lockstep", 1.0, faults)
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path / "sim"), "-q", "--no-plots",
                 "--set", "duration=1.0"]) == 0
    rec = Recording(tmp_path / "run")
    by_target = Counter()
    for e in _events(rec):
        for target in e.target.split(","):
            by_target[e.kind, target] += 1
    # Robot 5's telemetry goes ten steps to a batch, or fewer when the batch is 0.1 s old: while the plant
    # waits 0.2 s for robot 3 (steps 100-104) each step's batch goes alone. The window (steps 100-102) holds
    # the first steps of 3 batches, or of 2 where the batch before had begun earlier and took step 100.
    batches = by_target["zenoh.duplicate", "robot/5/controls"]
    assert batches in (2, 3), by_target
    assert report["faults_injected"] == {"zenoh.delay": 5, "zenoh.duplicate": 6 + batches}
    assert by_target == {("zenoh.delay", "robot/3/perception"): 5, ("zenoh.duplicate", "robot/2/perception"): 3,
                         ("zenoh.duplicate", "plant/truth"): 3, ("zenoh.duplicate", "robot/5/controls"): batches}
    a, b = load_series(rec), load_series(Recording(tmp_path / "sim"))
    assert np.array_equal(np.stack([a.x, a.y, a.theta, a.f1, a.f2]), np.stack([b.x, b.y, b.theta, b.f1, b.f2]))
    stats = _stats(rec)
    assert all(r.timeouts == 0 for r in stats.robots)
    latency = {r.id: r.latency_max_ms for r in stats.robots}
    assert latency[3] >= 200.0 and all(latency[i] < 200.0 for i in (1, 2, 4, 5)), latency
    rejected = _rejected(rec, 2)
    assert rejected.get("old_step", 0) + rejected.get("duplicate", 0) + rejected.get("repeat", 0) == 3, rejected
    assert not _rejected(rec, 3), "a late perception is still the newest"
    counts = json.loads(rec.metadata["recorder"]["received"])
    n = rec.scenario.steps + 1
    # Robot 5's telemetry batches of steps 100-102 went out one step each: robot 3's late perceptions held
    # every step 0.2 s, longer than a batch waits (agent.runtime.TELEMETRY_AGE). So each duplicated batch is one
    # record more, 2 or 3 of them as above (a clean-clone run had 2: 203 records where n + 3 = 204 was asserted).
    assert counts["robot/2/perception"] == counts["plant/truth"] == n + 3
    assert counts["robot/5/control"] == n + batches
    assert _recorder(rec, "reordered") == {"robot/2/perception": 3, "plant/truth": 3, "robot/5/control": batches}
    assert _missing(tmp_path / "run") == {}


@pytest.mark.distributed
def test_zenoh_reorder_in_lockstep(tmp_path: Path) -> None:
    faults = ('faults.zenoh=[{action="reorder", robots=[2], delay=1.3, start=0.4975, end=0.5025}, '
              '{action="reorder", keys=["control"], robots=[4], delay=0.3, start=0.25, end=0.45}]')
    # 2 s: the run's last 300 steps outlast the 1.3 s hold (with 100 steps, a fast machine ended first).
    report = _run(tmp_path, "lockstep", 2.0, faults)
    rec = Recording(tmp_path)
    held = _injected(_events(rec))["zenoh.reorder"]
    assert report["faults_injected"] == {"zenoh.reorder": held}
    reordered = _recorder(rec, "reordered")
    # Perception 100 of robot 2 is held past the lockstep timeout: the plant goes on to step 101, the agent
    # acts on it, and 100 arrives after it.
    assert _timeouts(rec)[2] == 1 and _rejected(rec, 2) == {"old_step": 1}
    assert reordered["robot/2/perception"] == 1
    # Held telemetry batches of robot 4 (10 steps each: 4 of them start in the window, which ends before robot 2's
    # hold stalls the run at step 100) are overtaken by the next ones: as many arrive late as were held.
    assert 1 <= reordered["robot/4/control"] == held - 1
    assert _missing(tmp_path) == {}, "nothing lost, only late"


@pytest.mark.distributed
def test_can_faults_on_wheel_commands_in_lockstep(tmp_path: Path) -> None:
    # Two frames each: after three lost in a row the next would also be rejected, as alive_jump (plant/motor.py).
    w = "start=0.4975, end=0.5075"
    faults = (f'faults.can=[{{action="corrupt", robots=[2], {w}}}, {{action="stale_alive", robots=[3], {w}}}, '
              f'{{action="wrong_dlc", robots=[4], {w}}}, {{action="drop", robots=[5], {w}}}]')
    report = _run(tmp_path, "lockstep", 1.0, faults)
    rec = Recording(tmp_path)
    events = _events(rec)
    assert {(e.source, e.kind, e.target, e.step) for e in events} == {
        (f"agent/{robot}", kind, f"0x{COMMAND_BASE + robot:03X}", step) for step in (100, 101)
        for robot, kind in ((2, "can.corrupt"), (3, "can.stale_alive"), (4, "can.wrong_dlc"), (5, "can.drop"))}
    assert report["faults_injected"] == {"can.corrupt": 2, "can.drop": 2, "can.stale_alive": 2, "can.wrong_dlc": 2}
    drivers = _stats(rec).rejected
    assert drivers == {"checksum": 2, "alive_repeat": 2, "dlc": 2}, "every spoiled frame caught, each as itself"
    assert _timeouts(rec) == {1: 0, 2: 2, 3: 2, 4: 2, 5: 2}, "a step without a valid command waits it out"
    frames = [r.message for r in rec.messages([t for t in rec.topics if t.startswith("can/")])]
    assert len([f for f in frames if f.arbitration_id == 0x204 and f.dlc != 8]) == 2, "recorded as sent"
    assert _missing(tmp_path) == {}


@pytest.mark.distributed
def test_can_flood_takes_its_share_of_the_bus_and_commands_still_pass(tmp_path: Path) -> None:
    load = 0.2
    report = _run(tmp_path / "run", "lockstep", 1.0,
                  f'faults.can=[{{action="flood", load={load}, start=0.25, end=0.75}}]')
    rec = Recording(tmp_path / "run")
    flood = report["faults_injected"]["can.flood"]
    stats = _stats(rec)
    ch = stats.can[0]
    seen = [r.log_time_ns for r in rec.messages([t for t in rec.topics if t.startswith("can/")])
            if r.message.arbitration_id == 0x7FF]
    assert len(seen) == flood, "the recorder saw every flood frame"
    window = (max(seen) - min(seen)) / 1e9  # wall s the 0.5 s of run time took
    # While it lasts the flood takes `load` of the bitrate (between best and worst bit stuffing) ...
    lo, hi = bus_load(flood / window, ch.bitrate)
    assert lo * 0.85 <= load <= hi * 1.15, (flood, window, lo, hi)
    # ... and the bus load the plant reports rises by that share of the run.
    rise = ch.load_max - bus_load((ch.frames - flood) / stats.wall_s, ch.bitrate)[1]
    assert rise == pytest.approx(load * window / stats.wall_s, rel=0.2), (rise, window, stats.wall_s)
    # Every command still arrives in time and is applied: the run equals formation sim.
    assert not stats.rejected and all(r.timeouts == 0 for r in stats.robots)
    assert main(["sim", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path / "sim"), "-q", "--no-plots",
                 "--set", "duration=1.0"]) == 0
    a, b = load_series(rec), load_series(Recording(tmp_path / "sim"))
    assert np.array_equal(np.stack([a.x, a.y, a.theta, a.f1, a.f2]), np.stack([b.x, b.y, b.theta, b.f1, b.f2]))
