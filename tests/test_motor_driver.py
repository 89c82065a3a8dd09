"""The motor drivers on the CAN bus: every check on a WheelCommand, the watchdog, the status they send."""

from __future__ import annotations

import can
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from formation.bus import can_frames as cf
from formation.bus.can_frames import DriverStatus, Fault, WheelCommand
from formation.plant import motor
from formation.plant.motor import DriverBank


def frame(node: int = 1, f1: float = 1.0, f2: float = -1.0, step: int = 0, alive: int = 0, enable: bool = True) -> can.Message:
    return cf.encode_command(WheelCommand(node, f1, f2, step, alive, enable))


def bank(n: int = 3, limit: float = 20.0) -> DriverBank:
    return DriverBank(n, np.full(n, limit), watchdog=0.05)


def test_valid_command_is_applied_quantized_and_clipped() -> None:
    b = bank(limit=10.0)
    assert b.accept(frame(2, 1.23456, -30.0), now=0.0) == WheelCommand(2, 1.235, -30.0, 0, 0, True)
    f1, f2, faults = b.applied(0.01)
    assert f1.tolist() == [0.0, 1.235, 0.0] and f2.tolist() == [0.0, -10.0, 0.0]
    assert faults.tolist() == [Fault.WATCHDOG, Fault.CLIPPED, Fault.WATCHDOG]


def test_applied_equals_the_single_process_path_bit_for_bit() -> None:
    rng = np.random.default_rng(1)
    n = 16
    f1, f2, limit = rng.uniform(-25, 25, n), rng.uniform(-25, 25, n), rng.uniform(5, 20, n)
    b = DriverBank(n, limit)
    for i in range(n):
        b.accept(frame(i + 1, f1[i], f2[i]), now=0.0)
    g1, g2, _ = b.applied(0.0)
    e1, e2 = motor.apply(cf.quantize_force(f1), cf.quantize_force(f2), limit)
    assert g1.tobytes() == e1.tobytes() and g2.tobytes() == e2.tobytes()


def test_watchdog_zeroes_the_force_and_resynchronizes() -> None:
    b = DriverBank(3, np.full(3, 20.0), watchdog=0.25)  # binary-exact times for the boundary
    b.accept(frame(1, 5.0, 5.0, step=100, alive=7), now=1.0)
    f1, _, faults = b.applied(1.25)
    assert f1[0] == 5.0 and faults[0] == 0
    f1, f2, faults = b.applied(1.2501)
    assert (f1[0], f2[0], faults[0]) == (0.0, 0.0, Fault.WATCHDOG)
    assert b.accept(frame(1, 4.0, 4.0, step=3, alive=7), now=1.5) is not None  # repeat and older Step, but resync
    assert b.applied(1.5)[0][0] == 4.0
    assert b.accept(frame(1, 4.0, 4.0, step=4, alive=8), now=1.51) is not None
    assert bank().watchdog == 0.05 and DriverBank(2, np.array([1.0, 2.0])).watchdog == 0.05


def test_disabled_command_applies_zero() -> None:
    b = bank()
    b.accept(frame(3, 5.0, 5.0, enable=False), now=0.0)
    f1, f2, faults = b.applied(0.0)
    assert (f1[2], f2[2], faults[2]) == (0.0, 0.0, Fault.DISABLED)


def test_alive_counter_checks() -> None:
    b = bank()
    assert b.accept(frame(1, alive=14, step=1), 0.0) is not None
    assert b.accept(frame(1, alive=15, step=2), 0.01) is not None
    assert b.accept(frame(1, alive=15, step=3), 0.02) is None
    assert b.counts["alive_repeat"] == 1
    assert b.accept(frame(1, alive=2, step=4), 0.03) is not None  # 15 -> 2: two lost, accepted
    assert b.counts["alive_skip"] == 1
    assert b.accept(frame(1, alive=6, step=5), 0.04) is None  # delta 4
    assert b.counts["alive_jump"] == 1
    assert b.accept(frame(1, alive=7, step=6), 0.05) is not None  # the reference followed the jump
    assert b.accept(frame(1, alive=9, step=7), 0.06) is not None  # one lost
    assert b.robot_counts[0] == {"alive_repeat": 1, "alive_skip": 2, "alive_jump": 1}
    assert b.applied(0.06)[2][0] == Fault.ALIVE_ERROR | Fault.ALIVE_SKIP


