"""A Foxglove layout for a run: the 3D scene, the formation error and W_trans plots, per-robot speed, the agents'
states and a CAN frame table (``formation layout``; docs/foxglove-layout.json is the one for 5 robots).

The layout names the channels of ``formation replay RUN --foxglove`` and ``formation run
--live`` (all JSON there); opened on ``run.mcap`` itself, the 3D scene and the plots work
(viz/* is JSON in the file) and the agents' states and the CAN table stay empty (msgpack).
"""

from __future__ import annotations

from typing import Any

from ...bus.foxglove import (LINKS_TOPIC, LYAPUNOV_TOPIC, ROBOTS_TOPIC, SENSING_TOPIC, WORLD_FRAME, WORLD_TOPIC,
                            state_topic, trail_topic)


def _paths(robots: int, field: str, topic=state_topic) -> list[dict[str, Any]]:
    return [{"value": f"{topic(k)}.{field}", "enabled": True, "timestampMethod": "receiveTime", "label": f"robot {k}"}
            for k in range(1, robots + 1)]


def _plot(title: str, paths: list[dict[str, Any]]) -> dict[str, Any]:
    return {"title": title, "paths": paths, "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True,
            "legendDisplay": "floating", "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp",
            "sidebarDimension": 240}


def foxglove_layout(robots: int, can_channel: str = "can0") -> dict[str, Any]:
    """The layout (Foxglove's exported-layout JSON) for a run of ``robots`` robots."""
    if not 1 <= robots <= 64:
        raise ValueError(f"a layout for 1..64 robots (one plot line each), not {robots}")
    topics = {t: {"visible": True} for t in (ROBOTS_TOPIC, SENSING_TOPIC, WORLD_TOPIC, LINKS_TOPIC)}
    topics.update({trail_topic(k): {"visible": True, "type": "line", "lineWidth": 0.02}
                   for k in range(1, robots + 1)})
    scene = {
        "cameraState": {"distance": 14, "perspective": False, "phi": 0, "thetaOffset": 0, "target": [0, 0, 0],
                        "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1], "fovy": 45, "near": 0.5,
                        "far": 5000},
        "followMode": "follow-none",
        "followTf": WORLD_FRAME,
        "scene": {},
        "transforms": {},
        "topics": topics,
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameId": WORLD_FRAME, "size": 20,
                            "divisions": 20, "position": [0, 0, 0], "rotation": [0, 0, 0], "order": 1}},
    }
    configs = {
        "3D!formation": scene,
        "Plot!error": _plot("formation error: largest |dist_ij - d_ij| of each robot's links, m",
                            _paths(robots, "q_max")),
        "Plot!lyapunov": _plot("W_trans, J", [{"value": f"{LYAPUNOV_TOPIC}.W", "enabled": True,
                                               "timestampMethod": "receiveTime", "label": "W_trans"}]),
        "Plot!speed": _plot("speed v, m/s", _paths(robots, "v")),
        "StateTransitions!agents": {"paths": [{"value": f"robot/{k}/status.state", "timestampMethod": "receiveTime",
                                               "label": f"agent {k}"} for k in range(1, robots + 1)],
                                    "isSynced": True},
        "Table!can": {"topicPath": f"can/{can_channel}"},
    }
    tree = {"direction": "row", "splitPercentage": 55, "first": "3D!formation",
            "second": {"direction": "column",
                       "first": {"direction": "column", "first": "Plot!error", "second": "Plot!lyapunov"},
                       "second": {"direction": "column", "first": "Plot!speed",
                                  "second": {"direction": "row", "first": "StateTransitions!agents",
                                             "second": "Table!can"}}}}
    return {"configById": configs, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": tree}


def layout_topics(layout: dict[str, Any]) -> dict[str, set[str]]:
    """What a layout names: ``topics`` (3D, tables) and ``paths`` (``topic.field`` of plots and state panels)."""
    topics, paths = set(), set()
    for cfg in layout["configById"].values():
        topics |= set(cfg.get("topics", {}))
        if "topicPath" in cfg:
            topics.add(cfg["topicPath"])
        paths |= {p["value"] for p in cfg.get("paths", [])}
    return {"topics": topics, "paths": paths}


def leaves(node: Any) -> set[str]:
    """The panel ids of a layout tree."""
    if isinstance(node, str):
        return {node}
    return leaves(node["first"]) | leaves(node["second"])
