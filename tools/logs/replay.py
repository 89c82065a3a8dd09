"""``formation replay``: a recording played back onto Zenoh and a CAN bus, as ``ros2 bag play`` and canplayer do.

What goes where:

- Zenoh: every msgpack channel of a project schema (``plant/truth``, ``robot/<id>/perception``,
  ...; not ``can/...``, not JSON or other channels) is put, as the recorded payload bytes, at
  ``<prefix>/<topic>``. The prefix is ``formation/<run>`` with ``run`` = ``replay`` by default
  (``replay-1`` if the recording is itself of a run called ``replay``), so a replay never
  mixes with the live run it was recorded from unless that run id is asked for.
- CAN: the ``can/<channel>`` channels (formation.CanFrame) become python-can messages sent on
  one bus opened by :func:`formation.bus.can_bus.open_can_bus` (``--can SPEC``); several
  recorded channels are merged onto it in time order.

Timing: a message's replay time is its MCAP publish time (the sender's Zenoh timestamp), or
its log time where the publish time is 0. The first selected message goes out at once and
every other one at its recorded offset from it divided by ``rate``, each scheduled against
one absolute start on ``time.perf_counter_ns`` (so errors never accumulate): a sleep that
ends :data:`SPIN` s early, then a spin to the deadline. Rate 0 sends as fast as the
transports take the messages. The selection is read into memory before the clock starts
(about 370 bytes per message: 50 MB for a 60 s, five-robot run, 90 MB with its CAN frames),
so reading and decompressing the file never delay a send; cut long recordings with
``start``/``end``.

Closing: a client replay ends with a query to the router at the lowest priority, which
leaves only after every queued message, so closing the session loses nothing (Zenoh's close
would overtake them); a replay that is itself the router waits :data:`ROUTER_LINGER` s.

Loops: pass k starts one typical message period (the median over topics of each topic's
median interval: 5 ms for a 200 Hz run) after the last message of pass k - 1, on the same
absolute schedule.
"""

from __future__ import annotations

import errno
import re
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from pathlib import Path

import can
import msgspec
import numpy as np
import zenoh

from ...bus.can_bus import AUTO_IFACE, open_can_bus, parse_can_spec, socketcan_available
from ...bus.can_frames import FrameError, node_of
from ...bus.keys import PREFIX, check_run_id
from ...bus.recording import MESSAGE_ENCODING, METADATA_NAME, Recording, RecordingError
from ...bus.schemas import SCHEMAS, CanFrame, schema_name
from ...bus.session import ZenohOptions, open_session
from ..tables import Table

DEFAULT_RUN = "replay"
SPIN = 0.0005  # s before a deadline at which sleeping gives way to spinning on the clock
PROGRESS_EVERY = 256  # messages between progress callbacks
CAN_SEND_TIMEOUT = 1.0  # s a frame may wait for room in the transmit queue before the replay fails
DRAIN_TIMEOUT = 10.0  # s the closing round trip to the router may take
ROUTER_LINGER = 0.5  # s a replay that is the router waits before closing, for its queues to empty
CAN_PREFIX = "can/"
CAN_SCHEMA = schema_name(CanFrame)
WINDOW_MARGIN_NS = 2_000_000_000  # publish times may precede log times: read this much beyond a window
_ROBOT_TOPIC = re.compile(r"^robot/(\d+)/")
_WILDCARDS = re.compile(r"[*$?#]")

ProgressFn = Callable[[int], None]


class ReplayError(ValueError):
    """A replay that cannot be carried out as asked; the message says why."""


