"""Foxglove channels of a recording: published schemas, decimation, frames, and scalars equal to the truth."""

from __future__ import annotations

import base64
import copy
import json
import math
import tomllib
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from formation.bus import foxglove as fx
from formation.bus import checks, schemas
from formation.bus.recorder import RecorderNode, RecorderOptions
from formation.bus.recording import TRUTH_TOPIC, Recorder, Recording
from formation.bus.session import ZenohOptions
from formation.tools.logs.metrics import lyapunov
from formation.tools.logs.report import analyse
from formation.tools.sim import run_sim
from formation.tools.logs.timeseries import load_series

from conftest import ROOT, make_scenario

DURATION = 1.0  # 201 truth steps: 21 scene frames, 6 trail frames, 2 static frames at the defaults
SCHEMA_DIR = ROOT / "bus" / "foxglove_schemas"


@pytest.fixture(scope="module")
def obstacle_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    run_sim(make_scenario("obstacle", duration=DURATION), path)
    return path


def _read(path: Path) -> tuple[dict[str, list[tuple[int, dict]]], dict[str, tuple[str, str, bytes]],
                                 dict[int, schemas.WorldState]]:
    """JSON messages by topic as (log time, object), each topic's (encoding, schema name, schema data), truth by log time."""
    msgs: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    channels: dict[str, tuple[str, str, bytes]] = {}
    truth: dict[int, schemas.WorldState] = {}
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages():
            if channel.topic == TRUTH_TOPIC:
                truth[m.log_time] = schemas.decode(m.data, schemas.WorldState)
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                channels[channel.topic] = (channel.message_encoding, schema.name, schema.data)
                msgs[channel.topic].append((m.log_time, json.loads(m.data)))
    return msgs, channels, truth


def _strict(schema: object) -> object:
    """The schema with every listed property required and no others allowed: catches missing and misspelt fields."""
    if isinstance(schema, dict):
        out = {k: _strict(v) for k, v in schema.items()}
        if schema.get("type") == "object" and "properties" in schema:
            out["required"] = sorted(schema["properties"])
            out["additionalProperties"] = False
        return out
    if isinstance(schema, list):
        return [_strict(v) for v in schema]
    return schema


def _published(name: str) -> dict:
    return json.loads((SCHEMA_DIR / fx.FOXGLOVE_SCHEMA_FILES[name]).read_text())


def test_every_viz_message_validates_against_its_published_schema(obstacle_run: Path) -> None:
    msgs, channels, _ = _read(obstacle_run)
    names = {name for _, name, _ in channels.values()}
    assert names == {fx.SCENE_UPDATE, fx.FRAME_TRANSFORMS, fx.POSES_IN_FRAME, "formation.VizRobot",
                     "formation.VizLyapunov"}
    validators = {}
    for topic, (_, name, data) in channels.items():
        schema = json.loads(data)
        if name.startswith("foxglove."):
            assert data == (SCHEMA_DIR / fx.FOXGLOVE_SCHEMA_FILES[name]).read_bytes(), "the published file, unchanged"
            assert schema["title"] == name
        else:
            assert schema == fx.app_schema(schemas.json_schema(fx.VizRobot if name == "formation.VizRobot"
                                                               else fx.VizLyapunov))
        jsonschema.Draft202012Validator.check_schema(schema)
        validators[topic] = (jsonschema.Draft202012Validator(schema), jsonschema.Draft202012Validator(_strict(schema)))
    checked = 0
    for topic, rows in msgs.items():
        published, strict = validators[topic]
        for _, obj in rows:
            published.validate(obj)
            strict.validate(obj)
            checked += 1
    assert checked == sum(len(r) for r in msgs.values()) == 6 * 201 + 2 * 21 + 5 * 6 + 3 * 2


def test_strict_check_catches_a_misspelt_or_missing_field() -> None:
    """The validation above can fail: a SceneUpdate with a typo or a missing field is rejected."""
    good = fx.world_objects(make_scenario("obstacle"), 1)
    strict = jsonschema.Draft202012Validator(_strict(_published(fx.SCENE_UPDATE)))
    strict.validate(good)
    typo = copy.deepcopy(good)
    typo["entities"][0]["frame_lock"] = typo["entities"][0].pop("frame_locked")
    missing = copy.deepcopy(good)
    del missing["entities"][0]["cylinders"][0]["top_scale"]
    wrong_type = copy.deepcopy(good)
    wrong_type["entities"][0]["lines"] = [fx.line(3, [], fx.color((1, 1, 1)))]  # no line type 3
    for bad in (typo, missing):
        assert not strict.is_valid(bad)
    assert not jsonschema.Draft202012Validator(_published(fx.SCENE_UPDATE)).is_valid(wrong_type)


