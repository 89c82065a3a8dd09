"""Salvage of a recording that was never finished (recorder killed, disk full, power cut).

An unfinished MCAP file has no summary or footer, so the standard readers refuse it (or
need a full scan). The recorder closes a chunk and hands it to the OS every
``recording.FLUSH_INTERVAL`` seconds, so the file holds every complete record written up
to about then. :func:`recover` walks the file record by record, checks each one's length
against the file and each chunk's CRC, and copies schemas, channels, messages, attachments
and metadata into a new, finished file. It stops at the first record that is cut off or
damaged and says where.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from .recording import RecordingError, project_version

_HEAD = struct.Struct("<BQ")
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class Recovered:
    """What :func:`recover` kept and why it stopped."""

    messages: int
    channels: int
    attachments: int
    metadata: int
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    bytes_read: int
    file_size: int
    complete: bool          # the data section ended intact: no message was lost
    stopped: str            # why the walk ended, for the user


def _parse(record: bytes) -> list:
    """The records of one top-level record (a chunk's contents, CRC checked) through mcap's parser."""
    out = []
    try:
        for r in StreamReader(io.BytesIO(record), skip_magic=True, validate_crcs=True).records:
            out.append(r)
    except EndOfFile:  # the reader asks for the next record; there is none in this buffer
        pass
    return out


def recover(src: Path, dst: Path, *, progress: ProgressFn | None = None) -> Recovered:
    """Copy every intact record of ``src`` (finished or not) into a new finished file ``dst``."""
    size = src.stat().st_size
    counts = {"messages": 0, "attachments": 0, "metadata": 0}
    first = last = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    pending: dict[int, Channel] = {}
    complete = False
    with open(src, "rb") as f, open(dst, "wb") as out:
        if f.read(MAGIC_SIZE) != MCAP0_MAGIC:
            raise RecordingError(f"{src}: not an MCAP file (no MCAP magic at the start)")
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"formation {project_version()} (recovered)")
        pos = MAGIC_SIZE
        stopped = "end of file"
        while True:
            head = f.read(_HEAD.size)
            if len(head) < _HEAD.size:
                stopped = "end of file" if not head else f"record header cut off at byte {pos}"
                break
            opcode, length = _HEAD.unpack(head)
            if pos + _HEAD.size + length > size:
                stopped = f"record at byte {pos} cut off ({pos + _HEAD.size + length - size} bytes missing)"
                break
            body = f.read(length)
            try:
                records = _parse(head + body)
            except Exception as err:  # any parse or CRC failure: the file is damaged from here on
                stopped = f"damaged record at byte {pos} ({type(err).__name__}: {err})"
                break
            pos += _HEAD.size + length
            done = False
            for r in records:
                if isinstance(r, Schema):
                    schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    pending[r.id] = r
                elif isinstance(r, Message):
                    if r.channel_id not in channel_ids:
                        ch = pending.get(r.channel_id)
                        if ch is None:
                            continue  # a message of a channel never declared: nothing to file it under
                        channel_ids[r.channel_id] = writer.register_channel(
                            ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
                    writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                    counts["messages"] += 1
                    first = r.log_time if first is None else min(first, r.log_time)
                    last = r.log_time if last is None else max(last, r.log_time)
                elif isinstance(r, Attachment):
                    writer.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
                    counts["attachments"] += 1
                elif isinstance(r, Metadata):
                    writer.add_metadata(r.name, dict(r.metadata))
                    counts["metadata"] += 1
                elif isinstance(r, (DataEnd, Footer)):
                    done = True
                elif isinstance(r, Header):
                    pass
            if progress is not None:
                progress(pos, size)
            if done:
                complete, stopped = True, "reached the end of the data section: no message lost"
                break
        writer.finish()
    return Recovered(messages=counts["messages"], channels=len(channel_ids), attachments=counts["attachments"],
                     metadata=counts["metadata"], first_log_time_ns=first, last_log_time_ns=last,
                     bytes_read=pos, file_size=size, complete=complete, stopped=stopped)
