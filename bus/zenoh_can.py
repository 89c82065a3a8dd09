"""A python-can interface that carries CAN frames over Zenoh: the fallback where there is no SocketCAN.

The kernels the project builds and tests on often have no CAN support (AF_CAN gives errno
97, ``vcan`` cannot be created), python-can's ``virtual`` bus reaches only its own process
and ``udp_multicast`` would multicast out of the default interface. :class:`ZenohCanBus`
keeps python-can's model (one :class:`can.BusABC`, many transports) and puts each frame on
the run's key ``formation/<run>/can/<channel>/<id>`` (:meth:`formation.bus.keys.Keys.can`;
``<id>`` the identifier in hex, 3 digits for standard and 8 for extended ones),
through a session opened by :func:`formation.bus.session.open_session` (loopback
endpoints, no multicast scouting, no gossip). Every bus on that key receives the frame,
as every node on a CAN wire does. A bus whose ``can_filters`` all match single
identifiers subscribes to just those keys, so the router drops the rest instead of every
receiver decoding every frame (what a hardware acceptance filter does).

Wire format of one frame (one Zenoh sample, little-endian, 24-byte header then data)::

    offset size  field
    0      1     version    1
    1      1     flags      0x01 extended id, 0x02 remote frame (RTR), 0x04 error frame;
                            other bits must be 0
    2      1     dlc        0..8
    3      1     reserved   0
    4      4     can_id     uint32, the 11- or 29-bit identifier (no flag bits in it)
    8      8     timestamp  float64, the sender's time.time() when it sent the frame
    16     8     sender     uint64, random id of the sending bus (own-frame filtering)
    24     n     data       n = dlc for data frames, 0 for remote frames

CAN FD is not supported: sending an FD frame raises ``ValueError``, as does an id out of
range or more than 8 data bytes, so what crosses this bus is exactly what a classic
SocketCAN ``vcan`` would carry. Received messages have ``channel`` set to the bus's
channel, ``is_rx`` False only for own frames, and ``timestamp`` = when the frame won the
emulated wire (``time.time()`` clock, not before its sender's timestamp; on an idle bus about
when it was sent); the sender's timestamp of the frame :meth:`recv` returned last is
:attr:`ZenohCanBus.last_sender_timestamp`.

Own frames: a Zenoh subscriber also receives the puts of its own session, so the sender id
in the payload, not Zenoh's locality, decides what is own. Two buses sharing one session
therefore exchange frames like two sockets on one ``vcan``, and a bus sees its own frames
only with ``receive_own_messages=True``.

The wire has a bitrate (docs/can.md). Zenoh carries a hundred times what a 500 kbit/s bus
can, and a sender cannot be trusted to keep to the bus's rate, so each receiving bus keeps
its own emulation of the wire (:class:`Wire`): a frame occupies it for its unstuffed bit
time (:func:`formation.bus.can_frames.frame_bits`), frames that arrive while it is busy wait
and the lowest arbitration id goes next, as arbitration decides on a real bus (one node's
frames in the order it sent them: one transmit queue), and a frame
that would wait behind more than ``rx_backlog`` seconds of others is dropped and counted
as overload: the highest id waiting goes first, so a flood on a high id never displaces a
lower one. A frame is delivered when it wins the wire, so an idle bus adds no latency and
no receiver gets more frames than the bus could have carried in that time. The wire runs
on the senders' send times (the header's timestamp, at most RX_LAG s back), so a receiver
whose callback lags behind is not misled into dropping real frames. The callback
that does this decodes the 24-byte header only and drops before building a message, so a
flood costs the receiving process little. A receiver filtered to some ids (a hardware
acceptance filter) is offered and sees the load of those ids only. Senders keep to the bitrate
too, as a blocking CAN socket does: :meth:`ZenohCanBus.send` waits while its own frames
would be more than TX_BACKLOG s ahead of the wire, so an honest node's burst is never
lost (``paced=False``: a node that ignores the bus, for flood tests).
"""

