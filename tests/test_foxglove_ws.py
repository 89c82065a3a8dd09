"""The Foxglove WebSocket side (issue 17, parts 2 and 3): ``formation run --live`` and ``formation replay --foxglove``.

Checked with a client no one here wrote: the official @foxglove/ws-protocol client from npm
(tests/foxglove_app/ws_client.js, over the ``ws`` package), which subscribes to every channel
the server advertises. Every message it receives must validate against the schema advertised
with it, every channel must parse in the Foxglove app's own parser (the harness of
test_foxglove_app), and what it shows must be what the recording holds.
"""

from __future__ import annotations

import base64
import collections
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from jsonschema import Draft202012Validator

from formation.bus.foxglove import FOXGLOVE_SCHEMA_FILES, WORLD_TOPIC, foxglove_schema
from formation.bus.foxglove_ws import parse_address, ws_url
from formation.bus.recording import Recording
from formation.tools.launch.launcher import free_port
from formation.tools.foxglove.layout import foxglove_layout, layout_topics, leaves

from conftest import ROOT, SCENARIOS, cache_lock
from test_foxglove_app import _check, _harness, _unavailable, parser  # noqa: F401 - parser is a fixture

CLIENT = ROOT / "tests" / "foxglove_app" / "ws_client.js"
PACKAGES = ["@foxglove/ws-protocol@0.8.0", "ws@8.18.3"]
CLI = [sys.executable, "-m", "formation.tools.cli"]


@pytest.fixture(scope="module")
def ws_client() -> Path:
    """node_modules with the official client and ws, fetched from npm into the cache once."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        _unavailable("no node or npm")
    mods = Path(os.environ.get("FORMATION_CACHE_DIR") or Path.home() / ".cache" / "formation") / "foxglove-ws"
    with cache_lock(mods):
        if not (mods / "node_modules" / "@foxglove" / "ws-protocol").exists() or \
                not (mods / "node_modules" / "ws").exists():
            (mods / "package.json").write_text('{"name": "formation-foxglove-ws-test", "private": true}\n')
            r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", *PACKAGES], cwd=mods,
                               capture_output=True, text=True, timeout=600)
            if r.returncode != 0:
                _unavailable(f"npm install {' '.join(PACKAGES)} failed: {(r.stdout + r.stderr)[-500:]}")
    return mods / "node_modules"


def _wait_listening(port: int, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"exited with {proc.returncode} before listening"
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    pytest.fail(f"nothing listened on 127.0.0.1:{port} within {timeout:.0f} s")


def _client(mods: Path, url: str, plan: dict, tmp_path: Path) -> dict:
    """What the official client received, following ``plan`` (see ws_client.js)."""
    path = tmp_path / "plan.json"
    path.write_text(json.dumps(plan))
    result = tmp_path / "received.json"
    r = subprocess.run(["node", str(CLIENT), url, str(path), str(result)], capture_output=True, text=True,
                       timeout=plan["duration_ms"] / 1000 + 60, env={**os.environ, "NODE_PATH": str(mods)})
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(result.read_text())
    assert not out["errors"], out["errors"][:5]
    assert not [s for s in out["statuses"] if s["level"] >= 1], out["statuses"][:5]
    return out


def _validate(out: dict) -> dict[str, list[dict]]:
    """Every message decoded and validated against its channel's schema; the decoded messages by topic."""
    validators = {t: Draft202012Validator(json.loads(c["schema"])) for t, c in out["channels"].items()}
    for t, c in out["channels"].items():
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema", (t, c["encoding"])
        if c["schemaName"] in FOXGLOVE_SCHEMA_FILES:  # the published @foxglove/schemas, not a copy of our own
            assert json.loads(c["schema"]) == json.loads(foxglove_schema(c["schemaName"])), t
    by_topic: dict[str, list[dict]] = {}
    for m in out["messages"]:
        msg = json.loads(m["data"])
        errors = sorted(validators[m["topic"]].iter_errors(msg), key=str)
        assert not errors, (m["topic"], msg, [e.message for e in errors[:3]])
        by_topic.setdefault(m["topic"], []).append({**msg, "_ts": int(m["timestamp"]), "_t_ms": m["t_ms"]})
    return by_topic


