"""The recorder's CAN record: frames kept raw, in batches, while the run goes on; decoded after it.

Decoding a frame through the DBC and writing it as a message of its own cost the recorder
more per step than its whole share of the bus. So its live path takes what its bus
delivered since the last pass in one call (:func:`drain_frames`), and writes it as one
``formation.CanCapture`` on ``capture/can/<channel>``: that record is durable as soon as its
chunk is flushed, like every other channel. The decoded view, one ``formation.CanFrame``
per frame on ``can/<channel>`` (what export, replay, verify and Foxglove read), is derived
from the captures once the run is over (:class:`CaptureSpool`), and by ``formation recover``
for a recording whose recorder was killed.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

import can

from . import checks, schemas
from .can_frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, describe_frame, frame_flags
from .recording import ChannelWriter
from .spool import Spool

log = logging.getLogger(__name__)
CAPTURE_PREFIX = "capture/can/"
VIEW_PREFIX = "can/"
Frame = tuple[float, int, int, int, bytes]  # timestamp (time.time() s), id, flags, dlc, data
_ANY_RUN = checks.Limits(robots=1, obstacles=0, steps=0)  # a capture's bounds do not depend on the run


def capture_topic(channel: str) -> str:
    """Topic of a channel's raw captures."""
    return CAPTURE_PREFIX + channel


def view_topic(channel: str) -> str:
    """Topic of a channel's decoded frames (formation.CanFrame), derived from its captures."""
    return VIEW_PREFIX + channel


def drain_frames(bus: can.BusABC, limit: int) -> list[Frame]:
    """Up to ``limit`` frames waiting on ``bus``, without waiting: in bulk where the bus can (ZenohCanBus.drain).

    A receive error after some frames returns those (the next call meets the error again).
    """
    drain = getattr(bus, "drain", None)
    if drain is not None:
        return drain(limit)
    out: list[Frame] = []
    for _ in range(limit):
        try:
            msg = bus.recv(timeout=0.0)
        except can.CanError:
            if out:
                return out
            raise
        if msg is None:
            break
        flags = frame_flags(msg)
        out.append((msg.timestamp, msg.arbitration_id, flags, msg.dlc,
                    b"" if flags & FLAG_REMOTE else bytes(msg.data or b"")))
    return out


def capture(channel: str, frames: list[Frame]) -> schemas.CanCapture:
    """One capture of ``frames`` seen on ``channel``."""
    t, ids, flags, dlc, data = (list(col) for col in zip(*frames)) if frames else ([], [], [], [], [])
    return schemas.CanCapture(channel=channel, t=t, arbitration_id=ids, flags=flags, dlc=dlc, data=data)


def decoded(cap: schemas.CanCapture) -> Iterator[schemas.CanFrame]:
    """The frames of a capture as the decoded view has them: raw and through the DBC."""
    for t, can_id, flags, dlc, data in zip(cap.t, cap.arbitration_id, cap.flags, cap.dlc, cap.data):
        ext, remote, error = bool(flags & FLAG_EXTENDED), bool(flags & FLAG_REMOTE), bool(flags & FLAG_ERROR)
        name, signals = describe_frame(can.Message(timestamp=t, arbitration_id=can_id, is_extended_id=ext,
                                                   is_remote_frame=remote, is_error_frame=error, dlc=dlc, data=data))
        yield schemas.CanFrame(t=t, channel=cap.channel, arbitration_id=can_id, extended=ext, remote=remote,
                               error=error, dlc=dlc, data=list(data), name=name, signals=signals)


class CaptureSpool(Spool):
    """A run's CAN captures (encoded), kept until it is over to write their decoded view."""

    def __init__(self) -> None:
        super().__init__(prefix="formation-can-")

    def write_view(self, writer: ChannelWriter) -> int:
        """Write the decoded frames of every capture kept, at the capture's log time; return how many frames.

        A capture that is not one (a damaged file being recovered) ends the view there: the
        captures themselves are in the file as they were.
        """
        n = 0
        for ns, payload in self.records():
            try:
                cap = checks.receive(payload, schemas.CanCapture, _ANY_RUN)
            except schemas.MessageError as err:
                log.warning("CAN view: capture %d of %d is damaged (%s): the view ends before it",
                            n + 1, self.count, err)
                break
            topic = view_topic(cap.channel)
            for frame in decoded(cap):
                writer.write(topic, frame, ns)
                n += 1
        return n
