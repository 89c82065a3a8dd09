"""A hostile CAN node: the Zenoh transport behaves like a bus of its bitrate, and every lost frame is counted.

In process, over a real Zenoh router on loopback: the emulated wire's arbitration and
overload, a flood from a node that ignores the bus, a paced sender's burst. Distributed
(formation run): a second real ZenohCanBus on the run's router floods 50,000 frames on a
high id and 50,000 on random higher ids with valid checksums while a lockstep run goes on,
and every DriverStatus of a realtime run equals plant/truth for its step.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from formation.bus import schemas
from formation.bus.can_frames import (BAUDRATE, COMMAND_BASE, STATUS_BASE, Fault, WheelCommand, decode_frame,
                                       encode_command, frame_bits, quantize_force)
from formation.bus.recording import Recording
from formation.bus.keys import Keys
from formation.bus.session import client_options, open_session
from formation.bus.zenoh_can import RX_BACKLOG, RX_LAG, TX_BACKLOG, Wire, ZenohCanBus, arbitration_key, encode_frame
from formation.plant.motor import DriverBank
from formation.tools.cli import main
from formation.tools.logs.info import recording_info
from formation.tools.logs.report import analyse, notes
from formation.tools.logs.timeseries import load_series

from conftest import SCENARIOS

FRAME_S = frame_bits(8)[0] / BAUDRATE  # the least an 8-byte standard frame takes at 500 kbit/s
BACKLOG_FRAMES = int(RX_BACKLOG / FRAME_S) + 2  # what may wait on the wire, plus the one on it


@pytest.fixture
def run_id() -> str:
    return "t-" + uuid.uuid4().hex[:8]


@pytest.fixture
def make_bus(endpoint: str, run_id: str) -> Iterator[Callable[..., ZenohCanBus]]:
    buses: list[ZenohCanBus] = []

    def make(**kwargs: object) -> ZenohCanBus:
        bus = ZenohCanBus("can0", run=run_id, zenoh_options=client_options(endpoint), **kwargs)  # type: ignore[arg-type]
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


def frame(can_id: int, i: int = 0) -> can.Message:
    return can.Message(arbitration_id=can_id, data=i.to_bytes(8, "little"), is_extended_id=False)


def sync(tx: ZenohCanBus, rx: ZenohCanBus) -> None:
    """Send until rx hears tx (subscriptions travel asynchronously), then empty rx."""
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        tx.send(frame(0x7FF))
        if rx.recv(0.05) is not None:
            while rx.recv(0.2) is not None:
                pass
            return
    raise AssertionError("no frame got through")


def collect(rx: ZenohCanBus, until: Callable[[], bool], quiet: float = 0.5) -> list[tuple[float, can.Message]]:
    """(monotonic receive time, frame) of everything rx gets until ``until()`` and then ``quiet`` s of silence."""
    got = []
    while True:
        msg = rx.recv(quiet)
        if msg is None and until():
            return got
        if msg is not None:
            got.append((time.monotonic(), msg))


# ---- the wire, without Zenoh ---------------------------------------------------------------


def test_the_wire_lets_the_lowest_id_go_next_and_drops_the_highest_on_overload() -> None:
    wire, out = Wire(backlog=3 * FRAME_S + 1e-9), deque()
    key = {i: arbitration_key(i, False, False) for i in (0x100, 0x201, 0x7FF)}
    flooder, agent, other = 1, 2, 3  # sender ids
    wire.offer(key[0x7FF], FRAME_S, 0.0, ("a",), out, flooder)  # idle wire: on it at once
    for name in "bcd":
        wire.offer(key[0x7FF], FRAME_S, 1e-6, (name,), out, flooder)  # wait: the wire is busy
    wire.offer(key[0x7FF], FRAME_S, 2e-6, ("e",), out, flooder)  # a fourth would wait too long: dropped at once
    wire.offer(key[0x201], FRAME_S, 3e-6, ("cmd",), out, agent)  # wins over every 0x7FF waiting; the last goes
    wire.offer(key[0x100], FRAME_S, 4e-6, ("low",), out, other)
    assert [item for _, (item,) in out] == ["a"] and wire.overload == 3
    wire.advance(10.0, out)
    assert [item for _, (item,) in out] == ["a", "low", "cmd", "b"]
    starts = [t for t, _ in out]
    assert np.allclose(np.diff(starts), FRAME_S), "back to back, one frame time each"
    # One node's frames keep their order (one transmit queue): its 0x100 waits behind its 0x7FF.
    wire, out = Wire(), deque()
    wire.offer(key[0x201], FRAME_S, 0.0, ("busy",), out, agent)
    wire.offer(key[0x7FF], FRAME_S, 1e-6, ("first",), out, flooder)
    wire.offer(key[0x100], FRAME_S, 2e-6, ("second",), out, flooder)
    wire.offer(key[0x201], FRAME_S, 3e-6, ("cmd",), out, agent)
    wire.advance(10.0, out)
    assert [item for _, (item,) in out] == ["busy", "cmd", "first", "second"]
    # Standard beats extended of the same base id, data beats remote.
    assert arbitration_key(0x123, False, False) < arbitration_key(0x123, False, True) \
        < arbitration_key(0x123 << 18, True, False) < arbitration_key((0x123 << 18) + 1, True, False) \
        < arbitration_key(0x124, False, False)


# ---- over Zenoh ------------------------------------------------------------------------------


def test_a_flood_gets_no_more_than_the_bus_carries_and_every_frame_is_counted(
        make_bus: Callable[..., ZenohCanBus]) -> None:
    flooder, rx = make_bus(paced=False, receive=False), make_bus()
    probe = make_bus()
    sync(probe, rx)
    n = 20_000
    t0 = time.monotonic()
    for i in range(n):
        flooder.send(frame(0x7FF, i))
    sent = time.monotonic()
    got = collect(rx, lambda: rx.received + rx.dropped >= n)
    assert flooder.sent == n
    assert len(got) + rx.dropped_overload + rx.dropped_queue_full == n, "every frame delivered or counted"
    span = got[-1][0] - t0
    assert len(got) <= span / FRAME_S + BACKLOG_FRAMES, (len(got), span)
    assert rx.dropped_overload > 0 and rx.malformed == 0
    print(f"\nflood: {n} frames sent in {sent - t0:.3f} s, {len(got)} delivered over {span:.3f} s "
          f"(the bus carries {span / FRAME_S:.0f}), {rx.dropped_overload} dropped as overload")


@pytest.mark.parametrize("flood_id, lost", [(0x7FF, False), (0x100, True)])
def test_arbitration_a_higher_id_flood_cannot_displace_a_command(
        make_bus: Callable[..., ZenohCanBus], flood_id: int, lost: bool) -> None:
    """WheelCommands at 200 Hz during a flood: all delivered if the flood's id is higher; lost and counted if lower."""
    flooder, agent, rx = make_bus(paced=False, receive=False), make_bus(), make_bus()
    sync(agent, rx)
    done = threading.Event()

    def flood() -> None:
        for i in range(30_000):
            flooder.send(frame(flood_id, i))
        done.set()

    thread = threading.Thread(target=flood)
    thread.start()
    commands = 0
    while not done.is_set():
        agent.send(frame(COMMAND_BASE + 1, commands))
        commands += 1
        time.sleep(0.005)
    thread.join()
    got = collect(rx, lambda: rx.received + rx.dropped >= 30_000 + commands)
    ids = Counter(m.arbitration_id for _, m in got)
    assert ids[COMMAND_BASE + 1] + ids[flood_id] + rx.dropped == 30_000 + commands
    if lost:
        assert ids[COMMAND_BASE + 1] < commands, "a lower id wins the bus, as on a real one"
    else:
        assert ids[COMMAND_BASE + 1] == commands, f"{commands - ids[COMMAND_BASE + 1]} commands displaced"
    assert rx.dropped_overload > 0


