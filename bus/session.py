"""Zenoh sessions, always configured explicitly: no multicast scouting, no gossip, fixed endpoints.

Zenoh's default configuration multicasts scouting packets on every interface and listens
on all addresses. Every session of this project is opened through :func:`open_session`,
which switches both off whatever a user's config file says, and takes its endpoints
from the command line (default: loopback only).
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import zenoh

from .keys import Keys
from .rejections import Rejections
from .scenario import MAX_FILE_BYTES, Scenario, parse_scenario

log = logging.getLogger("formation.session")
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Mode = Literal["router", "peer", "client"]
# Zenoh's link protocols (zenoh 1.x locators are PROTOCOL/ADDRESS, e.g. tcp/127.0.0.1:7447, tls/[::1]:7447).
PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock")
HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")  # ADDRESS is HOST:PORT, then optional #/? parameters
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^\s/:\[\]]+):(\d{1,5})([#?]\S*)?")


def check_endpoint(text: str) -> str:
    """``text`` if it is a Zenoh endpoint (PROTOCOL/ADDRESS), else ValueError naming what is wrong.

    Zenoh refuses a malformed one only when the session opens, and a client retries that
    until its connect timeout: a typo would be a minute of silence instead of one error.
    """
    proto, sep, address = text.partition("/")
    if not sep or not address.strip() or proto not in PROTOCOLS:
        raise ValueError(f"Zenoh endpoint {text!r}: not PROTOCOL/ADDRESS with PROTOCOL one of {', '.join(PROTOCOLS)} "
                         f"(e.g. {DEFAULT_ENDPOINT})")
    if proto in HOST_PORT_PROTOCOLS:
        host_port = _HOST_PORT.fullmatch(address)
        if host_port is None:
            raise ValueError(f"Zenoh endpoint {text!r}: {proto} needs HOST:PORT (e.g. {DEFAULT_ENDPOINT}, "
                             f"tcp/[::1]:7447)")
        port = int(host_port.group(2))
        if port > 65535:  # 0 is one: a router listening there takes any free port
            raise ValueError(f"Zenoh endpoint {text!r}: port {port} is not in 0..65535")
    return text


@dataclass(frozen=True)
class ZenohOptions:
    """How a process joins the run's Zenoh network.

    The plant is a router that listens (``listen``); every other process is a client that
    connects to it (``connect``). ``config_file`` is a JSON5 Zenoh config used as the base
    (for TLS, access control, ...); scouting and gossip stay off regardless.
    """

    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    mode: Mode = "client"
    config_file: Path | None = None
    connect_timeout_ms: int = 10_000
    extra: dict[str, object] = field(default_factory=dict)


CLIENT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}

SAFETY = {
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": False,
}


def build_config(opts: ZenohOptions) -> zenoh.Config:
    """A Zenoh config from the options, with multicast scouting and gossip forced off."""
    conf = zenoh.Config.from_file(str(opts.config_file)) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.mode == "client":
        # Wait for the plant instead of failing at once when it is not listening yet.
        conf.insert_json5("connect/timeout_ms", json.dumps(opts.connect_timeout_ms))
        conf.insert_json5("connect/exit_on_failure", "true")
        # Retry every 0.1-0.5 s (default 1-4 s): a run's processes start within a second.
        conf.insert_json5("connect/retry", json.dumps(CLIENT_RETRY))
    # Samples then carry the sender's HLC timestamp: the recorder's publish times.
    conf.insert_json5("timestamping/enabled", "true")
    # No shared-memory segments: a killed process would leave them in /dev/shm, and every
    # message of a run is small enough for the network path.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    for key, value in {**SAFETY, **opts.extra}.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


CONNECT_SLICE_MS = 250  # a client stopped while it connects notices within this


def open_session(opts: ZenohOptions, stop: threading.Event | None = None) -> zenoh.Session:
    """Open a session; the caller closes it (use ``with`` or ``finally``).

    A client waits up to its connect timeout for its router. With ``stop`` it tries in slices
    of ``CONNECT_SLICE_MS`` and raises InterruptedError once ``stop`` is set (SIGTERM or
    Ctrl-C): one blocking open cannot be interrupted, and a process stopped while its plant is
    gone would otherwise hold on for the whole timeout (zenoh.ZError when that passes).
    """
    if stop is None or opts.mode != "client":
        return zenoh.open(build_config(opts))
    deadline = time.monotonic() + opts.connect_timeout_ms / 1000
    while True:
        if stop.is_set():
            raise InterruptedError("stopped while connecting")
        left_ms = max(1, int((deadline - time.monotonic()) * 1000))
        try:
            return zenoh.open(build_config(replace(opts, connect_timeout_ms=min(CONNECT_SLICE_MS, left_ms))))
        except zenoh.ZError:
            if time.monotonic() >= deadline:
                raise


def file_endpoints(config_file: Path | None, which: str, mode: str) -> tuple[str, ...]:
    """The ``listen`` or ``connect`` endpoints a Zenoh config file names for ``mode`` (a list, or one per mode).

    Zenoh's own defaults (a router listens on ``tcp/[::]:7447``, every interface) do not count.
    """
    if config_file is None:
        return ()
    key = f"{which}/endpoints"
    raw = zenoh.Config.from_file(str(config_file)).get_json(key)
    if raw == zenoh.Config().get_json(key):
        return ()
    value = json.loads(raw or "null")
    if isinstance(value, dict):
        value = value.get(mode)
    return tuple(str(e) for e in value) if isinstance(value, list) else ()


def router_options(listen: str | None = None, config_file: Path | None = None) -> ZenohOptions:
    """Options of the plant: a router listening on ``listen`` (else the config file's endpoints, else the default)."""
    endpoints = (listen,) if listen else file_endpoints(config_file, "listen", "router") or (DEFAULT_ENDPOINT,)
    return ZenohOptions(connect=(), listen=endpoints, mode="router", config_file=config_file)


def client_options(connect: str | None = None, config_file: Path | None = None,
                   timeout: float = 60.0) -> ZenohOptions:
    """Options of an agent, recorder or launcher: a client of the plant's router (waits ``timeout`` s for it).

    Without ``connect`` it connects where the config file says, else to the default endpoint.
    """
    endpoints = (connect,) if connect else file_endpoints(config_file, "connect", "client") or (DEFAULT_ENDPOINT,)
    return ZenohOptions(connect=endpoints, listen=(), mode="client", config_file=config_file,
                        connect_timeout_ms=int(timeout * 1000))


def fetch_scenario(session: zenoh.Session, keys: Keys, timeout: float, stop: threading.Event,
                   digest: str | None = None) -> Scenario:
    """Ask the plant for the run's scenario, retrying until it answers or ``timeout`` passes.

    Any session of the run's network can declare a queryable on the scenario key, so not the
    first reply is taken: with ``digest`` only a scenario whose :meth:`Scenario.digest` it is,
    from whoever; without, only the reply of the plant, i.e. of the Zenoh router this client
    is connected to (the plant is the run's router, reached at the endpoint it was told,
    authenticated by TLS with --secure; any other queryable has another Zenoh id, which a
    reply carries as ``replier_id``). Other replies are counted, logged once per kind, and
    the query is asked again.
    """
    rejections = Rejections(log, f"replies to {keys.scenario}")
    deadline = time.monotonic() + timeout
    while not stop.is_set():
        plant = set(session.info.routers_zid())
        # Every queryable, every reply: the default (best matching, consolidated) could hide the plant's.
        for reply in session.get(keys.scenario, timeout=1.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE):
            sc = _accept(reply, keys, digest, plant, rejections)
            if sc is not None:
                if rejections.counts:
                    log.warning("%s: took scenario %r (sha256 %s) after rejecting %s", keys.scenario, sc.name,
                                sc.digest(), dict(rejections.counts))
                return sc
        if time.monotonic() > deadline:
            rejected = f"; rejected replies: {dict(rejections.counts)}" if rejections.counts else ""
            wanted = f"the scenario with sha256 {digest}" if digest else "the plant (the Zenoh router)"
            raise TimeoutError(f"no reply from {wanted} on {keys.scenario} within {timeout:.0f} s{rejected}")
        stop.wait(0.2)
    raise InterruptedError("stopped while waiting for the plant")


def _accept(reply: zenoh.Reply, keys: Keys, digest: str | None, plant: set,
            rejections: Rejections) -> Scenario | None:
    """The scenario of a reply if it is one to take (see :func:`fetch_scenario`), else None, counted."""
    replier = reply.replier_id.zid if reply.replier_id is not None else None
    if reply.ok is None:
        rejections.reject("error", f"an error reply from {replier}")
        return None
    if digest is None and replier not in plant:
        rejections.reject("not_plant", f"a reply from {replier}, not from the plant (router "
                          f"{', '.join(map(str, plant)) or 'none'}); pass --scenario-digest to take any that matches")
        return None
    size = len(reply.ok.payload)
    if size > MAX_FILE_BYTES:  # before copying it
        rejections.reject("too_large", f"{size} bytes from {replier}, more than a scenario file may be")
        return None
    payload = reply.ok.payload.to_bytes()
    try:
        sc = parse_scenario(json.loads(payload), f"scenario from {replier}")
    except (ValueError, RecursionError) as err:  # not JSON, not UTF-8, not a scenario, nested without end
        rejections.reject("invalid", str(err)[:300])
        return None
    if digest is not None and sc.digest() != digest:
        rejections.reject("digest", f"scenario {sc.name!r} from {replier} has sha256 {sc.digest()}, not {digest}")
        return None
    return sc