def test_a_held_robot_keeps_its_answer_to_the_step_and_only_counts_alive() -> None:
    """Lockstep: the safe-stop frames an agent sends for the step it answered while the plant waits change nothing."""
    b = bank()
    assert b.accept(frame(2, 3.0, -2.0, step=40, alive=5), now=0.0) is not None
    b.held.add(1)
    for alive in (6, 7, 8, 9, 10):  # more than a jump's worth: the counter must follow them
        assert b.accept(frame(2, 0.0, 0.0, step=40, alive=alive, enable=False), now=0.001) is None
    f1, f2, faults = b.applied(0.001)
    assert (f1[1], f2[1], faults[1]) == (3.0, -2.0, 0) and not b.counts
    b.held.clear()
    assert b.accept(frame(2, 1.0, 1.0, step=41, alive=11), now=0.002) is not None and not b.counts
    assert b.accept(frame(2, 0.0, 0.0, step=41, alive=12, enable=False), now=0.003) is not None  # not held
    assert b.applied(0.003)[2][1] == Fault.DISABLED


def test_stale_step_is_rejected_mod_65536() -> None:
    b = bank()
    b.accept(frame(2, step=65535, alive=0), 0.0)
    assert b.accept(frame(2, f1=2.0, step=0, alive=1), 0.01) is not None  # wrapped, newer
    assert b.accept(frame(2, f1=3.0, step=65534, alive=2), 0.02) is None
    assert b.accept(frame(2, f1=4.0, step=0, alive=3), 0.03) is not None  # the same step again is not older
    assert b.counts == {"stale": 1} and b.robot_counts[1] == {"stale": 1}
    f1, _, faults = b.applied(0.03)
    assert f1[1] == 4.0 and faults[1] == Fault.STALE_COMMAND


def test_bad_frames_are_counted_by_kind_and_robot_and_never_raise() -> None:
    b = bank(n=2)
    good = frame(2, alive=0)
    corrupt = bytearray(good.data)
    corrupt[0] ^= 1
    frames = [
        can.Message(arbitration_id=0x202, data=corrupt, is_extended_id=False),
        can.Message(arbitration_id=0x202, data=good.data[:6], is_extended_id=False),
        can.Message(arbitration_id=0x202, data=good.data, is_extended_id=True),
        can.Message(arbitration_id=0x202, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x241, data=good.data, is_extended_id=False),
        frame(3),  # a robot this bank does not drive
        cf.encode_status(DriverStatus(1, 0.0, 0.0, 0, 0)),
    ]
    assert all(b.accept(m, 0.0) is None for m in frames)
    assert b.counts == {k: 1 for k in ("checksum", "dlc", "frame_type", "unknown_id", "node", "not_command")} | {
        "frame_type": 2
    }
    assert b.robot_counts == [{}, {"checksum": 1, "dlc": 1, "frame_type": 1}]
    assert b.applied(0.0)[2].tolist() == [Fault.WATCHDOG, Fault.WATCHDOG | Fault.CHECKSUM_ERROR | Fault.DLC_ERROR]


def test_status_frames_report_and_clear_the_error_flags() -> None:
    b = bank(n=2, limit=10.0)
    b.accept(frame(1, 12.0, -3.0, step=5000, alive=1), 0.0)
    b.accept(frame(1, 12.0, -3.0, step=5001, alive=1), 0.001)
    frames = b.status_frames(b.snapshot(0.002), step=33)
    assert [m.arbitration_id for m in frames] == [0x181, 0x182]
    s1, s2 = (cf.decode_frame(m) for m in frames)
    assert s1 == DriverStatus(1, 10.0, -3.0, 5000 % 4096, 1, Fault.CLIPPED | Fault.ALIVE_ERROR)
    assert s2 == DriverStatus(2, 0.0, 0.0, 0, 1, Fault.WATCHDOG)
    again = cf.decode_frame(b.status_frames(b.snapshot(0.003), step=34)[0])
    assert isinstance(again, DriverStatus) and (again.faults, again.alive) == (Fault.CLIPPED, 2)


