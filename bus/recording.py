"""MCAP recordings of a run: msgpack messages with a JSON Schema per channel, scenario attached.

A recording is self-contained: the resolved scenario travels in it as the attachment
``scenario.json`` (and the source file, where there is one, as ``scenario.toml``), and
metadata ``formation`` names the project version and how the run was made. Everything
that analyses a run (report, plots) needs nothing but this file. Channels for viewers
(``viz/``, bus.foxglove) are JSON with their own schemas; :class:`Recording` skips them.
Every tool reads through :class:`Recording`, which checks a file's lengths, chunks and CRCs
first: a damaged or hostile file is one RecordingError naming the damage, never a hang.
"""

from __future__ import annotations

import io
import json
import re
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import IO

import msgspec
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, AttachmentIndex, Channel, Chunk, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import CRCValidationError, breakup_chunk
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from .can_frames import DBC_PATH
from .scenario import Scenario, parse_scenario
from .checks import Limits, check
from .schemas import SCHEMAS, Message, WorldState, MessageError, decode, encode, json_schema_bytes, schema_name

MESSAGE_ENCODING = "msgpack"
JSON_ENCODING = "json"  # viewer channels (Foxglove decodes JSON, not msgpack)
SCHEMA_ENCODING = "jsonschema"
SCENARIO_ATTACHMENT = "scenario.json"
SOURCE_ATTACHMENT = "scenario.toml"
DBC_ATTACHMENT = "formation.dbc"
CONFIG_ATTACHMENT = "config.json"
FLUSH_INTERVAL = 0.5  # s: a recorder killed with SIGKILL loses at most this much (plus the chunk in progress)
FLUSH_CHECK_EVERY = 64  # messages between two looks at the flush clock (the recorder also looks when idle)
METADATA_NAME = "formation"

TRUTH_TOPIC = "plant/truth"
STATS_TOPIC = "plant/stats"


def perception_topic(robot_id: int) -> str:
    """Topic of robot ``robot_id``'s perception (1-based id)."""
    return f"robot/{robot_id}/perception"


def control_topic(robot_id: int) -> str:
    """Topic of robot ``robot_id``'s control telemetry (1-based id)."""
    return f"robot/{robot_id}/control"


def project_version() -> str:
    """Installed version of this project."""
    try:
        return version("formation")
    except PackageNotFoundError:
        return "unknown"


class RecordingError(ValueError):
    """A file that is not a usable recording of this project; the message says why."""


def _unfinished(path: Path) -> bool:
    """Whether ``path`` starts like an MCAP file but lacks the closing magic of a finished one."""
    n = len(MCAP0_MAGIC)
    with open(path, "rb") as f:
        if f.read(n) != MCAP0_MAGIC:
            return False
        f.seek(0, 2)
        if f.tell() < 2 * n:
            return True
        f.seek(-n, 2)
        return f.read() != MCAP0_MAGIC


