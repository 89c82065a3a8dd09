"""The recorder's raw CAN captures: one record per pass, checked like every message, decoded after the run."""

from __future__ import annotations

import uuid

import can
import pytest

from formation.bus import checks, schemas
from formation.bus.can_capture import CaptureSpool, capture, decoded, drain_frames, view_topic
from formation.bus.can_frames import WheelCommand, describe_frame, encode_command, status_frame
from formation.bus.recording import Recorder, Recording
from formation.bus.scenario import read_scenario

from conftest import SCENARIOS

FRAMES = [encode_command(WheelCommand(2, 0.5, -0.25, 7, 3, True)), status_frame(2, 0.5, -0.25, 7, 7, 0),
          can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False),
          can.Message(arbitration_id=0x1ABCDEF, data=b"", is_extended_id=True, is_remote_frame=True, dlc=4)]


def _virtual_pair() -> tuple[can.BusABC, can.BusABC]:
    channel = "capture-" + uuid.uuid4().hex[:8]
    return can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)


def test_a_capture_decodes_to_the_frames_the_recorder_wrote_one_by_one() -> None:
    tx, rx = _virtual_pair()
    try:
        for i, msg in enumerate(FRAMES):
            msg.timestamp = 100.0 + i
            tx.send(msg)
        frames = drain_frames(rx, 3)  # a python-can bus without bulk read: recv(0) until the limit
        frames += drain_frames(rx, 3)
        assert len(frames) == len(FRAMES) and drain_frames(rx, 3) == []
    finally:
        tx.shutdown()
        rx.shutdown()
    cap = schemas.decode(schemas.encode(capture("can0", frames)), schemas.CanCapture)
    checks.check(cap, checks.Limits(1, 0, 0))
    view = list(decoded(cap))
    assert [(f.arbitration_id, f.extended, f.remote, f.dlc, bytes(f.data)) for f in view] == [
        (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc, b"" if m.is_remote_frame else bytes(m.data))
        for m in FRAMES]
    for f, m in zip(view, FRAMES):  # the DBC view is describe_frame's, as when it was made live
        assert (f.name, f.signals) == tuple(describe_frame(m)[:2]) and f.channel == "can0"
    assert view[0].name == "WheelCommand_2" and view[1].name == "DriverStatus_2" and view[2].name == ""
    assert capture("can0", []).t == []


@pytest.mark.parametrize("change, kind", [
    ({"dlc": [8]}, "bad_length"),                            # columns of different lengths
    ({"data": [b"\x00" * 8, b"\x00" * 3]}, "bad_length"),    # data that does not fit its dlc
    ({"arbitration_id": [0x200, 0x800]}, "bad_id"),          # a standard id beyond 11 bits
    ({"flags": [0, 9]}, "invalid"),                          # flag bits that do not exist
    ({"t": [0.0] * 1025, "arbitration_id": [1] * 1025, "flags": [0] * 1025, "dlc": [0] * 1025,
      "data": [b""] * 1025}, "bad_length"),                  # more frames than one capture holds
])
def test_a_capture_that_is_not_one_is_refused_with_what_is_wrong(change: dict, kind: str) -> None:
    fields = {"channel": "can0", "t": [1.0, 2.0], "arbitration_id": [0x200, 0x201], "flags": [0, 0],
              "dlc": [8, 8], "data": [b"\x00" * 8, b"\x00" * 8]} | change
    payload = schemas.encode(schemas.CanCapture(**fields))
    with pytest.raises(schemas.MessageError) as err:
        checks.receive(payload, schemas.CanCapture, checks.Limits(5, 0, 100))
    assert err.value.kind == kind


def test_the_spool_writes_the_view_at_each_capture_log_time(tmp_path) -> None:
    sc, _ = read_scenario(SCENARIOS / "formation.toml")
    frames = [(10.0 + k, m.arbitration_id, 0, m.dlc, bytes(m.data)) for k, m in enumerate(FRAMES[:2])]
    with CaptureSpool() as spool, Recorder(tmp_path / "c.mcap", sc) as rec:
        spool.add(1_000, schemas.encode(capture("can0", frames)))
        spool.add(2_000, schemas.encode(capture("can0", frames[:1])))
        spool.add(3_000, b"\x92garbage")  # a damaged capture (a file being recovered) ends the view there
        spool.add(4_000, schemas.encode(capture("can0", frames)))
        assert spool.write_view(rec) == 3
    got = list(Recording(tmp_path / "c.mcap").messages([view_topic("can0")]))
    assert [(r.log_time_ns, r.message.t) for r in got] == [(1_000, 10.0), (1_000, 11.0), (2_000, 10.0)]
    assert isinstance(got[0].message, schemas.CanFrame) and got[1].message.signals["Step"] == 7