from __future__ import annotations

import bisect
import logging
import re
import secrets
import struct
import threading
import time
from collections import deque
from typing import Any, Literal

import can
import zenoh
from can.typechecking import CanFilters

from .can_frames import BAUDRATE, FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, frame_bits, frame_flags
from .keys import Keys, check_run_id
from .rejections import Rejections
from .session import ZenohOptions, open_session

log = logging.getLogger(__name__)

WIRE_VERSION = 1
HEADER = struct.Struct("<BBBxIdQ")
_unpack_header = HEADER.unpack_from
_unpack_time = struct.Struct("<d").unpack_from
_KNOWN_FLAGS = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR
MAX_DLC = 8
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFF_FFFF
DEFAULT_RX_QUEUE = 10_000
RX_BACKLOG = 0.05  # s of wire time frames may wait behind before the highest id waiting is dropped (overload)
TX_BACKLOG = 0.01  # s a paced sender's own frames may be ahead of the wire before send() waits
RX_LAG = 5.0  # s a receiver may fall behind its frames' send times and still judge them by those
POLL_PERIOD = 0.0005  # s between polls of a polled bus's recv with a timeout
TAKE_AT = 256  # payloads the callback keeps before it runs the wire itself (a reader that is not reading)
RELEASE_TIMEOUT = 5.0  # s shutdown() waits for the subscriber's callback thread to end
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def _send_time(payload: bytes) -> float:
    """The sender's timestamp in a frame's header (0 for a payload too short to have one: malformed)."""
    return _unpack_time(payload, 8)[0] if len(payload) >= HEADER.size else 0.0


def frame_key(channel_key: str, can_id: int, extended: bool) -> str:
    """Key of the frames with one identifier: ``<channel key>/<id>`` (hex: 3 digits standard, 8 extended)."""
    return f"{channel_key}/{can_id:08x}" if extended else f"{channel_key}/{can_id:03x}"


def subscription_keys(channel_key: str, can_filters: CanFilters | None) -> list[str]:
    """The keys to subscribe for ``can_filters``: one per exact-id filter, else the whole channel."""
    if not can_filters:
        return [f"{channel_key}/*"]
    keys = []
    for f in can_filters:
        ext = f.get("extended")
        full = MAX_EXTENDED_ID if ext else MAX_STANDARD_ID
        if ext is None or (f["can_mask"] & full) != full:
            return [f"{channel_key}/*"]  # not a single identifier: receive all, filter in software
        keys.append(frame_key(channel_key, f["can_id"] & full, bool(ext)))
    return keys


def check_channel(channel: str) -> str:
    """A channel is one key chunk: 1-64 letters, digits, '_', '.' or '-' (no '/' or wildcards)."""
    if not _CHANNEL.match(channel):
        raise ValueError(f"CAN channel {channel!r}: use 1-64 letters, digits, '_', '.' or '-'")
    return channel


def encode_frame(msg: can.Message, sender: int, timestamp: float) -> bytes:
    """The wire bytes of ``msg`` (see the module docstring); ValueError if classic CAN cannot carry it."""
    if msg.is_fd:
        raise ValueError("CAN FD frames are not supported by the zenoh CAN transport (classic CAN only)")
    limit = MAX_EXTENDED_ID if msg.is_extended_id else MAX_STANDARD_ID
    if not 0 <= msg.arbitration_id <= limit:
        kind = "extended" if msg.is_extended_id else "standard"
        raise ValueError(f"arbitration id {msg.arbitration_id:#x} out of range for {kind} ids (max {limit:#x})")
    data = bytes(msg.data or b"")
    dlc = msg.dlc
    if not 0 <= dlc <= MAX_DLC or len(data) > MAX_DLC:
        raise ValueError(f"classic CAN carries at most {MAX_DLC} bytes (dlc {dlc}, {len(data)} data bytes)")
    if msg.is_remote_frame:
        data = b""
    elif len(data) > dlc:
        raise ValueError(f"{len(data)} data bytes do not fit dlc {dlc}")
    else:
        data = data.ljust(dlc, b"\0")  # as SocketCAN sends dlc bytes
    return HEADER.pack(WIRE_VERSION, frame_flags(msg), dlc, msg.arbitration_id, timestamp, sender) + data


