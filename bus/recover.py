"""Salvage of a recording that was never finished (recorder killed, disk full, power cut).

An unfinished MCAP file has no summary or footer, so the standard readers refuse it (or
need a full scan). The recorder closes a chunk and hands it to the OS every
``recording.FLUSH_INTERVAL`` seconds, so the file holds every complete record written up
to about then. :func:`recover` walks the file record by record, checks each one's length
against the file, each chunk's declared sizes (``recording.chunk_problem``: no zip bomb is
inflated) and CRC, and copies schemas, channels, messages, attachments and metadata into a
new, finished file. A damaged record whose framing still holds (the next record starts where
its length says) is skipped and named, and the walk goes on: a finished file with a damaged
chunk gives back every other chunk. It stops at a record that is cut off, or damaged where
its successor cannot be found, and says where. A recording without the derived channels (the
recorder writes them after the run: one that was killed has none) gets them here: the
decoded CAN frames from its CAN captures (bus.can_capture) and the Foxglove views from its
plant truths (bus.foxglove), so the recovered file opens with every channel.
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.reader import SeekingReader
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from .can_capture import CAPTURE_PREFIX, VIEW_PREFIX, CaptureSpool
from .foxglove import FoxgloveViz, TruthSpool
from .recording import (SCENARIO_ATTACHMENT, TRUTH_TOPIC, BoundedFile, ChannelWriter, RecordingError,
                        chunk_body_problem, describe_error, project_version)
from .scenario import ScenarioError, parse_scenario

_HEAD = struct.Struct("<BQ")
_DATA_OPCODES = {Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX,
                 Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END}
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
    skipped: tuple[str, ...] = ()  # damaged records passed over, "chunk at byte N: what is wrong"
    views: int = 0          # truths whose Foxglove views were derived here (the source had none)
    can_frames: int = 0     # CAN frames decoded here from the captures (the source had no decoded view)


def _name(opcode: int) -> str:
    """A record type's name for messages: ``chunk``, ``attachment``, ... or its opcode."""
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"record (type {opcode:#04x})"


def _parse(record: bytes) -> list:
    """The records of one top-level record (a chunk's contents, CRC checked) through mcap's parser."""
    out = []
    try:
        for r in StreamReader(io.BytesIO(record), skip_magic=True, validate_crcs=True).records:
            out.append(r)
    except EndOfFile:  # the reader asks for the next record; there is none in this buffer
        pass
    return out


def _summary_declarations(f: BinaryIO, size: int) -> Summary:
    """The schemas and channels a finished file's summary repeats (empty if it has none that reads).

    They file the messages of intact chunks whose channels were first declared in a damaged one.
    """
    try:
        summary = None
        if not _unfinished_at(f, size):
            f.seek(0)
            summary = SeekingReader(BoundedFile(f, size)).get_summary()
    except Exception:  # noqa: BLE001 - an unreadable summary only means nothing to fall back on
        summary = None
    f.seek(MAGIC_SIZE)
    return summary or Summary()


def _unfinished_at(f: BinaryIO, size: int) -> bool:
    """Whether the open file lacks the closing magic of a finished MCAP file."""
    if size < 2 * MAGIC_SIZE:
        return True
    f.seek(size - MAGIC_SIZE)
    return f.read(MAGIC_SIZE) != MCAP0_MAGIC


def _framed(f: BinaryIO, at: int, size: int) -> bool:
    """Whether a data-section record header that fits the file starts at byte ``at`` (or the file ends there)."""
    if at == size:
        return True
    f.seek(at)
    head = f.read(_HEAD.size)
    if len(head) < _HEAD.size:
        return False
    opcode, length = _HEAD.unpack(head)
    return opcode in _DATA_OPCODES and at + _HEAD.size + length <= size