class ChannelWriter:
    """Messages onto an mcap Writer by topic: channels and schemas registered on first use, the schema once per name."""

    def __init__(self, writer: Writer) -> None:
        self._writer = writer
        self._schemas: dict[str, int] = {}  # by schema name, msgpack and JSON channels alike
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}

    def _register(self, topic: str, encoding: str, name: str, schema_data: Callable[[], bytes]) -> int:
        """Register ``topic``'s channel, and its schema once per name (``schema_data`` is only called then)."""
        schema = self._schemas.get(name)
        if schema is None:
            schema = self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, schema_data())
        channel = self._channels[topic] = self._writer.register_channel(topic, encoding, schema)
        self._sequence[topic] = 0
        return channel

    def _append(self, topic: str, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int | None,
                sequence: int | None) -> None:
        seq = self._sequence[topic] if sequence is None else sequence
        self._sequence[topic] = seq + 1
        self._writer.add_message(channel, log_time_ns, data,
                                 log_time_ns if publish_time_ns is None else publish_time_ns, seq)

    def write_json(self, topic: str, schema_name: str, schema_data: bytes, obj: object, log_time_ns: int,
                   publish_time_ns: int | None = None) -> None:
        """Append ``obj`` (plain data or a msgspec struct) as JSON on ``topic``, schema ``schema_name`` (a JSON Schema).

        NaN and infinities become null (JSON has no such numbers).
        """
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(topic, JSON_ENCODING, schema_name, lambda: schema_data)
        self._append(topic, channel, msgspec.json.encode(obj), log_time_ns, publish_time_ns, None)

    def write(self, topic: str, msg: Message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one message on ``topic`` (its channel and schema are registered on first use)."""
        self.write_encoded(topic, type(msg), encode(msg), log_time_ns, publish_time_ns)

    def write_encoded(self, topic: str, cls: type[Message], data: bytes, log_time_ns: int,
                      publish_time_ns: int | None = None, sequence: int | None = None) -> None:
        """Append an already msgpack-encoded (and validated) message of type ``cls``.

        ``sequence`` is the publisher's number of the message where it has one; otherwise the
        topic's messages are numbered 0, 1, 2, ...
        """
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(topic, MESSAGE_ENCODING, schema_name(cls), lambda: json_schema_bytes(cls))
        self._append(topic, channel, data, log_time_ns, publish_time_ns, sequence)


class Recorder(ChannelWriter):
    """Writes one run to an MCAP file. Use as a context manager so the file is finalized."""

    def __init__(self, path: str | Path, scenario: Scenario, *, source_text: str | None = None,
                 metadata: dict[str, str] | None = None, chunk_size: int = 1 << 20,
                 flush_interval: float | None = FLUSH_INTERVAL) -> None:
        self.path = Path(path)
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self._unchecked = 0  # messages appended since the flush clock was last looked at
        self._file: IO[bytes] = open(self.path, "wb")
        super().__init__(Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD))
        self._writer.start(profile="", library=f"formation {project_version()}")
        now = time.time_ns()
        self._writer.add_attachment(now, now, SCENARIO_ATTACHMENT, "application/json",
                                    json.dumps(scenario.to_dict(), indent=1).encode())
        if source_text is not None:
            self._writer.add_attachment(now, now, SOURCE_ATTACHMENT, "application/toml", source_text.encode())
        self._writer.add_attachment(now, now, DBC_ATTACHMENT, "text/plain", DBC_PATH.read_bytes())
        meta = {"version": project_version(), "scenario": scenario.name}
        meta.update(metadata or {})
        self._writer.add_metadata(METADATA_NAME, meta)
        self._closed = False

    def _append(self, topic: str, channel: int, data: bytes, log_time_ns: int, publish_time_ns: int | None,
                sequence: int | None) -> None:
        super()._append(topic, channel, data, log_time_ns, publish_time_ns, sequence)
        self._unchecked += 1
        if self._unchecked >= FLUSH_CHECK_EVERY:  # the clock once per so many messages, not for each
            self.maybe_flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Append a metadata record (e.g. one process's description)."""
        self._writer.add_metadata(name, data)

    def add_attachment(self, name: str, media_type: str, data: bytes) -> None:
        """Append an attachment (e.g. the resolved configuration)."""
        now = time.time_ns()
        self._writer.add_attachment(now, now, name, media_type, data)

    def maybe_flush(self) -> None:
        """Close the chunk in progress and hand it to the OS if ``flush_interval`` has passed.

        Then a SIGKILL loses at most that interval: ``formation recover`` reads back every
        complete chunk of a file that was never finished.
        """
        self._unchecked = 0
        if self.flush_interval is not None and time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and write everything so far to the OS."""
        self._last_flush = time.monotonic()
        self._writer.flush()

    def close(self) -> None:
        """Finish the file (summary, index) and close it."""
        if not self._closed:
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@dataclass(frozen=True, slots=True)
class Record:
    """One decoded message of a recording."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: Message


# Readers' guard against damaged and hostile files. Every tool reads through Recording, so
# every tool gets it: lengths are checked against the file before anything is read, chunks
# against MAX_CHUNK_BYTES before mcap decompresses them, and CRCs are checked.
MAX_CHUNK_BYTES = 256 << 20
"""Largest decompressed chunk a reader accepts. The recorder closes a chunk at 1 MiB or at each
flush, so a chunk is at most 1 MiB plus one message; the largest message, one WorldState, takes
about 64 B per robot, so 256 MiB still holds a 4-million-robot fleet, while a chunk being
decoded (decompressed bytes plus parsed records, about 3x) stays under 1 GiB of memory."""

WALK_RATIO = 32
"""A chunk that inflates more than this many times has its record headers walked before it is read.

Recorded chunks inflate 3-28 times. Hundreds of MiB of zeros compress 30,000-fold, and mcap
would parse them as 9-byte empty records at about 3 us each (84 s for one 256 MiB chunk of a
few KB); the walk stops at the first record that is no schema, channel or message."""

_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, CRC, compression name length
_CHUNK_PREFIX = _CHUNK_FIXED.size + 64 + 8 + 18  # fixed fields, a name, records length, a zstd frame header
_HEAD = struct.Struct("<BQ")  # opcode, record length
_DATA_OPCODES = {Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.CHUNK, Opcode.MESSAGE_INDEX,
                 Opcode.ATTACHMENT, Opcode.METADATA, Opcode.DATA_END}


class Damage(Exception):
    """Damage found at one place of a file: ``where`` (which record, at which byte) and ``what``."""

    def __init__(self, where: str, what: str) -> None:
        super().__init__(f"{where}: {what}")
        self.where, self.what = where, what


def damaged(path: Path, where: str, what: str) -> RecordingError:
    """The one-line error for a damaged file, naming the damage and what to do."""
    return RecordingError(f"{path}: damaged recording: {where}: {what}; 'formation recover {path}' copies "
                          "every undamaged chunk into a new file")


def describe_error(err: BaseException) -> str:
    """What a parse failure of mcap or zstandard says about the bytes, in words."""
    if isinstance(err, CRCValidationError):
        return f"CRC mismatch (stored {err.expected:#010x}, computed {err.actual:#010x}): its bytes changed"
    if isinstance(err, zstandard.ZstdError):
        return f"zstd data does not decompress ({err})"
    if isinstance(err, UnicodeDecodeError):
        return f"a name or string that is not UTF-8 text (byte {err.object[err.start:err.start + 1]!r})"
    if isinstance(err, KeyError):
        return f"refers to channel or schema {err.args[0]!r}, which the file does not declare"
    if isinstance(err, (EndOfFile, struct.error)):
        return "a record ends before its fields do"
    return f"{type(err).__name__}: {err}"


def chunk_problem(body: bytes, length: int) -> str | None:
    """What makes a chunk record unsafe to decompress, from the first ``_CHUNK_PREFIX`` bytes of its body.

    ``length`` is the record's length. None: its records fit the record, it declares at most
    MAX_CHUNK_BYTES and its zstd frame inflates to no more than it declares, so mcap's
    decompression (``zstandard.decompress(data, uncompressed_size)``) allocates at most that.
    """
    if len(body) < _CHUNK_FIXED.size + 8:
        return f"a chunk record of {length} bytes is too short for its fields"
    _, _, declared, _, name_len = _CHUNK_FIXED.unpack_from(body)
    name_end = _CHUNK_FIXED.size + name_len
    if name_end + 8 > min(len(body), length):
        return f"compression name of {name_len} bytes does not fit the record"
    try:
        compression = body[_CHUNK_FIXED.size:name_end].decode()
    except UnicodeDecodeError:
        return "its compression name is not text"
    (records,) = struct.unpack_from("<Q", body, name_end)
    room = length - name_end - 8
    if records > room:
        return f"claims {records} bytes of records, the record holds {room}"
    if declared > MAX_CHUNK_BYTES:
        return (f"declares {declared} bytes uncompressed, over the readers' limit of {MAX_CHUNK_BYTES >> 20} MiB "
                "per chunk")
    if compression == "":
        return None if records == declared else f"uncompressed, {records} bytes of records but declares {declared}"
    if compression != "zstd":
        return f"compression {compression!r}: formation reads zstd or uncompressed chunks"
    try:
        inflated = zstandard.frame_content_size(body[name_end + 8:name_end + 8 + min(records, 18)])
    except zstandard.ZstdError:
        return "its records are not a zstd frame"
    if inflated > declared:  # -1: not in the frame header; mcap then caps the output at `declared`
        return f"its zstd frame inflates to {inflated} bytes, more than the {declared} the chunk declares"
    return None


def records_problem(records: bytes, declared: int) -> str | None:
    """What makes a zstd chunk's records padding rather than data, walking their headers as they inflate.

    Only schema, channel and message records of lengths that fit are data (what every MCAP
    writer puts in chunks); the walk streams (memory: one window) and stops at the first other.
    """
    src = zstandard.ZstdDecompressor().stream_reader(records, read_across_frames=False)
    pos = count = 0
    while pos < declared:
        head = b""
        while len(head) < _HEAD.size and (more := src.read(_HEAD.size - len(head))):
            head += more
        if len(head) < _HEAD.size:
            return f"its records end at byte {pos} of the {declared} it declares"
        opcode, length = _HEAD.unpack(head)
        if (opcode not in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE) or length > declared - pos - _HEAD.size
                or (opcode == Opcode.MESSAGE and length < 22)):
            return (f"record {count + 1} inside it (byte {pos} of {declared}) is no schema, channel or message "
                    f"(type {opcode:#04x}, {length} bytes): it inflates to padding, a zip bomb")
        left = length
        while left and (more := src.read(min(left, 1 << 20))):
            left -= len(more)
        if left:
            return f"its records end inside record {count + 1} (byte {pos} of {declared})"
        pos += _HEAD.size + length
        count += 1
    return None