def decode_frame(payload: bytes) -> tuple[int, int, int, int, float, bytes]:
    """``(flags, dlc, can_id, sender, sender_timestamp, data)`` of wire bytes; ValueError if malformed."""
    if len(payload) < HEADER.size:
        raise ValueError(f"frame of {len(payload)} bytes is shorter than the {HEADER.size}-byte header")
    version, flags, dlc, can_id, timestamp, sender = HEADER.unpack_from(payload)
    data = payload[HEADER.size:]
    if version != WIRE_VERSION:
        raise ValueError(f"wire version {version}, expected {WIRE_VERSION}")
    if flags & ~_KNOWN_FLAGS or dlc > MAX_DLC:
        raise ValueError(f"bad flags {flags:#x} or dlc {dlc}")
    if len(data) != (0 if flags & FLAG_REMOTE else dlc):
        raise ValueError(f"{len(data)} data bytes for dlc {dlc}")
    return flags, dlc, can_id, sender, timestamp, data


def arbitration_key(can_id: int, extended: bool, remote: bool) -> int:
    """Arbitration order of a frame, lower wins: the bits a controller sends from the id to RTR, 0 dominant.

    Standard: ID10-0, RTR, IDE=0; extended: ID28-18, SRR=1, IDE=1, ID17-0, RTR. So a standard
    frame beats an extended one of the same base id, and a data frame the remote frame of its id.
    """
    if extended:
        return (can_id >> 18) << 21 | 3 << 19 | (can_id & 0x3FFFF) << 1 | int(remote)
    return can_id << 21 | int(remote) << 20


_BITS = {(ext, dlc): frame_bits(dlc, ext)[0] for ext in (False, True) for dlc in range(MAX_DLC + 1)}


def frame_times(bitrate: int) -> dict[tuple[int, int], float]:
    """Seconds a classic frame (extended 0/1, data bytes) takes on the wire at ``bitrate``, unstuffed: the least it can."""
    return {(int(ext), dlc): bits / bitrate for (ext, dlc), bits in _BITS.items()}


