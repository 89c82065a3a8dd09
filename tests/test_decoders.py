"""Every decoder of outside input, property-tested: any input gives a valid value or a typed rejection.

The decoders: wire messages (``bus.schemas.decode``), CAN frames through the DBC
(``bus.can_frames.decode_frame``), the motor drivers' frame check (``DriverBank.accept``),
the Zenoh CAN transport's wire format (``bus.zenoh_can.decode_frame``), scenarios
(``parse_scenario``) and unfinished recordings (``bus.recover.recover``). No exception
other than the typed one may escape, and what is accepted is valid (finite, in range).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import can
import msgpack
import msgspec
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from formation.bus import schemas
from formation.bus.can_frames import (DLC, DriverStatus, FrameError, WheelCommand, decode_frame, encode_command,
                                      encode_status)
from formation.bus.recording import RecordingError
from formation.bus.recover import recover
from formation.bus.scenario import ScenarioError, parse_scenario
from formation.bus.zenoh_can import decode_frame as decode_wire
from formation.bus.zenoh_can import encode_frame as encode_wire
from formation.plant.motor import DriverBank

from conftest import scenario_data

SETTINGS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Anything msgpack can carry, weighted toward the shapes our messages have.
scalars = st.one_of(st.none(), st.booleans(), st.integers(min_value=-(2**63), max_value=2**64 - 1),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.binary(max_size=8))
msgpack_values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=8), inner, max_size=6)), max_leaves=30)


def _samples() -> dict[type[schemas.Message], dict]:
    """One valid plain-data message of each schema, to mutate."""
    state = {"x": 1.0, "y": 2.0, "theta": 0.5, "v": 0.1, "omega": 0.0}
    point = {"id": 2, "x": 1.5, "y": 2.5}
    out = {
        schemas.Perception: {"ver": 1, "step": 3, "t": 0.015, "id": 1, "state": state, "neighbours": [point],
                             "obstacles": [{"id": 1, "x": 0.0, "y": 0.0}]},
        schemas.Control: {"ver": 1, "step": 3, "t": 0.0, "id": 1, "fx": 0.1, "fy": 0.2, "phi": 0.3,
                          "phi_held": False, "dphi": 0.0, "ddphi": 0.0, "e": 0.0, "u": 0.0, "tau": 0.0,
                          "f1": 0.0, "f2": 0.0, "saturated": False},
        schemas.WorldState: {"ver": 1, "step": 0, "t": 0.0, "x": [0.0], "y": [0.0], "theta": [0.0], "v": [0.0],
                             "omega": [0.0], "f1": [0.0], "f2": [0.0],
                             "contacts": [{"a": 1, "b": 2, "kind": "robot", "depth": 0.01}]},
    }
    for cls, data in out.items():
        schemas.decode(msgpack.packb(data), cls)  # the samples themselves are valid
    return out


SAMPLES = _samples()


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value) and abs(value) <= 1e12
    if isinstance(value, (list, tuple)):
        return all(_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    return True


def _two_step(data: bytes, cls: type[schemas.Message]) -> schemas.Message | None:
    """What decode did before it decoded in one pass: msgpack to plain data, then msgspec.convert; None if rejected."""
    try:
        return msgspec.convert(msgpack.unpackb(data, raw=False, strict_map_key=True), cls)
    except Exception:
        return None


def _decode_or_reject(data: bytes, cls: type[schemas.Message]) -> None:
    try:
        msg = schemas.decode(data, cls)
    except schemas.MessageError as err:
        assert err.kind in ("undecodable", "version", "invalid")
        assert _two_step(data, cls) is None, "the one-pass decode rejects only what the two-step one did"
        return
    assert isinstance(msg, cls)
    assert _two_step(data, cls) == msg, "the one-pass decode accepts what the two-step one did, as the same value"
    assert schemas.encode(msg) == msgpack.packb(msgspec.to_builtins(msg), use_bin_type=True)
    plain = msgpack.unpackb(schemas.encode(msg))
    assert _finite(plain), f"accepted a non-finite or huge number: {plain}"
    assert schemas.decode(schemas.encode(msg), cls) == msg


@pytest.mark.parametrize("cls", list(schemas.SCHEMAS.values()), ids=list(schemas.SCHEMAS))
@SETTINGS
@given(data=st.binary(max_size=256))
@example(data=b"")
@example(data=b"\xc1")  # a msgpack byte that is never valid
def test_any_bytes_decode_or_are_rejected(cls: type[schemas.Message], data: bytes) -> None:
    _decode_or_reject(data, cls)


@pytest.mark.parametrize("cls", list(schemas.SCHEMAS.values()), ids=list(schemas.SCHEMAS))
@SETTINGS
@given(value=msgpack_values)
def test_any_msgpack_value_decodes_or_is_rejected(cls: type[schemas.Message], value: object) -> None:
    _decode_or_reject(msgpack.packb(value, use_bin_type=True), cls)


def _paths(obj: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _replace(obj: object, path: tuple, value: object) -> object:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: _replace(obj[head], rest, value)}
    assert isinstance(obj, list)
    return [_replace(v, rest, value) if i == head else v for i, v in enumerate(obj)]


@pytest.mark.parametrize("cls", list(SAMPLES), ids=[c.__name__ for c in SAMPLES])
@SETTINGS
@given(data=st.data(), value=st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e300, 2**63, -1, 0, 65536, None, "", [], {}]),
    msgpack_values))
def test_valid_messages_with_one_field_replaced(cls: type[schemas.Message], data: st.DataObject,
                                                value: object) -> None:
    """NaN, infinities, huge numbers, wrong types and versions in any field: rejected, never accepted or raised."""
    sample = SAMPLES[cls]
    path = data.draw(st.sampled_from(_paths(sample)))
    _decode_or_reject(msgpack.packb(_replace(sample, path, value), use_bin_type=True), cls)


def test_non_finite_and_huge_numbers_are_rejected() -> None:
    for bad in (math.nan, math.inf, -math.inf, 1e13):
        raw = msgpack.packb({**SAMPLES[schemas.Control], "f1": bad})
        with pytest.raises(schemas.MessageError) as err:
            schemas.decode(raw, schemas.Control)
        assert err.value.kind == "invalid"
    with pytest.raises(schemas.MessageError) as err:
        schemas.decode(msgpack.packb({**SAMPLES[schemas.Control], "ver": 2}), schemas.Control)
    assert err.value.kind == "version"


frames = st.builds(
    lambda ext, ident, data, dlc, remote: can.Message(
        arbitration_id=ident & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext, data=data,
        dlc=dlc if dlc is not None else len(data), is_remote_frame=remote, check=False),
    st.booleans(), st.integers(0, 0x1FFFFFFF) | st.sampled_from([0x201, 0x202, 0x240, 0x181, 0x1C0, 0x241]),
    st.binary(max_size=8), st.none() | st.integers(0, 15), st.booleans())


@SETTINGS
@given(frame=frames)
def test_any_frame_decodes_or_is_rejected(frame: can.Message) -> None:
    try:
        out = decode_frame(frame)
    except FrameError as err:
        assert err.kind in ("unknown_id", "dlc", "checksum", "frame_type")
        return
    assert isinstance(out, (WheelCommand, DriverStatus))
    assert frame.dlc == DLC and not frame.is_remote_frame


@SETTINGS
@given(node=st.integers(1, 64), f1=st.floats(-30, 30), f2=st.floats(-30, 30), step=st.integers(0, 65535),
       alive=st.integers(0, 15), enable=st.booleans(), byte=st.integers(0, DLC - 1), flip=st.integers(1, 255))
def test_any_corrupted_byte_is_caught_by_the_checksum(node: int, f1: float, f2: float, step: int, alive: int,
                                                      enable: bool, byte: int, flip: int) -> None:
    """CRC-8 catches every error burst of up to 8 bits: a changed byte never passes as a command."""
    frame = encode_command(WheelCommand(node, f1, f2, step, alive, enable))
    data = bytearray(frame.data)
    data[byte] ^= flip
    bad = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=False, data=bytes(data), dlc=DLC)
    with pytest.raises(FrameError) as err:
        decode_frame(bad)
    assert err.value.kind == "checksum"


@SETTINGS
@given(frame_list=st.lists(frames, max_size=20), now=st.floats(0, 100))
def test_the_motor_drivers_survive_any_frames(frame_list: list[can.Message], now: float) -> None:
    bank = DriverBank(5, 20.0, watchdog=0.05)
    for k, frame in enumerate(frame_list):
        out = bank.accept(frame, now + k * 0.005)
        assert out is None or isinstance(out, WheelCommand)
    f1, f2, _ = bank.applied(now + 1.0)
    assert all(math.isfinite(v) and abs(v) <= 20.0 for v in [*f1, *f2])


@SETTINGS
@given(payload=st.binary(max_size=64))
def test_any_zenoh_can_payload_decodes_or_is_rejected(payload: bytes) -> None:
    try:
        flags, dlc, can_id, sender, timestamp, data = decode_wire(payload)
    except ValueError:
        return
    assert 0 <= dlc <= 8 and len(data) in (0, dlc)


def test_the_zenoh_can_wire_format_round_trips() -> None:
    frame = encode_status(DriverStatus(3, 1.5, -2.0, 7, 1, 0))
    flags, dlc, can_id, _, _, data = decode_wire(encode_wire(frame, 42, 1.0))
    assert (can_id, dlc, bytes(data)) == (frame.arbitration_id, frame.dlc, bytes(frame.data))


@settings(max_examples=200, deadline=None)
@given(changes=st.dictionaries(st.sampled_from(["duration", "dt", "seed", "robot", "gains", "sensing", "target",
                                                "obstacles", "robots", "formation", "name", "initial", "bogus"]),
                               msgpack_values, max_size=3))
def test_any_scenario_data_parses_or_is_one_scenario_error(changes: dict) -> None:
    data = {**scenario_data("obstacle"), **changes}
    try:
        sc = parse_scenario(data, "fuzz")
    except ScenarioError as err:
        assert str(err).startswith("fuzz")
        return
    assert sc.n >= 1 and sc.dt > 0


@settings(max_examples=100, deadline=None)
@given(data=st.binary(max_size=2048), magic=st.booleans())
def test_recover_of_any_bytes_gives_a_file_or_one_error(data: bytes, magic: bool) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.mcap", Path(tmp) / "out.mcap"
        src.write_bytes((b"\x89MCAP0\r\n" if magic else b"") + data)
        try:
            r = recover(src, dst)
        except RecordingError:
            assume(not magic)
            return
        assert r.bytes_read <= r.file_size
