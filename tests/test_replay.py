"""``formation replay`` over real Zenoh sessions (a loopback router on a free port) and real python-can buses.

Timing and throughput are measured by a subscriber in another process (started with
subprocess), so the replay's scheduling never shares a GIL with the receiving callbacks.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import can
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader

from formation.bus.can_bus import open_can_bus
from formation.bus.can_frames import (DriverStatus, WheelCommand, database, decode_frame, describe_frame,
                                      encode_command, encode_status)
from formation.bus.recording import Recorder
from formation.bus.schemas import SCHEMAS, CanFrame, decode, encode
from formation.bus.session import client_options, open_session
from formation.bus.zenoh_can import ZenohCanBus
from formation.tools.cli import main
from formation.tools.launch.launcher import free_port
from formation.tools.logs.replay import ReplayOptions, Selection, load_plan, parse_robots, prepare, replay
from formation.tools.sim import run_sim

from conftest import make_scenario

LIVE_RUN = "live1"
T0 = 1_797_190_000_000_000_000  # ns
DT = 5_000_000
LATENCY = 150_000  # log time = publish time + this

# A subscriber in its own process: keeps (key, perf_counter_ns at arrival, payload) or only counts;
# exits after `expect` samples or 10 s without one, and writes what it got (msgpack) to `out`.
RECEIVER = textwrap.dedent(
    """
    import sys, threading, time, msgpack
    from formation.bus.session import client_options, open_session
    endpoint, key, out, expect, keep = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5] == "1"
    got, count, done, last = [], [0], threading.Event(), [time.monotonic()]
    def on_sample(sample):
        t = time.perf_counter_ns()
        count[0] += 1
        last[0] = time.monotonic()
        if keep:
            got.append((str(sample.key_expr), t, sample.payload.to_bytes()))
        if count[0] >= expect:
            done.set()
    session = open_session(client_options(endpoint))
    sub = session.declare_subscriber(key, on_sample)
    print("READY", flush=True)
    while not done.wait(0.1) and time.monotonic() - last[0] < 10.0:
        pass
    sub.undeclare()
    session.close()
    with open(out, "wb") as f:
        msgpack.pack({"count": count[0], "got": got}, f)
    """
)


class Receiver:
    """The RECEIVER script as a child process, subscribed before the replay starts."""

    def __init__(self, endpoint: str, key: str, out: Path, expect: int, keep: bool = True) -> None:
        self.out = out
        self.proc = subprocess.Popen([sys.executable, "-c", RECEIVER, endpoint, key, str(out), str(expect),
                                      "1" if keep else "0"], stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout is not None and self.proc.stdout.readline().strip() == "READY"

    def result(self, timeout: float = 60.0) -> dict:
        """Wait for the child to finish; its count and samples."""
        assert self.proc.wait(timeout) == 0
        with open(self.out, "rb") as f:
            return msgpack.unpack(f)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


class Sink:
    """An in-process subscriber keeping (key, payload) of everything under some key expressions."""

    def __init__(self, endpoint: str, *keys: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self.session = open_session(client_options(endpoint))
        self.subs = [self.session.declare_subscriber(k, self._on) for k in keys]

    def _on(self, sample) -> None:  # zenoh.Sample
        with self._lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def wait(self, n: int, timeout: float = 20.0, quiet: float = 0.3) -> list[tuple[str, bytes]]:
        """The samples once ``n`` arrived (or ``timeout``), after ``quiet`` s more for stragglers."""
        deadline = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(quiet)
        with self._lock:
            return list(self.got)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def sink(endpoint: str) -> Iterator[Sink]:
    s = Sink(endpoint, "formation/**", "bench/**")
    try:
        yield s
    finally:
        s.close()


def _offset(topic: str) -> int:
    """Publish time of each topic within a step (ns), as separate senders would spread them."""
    if topic == "plant/truth":
        return 0
    n = int(topic.split("/")[1])
    return 40_000 * n if topic.endswith("perception") else 1_200_000 + 60_000 * n


def _can(msg: can.Message, channel: str, t_ns: int) -> CanFrame:
    name, signals = describe_frame(msg)
    return CanFrame(t=t_ns / 1e9, channel=channel, arbitration_id=msg.arbitration_id, extended=msg.is_extended_id,
                    remote=msg.is_remote_frame, error=msg.is_error_frame, dlc=msg.dlc, data=list(msg.data),
                    name=name, signals=signals)


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """0.5 s of a sim run re-timed as a distributed recording of run 'live1', with CAN frames on can0 and can1.

    Per 5 ms step: truth at 0, perception n at 40n us, control n at 1.2 ms + 60n us, WheelCommand n
    10 us after it, DriverStatus n at 3 ms + 25n us (can0), robot 1's status again on can1 at 3.5 ms.
    """
    tmp = tmp_path_factory.mktemp("mixed")
    sc = make_scenario("formation", duration=0.5)
    run_sim(sc, tmp / "sim.mcap")
    rows: list[tuple[int, str, type, bytes]] = []
    with open(tmp / "sim.mcap", "rb") as f:
        msgs = list(make_reader(f).iter_messages())
    first = msgs[0][2].log_time
    for schema, channel, msg in msgs:
        if channel.message_encoding != "msgpack":
            continue  # viewer channels (JSON) of formation sim: the sim60 test covers skipping them
        k = (msg.log_time - first) // DT
        rows.append((T0 + k * DT + _offset(channel.topic), channel.topic, SCHEMAS[schema.name], msg.data))
    for k in range(sc.steps + 1):
        for n in range(1, sc.n + 1):
            t = T0 + k * DT + _offset(f"robot/{n}/control") + 10_000
            cmd = encode_command(WheelCommand(n, 0.01 * k - 0.3 * n, -0.02 * k + 0.25 * n, k, k))
            rows.append((t, "can/can0", CanFrame, encode(_can(cmd, "can0", t))))
            t = T0 + k * DT + 3_000_000 + 25_000 * n
            st = encode_status(DriverStatus(n, 0.01 * k - 0.3 * n, -0.02 * k + 0.25 * n, k, k))
            rows.append((t, "can/can0", CanFrame, encode(_can(st, "can0", t))))
        t = T0 + k * DT + 3_500_000
        rows.append((t, "can/can1", CanFrame, encode(_can(encode_status(DriverStatus(1, 0.5, -0.5, k, k)), "can1", t))))
    rows.sort(key=lambda r: r[0])
    path = tmp / "run.mcap"
    with Recorder(path, sc, metadata={"mode": "distributed", "run": LIVE_RUN}) as rec:
        for t, topic, cls, data in rows:
            rec.write_encoded(topic, cls, data, t + LATENCY, publish_time_ns=t)
    return path


def _recorded(path: Path) -> list[tuple[str, int, bytes]]:
    """(topic, publish time, payload) of every message, in replay order (publish time, then file order)."""
    with open(path, "rb") as f:
        out = [(c.topic, m.publish_time or m.log_time, m.data) for _, c, m in make_reader(f).iter_messages(
            log_time_order=False)]
    return sorted(out, key=lambda r: r[1])


def _frames(rows: list[tuple[str, int, bytes]]) -> list[CanFrame]:
    """The CAN frames among recorded rows, decoded."""
    return [decode(d, CanFrame) for t, _, d in rows if t.startswith("can/")]


def test_rate_1_keeps_the_recorded_timing_and_bytes(mixed: Path, endpoint: str, tmp_path: Path) -> None:
    want = [r for r in _recorded(mixed) if not r[0].startswith("can/")]
    rx = Receiver(endpoint, "formation/**", tmp_path / "rx.msgpack", len(want))
    try:
        stats = replay(ReplayOptions(mixed, zenoh=client_options(endpoint), rate=1.0))
        got = rx.result()["got"]
    finally:
        rx.kill()
    assert [(k, d) for k, _, d in got] == [(f"formation/replay/{t}", d) for t, _, d in want], \
        "every message, in order, under the remapped run, bytes identical"
    recorded = np.array([t for _, t, _ in want], dtype=np.int64)
    arrived = np.array([t for _, t, _ in got], dtype=np.int64)
    error = np.abs(np.diff(arrived) - np.diff(recorded)) / 1e6
    offsets = ((arrived - arrived[0]) - (recorded - recorded[0])) / 1e6
    tenth = len(offsets) // 10
    drift = float(np.median(offsets[-tenth:]) - np.median(offsets[:tenth]))
    timing = stats.timing_ms()
    assert timing is not None
    print(f"\nrate 1, {len(got)} messages over {stats.play_seconds:.3f} s: |inter-arrival - recorded| "
          f"median {np.median(error):.4f} ms, p99 {np.percentile(error, 99):.3f} ms, max {error.max():.3f} ms; "
          f"drift first to last tenth {drift:.3f} ms; sender |actual - scheduled| median {timing['median']:.3f} ms, "
          f"p99 {timing['p99']:.3f} ms")
    assert np.median(error) < 1.0 and timing["median"] < 1.0
    # An absolute schedule does not drift; sleeping from message to message would add ~60 us a step (6 ms here).
    late = stats.lateness_ns / 1e6
    assert np.median(late[-tenth:]) < 2.0, "the sender keeps to the schedule to the end"
    span = (recorded[-1] - recorded[0]) / 1e9
    assert span <= stats.play_seconds < span + 0.5
    assert stats.messages == len(want) and stats.passes == 1 and not stats.interrupted


@pytest.fixture(scope="module")
def sim60(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 60 s formation sim recording: truth, 5 perceptions and 5 controls at 200 Hz (132,011 messages)."""
    path = tmp_path_factory.mktemp("sim60") / "run.mcap"
    run_sim(make_scenario("formation", duration=60.0), path)
    return path


