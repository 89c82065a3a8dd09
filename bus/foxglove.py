"""Foxglove Studio views of a run: JSON channels built from the plant truth and the scenario.

Foxglove decodes JSON (not msgpack), so every recording also carries these ``viz/``
channels, message encoding ``json`` and schema encoding ``jsonschema``:

- ``viz/transforms`` (foxglove.FrameTransforms): ``world`` -> ``robot<id>``, one frame per robot.
- ``viz/robots`` (foxglove.SceneUpdate): each robot's body (a disc), heading arrow and label,
  frame-locked in its own frame, so the transforms move them.
- ``viz/sensing`` (foxglove.SceneUpdate): each robot's sensing circle, frame-locked too.
- ``viz/world`` (foxglove.SceneUpdate): obstacles (cylinders) and the target, in ``world``.
- ``viz/links`` (foxglove.SceneUpdate): the formation links (K_ij > 0), coloured by |q_ij|.
- ``viz/robot/<id>/trail`` (foxglove.PosesInFrame): the robot's last poses, at ``trail_rate``.
- ``viz/robot/<id>/state`` (formation.VizRobot) and ``viz/lyapunov`` (formation.VizLyapunov):
  scalars for the Plot panel, at every truth step.

A run that records only the truth (a large fleet: ``formation sim --record truth``) carries
two instead (FleetViz): ``viz/fleet`` (foxglove.PointCloud), every robot as a point of x, y,
speed and robot number, 16 bytes a robot, at ``cloud_rate``; and ``viz/world`` as above.

The Foxglove schemas are the published ones, vendored unchanged in ``foxglove_schemas/``.
Transforms and links are written every ``1/scene_rate`` s of simulated time and trails every
``1/trail_rate`` s, decimated by step so that ``formation sim`` and the recorder of a
distributed run write the same frames. A trail message carries its whole history, so its
bytes grow with rate x length: at 5 Hz the newest pose trails the robot by at most 0.2 s
(8 cm at cruise speed) and a run's trails stay a small part of the file. The entities that do
not move in their frame (bodies, sensing circles, obstacles, target) never expire and are
repeated every ``1/static_rate`` s so that seeking finds them.
"""

from __future__ import annotations

import base64
import colorsys
import json
import math
from collections import deque
from functools import cache
from collections.abc import Callable, Iterator
from importlib.resources import files
from typing import Annotated, Any, Protocol

import msgspec
import numpy as np

from ..plant.energy import Lyapunov, link_errors, linked_pairs
from . import schemas
from .scenario import Scenario
from .spool import Spool

SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"
POINT_CLOUD = "foxglove.PointCloud"
FOXGLOVE_SCHEMA_FILES = {SCENE_UPDATE: "SceneUpdate.json", FRAME_TRANSFORMS: "FrameTransforms.json",
                         POSES_IN_FRAME: "PosesInFrame.json", POINT_CLOUD: "PointCloud.json"}

WORLD_FRAME = "world"
TRANSFORMS_TOPIC = "viz/transforms"
ROBOTS_TOPIC = "viz/robots"
SENSING_TOPIC = "viz/sensing"
WORLD_TOPIC = "viz/world"
LINKS_TOPIC = "viz/links"
LYAPUNOV_TOPIC = "viz/lyapunov"
FLEET_TOPIC = "viz/fleet"

DEFAULT_SCENE_RATE = 20.0    # Hz of simulated time: transforms, links
DEFAULT_TRAIL_RATE = 5.0     # Hz: a pose added to each trail and the trail written
DEFAULT_TRAIL_LENGTH = 100   # poses per trail (20 s at 5 Hz)
DEFAULT_STATIC_RATE = 1.0    # Hz: bodies, sensing circles, obstacles, target repeated
DEFAULT_CLOUD_RATE = 1.0     # Hz: the fleet's point cloud of a truth-only recording (FleetViz)
LINK_ERROR_RED = 0.5         # m: |q_ij| drawn fully red (green at zero)
LINK_COLOR_LEVELS = 32       # link colours are quantized to this many steps (shared dicts, cheap to build)
CIRCLE_POINTS = 48
VIEW_BATCH = 1000            # truths whose views one numpy pass makes, after a run (bounded memory)

