"""Numbered Zenoh publishers: every message carries its publisher's sequence number.

The number travels as the sample's attachment (8 bytes, little-endian, counting from 0 per
publisher and key), so the recorder can tell a message it never received from one that
was never sent, and puts the number into the MCAP message's ``sequence`` field.
"""

from __future__ import annotations

import struct

import zenoh

_SEQ = struct.Struct("<Q")


class NumberedPublisher:
    """A declared Zenoh publisher on one key whose puts are numbered 0, 1, 2, ..."""

    def __init__(self, session: zenoh.Session, key: str, *, block: bool = True) -> None:
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self.key = key
        self._pub = session.declare_publisher(key, congestion_control=cc)
        self.sent = 0

    def put(self, payload: bytes, count: int = 1) -> None:
        """Publish ``payload`` with the next sequence number; a batch of ``count`` records uses up ``count`` of them.

        A batch carries the number of its first record, so the receiver numbers the records (bus.recorder).
        """
        self._pub.put(payload, attachment=_SEQ.pack(self.sent))
        self.sent += count

    def take(self, count: int = 1) -> int:
        """Use up the next sequence number(s) without sending (a message sent later, twice or never: bus.faults)."""
        seq = self.sent
        self.sent += count
        return seq

    def put_numbered(self, payload: bytes, seq: int) -> None:
        """Publish ``payload`` with a number taken before by :meth:`take`."""
        self._pub.put(payload, attachment=_SEQ.pack(seq))

    def undeclare(self) -> None:
        """Withdraw the publisher (the session's close does it too)."""
        self._pub.undeclare()


def sequence_of(sample: zenoh.Sample) -> int | None:
    """The publisher's sequence number of ``sample``, or None if it carries none."""
    att = sample.attachment
    if att is None:
        return None
    raw = att.to_bytes()
    return _SEQ.unpack(raw)[0] if len(raw) == _SEQ.size else None
