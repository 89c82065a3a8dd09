"""The CAN layer: DBC derived from its declaration, codec derived from it (cantools' values), checks, quantization, bus load."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.bus import can_frames as cf
from formation.bus.can_frames import DriverStatus, Fault, FrameError, WheelCommand


def raw_round_trip(x: float) -> float:
    """F1 after a plain cantools encode + decode of a WheelCommand carrying x (x within range)."""
    msg = cf.database().get_message_by_name("WheelCommand_1")
    data = msg.encode({"F1": x, "F2": 0.0, "Step": 0, "Alive": 0, "Enable": 1, "Checksum": 0})
    return msg.decode(data)["F1"]


def bits(a: np.ndarray) -> np.ndarray:
    """The IEEE bit patterns of a float array, to compare bit for bit (0.0 vs -0.0 too)."""
    return np.asarray(a, dtype=np.float64).view(np.int64)


def test_checked_in_dbc_is_generated_from_the_declaration() -> None:
    assert cf.DBC_PATH.read_text(encoding="ascii") == cf.generate_dbc()


def test_write_dbc_writes_the_generated_text(tmp_path) -> None:
    path = cf.write_dbc(tmp_path / "x.dbc")
    assert path.read_text(encoding="ascii") == cf.generate_dbc()


def _load_in_a_fresh_process(cache: Path, *, parse: bool = True) -> dict:
    """cf.database() in a new interpreter with FORMATION_CACHE_DIR=cache; parse=False: cantools' parser raises."""
    code = ("import json, cantools.database as cdb; from formation.bus import can_frames as cf\n"
            + ("" if parse else "def boom(*a, **k): raise AssertionError('parsed the DBC')\ncdb.load = boom\n")
            + "db = cf.database(); print(json.dumps({'messages': len(db.messages), "
              "'f1': db.get_message_by_name('WheelCommand_3').get_signal_by_name('F1').scale}))")
    r = subprocess.run([sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "FORMATION_CACHE_DIR": str(cache)})
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_parsed_dbc_is_cached_for_the_next_process(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="parsed the DBC"):
        _load_in_a_fresh_process(tmp_path / "cache", parse=False)  # nothing cached yet
    first = _load_in_a_fresh_process(tmp_path / "cache")
    assert (tmp_path / "cache" / "cantools" / "cache.db").is_file()
    again = _load_in_a_fresh_process(tmp_path / "cache", parse=False)
    assert again == first and first["messages"] == 128 and first["f1"] == 0.001