def chunk_body_problem(f: IO[bytes], start: int, length: int) -> str | None:
    """:func:`chunk_problem` for the chunk record whose body starts at byte ``start`` of ``f``, and
    :func:`records_problem` too if it inflates more than WALK_RATIO times."""
    f.seek(start)
    body = f.read(min(length, _CHUNK_PREFIX))
    problem = chunk_problem(body, length)
    if problem is not None:
        return problem
    _, _, declared, _, name_len = _CHUNK_FIXED.unpack_from(body)
    at = _CHUNK_FIXED.size + name_len
    (records,) = struct.unpack_from("<Q", body, at)
    if body[_CHUNK_FIXED.size:at] != b"zstd" or declared <= WALK_RATIO * max(records, 1):
        return None
    f.seek(start + at + 8)
    return records_problem(f.read(records), declared)


class BoundedFile:
    """A read-only view of an open file that refuses any read past its end.

    A damaged length field (up to 2^64) then fails at once with a Damage instead of asking
    for that much memory; mcap reads through it like through the file.
    """

    def __init__(self, f: IO[bytes], size: int) -> None:
        self._f, self.size = f, size

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = 0) -> int:
        return self._f.seek(offset, whence)

    def tell(self) -> int:
        return self._f.tell()

    def read(self, n: int | None = -1) -> bytes:
        if n is not None and n > 0:
            pos = self._f.tell()
            if n > self.size - pos:
                raise Damage(f"a record near byte {pos}", f"a length field asks for {n} bytes, past the end of "
                                                          f"the file ({self.size} bytes)")
        return self._f.read(n)