def test_a_paced_sender_loses_nothing_and_keeps_to_the_bitrate(make_bus: Callable[..., ZenohCanBus]) -> None:
    tx, rx = make_bus(), make_bus()
    sync(tx, rx)
    n = 2000
    t0 = time.monotonic()
    for i in range(n):
        tx.send(frame(0x123, i))
    took = time.monotonic() - t0
    got = collect(rx, lambda: rx.received >= n, quiet=0.3)
    assert [int.from_bytes(m.data, "little") for _, m in got] == list(range(n))
    assert rx.dropped == 0
    assert took >= n * FRAME_S - TX_BACKLOG - 0.005, f"{n} frames in {took:.3f} s: faster than the bus"


def test_a_full_wire_refuses_a_send_with_a_timeout(make_bus: Callable[..., ZenohCanBus]) -> None:
    tx = make_bus(receive=False)
    with pytest.raises(can.CanOperationError, match="transmit buffer full"):
        for i in range(100 * int(TX_BACKLOG / FRAME_S)):  # Python sends far faster than the wire drains
            tx.send(frame(0x123, i), timeout=0.0)
    assert tx.send_failed == 1 and tx.sent >= TX_BACKLOG / FRAME_S


@pytest.mark.parametrize("stamp", [float("nan"), float("inf"), -float("inf"), 0.0, 1e300])
def test_a_lying_send_time_is_clamped_and_the_frame_still_counts(
        endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus], stamp: float) -> None:
    rx, probe = make_bus(), make_bus()
    sync(probe, rx)
    session = open_session(client_options(endpoint))
    try:
        session.put(Keys(run_id).can("can0") + "/123", encode_frame(frame(0x123, 7), sender=99, timestamp=stamp))
        got = rx.recv(5.0)
    finally:
        session.close()
    assert got is not None and got.arbitration_id == 0x123 and int.from_bytes(got.data, "little") == 7
    assert 0.0 <= rx.lag_max <= RX_LAG and rx.dropped == 0 and rx.malformed == 0
    probe.send(frame(0x124))
    assert rx.recv(5.0) is not None, "the bus goes on"