# matplotlib's tab10, the robot colours of the figures (tools.logs.plots) for up to 10 robots
_TAB10 = ["1f77b4", "ff7f0e", "2ca02c", "d62728", "9467bd", "8c564b", "e377c2", "7f7f7f", "bcbd22", "17becf"]


def robot_frame(robot_id: int) -> str:
    """Frame of robot ``robot_id`` (1-based), e.g. ``robot1``."""
    return f"robot{robot_id}"


def state_topic(robot_id: int) -> str:
    """Plot-panel scalars of one robot."""
    return f"viz/robot/{robot_id}/state"


def trail_topic(robot_id: int) -> str:
    """Trail (last poses) of one robot."""
    return f"viz/robot/{robot_id}/trail"


class VizRobot(schemas.Message):
    """One robot at one truth step, for Foxglove's Plot panel."""

    step: schemas.Step
    t: schemas.Real
    x: schemas.Real
    y: schemas.Real
    theta: schemas.Real
    v: schemas.Real
    omega: schemas.Real
    q_max: Annotated[float, msgspec.Meta(
        ge=-1e12, le=1e12,
        description="largest |dist_ij - d_ij| over the robot's formation links (K_ij > 0), m; absent without links")
    ] | msgspec.UnsetType = msgspec.UNSET


class VizLyapunov(schemas.Message):
    """W_trans (plant.energy) at one truth step, for Foxglove's Plot panel."""

    step: schemas.Step
    t: schemas.Real
    W: Annotated[schemas.Real, msgspec.Meta(description="W_trans, J (tools.logs.metrics.lyapunov at this step)")]


@cache
def foxglove_schema(name: str) -> bytes:
    """The published JSON Schema of a Foxglove type (e.g. ``foxglove.SceneUpdate``), as vendored."""
    return (files(__package__) / "foxglove_schemas" / FOXGLOVE_SCHEMA_FILES[name]).read_bytes()


def app_schema(schema: dict) -> dict:
    """``schema`` in the subset of JSON Schema the Foxglove and Lichtblick apps parse (their parseJsonSchema).

    The apps take a field only with a plain ``type`` and nested objects only inline: an
    ``enum`` gets the type of its values, an optional field (``anyOf`` with ``null``) the type
    of its value, a ``$ref`` is replaced by what it names, a map gets empty ``properties``
    (its entries are not plotted). Messages validate against it as
    against the original, except that a null must be left out, not written.
    """
    defs = schema.get("$defs", {})

    def plain(node: object) -> object:
        if isinstance(node, list):
            return [plain(x) for x in node]
        if not isinstance(node, dict):
            return node
        if "$ref" in node:
            return plain({**defs[node["$ref"].rsplit("/", 1)[-1]], **{k: v for k, v in node.items() if k != "$ref"}})
        if "anyOf" in node:
            kept = [alt for alt in node["anyOf"] if alt.get("type") != "null"]
            if len(kept) == 1:
                return plain({**{k: v for k, v in node.items() if k != "anyOf"}, **kept[0]})
        out = {k: plain(v) for k, v in node.items() if k != "$defs"}
        if out.get("type") == "object" and "properties" not in out:
            out["properties"] = {}  # a map (additionalProperties only): the apps read an object's properties
        if "enum" in out and "type" not in out:
            kinds = {bool: "boolean", int: "integer", float: "number", str: "string"}
            types = {kinds.get(type(v)) for v in out["enum"]}
            if len(types) == 1 and None not in types:
                out["type"] = types.pop()
        return out

    return plain(schema)


@cache
def message_schema(cls: type[schemas.Message]) -> bytes:
    """JSON Schema of a project message, derived from its declaration, as the Foxglove app parses it.

    The scalar viz messages in a recording carry it; on the WebSocket every message does (bus.foxglove_ws).
    """
    return json.dumps(app_schema(schemas.json_schema(cls)), sort_keys=True).encode()


