"""``formation live``: a running fleet on the Foxglove WebSocket protocol, as foxglove_bridge serves a ROS graph.

A Zenoh client of the run beside the recorder, off the hot path: it takes the plant's
truth at the live rate (``live/truth``, which the plant puts every few steps: 20 Hz of run
time by default, ``formation plant --live-rate``), the plant's status and every agent's
status, and serves the recording's 3D scene and Plot channels, made by the same code as
the recording's (:class:`formation.bus.foxglove.FoxgloveViz`), with ``plant/truth`` beside
them; statuses go out as they come. Everything is JSON
(bus.foxglove_ws). Its subscriptions are rings: a live view that falls behind drops its
oldest samples, it never holds the plant's router back. Every sample passes the checks
every receiver makes (bus.checks); one that fails is counted and dropped.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import zenoh

from ...bus import checks, schemas
from ...bus.foxglove import FoxgloveViz, message_schema
from ...bus.foxglove_ws import DEFAULT_HOST, DEFAULT_PORT, WsChannels, start_server, ws_url
from ...bus.keys import Keys
from ...bus.recorder import schema_of
from ...bus.recording import TRUTH_TOPIC
from ...bus.rejections import Rejections
from ...bus.session import ZenohOptions, fetch_scenario, open_session

log = logging.getLogger(__name__)

RING = 512  # samples each subscription keeps for the live view (25 s of live truths at 20 Hz)
POLL = 0.01  # s between two passes over the subscriptions
BATCH = 256  # samples taken from one subscription per pass


@dataclass
class LiveOptions:
    """What a live view needs: the run, how to reach it, where to serve."""

    run: str
    zenoh: ZenohOptions
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    boot_timeout: float = 60.0
    scenario_digest: str | None = None  # take only the plant's scenario with this sha256 (Scenario.digest)
    on_listening: Callable[[str], None] | None = None  # called with the ws:// URL once the server listens
    stop: threading.Event = field(default_factory=threading.Event)


def live_channels(n: int) -> list[tuple[str, str, bytes]]:
    """``(topic, schema name, schema)`` of the project messages a live view forwards for ``n`` robots."""
    def of(topic: str, cls: type[schemas.Message]) -> tuple[str, str, bytes]:
        return topic, schemas.schema_name(cls), message_schema(cls)

    return [of(TRUTH_TOPIC, schemas.WorldState), of("plant/status", schemas.PlantStatus),
            *(of(f"robot/{k}/status", schemas.AgentStatus) for k in range(1, n + 1))]


class LiveView:
    """Serves one run live until it is stopped; ``run()`` returns a process exit code."""

    def __init__(self, opts: LiveOptions) -> None:
        self.opts = opts
        self.keys = Keys(opts.run)
        self.rejections = Rejections(log, "live: messages")
        self.truths = 0  # truths drawn
        self.url = ""

    def run(self) -> int:
        o = self.opts
        session = server = channels = None
        subs: list[zenoh.Subscriber] = []
        try:
            import foxglove

            try:
                session = open_session(o.zenoh, o.stop)
            except InterruptedError:
                return 0
            try:
                sc = fetch_scenario(session, self.keys, o.boot_timeout, o.stop, o.scenario_digest)
            except TimeoutError as err:
                log.error("live: %s", err)
                return 2
            except InterruptedError:
                return 0
            limits = checks.Limits.of(sc)
            context = foxglove.Context()
            channels = WsChannels(context)
            viz = FoxgloveViz(sc, channels, decimated=True)
            # Every channel exists before a client can connect: one made while a client subscribes can be
            # refused to it ("Unknown channel ID", foxglove-sdk 0.30).
            for topic, name, data in live_channels(sc.n) + viz.channels():
                channels.channel(topic, name, data)
            server = start_server(f"formation {o.run}", o.host, o.port, context)
            self.url = ws_url(o.host, server.port)
            log.info("live: run %s on %s", o.run, self.url)
            if o.on_listening is not None:
                o.on_listening(self.url)
            truth_key = self.keys.live_truth
            keys = [truth_key, self.keys.plant_status, self.keys.agent_status("*")]
            subs = [session.declare_subscriber(k, zenoh.handlers.RingChannel(RING)) for k in keys]
            gc.collect()
            gc.freeze()
            while not o.stop.is_set():
                took = 0
                for sub in subs:
                    for _ in range(BATCH):
                        sample = sub.try_recv()
                        if sample is None:
                            break
                        took += 1
                        self._take(sample, channels, viz, limits, truth_key)
                if not took:
                    o.stop.wait(POLL)
            log.info("live: %d truths drawn, %d messages sent; %s", self.truths, channels.sent,
                     ", ".join(f"{k} {v}" for k, v in sorted(self.rejections.counts.items())) or "none invalid")
            return 0
        finally:
            self.rejections.flush()
            for sub in subs:
                sub.undeclare()
            if channels is not None:
                channels.close()
            if server is not None:
                server.stop()
            if session is not None:
                session.close()

    def _take(self, sample: zenoh.Sample, channels: WsChannels, viz: FoxgloveViz, limits: checks.Limits,
              truth_key: str) -> None:
        """One sample: checked as every receiver checks it, then drawn or forwarded."""
        key = str(sample.key_expr)
        topic = TRUTH_TOPIC if key == truth_key else self.keys.topic(key)
        cls = schema_of(topic)
        if cls is None:
            return
        try:
            msg = checks.receive(sample.payload.to_bytes(), cls, limits, topic=topic)
        except schemas.MessageError as err:
            self.rejections.reject(err.kind, f"{topic}: {err}")
            return
        now = time.time_ns()
        if key == truth_key:
            self.truths += 1
            channels.write_message(topic, msg, now)
            viz.on_truth(msg, now)
        else:
            channels.write_message(topic, msg, now)


def subscribe_all(url: str, stop: threading.Event, counts: dict[str, int], timeout: float = 60.0) -> None:
    """A minimal Foxglove client (the bench's): connect to ``url``, subscribe to every channel advertised and
    count the messages per topic into ``counts`` until ``stop`` is set. Retries the connection until ``timeout``."""
    import json

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    deadline = time.monotonic() + timeout
    while not stop.is_set():
        try:
            ws = connect(url, subprotocols=["foxglove.sdk.v1"], open_timeout=2.0)
            break
        except (OSError, TimeoutError):
            if time.monotonic() > deadline:
                raise
            stop.wait(0.1)
    else:
        return
    topics: dict[int, str] = {}
    with ws:
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the run ended and its live view with it
                return
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "advertise":
                    subs = []
                    for ch in m["channels"]:
                        sid = len(topics) + 1
                        topics[sid] = ch["topic"]
                        subs.append({"id": sid, "channelId": ch["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg[:1] == b"\x01":  # message data: opcode, subscription id, timestamp, payload
                topic = topics.get(int.from_bytes(msg[1:5], "little"), "?")
                counts[topic] = counts.get(topic, 0) + 1