def _check_data_section(f: IO[bytes], size: int, summary: Summary) -> None:
    """Walk the data section's record headers (bodies are skipped) and check every chunk and the index.

    Raises Damage for a record that overruns the file, an unknown record type, a chunk that
    :func:`chunk_problem` refuses, or a summary whose chunk index or channels do not match.
    """
    indexed = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    total = len(indexed)
    chunks: dict[int, int] = {}
    pos = len(MCAP0_MAGIC)
    f.seek(pos)
    while True:
        head = f.read(_HEAD.size)
        if len(head) < _HEAD.size:
            raise Damage(f"the data section at byte {pos}", "it ends without a DataEnd record")
        opcode, length = _HEAD.unpack(head)
        if length > size - pos - _HEAD.size:
            raise Damage(f"the record at byte {pos}", f"claims {length} bytes, past the end of the file "
                                                      f"({size} bytes)")
        if opcode == Opcode.DATA_END:
            break
        if opcode not in _DATA_OPCODES and opcode < 0x80:  # 0x80 and above: user-defined, skipped
            raise Damage(f"the record at byte {pos}", f"unknown record type {opcode:#04x}")
        if opcode == Opcode.CHUNK:
            problem = chunk_body_problem(f, pos + _HEAD.size, length)
            if problem is not None:
                raise Damage(f"chunk {len(chunks) + 1} of {total} at byte {pos}", problem)
            chunks[pos] = length
        pos += _HEAD.size + length
        f.seek(pos)
    for k, ci in enumerate(indexed, 1):
        if chunks.get(ci.chunk_start_offset) != ci.chunk_length - _HEAD.size:
            raise Damage(f"the summary's chunk index {k} of {total}",
                         f"points at byte {ci.chunk_start_offset}, where no chunk of {ci.chunk_length} bytes starts")
        unknown = [c for c in ci.message_index_offsets if c not in summary.channels]
        if unknown:
            raise Damage(f"the summary's chunk index {k} of {total}", f"names channel {unknown[0]}, which the "
                                                                      "summary does not declare")
    if len(chunks) != total:
        raise Damage("the summary", f"indexes {total} chunks, the data section holds {len(chunks)}")
    for ch in summary.channels.values():
        if ch.schema_id != 0 and ch.schema_id not in summary.schemas:
            raise Damage(f"the summary's channel {ch.id}", f"names schema {ch.schema_id}, which it does not declare")