def test_rate_0_replays_a_60_s_recording_in_seconds(sim60: Path, endpoint: str, tmp_path: Path) -> None:
    n = 12_001 * 11
    with open(sim60, "rb") as f:
        viewer = {c.topic for c in make_reader(f).get_summary().channels.values() if c.message_encoding != "msgpack"}
    rx = Receiver(endpoint, "formation/**", tmp_path / "rx.msgpack", n, keep=False)
    try:
        start = time.perf_counter()
        opts = ReplayOptions(sim60, zenoh=client_options(endpoint), rate=0)
        plan = prepare(opts)
        stats = replay(opts, plan)
        total = time.perf_counter() - start
        received = rx.result()["count"]
    finally:
        rx.kill()
    print(f"\nrate 0, 60 s recording: {stats.messages} messages, read in {stats.load_seconds:.2f} s, sent in "
          f"{stats.play_seconds:.2f} s ({stats.rate:,.0f} msg/s); {total:.2f} s in all "
          f"({stats.messages / total:,.0f} msg/s); the subscriber received {received}")
    assert stats.messages == n == received
    assert total < 30.0 and stats.timing_ms() is None
    assert set(plan.skipped) == viewer and all(r.startswith("not a project message (json") for r in
                                               plan.skipped.values()), "viz/ JSON channels are not replayed"


