"""The Zenoh CAN transport over real Zenoh sessions (a loopback router on a free port), and the bus factory.

Every session goes through formation.bus.session (no multicast scouting, no gossip,
explicit 127.0.0.1 endpoints). Other processes are started with subprocess, never forked.
"""

from __future__ import annotations

import importlib.metadata
import statistics
import subprocess
import sys
import textwrap
import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from formation.bus.can_bus import open_can_bus, parse_can_spec, socketcan_available
from formation.bus.keys import Keys
from formation.bus.session import client_options, open_session
from formation.bus.zenoh_can import HEADER, ZenohCanBus, decode_frame, encode_frame

PROBE = 0x7FF  # std id the sync handshake uses
GO = 0x7FD  # tells a "blast" child to start sending
STOP = 0x7FE  # tells a child to shut down and exit

# A bus in another process. "echo": send back every frame received until STOP.
# "blast N": echo probes until GO, then send N 8-byte frames (data = index), then wait for STOP.
CHILD = textwrap.dedent(
    """
    import sys, can
    from formation.bus.session import client_options
    from formation.bus.zenoh_can import ZenohCanBus
    mode, endpoint, run = sys.argv[1:4]
    bus = ZenohCanBus("can0", run=run, zenoh_options=client_options(endpoint))
    try:
        while True:
            msg = bus.recv(20.0)
            if msg is None or msg.arbitration_id == STOP:
                break
            if mode == "blast" and msg.arbitration_id == GO:
                for i in range(int(sys.argv[4])):
                    bus.send(can.Message(arbitration_id=0x100, data=i.to_bytes(8, "little"), is_extended_id=False))
            else:
                bus.send(msg)
    finally:
        bus.shutdown()
    """
).replace("STOP", str(STOP)).replace("GO", str(GO))


@pytest.fixture
def run_id() -> str:
    return "t-" + uuid.uuid4().hex[:8]


@pytest.fixture
def make_bus(endpoint: str, run_id: str) -> Iterator[Callable[..., ZenohCanBus]]:
    """Buses that are clients of the test router; all shut down at teardown."""
    buses: list[ZenohCanBus] = []

    def make(channel: str = "can0", **kwargs: object) -> ZenohCanBus:
        kwargs.setdefault("run", run_id)
        if "session" not in kwargs:
            kwargs.setdefault("zenoh_options", client_options(endpoint))
        bus = ZenohCanBus(channel, **kwargs)  # type: ignore[arg-type]
        buses.append(bus)
        return bus

    yield make
    for bus in buses:
        bus.shutdown()


def frame(arbitration_id: int, data: bytes = b"", **kwargs: object) -> can.Message:
    kwargs.setdefault("is_extended_id", False)
    return can.Message(arbitration_id=arbitration_id, data=data, **kwargs)  # type: ignore[arg-type]


def drain(bus: can.BusABC, quiet: float = 0.2) -> None:
    while bus.recv(quiet) is not None:
        pass