class JsonSink(Protocol):
    """Where viz messages go: bus.recording.Recorder, or a live server's channels (bus.foxglove_ws.WsChannels)."""

    def write_json(self, topic: str, schema_name: str, schema_data: bytes, obj: object, log_time_ns: int,
                   publish_time_ns: int | None = None) -> None: ...


# Plain-data pieces of the Foxglove messages. Every field of each object is written: the
# published schemas require none, and nothing is then left to a viewer's defaults.

def stamp(ns: int) -> dict[str, int]:
    """foxglove time of a nanosecond timestamp."""
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


FOREVER = {"sec": 0, "nsec": 0}
IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    """foxglove.Pose at (x, y, z) turned by ``yaw`` about z."""
    orientation = IDENTITY if yaw == 0.0 else {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * yaw), "w": math.cos(0.5 * yaw)}
    return {"position": {"x": x, "y": y, "z": z}, "orientation": orientation}


def color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    """foxglove.Color."""
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def robot_rgb(index: int, n: int) -> tuple[float, float, float]:
    """Colour of robot ``index`` (0-based) of ``n``: tab10 up to 10 robots, evenly spaced hues beyond."""
    if n <= len(_TAB10):
        h = _TAB10[index]
        return int(h[0:2], 16) / 255, int(h[2:4], 16) / 255, int(h[4:6], 16) / 255
    return colorsys.hsv_to_rgb(index / n, 0.8, 0.9)


def entity(ns: int, frame_id: str, entity_id: str, *, frame_locked: bool, **primitives: list) -> dict[str, Any]:
    """foxglove.SceneEntity that never expires, with the given primitive lists (the others empty)."""
    out: dict[str, Any] = {"timestamp": stamp(ns), "frame_id": frame_id, "id": entity_id, "lifetime": FOREVER,
                           "frame_locked": frame_locked, "metadata": []}
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        out[kind] = primitives.pop(kind, [])
    assert not primitives, f"unknown primitives {sorted(primitives)}"
    return out


def scene_update(entities: list[dict[str, Any]]) -> dict[str, Any]:
    """foxglove.SceneUpdate adding or replacing ``entities``."""
    return {"deletions": [], "entities": entities}


def line(kind: int, points: list[dict[str, float]], rgba: dict[str, float], *, thickness: float = 2.0,
         colors: list[dict[str, float]] | None = None) -> dict[str, Any]:
    """foxglove.LinePrimitive (kind 0 strip, 1 loop, 2 list), thickness in pixels."""
    return {"type": kind, "pose": pose(), "thickness": thickness, "scale_invariant": True, "points": points,
            "color": rgba, "colors": colors or [], "indices": []}


def circle(x: float, y: float, radius: float, z: float = 0.0) -> list[dict[str, float]]:
    """Points of a circle (for a line loop), to 0.1 mm (short JSON numbers)."""
    return [{"x": round(x + radius * math.cos(a), 4), "y": round(y + radius * math.sin(a), 4), "z": z}
            for a in np.linspace(0.0, 2.0 * math.pi, CIRCLE_POINTS, endpoint=False).tolist()]


def cylinder(p: dict[str, Any], diameter: float, height: float, rgba: dict[str, float]) -> dict[str, Any]:
    """foxglove.CylinderPrimitive, upright."""
    return {"pose": p, "size": {"x": diameter, "y": diameter, "z": height}, "bottom_scale": 1.0, "top_scale": 1.0,
            "color": rgba}


# Builders: a Scenario (and a WorldState) to one Foxglove message as plain data.

def _body_radius(sc: Scenario) -> list[float]:
    return [max(r, 0.05) for r in sc.robot_param("radius").tolist()]  # a point robot still needs a visible body