def test_apply_is_unchanged() -> None:
    f1, f2 = motor.apply(np.array([0.12345, 99.0]), np.array([-0.00049, -99.0]), np.array([20.0, 20.0]))
    assert f1.tolist() == [0.12345, 20.0] and f2.tolist() == [-0.00049, -20.0]


valid_frames = st.builds(
    frame,
    node=st.integers(1, 4),
    f1=st.floats(-40, 40),
    step=st.integers(0, 70_000),
    alive=st.integers(0, 15),
    enable=st.booleans(),
)
raw_frames = st.builds(
    lambda fid, dlc, data, remote: can.Message(
        arbitration_id=fid, data=data, dlc=dlc, is_remote_frame=remote, is_extended_id=False, check=False
    ),
    st.integers(0, 0x7FF),
    st.integers(0, 8),
    st.binary(max_size=8),
    st.booleans(),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.one_of(valid_frames, raw_frames), st.floats(0, 1)), max_size=30))
def test_accept_never_raises(frames: list[tuple[can.Message, float]]) -> None:
    b = bank()
    accepted = sum(b.accept(m, now) is not None for m, now in sorted(frames, key=lambda x: x[1]))
    f1, f2, faults = b.applied(1.0)
    assert sum(b.counts.values()) - b.counts["alive_skip"] == len(frames) - accepted
    assert (np.abs(f1) <= 20.0).all() and (np.abs(f2) <= 20.0).all() and ((0 <= faults) & (faults < 256)).all()


def test_last_step_and_rejected_counts() -> None:
    b = bank(n=2)
    assert b.last_step(0) is None
    b.accept(frame(1, step=70_000, alive=1), 0.0)
    b.accept(frame(1, step=70_002, alive=3), 0.01)
    b.accept(frame(1, step=70_003, alive=3), 0.02)
    assert b.last_step(0) == 70_002 % 65536 and b.last_step(1) is None
    assert b.rejected_counts() == {"alive_repeat": 1} and b.counts["alive_skip"] == 1


def _applied_reference(b: DriverBank, now: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DriverBank.applied as numpy calls (as it was written before plant.kernel.drivers_apply)."""
    fresh = now - b.received <= b.watchdog
    on = fresh & b.enable
    live = np.where(on, np.stack([b.f1, b.f2]), 0.0)
    f1, f2 = motor.apply(live[0], live[1], b.force_limit)
    beyond = (np.abs(b.f1) > b.force_limit) | (np.abs(b.f2) > b.force_limit)
    code = fresh.astype(int) + 2 * b.enable.astype(int) + 4 * beyond.astype(int)
    return f1, f2, b.events | motor._FAULT_CODES[code]


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 9).flatmap(lambda n: st.tuples(
    st.lists(st.floats(-40.0, 40.0), min_size=2 * n, max_size=2 * n),
    st.lists(st.sampled_from([-np.inf, 0.0, 0.95, 0.999, 1.0, 1.05]), min_size=n, max_size=n),
    st.lists(st.booleans(), min_size=n, max_size=n),
    st.lists(st.integers(0, 255), min_size=n, max_size=n),
    st.lists(st.floats(0.5, 30.0), min_size=n, max_size=n))), st.sampled_from([0.0, 0.05, 1.0]))
def test_applied_equals_its_numpy_reference(drivers, watchdog: float) -> None:
    """The kernel's forces and Fault bits are the numpy formulation's, bit for bit: stale, disabled, beyond the limit."""
    forces, received, enable, events, limit = drivers
    n = len(received)
    b = DriverBank(n, np.array(limit), watchdog=watchdog)
    b.f1[:], b.f2[:] = forces[:n], forces[n:]
    b.received[:], b.enable[:], b.events[:] = received, enable, events
    got, want = b.applied(1.0), _applied_reference(b, 1.0)
    for g, w in zip(got, want):
        assert g.dtype == w.dtype and g.tobytes() == w.tobytes()
