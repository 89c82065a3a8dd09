"""Who each process of a run is: version, role, host, transport and resolved options.

Every process serves its description on ``formation/<run>/info/<role>/<name>`` (a Zenoh
queryable, so a recorder that joins later still gets it). The recorder asks each process
it sees come alive and writes the answer into the MCAP file as metadata record
``process/<role>/<name>``, and all of them together as the ``config.json`` attachment.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import sys
import time
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import zenoh

from .keys import Keys
from .recording import project_version
from .session import ZenohOptions

METADATA_PREFIX = "process/"


def _plain(value: Any) -> Any:
    """A JSON-friendly copy of an options value (dataclasses, paths, tuples; events and scenarios dropped)."""
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)
                if f.name not in ("stop", "scenario")}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def describe(role: str, name: str | int, *, options: object | None = None, zenoh_options: ZenohOptions | None = None,
             **fields_: str) -> dict[str, str]:
    """This process's description as MCAP metadata (string values only; ``options`` as JSON)."""
    info = {
        "role": role, "name": str(name), "version": project_version(), "host": socket.gethostname(),
        "pid": str(os.getpid()), "python": platform.python_version(), "platform": sys.platform,
        "started_ns": str(time.time_ns()),
    }
    if zenoh_options is not None:
        info["zenoh"] = json.dumps({"mode": zenoh_options.mode, "listen": list(zenoh_options.listen),
                                    "connect": list(zenoh_options.connect)})
    if options is not None:
        info["options"] = json.dumps(_plain(options), sort_keys=True)
    info.update({k: str(v) for k, v in fields_.items()})
    return info


class InfoServer:
    """Answers queries for this process's description; ``update`` adds fields learned later (transport)."""

    def __init__(self, session: zenoh.Session, keys: Keys, role: str, name: str | int, info: dict[str, str]) -> None:
        self.key = keys.info(role, name)
        self.info = dict(info)
        self._queryable = session.declare_queryable(self.key, self._reply)

    def _reply(self, query: zenoh.Query) -> None:
        query.reply(self.key, json.dumps(self.info).encode())

    def update(self, **fields_: str) -> None:
        self.info = {**self.info, **{k: str(v) for k, v in fields_.items()}}

    def undeclare(self) -> None:
        self._queryable.undeclare()


MAX_INFO = 64 << 10  # bytes of a process description taken (ours are 1-3 KB)


def ask(session: zenoh.Session, key: str, timeout: float = 2.0) -> dict[str, str] | None:
    """The description served at ``key``, or None if nobody answered in time, or with a usable one."""
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            if len(reply.ok.payload) > MAX_INFO:
                return None
            try:
                data = json.loads(reply.ok.payload.to_bytes())
            except (ValueError, RecursionError):  # not JSON, or nested beyond the parser's depth
                return None
            if isinstance(data, dict):
                return {str(k): str(v) for k, v in data.items()}
    return None


def _json_or_text(value: str) -> object:
    try:
        return json.loads(value)
    except (ValueError, RecursionError):  # a description not of this project's making: kept as it came
        return value


def config_json(described: dict[str, dict[str, str]]) -> bytes:
    """The ``config.json`` attachment: every process's description, its options as JSON again."""
    config = {name: {k: (_json_or_text(v) if k in ("options", "zenoh") else v) for k, v in info.items()}
              for name, info in sorted(described.items())}
    return json.dumps({"processes": config}, indent=1).encode()