def robot_bodies(sc: Scenario, ns: int) -> dict[str, Any]:
    """SceneUpdate of every robot's body, heading arrow and label in its own frame (frame-locked)."""
    out = []
    for i, r in enumerate(_body_radius(sc)):
        rgb = robot_rgb(i, sc.n)
        h = r
        arrow = {"pose": pose(z=h + 0.01), "shaft_length": 1.2 * r, "shaft_diameter": 0.25 * r,
                 "head_length": 0.6 * r, "head_diameter": 0.5 * r, "color": color((1.0, 1.0, 1.0))}
        label = {"pose": pose(z=2.0 * h + 0.1), "billboard": True, "font_size": 14.0, "scale_invariant": True,
                 "color": color((1.0, 1.0, 1.0)), "text": f"{i + 1}" + (" leader" if i == sc.leader_index else "")}
        out.append(entity(ns, robot_frame(i + 1), f"robot/{i + 1}", frame_locked=True,
                          cylinders=[cylinder(pose(z=0.5 * h), 2.0 * r, h, color(rgb))], arrows=[arrow],
                          texts=[label]))
    return scene_update(out)


def sensing_circles(sc: Scenario, ns: int) -> dict[str, Any] | None:
    """SceneUpdate of every robot's sensing circle in its own frame; None for unlimited sensing."""
    radius = float(sc.sensing.radius)
    if not math.isfinite(radius):
        return None
    points = circle(0.0, 0.0, radius)
    return scene_update([
        entity(ns, robot_frame(i + 1), f"robot/{i + 1}/sensing", frame_locked=True,
               lines=[line(1, points, color(robot_rgb(i, sc.n), 0.35), thickness=1.0)])
        for i in range(sc.n)])


def world_objects(sc: Scenario, ns: int) -> dict[str, Any]:
    """SceneUpdate of the obstacles (cylinders) and the target (marker and tolerance circle), in ``world``."""
    grey = color((0.55, 0.55, 0.6), 0.85)
    height = 0.4
    out = [entity(ns, WORLD_FRAME, f"obstacle/{k + 1}", frame_locked=False,
                  cylinders=[cylinder(pose(o.center[0], o.center[1], 0.5 * height), 2.0 * o.radius, height, grey)])
           for k, o in enumerate(sc.obstacles)]
    if sc.target is not None:
        gx, gy = sc.target.position
        red = color((0.9, 0.15, 0.15))
        out.append(entity(ns, WORLD_FRAME, "target", frame_locked=False,
                          spheres=[{"pose": pose(gx, gy, 0.05), "size": {"x": 0.1, "y": 0.1, "z": 0.1}, "color": red}],
                          lines=[line(1, circle(gx, gy, sc.target.tolerance, 0.01), red)]))
    return scene_update(out)