def test_channels_and_decimated_counts(obstacle_run: Path) -> None:
    sc = make_scenario("obstacle", duration=DURATION)
    msgs, channels, truth = _read(obstacle_run)
    steps = sc.steps + 1
    scene = [k for k in range(steps) if k % 10 == 0]   # 20 Hz of 200 Hz
    trail = [k for k in range(steps) if k % 40 == 0]   # 5 Hz
    static = [k for k in range(steps) if k % 200 == 0]  # 1 Hz (and the first step)
    want = {fx.TRANSFORMS_TOPIC: (fx.FRAME_TRANSFORMS, scene), fx.LINKS_TOPIC: (fx.SCENE_UPDATE, scene),
            fx.ROBOTS_TOPIC: (fx.SCENE_UPDATE, static), fx.SENSING_TOPIC: (fx.SCENE_UPDATE, static),
            fx.WORLD_TOPIC: (fx.SCENE_UPDATE, static),
            fx.LYAPUNOV_TOPIC: ("formation.VizLyapunov", list(range(steps)))}
    for rid in range(1, sc.n + 1):
        want[fx.state_topic(rid)] = ("formation.VizRobot", list(range(steps)))
        want[fx.trail_topic(rid)] = (fx.POSES_IN_FRAME, trail)
    assert set(channels) == set(want)
    step_at = {ns: ws.step for ns, ws in truth.items()}
    assert sorted(step_at.values()) == list(range(steps))
    for topic, (name, at_steps) in want.items():
        assert channels[topic][:2] == ("json", name), topic
        assert [step_at[ns] for ns, _ in msgs[topic]] == at_steps, topic  # written with the truth of that step
    rec = Recording(obstacle_run)
    assert {r.topic for r in rec.messages()} == {t for t in rec.topics if not t.startswith("viz/")}


def test_decimation_follows_the_rates() -> None:
    sc = make_scenario("formation", duration=0.5)
    sink = _Sink()
    viz = fx.FoxgloveViz(sc, sink, 40.0, trail_rate=100.0, static_rate=10.0, trail_length=7)
    for ws in _truths(sc, 101):
        viz.on_truth(ws, 1_000 + ws.step)
    counts = {t: len(v) for t, v in sink.by_topic.items()}
    assert counts[fx.TRANSFORMS_TOPIC] == counts[fx.LINKS_TOPIC] == 21  # every 5th step
    assert counts[fx.trail_topic(1)] == 51 and counts[fx.ROBOTS_TOPIC] == 6  # every 2nd, every 20th
    assert fx.WORLD_TOPIC not in counts, "formation.toml has neither obstacles nor target"
    lengths = [len(obj["poses"]) for _, obj in sink.by_topic[fx.trail_topic(3)]]
    assert lengths == [min(k + 1, 7) for k in range(51)], "the last trail_length poses"
    last = sink.by_topic[fx.trail_topic(3)][-1][1]["poses"]
    assert [p["position"]["x"] for p in last] == [ws.x[2] for ws in _truths(sc, 101)][-13::2]


