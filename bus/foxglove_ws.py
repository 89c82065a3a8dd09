"""A run's channels on the Foxglove WebSocket protocol, through foxglove-sdk's server (loopback by default).

The Foxglove and Lichtblick apps decode JSON, not msgpack, on a WebSocket connection, so
every message goes out JSON-encoded with a JSON Schema the app's parser takes: the
``viz/*`` channels as the recording has them (bus.foxglove), the project's own messages
(robot/<id>/status, plant/truth, ...) in the schema derived from their declaration
(:func:`formation.bus.foxglove.message_schema`). ``formation run --live`` (tools/foxglove/live.py) and
``formation replay --foxglove`` (tools/foxglove/playback.py) serve through :class:`WsChannels`.
"""

from __future__ import annotations

import re
from typing import Any

import msgspec

from . import schemas
from .foxglove import message_schema

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
JSON = "json"
SCHEMA_ENCODING = "jsonschema"
MAX_CHANNELS = 4096  # topics one server advertises at most (a hostile recording must not make millions)
_ADDRESS = re.compile(r"^(?:(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]*):)?(?P<port>\d{1,5})$")
_json = msgspec.json.Encoder()


def parse_address(text: str, default_port: int = DEFAULT_PORT) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT``, ``:PORT``, ``PORT``, ``[::1]:PORT`` or ``HOST`` (host defaults to 127.0.0.1).

    Port 0 asks the system for a free one. ValueError names what is wrong.
    """
    text = text.strip()
    m = _ADDRESS.match(text)
    if m is None:
        if text and re.fullmatch(r"[A-Za-z0-9.-]+|\[[0-9A-Fa-f:.]+\]", text):
            return text.strip("[]"), default_port
        raise ValueError(f"{text!r} is not HOST:PORT (e.g. 127.0.0.1:8765 or :8765)")
    port = int(m.group("port"))
    if port > 65535:
        raise ValueError(f"port {port} in {text!r} is above 65535")
    return (m.group("host") or DEFAULT_HOST).strip("[]"), port


def ws_url(host: str, port: int) -> str:
    """``ws://host:port`` (IPv6 hosts bracketed; 0.0.0.0 and :: shown as 127.0.0.1, where a local app connects)."""
    shown = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host)
    return f"ws://[{shown}]:{port}" if ":" in shown else f"ws://{shown}:{port}"


def app_url(url: str) -> str:
    """The Foxglove web app's address that opens the WebSocket ``url`` as its data source."""
    return f"https://app.foxglove.dev/?ds=foxglove-websocket&ds.url={url}"


def without_nulls(obj: Any) -> Any:
    """``obj`` with every null field left out: the app's schemas (app_schema) type an optional field by its value."""
    if isinstance(obj, dict):
        return {k: without_nulls(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, list):
        return [without_nulls(v) for v in obj]
    return obj


class WsChannels:
    """The channels of one foxglove-sdk context by topic, each made on first use, every message sent as JSON.

    A bus.foxglove.JsonSink, so :class:`formation.bus.foxglove.FoxgloveViz` writes its views
    here as it writes them into a recording. A message on a channel no client subscribed
    to is not encoded at all.
    """

    def __init__(self, context: Any) -> None:
        import foxglove

        self._fox = foxglove
        self.context = context
        self._channels: dict[str, Any] = {}
        self.sent = 0
        """Messages logged to a channel some client subscribed to."""

    def channel(self, topic: str, schema_name: str, schema_data: bytes) -> Any:
        """The channel of ``topic``, advertised with this schema when first asked for."""
        ch = self._channels.get(topic)
        if ch is None:
            if len(self._channels) >= MAX_CHANNELS:
                raise ValueError(f"more than {MAX_CHANNELS} topics: {topic!r} not advertised")
            schema = self._fox.Schema(name=schema_name, encoding=SCHEMA_ENCODING, data=schema_data)
            ch = self._channels[topic] = self._fox.Channel(topic, schema=schema, message_encoding=JSON,
                                                            context=self.context)
        return ch

    def write_json(self, topic: str, schema_name: str, schema_data: bytes, obj: object, log_time_ns: int,
                   publish_time_ns: int | None = None) -> None:
        """Send ``obj`` (a dict or a msgspec struct) on ``topic``, stamped ``log_time_ns``."""
        ch = self.channel(topic, schema_name, schema_data)
        if ch.has_sinks():
            ch.log(_json.encode(obj), log_time=log_time_ns)
            self.sent += 1

    def write_message(self, topic: str, msg: schemas.Message, log_time_ns: int) -> None:
        """Send a project message on ``topic`` in the schema derived from its declaration, its nulls left out."""
        cls = type(msg)
        ch = self.channel(topic, schemas.schema_name(cls), message_schema(cls))
        if ch.has_sinks():
            ch.log(_json.encode(without_nulls(msgspec.to_builtins(msg))), log_time=log_time_ns)
            self.sent += 1

    def write_encoded(self, topic: str, schema_name: str, schema_data: bytes, data: bytes, log_time_ns: int) -> None:
        """Send JSON bytes as they are (a recording's JSON channel)."""
        ch = self.channel(topic, schema_name, schema_data)
        if ch.has_sinks():
            ch.log(data, log_time=log_time_ns)
            self.sent += 1

    def close(self) -> None:
        """Unadvertise every channel."""
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()


def start_server(name: str, host: str, port: int, context: Any, **kwargs: Any) -> Any:
    """foxglove-sdk's WebSocket server for ``context`` on host:port; OSError naming the address if it cannot listen."""
    import foxglove

    try:
        return foxglove.start_server(name=name, host=host, port=port, context=context, **kwargs)
    except Exception as err:  # noqa: BLE001 - the SDK raises its own error type for a port in use
        raise OSError(str(err).removeprefix("FoxgloveError: ")) from None