def frame_transforms(ws: schemas.WorldState, ns: int) -> dict[str, Any]:
    """FrameTransforms ``world`` -> ``robot<id>`` of every robot in ``ws``."""
    t = stamp(ns)
    return {"transforms": [
        {"timestamp": t, "parent_frame_id": WORLD_FRAME, "child_frame_id": robot_frame(k + 1),
         "translation": {"x": x, "y": y, "z": 0.0},
         "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(0.5 * th), "w": math.cos(0.5 * th)}}
        for k, (x, y, th) in enumerate(zip(ws.x, ws.y, ws.theta))]}


_LINK_PALETTE = [{"r": s, "g": 1.0 - 0.6 * s, "b": 0.2, "a": 1.0}
                 for s in np.linspace(0.0, 1.0, LINK_COLOR_LEVELS + 1).tolist()]


def link_colors(q: np.ndarray) -> list[dict[str, float]]:
    """Per-vertex colours of the links (two vertices a link): green at |q| = 0 to red at LINK_ERROR_RED."""
    level = np.rint(np.clip(q / LINK_ERROR_RED, 0.0, 1.0) * LINK_COLOR_LEVELS).astype(np.intp)
    return [_LINK_PALETTE[k] for k in np.repeat(level, 2).tolist()]


def formation_links(ws: schemas.WorldState, pairs: tuple[np.ndarray, np.ndarray], q: np.ndarray,
                    ns: int) -> dict[str, Any]:
    """SceneUpdate of the formation links (pairs i < j with K_ij > 0) in ``world``, coloured by |q_ij|."""
    x, y = ws.x, ws.y
    points = []
    for i, j in zip(pairs[0].tolist(), pairs[1].tolist()):
        points += ({"x": x[i], "y": y[i], "z": 0.05}, {"x": x[j], "y": y[j], "z": 0.05})
    return scene_update([entity(ns, WORLD_FRAME, "links", frame_locked=False,
                                lines=[line(2, points, color((0.2, 1.0, 0.2)), colors=link_colors(q))])])


def poses_in_frame(poses: list[dict[str, Any]] | deque, ns: int) -> dict[str, Any]:
    """PosesInFrame of a trail in ``world``."""
    return {"timestamp": stamp(ns), "frame_id": WORLD_FRAME, "poses": list(poses)}


class FoxgloveViz:
    """Writes the ``viz/`` channels of one run into a recorder, one truth message at a time."""

    def __init__(self, scenario: Scenario, recorder: JsonSink, scene_rate: float = DEFAULT_SCENE_RATE, *,
                 trail_rate: float = DEFAULT_TRAIL_RATE, trail_length: int = DEFAULT_TRAIL_LENGTH,
                 static_rate: float = DEFAULT_STATIC_RATE, decimated: bool = False) -> None:
        sc = scenario
        self.decimated = decimated  # given some truths only (the live view): each view when its period has passed
        self._last: dict[str, int] = {}
        self.scenario = sc
        self.recorder = recorder
        self.scene_every = self.steps_between(scene_rate, sc.dt)
        self.trail_every = self.steps_between(trail_rate, sc.dt)
        self.static_every = self.steps_between(static_rate, sc.dt)
        self.energy = Lyapunov(sc)
        self.pairs = linked_pairs(sc)
        self.link_d = sc.pair_terms(*self.pairs)[0]
        self.linked = np.zeros(sc.n, dtype=bool)
        self.linked[self.pairs[0]] = self.linked[self.pairs[1]] = True
        self.trails: list[deque] = [deque(maxlen=trail_length) for _ in range(sc.n)]
        self._state_topics = [state_topic(k + 1) for k in range(sc.n)]
        self._trail_topics = [trail_topic(k + 1) for k in range(sc.n)]
        self._static_sent = False

    @staticmethod
    def steps_between(rate: float, dt: float) -> int:
        """Truth steps between two writes at ``rate`` Hz (at least 1: at most every step)."""
        return max(1, round(1.0 / (rate * dt)))

    def channels(self) -> list[tuple[str, str, bytes]]:
        """Every ``(topic, schema name, schema)`` this writes for its scenario (a live server advertises them first)."""
        sc = self.scenario
        robot = (schemas.schema_name(VizRobot), message_schema(VizRobot))
        out = [(t, *robot) for t in self._state_topics]
        out.append((LYAPUNOV_TOPIC, schemas.schema_name(VizLyapunov), message_schema(VizLyapunov)))
        out.append((TRANSFORMS_TOPIC, FRAME_TRANSFORMS, foxglove_schema(FRAME_TRANSFORMS)))
        if len(self.pairs[0]):
            out.append((LINKS_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE)))
        out += [(t, POSES_IN_FRAME, foxglove_schema(POSES_IN_FRAME)) for t in self._trail_topics]
        out.append((ROBOTS_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE)))
        if sensing_circles(sc, 0) is not None:
            out.append((SENSING_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE)))
        if sc.obstacles or sc.target is not None:
            out.append((WORLD_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE)))
        return out

    def _due(self, what: str, step: int, every: int) -> bool:
        """Whether the ``what`` views are due at ``step``: every ``every`` steps (decimated: since they were last)."""
        if not self.decimated:
            return step % every == 0
        last = self._last.get(what)
        if last is None or step - last >= every or step < last:
            self._last[what] = step
            return True
        return False

    def _write(self, topic: str, name: str, obj: dict[str, Any], ns: int) -> None:
        self.recorder.write_json(topic, name, foxglove_schema(name), obj, ns)

    def on_truth(self, ws: schemas.WorldState, log_time_ns: int) -> None:
        """Write what the plant truth ``ws`` (logged at ``log_time_ns``) shows: scalars always, the scene when due."""
        self.on_truths([ws], [log_time_ns])

    def on_truths(self, truths: list[schemas.WorldState], log_times_ns: list[int]) -> None:
        """:meth:`on_truth` of consecutive truths, the energy and link errors of all of them in one numpy pass."""
        n = self.scenario.n
        keep = [k for k, ws in enumerate(truths) if len(ws.x) == n]  # a truth of another scenario: nothing to draw
        if not keep:
            return
        truths = [truths[k] for k in keep]
        log_times_ns = [log_times_ns[k] for k in keep]
        pos = np.stack([np.array([ws.x, ws.y]).T for ws in truths])
        W = self.energy(pos, np.array([ws.v for ws in truths])).tolist()
        q = link_errors(pos, *self.pairs, self.link_d)
        q_robot = np.full((len(truths), n), -np.inf)
        np.maximum.at(q_robot, (slice(None), self.pairs[0]), q)
        np.maximum.at(q_robot, (slice(None), self.pairs[1]), q)
        for ws, ns, w, q_ws, qr in zip(truths, log_times_ns, W, q, q_robot.tolist()):
            self._scalars(ws, ns, w, qr)
            self._scene(ws, ns, q_ws)

    def _scalars(self, ws: schemas.WorldState, log_time_ns: int, W: float, q_robot: list[float]) -> None:
        rec = self.recorder
        step, t = ws.step, ws.t
        robot_schema = message_schema(VizRobot)
        robot_name = schemas.schema_name(VizRobot)
        for k, (x, y, th, v, om, qk, has) in enumerate(zip(ws.x, ws.y, ws.theta, ws.v, ws.omega, q_robot,
                                                           self.linked.tolist())):
            msg = VizRobot(step=step, t=t, x=x, y=y, theta=th, v=v, omega=om, q_max=qk if has else msgspec.UNSET)
            rec.write_json(self._state_topics[k], robot_name, robot_schema, msg, log_time_ns)
        rec.write_json(LYAPUNOV_TOPIC, schemas.schema_name(VizLyapunov), message_schema(VizLyapunov),
                       VizLyapunov(step=step, t=t, W=W), log_time_ns)

    def _scene(self, ws: schemas.WorldState, log_time_ns: int, q: np.ndarray) -> None:
        sc, step = self.scenario, ws.step
        if self._due("scene", step, self.scene_every):
            self._write(TRANSFORMS_TOPIC, FRAME_TRANSFORMS, frame_transforms(ws, log_time_ns), log_time_ns)
            if len(q):
                self._write(LINKS_TOPIC, SCENE_UPDATE, formation_links(ws, self.pairs, q, log_time_ns), log_time_ns)
        if self._due("trail", step, self.trail_every):
            for k, (x, y, th) in enumerate(zip(ws.x, ws.y, ws.theta)):
                trail = self.trails[k]
                trail.append(pose(x, y, 0.0, th))
                self._write(self._trail_topics[k], POSES_IN_FRAME, poses_in_frame(trail, log_time_ns), log_time_ns)
        if self._due("static", step, self.static_every) or not self._static_sent:
            self._static_sent = True
            self._write(ROBOTS_TOPIC, SCENE_UPDATE, robot_bodies(sc, log_time_ns), log_time_ns)
            sensing = sensing_circles(sc, log_time_ns)
            if sensing is not None:
                self._write(SENSING_TOPIC, SCENE_UPDATE, sensing, log_time_ns)
            if sc.obstacles or sc.target is not None:
                self._write(WORLD_TOPIC, SCENE_UPDATE, world_objects(sc, log_time_ns), log_time_ns)