# ---- a flood against a live run --------------------------------------------------------------

# A second node on the run's router: 50,000 frames on 0x7FF as fast as it can, then 50,000 on random
# ids above the run's WheelCommands with a valid checksum; prints one JSON line per phase.
FLOODER = textwrap.dedent(
    """
    import json, random, sys, time, can
    from formation.bus.can_frames import crc8_j1850
    from formation.bus.keys import Keys
    from formation.bus.session import client_options, open_session
    from formation.bus.zenoh_can import ZenohCanBus
    endpoint, run, n, low = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4], 16)
    rng = random.Random(7)
    ids = [rng.randrange(low, 0x800) for _ in range(256)]
    bus = ZenohCanBus("can0", run=run, zenoh_options=client_options(endpoint), paced=False, receive=False)
    try:
        for phase in ("high", "random"):
            frames = []
            for i in range(n):
                fid = 0x7FF if phase == "high" else ids[i % len(ids)]
                data = bytes(rng.randrange(256) for _ in range(7))
                frames.append(can.Message(arbitration_id=fid, is_extended_id=False,
                                          data=data + bytes([crc8_j1850(fid.to_bytes(2, "little") + data)])))
            t0 = time.time()
            for f in frames:
                bus.send(f)
            print(json.dumps({"phase": phase, "sent": n, "start": t0, "end": time.time()}), flush=True)
    finally:
        bus.shutdown()
    """
)


def _steps_per_s(truth_ns: np.ndarray, start: float, end: float) -> float:
    inside = truth_ns[(truth_ns >= start * 1e9) & (truth_ns <= end * 1e9)]
    return (len(inside) - 1) / ((inside[-1] - inside[0]) / 1e9) if len(inside) > 2 else 0.0