def test_frames_and_entities_are_consistent(obstacle_run: Path) -> None:
    sc = make_scenario("obstacle", duration=DURATION)
    msgs, _, truth = _read(obstacle_run)
    robot_frames = {fx.robot_frame(k) for k in range(1, sc.n + 1)}
    for ns, obj in msgs[fx.TRANSFORMS_TOPIC]:
        ws = truth[ns]
        tfs = obj["transforms"]
        assert {t["parent_frame_id"] for t in tfs} == {fx.WORLD_FRAME}
        assert [t["child_frame_id"] for t in tfs] == [fx.robot_frame(k) for k in range(1, sc.n + 1)]
        for t, x, y, th in zip(tfs, ws.x, ws.y, ws.theta):
            assert (t["translation"]["x"], t["translation"]["y"]) == (x, y)
            r = t["rotation"]
            yaw = 2.0 * math.atan2(r["z"], r["w"])
            assert math.isclose(math.remainder(yaw - th, 2 * math.pi), 0.0, abs_tol=1e-12)
            assert t["timestamp"] == fx.stamp(ns)
    published = robot_frames | {fx.WORLD_FRAME}
    ids: dict[str, set[str]] = {}
    for topic in (fx.ROBOTS_TOPIC, fx.SENSING_TOPIC, fx.WORLD_TOPIC, fx.LINKS_TOPIC):
        for ns, obj in msgs[topic]:
            entity_ids = [e["id"] for e in obj["entities"]]
            assert len(set(entity_ids)) == len(entity_ids), "ids unique within a message"
            for e in obj["entities"]:
                assert e["frame_id"] in published, (topic, e["frame_id"])
                assert e["lifetime"] == {"sec": 0, "nsec": 0}
                assert e["frame_locked"] == (e["frame_id"] in robot_frames), "bodies follow their frame"
            ids.setdefault(topic, set(entity_ids))
            assert set(entity_ids) == ids[topic], "the same entities every time (replaced by id)"
    assert ids[fx.ROBOTS_TOPIC] == {f"robot/{k}" for k in range(1, sc.n + 1)}
    assert ids[fx.SENSING_TOPIC] == {f"robot/{k}/sensing" for k in range(1, sc.n + 1)}
    assert ids[fx.WORLD_TOPIC] == {"obstacle/1", "target"}
    assert ids[fx.LINKS_TOPIC] == {"links"}


def test_scene_geometry_matches_scenario_and_truth(obstacle_run: Path) -> None:
    sc = make_scenario("obstacle", duration=DURATION)
    msgs, _, truth = _read(obstacle_run)
    world = {e["id"]: e for e in msgs[fx.WORLD_TOPIC][0][1]["entities"]}
    (cyl,) = world["obstacle/1"]["cylinders"]
    ob = sc.obstacles[0]
    assert (cyl["pose"]["position"]["x"], cyl["pose"]["position"]["y"]) == tuple(ob.center)
    assert cyl["size"]["x"] == cyl["size"]["y"] == 2 * ob.radius
    (sphere,) = world["target"]["spheres"]
    assert (sphere["pose"]["position"]["x"], sphere["pose"]["position"]["y"]) == tuple(sc.target.position)
    for e in msgs[fx.SENSING_TOPIC][0][1]["entities"]:
        (loop,) = e["lines"]
        assert loop["type"] == 1 and all(math.isclose(math.hypot(p["x"], p["y"]), sc.sensing.radius, abs_tol=1e-4)
                                         for p in loop["points"])
    K = sc.gain_matrix()
    pairs = [(i, j) for i in range(sc.n) for j in range(i + 1, sc.n) if K[i, j] > 0]
    for ns, obj in msgs[fx.LINKS_TOPIC]:
        ws = truth[ns]
        (lines,) = obj["entities"][0]["lines"]
        assert lines["type"] == 2 and len(lines["points"]) == len(lines["colors"]) == 2 * len(pairs) == 20
        got = [(p["x"], p["y"]) for p in lines["points"]]
        assert got == [(ws.x[k], ws.y[k]) for pair in pairs for k in pair]
    for rid in range(1, sc.n + 1):
        for ns, obj in msgs[fx.trail_topic(rid)]:
            last = obj["poses"][-1]["position"]
            assert obj["frame_id"] == fx.WORLD_FRAME and (last["x"], last["y"]) == (truth[ns].x[rid - 1],
                                                                                    truth[ns].y[rid - 1])


def test_scalars_equal_the_truth_and_the_report_lyapunov(obstacle_run: Path) -> None:
    sc = make_scenario("obstacle", duration=DURATION)
    msgs, _, truth = _read(obstacle_run)
    d, K = sc.distance_matrix(), sc.gain_matrix()
    for rid in range(1, sc.n + 1):
        rows = msgs[fx.state_topic(rid)]
        assert len(rows) == len(truth)
        for ns, obj in rows:
            ws, k = truth[ns], rid - 1
            assert (obj["step"], obj["t"]) == (ws.step, ws.t)
            assert (obj["x"], obj["y"], obj["theta"], obj["v"], obj["omega"]) == \
                   (ws.x[k], ws.y[k], ws.theta[k], ws.v[k], ws.omega[k])
            errs = [abs(math.hypot(ws.x[j] - ws.x[k], ws.y[j] - ws.y[k]) - d[k, j])
                    for j in range(sc.n) if j != k and K[k, j] > 0]
            assert obj["q_max"] == pytest.approx(max(errs), rel=1e-12, abs=1e-15)
    series = load_series(Recording(obstacle_run))
    W = lyapunov(series)
    got = {obj["step"]: obj["W"] for _, obj in msgs[fx.LYAPUNOV_TOPIC]}
    assert sorted(got) == series.step.tolist()
    assert np.array([got[s] for s in series.step.tolist()]) == pytest.approx(W, rel=1e-12, abs=0)
    assert W[-1] != W[0], "W changes over the run, so equal values are not a constant"


