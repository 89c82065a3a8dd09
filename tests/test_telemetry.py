"""Agent telemetry in batches: ten steps a message on robot/<id>/controls, recorded per step as robot/<id>/control."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from formation.agent import runtime
from formation.agent.runtime import TELEMETRY_BATCH, Telemetry
from formation.bus import checks, schemas
from formation.bus.checks import CONTROL_BATCH
from formation.bus.keys import Keys
from formation.bus.publisher import NumberedPublisher, sequence_of
from formation.bus.recorder import QUARANTINE_TOPIC, RecorderNode, RecorderOptions
from formation.bus.recording import Recorder, Recording
from formation.bus.scenario import read_scenario
from formation.bus.session import client_options, open_session
from formation.tools.cli import main

from conftest import SCENARIOS

LIM = checks.Limits(robots=5, obstacles=0, steps=1000)
KEY = Keys("telemetry").controls(3)


def _control(step: int, robot: int = 3) -> schemas.Control:
    return schemas.Control(step=step, t=step * 0.005, id=robot, fx=0.1, fy=-0.2, phi=0.3, phi_held=False, dphi=0.0,
                           ddphi=0.0, e=0.01, u=0.5, tau=-0.1, f1=0.25, f2=0.75, saturated=False)


def _batches(endpoint: str, feed, expect: int) -> list[tuple[schemas.ControlBatch, int | None]]:
    """What a Telemetry on a real Zenoh session puts on the key, as a subscriber receives it."""
    got: list[zenoh.Sample] = []
    with open_session(client_options(endpoint, timeout=5.0)) as session:
        sub = session.declare_subscriber(KEY, got.append)
        pub = NumberedPublisher(session, KEY)
        time.sleep(0.2)  # the subscription reaches the router
        feed(Telemetry(pub, 3))
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and len(got) < expect:
            time.sleep(0.02)
        time.sleep(0.1)
        sub.undeclare()
    return [(checks.receive(s.payload.to_bytes(), schemas.ControlBatch, LIM, topic="robot/3/controls"),
             sequence_of(s)) for s in got]


def test_batches_of_ten_carry_the_number_of_their_first_control(endpoint: str) -> None:
    def feed(tel: Telemetry) -> None:
        for step in range(25):
            tel.add(_control(step))
        tel.flush()  # the agent's stop: what waits goes out

    got = _batches(endpoint, feed, 3)
    assert [[c.step for c in b.controls] for b, _ in got] == [list(range(0, 10)), list(range(10, 20)),
                                                              list(range(20, 25))]
    assert [seq for _, seq in got] == [0, TELEMETRY_BATCH, 2 * TELEMETRY_BATCH]
    stamps = [s for b, _ in got for s in b.stamps]
    assert stamps == sorted(stamps) and abs(stamps[0] / 1e9 - time.time()) < 60, "when each was computed"


def test_a_controller_started_afresh_and_a_waiting_batch_go_out_at_once(endpoint: str,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "TELEMETRY_AGE", 0.05)

    def feed(tel: Telemetry) -> None:
        for step in (5, 6, 7, 0, 1):  # a new plant run from step 0: the batch before it is sent first
            tel.add(_control(step))
        assert not tel.due(time.monotonic())
        time.sleep(0.06)
        assert tel.due(time.monotonic())
        tel.flush()
        assert not tel.due(time.monotonic() + 1.0), "nothing waits"

    got = _batches(endpoint, feed, 2)
    assert [[c.step for c in b.controls] for b, _ in got] == [[5, 6, 7], [0, 1]]
    assert [seq for _, seq in got] == [0, 3]


def _batch(**change) -> bytes:
    fields = {"id": 3, "controls": [_control(1), _control(2)], "stamps": [10, 20]} | change
    return schemas.encode(schemas.ControlBatch(**fields))


@pytest.mark.parametrize("change, kind", [
    ({"stamps": [10]}, "bad_length"),                                   # a stamp per control
    ({"controls": [], "stamps": []}, "bad_length"),                     # an empty batch
    ({"controls": [_control(s) for s in range(CONTROL_BATCH + 1)],
      "stamps": list(range(CONTROL_BATCH + 1))}, "bad_length"),         # more than one batch holds
    ({"controls": [_control(1), _control(2, robot=4)]}, "wrong_robot"),  # another robot's control inside
    ({"controls": [_control(2), _control(2)]}, "bad_step"),             # steps go up within a batch
    ({"controls": [_control(1), _control(1001)]}, "bad_step"),          # beyond the run's last step
    ({"id": 9}, "bad_id"),                                              # no such robot
])
def test_a_batch_that_is_not_one_is_refused_with_what_is_wrong(change: dict, kind: str) -> None:
    with pytest.raises(schemas.MessageError) as err:
        checks.receive(_batch(**change), schemas.ControlBatch, LIM)
    assert err.value.kind == kind
    with pytest.raises(schemas.MessageError) as err:  # robot 3's batch on robot 2's key
        checks.receive(_batch(), schemas.ControlBatch, LIM, topic="robot/2/controls")
    assert err.value.kind == "wrong_robot"
    assert checks.receive(_batch(), schemas.ControlBatch, LIM, topic="robot/3/controls").stamps == [10, 20]


def test_the_recorder_writes_a_batch_per_step_or_refuses_it_whole(tmp_path: Path) -> None:
    """Entries numbered from the batch's number on; a batch whose last number MCAP cannot hold is quarantined as it
    came, none of its entries written."""
    sc, _ = read_scenario(SCENARIOS / "formation.toml")
    node = RecorderNode(RecorderOptions(run="telemetry", out=tmp_path / "run.mcap", zenoh=client_options()))
    node.limits = checks.Limits.of(sc)
    key = Keys("telemetry").controls(3)
    with Recorder(tmp_path / "run.mcap", sc) as rec:
        node._take(rec, ("zenoh", key, _batch(), 1_000, (900, (7).to_bytes(8, "little"))))
        last = (checks.SEQUENCE_MAX - 1).to_bytes(8, "little")  # 2 entries fit, 3 do not
        node._take(rec, ("zenoh", key, _batch(controls=[_control(s) for s in (3, 4, 5)], stamps=[30, 40, 50]),
                         2_000, (1_900, last)))
    with open(tmp_path / "run.mcap", "rb") as f:
        got = [(ch.topic, m.sequence, m.publish_time, m.log_time) for _, ch, m in make_reader(f).iter_messages()]
    assert got[:2] == [("robot/3/control", 7, 10, 1_000), ("robot/3/control", 8, 20, 1_000)]
    assert [t for t, *_ in got[2:]] == [QUARANTINE_TOPIC]
    assert node.counts == {"robot/3/control": 2} and node.rejections.counts == {"bad_sequence": 1}
    assert node._last_seq == {"robot/3/control": 8} and node.gaps == {"robot/3/control": 0}


@pytest.mark.distributed
def test_the_recording_has_one_control_per_step_with_its_own_time_and_number(tmp_path: Path) -> None:
    """As before the batches: per robot and step one message, numbered 0, 1, 2, ..., published when computed."""
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "--set", "duration=0.6"]) == 0
    steps = Recording(tmp_path).scenario.steps
    with open(tmp_path / "run.mcap", "rb") as f:
        reader = make_reader(f)
        for robot in range(1, 6):
            msgs = [(m, schemas.decode(m.data, schemas.Control))
                    for _, _, m in reader.iter_messages(topics=[f"robot/{robot}/control"])]
            assert [c.step for _, c in msgs] == list(range(steps + 1))
            assert [m.sequence for m, _ in msgs] == list(range(steps + 1))
            published = [m.publish_time for m, _ in msgs]
            assert published == sorted(published) and len(set(published)) == len(published), "each its own time"
            assert all(m.publish_time <= m.log_time for m, _ in msgs), "computed before the recorder had it"