def test_remapped_keys_never_touch_the_recorded_run(mixed: Path, endpoint: str, sink: Sink) -> None:
    zenoh_msgs = [r for r in _recorded(mixed) if not r[0].startswith("can/")]
    frames = [r for r in _recorded(mixed) if r[0].startswith("can/")]
    stats = replay(ReplayOptions(mixed, zenoh=client_options(endpoint), rate=0, can="zenoh:can0"))
    got = sink.wait(len(zenoh_msgs) + len(frames))
    assert stats.messages == len(got) == len(zenoh_msgs) + len(frames)
    assert all(k.startswith("formation/replay/") for k, _ in got)
    assert not any(k.startswith(f"formation/{LIVE_RUN}/") for k, _ in got)
    assert sum(k.startswith("formation/replay/can/can0/") for k, _ in got) == len(frames), "Zenoh CAN transport"
    sink.got.clear()
    replay(ReplayOptions(mixed, prefix="bench/r1", zenoh=client_options(endpoint), rate=0, loops=1))
    got = sink.wait(len(zenoh_msgs))
    keys, want = Counter(k for k, _ in got), Counter(f"bench/r1/{t}" for t, _, _ in zenoh_msgs)
    assert keys == want, f"{len(got)} of {len(zenoh_msgs)}; missing {want - keys}, extra {keys - want}"


def test_rate_0_delivers_the_last_messages_before_closing(mixed: Path, endpoint: str, sink: Sink) -> None:
    # Zenoh's close overtakes data still queued: without the closing round trip the tail goes missing
    # (seen in 2-7 of 40 such replays on a busy machine). No CAN bus: its shutdown would delay the close.
    n = sum(not t.startswith("can/") for t, _, _ in _recorded(mixed))
    opts = ReplayOptions(mixed, zenoh=client_options(endpoint), rate=0)
    plan = prepare(opts)
    for i in range(12):
        sink.got.clear()
        replay(opts, plan)
        got = sink.wait(n, timeout=5.0, quiet=0.0)
        assert len(got) == n, f"replay {i}: {len(got)} of {n} arrived"


