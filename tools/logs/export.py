"""``formation export-can``: a recording's CAN frames to a candump, Vector ASC/BLF, CSV or PEAK TRC log.

Written through python-can's writers (``can.io``), chosen by the output suffix, with each
frame's receive time as recorded (``CanFrame.t``, seconds since the epoch): ``.log`` candump -L
(channel names kept, e.g. ``can0``), ``.asc`` Vector ASC (times relative to the first frame,
which "Begin Triggerblock" gives to the ms), ``.blf`` Vector BLF, ``.csv`` python-can CSV (no
channel column), ``.trc`` PEAK TRC 2.1 (no remote or error frames: skipped). Channels are merged
in time order; within a channel frames keep their recorded order.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageWriter

from ...bus.recording import Recording
from ...bus.schemas import CanFrame
from .info import topic_counts

ProgressFn = Callable[[int, int], None]
PROGRESS_EVERY = 1000
CAN_PREFIX = "can/"


class _ASCWriter(can.ASCWriter):
    """python-can's ASCWriter whose ``date`` header is the first frame's time, not the time of export."""

    def __init__(self, file: Path, *, start: float, **kwargs: Any) -> None:
        self._start = start
        super().__init__(file, **kwargs)

    def _format_header_datetime(self, dt: datetime) -> str:
        return super()._format_header_datetime(datetime.fromtimestamp(self._start))


# suffix -> (writer, whether it numbers channels: python-can writes int channel c as c + 1)
_WRITERS: dict[str, tuple[type[MessageWriter], bool]] = {
    ".log": (can.CanutilsLogWriter, False),
    ".asc": (_ASCWriter, True),
    ".blf": (can.BLFWriter, True),
    ".csv": (can.CSVWriter, False),
    ".trc": (can.TRCWriter, True),
}
SUFFIXES = tuple(_WRITERS)


def can_channels(topics: list[str], channel: str | None = None) -> dict[str, int]:
    """CAN channel names of a recording's topics (``can/<name>``) -> their number 1..k in ASC/BLF/TRC files, by name."""
    names = sorted(t[len(CAN_PREFIX):] for t in topics if t.startswith(CAN_PREFIX))
    if channel is not None:
        names = [n for n in names if n == channel]
    return {name: i for i, name in enumerate(names, start=1)}


def _where(rec: Recording, channel: str | None) -> str:
    return f" on channel {channel!r} (channels: {', '.join(can_channels(rec.topics)) or 'none'})" if channel else ""


def _frames(rec: Recording, topic: str, number: int | str) -> Iterator[can.Message]:
    for r in rec.messages([topic]):
        m = r.message
        if isinstance(m, CanFrame):
            yield can.Message(timestamp=m.t, arbitration_id=m.arbitration_id, is_extended_id=m.extended,
                              is_remote_frame=m.remote, is_error_frame=m.error, dlc=m.dlc,
                              data=bytes(m.data), channel=number, is_rx=True)


def export_can(recording_path: Path, out: Path, *, channel: str | None = None, force: bool = False,
               progress: ProgressFn | None = None) -> int:
    """Export the CAN frames (or ``channel``'s) to ``out``, format by suffix; return how many were written.

    ASC, BLF and TRC number channels: sorted by name they are 1..k (:func:`can_channels`).
    An existing ``out`` is kept (FileExistsError) unless ``force``.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in _WRITERS:
        raise ValueError(f"{out}: unknown log format {out.suffix or '(no suffix)'!r}; "
                         f"supported: {', '.join(SUFFIXES)}")
    if out.exists() and not force:
        raise FileExistsError(f"{out} exists (use force to overwrite)")
    rec = Recording(recording_path)
    numbers = can_channels(rec.topics, channel)
    counts = topic_counts(rec)
    total = sum(counts.get(CAN_PREFIX + name, 0) for name in numbers)
    if total == 0:
        raise ValueError(f"{rec.path} has no CAN frames{_where(rec, channel)}")
    writer_cls, numbered = _WRITERS[suffix]
    streams = [_frames(rec, CAN_PREFIX + name, i - 1 if numbered else name) for name, i in numbers.items()]
    frames = heapq.merge(*streams, key=lambda m: m.timestamp)
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{rec.path} has no CAN frames{_where(rec, channel)}")
    kwargs: dict[str, Any] = {"start": first.timestamp} if writer_cls is _ASCWriter else {}
    skip = suffix == ".trc"
    seen = done = 0
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = writer_cls(out, **kwargs)
    try:
        for msg in itertools.chain([first], frames):
            if not (skip and (msg.is_remote_frame or msg.is_error_frame)):
                writer.on_message_received(msg)
                done += 1
            seen += 1
            if progress is not None and seen % PROGRESS_EVERY == 0:
                progress(seen, total)
    except BaseException:
        writer.stop()
        out.unlink(missing_ok=True)
        raise
    writer.stop()
    if progress is not None:
        progress(seen, total)
    return done