def test_an_unwritable_cache_directory_only_means_parsing(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert _load_in_a_fresh_process(blocker)["messages"] == 128


def test_dbc_loads_with_ids_nodes_and_bus() -> None:
    db = cf.database()
    ids = sorted(m.frame_id for m in db.messages)
    assert ids == [0x180 + n for n in range(1, 65)] + [0x200 + n for n in range(1, 65)]
    assert all(not m.is_extended_frame and m.length == 8 for m in db.messages)
    assert db.buses[0].baudrate == 500_000 and db.buses[0].name == "formation"
    cmd = db.get_message_by_frame_id(0x205)
    assert cmd.name == "WheelCommand_5" and cmd.senders == ["Agent_5"]
    assert cmd.get_signal_by_name("F1").receivers == ["Driver_5"]
    assert db.get_message_by_frame_id(0x185).name == "DriverStatus_5"
    small = cantools.database.load_string(cf.generate_dbc(3), database_format="dbc")
    assert len(small.messages) == 6


def layout(name: str) -> list[tuple[str, int, int, bool]]:
    msg = cf.database().get_message_by_name(name)
    return [(s.name, s.start, s.length, s.is_signed) for s in msg.signals]


def test_command_layout() -> None:
    assert layout("WheelCommand_1") == [
        ("F1", 0, 16, True), ("F2", 16, 16, True), ("Step", 32, 16, False),
        ("Alive", 48, 4, False), ("Enable", 52, 1, False), ("Checksum", 56, 8, False),
    ]  # fmt: skip
    sig = cf.database().get_message_by_name("WheelCommand_1").get_signal_by_name("F1")
    assert (sig.byte_order, sig.scale, sig.offset, sig.unit) == ("little_endian", 0.001, 0, "N")
    assert sig.comment and cf.database().get_message_by_name("WheelCommand_1").get_signal_by_name("Enable").choices


def test_status_layout() -> None:
    flags = [(cf.fault_signal(f), 48 + i, 1, False) for i, f in enumerate(Fault)]
    assert layout("DriverStatus_64") == [
        ("F1Applied", 0, 16, True), ("F2Applied", 16, 16, True), ("Step", 32, 12, False), ("Alive", 44, 4, False),
        *flags, ("Checksum", 56, 8, False),
    ]  # fmt: skip
    assert [cf.fault_signal(f) for f in Fault] == [
        "Watchdog", "Disabled", "Clipped", "ChecksumError", "AliveError", "AliveSkip", "DlcError", "StaleCommand",
    ]  # fmt: skip


def test_crc8_j1850_check_value() -> None:
    assert cf.crc8_j1850(b"123456789") == 0x4B
    assert cf.crc8_j1850(b"") == 0x00


def test_checksum_covers_id_and_first_seven_bytes() -> None:
    msg = cf.encode_command(WheelCommand(7, 1.0, -2.0, 300, 5, True))
    assert msg.data[7] == cf.crc8_j1850(bytes([0x07, 0x02]) + bytes(msg.data[:7]))


def test_force_constants_come_from_the_dbc() -> None:
    assert cf.FORCE_SCALE == 0.001 and cf.FORCE_MAX == 32.767
    with pytest.raises(AttributeError):
        cf.NO_SUCH_CONSTANT  # noqa: B018


def edge_forces() -> np.ndarray:
    k = np.arange(-33000, 33000)
    halves = (k + 0.5) * 0.001
    tiny = [0.0, -0.0, 5e-324, -5e-324, 1e-300, 0.0004999999, 0.0005, -0.0005, 0.0015, -0.0015, 0.0025, -0.0025]
    top = [32.767, -32.767, 32.7674, 32.7675, 32.7676, 32.768, -32.768, -32.7685, 32.769, 1e6, -1e6, 1e308, -1e308]
    return np.concatenate([halves, np.nextafter(halves, np.inf), np.nextafter(halves, -np.inf), tiny, top])


def test_quantize_force_rounds_half_to_even_and_clips() -> None:
    q = cf.quantize_force(np.array([0.0005, 0.0015, 0.0025, -0.0025, 1.2345, 40.0, -40.0, np.inf, -np.inf]))
    assert q.tolist() == [0.0, 0.002, 0.002, -0.002, 1.234, 32.767, -32.767, 32.767, -32.767]
    assert not np.signbit(cf.quantize_force(np.array([-0.0, -0.0004]))).any()
    assert np.isnan(cf.quantize_force(np.array([np.nan]))).all()


def test_quantize_force_equals_the_cantools_round_trip_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate([
        rng.uniform(-33.0, 33.0, 60_000),
        rng.uniform(-0.01, 0.01, 20_000),
        rng.integers(-70_000, 70_000, 20_000) / 2000.0,  # exact .0005 steps
        edge_forces(),
    ])  # fmt: skip
    clipped = np.clip(x, -cf.FORCE_MAX, cf.FORCE_MAX)
    expected = np.array([raw_round_trip(float(v)) for v in clipped])
    q = cf.quantize_force(x)
    assert (q == expected).all()
    assert (bits(q) == bits(expected)).all()


@settings(max_examples=300, deadline=None)
@given(st.floats(allow_nan=False), st.floats(allow_nan=False))
def test_quantize_force_equals_the_codec_for_any_float(f1: float, f2: float) -> None:
    cmd = cf.decode_frame(cf.encode_command(WheelCommand(1, f1, f2, 0, 0, True)))
    assert isinstance(cmd, WheelCommand)
    assert struct.pack("<dd", cmd.f1, cmd.f2) == cf.quantize_force(np.array([f1, f2])).tobytes()


def test_command_round_trip() -> None:
    cmd = WheelCommand(64, 1.5, -19.999, 65535, 15, False)
    msg = cf.encode_command(cmd)
    assert (msg.arbitration_id, msg.dlc, msg.is_extended_id, len(msg.data)) == (0x240, 8, False, 8)
    assert cf.decode_frame(msg) == cmd
    wrapped = cf.decode_frame(cf.encode_command(WheelCommand(1, 0.0, 0.0, 65536 + 7, 16 + 3, True)))
    assert isinstance(wrapped, WheelCommand) and (wrapped.step, wrapped.alive) == (7, 3)


def test_status_round_trip_with_every_fault_flag() -> None:
    for flag in [Fault(0), *Fault, Fault(0xFF)]:
        st_ = DriverStatus(9, -20.0, 0.001, 4095, 12, flag)
        msg = cf.encode_status(st_)
        assert msg.arbitration_id == 0x189 and cf.decode_frame(msg) == st_
    decoded = cf.decode_frame(cf.encode_status(DriverStatus(2, 0.0, 0.0, 4096 + 5, 1, Fault.WATCHDOG)))
    assert isinstance(decoded, DriverStatus) and decoded.step == 5


def test_frames_decode_with_a_plain_cantools_database() -> None:
    msg = cf.encode_command(WheelCommand(3, 1.234, -0.5, 1000, 2, True))
    values = cantools.database.load_file(cf.DBC_PATH).decode_message(msg.arbitration_id, msg.data)
    assert values["F1"] == 1.234 and values["Enable"] == "Enabled" and values["Step"] == 1000
    assert msg.data[6] >> 5 == 0  # reserved bits


def _signal_values(draw, message) -> dict[str, float | int]:
    """Any in-range value of every signal of a DBC message (forces as cantools accepts them)."""
    out: dict[str, float | int] = {}
    for sig in message.signals:
        lo = -(1 << (sig.length - 1)) + 1 if sig.is_signed else 0
        hi = (1 << (sig.length - 1 if sig.is_signed else sig.length)) - 1
        if sig.scale == 1 and sig.offset == 0:
            out[sig.name] = draw(st.integers(lo, hi))
        else:
            out[sig.name] = draw(st.floats(lo * sig.scale, hi * sig.scale, allow_nan=False))
    return out


@settings(max_examples=600, deadline=None)
@given(st.data(), st.sampled_from(["command", "status"]), st.integers(1, cf.NODES))
def test_the_codec_encodes_and_decodes_as_cantools(data, kind: cf.FrameKind, node: int) -> None:
    """The codec derived from the DBC gives cantools' bytes and values, bit for bit, for any in-range signals."""
    message = cf.database().get_message_by_frame_id(cf._BASES[kind] + node)
    values = data.draw(st.composite(lambda draw: _signal_values(draw, message))())
    codec = cf.codec(kind)
    raw = codec.encode(values)
    assert raw == message.encode(values, padding=False, strict=False)
    got, want = codec.decode(raw), message.decode(raw, decode_choices=False)
    assert got.keys() == want.keys()
    for name, v in want.items():
        assert type(got[name]) is type(v) and bits(np.float64(got[name])) == bits(np.float64(v)), name
    noise = data.draw(st.binary(min_size=8, max_size=8))  # any 8 bytes decode as cantools decodes them
    assert {k: float(v) for k, v in codec.decode(noise).items()} == \
        {k: float(v) for k, v in message.decode(noise, decode_choices=False).items()}


@settings(max_examples=400, deadline=None)
@given(st.integers(1, cf.NODES), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.integers(0, 1 << 20),
       st.integers(0, 100), st.booleans())
def test_the_frames_fields_give_the_bytes_of_the_encoded_dict(node: int, f1: float, f2: float, step: int,
                                                              alive: int, enable: bool) -> None:
    """command_frame and status_frame (the packers, no dict) give the bytes of cantools' encode of the signals."""
    cmd, top = cf.command_frame(node, f1, f2, step, alive, enable), cf.FORCE_MAX
    g1, g2 = (min(max(f, -top), top) for f in (f1, f2))
    values = {"F1": g1, "F2": g2, "Step": step % 65536, "Alive": alive % 16, "Enable": int(enable), "Checksum": 0}
    message = cf.database().get_message_by_frame_id(cmd.arbitration_id)
    raw = bytearray(message.encode(values, padding=False, strict=False))
    raw[cf.CHECKSUM_BYTE] = cf.crc8_j1850(cmd.arbitration_id.to_bytes(2, "little") + bytes(raw[:7]))
    assert bytes(cmd.data) == bytes(raw) and cmd.arbitration_id == cf.COMMAND_BASE + node
    faults = alive % 256
    status = cf.status_frame(node, f1, f2, step, alive, faults)
    decoded = cf.decode_frame(status)
    assert decoded == DriverStatus(node, cf.decode_frame(cmd).f1, cf.decode_frame(cmd).f2, step % 4096, alive % 16,
                                   Fault(faults))


def test_a_layout_the_codec_cannot_carry_is_refused() -> None:
    db = cantools.database.load_string(
        'VERSION ""\nBU_: A\nBO_ 100 M: 8 A\n SG_ S : 7|16@0+ (1,0) [0|65535] "" A\n', database_format="dbc")
    with pytest.raises(ValueError, match="little-endian"):
        cf.Codec(db.get_message_by_name("M"))


def test_encode_rejects_bad_node_and_nan() -> None:
    for node in (0, 65):
        with pytest.raises(ValueError, match="node"):
            cf.encode_command(WheelCommand(node, 0.0, 0.0, 0, 0, True))
    with pytest.raises(ValueError, match="NaN"):
        cf.encode_command(WheelCommand(1, float("nan"), 0.0, 0, 0, True))
    with pytest.raises(ValueError, match="NaN"):
        cf.encode_status(DriverStatus(1, 0.0, float("nan"), 0, 0))


def good() -> can.Message:
    return cf.encode_command(WheelCommand(4, 2.0, 3.0, 10, 1, True))


def frame_error(msg: can.Message) -> str:
    with pytest.raises(FrameError) as info:
        cf.decode_frame(msg)
    assert isinstance(info.value, ValueError)
    return info.value.kind


def test_decode_errors_by_kind() -> None:
    m = good()
    assert frame_error(can.Message(arbitration_id=0x241, data=m.data, is_extended_id=False)) == "unknown_id"
    assert frame_error(can.Message(arbitration_id=0x200, data=m.data, is_extended_id=False)) == "unknown_id"
    assert frame_error(can.Message(arbitration_id=0x304, data=m.data, is_extended_id=False)) == "unknown_id"
    assert frame_error(can.Message(arbitration_id=0x204, data=m.data[:7], is_extended_id=False)) == "dlc"
    assert frame_error(can.Message(arbitration_id=0x204, data=m.data[:7], dlc=8, is_extended_id=False, check=False)) == "dlc"
    assert frame_error(can.Message(arbitration_id=0x204, data=m.data, is_extended_id=True)) == "frame_type"
    assert frame_error(can.Message(arbitration_id=0x204, is_remote_frame=True, dlc=8, is_extended_id=False)) == "frame_type"
    assert frame_error(can.Message(arbitration_id=0x204, is_error_frame=True, is_extended_id=False)) == "frame_type"
    assert frame_error(can.Message(arbitration_id=0x204, data=m.data, is_fd=True, is_extended_id=False)) == "frame_type"
    for i in range(8):
        bad = bytearray(m.data)
        bad[i] ^= 0x10
        assert frame_error(can.Message(arbitration_id=0x204, data=bad, is_extended_id=False)) == "checksum"
    assert frame_error(can.Message(arbitration_id=0x205, data=m.data, is_extended_id=False)) == "checksum"


def test_node_of_follows_the_id_scheme() -> None:
    assert cf.node_of(0x201) == ("command", 1) and cf.node_of(0x240) == ("command", 64)
    assert cf.node_of(0x181) == ("status", 1) and cf.node_of(0x1C0) == ("status", 64)
    for fid in (0x180, 0x200, 0x1C1, 0x241, 0x281, 0x201 + 0x800, -1):
        with pytest.raises(FrameError, match="unknown_id"):
            cf.node_of(fid)


@settings(max_examples=1500, deadline=None)
@given(
    fid=st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x181, 0x1C0, 0x201, 0x240]), st.integers(0, 0x1FFFFFFF)),
    dlc=st.integers(0, 8),
    data=st.binary(min_size=0, max_size=8),
    extended=st.booleans(),
    remote=st.booleans(),
    fix_crc=st.booleans(),
)
def test_decode_frame_returns_or_raises_frame_error(
    fid: int, dlc: int, data: bytes, extended: bool, remote: bool, fix_crc: bool
) -> None:
    if fix_crc and len(data) == 8:  # let a share of the random frames pass the checksum
        data = data[:7] + bytes([cf.crc8_j1850(fid.to_bytes(4, "little")[:2] + data[:7])])
    msg = can.Message(arbitration_id=fid, data=data, dlc=dlc, is_extended_id=extended, is_remote_frame=remote, check=False)
    try:
        out = cf.decode_frame(msg)
    except FrameError as e:
        assert e.kind in {"unknown_id", "dlc", "checksum", "frame_type"}
    else:
        assert isinstance(out, (WheelCommand, DriverStatus))
        assert cf.decode_frame(cf.encode_command(out) if isinstance(out, WheelCommand) else cf.encode_status(out)) == out


