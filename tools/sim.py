"""``formation sim``: a whole run in one process, with the controller and plant of the runtime.

Every step: the plant senses, the controller (all robots as one batch, each seeing only
its own perception) computes wheel forces, they are quantized as the CAN command frame
carries them (bus.can_frames), the motor drivers clip them, the plant integrates. Truth,
every perception and every control output are recorded, and the Foxglove views of the
truth (bus.foxglove).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from ..agent.controller import ControllerConfig, ControllerState, control_step
from ..bus.can_frames import quantize_force
from ..bus.foxglove import DEFAULT_SCENE_RATE, FoxgloveViz
from ..bus.meta import METADATA_PREFIX, config_json, describe
from ..bus.recording import CONFIG_ATTACHMENT, TRUTH_TOPIC, Recorder, control_topic, perception_topic
from ..bus.scenario import Scenario
from ..bus.wire import control_messages, perception_messages, truth_message
from ..plant.world import World

ProgressFn = Callable[[int], None]


def run_sim(sc: Scenario, mcap_path: Path, *, source_text: str | None = None,
            progress: ProgressFn | None = None, scene_rate: float = DEFAULT_SCENE_RATE) -> World:
    """Run ``sc`` to its end, recording to ``mcap_path`` (3D views at ``scene_rate`` Hz); return the final world."""
    world = World(sc)
    cfg = ControllerConfig.from_scenario(sc)
    mem = ControllerState.initial(sc.n)
    start_ns = time.time_ns()
    dt_ns = int(round(sc.dt * 1e9))
    meta = {"mode": "sim", "dt": repr(sc.dt), "robots": str(sc.n), "start_ns": str(start_ns)}
    with Recorder(mcap_path, sc, source_text=source_text, metadata=meta) as rec:
        viz = FoxgloveViz(sc, rec, scene_rate)
        me = describe("sim", "sim", options={"scene_rate": scene_rate}, mode="sim")
        rec.add_metadata(METADATA_PREFIX + "sim/sim", me)
        rec.add_attachment(CONFIG_ATTACHMENT, "application/json", config_json({"sim/sim": me}))
        for k in range(sc.steps + 1):
            t = world.time
            log_ns = start_ns + k * dt_ns
            p = world.sense()
            out, mem = control_step(cfg, mem, p)
            # What the CAN frame carries, then what the motor driver applies of it.
            f1, f2 = world.apply_commands(quantize_force(out.f1), quantize_force(out.f2))
            truth = truth_message(k, t, world.state, f1, f2, world.contacts())
            rec.write(TRUTH_TOPIC, truth, log_ns)
            viz.on_truth(truth, log_ns)
            for msg in perception_messages(k, t, p):
                rec.write(perception_topic(msg.id), msg, log_ns)
            for msg in control_messages(k, t, p.robots, out):
                rec.write(control_topic(msg.id), msg, log_ns)
            if k < sc.steps:
                world.advance(f1, f2)
            if progress is not None:
                progress(k)
    return world