@pytest.mark.distributed
def test_a_flood_from_another_node_during_a_lockstep_run(tmp_path: Path) -> None:
    from formation.bus.scenario import read_scenario
    from formation.tools.launch.launcher import Launcher

    # Long enough that the flood (started at step 100) has reached the recorder well before the end: frames still
    # queued in Zenoh when the plant's router closes are lost uncounted (docs/can.md, Limits).
    path, sets = SCENARIOS / "formation.toml", ["duration=8"]
    sc, _ = read_scenario(path, sets)
    launcher = Launcher(path, sc, sets, tmp_path / "run", mode="lockstep", can="zenoh:can0")
    flooder: list[subprocess.Popen[str]] = []

    def on_status(st: schemas.PlantStatus) -> None:
        if st.state == "running" and st.step >= 100 and not flooder:
            flooder.append(subprocess.Popen(
                [sys.executable, "-c", FLOODER, launcher.endpoint, launcher.run_id, "50000",
                 f"{COMMAND_BASE + sc.n + 1:x}"], stdout=subprocess.PIPE, text=True))

    launcher.start()
    try:
        launcher.supervise(on_status)
    finally:
        launcher.stop_all()
        if flooder and flooder[0].poll() is None:
            flooder[0].kill()
    assert flooder, "the run ended before step 100"
    out, _ = flooder[0].communicate(timeout=60)
    assert flooder[0].returncode == 0
    phases = [json.loads(line) for line in out.splitlines()]
    assert [p["phase"] for p in phases] == ["high", "random"]
    flood_start, flood_end = phases[0]["start"], phases[-1]["end"]

    rec = Recording(tmp_path / "run")
    stats = [r.message for r in rec.messages(["plant/stats"])][0]
    frames = [(r.log_time_ns, r.message) for r in rec.messages(["can/can0"])]
    own = {COMMAND_BASE + i for i in range(1, sc.n + 1)} | {STATUS_BASE + i for i in range(1, sc.n + 1)}
    flood_seen = [t for t, f in frames if f.arbitration_id not in own]
    # No flood frame drove a robot and no command was lost: the run equals formation sim bit for bit.
    assert main(["sim", str(path), "-o", str(tmp_path / "sim"), "-q", "--no-plots", "--set", "duration=8"]) == 0
    a, b = load_series(rec), load_series(Recording(tmp_path / "sim"))
    assert np.array_equal(np.stack([a.x, a.y, a.theta, a.v, a.omega, a.f1, a.f2]),
                          np.stack([b.x, b.y, b.theta, b.v, b.omega, b.f1, b.f2]))
    assert all(r.timeouts == 0 for r in stats.robots) and not stats.rejected
    # The recorder has every step's WheelCommand of every robot: the flood's higher ids never displaced one.
    commands = {(f.arbitration_id, int(f.signals["Step"])) for _, f in frames
                if f.name.startswith("WheelCommand_") and f.arbitration_id in own and f.signals["Enable"] == 1}
    assert commands == {(COMMAND_BASE + i, k) for i in range(1, sc.n + 1) for k in range(sc.steps + 1)}
    # It got no more flood frames than the bus carries, and every other one is counted, per channel ...
    sent = sum(p["sent"] for p in phases)
    span = (max(flood_seen) - min(flood_seen)) / 1e9
    assert len(flood_seen) <= span / FRAME_S + 2 * BACKLOG_FRAMES, (len(flood_seen), span)
    info = recording_info(tmp_path / "run")
    mine = [c for c in info["can"] if c["receiver"] == "recorder"]
    assert len(mine) == 1 and mine[0]["channel"] == "can0"
    assert len(flood_seen) + mine[0]["dropped_overload"] + mine[0]["dropped_queue_full"] == sent
    assert [c["missing"] for c in info["channels"] if c["topic"] == "can/can0"] == [mine[0]["lost"]]
    # ... the plant's own bus (filtered to the WheelCommand ids) saw none of it and lost nothing ...
    plant = [c for c in info["can"] if c["receiver"] == "plant"]
    assert len(plant) == 1 and plant[0]["lost"] == 0 and plant[0]["malformed"] == 0
    # ... and the report shows both views and says what was lost.
    report = analyse(tmp_path / "run").report
    assert report.runtime is not None and [c.receiver for c in report.runtime.can] == ["plant", "recorder"]
    assert any("(recorder)" in n and f"{mine[0]['dropped_overload']} frames dropped as bus overload" in n
               for n in notes(report))
    truth_ns = np.array([r.log_time_ns for r in rec.messages(["plant/truth"])])
    before = _steps_per_s(truth_ns, flood_start - 1.0, flood_start)
    during = _steps_per_s(truth_ns, flood_start, flood_end)
    took = ", ".join(f"{p['phase']} {p['end'] - p['start']:.2f} s" for p in phases)
    print(f"\nflood of {sent} frames in {flood_end - flood_start:.2f} s ({took}): lockstep "
          f"{before:.0f} steps/s before, {during:.0f} during; recorder got {len(flood_seen)} flood frames over "
          f"{span:.2f} s (the bus carries {span / FRAME_S:.0f}), dropped {mine[0]['dropped_overload']} "
          f"as overload, {mine[0]['dropped_queue_full']} with its queue full")
    assert during >= 0.25 * before, "the plant kept stepping through the flood"