def test_filters_select_exactly_the_expected_messages(mixed: Path, endpoint: str, sink: Sink) -> None:
    rows = _recorded(mixed)
    with open(mixed, "rb") as f:
        first = make_reader(f).get_summary().statistics.message_start_time
    robots = parse_robots("2,4-5")
    assert robots == {2, 4, 5}
    sel = Selection(topics=("robot/*", "can/*", "plant/truth"), exclude=("*/control",), robots=robots,
                    start=0.1, end=0.3)

    def wanted(topic: str, t: int, data: bytes) -> bool:
        if not first + 100_000_000 <= t <= first + 300_000_000 or topic.endswith("/control"):
            return False
        if topic.startswith("robot/"):
            return int(topic.split("/")[1]) in robots
        if topic.startswith("can/"):
            return decode(data, CanFrame).arbitration_id & 0x7F in robots
        return topic == "plant/truth"

    want = [r for r in rows if wanted(*r)]
    plan = load_plan(mixed, sel)
    assert [(plan.topics[i], p if isinstance(p, bytes) else None) for _, i, p in plan.items] == \
           [(t, None if t.startswith("can/") else d) for t, _, d in want]
    assert {plan.topics[i] for _, i, _ in plan.items} == {"plant/truth", "can/can0", "robot/2/perception",
                                                         "robot/4/perception", "robot/5/perception"}
    assert plan.skipped["can/can1"] == "no message in the window or of the robots"
    assert plan.items[0][0] == 0 and plan.first_ns == want[0][1]
    # the same selection through Zenoh and a virtual CAN bus
    rx, _ = open_can_bus("virtual:can0", run="replay")
    try:
        stats = replay(ReplayOptions(mixed, zenoh=client_options(endpoint), rate=0, can="virtual:can0", selection=sel))
        frames = [m for m in iter(lambda: rx.recv(0.2), None)]
    finally:
        rx.shutdown()
    got = sink.wait(sum(not t.startswith("can/") for t, _, _ in want))
    assert [(k, d) for k, d in got] == [(f"formation/replay/{t}", d) for t, _, d in want if not t.startswith("can/")]
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == \
           [(f.arbitration_id, bytes(f.data)) for f in _frames(want)]
    assert stats.kinds() == {"can/can0": len(frames), "plant/truth": 40, "robot/*/perception": 3 * 40}
    assert len(frames) == 3 * 40 * 2
    only_can1 = load_plan(mixed, Selection(can_channels=("can1",)), zenoh_topics=False)
    assert only_can1.topics == ["can/can1"] and len(only_can1.items) == 101


def test_can_frames_arrive_with_the_recorded_ids_and_decode_through_the_dbc(mixed: Path) -> None:
    want = _frames([r for r in _recorded(mixed) if r[1] <= T0 + LATENCY + 200_000_000])
    rx, _ = open_can_bus("virtual:can0", run="replay")
    try:
        stats = replay(ReplayOptions(mixed, publish_zenoh=False, can="virtual:can0", rate=1.0,
                                     selection=Selection(end=0.2)))
        got = [m for m in iter(lambda: rx.recv(0.2), None)]
    finally:
        rx.shutdown()
    assert len(got) == len(want) == stats.messages == 40 * 11
    db = database()
    for g, w in zip(got, want):
        assert (g.arbitration_id, g.is_extended_id, g.dlc, bytes(g.data)) == \
               (w.arbitration_id, w.extended, w.dlc, bytes(w.data))
        frame = decode_frame(g)
        assert isinstance(frame, WheelCommand if w.name.startswith("WheelCommand") else DriverStatus)
        assert frame.node == w.arbitration_id & 0x7F
        assert db.decode_message(g.arbitration_id, bytes(g.data), decode_choices=False) == w.signals
    rx_times = np.array([g.timestamp for g in got])
    rec_times = np.array([w.t for w in want])
    error = np.abs(np.diff(rx_times) - np.diff(rec_times)) * 1e3
    print(f"\nCAN at rate 1 (virtual bus): |inter-arrival - recorded| median {np.median(error):.4f} ms, "
          f"p99 {np.percentile(error, 99):.3f} ms")
    assert np.median(error) < 1.0
    assert stats.kinds() == {"can/can0": 40 * 10, "can/can1": 40}