def _read_attachment(f: IO[bytes], size: int, index: AttachmentIndex) -> Attachment:
    """The attachment ``index`` points at, its CRC checked (mcap's reader skips it)."""
    where = f"attachment {index.name!r} at byte {index.offset}"
    if not _HEAD.size + 4 <= index.length <= size - index.offset:
        raise Damage(where, f"its index gives {index.length} bytes, outside the file")
    f.seek(index.offset)
    raw = f.read(index.length)
    opcode, length = _HEAD.unpack_from(raw)
    if opcode != Opcode.ATTACHMENT or length != index.length - _HEAD.size:
        raise Damage(where, "no attachment record of that length starts there")
    (stored,) = struct.unpack_from("<I", raw, len(raw) - 4)
    if stored and zlib.crc32(raw[_HEAD.size:-4]) != stored:
        raise Damage(where, "CRC mismatch: its bytes changed after it was written")
    try:
        return Attachment.read(ReadDataStream(io.BytesIO(raw[_HEAD.size:])))
    except Exception as err:  # noqa: BLE001 - any parse failure is damage, described
        raise Damage(where, describe_error(err)) from None


class Recording:
    """Read access to a finished recording; damaged or hostile files get one clear RecordingError.

    Opening checks the summary, every record header of the data section and every chunk's
    declared sizes (:func:`chunk_problem`), and the attachments' CRCs; reading checks each
    chunk's CRC. Memory and time stay bounded by the file's size and MAX_CHUNK_BYTES.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self.path = self.path / "run.mcap"
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        if _unfinished(self.path):
            raise RecordingError(f"{self.path}: an unfinished recording (no MCAP footer: was the recorder "
                                 f"killed?); 'formation recover {self.path}' salvages what it holds")
        self.size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            if f.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
                raise RecordingError(f"{self.path}: not a readable MCAP file (no MCAP magic at the start)")
            f.seek(0)
            try:
                reader = SeekingReader(BoundedFile(f, self.size))
                try:
                    summary = reader.get_summary()
                except Damage:
                    raise
                except Exception as err:  # noqa: BLE001 - the mcap reader raises many types for damaged files
                    raise Damage("the summary section", describe_error(err)) from None
                if summary is None:
                    raise RecordingError(f"{self.path}: MCAP file has no summary (unfinished recording?)")
                _check_data_section(f, self.size, summary)
                try:
                    self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                except Damage:
                    raise
                except Exception as err:  # noqa: BLE001
                    raise Damage("a metadata record", describe_error(err)) from None
                attachments = {a.name: a.data for a in
                               (_read_attachment(f, self.size, i) for i in summary.attachment_indexes)}
            except Damage as err:
                raise damaged(self.path, err.where, err.what) from None
        self.summary = summary
        self.attachment_names = sorted(attachments)
        self.topics = sorted(c.topic for c in summary.channels.values())
        self.message_count = summary.statistics.message_count if summary.statistics else None
        if SCENARIO_ATTACHMENT not in attachments:
            raise RecordingError(f"{self.path}: no {SCENARIO_ATTACHMENT} attachment: not a formation recording")
        try:
            data = json.loads(attachments[SCENARIO_ATTACHMENT])
            self.source_text = attachments.get(SOURCE_ATTACHMENT, b"").decode() or None
        except ValueError as err:  # JSON or UTF-8: written so by something else than the recorder
            raise RecordingError(f"{self.path}: the {SCENARIO_ATTACHMENT} or {SOURCE_ATTACHMENT} attachment is "
                                 f"not UTF-8 JSON/TOML text ({err})") from None
        self.scenario = parse_scenario(data, f"{self.path}:{SCENARIO_ATTACHMENT}")

    def channel_counts(self) -> dict[str, int]:
        """Messages per topic from the summary statistics (no pass over the messages)."""
        if self.summary.statistics is None:
            raise RecordingError(f"{self.path}: MCAP file has no summary statistics")
        counts = self.summary.statistics.channel_message_counts
        return {c.topic: counts.get(c.id, 0) for c in self.summary.channels.values()}

    def recorded_robots(self) -> int | None:
        """Robots the recorded data holds: the first plant/truth's width, else the highest ``robot/<n>/`` topic.

        None if neither is recorded. Tools that build something per robot check the
        scenario.json attachment's robot count against it before they do.
        """
        if TRUTH_TOPIC in self.topics:  # decoded unchecked: the check against the scenario is what this is for
            for _, channel, msg in self.raw_messages([TRUTH_TOPIC]):
                try:
                    return len(decode(msg.data, WorldState).x)
                except MessageError as err:
                    raise RecordingError(f"{self.path}: {channel.topic} message {msg.sequence}: {err}") from None
        ids = [int(m.group(1)) for t in self.topics if (m := re.fullmatch(r"robot/(\d+)/.+", t))]
        return max(ids, default=None)

    def raw_messages(self, topics: Iterable[str] | None = None, *, log_time_order: bool = True,
                     starting_at: int | None = None, ending_at: int | None = None,
                     ) -> Iterator[tuple[Schema | None, Channel, McapMessage]]:
        """mcap's ``(schema, channel, message)`` of the file, undecoded, CRC-checked; damage is a RecordingError."""
        with open(self.path, "rb") as f:
            reader = SeekingReader(BoundedFile(f, self.size), validate_crcs=True)
            it = reader.iter_messages(topics=list(topics) if topics else None,
                                      log_time_order=log_time_order, starting_at=starting_at, ending_at=ending_at)
            while True:
                try:
                    item = next(it)
                except StopIteration:
                    return
                except Exception as err:  # noqa: BLE001 - which chunk, and what is wrong with it
                    raise self._locate(err) from None
                yield item

    def _locate(self, err: BaseException) -> RecordingError:
        """The error for a failure while reading messages: the first chunk that does not read, else ``err``."""
        if isinstance(err, Damage):
            return damaged(self.path, err.where, err.what)
        indexed = sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        with open(self.path, "rb") as raw:
            f = BoundedFile(raw, self.size)
            for k, ci in enumerate(indexed, 1):
                try:
                    f.seek(ci.chunk_start_offset + _HEAD.size)
                    for r in breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True):
                        if isinstance(r, McapMessage) and r.channel_id not in self.summary.channels:
                            raise KeyError(r.channel_id)
                except Exception as found:  # noqa: BLE001
                    return damaged(self.path, f"chunk {k} of {len(indexed)} at byte {ci.chunk_start_offset}",
                                   describe_error(found))
        return damaged(self.path, "while reading messages", describe_error(err))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[Record]:
        """Decoded messages in log-time order, optionally only on ``topics``."""
        lim = Limits.of(self.scenario)
        for schema, channel, msg in self.raw_messages(topics):
            cls = SCHEMAS.get(schema.name) if schema else None
            if cls is None or channel.message_encoding != MESSAGE_ENCODING:
                continue
            try:  # what every receiver of the live run checks (bus.checks), so no reader meets a ragged truth
                decoded = decode(msg.data, cls)
                check(decoded, lim)
            except MessageError as err:
                raise RecordingError(f"{self.path}: {channel.topic} message {msg.sequence}: {err}") from None
            yield Record(channel.topic, msg.log_time, msg.publish_time, decoded)
