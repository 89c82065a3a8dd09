"""Payloads kept on disk until a run is over, for what is derived from them afterwards.

The recorder's live path writes what came and nothing derived from it (bus.recorder):
the payloads a derived view needs (plant truths for the Foxglove views, CAN captures for
the decoded CAN view) go to an anonymous temporary file, unlinked at once, so nothing is
left behind whatever ends the process and memory stays flat however long the run.
"""

from __future__ import annotations

import struct
import tempfile
from collections.abc import Iterator

_HEAD = struct.Struct("<qI")  # log time (ns), payload length


class Spool:
    """(log time, payload) records in the order they came, read back once the run is over."""

    def __init__(self, prefix: str = "formation-spool-") -> None:
        self._file = tempfile.TemporaryFile(prefix=prefix)
        self.count = 0

    def add(self, log_time_ns: int, payload: bytes) -> None:
        """Keep one payload and its log time."""
        self._file.write(_HEAD.pack(log_time_ns, len(payload)))
        self._file.write(payload)
        self.count += 1

    def records(self) -> Iterator[tuple[int, bytes]]:
        """(log time, payload) of every record kept, in the order they came."""
        f = self._file
        f.flush()
        f.seek(0)
        while head := f.read(_HEAD.size):
            ns, size = _HEAD.unpack(head)
            yield ns, f.read(size)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "Spool":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