def test_cli_replay_end_to_end_and_bad_input(mixed: Path, endpoint: str, tmp_path: Path, capsys) -> None:
    frames = _frames(_recorded(mixed))
    bus = ZenohCanBus("can0", run="bench", zenoh_options=client_options(endpoint))
    try:
        code = main(["replay", str(mixed), "--connect", endpoint, "--run", "bench", "--rate", "0",
                     "--can", "zenoh:can0", "--no-zenoh", "--can-channel", "can0"])
        got = [m for m in iter(lambda: bus.recv(0.5), None)]
    finally:
        bus.shutdown()
    out = capsys.readouterr()
    assert code == 0, out.err
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == \
           [(f.arbitration_id, bytes(f.data)) for f in frames if f.channel == "can0"]
    assert f"replayed: {len(got)} messages" in out.out and "can/can0" in out.out
    assert "Zenoh transport on formation/bench/can/can0" in out.err
    code = main(["replay", str(mixed), "--connect", endpoint, "--rate", "2", "--end", "0.1", "-q"])
    out = capsys.readouterr()
    assert code == 0 and "timing at rate 2: |actual - scheduled| median" in out.out, out.err

    bad = {
        (str(tmp_path / "missing.mcap"),): "no such recording",
        (str(tmp_path),): "no such recording",
        (str(mixed), "--robots", "0-2"): "--robots '0-2': expected robot numbers from 1",
        (str(mixed), "--robots", "2-x"): "--robots '2-x'",
        (str(mixed), "--topics", "viz/*"): "nothing to replay with --topics viz/*",
        (str(mixed), "--start", "5"): "nothing to replay with --start 5",
        (str(mixed), "--no-zenoh"): "nothing to replay: --no-zenoh and no --can SPEC",
        (str(mixed), "--can", "udp_multicast:x"): "CAN bus spec 'udp_multicast:x'",
        (str(mixed), "--rate", "-1"): "--rate -1",
        (str(mixed), "--run", "a/b"): "--run: run id 'a/b'",
        (str(mixed), "--prefix", "bench/*"): "no wildcards",
        (str(mixed), "--connect", f"tcp/127.0.0.1:{free_port()}", "--connect-timeout", "0.3"): "Zenoh session",
    }
    (tmp_path / "not.mcap").write_bytes(b"not an mcap file")
    bad[(str(tmp_path / "not.mcap"),)] = "not a readable MCAP file"
    for args, message in bad.items():
        assert main(["replay", *args, "-q"]) == 2, args
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and message in err and len(err.splitlines()) == 1, (args, err)


def test_bounded_loop_repeats_and_forever_stops(mixed: Path, endpoint: str, sink: Sink) -> None:
    sel = Selection(topics=("plant/truth", "robot/1/*"), end=0.05)
    plan = load_plan(mixed, sel)
    assert len(plan.items) == 11 + 11 + 10 and plan.period_ns == DT  # control 1 of step 10 is past the end
    stats = replay(ReplayOptions(mixed, zenoh=client_options(endpoint), rate=1.0, loops=3, selection=sel))
    got = sink.wait(3 * len(plan.items))
    assert [d for _, d in got] == [p for _, _, p in plan.items] * 3
    assert stats.passes == 3 and not stats.interrupted and stats.messages == 3 * 32
    three = (3 * plan.cycle_ns - plan.period_ns) / 1e9  # the passes follow each other one period apart
    assert three <= stats.play_seconds < three + 0.1
    sink.got.clear()
    stop = threading.Event()

    def stop_after_three_passes() -> None:
        deadline = time.monotonic() + 20.0
        while len(sink.got) < 3 * len(plan.items) and time.monotonic() < deadline:
            time.sleep(0.005)
        stop.set()

    threading.Thread(target=stop_after_three_passes, daemon=True).start()
    stats = replay(ReplayOptions(mixed, zenoh=client_options(endpoint), rate=1.0, loops=None, selection=sel,
                                 stop=stop))
    assert stats.interrupted and stats.passes >= 3 and stats.play_seconds >= three
    payloads = [pl for _, _, pl in plan.items]
    assert [d for _, d in sink.wait(stats.messages)] == (payloads * (stats.passes + 1))[:stats.messages]