def test_frame_bits_counts_every_field() -> None:
    assert cf.frame_bits() == (111, 135)  # 108 + 3 IFS; + floor((98 - 1) / 4) stuff bits
    assert cf.frame_bits(8, extended=True) == (131, 160)
    assert cf.frame_bits(0) == (47, 55)
    with pytest.raises(ValueError):
        cf.frame_bits(9)


def test_bus_load_of_a_500k_bus() -> None:
    best, worst = cf.bus_load(1000.0, 500_000)
    assert (best, worst) == (0.222, 0.27)
    frames_best, frames_worst = 1.0 / np.array(cf.bus_load(1.0, 500_000))
    assert 4400 < frames_best < 4600 and 3600 < frames_worst < 3800
    assert cf.bus_load(1.0, 1_000_000) == pytest.approx((111e-6, 135e-6))


def test_describe_frame_names_and_decodes_for_recordings() -> None:
    msg = cf.encode_status(DriverStatus(5, 1.5, -2.0, 17, 3, Fault.CLIPPED))
    name, signals = cf.describe_frame(msg)
    assert name == "DriverStatus_5" and signals["F1Applied"] == 1.5 and signals["Clipped"] == 1.0
    assert signals["Watchdog"] == 0.0 and all(isinstance(v, float) for v in signals.values())
    bad = bytearray(msg.data)
    bad[7] ^= 0xFF
    assert cf.describe_frame(can.Message(arbitration_id=0x185, data=bad, is_extended_id=False))[0] == "DriverStatus_5"
    assert cf.describe_frame(can.Message(arbitration_id=0x7FF, data=msg.data, is_extended_id=False)) == ("", {})
    assert cf.describe_frame(can.Message(arbitration_id=0x185, data=msg.data[:4], is_extended_id=False)) == ("", {})


def test_an_overloaded_channel_says_so_once_for_plant_and_report() -> None:
    from formation.bus.schemas import ChannelLoad

    ok = ChannelLoad(channel="can0", transport="zenoh", bitrate=500_000, frames=1, frames_per_s=3479.0,
                     load_min=0.77, load_max=0.94)
    assert ok.overload() is None
    full = ChannelLoad(channel="can0", transport="zenoh", bitrate=500_000, frames=1, frames_per_s=7000.0,
                       load_min=1.55, load_max=1.89)
    assert full.overload() == ("CAN can0 carried 7000 frames/s = 155%-189% of a 500 kbit/s bus: this configuration "
                               "cannot fit on one classic CAN channel (use one channel per robot or a faster bus)")
