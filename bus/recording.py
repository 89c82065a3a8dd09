"""MCAP recordings of a run: msgpack messages with a JSON Schema per channel, scenario attached.

A recording is self-contained: the resolved scenario travels in it as the attachment
``scenario.json`` (and the source file, where there is one, as ``scenario.toml``), and
metadata ``formation`` names the project version and how the run was made. Everything
that analyses a run (report, plots) needs nothing but this file. Channels for viewers
(``viz/``, bus.foxglove) are JSON with their own schemas; :class:`Recording` skips them.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import IO

import msgspec
from mcap.reader import make_reader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from .can_frames import DBC_PATH
from .scenario import Scenario, parse_scenario
from .schemas import SCHEMAS, Message, MessageError, decode, encode, json_schema_bytes, schema_name

MESSAGE_ENCODING = "msgpack"
JSON_ENCODING = "json"  # viewer channels (Foxglove decodes JSON, not msgpack)
SCHEMA_ENCODING = "jsonschema"
SCENARIO_ATTACHMENT = "scenario.json"
SOURCE_ATTACHMENT = "scenario.toml"
DBC_ATTACHMENT = "formation.dbc"
CONFIG_ATTACHMENT = "config.json"
FLUSH_INTERVAL = 0.5  # s: a recorder killed with SIGKILL loses at most this much (plus the chunk in progress)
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


class Recorder:
    """Writes one run to an MCAP file. Use as a context manager so the file is finalized."""

    def __init__(self, path: str | Path, scenario: Scenario, *, source_text: str | None = None,
                 metadata: dict[str, str] | None = None, chunk_size: int = 1 << 20,
                 flush_interval: float | None = FLUSH_INTERVAL) -> None:
        self.path = Path(path)
        self.flush_interval = flush_interval
        self._last_flush = time.monotonic()
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"formation {project_version()}")
        self._schemas: dict[str, int] = {}  # by schema name, msgpack and JSON channels alike
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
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
        self.maybe_flush()

    def write_json(self, topic: str, schema_name: str, schema_data: bytes, obj: object, log_time_ns: int,
                   publish_time_ns: int | None = None) -> None:
        """Append ``obj`` (plain data or a msgspec struct) as JSON on ``topic``, schema ``schema_name`` (a JSON Schema).

        Channel and schema are registered on first use, the schema once per name; NaN and
        infinities become null (JSON has no such numbers).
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
        recorder numbers the topic's messages 0, 1, 2, ...
        """
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._register(topic, MESSAGE_ENCODING, schema_name(cls), lambda: json_schema_bytes(cls))
        self._append(topic, channel, data, log_time_ns, publish_time_ns, sequence)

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


class Recording:
    """Read access to a finished recording."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self.path = self.path / "run.mcap"
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        if _unfinished(self.path):
            raise RecordingError(f"{self.path}: an unfinished recording (no MCAP footer: was the recorder "
                                 f"killed?); 'formation recover {self.path}' salvages what it holds")
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                attachments = {a.name: a.data for a in reader.iter_attachments()}
                self.attachment_names = sorted(attachments)
                self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception as err:  # the mcap reader raises many types for damaged files
            raise RecordingError(f"{self.path}: not a readable MCAP file ({err})") from None
        if summary is None:
            raise RecordingError(f"{self.path}: MCAP file has no summary (unfinished recording?)")
        self.topics = sorted(c.topic for c in summary.channels.values())
        self.message_count = summary.statistics.message_count if summary.statistics else None
        if SCENARIO_ATTACHMENT not in attachments:
            raise RecordingError(f"{self.path}: no {SCENARIO_ATTACHMENT} attachment: not a formation recording")
        self.scenario = parse_scenario(json.loads(attachments[SCENARIO_ATTACHMENT]), f"{self.path}:{SCENARIO_ATTACHMENT}")
        self.source_text = attachments.get(SOURCE_ATTACHMENT, b"").decode() or None

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[Record]:
        """Decoded messages in log-time order, optionally only on ``topics``."""
        with open(self.path, "rb") as f:
            reader = make_reader(f)
            for schema, channel, msg in reader.iter_messages(topics=list(topics) if topics else None):
                cls = SCHEMAS.get(schema.name) if schema else None
                if cls is None or channel.message_encoding != MESSAGE_ENCODING:
                    continue
                try:
                    decoded = decode(msg.data, cls)
                except MessageError as err:
                    raise RecordingError(f"{self.path}: {channel.topic} message {msg.sequence}: {err}") from None
                yield Record(channel.topic, msg.log_time, msg.publish_time, decoded)