def _app_parses(parser, out: dict, by_topic: dict, tmp_path: Path) -> None:  # noqa: F811
    """The Foxglove app's own parser takes every advertised channel and decodes a message of it."""
    channels = [{"topic": t, "messageEncoding": c["encoding"],
                 "schema": {"name": c["schemaName"], "encoding": c["schemaEncoding"],
                            "data": base64.b64encode(c["schema"].encode()).decode()},
                 "message": base64.b64encode(json.dumps({k: v for k, v in by_topic[t][0].items()
                                                         if not k.startswith("_")}).encode()).decode()
                 if by_topic.get(t) else None}
                for t, c in sorted(out["channels"].items())]
    results = _harness(parser, channels, tmp_path / "ws-channels.json")
    _check({x["topic"]: {**x, "encoding": "json"} for x in results})


def _truths(run: Path) -> dict[int, object]:
    return {r.message.step: r.message for r in Recording(run / "run.mcap").messages(["plant/truth"])}


def test_addresses() -> None:
    assert parse_address("127.0.0.1:9000") == ("127.0.0.1", 9000)
    assert parse_address(":9001") == ("127.0.0.1", 9001)
    assert parse_address("9002") == ("127.0.0.1", 9002)
    assert parse_address("[::1]:9003") == ("::1", 9003)
    assert parse_address("localhost") == ("localhost", 8765)
    for bad in ("1.2.3.4:70000", "a b:1", "host:port"):
        with pytest.raises(ValueError, match="HOST:PORT|above 65535"):
            parse_address(bad)
    assert ws_url("0.0.0.0", 8765) == "ws://127.0.0.1:8765"
    assert ws_url("::1", 8765) == "ws://[::1]:8765"


@pytest.mark.distributed
def test_live_view_of_a_running_fleet(ws_client: Path, parser, tmp_path: Path) -> None:  # noqa: F811
    """A realtime V-A run with --live: the client sees every channel, valid, and the poses the recording has."""
    port = free_port()
    run = tmp_path / "run"
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "formation.toml"), "--mode", "realtime", "--set",
                             "duration=8", "--live", f"127.0.0.1:{port}", "-o", str(run), "-q", "--no-plots"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        _wait_listening(port, proc)
        # in realtime the view runs on idle CPU time only (SCHED_IDLE): it can slow itself, never the run
        live = [c for c in psutil.Process(proc.pid).children(recursive=True) if "live" in c.cmdline()]
        assert len(live) == 1 and os.sched_getscheduler(live[0].pid) == os.SCHED_IDLE
        out = _client(ws_client, f"ws://127.0.0.1:{port}", {"duration_ms": 4000}, tmp_path)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout[-3000:]
    assert out["serverInfo"]["name"].startswith("formation ")
    robots = [f"viz/robot/{k}/state" for k in range(1, 6)]
    expected = {"plant/truth", "plant/status", *(f"robot/{k}/status" for k in range(1, 6)), *robots,
                *(f"viz/robot/{k}/trail" for k in range(1, 6)), "viz/lyapunov", "viz/transforms", "viz/links",
                "viz/robots", "viz/sensing"}
    assert set(out["channels"]) == expected
    by_topic = _validate(out)
    assert set(by_topic) == expected, expected - set(by_topic)
    _app_parses(parser, out, by_topic, tmp_path)
    truths = _truths(run)
    drawn = by_topic["plant/truth"]
    # 20 Hz of run time, every 10th step: 4 s of client is about 80 truths
    assert len(drawn) >= 40 and all(m["step"] % 10 == 0 for m in drawn)
    for m in drawn:
        ws = truths[m["step"]]
        assert (m["x"], m["y"], m["theta"], m["v"]) == (ws.x, ws.y, ws.theta, ws.v)
    for k, topic in enumerate(robots):
        for m in by_topic[topic]:
            ws = truths[m["step"]]
            assert (m["x"], m["y"], m["theta"]) == (ws.x[k], ws.y[k], ws.theta[k])
    for k in range(1, 6):  # each agent's state machine as it went, running among it
        assert "running" in {m["state"] for m in by_topic[f"robot/{k}/status"]}
    log = (run / "logs" / "live.log").read_text()
    assert "truths drawn" in log and "none invalid" in log