# A robot's point in viz/fleet: little-endian, 16 bytes. The 3D panel colours points by any field.
FLEET_POINT = np.dtype([("x", "<f4"), ("y", "<f4"), ("speed", "<f4"), ("robot", "<u4")])
_NUMERIC_TYPE = {"f4": 7, "u4": 5}  # foxglove.NumericType FLOAT32, UINT32
FLEET_FIELDS = [{"name": name, "offset": FLEET_POINT.fields[name][1],
                 "type": _NUMERIC_TYPE[FLEET_POINT.fields[name][0].str[1:]]} for name in FLEET_POINT.names]


def fleet_cloud(state: np.ndarray, ns: int) -> dict[str, Any]:
    """foxglove.PointCloud of every robot of ``state`` (N, 5) in ``world``: x, y, speed and its number (1-based)."""
    n = len(state)
    points = np.empty(n, FLEET_POINT)
    points["x"], points["y"], points["speed"] = state[:, 0], state[:, 1], state[:, 3]
    points["robot"] = np.arange(1, n + 1)
    return {"timestamp": stamp(ns), "frame_id": WORLD_FRAME, "pose": pose(), "point_stride": FLEET_POINT.itemsize,
            "fields": FLEET_FIELDS, "data": base64.b64encode(points.tobytes()).decode("ascii")}