class Wire:
    """One receiver's emulation of a CAN wire: a frame takes its bit time, the lowest id waiting goes next,
    and a frame that would wait behind more than ``backlog`` s of others is dropped (overload, highest id first).

    A node's own frames leave in the order it sent them (one transmit queue, as SocketCAN
    has): a frame waits behind its sender's earlier frames, so it competes with at least
    their arbitration key. Times are time.monotonic() seconds. Not thread-safe: the bus calls
    it under its lock.
    """

    def __init__(self, backlog: float = RX_BACKLOG) -> None:
        self.backlog = backlog
        self.free_at = 0.0  # when the frame on the wire ends
        # (arbitration key, arrival number, arrival, duration, sender, item), in arbitration order
        self._waiting: list[tuple[int, int, float, float, int, tuple]] = []
        self._waiting_time = 0.0  # wire time of the frames waiting
        self._senders: dict[int, list] = {}  # sender -> [frames waiting, key of its last one]
        self._arrivals = 0
        self.overload = 0
        """Frames dropped because the bus could not have carried them (they never reach the receiver)."""

    def offer(self, key: int, duration: float, now: float, item: tuple, out: deque, sender: int = 0) -> None:
        """A frame arrives at ``now``: onto the wire (appended to ``out`` with its start) if it is free, else wait or drop."""
        self.advance(now, out)
        waiting = self._waiting
        if not waiting and self.free_at <= now:
            self.free_at = now + duration
            out.append((now, item))
            return
        queued = self._senders.get(sender)
        if queued is not None and queued[1] > key:
            key = queued[1]  # behind its sender's earlier frame: no overtaking within one node
        if self._waiting_time + duration > self.backlog and (not waiting or key >= waiting[-1][0]):
            self.overload += 1  # the flood's usual case: it loses to everything waiting (a later arrival loses a tie)
            return
        self._arrivals += 1
        bisect.insort(waiting, (key, self._arrivals, now, duration, sender, item))
        if queued is None:
            self._senders[sender] = [1, key]
        else:
            queued[0] += 1
            queued[1] = key
        self._waiting_time += duration
        while self._waiting_time > self.backlog:
            dropped = waiting.pop()
            self._waiting_time -= dropped[3]
            self._gone(dropped[4])
            self.overload += 1

    def _gone(self, sender: int) -> None:
        """One of ``sender``'s waiting frames left (on the wire or dropped)."""
        queued = self._senders[sender]
        queued[0] -= 1
        if not queued[0]:
            del self._senders[sender]

    def advance(self, now: float, out: deque) -> None:
        """Put on the wire, lowest arbitration key first, each waiting frame whose turn came by ``now``."""
        waiting = self._waiting
        while waiting and self.free_at <= now:
            _, _, arrival, duration, sender, item = waiting.pop(0)
            start = max(self.free_at, arrival)
            self.free_at = start + duration
            self._waiting_time -= duration
            self._gone(sender)
            out.append((start, item))
        if not waiting:
            self._waiting_time = 0.0  # no float drift left over

    def next_turn(self) -> float | None:
        """When the next waiting frame gets the wire; None if nothing waits."""
        return self.free_at if self._waiting else None