@pytest.mark.distributed
def test_formation_live_attaches_to_a_running_fleet(ws_client: Path, tmp_path: Path) -> None:
    """`formation live --run ID --connect ENDPOINT` on its own, against a run started without --live."""
    run = tmp_path / "run"
    proc = subprocess.Popen([*CLI, "run", str(SCENARIOS / "formation.toml"), "--mode", "realtime", "--set",
                             "duration=10", "-o", str(run), "--no-plots"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "COLUMNS": "200"})
    live = None
    try:
        first = proc.stdout.readline()  # "run <id>: 5 agents, realtime, plant at <endpoint>"
        words = first.split()
        run_id, endpoint = words[1].rstrip(":"), words[-1]
        port = free_port()
        live = subprocess.Popen([*CLI, "live", "--run", run_id, "--connect", endpoint, "--address",
                                 f"127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        _wait_listening(port, live)
        # 6 s of the 10 s run: the view is up before the plant has booted and stepped (2-3 s of it)
        out = _client(ws_client, f"ws://127.0.0.1:{port}", {"duration_ms": 6000}, tmp_path)
        live.terminate()
        log, _ = live.communicate(timeout=30)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        for p in (live, proc):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    assert proc.returncode == 0, stdout[-3000:]
    assert live.returncode == 0, log[-3000:]
    assert f"live: ws://127.0.0.1:{port}" in log and "none invalid" in log
    by_topic = _validate(out)
    truths = _truths(run)
    assert len(by_topic["plant/truth"]) >= 20
    for m in by_topic["plant/truth"]:
        assert m["x"] == truths[m["step"]].x


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A lockstep V-A run of 4 s: every channel a distributed recording has, the CAN view among them."""
    run = tmp_path_factory.mktemp("replay") / "run"
    r = subprocess.run([*CLI, "run", str(SCENARIOS / "formation.toml"), "--set", "duration=4", "-o", str(run), "-q",
                        "--no-plots"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    return run


@pytest.mark.distributed
def test_replay_into_the_app_timeline(ws_client: Path, parser, recorded: Path, tmp_path: Path) -> None:  # noqa: F811
    """Seek, play, pause and speed from the client: the state of the time sought, silence while paused,
    recorded timing while playing, every channel (the CAN view too) valid and parsed by the app."""
    rec = Recording(recorded / "run.mcap")
    stats = rec.summary.statistics
    t0, t1 = stats.message_start_time, stats.message_end_time
    truth_times = [m[2].log_time for m in rec.raw_messages(["plant/truth"])]
    seek = truth_times[len(truth_times) // 3]  # a third into the steps: messages on every channel around it
    port = free_port()
    proc = subprocess.Popen([*CLI, "replay", str(recorded), "--foxglove", f"127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rest = (t1 - seek) / 1e9
    plan = {"duration_ms": int(5600 + 1000 * rest / 4), "max_per_channel": 1_000_000, "actions": [
        {"at_ms": 300, "command": "pause", "seek_ns": str(seek)},
        {"at_ms": 1600, "command": "play", "speed": 1.0},
        {"at_ms": 2600, "command": "pause", "speed": 1.0},
        {"at_ms": 3600, "command": "play", "speed": 4.0}]}
    try:
        _wait_listening(port, proc)
        out = _client(ws_client, f"ws://127.0.0.1:{port}", plan, tmp_path)
    finally:
        proc.terminate()
        stdout, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, stdout[-3000:]
    info = out["serverInfo"]
    assert {"playbackControl", "time"} <= set(info["capabilities"])
    assert info["dataStartTime"]["sec"] * 10**9 + info["dataStartTime"]["nsec"] == t0
    served = set(rec.topics) - {"capture/can/can0"}  # the raw transport samples; their frames are can/can0
    assert set(out["channels"]) == served
    by_topic = _validate(out)
    _app_parses(parser, out, by_topic, tmp_path)

    states = {p["request_id"]: p for p in out["playback"]}
    assert states["req-0"]["did_seek"] and states["req-0"]["status"] == 1 and int(states["req-0"]["current_time"]) == seek
    assert states["req-1"]["status"] == 0 and states["req-2"]["status"] == 1
    assert states["req-3"]["speed"] == 4.0
    assert out["playback"][-1]["status"] == 3 and int(out["playback"][-1]["current_time"]) == t1  # ended

    msgs = out["messages"]
    backfill = [m for m in msgs if m["t_ms"] < states["req-1"]["t_ms"]]
    # The state of the time sought: per channel, the last message before it (the truth of the step before).
    assert backfill and all(int(m["timestamp"]) < seek for m in backfill)
    # Then silence, paused: one message a channel, however late a loaded machine delivers them after the seek.
    per_topic = collections.Counter(m["topic"] for m in backfill)
    assert set(per_topic.values()) == {1}, per_topic
    truth = [json.loads(m["data"]) for m in backfill if m["topic"] == "plant/truth"]
    want = [r.message for r in rec.messages(["plant/truth"]) if r.log_time_ns < seek][-1]
    assert len(truth) == 1 and truth[0]["step"] == want.step and truth[0]["x"] == want.x
    assert {m["topic"] for m in backfill} >= {"plant/truth", "viz/robots", "viz/transforms", "can/can0"}

    played = [m for m in msgs if states["req-1"]["t_ms"] <= m["t_ms"] < states["req-2"]["t_ms"]]
    assert len(played) > 1000
    assert min(int(m["timestamp"]) for m in played) >= seek
    # recorded timing at 1x: the log-time span of what came in that second is about a second
    span = (max(int(m["timestamp"]) for m in played) - min(int(m["timestamp"]) for m in played)) / 1e9
    assert 0.7 < span < 1.2, span
    paused = [m for m in msgs if states["req-2"]["t_ms"] + 100 < m["t_ms"] < states["req-3"]["t_ms"]]
    assert not paused, paused[:3]
    after = [m for m in msgs if m["t_ms"] >= states["req-3"]["t_ms"]]
    assert int(after[-1]["timestamp"]) > int(played[-1]["timestamp"])
    got = {t: len(v) for t, v in by_topic.items()}
    # everything from the time sought to the end came, once, after what the seek sent of the time before
    for topic in ("plant/truth", "can/can0", "viz/robot/3/state", "robot/2/control"):
        times = [m[2].log_time for m in rec.raw_messages([topic])]
        before = any(seek - 2 * 10**9 <= t < seek for t in times)
        assert got[topic] == sum(t >= seek for t in times) + before, topic
    _check_layout(out, by_topic)


def _field(schema: dict, path: list[str]) -> bool:
    """Whether ``path`` (field names) leads somewhere in a JSON Schema."""
    for name in path:
        props = schema.get("properties", {})
        if name not in props:
            return False
        schema = props[name]
    return True


def _check_layout(out: dict, by_topic: dict[str, list[dict]]) -> None:
    """docs/foxglove-layout.json: every topic and message path it names is served, in the schema and in messages."""
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    assert layout == foxglove_layout(5)  # the shipped file is the one the code makes (formation layout)
    assert leaves(layout["layout"]) == set(layout["configById"])
    named = layout_topics(layout)
    # viz/world is drawn for scenarios with obstacles or a target; V-A has neither
    assert named["topics"] - set(out["channels"]) <= {WORLD_TOPIC}
    for path in named["paths"]:
        topic, *fields = path.split(".")
        assert topic in out["channels"], path
        assert _field(json.loads(out["channels"][topic]["schema"]), fields), path
        assert any(all(f in m for f in fields[:1]) for m in by_topic[topic]), path
    frames = {t["parent_frame_id"] for m in by_topic["viz/transforms"] for t in m["transforms"]}
    assert frames == {layout["configById"]["3D!formation"]["followTf"]}
    assert by_topic["can/can0"][0].keys() >= {"arbitration_id", "name", "signals", "data"}


def test_layout_command(tmp_path: Path, capsys) -> None:
    from formation.tools.cli import main

    out = tmp_path / "layout.json"
    assert main(["layout", "--robots", "20", "-o", str(out)]) == 0
    layout = json.loads(out.read_text())
    assert layout == foxglove_layout(20)
    assert len(layout["configById"]["Plot!speed"]["paths"]) == 20
    assert "viz/robot/20/trail" in layout["configById"]["3D!formation"]["topics"]
    assert main(["layout", "--robots", "65"]) == 2
    assert "1..64 robots" in capsys.readouterr().err
    assert main(["layout", "--can-channel", "a/b"]) == 2
    assert "--can-channel: CAN channel 'a/b'" in capsys.readouterr().err


@pytest.mark.parametrize("rate, message", [("nan", "give a rate in Hz, 0 or more"), ("-1", "give a rate in Hz"),
                                           ("1000", "at most the step rate, 200 Hz")])
def test_a_live_rate_the_plant_cannot_keep_is_one_error(rate: str, message: str, capsys) -> None:
    from formation.tools.cli import main

    with pytest.raises(SystemExit) if rate != "1000" else __import__("contextlib").nullcontext():
        assert main(["plant", str(SCENARIOS / "formation.toml"), "--live-rate", rate]) == 2
    assert message in capsys.readouterr().err