def parse_robots(text: str) -> frozenset[int]:
    """``1,3-4`` to {1, 3, 4}: robot numbers (1-based) as lists and ranges."""
    robots: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()) or int(lo) < 1 or (sep and int(hi) < int(lo)):
            raise ReplayError(f"--robots {text!r}: expected robot numbers from 1, as lists and ranges like 1,3-4")
        robots.update(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return frozenset(robots)


def default_run(recorded_run: str | None) -> str:
    """The target run id when none is given: never the recorded one."""
    return DEFAULT_RUN if recorded_run != DEFAULT_RUN else f"{DEFAULT_RUN}-1"


def check_prefix(prefix: str) -> str:
    """A key prefix is a Zenoh key expression without wildcards and without a trailing '/'."""
    if _WILDCARDS.search(prefix):
        raise ReplayError(f"--prefix {prefix!r}: no wildcards ('*', '$', '?', '#') in a prefix")
    try:
        zenoh.KeyExpr(prefix)
    except zenoh.ZError:
        raise ReplayError(f"--prefix {prefix!r}: not a Zenoh key expression (no empty chunks, "
                          "leading or trailing '/')") from None
    return prefix


def topic_kind(topic: str) -> str:
    """Topic with the robot number replaced by ``*`` (``robot/*/perception``), for the summary."""
    return _ROBOT_TOPIC.sub("robot/*/", topic)


@dataclass(frozen=True)
class Selection:
    """Which messages of a recording to replay.

    ``topics``/``exclude``: fnmatch globs on the recording's topics as ``formation info`` lists
    them (``*`` matches '/' too; CAN channels are ``can/<name>``); ``robots``: only the
    ``robot/<id>/...`` topics and the CAN frames (WheelCommand 0x200+n, DriverStatus 0x180+n)
    of these robots, other topics (``plant/...``) kept; ``can_channels``: only frames recorded
    on these channels; ``start``/``end``: seconds after the recording's first message
    (inclusive), compared with each message's replay time.
    """

    topics: tuple[str, ...] = ()
    exclude: tuple[str, ...] = ()
    robots: frozenset[int] | None = None
    can_channels: tuple[str, ...] = ()
    start: float | None = None
    end: float | None = None

    def __post_init__(self) -> None:
        if self.start is not None and self.start < 0:
            raise ReplayError(f"--start {self.start:g}: seconds after the first message, >= 0")
        if self.start is not None and self.end is not None and self.end < self.start:
            raise ReplayError(f"--end {self.end:g} is before --start {self.start:g}")

    def wants_topic(self, topic: str) -> bool:
        """Whether ``topic`` passes the topic, exclude, robot and CAN channel filters."""
        if self.topics and not any(fnmatchcase(topic, g) for g in self.topics):
            return False
        if any(fnmatchcase(topic, g) for g in self.exclude):
            return False
        m = _ROBOT_TOPIC.match(topic)
        if m and self.robots is not None and int(m[1]) not in self.robots:
            return False
        if topic.startswith(CAN_PREFIX) and self.can_channels:
            return topic[len(CAN_PREFIX):] in self.can_channels
        return True

    def wants_frame(self, arbitration_id: int, extended: bool) -> bool:
        """Whether a CAN frame belongs to the selected robots (every frame without ``robots``)."""
        if self.robots is None:
            return True
        if extended:
            return False
        try:
            return node_of(arbitration_id)[1] in self.robots
        except FrameError:
            return False

    def describe(self) -> str:
        """The filters in command-line terms, for messages."""
        parts = [f"--topics {' '.join(self.topics)}" if self.topics else "",
                 f"--exclude {' '.join(self.exclude)}" if self.exclude else "",
                 f"--robots {','.join(map(str, sorted(self.robots)))}" if self.robots is not None else "",
                 f"--can-channel {' '.join(self.can_channels)}" if self.can_channels else "",
                 f"--start {self.start:g}" if self.start is not None else "",
                 f"--end {self.end:g}" if self.end is not None else ""]
        return " ".join(p for p in parts if p) or "no filters"


class _Frame(msgspec.Struct):
    """The fields of a recorded formation.CanFrame that a replay sends."""

    t: float
    arbitration_id: int
    extended: bool
    remote: bool
    error: bool
    dlc: int
    data: list[int]


_FRAME = msgspec.msgpack.Decoder(_Frame)


@dataclass
class Plan:
    """The selected messages of a recording in replay order: ``(offset ns from the first, topic index, payload)``.

    The payload is the recorded bytes for a Zenoh topic and a ready :class:`can.Message` for a
    CAN channel (``is_can[topic index]``).
    """

    path: Path
    recorded_run: str | None
    topics: list[str]
    is_can: list[bool]
    items: list[tuple[int, int, bytes | can.Message]]
    first_ns: int
    period_ns: int
    skipped: dict[str, str] = field(default_factory=dict)
    load_seconds: float = 0.0

    @property
    def span_ns(self) -> int:
        """Replay time from the first to the last message of one pass."""
        return self.items[-1][0] if self.items else 0

    @property
    def cycle_ns(self) -> int:
        """Replay time from the start of one pass to the start of the next."""
        return self.span_ns + self.period_ns

    def per_topic(self, n: int | None = None) -> Counter[str]:
        """Messages per topic among the first ``n`` items (all by default)."""
        counts = Counter(i for _, i, _ in self.items[:n])
        return Counter({self.topics[i]: c for i, c in counts.items()})


def load_plan(path: Path | str, selection: Selection = Selection(), *, zenoh_topics: bool = True,
              can_frames: bool = True) -> Plan:
    """Read the selected messages of a recording into replay order; RecordingError if none is left."""
    rec = Recording(path)
    recorded_run = rec.metadata.get(METADATA_NAME, {}).get("run")
    summary = rec.summary
    chosen: dict[int, tuple[str, bool]] = {}
    skipped: dict[str, str] = {}
    for ch in sorted(summary.channels.values(), key=lambda c: c.topic):
        schema = summary.schemas.get(ch.schema_id)
        name = schema.name if schema else ""
        is_can = name == CAN_SCHEMA and ch.topic.startswith(CAN_PREFIX)
        if ch.message_encoding != MESSAGE_ENCODING or name not in SCHEMAS or (name == CAN_SCHEMA) != is_can:
            skipped[ch.topic] = f"not a project message ({ch.message_encoding} {name or 'no schema'})"
        elif not selection.wants_topic(ch.topic):
            skipped[ch.topic] = "filtered out"
        elif is_can and not can_frames:
            skipped[ch.topic] = "CAN frames (no --can)"
        elif not is_can and not zenoh_topics:
            skipped[ch.topic] = "Zenoh message (--no-zenoh)"
        else:
            chosen[ch.id] = (ch.topic, is_can)
    stats = summary.statistics
    start_ns = stats.message_start_time if stats and stats.message_count else 0
    lo = None if selection.start is None else start_ns + round(selection.start * 1e9)
    hi = None if selection.end is None else start_ns + round(selection.end * 1e9)
    topics = sorted({t for t, _ in chosen.values()})
    index = {t: i for i, t in enumerate(topics)}
    rows: list[tuple[int, int, bytes | can.Message]] = []
    if chosen:
        read_from = None if lo is None else max(lo - WINDOW_MARGIN_NS, 0)
        read_to = None if hi is None else hi + WINDOW_MARGIN_NS
        for _, ch, msg in rec.raw_messages(topics, starting_at=read_from, ending_at=read_to,
                                           log_time_order=False):
            t = msg.publish_time or msg.log_time
            if (lo is not None and t < lo) or (hi is not None and t > hi):
                continue
            topic, is_can = chosen[ch.id]
            if not is_can:
                rows.append((t, index[topic], msg.data))
                continue
            try:
                fr = _FRAME.decode(msg.data)
            except msgspec.DecodeError as err:
                raise RecordingError(f"{rec.path}: {topic} message {msg.sequence}: not a CAN frame: {err}") from None
            if selection.wants_frame(fr.arbitration_id, fr.extended):
                rows.append((t, index[topic], can.Message(
                    timestamp=fr.t, arbitration_id=fr.arbitration_id, is_extended_id=fr.extended,
                    is_remote_frame=fr.remote, is_error_frame=fr.error, dlc=fr.dlc,
                    data=b"" if fr.remote else bytes(fr.data))))
    if not rows:
        no_can = can_frames and not any(t.startswith(CAN_PREFIX) for t in rec.topics)
        raise RecordingError(f"{rec.path}: nothing to replay with {selection.describe()} ({_reasons(skipped)}"
                             f"{'; the recording has no CAN frames' if no_can else ''})")
    rows.sort(key=lambda r: r[0])  # stable: ties keep the file's (writing) order
    first = rows[0][0]
    used = sorted({i for _, i, _ in rows})
    for i in set(range(len(topics))) - set(used):
        skipped[topics[i]] = "no message in the window or of the robots"
    renumber = {old: new for new, old in enumerate(used)}
    topics = [topics[i] for i in used]
    items = [(t - first, renumber[i], p) for t, i, p in rows]
    return Plan(rec.path, recorded_run, topics, [t.startswith(CAN_PREFIX) for t in topics], items, first,
                _typical_period(items), skipped)


def _typical_period(items: list[tuple[int, int, object]]) -> int:
    """Median over topics of each topic's median message interval (5 ms for 200 Hz topics), 0 if none repeats."""
    times: dict[int, list[int]] = {}
    for t, i, _ in items:
        times.setdefault(i, []).append(t)
    medians = [float(np.median(np.diff(ts))) for ts in times.values() if len(ts) > 1]
    return int(np.median(medians)) if medians else 0


def _reasons(skipped: dict[str, str]) -> str:
    """Skipped channels grouped by reason, robots folded (``filtered out: plant/truth, robot/*/control``)."""
    by_reason: dict[str, list[str]] = {}
    for topic, reason in skipped.items():
        kinds = by_reason.setdefault(reason, [])
        if topic_kind(topic) not in kinds:
            kinds.append(topic_kind(topic))
    return "; ".join(f"{reason}: {', '.join(kinds)}" for reason, kinds in by_reason.items()) or "no channels"


@dataclass
class ReplayStats:
    """What a replay sent and how closely it kept the schedule."""

    per_topic: Counter[str]
    passes: int
    """Passes completed."""
    play_seconds: float
    """From the first message (after ``delay``) to the end."""
    lateness_ns: np.ndarray
    """actual - scheduled send time of every message, ns (empty at rate 0); never negative."""
    interrupted: bool
    load_seconds: float = 0.0

    @property
    def messages(self) -> int:
        """Messages sent."""
        return sum(self.per_topic.values())

    @property
    def rate(self) -> float:
        """Messages per second over the play time."""
        return self.messages / self.play_seconds if self.play_seconds > 0 else 0.0

    def kinds(self) -> dict[str, int]:
        """Messages per topic kind (``robot/*/perception``, ``plant/truth``, ``can/can0``, ...)."""
        out: Counter[str] = Counter()
        for topic, n in self.per_topic.items():
            out[topic_kind(topic)] += n
        return dict(sorted(out.items()))

    def timing_ms(self) -> dict[str, float] | None:
        """Median, p99 and max of |actual - scheduled| send time, ms; None at rate 0."""
        if self.lateness_ns.size == 0:
            return None
        late = np.abs(self.lateness_ns) / 1e6
        return {"median": float(np.median(late)), "p99": float(np.percentile(late, 99)), "max": float(late.max())}


Send = Callable[[bytes | can.Message], object]


def can_sender(bus: can.BusABC, timeout: float = CAN_SEND_TIMEOUT) -> Send:
    """``bus.send`` that waits up to ``timeout`` for room in the transmit queue, as canplayer does.

    python-can's SocketCAN send without a timeout fails at once when the queue is full, and
    the kernel may answer ENOBUFS even when the socket polls writable: a burst (rate 0) would
    end the replay on real hardware.
    """
    send = bus.send

    def send_waiting(msg: can.Message) -> None:
        deadline = None
        while True:
            try:
                return send(msg, timeout)
            except can.CanOperationError as err:
                deadline = deadline or time.monotonic() + timeout
                if err.error_code != errno.ENOBUFS or time.monotonic() > deadline:
                    raise
            time.sleep(0.0002)

    return send_waiting


def _timed_pass(base: int, due: Sequence[int], sends: Sequence[Send], payloads: Sequence[object],
                stop: threading.Event, late: array, spin_ns: int, progress: ProgressFn | None, done: int) -> int:
    """Send one pass on schedule (``base`` + ``due[j]`` on perf_counter_ns); return how many were sent."""
    clock = time.perf_counter_ns
    wait = stop.wait
    record = late.append
    for j in range(len(sends)):
        deadline = base + due[j]
        now = clock()
        if deadline - now > spin_ns:
            if wait((deadline - now - spin_ns) * 1e-9):
                return j
            now = clock()
        while now < deadline:
            now = clock()
        record(now - deadline)
        sends[j](payloads[j])
        if j % PROGRESS_EVERY == PROGRESS_EVERY - 1:
            if stop.is_set():
                return j + 1
            if progress is not None:
                progress(done + j + 1)
    return len(sends)


def _fast_pass(sends: Sequence[Send], payloads: Sequence[object], stop: threading.Event,
               progress: ProgressFn | None, done: int) -> int:
    """Send one pass as fast as the transports take it; return how many were sent."""
    n = len(sends)
    for lo in range(0, n, PROGRESS_EVERY):
        hi = min(lo + PROGRESS_EVERY, n)
        for send, payload in zip(sends[lo:hi], payloads[lo:hi]):
            send(payload)
        if stop.is_set():
            return hi
        if progress is not None:
            progress(done + hi)
    return n


def play(plan: Plan, sinks: Sequence[Send], *, rate: float = 1.0, loops: int | None = 1,
         stop: threading.Event | None = None, delay: float = 0.0, progress: ProgressFn | None = None,
         spin: float = SPIN) -> ReplayStats:
    """Send ``plan``'s messages through ``sinks`` (one per topic index) ``loops`` times (None: until ``stop``)."""
    if rate < 0:
        raise ReplayError(f"--rate {rate:g}: use a factor > 0 (1 = real time), or 0 for as fast as possible")
    if loops is not None and loops < 1:
        raise ReplayError(f"--loops {loops}: at least 1")
    stop = stop or threading.Event()
    sends = [sinks[i] for _, i, _ in plan.items]
    payloads = [p for _, _, p in plan.items]
    due = [int(t / rate) for t, _, _ in plan.items] if rate > 0 else []
    late = array("q")
    n = len(sends)
    passes = sent = 0
    if delay > 0:
        stop.wait(delay)
    t0 = time.perf_counter_ns()
    while (loops is None or passes < loops) and not stop.is_set():
        if rate > 0:
            base = t0 + int(passes * plan.cycle_ns / rate)
            sent = _timed_pass(base, due, sends, payloads, stop, late, int(spin * 1e9), progress, passes * n)
        else:
            sent = _fast_pass(sends, payloads, stop, progress, passes * n)
        if sent < n:
            break
        passes += 1
        sent = 0
    elapsed = (time.perf_counter_ns() - t0) / 1e9
    per_topic = Counter({t: c * passes for t, c in plan.per_topic().items()})
    per_topic.update(plan.per_topic(sent))
    if progress is not None:
        progress(passes * n + sent)
    return ReplayStats(per_topic, passes, elapsed, np.frombuffer(late, dtype=np.int64).copy(),
                       interrupted=loops is None or passes < loops)


@dataclass
class ReplayOptions:
    """A replay: the recording, where its messages go, which ones and how fast."""

    recording: Path
    run: str | None = None
    """Target run id: keys ``formation/<run>/...`` (default :func:`default_run`)."""
    prefix: str | None = None
    """Full key prefix instead of ``formation/<run>`` (the CAN transport then uses ``run``)."""
    zenoh: ZenohOptions = field(default_factory=ZenohOptions)
    publish_zenoh: bool = True
    can: str | None = None
    """CAN bus spec for the frames (None: no CAN replay)."""
    selection: Selection = field(default_factory=Selection)
    rate: float = 1.0
    loops: int | None = 1
    delay: float = 0.0
    stop: threading.Event = field(default_factory=threading.Event)


def resolve_target(opts: ReplayOptions, recorded_run: str | None) -> tuple[str, str]:
    """``(key prefix, run id)`` of a replay: the prefix the messages go under, the run of the CAN bus."""
    if opts.run is not None:
        try:
            check_run_id(opts.run)
        except ValueError as err:
            raise ReplayError(f"--run: {err}") from None
    if opts.prefix is not None:
        prefix = check_prefix(opts.prefix)
        head, _, rest = prefix.partition("/")
        run = opts.run or (rest if head == PREFIX and rest and "/" not in rest else default_run(recorded_run))
        return prefix, run
    run = opts.run or default_run(recorded_run)
    return f"{PREFIX}/{run}", run


def _can_over_zenoh(spec: str | None) -> bool:
    """Whether the CAN spec resolves to the Zenoh transport (which then shares the replay's session)."""
    if spec is None:
        return False
    kind, _ = parse_can_spec(spec)
    return kind == "zenoh" or (kind == "auto" and socketcan_available(AUTO_IFACE) is not None)


def _where(opts: ZenohOptions) -> str:
    """How the replay's session joins Zenoh, for messages."""
    if opts.mode == "router":
        return "router listening on " + ", ".join(opts.listen)
    return "client of " + ", ".join(opts.connect)


def prepare(opts: ReplayOptions) -> Plan:
    """Check the options and load the plan (before anything connects); ReplayError or RecordingError if unusable."""
    if not opts.publish_zenoh and opts.can is None:
        raise ReplayError("nothing to replay: --no-zenoh and no --can SPEC")
    if opts.can is not None:
        try:
            parse_can_spec(opts.can)
        except ValueError as err:
            raise ReplayError(str(err)) from None
    if opts.rate < 0:
        raise ReplayError(f"--rate {opts.rate:g}: use a factor > 0 (1 = real time), or 0 for as fast as possible")
    if opts.loops is not None and opts.loops < 1:
        raise ReplayError(f"--loops {opts.loops}: at least 1")
    started = time.perf_counter()
    plan = load_plan(opts.recording, opts.selection, zenoh_topics=opts.publish_zenoh, can_frames=opts.can is not None)
    plan.load_seconds = time.perf_counter() - started
    resolve_target(opts, plan.recorded_run)
    return plan


def _clean(err: Exception) -> str:
    """Zenoh's error text without the Rust source location it ends with."""
    return re.sub(r" at /\S+\.rs:\d+\.?$", "", str(err))


class Replayer:
    """A replay's open transports: a Zenoh publisher per topic and the CAN bus. Use as a context manager.

    Entering connects (ReplayError if a transport cannot be opened), :meth:`play` sends, leaving
    closes everything (bus, publishers, then the session), however the play ended.
    """

    def __init__(self, opts: ReplayOptions, plan: Plan | None = None, *, say: Callable[[str], None] | None = None) -> None:
        self.opts = opts
        self.plan = plan or prepare(opts)
        self.prefix, self.run = resolve_target(opts, self.plan.recorded_run)
        self._say = say or (lambda line: None)
        self._session: zenoh.Session | None = None
        self._bus: can.BusABC | None = None
        self._publishers: list[zenoh.Publisher] = []
        self._sinks: list[Send] = []

    def __enter__(self) -> "Replayer":
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _open(self) -> None:
        opts, plan = self.opts, self.plan
        if plan.recorded_run is not None and self.prefix == f"{PREFIX}/{plan.recorded_run}":
            self._say(f"note: publishing into the recorded run's own key space {self.prefix}/ (as asked)")
        zenoh_topics = [t for t, c in zip(plan.topics, plan.is_can) if not c]
        can_topics = [t for t, c in zip(plan.topics, plan.is_can) if c]
        if zenoh_topics or (can_topics and _can_over_zenoh(opts.can)):
            try:
                self._session = open_session(opts.zenoh)
            except zenoh.ZError as err:
                raise ReplayError(f"Zenoh session ({_where(opts.zenoh)}): {_clean(err)}") from None
            if zenoh_topics:
                self._say(f"Zenoh: {_where(opts.zenoh)}, {len(zenoh_topics)} topics under {self.prefix}/")
        if can_topics:
            assert opts.can is not None
            try:
                self._bus, transport = open_can_bus(opts.can, run=self.run, zenoh_options=opts.zenoh,
                                                    session=self._session)
            except (ValueError, can.CanError, zenoh.ZError) as err:
                text = _clean(err)
                raise ReplayError(text if text.startswith("CAN bus") else f"CAN bus {opts.can}: {text}") from None
            self._say(f"CAN: {', '.join(can_topics)} -> {transport}")
        for topic, is_can in zip(plan.topics, plan.is_can):
            if is_can:
                assert self._bus is not None
                self._sinks.append(can_sender(self._bus))
            else:
                assert self._session is not None
                pub = self._session.declare_publisher(f"{self.prefix}/{topic}",
                                                      congestion_control=zenoh.CongestionControl.BLOCK)
                self._publishers.append(pub)
                self._sinks.append(pub.put)

    def play(self, progress: Callable[[int, int | None], None] | None = None) -> ReplayStats:
        """Send the plan as the options say; ``progress(done, total)`` now and then (total None when looping forever)."""
        opts = self.opts
        total = None if opts.loops is None else len(self.plan.items) * opts.loops
        report = None if progress is None else (lambda done: progress(done, total))
        try:
            stats = play(self.plan, self._sinks, rate=opts.rate, loops=opts.loops, stop=opts.stop,
                         delay=opts.delay, progress=report)
        except (can.CanError, zenoh.ZError) as err:
            raise ReplayError(f"sending failed: {_clean(err)}") from None
        self.drain()
        stats.load_seconds = self.plan.load_seconds
        return stats

    def drain(self) -> None:
        """Return once everything put has left this process, so that closing the session loses nothing.

        Closing at once would drop the tail of a fast replay: Zenoh sends its close message at
        control priority, ahead of the data batches still queued. A client asks the router a
        query at the lowest priority, which the link sends only after every queued message of
        every higher priority, and waits for the router's answer; a router (``--listen``) or
        peer has no such round trip and waits :data:`ROUTER_LINGER` s instead.
        """
        if self._session is None:
            return
        if self.opts.zenoh.mode != "client":
            time.sleep(ROUTER_LINGER)
            return
        try:
            for _ in self._session.get(f"{self.prefix}/replay-drain/{self._session.zid()}", timeout=DRAIN_TIMEOUT,
                                       priority=zenoh.Priority.BACKGROUND):
                pass
        except zenoh.ZError as err:
            raise ReplayError(f"Zenoh: the router did not confirm the last messages: {_clean(err)}") from None

    def close(self) -> None:
        """Shut the bus down, withdraw the publishers, close the session. Idempotent."""
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()
        for pub in self._publishers:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        self._publishers = []
        session, self._session = self._session, None
        if session is not None:
            session.close()


def replay(opts: ReplayOptions, plan: Plan | None = None, *, progress: Callable[[int, int | None], None] | None = None,
           say: Callable[[str], None] | None = None) -> ReplayStats:
    """Connect, play ``plan`` (default :func:`prepare`) and close; ``progress(done, total)``, ``say(line)`` for what it uses."""
    with Replayer(opts, plan, say=say) as replayer:
        return replayer.play(progress)


def summary_lines(stats: ReplayStats, rate: float) -> list[str]:
    """The closing lines: how much was sent how fast, and the timing error at rate > 0."""
    what = "stopped" if stats.interrupted else "replayed"
    lines = [f"{what}: {stats.messages} messages in {stats.play_seconds:.3f} s ({stats.rate:,.0f} msg/s), "
             f"{stats.passes} full pass{'es' if stats.passes != 1 else ''}; recording read in {stats.load_seconds:.2f} s"]
    timing = stats.timing_ms()
    if timing is not None:
        lines.append(f"timing at rate {rate:g}: |actual - scheduled| median {timing['median']:.3f} ms, "
                     f"p99 {timing['p99']:.3f} ms, max {timing['max']:.3f} ms")
    return lines


def summary_table(stats: ReplayStats) -> Table:
    """Messages sent per topic kind, as a rich table."""
    table = Table(title="replayed")
    table.add_column("topic")
    table.add_column("messages", justify="right")
    for kind, n in stats.kinds().items():
        table.add_row(kind, str(n))
    return table
