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
channel, ``is_rx`` False only for own frames, and ``timestamp`` = receive time
(``time.time()``); the sender's timestamp of the frame :meth:`recv` returned last is
:attr:`ZenohCanBus.last_sender_timestamp`.

Own frames: a Zenoh subscriber also receives the puts of its own session, so the sender id
in the payload, not Zenoh's locality, decides what is own. Two buses sharing one session
therefore exchange frames like two sockets on one ``vcan``, and a bus sees its own frames
only with ``receive_own_messages=True``.
"""

from __future__ import annotations

import logging
import queue
import re
import secrets
import struct
import threading
import time
from typing import Any

import can
import zenoh
from can.typechecking import CanFilters

from .keys import Keys, check_run_id
from .rejections import Rejections
from .session import ZenohOptions, open_session

log = logging.getLogger(__name__)

WIRE_VERSION = 1
HEADER = struct.Struct("<BBBxIdQ")
FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
_KNOWN_FLAGS = FLAG_EXTENDED | FLAG_REMOTE | FLAG_ERROR
MAX_DLC = 8
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFF_FFFF
DEFAULT_RX_QUEUE = 10_000
RELEASE_TIMEOUT = 5.0  # s shutdown() waits for the subscriber's callback thread to end
_CHANNEL = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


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
    flags = (
        (FLAG_EXTENDED if msg.is_extended_id else 0)
        | (FLAG_REMOTE if msg.is_remote_frame else 0)
        | (FLAG_ERROR if msg.is_error_frame else 0)
    )
    return HEADER.pack(WIRE_VERSION, flags, dlc, msg.arbitration_id, timestamp, sender) + data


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


class ZenohCanBus(can.BusABC):
    """A CAN bus whose wire is the Zenoh key ``formation/<run>/can/<channel>``.

    ``session``: use this session and leave it open on :meth:`shutdown` (the caller
    closes it, after the bus); otherwise a session is opened with
    ``open_session(zenoh_options)`` (default :class:`ZenohOptions`: a client of
    ``tcp/127.0.0.1:7447``) and closed on :meth:`shutdown`. ``bitrate`` is only recorded
    (there is no arbitration or bus load here). Received frames wait in a queue of
    ``rx_queue_size`` frames; when it is full new frames are dropped and counted in
    :attr:`dropped`, so a slow reader never blocks Zenoh's threads. ``can_filters``
    that each match one identifier become the subscription itself (see :func:`frame_key`);
    any other filters are applied in software by :class:`can.BusABC`. ``receive=False``
    makes a send-only node: no subscription at all, :meth:`recv` only times out.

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
        bitrate: int = 500_000,
        rx_queue_size: int = DEFAULT_RX_QUEUE,
        can_filters: CanFilters | None = None,
        receive: bool = True,
        **kwargs: Any,
    ) -> None:
        if session is not None and zenoh_options is not None:
            raise ValueError("give either session or zenoh_options, not both")
        if kwargs.get("fd"):
            raise ValueError("CAN FD is not supported by the zenoh CAN transport (classic CAN only)")
        if rx_queue_size < 1:
            raise ValueError(f"rx_queue_size must be >= 1, got {rx_queue_size}")
        # can.Bus() turns numeric strings from its config into ints: take them back as text.
        self.channel = check_channel(str(channel))
        self.run = check_run_id(str(run))
        self.key = Keys(self.run).can(self.channel)
        self.bitrate = bitrate
        self.receive_own_messages = receive_own_messages
        self.channel_info = f"Zenoh CAN {self.key}"
        self.dropped = 0
        """Frames lost because the receive queue was full."""
        self.malformed = 0
        """Samples on the key that were not valid frames (ignored)."""
        self._rejections = Rejections(log, self.channel_info)
        self.last_sender_timestamp: float | None = None
        """The sender's time.time() at send of the frame :meth:`recv` returned last."""
        self._sender = secrets.randbits(64)
        self._rx: queue.Queue[tuple[can.Message, float]] = queue.Queue(maxsize=rx_queue_size)
        self._released = threading.Event()
        self._release_lock = threading.Lock()
        self._rx_thread: threading.Thread | None = None
        self._owns_session = session is None
        self._session = session if session is not None else open_session(zenoh_options or ZenohOptions())
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        try:
            # Each callback runs on a Python thread of its own (non-daemon: shutdown() must
            # run for the process to exit). Measured here it beats running on Zenoh's network
            # thread (indirect=False, unstable API): half the latency, twice the rate, and a
            # busy GIL does not stall the session's other traffic.
            keys = subscription_keys(self.key, can_filters) if receive else []
            self._pending_release = len(keys)
            if not keys:
                self._released.set()
            for key in keys:
                self._subscribers.append(self._session.declare_subscriber(
                    key, zenoh.handlers.Callback(self._on_sample, self._on_released)))
        except BaseException:
            if self._owns_session:
                self._session.close()
            raise
        self._can_protocol = can.CanProtocol.CAN_20
        super().__init__(channel=self.channel, can_filters=can_filters, **kwargs)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: rebuild the frame and enqueue it, never blocking."""
        received = time.time()
        self._rx_thread = threading.current_thread()
        try:
            flags, dlc, can_id, sender, sent, data = decode_frame(sample.payload.to_bytes())
        except ValueError as exc:
            self.malformed += 1
            self._rejections.reject("malformed", f"{self.key}: {exc}")
            return
        own = sender == self._sender
        if own and not self.receive_own_messages:
            return
        msg = can.Message(
            timestamp=received,
            arbitration_id=can_id,
            is_extended_id=bool(flags & FLAG_EXTENDED),
            is_remote_frame=bool(flags & FLAG_REMOTE),
            is_error_frame=bool(flags & FLAG_ERROR),
            channel=self.channel,
            dlc=dlc,
            data=data,
            is_rx=not own,
        )
        try:
            self._rx.put_nowait((msg, sent))
        except queue.Full:
            self.dropped += 1

    def _on_released(self) -> None:
        """Zenoh calls this last on a callback thread, once its subscriber is undeclared."""
        self._rx_thread = threading.current_thread()
        with self._release_lock:
            self._pending_release -= 1
            if self._pending_release <= 0:
                self._released.set()

    def _publisher_for(self, msg: can.Message) -> zenoh.Publisher:
        key = frame_key(self.key, msg.arbitration_id, msg.is_extended_id)
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                priority=zenoh.Priority.REAL_TIME,
                express=False,  # batched under load: same round trip, several times the rate
            )
        return pub

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            msg, sent = self._rx.get(timeout=timeout)
        except queue.Empty:
            return None, False
        self.last_sender_timestamp = sent
        return msg, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish ``msg`` (reliable, blocking congestion control; ``timeout`` is not used).

        Raises ValueError for frames classic CAN cannot carry, CanOperationError after
        :meth:`shutdown` or if Zenoh refuses the put.
        """
        if self._is_shutdown:
            raise can.CanOperationError(f"{self.channel_info}: bus is shut down")
        payload = encode_frame(msg, self._sender, time.time())
        try:
            self._publisher_for(msg).put(payload)
        except zenoh.ZError as exc:
            raise can.CanOperationError(f"{self.channel_info}: {exc}") from exc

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