def test_robot_without_links_and_unlimited_sensing() -> None:
    K = [[0.0 if 4 in (i, j) or i == j else 2.0 for j in range(5)] for i in range(5)]
    sc = make_scenario("formation", duration=0.05, gains={"K": K}, sensing={"radius": float("inf")})
    sink = _Sink()
    viz = fx.FoxgloveViz(sc, sink)
    for ws in _truths(sc, 11):
        viz.on_truth(ws, ws.step)
    assert all("q_max" not in obj for _, obj in sink.by_topic[fx.state_topic(5)]), "absent, not null"
    assert all(obj["q_max"] > 0 for _, obj in sink.by_topic[fx.state_topic(1)])
    assert fx.SENSING_TOPIC not in sink.by_topic, "no circle for an unlimited range"
    (lines,) = sink.by_topic[fx.LINKS_TOPIC][0][1]["entities"][0]["lines"]
    assert len(lines["points"]) == 2 * 6, "the 6 pairs of robots 1-4"


def test_recorder_process_writes_the_same_views(obstacle_run: Path, tmp_path: Path) -> None:
    """The distributed recorder, fed the sim's truth as Zenoh samples, writes the viz channels the sim wrote (after the run)."""
    sc = make_scenario("obstacle", duration=DURATION)
    sim_msgs, _, truth = _read(obstacle_run)
    node = RecorderNode(RecorderOptions(run="fox", out=tmp_path / "rec.mcap", zenoh=ZenohOptions()))
    node.limits = checks.Limits.of(sc)  # as run() sets them from the plant's scenario
    with Recorder(tmp_path / "rec.mcap", sc, metadata={"mode": "distributed"}) as rec:
        node._truths = fx.TruthSpool()
        for ns, ws in sorted(truth.items()):
            payload = schemas.encode(ws)
            sample = SimpleNamespace(key_expr=node.keys.truth, payload=SimpleNamespace(to_bytes=lambda p=payload: p),
                                     timestamp=None, attachment=None)
            node._write(rec, node._item(sample))
        assert not any(t.startswith("viz/") for t in rec._channels), "no view is written while the run goes on"
        node._write_views(rec, sc)
        node._truths.close()
    rec_msgs, _, rec_truth = _read(tmp_path / "rec.mcap")
    assert len(rec_truth) == len(truth)
    assert {t: len(v) for t, v in rec_msgs.items()} == {t: len(v) for t, v in sim_msgs.items()}
    for topic in [fx.LYAPUNOV_TOPIC, *(fx.state_topic(k) for k in range(1, sc.n + 1))]:
        assert [obj for _, obj in rec_msgs[topic]] == [obj for _, obj in sim_msgs[topic]], topic
    a = [[t["translation"] for t in obj["transforms"]] for _, obj in rec_msgs[fx.TRANSFORMS_TOPIC]]
    b = [[t["translation"] for t in obj["transforms"]] for _, obj in sim_msgs[fx.TRANSFORMS_TOPIC]]
    assert a == b


