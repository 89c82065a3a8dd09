"""Bench item ``recording``: the recorder under a flood of numbered messages against a bare counter."""

from __future__ import annotations

import json
import secrets
import subprocess
import sys
import threading
import time


from .common import CHANNEL, Children, Figure, SCENARIO, _json_line, _python
from .lockstep import LockstepBench


def flood(listen: str, run: str, messages: int, robots: int, listener: str, boot_timeout: float = 60.0) -> dict:
    """A plant stand-in that serves a scenario and publishes ``messages`` numbered perceptions as fast as it can."""
    from ...bus import schemas
    from ...bus.keys import Keys
    from ...bus.publisher import NumberedPublisher
    from ...bus.scenario import read_scenario
    from ...bus.session import open_session, router_options

    keys = Keys(run)
    sc, _ = read_scenario(SCENARIO, [f"formation.lattice.count={robots}"])
    session = open_session(router_options(listen))
    scenario_json = json.dumps(sc.to_dict()).encode()
    q = session.declare_queryable(keys.scenario, lambda query: query.reply(keys.scenario, scenario_json))
    pubs = [NumberedPublisher(session, keys.perception(i + 1)) for i in range(robots)]
    status = NumberedPublisher(session, keys.plant_status)
    payloads = [schemas.encode(schemas.Perception(
        step=0, t=0.0, id=i + 1, state=schemas.RobotState(1.0 * i, 2.0, 0.1, 0.2, 0.3),
        neighbours=[schemas.Point((i + d) % robots + 1, 1.0 * d, 2.0) for d in (1, 2, 3, 4)], obstacles=[]))
        for i in range(robots)]
    token_key = keys.alive(listener, listener)
    deadline = time.monotonic() + boot_timeout
    while not list(session.liveliness().get(token_key, timeout=1.0)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {listener} came up within {boot_timeout:.0f} s")
        time.sleep(0.1)
    time.sleep(0.3)
    start = time.time()
    for k in range(messages):
        pubs[k % robots].put(payloads[k % robots])
    end = time.time()
    for _ in range(3):
        status.put(schemas.encode(schemas.PlantStatus(state="finished", mode="lockstep", step=0, steps=0, t=0.0,
                                                      live_agents=[])))
        time.sleep(0.05)
    while list(session.liveliness().get(token_key, timeout=1.0)) and time.monotonic() < deadline + 600:
        time.sleep(0.1)  # stay the router until the listener is done
    q.undeclare()
    session.close()
    return {"messages": messages, "start": start, "end": end, "publish_rate": messages / (end - start)}


def count(connect: str, run: str, messages: int) -> dict:
    """The bare listener: subscribe to the whole run and count numbered messages, no decode, no file."""
    from ...bus.keys import Keys
    from ...bus.publisher import sequence_of
    from ...bus.session import client_options, open_session

    keys = Keys(run)
    session = open_session(client_options(connect, timeout=60.0))
    done = threading.Event()
    state = {"n": 0, "gaps": 0, "last": None}
    last_seq: dict[str, int] = {}
    perception = "/perception"

    def on_sample(sample) -> None:
        key = str(sample.key_expr)
        if key == keys.plant_status:  # the flood is over: whatever is missing by now is lost
            threading.Timer(2.0, done.set).start()
        if not key.endswith(perception):
            return
        seq = sequence_of(sample)
        prev = last_seq.get(key)
        if prev is not None and seq is not None and seq > prev + 1:
            state["gaps"] += seq - prev - 1
        if seq is not None:
            last_seq[key] = seq
        state["n"] += 1
        if state["n"] >= messages:
            state["last"] = time.time()
            done.set()

    sub = session.declare_subscriber(keys.everything, on_sample)
    token = session.liveliness().declare_token(keys.alive("counter", "counter"))
    done.wait(timeout=600)
    token.undeclare()
    sub.undeclare()
    session.close()
    return {"received": state["n"], "gaps": state["gaps"], "last": state["last"]}


class RecordingBench(LockstepBench):
    """The suite with item recording."""

    def item_recording(self) -> None:
        from ...bus.recording import Recording
        from ..launch.launcher import free_port

        messages = self._steps(100_000, 20_000)
        robots = 20
        results = {}
        for listener in ("counter", "recorder"):
            self.progress("recording", f"{messages} messages to the {listener}")
            run = f"bench-{secrets.token_hex(4)}"
            endpoint = f"tcp/127.0.0.1:{free_port()}"
            kids = Children(self.work / f"flood-{listener}")
            mcap = self.work / f"flood-{run}.mcap"
            try:
                driver = kids.start("driver", _python("_flood", endpoint, run, str(messages), str(robots), listener),
                                    stdout=subprocess.PIPE)
                if listener == "recorder":
                    rec = kids.start("recorder", [sys.executable, "-m", "formation.tools.cli", "record", "--run", run,
                                                  "--connect", endpoint, "--can", f"zenoh:{CHANNEL}", "-o", str(mcap)])
                else:
                    rec = kids.start("counter", _python("_count", endpoint, run, str(messages)),
                                     stdout=subprocess.PIPE)
                while rec.poll() is None:
                    time.sleep(0.01)
                done = time.time()
                out, _ = driver.communicate(timeout=600)
                if driver.returncode != 0 or rec.returncode != 0:
                    raise RuntimeError(f"flood to {listener} failed:\n{kids.tail('driver')}\n{kids.tail(listener)}")
                fl = _json_line(out.decode())
                if listener == "recorder":
                    meta = Recording(mcap).metadata.get("recorder", {})
                    received = sum(v for k, v in json.loads(meta.get("received", "{}")).items()
                                   if k.endswith("/perception"))
                    gaps = sum(json.loads(meta.get("gaps", "{}")).values())
                    # The recorder leaves 0.5 s (its drain) after the last message it wrote.
                    span = done - 0.5 - fl["start"]
                    results[listener] = {"received": received, "gaps": gaps, "span_s": span,
                                         "rate": messages / span, "publish_rate": fl["publish_rate"],
                                         "file_mb": mcap.stat().st_size / 1e6}
                else:
                    c = _json_line(rec.stdout.read().decode()) if rec.stdout else {}
                    span = (c.get("last") or done) - fl["start"]
                    results[listener] = {"received": c.get("received"), "gaps": c.get("gaps"), "span_s": span,
                                         "rate": messages / span, "publish_rate": fl["publish_rate"]}
            finally:
                kids.stop()
        r, c = results["recorder"], results["counter"]
        lost = messages - int(r["received"] or 0) + int(r["gaps"] or 0)
        self.figures.append(Figure(
            "recording", "recorder messages/s, nothing lost", r["rate"] if lost == 0 else 0.0, "msg/s",
            "bare subscriber that only counts", c["rate"], goal="nothing lost", met=lost == 0,
            detail={"messages": messages, "received": r["received"], "gaps": r["gaps"],
                    "publisher_rate": r["publish_rate"], "bare_received": c["received"], "file_mb": r["file_mb"]}))
        n = max(self.agents)
        run = self._realtime(n)
        cpu = run["cpu_s"]
        wall = run["cpu_wall_s"] or run["stats"].wall_s
        total = sum(cpu.values())
        self.figures.append(Figure(
            "recording", f"recorder CPU in a realtime run, {n} agents", 100 * cpu.get("recorder", 0.0) / wall,
            "% of a core", "all processes of that run", 100 * total / wall, ratio_is="share of the run's CPU",
            detail={"plant_pct": 100 * cpu.get("plant", 0.0) / wall, "processes": len(cpu), "wall_s": wall}))