# ---- DriverStatus agrees with plant/truth -----------------------------------------------------


def test_a_status_reports_the_snapshot_its_truth_was_made_from() -> None:
    """A command (and an error) that arrive between the truth and the status frames go into the next status."""
    bank = DriverBank(2, np.full(2, 20.0), watchdog=0.05)
    bank.accept(encode_command(WheelCommand(1, 1.0, -1.0, 7, 0)), now=0.0)
    snap = bank.snapshot(0.001)  # what the truth of the step is made from
    bank.accept(encode_command(WheelCommand(1, 5.0, -5.0, 8, 1)), now=0.002)
    bad = encode_command(WheelCommand(2, 1.0, 1.0, 8, 0))
    bad.data[0] ^= 1
    bank.accept(bad, now=0.002)
    first = [decode_frame(f) for f in bank.status_frames(snap, step=3)]
    assert (first[0].f1, first[0].f2, first[0].step, first[0].alive) == (1.0, -1.0, 7, 3)
    assert first[1].faults == Fault.WATCHDOG, "the checksum error came after the snapshot"
    second = [decode_frame(f) for f in bank.status_frames(bank.snapshot(0.003), step=4)]
    assert (second[0].f1, second[0].f2, second[0].step) == (5.0, -5.0, 8)
    assert second[1].faults == Fault.WATCHDOG | Fault.CHECKSUM_ERROR


@pytest.mark.distributed
def test_every_driver_status_equals_the_truth_of_its_step_in_realtime(tmp_path: Path) -> None:
    assert main(["run", str(SCENARIOS / "formation.toml"), "-o", str(tmp_path), "-q", "--no-plots",
                 "--mode", "realtime", "--set", "duration=3"]) == 0
    rec = Recording(tmp_path)
    truth = sorted((r.message for r in rec.messages(["plant/truth"])), key=lambda m: m.step)
    assert [m.step for m in truth] == list(range(rec.scenario.steps + 1))
    status: dict[int, list[schemas.CanFrame]] = {}
    for r in rec.messages(["can/can0"]):
        if r.message.name.startswith("DriverStatus_"):
            status.setdefault(r.message.arbitration_id - STATUS_BASE, []).append(r.message)
    differ = 0
    for robot, frames in sorted(status.items()):
        assert len(frames) == len(truth), f"robot {robot}: one DriverStatus per step"
        for m, f in zip(truth, frames):
            assert f.signals["Alive"] == m.step % 16, "in step order"
            want = quantize_force([m.f1[robot - 1], m.f2[robot - 1]])
            differ += (f.signals["F1Applied"], f.signals["F2Applied"]) != tuple(want)
    assert differ == 0, f"{differ} of {sum(map(len, status.values()))} DriverStatus frames differ from plant/truth"


def test_a_reader_waiting_in_recv_gets_a_burst_at_the_wire_s_pace(make_bus: Callable[..., ZenohCanBus]) -> None:
    """Frames that arrive while the wire is busy wait their turn, and a reader blocked in recv wakes for it.

    Five back-to-back frames (five agents' commands of one step) take 1.1 ms of wire time; the
    reader must not sleep to the end of its recv timeout for the ones that waited (a lockstep
    run was 3x slower so).
    """
    tx, rx = make_bus(), make_bus()
    sync(tx, rx)
    took = []
    for _ in range(20):
        t0 = time.monotonic()
        for i in range(5):
            tx.send(frame(0x201 + i, i))
        got = [rx.recv(0.5) for _ in range(5)]
        took.append(time.monotonic() - t0)
        assert all(m is not None for m in got)
    assert sorted(took)[-3] < 0.1, took  # wire time plus Zenoh, not a recv timeout (0.5 s)