class ZenohCanBus(can.BusABC):
    """A CAN bus whose wire is the Zenoh key ``formation/<run>/can/<channel>``, at ``bitrate`` bit/s.

    ``session``: use this session and leave it open on :meth:`shutdown` (the caller
    closes it, after the bus); otherwise a session is opened with
    ``open_session(zenoh_options)`` (default :class:`ZenohOptions`: a client of
    ``tcp/127.0.0.1:7447``) and closed on :meth:`shutdown`. ``bitrate`` (default the DBC's,
    500 kbit/s) is the emulated wire's (see the module docstring): what arrives faster than
    it carries waits, lowest id first, up to ``rx_backlog`` s, and beyond that is dropped and
    counted in :attr:`dropped_overload`; :meth:`send` keeps to it unless ``paced=False``.
    Delivered frames wait for :meth:`recv` in a queue of ``rx_queue_size`` frames; when it is
    full new frames are dropped and counted in :attr:`dropped_queue_full`, so a slow reader
    never blocks Zenoh's threads. ``can_filters`` that each match one identifier become the
    subscription itself (see :func:`frame_key`); any other filters are applied in software by
    :class:`can.BusABC` (after the wire: those frames still took their time on it).
    ``receive=False`` makes a send-only node: no subscription at all, :meth:`recv` only times out.
    ``polled=True`` is for a reader that polls (``recv(timeout=0)``: the recorder, the realtime
    plant at each step): frames then wait in Zenoh's own queue (``rx_queue_size`` each
    subscription; when full, Zenoh holds the sender back) and no Python thread is woken per
    frame, the most a callback costs; ``recv`` with a timeout polls every POLL_PERIOD s. After
    each poll its wire runs to the reader's clock, so frames already on the bus are delivered at
    once (a reader with deadlines: the realtime plant). ``polled="record"`` is for a reader that
    only records (the recorder): its wire runs on the newest send time taken in, as a callback
    reader's does, so frames still on their way when it polls (a flood backs the router up by
    tens of ms) are judged by when they were sent, not queued behind frames it already let through.

    Frames published before another bus's subscription has reached the network are not
    delivered to it (as on a wire a node that is not up yet misses frames): wait for a
    first frame from the other side before relying on delivery.
    """

    def __init__(
        self,
        channel: str = "can0",
        *,
        run: str,
        session: zenoh.Session | None = None,
        zenoh_options: ZenohOptions | None = None,
        receive_own_messages: bool = False,
        bitrate: int = BAUDRATE,
        rx_queue_size: int = DEFAULT_RX_QUEUE,
        rx_backlog: float = RX_BACKLOG,
        paced: bool = True,
        can_filters: CanFilters | None = None,
        receive: bool = True,
        polled: bool | Literal["record"] = False,
        **kwargs: Any,
    ) -> None:
        if session is not None and zenoh_options is not None:
            raise ValueError("give either session or zenoh_options, not both")
        if kwargs.get("fd"):
            raise ValueError("CAN FD is not supported by the zenoh CAN transport (classic CAN only)")
        if rx_queue_size < 1:
            raise ValueError(f"rx_queue_size must be >= 1, got {rx_queue_size}")
        if not 0 < int(bitrate) <= 1_000_000:
            raise ValueError(f"bitrate must be 1..1000000 bit/s (classic CAN), got {bitrate}")
        if not rx_backlog > 0:
            raise ValueError(f"rx_backlog must be > 0 s, got {rx_backlog}")
        # can.Bus() turns numeric strings from its config into ints: take them back as text.
        self.channel = check_channel(str(channel))
        self.run = check_run_id(str(run))
        self.key = Keys(self.run).can(self.channel)
        self.bitrate = int(bitrate)
        self.receive_own_messages = receive_own_messages
        self.channel_info = f"Zenoh CAN {self.key}"
        self.paced = paced
        self.received = 0
        """Frames :meth:`recv` returned (before python-can's software filters)."""
        self.dropped_queue_full = 0
        """Frames the wire delivered but the full receive queue could not take (a reader too slow)."""
        self.malformed = 0
        """Samples on the key that were not valid frames (ignored)."""
        self.sent = 0
        """Frames :meth:`send` published."""
        self._lag = 0.0  # how far behind its sender the callback got the frame taken in last, s
        self.lag_max = 0.0
        """Longest a frame waited from its sender's send until this bus took it in, s (up to RX_LAG)."""
        self.send_failed = 0
        """Frames :meth:`send` refused: the wire stayed busy past its timeout, or Zenoh refused the put."""
        self._rejections = Rejections(log, self.channel_info)
        self.last_sender_timestamp: float | None = None
        """The sender's time.time() at send of the frame :meth:`recv` returned last."""
        self._sender = secrets.randbits(64)
        # time.time() - time.monotonic(), once: two clocks read apart (a thread switch between the reads) made
        # frame times that went backwards; with one offset they follow the wire's order.
        self._wall_offset = time.time() - time.monotonic()
        self._times = frame_times(self.bitrate)
        self._wire = Wire(rx_backlog)
        # (payload, when the callback got it; None when polled) not yet through the wire
        self._inbox: deque[tuple[bytes, float | None]] = deque()
        self._rx: deque[tuple[float, tuple]] = deque()  # frames that won the wire, for recv
        self._rx_size = rx_queue_size
        self._take_at = min(TAKE_AT, rx_queue_size)
        self._lock = threading.Lock()  # the wire's and the queues' (reader, and the callback when nobody reads)
        self._cond = threading.Condition()  # only for a reader waiting in recv
        self._waiting = False
        self._tx_lock = threading.Lock()
        self._tx_free_at = 0.0
        self._released = threading.Event()
        self._release_lock = threading.Lock()
        self._rx_thread: threading.Thread | None = None
        self._owns_session = session is None
        self._session = session if session is not None else open_session(zenoh_options or ZenohOptions())
        self._publishers: dict[tuple[int, bool], zenoh.Publisher] = {}  # by (arbitration id, extended)
        self._subscribers: list[zenoh.Subscriber] = []
        try:
            # Each callback runs on a Python thread of its own (non-daemon: shutdown() must
            # run for the process to exit). Measured here it beats running on Zenoh's network
            # thread (indirect=False, unstable API): half the latency, twice the rate, and a
            # busy GIL does not stall the session's other traffic.
            keys = subscription_keys(self.key, can_filters) if receive else []
            # Exact-id subscriptions are the filters: python-can need not check them again.
            self._filtered = bool(can_filters) and not any(k.endswith("/*") for k in keys)
            self._polled = bool(polled)
            self._on_send_times = polled == "record"  # the wire follows the senders' clock (see the docstring)
            self._pending_release = 0 if polled else len(keys)
            if not self._pending_release:
                self._released.set()
            for key in keys:
                handler = (zenoh.handlers.FifoChannel(rx_queue_size) if polled
                           else zenoh.handlers.Callback(self._on_sample, self._on_released))
                self._subscribers.append(self._session.declare_subscriber(key, handler))
        except BaseException:
            if self._owns_session:
                self._session.close()
            raise
        self._can_protocol = can.CanProtocol.CAN_20
        self._subscribed_filters = can_filters
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _apply_filters(self, filters: CanFilters | None) -> None:
        """Filters other than those subscribed to (set_filters later) are checked in software again."""
        self._filtered = self._filtered and filters == self._subscribed_filters

    @property
    def dropped_overload(self) -> int:
        """Frames dropped because the bus could not have carried them in time (a real bus never delivers them)."""
        with self._lock:
            self._take()
        return self._wire.overload

    @property
    def dropped(self) -> int:
        """Every frame this bus lost on receive: bus overload and full receive queue."""
        with self._lock:
            self._take()
        return self._wire.overload + self.dropped_queue_full

    def counts(self) -> dict[str, int]:
        """The bus's frame counters by name, as ChannelLoad reports them (what arrived so far taken in first)."""
        with self._lock:
            self._take()
        return {"received": self.received, "sent": self.sent, "dropped_overload": self.dropped_overload,
                "dropped_queue_full": self.dropped_queue_full, "malformed": self.malformed,
                "send_failed": self.send_failed}

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: keep the payload, wake a waiting reader; the reader does the rest (see _take).

        The least a callback can do: decoding and the wire here took a second thread's work
        and a lock per frame (82 us of CPU per frame received, against 17 us for this).
        """
        inbox = self._inbox
        inbox.append((sample.payload.to_bytes(), time.time()))
        if len(inbox) >= self._take_at:  # nobody reads: the wire goes on here, as a controller's does without software
            with self._lock:
                self._take()
        if self._waiting:
            with self._cond:
                self._cond.notify()

    def _take(self) -> None:
        """Offer what the callback kept to the wire, in the order it came (under the lock).

        The wire runs on send times (the sender's clock: one host), so frames that waited in
        this process behind a busy GIL are judged by when they were on the bus, not bunched
        up as they are read; a sender's stamp counts at most RX_LAG s back, never ahead.
        """
        inbox, wire, rx, times = self._inbox, self._wire, self._rx, self._times
        if self._polled and not self._is_shutdown:
            self._pull()
        now = time.monotonic()
        offset = self._wall_offset
        lag = self._lag
        newest = 0.0  # the latest send time taken in now (the senders' time.time())
        while inbox:
            payload, got = inbox.popleft()
            try:
                version, flags, dlc, can_id, sent, sender = _unpack_header(payload)
            except struct.error:
                version = flags = dlc = 0xFF  # too short: decode_frame says so
            if (version != WIRE_VERSION or flags & ~_KNOWN_FLAGS or dlc > MAX_DLC
                    or len(payload) != HEADER.size + (0 if flags & FLAG_REMOTE else dlc)):
                self._malformed(payload)
                continue
            own = sender == self._sender
            if own and not self.receive_own_messages:
                continue
            remote = flags & FLAG_REMOTE
            if flags & FLAG_EXTENDED:
                key = arbitration_key(can_id, True, bool(remote))
            else:
                key = can_id << 21 | bool(remote) << 20
            age = now - (sent - offset)  # how long ago it was sent: its arrival on the wire's clock is now - age
            if not 0.0 <= age <= RX_LAG:  # NaN, ahead of this clock or too far back
                age = RX_LAG if age > RX_LAG else 0.0
            if age > self.lag_max:
                self.lag_max = age
            # How far behind its sender the callback got it (a polled reader takes all there is: none)
            lag = 0.0 if got is None else min(max(got - sent, 0.0), RX_LAG)
            if sent > newest:
                newest = sent
            wire.offer(key, times[flags & FLAG_EXTENDED, 0 if remote else dlc], now - age,
                       (flags, dlc, can_id, payload, sent, own), rx, sender)
        if self._on_send_times and newest:
            lag = min(max(time.time() - newest, 0.0), RX_LAG)
        self._lag = lag
        # The wire's clock is the send time of what was read last: a reader that lags gets
        # no more frames than the bus carried while they were sent.
        wire.advance(now - lag, rx)
        self._trim()

    def _pull(self) -> None:
        """Move what waits in the subscriptions' queues to the inbox, in send order across them (polled)."""
        inbox = self._inbox
        subs = self._subscribers
        for sub in subs:
            while (sample := sub.try_recv()) is not None:
                inbox.append((sample.payload.to_bytes(), None))
        if len(subs) > 1 and len(inbox) > 1:
            ordered = sorted(inbox, key=lambda item: _send_time(item[0]))
            inbox.clear()
            inbox.extend(ordered)

    def _malformed(self, payload: bytes) -> None:
        """Count and note a sample that is no frame."""
        self.malformed += 1
        try:
            decode_frame(payload)
            why = "not a frame"
        except ValueError as exc:
            why = str(exc)
        self._rejections.reject("malformed", f"{self.key}: {why}")

    def _trim(self) -> None:
        """Drop what the receive queue cannot hold, newest first."""
        rx = self._rx
        while len(rx) > self._rx_size:
            rx.pop()
            self.dropped_queue_full += 1

    def _on_released(self) -> None:
        """Zenoh calls this last on a callback thread, once its subscriber is undeclared."""
        self._rx_thread = threading.current_thread()
        with self._release_lock:
            self._pending_release -= 1
            if self._pending_release <= 0:
                self._released.set()

    def _publisher_for(self, msg: can.Message) -> zenoh.Publisher:
        ident = (msg.arbitration_id, msg.is_extended_id)
        pub = self._publishers.get(ident)
        if pub is None:
            pub = self._publishers[ident] = self._session.declare_publisher(
                frame_key(self.key, *ident),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                priority=zenoh.Priority.REAL_TIME,
                express=False,  # batched under load: same round trip, several times the rate
            )
        return pub

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        rx = self._rx
        while True:
            with self._lock:
                self._take()
                item = rx.popleft() if rx else None
            if item is not None:
                start, (flags, dlc, can_id, payload, sent, own) = item
                break
            now = time.monotonic()
            wait = None if deadline is None else deadline - now
            if wait is not None and wait <= 0:
                return None, False
            turn = self._wire.next_turn()
            if turn is not None:  # a frame waits for the wire: nothing can come before its turn, no wake-up needed
                turn += self._lag
                time.sleep(max(turn - now, 0.0) if wait is None else min(wait, max(turn - now, 0.0)))
                continue
            if self._polled:
                time.sleep(POLL_PERIOD if wait is None else min(wait, POLL_PERIOD))
                continue
            with self._cond:
                self._waiting = True
                if not self._inbox:
                    self._cond.wait(wait)
                self._waiting = False
        self.received += 1
        self.last_sender_timestamp = sent
        msg = can.Message(
            timestamp=start + self._wall_offset,  # when it won the wire: not before it was sent, by this clock
            arbitration_id=can_id,
            is_extended_id=bool(flags & FLAG_EXTENDED),
            is_remote_frame=bool(flags & FLAG_REMOTE),
            is_error_frame=bool(flags & FLAG_ERROR),
            channel=self.channel,
            dlc=dlc,
            data=payload[HEADER.size:],
            is_rx=not own,
        )
        return msg, self._filtered

    def drain(self, limit: int) -> list[tuple[float, int, int, int, bytes]]:
        """Up to ``limit`` frames the wire has delivered, at once, as ``(timestamp, can_id, flags, dlc, data)``.

        For a reader that keeps frames in bulk (the recorder): no :class:`can.Message` per
        frame and one lock for all. ``timestamp`` and ``flags`` as :meth:`recv` and the wire
        format have them; own frames only with ``receive_own_messages``; python-can's
        software filters are not applied (a bus for this has none). Never waits.
        """
        out: list[tuple[float, int, int, int, bytes]] = []
        offset, size = self._wall_offset, HEADER.size
        with self._lock:
            self._take()
            rx = self._rx
            for _ in range(min(limit, len(rx))):
                start, (flags, dlc, can_id, payload, sent, own) = rx.popleft()
                out.append((start + offset, can_id, flags, dlc, payload[size:]))
        if out:
            self.received += len(out)
            self.last_sender_timestamp = sent
        return out

    def _pace(self, msg: can.Message, timeout: float | None) -> None:
        """Wait, as a blocking CAN socket does, while this node's frames are more than TX_BACKLOG s ahead of the wire."""
        duration = self._times[int(msg.is_extended_id), 0 if msg.is_remote_frame else msg.dlc]
        with self._tx_lock:  # one transmit queue: concurrent senders wait in turn
            now = time.monotonic()
            start = max(self._tx_free_at, now)
            wait = start - now - TX_BACKLOG
            if wait > 0:
                if timeout is not None and wait > timeout:
                    self.send_failed += 1
                    raise can.CanOperationError(
                        f"{self.channel_info}: transmit buffer full: the {self.bitrate} bit/s bus is busy "
                        f"for {wait * 1e3:.1f} ms more than the {timeout * 1e3:.1f} ms timeout")
                time.sleep(wait)
            self._tx_free_at = start + duration

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish ``msg`` (reliable, blocking congestion control), at most at the bus's bitrate.

        A paced bus waits while its earlier frames still hold the wire for more than TX_BACKLOG s;
        ``timeout`` bounds that wait (None: as long as it takes). Raises ValueError for frames
        classic CAN cannot carry, CanOperationError after :meth:`shutdown`, if the wait would
        exceed ``timeout`` or if Zenoh refuses the put.
        """
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
        payload = encode_frame(msg, self._sender, time.time())
        if self.paced:
            self._pace(msg, timeout)
        try:
            self._publisher_for(msg).put(payload)
        except zenoh.ZError as exc:
            self.send_failed += 1
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from exc
        self.sent += 1

    def shutdown(self) -> None:
        """Stop periodic tasks, undeclare the subscriber and publisher, close an own session. Idempotent.

        Returns once the subscriber's callback thread has ended (up to RELEASE_TIMEOUT s), so
        nothing of the bus keeps the interpreter alive afterwards.
        """
        if self._is_shutdown:
            return
        super().shutdown()
        for entity in (*self._subscribers, *self._publishers.values()):
            try:
                entity.undeclare()
            except zenoh.ZError as exc:  # e.g. the caller closed the shared session first
                log.debug("%s: undeclare: %s", self.key, exc)
        if self._owns_session:
            self._session.close()
        thread = self._rx_thread
        if thread is threading.current_thread():
            return  # shut down from inside the callback: the thread ends when it returns
        if not self._released.wait(RELEASE_TIMEOUT):
            log.warning("%s: subscriber thread not released after %.0f s", self.key, RELEASE_TIMEOUT)
        elif (thread := self._rx_thread) is not None:
            thread.join(RELEASE_TIMEOUT)