class FleetViz:
    """The views of a run that records only the truth: the fleet as one point cloud, and the world's objects.

    For fleets too large for a scene entity, transform and trail per robot (FoxgloveViz): a
    point cloud is 16 bytes a robot, 1.6 MB for 100,000 robots (2.1 MB as JSON's base64).
    """

    def __init__(self, scenario: Scenario, recorder: JsonSink, cloud_rate: float = DEFAULT_CLOUD_RATE,
                 static_rate: float = DEFAULT_STATIC_RATE) -> None:
        self.scenario = scenario
        self.recorder = recorder
        self.cloud_every = FoxgloveViz.steps_between(cloud_rate, scenario.dt) if cloud_rate > 0 else 0
        self.static_every = FoxgloveViz.steps_between(static_rate, scenario.dt)
        self._world = bool(scenario.obstacles) or scenario.target is not None

    def on_state(self, step: int, state: np.ndarray, log_time_ns: int) -> None:
        """Write what is due at ``step`` of the robots' ``state`` (N, 5)."""
        rec = self.recorder
        if self.cloud_every and step % self.cloud_every == 0:
            rec.write_json(FLEET_TOPIC, POINT_CLOUD, foxglove_schema(POINT_CLOUD), fleet_cloud(state, log_time_ns),
                           log_time_ns)
        if self._world and step % self.static_every == 0:
            rec.write_json(WORLD_TOPIC, SCENE_UPDATE, foxglove_schema(SCENE_UPDATE),
                           world_objects(self.scenario, log_time_ns), log_time_ns)


class TruthSpool(Spool):
    """The truths of a run, kept for their views until the run is over (the recorder's live path writes none).

    The views are derived from the truth alone, so they need not be made while the run
    needs the CPU: :meth:`write_views` makes every view from the spooled truths afterwards, in order.
    """

    def __init__(self) -> None:
        super().__init__(prefix="formation-truths-")

    def truths(self) -> Iterator[tuple[int, schemas.WorldState]]:
        """(log time, truth) of every truth kept, in the order they came."""
        for ns, payload in self.records():
            yield ns, schemas.decode(payload, schemas.WorldState)

    def write_views(self, viz: "FoxgloveViz", progress: Callable[[int], None] | None = None) -> int:
        """Write the views of every truth kept through ``viz``, VIEW_BATCH at a time; return how many truths."""
        n = 0
        batch: list[schemas.WorldState] = []
        times: list[int] = []
        for ns, ws in self.truths():
            batch.append(ws)
            times.append(ns)
            if len(batch) == VIEW_BATCH:
                viz.on_truths(batch, times)
                n += len(batch)
                batch, times = [], []
                if progress is not None:
                    progress(n)
        if batch:
            viz.on_truths(batch, times)
            n += len(batch)
        return n