def sync(tx: can.BusABC, rx: can.BusABC, timeout: float = 15.0) -> None:
    """Probe until rx hears tx (subscriptions travel asynchronously), then empty rx's queue."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        tx.send(frame(PROBE, b"sync"))
        msg = rx.recv(0.05)
        if msg is not None and msg.arbitration_id == PROBE:
            drain(rx)
            return
    raise AssertionError(f"{rx} never heard {tx}")


def same_frame(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.dlc, bytes(a.data)) == (
        b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.dlc, bytes(b.data)
    )


KINDS = [
    frame(0x123, b"\x01\x02\x03\x04\x05\x06\x07\x08"),
    frame(0x7FF, b""),
    frame(0x1FFF_FFFF, b"\xff\x00", is_extended_id=True),
    frame(0x10, is_remote_frame=True, dlc=8),
    frame(0x4, b"\x00" * 8, is_extended_id=True, is_error_frame=True),
]


# ---- wire format ---------------------------------------------------------------------------


@pytest.mark.parametrize("msg", KINDS)
def test_wire_round_trip(msg: can.Message) -> None:
    payload = encode_frame(msg, sender=0xDEADBEEF, timestamp=12.5)
    assert len(payload) == HEADER.size + (0 if msg.is_remote_frame else msg.dlc)
    flags, dlc, can_id, sender, sent, data = decode_frame(payload)
    assert (can_id, dlc, data, sender, sent) == (msg.arbitration_id, msg.dlc, bytes(msg.data), 0xDEADBEEF, 12.5)
    assert bool(flags & 1) == msg.is_extended_id and bool(flags & 2) == msg.is_remote_frame


@pytest.mark.parametrize(
    "msg",
    [
        frame(1, b"x", is_fd=True),
        frame(0x800, b"x"),
        frame(0x2000_0000, b"x", is_extended_id=True),
        frame(1, b"123456789"),
        frame(1, b"1234", dlc=2),
    ],
)
def test_wire_rejects_what_classic_can_cannot_carry(msg: can.Message) -> None:
    with pytest.raises(ValueError):
        encode_frame(msg, sender=1, timestamp=0.0)


@pytest.mark.parametrize(
    "payload",
    [b"", b"\x01" * 10, b"\x02" + encode_frame(KINDS[0], 1, 0.0)[1:], encode_frame(KINDS[0], 1, 0.0)[:-1]],
)
def test_wire_rejects_malformed(payload: bytes) -> None:
    with pytest.raises(ValueError):
        decode_frame(payload)


def test_short_data_is_padded_to_dlc_like_socketcan() -> None:
    *_, data = decode_frame(encode_frame(frame(1, b"\x05", dlc=3), 1, 0.0))
    assert data == b"\x05\x00\x00"


# ---- over Zenoh ----------------------------------------------------------------------------


def test_frames_arrive_identical(make_bus: Callable[..., ZenohCanBus]) -> None:
    a, b = make_bus(), make_bus()
    sync(a, b)
    before = time.time()
    for msg in KINDS:
        a.send(msg)
        got = b.recv(5.0)
        assert got is not None and same_frame(got, msg), (got, msg)
        assert got.channel == "can0" and got.is_rx and not got.is_fd
        assert before <= got.timestamp <= time.time()
        assert b.last_sender_timestamp is not None and before <= b.last_sender_timestamp <= got.timestamp


def test_2000_frames_in_order_without_loss(make_bus: Callable[..., ZenohCanBus]) -> None:
    a, b = make_bus(), make_bus()
    sync(a, b)
    for i in range(2000):
        a.send(frame(i % 0x7FF, i.to_bytes(4, "little")))
    got = []
    while len(got) < 2000 and (msg := b.recv(5.0)) is not None:
        got.append(int.from_bytes(msg.data, "little"))
    assert got == list(range(2000))
    assert b.dropped == 0 and b.malformed == 0


def test_drain_takes_in_bulk_what_recv_takes_one_by_one(make_bus: Callable[..., ZenohCanBus]) -> None:
    """The recorder's bulk read, from its polled bus whose wire runs on the senders' clock: the frames, flags,
    times and counts that recv of a callback bus gives, without a Message each."""
    from formation.bus.can_capture import drain_frames
    from formation.bus.can_frames import frame_flags

    a, b, c = make_bus(), make_bus(), make_bus(polled="record")
    sync(a, b)
    sync(a, c)
    drain(b)  # the second sync's probes
    before = (b.received, c.received)
    sent = [*KINDS, *(frame(0x100 + i, bytes([i % 256] * (i % 9))) for i in range(300))]
    for msg in sent:
        a.send(msg)
    one = []
    while len(one) < len(sent) and (msg := b.recv(5.0)) is not None:
        one.append(msg)
    bulk: list = []
    deadline = time.monotonic() + 10
    while len(bulk) < len(sent) and time.monotonic() < deadline:
        got = drain_frames(c, 64)
        assert len(got) <= 64
        bulk.extend(got)
        time.sleep(0.001 if got else 0.01)
    assert [(m.timestamp > 0, m.arbitration_id, frame_flags(m), m.dlc, b"" if m.is_remote_frame else bytes(m.data))
            for m in one] == [(t > 0, i, f, d, data) for t, i, f, d, data in bulk]
    assert all(m.timestamp <= time.time() for m in one) and [t for t, *_ in bulk] == sorted(t for t, *_ in bulk)
    assert (b.received - before[0], c.received - before[1]) == (len(sent), len(sent)) and c.dropped == 0
    assert drain_frames(c, 64) == []


def test_a_send_only_bus_sends_and_is_delivered_nothing(make_bus: Callable[..., ZenohCanBus]) -> None:
    quiet, b = make_bus(receive=False, receive_own_messages=True), make_bus()
    sync(quiet, b)
    quiet.send(frame(0x201, b"cmd"))
    got = b.recv(5.0)
    assert got is not None and bytes(got.data) == b"cmd"
    b.send(frame(0x181, b"status"))
    assert quiet.recv(0.5) is None and quiet.dropped == 0  # neither others' frames nor its own
    t0 = time.monotonic()
    quiet.shutdown()
    assert time.monotonic() - t0 < 1.0, "no subscriber thread to wait for"


def test_own_frames_only_with_receive_own_messages(make_bus: Callable[..., ZenohCanBus]) -> None:
    a, b = make_bus(), make_bus()
    sync(a, b)
    a.send(frame(0x42, b"a"))
    assert b.recv(5.0) is not None
    assert a.recv(0.5) is None  # not echoed to its sender

    c = make_bus(receive_own_messages=True)
    c.send(frame(0x43, b"c"))
    own = c.recv(5.0)
    assert own is not None and own.arbitration_id == 0x43 and not own.is_rx


def test_two_buses_sharing_one_session(endpoint: str, make_bus: Callable[..., ZenohCanBus]) -> None:
    session = open_session(client_options(endpoint))
    try:
        a, b = make_bus(session=session), make_bus(session=session)
        a.send(frame(0x11, b"ab"))
        got = b.recv(5.0)
        assert got is not None and got.arbitration_id == 0x11
        b.send(frame(0x12, b"ba"))
        got = a.recv(5.0)
        assert got is not None and got.arbitration_id == 0x12
        assert a.recv(0.3) is None and b.recv(0.3) is None  # neither hears itself
        # A bus on another session hears them too.
        c = make_bus()
        sync(a, c)
        a.shutdown()
        b.shutdown()
        session.put("formation/probe/after-shutdown", b"")  # the shared session is still open
    finally:
        session.close()


def test_bus_in_another_process(endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus]) -> None:
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, "echo", endpoint, run_id], stderr=subprocess.PIPE, text=True
    )
    try:
        bus = make_bus()
        sync(bus, bus)  # probe until the child's echo comes back
        for msg in KINDS:
            bus.send(msg)
            got = bus.recv(5.0)
            assert got is not None and same_frame(got, msg), (got, msg)
        bus.send(frame(STOP))
        assert child.wait(15) == 0, child.stderr.read() if child.stderr else ""
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_channels_and_runs_do_not_mix(endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus]) -> None:
    other_channel = make_bus("can1")
    other_run = make_bus("can0", run=run_id + "x")
    rx = make_bus("can0")
    session = open_session(client_options(endpoint))
    senders: list[ZenohCanBus] = []
    try:
        tx, tx_channel, tx_run = senders = [
            make_bus("can0", session=session),
            make_bus("can1", session=session),
            make_bus("can0", run=run_id + "x", session=session),
        ]
        # Prove the two bystanders are reachable on their own keys, so silence below means something.
        sync(tx_channel, other_channel)
        sync(tx_run, other_run)
        sync(tx, rx)
        tx.send(frame(0x55, b"only-r"))
        assert rx.recv(5.0) is not None
        assert other_channel.recv(0.5) is None
        assert other_run.recv(0.1) is None
    finally:
        for bus in senders:
            bus.shutdown()
        session.close()


def test_full_queue_drops_and_counts(make_bus: Callable[..., ZenohCanBus]) -> None:
    a, b = make_bus(), make_bus(rx_queue_size=10)
    sync(a, b)
    for i in range(50):
        a.send(frame(0x1, bytes([i])))
    deadline = time.monotonic() + 10
    while b.dropped < 40 and time.monotonic() < deadline:
        time.sleep(0.01)
    got = [m.data[0] for m in iter(lambda: b.recv(0.2), None)]
    assert b.dropped == 40 and got == list(range(10))


def test_malformed_samples_are_counted_and_ignored(
    endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus]
) -> None:
    a, b = make_bus(), make_bus()
    sync(a, b)
    session = open_session(client_options(endpoint))
    try:
        deadline = time.monotonic() + 10
        while b.counts()["malformed"] == 0 and time.monotonic() < deadline:
            session.put(Keys(run_id).can("can0") + "/009", b"not a frame")
            time.sleep(0.05)
    finally:
        session.close()
    assert b.malformed >= 1
    drain(b)
    a.send(frame(0x9, b"ok"))
    got = b.recv(5.0)
    assert got is not None and got.data == b"ok"


SHUTDOWN_SCRIPT = textwrap.dedent(
    """
    import sys, threading, can
    from formation.bus.session import client_options, open_session
    from formation.bus.zenoh_can import ZenohCanBus
    endpoint, run = sys.argv[1:3]
    bus = ZenohCanBus("can0", run=run, zenoh_options=client_options(endpoint))
    bus.send(can.Message(arbitration_id=1, data=b"x"))
    bus.shutdown()
    bus.shutdown()  # idempotent
    try:
        bus.send(can.Message(arbitration_id=1))
        raise SystemExit("send after shutdown did not raise")
    except can.CanOperationError:
        pass
    session = open_session(client_options(endpoint))
    shared = ZenohCanBus("can0", run=run, session=session)
    shared.send(can.Message(arbitration_id=2, data=b"y"))
    shared.shutdown()
    session.close()
    print(sorted(t.name for t in threading.enumerate()))
    """
)


def test_shutdown_leaves_no_thread_alive(endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus]) -> None:
    listener = make_bus()  # a subscriber, so the child's frames are really delivered somewhere
    done = subprocess.run(
        [sys.executable, "-c", SHUTDOWN_SCRIPT, endpoint, run_id], capture_output=True, text=True, timeout=20
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['MainThread']", done.stdout
    assert listener.malformed == 0


@pytest.mark.skipif(
    "zenoh" not in {ep.name for ep in importlib.metadata.entry_points(group="can.interface")},
    reason="entry point can.interface:zenoh not installed yet (pyproject.toml)",
)
def test_can_bus_finds_the_zenoh_interface(endpoint: str) -> None:
    # run="42": can.Bus() casts numeric config strings to int; the bus must take it back as text.
    bus = can.Bus(interface="zenoh", channel="can0", run="42", zenoh_options=client_options(endpoint))
    try:
        assert isinstance(bus, ZenohCanBus) and bus.key == "formation/42/can/can0"
    finally:
        bus.shutdown()


# ---- measurements (printed, not asserted) --------------------------------------------------


def _child(mode: str, endpoint: str, run_id: str, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", CHILD, mode, endpoint, run_id, *args], text=True)


def test_measure_throughput_and_round_trip(
    endpoint: str, run_id: str, make_bus: Callable[..., ZenohCanBus], capsys: pytest.CaptureFixture[str]
) -> None:
    n = 20_000
    bus = make_bus()
    blaster = _child("blast", endpoint, run_id, str(n))
    try:
        sync(bus, bus)
        start = time.perf_counter()
        bus.send(frame(GO))
        got = []
        while len(got) < n and (msg := bus.recv(10.0)) is not None:
            got.append(int.from_bytes(msg.data, "little"))
        elapsed = time.perf_counter() - start
        bus.send(frame(STOP))
        assert blaster.wait(15) == 0
    finally:
        if blaster.poll() is None:
            blaster.kill()
    assert got == list(range(n)), f"{len(got)} of {n} frames, {bus.dropped} dropped by the full queue"

    echo = _child("echo", endpoint, run_id)
    try:
        sync(bus, bus)
        rtts = []
        for i in range(600):
            t0 = time.perf_counter()
            bus.send(frame(0x100, i.to_bytes(8, "little")))
            reply = bus.recv(5.0)
            rtts.append(time.perf_counter() - t0)
            assert reply is not None and int.from_bytes(reply.data, "little") == i
            time.sleep(0.002)
        bus.send(frame(STOP))
        assert echo.wait(15) == 0
    finally:
        if echo.poll() is None:
            echo.kill()
    rtts = sorted(rtts[100:])
    with capsys.disabled():
        print(
            f"\nzenoh CAN: {n} 8-byte frames one way in {elapsed:.3f} s = {n / elapsed:,.0f} frames/s; "
            f"ping-pong between processes: median {statistics.median(rtts) * 1e3:.3f} ms, "
            f"p99 {rtts[int(0.99 * len(rtts))] * 1e3:.3f} ms over {len(rtts)} rounds"
        )


# ---- the factory ---------------------------------------------------------------------------


def test_auto_picks_what_this_machine_has(endpoint: str, run_id: str) -> None:
    reason = socketcan_available("vcan0")
    bus, desc = open_can_bus("auto", run=run_id, zenoh_options=client_options(endpoint))
    try:
        if reason is None:
            assert "SocketCAN vcan0" in desc and not isinstance(bus, ZenohCanBus)
        else:
            assert isinstance(bus, ZenohCanBus) and bus.key == Keys(run_id).can("can0")
            assert "Zenoh transport" in desc and reason in desc and endpoint in desc
    finally:
        bus.shutdown()


def test_socketcan_spec_fails_clearly_without_socketcan() -> None:
    reason = socketcan_available("vcan0")
    if reason is None:
        pytest.skip("this kernel has SocketCAN vcan0")
    with pytest.raises(can.CanInitializationError) as err:
        open_can_bus("socketcan:vcan0", run="r1")
    assert str(err.value) == f"CAN bus socketcan:vcan0: {reason}"


def test_socketcan_reason_names_the_problem() -> None:
    reason = socketcan_available("nosuchcan0")
    assert reason is not None
    assert "errno 97" in reason or "AF_CAN" in reason or "nosuchcan0" in reason


def test_zenoh_spec_and_shared_session(endpoint: str, run_id: str) -> None:
    session = open_session(client_options(endpoint))
    try:
        a, desc = open_can_bus("zenoh:can3", run=run_id, session=session)
        b, _ = open_can_bus("zenoh:can3", run=run_id, session=session, receive_own_messages=True)
        assert "formation/" + run_id + "/can/can3" in desc and "shared session" in desc
        a.send(frame(0x3, b"3"))
        got = b.recv(5.0)
        assert got is not None and got.data == b"3"
        b.send(frame(0x4, b"4"))
        own = b.recv(5.0)
        assert own is not None and own.data == b"4"
        a.shutdown()
        b.shutdown()
    finally:
        session.close()


def test_zenoh_spec_with_session_and_options_uses_the_session(endpoint: str, run_id: str) -> None:
    """The runtimes pass both: the live session and the options it was opened with."""
    session = open_session(client_options(endpoint))
    try:
        bus, desc = open_can_bus("zenoh:can0", run=run_id, zenoh_options=client_options(endpoint), session=session)
        assert desc.endswith(f"via a shared session, client connect {endpoint}"), desc
        bus.shutdown()
        session.put("formation/probe/still-open", b"")  # not closed by the bus
    finally:
        session.close()


def test_virtual_spec_is_scoped_by_run() -> None:
    a, desc = open_can_bus("virtual:can0", run="v1")
    b, _ = open_can_bus("virtual:can0", run="v1")
    c, _ = open_can_bus("virtual:can0", run="v2")
    try:
        assert "this process only" in desc
        a.send(frame(0x1, b"v"))
        got = b.recv(1.0)
        assert got is not None and got.data == b"v"
        assert c.recv(0.2) is None
    finally:
        for bus in (a, b, c):
            bus.shutdown()


@pytest.mark.parametrize(
    "spec", ["", "AUTO", "can0", "vcan0", "zenoh:", "zenoh:a/b", "zenoh:**", "socketcan:", "socketcan:" + "x" * 16,
             "udp_multicast:can0", "virtual: can0", "zenoh:can0:extra"],
)
def test_bad_specs(spec: str) -> None:
    with pytest.raises(ValueError, match="auto, socketcan:<iface>"):
        parse_can_spec(spec)
    with pytest.raises(ValueError, match="zenoh:<channel>"):
        open_can_bus(spec, run="r1")


def test_good_specs() -> None:
    assert parse_can_spec("auto") == ("auto", "")
    assert parse_can_spec("socketcan:vcan0") == ("socketcan", "vcan0")
    assert parse_can_spec("zenoh:can0") == ("zenoh", "can0")
    assert parse_can_spec("virtual:bench-1") == ("virtual", "bench-1")


def test_exact_filters_subscribe_only_their_ids(make_bus: Callable[..., ZenohCanBus]) -> None:
    """A bus filtered to one id never even receives other ids (the router drops them)."""
    only = make_bus(can_filters=[{"can_id": 0x181, "can_mask": 0x7FF, "extended": False}])
    sender, everything = make_bus(), make_bus()
    sync(sender, everything)
    deadline = time.monotonic() + 10
    got = None
    while got is None and time.monotonic() < deadline:
        for can_id in (0x182, 0x201, 0x181):
            sender.send(frame(can_id, b"x"))
        got = only.recv(0.2)
    assert got is not None and got.arbitration_id == 0x181
    drain(only)
    for _ in range(50):
        sender.send(frame(0x182, b"y"))
    sender.send(frame(0x181, b"z"))
    got = only.recv(5.0)
    assert got is not None and got.data == b"z"
    assert only.recv(0.3) is None
    seen = set()
    while (m := everything.recv(0.2)) is not None:
        seen.add(m.arbitration_id)
    assert seen >= {0x181, 0x182, 0x201}
