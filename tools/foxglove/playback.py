"""``formation replay RUN --foxglove``: a recording served to the Foxglove app with the app's own timeline.

foxglove-sdk's WebSocket server with its playback-control capability: the app shows the
recording's time range and sends play, pause, seek and speed; :class:`Player` answers each
request with the new playback state and sends every channel of the recording at recorded
timing (log times), the CAN views included. Channels recorded as JSON go out as they are;
the project's msgpack channels are decoded, checked as every reader checks them
(bus.checks) and sent as JSON (bus.foxglove_ws). A seek first sends, per channel, the last
message before the new time within BACKFILL s, as the app's own file player does, so
the scene shows the state of that time at once.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
from foxglove.websocket import (Capability, PlaybackCommand, PlaybackState, PlaybackStatus, ServerListener)

from ...bus import checks, schemas
from ...bus.foxglove import message_schema
from ...bus.foxglove_ws import DEFAULT_HOST, DEFAULT_PORT, JSON, WsChannels, start_server, ws_url
from ...bus.recording import MESSAGE_ENCODING, Recording, RecordingError
from ...bus.rejections import Rejections

log = logging.getLogger(__name__)

MIN_SPEED, MAX_SPEED = 0.01, 100.0
BACKFILL = 2.0  # s before a seek's time searched for each channel's last message (the 1 Hz scene is in it)
TIME_EVERY = 0.05  # s of wall time between two time broadcasts while playing
WAIT = 0.1  # s the loop sleeps at most at once (a request wakes it sooner)
BACKLOG = 1 << 16  # messages queued per client before the oldest is dropped (the SDK's default 1024 is 0.15 s of 5 robots)


@dataclass
class Channel:
    """How one recorded channel goes out: its topic, its schema as the app takes it, how to decode it."""

    topic: str
    schema_name: str
    schema: bytes
    cls: type[schemas.Message] | None  # None: JSON recorded, sent as it is


class Player(ServerListener):
    """Serves one recording on host:port until ``stop`` is set; paused at the start until a client plays."""

    def __init__(self, path: Path, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 stop: threading.Event | None = None, say: Callable[[str], None] = print) -> None:
        self.stop = stop or threading.Event()
        self.recording = rec = Recording(path)
        stats = rec.summary.statistics
        if stats is None or not stats.message_count:
            raise RecordingError(f"{rec.path}: no messages to play")
        self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        self.limits = checks.Limits.of(rec.scenario)
        self.rejections = Rejections(log, "replay: recorded messages")
        self.channels: dict[int, Channel] = {}
        skipped = []
        for cid, ch in sorted(rec.summary.channels.items()):
            sc = rec.summary.schemas.get(ch.schema_id)
            if ch.message_encoding == JSON and sc is not None:
                self.channels[cid] = Channel(ch.topic, sc.name, sc.data, None)
            elif ch.message_encoding == MESSAGE_ENCODING and sc is not None and sc.name in schemas.SCHEMAS:
                cls = schemas.SCHEMAS[sc.name]
                self.channels[cid] = Channel(ch.topic, sc.name, message_schema(cls), cls)
            elif sc is not None and sc.name == schemas.schema_name(schemas.CanCapture):
                continue  # the raw transport samples: their frames are the can/<channel> view
            else:
                skipped.append(ch.topic)
        if skipped:
            say(f"not served (encoding or schema unknown to this version): {', '.join(sorted(skipped))}")
        self.context = foxglove.Context()
        self.out = WsChannels(self.context)
        for ch in self.channels.values():  # all advertised before a client can connect
            self.out.channel(ch.topic, ch.schema_name, ch.schema)
        self._cond = threading.Condition()
        self.status = PlaybackStatus.Paused
        self.current = self.start_ns
        self.speed = 1.0
        self._it: Iterator | None = None
        self._pending: Any = None
        self._anchor: tuple[float, int] | None = None  # (monotonic s, log time ns) playing started from
        self.sent = 0
        self.seeks = 0
        self.server = start_server(f"formation replay {rec.path.parent.name}", host, port, self.context,
                                   capabilities=[Capability.Time], playback_time_range=(self.start_ns, self.end_ns),
                                   server_listener=self, message_backlog_size=BACKLOG)
        self.url = ws_url(host, self.server.port)

    # foxglove.websocket.ServerListener: called on the SDK's thread.
    def on_playback_control_request(self, request: Any) -> PlaybackState:
        S = PlaybackStatus
        with self._cond:
            did_seek = request.seek_time is not None
            if did_seek:
                self._seek(int(request.seek_time))
            speed = float(request.playback_speed)
            if math.isfinite(speed) and speed > 0:
                self.speed = min(MAX_SPEED, max(MIN_SPEED, speed))
            if request.playback_command == PlaybackCommand.Play:
                if self.status != S.Ended:
                    self.status = S.Playing
            else:
                self.status = S.Paused if self.status != S.Ended else S.Ended
            self._anchor = None  # timing starts again from here, at the speed asked
            self._cond.notify_all()
            return PlaybackState(status=self.status, current_time=self.current, playback_speed=self.speed,
                                 did_seek=did_seek, request_id=request.request_id)

    def _seek(self, t: int) -> None:
        """Go to ``t`` (clamped to the recording): the last message of each channel before it is sent at once."""
        t = min(self.end_ns, max(self.start_ns, t))
        if self._it is not None:
            self._it.close()
        self._it, self._pending = None, None
        self.current = t
        self.seeks += 1
        if self.status == PlaybackStatus.Ended:
            self.status = PlaybackStatus.Paused
        last: dict[int, Any] = {}
        for item in self.recording.raw_messages(starting_at=max(self.start_ns, t - int(BACKFILL * 1e9)),
                                                ending_at=t - 1):  # what is at t comes when playing from t
            last[item[1].id] = item
        for item in sorted(last.values(), key=lambda it: it[2].log_time):
            self._send(item)

    def _send(self, item: tuple) -> None:
        _, channel, msg = item
        ch = self.channels.get(channel.id)
        if ch is None:
            return
        if ch.cls is None:
            self.out.write_encoded(ch.topic, ch.schema_name, ch.schema, msg.data, msg.log_time)
        else:
            try:
                decoded = checks.receive(msg.data, ch.cls, self.limits, topic=ch.topic)
            except schemas.MessageError as err:
                self.rejections.reject(err.kind, f"{ch.topic} message {msg.sequence}: {err}")
                return
            self.out.write_message(ch.topic, decoded, msg.log_time)
        self.sent += 1

    def serve(self) -> None:
        """Play as the clients ask until ``stop`` is set."""
        S = PlaybackStatus
        last_time = 0.0
        while not self.stop.is_set():
            with self._cond:
                if self.status != S.Playing:
                    self._cond.wait(WAIT)
                    continue
                if self._it is None:
                    self._it = self.recording.raw_messages(starting_at=self.current)
                item = self._pending if self._pending is not None else next(self._it, None)
                self._pending = None
                if item is None:
                    self.status = S.Ended
                    self.current = self.end_ns
                    self._broadcast_state()
                    continue
                now = time.monotonic()
                log_time = item[2].log_time
                if self._anchor is None:
                    self._anchor = (now, max(self.current, self.start_ns))
                due = self._anchor[0] + (log_time - self._anchor[1]) / 1e9 / self.speed
                if due > now:
                    self._pending = item
                    self._cond.wait(min(due - now, WAIT))
                    continue
                self._send(item)
                self.current = max(self.current, log_time)
                if now - last_time >= TIME_EVERY:
                    last_time = now
                    self.server.broadcast_time(self.current)

    def _broadcast_state(self) -> None:
        self.server.broadcast_time(self.current)
        self.server.broadcast_playback_state(PlaybackState(status=self.status, current_time=self.current,
                                                           playback_speed=self.speed, did_seek=False,
                                                           request_id=None))

    def close(self) -> None:
        self.rejections.flush()
        if self._it is not None:
            self._it.close()
        self.out.close()
        self.server.stop()

    def __enter__(self) -> "Player":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