def test_log_tools_read_a_recording_with_viz_channels(obstacle_run: Path, tmp_path: Path, capsys) -> None:
    from formation.tools.cli import main
    from formation.tools.logs.info import recording_info
    info = recording_info(obstacle_run)
    by_topic = {c["topic"]: c for c in info["channels"]}
    assert by_topic[fx.TRANSFORMS_TOPIC]["schema"] == fx.FRAME_TRANSFORMS
    assert by_topic[fx.TRANSFORMS_TOPIC]["rate"] == pytest.approx(20.0) and by_topic[fx.TRANSFORMS_TOPIC]["missing"] == 0
    assert info["truth"]["missing_steps"] == 0
    assert analyse(obstacle_run).report.steps == make_scenario("obstacle", duration=DURATION).steps + 1
    assert main(["report", str(obstacle_run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["scenario"] == "obstacle"
    assert main(["plot", str(obstacle_run), "-o", str(tmp_path / "plots")]) == 0
    assert (tmp_path / "plots" / "lyapunov.png").is_file()


def test_schemas_are_vendored_and_packaged() -> None:
    for name, file in fx.FOXGLOVE_SCHEMA_FILES.items():
        assert fx.foxglove_schema(name) == (SCHEMA_DIR / file).read_bytes()
        assert json.loads(fx.foxglove_schema(name))["title"] == name
    readme = (SCHEMA_DIR / "README.md").read_text()
    assert "foxglove/schemas" in readme and "MIT" in readme
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "foxglove_schemas/*.json" in data["formation.bus"]


class _Sink:
    """A JsonSink that keeps the objects (round-tripped through JSON as a recording would)."""

    def __init__(self) -> None:
        self.by_topic: dict[str, list[tuple[int, dict]]] = defaultdict(list)

    def write_json(self, topic: str, schema_name: str, schema_data: bytes, obj: object, log_time_ns: int,
                   publish_time_ns: int | None = None) -> None:
        import msgspec
        self.by_topic[topic].append((log_time_ns, json.loads(msgspec.json.encode(obj))))


def _truths(sc, steps: int) -> list[schemas.WorldState]:
    """Truth messages of robots moving on circles (no plant needed), deterministic."""
    pose0 = sc.initial_poses()
    out = []
    for k in range(steps):
        th = pose0[:, 2] + 0.05 * k
        x, y = pose0[:, 0] + 0.01 * k * np.cos(th), pose0[:, 1] + 0.01 * k * np.sin(th)
        out.append(schemas.WorldState(step=k, t=k * sc.dt, x=x.tolist(), y=y.tolist(), theta=th.tolist(),
                                      v=[0.3] * sc.n, omega=[1.0] * sc.n, f1=[0.0] * sc.n, f2=[0.0] * sc.n,
                                      contacts=[]))
    return out


def test_a_truth_only_run_shows_the_fleet_as_a_point_cloud_of_its_truth(tmp_path: Path) -> None:
    """``record="truth"``: viz/fleet at the cloud rate, each point the truth's x, y and v of its robot (float32)."""
    sc = make_scenario("obstacle", duration=DURATION)
    path = tmp_path / "run.mcap"
    run_sim(sc, path, record="truth", record_every=20, cloud_rate=5.0)
    msgs, channels, truth = _read(path)
    assert {t: name for t, (_, name, _) in channels.items()} == {fx.FLEET_TOPIC: fx.POINT_CLOUD,
                                                                  fx.WORLD_TOPIC: fx.SCENE_UPDATE}
    schema = json.loads(channels[fx.FLEET_TOPIC][2])
    assert channels[fx.FLEET_TOPIC][2] == (SCHEMA_DIR / "PointCloud.json").read_bytes()
    published, strict = jsonschema.Draft202012Validator(schema), jsonschema.Draft202012Validator(_strict(schema))
    clouds = msgs[fx.FLEET_TOPIC]
    assert len(clouds) == 6  # steps 0, 40, ..., 200 of 201 at 5 Hz
    for log_time, obj in clouds:
        published.validate(obj)
        strict.validate(obj)
        ws = truth[log_time]  # every 40th step is also a 20th: the truth of the same step
        assert obj["frame_id"] == fx.WORLD_FRAME and obj["point_stride"] == 16
        assert [(f["name"], f["offset"], f["type"]) for f in obj["fields"]] == [
            ("x", 0, 7), ("y", 4, 7), ("speed", 8, 7), ("robot", 12, 5)]
        points = np.frombuffer(base64.b64decode(obj["data"]), fx.FLEET_POINT)
        assert len(points) == sc.n and points["robot"].tolist() == list(range(1, sc.n + 1))
        assert np.array_equal(points["x"], np.float32(ws.x)) and np.array_equal(points["y"], np.float32(ws.y))
        assert np.array_equal(points["speed"], np.float32(ws.v))
    none = tmp_path / "none.mcap"
    run_sim(sc, none, record="truth", cloud_rate=0.0)
    assert fx.FLEET_TOPIC not in _read(none)[1]