def recover(src: Path, dst: Path, *, progress: ProgressFn | None = None) -> Recovered:
    """Copy every intact record of ``src`` (finished or not) into a new finished file ``dst``."""
    size = src.stat().st_size
    counts = {"messages": 0, "attachments": 0, "metadata": 0}
    first = last = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    pending: dict[int, Channel] = {}
    complete = False
    skipped: list[str] = []
    spool, captures = TruthSpool(), CaptureSpool()
    truth_channels: set[int] = set()
    capture_channels: set[int] = set()
    has_views = has_can_view = False
    scenario_json: bytes | None = None
    with spool, captures, open(src, "rb") as f, open(dst, "wb") as out:
        if f.read(MAGIC_SIZE) != MCAP0_MAGIC:
            raise RecordingError(f"{src}: not an MCAP file (no MCAP magic at the start)")
        declared = _summary_declarations(f, size)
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
            problem = None
            if opcode == Opcode.CHUNK:
                problem = chunk_body_problem(io.BytesIO(body), 0, length)
            elif opcode == Opcode.ATTACHMENT and length >= 4:  # mcap's parser skips an attachment's CRC
                (crc,) = struct.unpack_from("<I", body, length - 4)
                if crc and zlib.crc32(memoryview(body)[:-4]) != crc:
                    problem = "CRC mismatch: its bytes changed after it was written"
            if problem is None:
                try:
                    records = _parse(head + body)
                except Exception as err:  # noqa: BLE001 - any parse or CRC failure: this record is damaged
                    problem = describe_error(err)
            if problem is not None:
                what = f"damaged {_name(opcode)} at byte {pos}: {problem}"
                nxt = pos + _HEAD.size + length
                if not _framed(f, nxt, size):  # its length cannot be trusted either: nothing to go on from
                    stopped = what
                    break
                skipped.append(what)
                pos = nxt
                f.seek(pos)
                continue
            pos += _HEAD.size + length
            done = False
            for r in records:
                if isinstance(r, Schema):
                    schema_ids[r.id] = writer.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    pending[r.id] = r
                elif isinstance(r, Message):
                    if r.channel_id not in channel_ids:
                        ch = pending.get(r.channel_id) or declared.channels.get(r.channel_id)
                        if ch is None:
                            continue  # a message of a channel never declared: nothing to file it under
                        sc = declared.schemas.get(ch.schema_id)
                        if ch.schema_id not in schema_ids and sc is not None:  # declared in a damaged chunk
                            schema_ids[ch.schema_id] = writer.register_schema(sc.name, sc.encoding, sc.data)
                        channel_ids[r.channel_id] = writer.register_channel(
                            ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
                        has_views |= ch.topic.startswith("viz/")
                        has_can_view |= ch.topic.startswith(VIEW_PREFIX)
                        if ch.topic == TRUTH_TOPIC:
                            truth_channels.add(r.channel_id)
                        elif ch.topic.startswith(CAPTURE_PREFIX):
                            capture_channels.add(r.channel_id)
                    if r.channel_id in truth_channels:
                        spool.add(r.log_time, r.data)
                    elif r.channel_id in capture_channels:
                        captures.add(r.log_time, r.data)
                    writer.add_message(channel_ids[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
                    counts["messages"] += 1
                    first = r.log_time if first is None else min(first, r.log_time)
                    last = r.log_time if last is None else max(last, r.log_time)
                elif isinstance(r, Attachment):
                    writer.add_attachment(r.log_time, r.create_time, r.name, r.media_type, r.data)
                    counts["attachments"] += 1
                    if r.name == SCENARIO_ATTACHMENT:
                        scenario_json = r.data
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
                complete = not skipped
                stopped = ("reached the end of the data section: no message lost" if complete else
                           f"reached the end of the data section; skipped {len(skipped)} damaged record(s)")
                break
        derived = ChannelWriter(writer)
        can_frames = 0 if has_can_view else _write_can_view(derived, captures)
        views = 0 if has_views else _write_views(derived, scenario_json, spool)
        writer.finish()
    return Recovered(messages=counts["messages"], channels=len(channel_ids), attachments=counts["attachments"],
                     metadata=counts["metadata"], first_log_time_ns=first, last_log_time_ns=last,
                     bytes_read=pos, file_size=size, complete=complete, stopped=stopped, skipped=tuple(skipped),
                     views=views, can_frames=can_frames)


def _write_can_view(writer: ChannelWriter, captures: CaptureSpool) -> int:
    """The decoded CAN frames of the captures kept, for a recording that has none."""
    return captures.write_view(writer) if captures.count else 0


def _write_views(writer: ChannelWriter, scenario_json: bytes | None, spool: TruthSpool) -> int:
    """The Foxglove views of the truths kept, for a recording that has none; 0 without a readable scenario."""
    if scenario_json is None or not spool.count:
        return 0
    try:
        sc = parse_scenario(json.loads(scenario_json), SCENARIO_ATTACHMENT)
    except (ValueError, ScenarioError):
        return 0  # not a scenario this version reads: the file is recovered, only without views
    try:
        return spool.write_views(FoxgloveViz(sc, writer))
    except ValueError:  # a damaged truth ends the views, not the recovery
        return 0
