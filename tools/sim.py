"""``formation sim``: a whole run in one process, with the controller and plant of the runtime.

Every step: the plant senses, the controller (all robots as one batch, each seeing only
its own perception; a big fleet's in shards on threads, tools.shards) computes wheel
forces, they are quantized as the CAN command frame carries them (bus.can_frames), the
motor drivers clip them, the plant integrates. Truth,
every perception and every control output are recorded, and the Foxglove views of the
truth (bus.foxglove) -- or, for big fleets, only every k-th truth (``record="truth"``) or
nothing (``record="none"``), so that a run measures the math, not the recording.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Literal

from ..agent.controller import load_kernel
from ..bus.foxglove import DEFAULT_CLOUD_RATE, DEFAULT_SCENE_RATE, FleetViz, FoxgloveViz
from ..bus.meta import METADATA_PREFIX, config_json, describe
from ..bus.recording import CONFIG_ATTACHMENT, TRUTH_TOPIC, Recorder, control_topic, perception_topic
from ..bus.scenario import Scenario
from ..bus.wire import control_messages, perception_messages, truth_message
from ..plant.world import World
from .heap import keep_freed_blocks
from .shards import Fleet, default_threads

ProgressFn = Callable[[int], None]
RecordMode = Literal["all", "truth", "none"]
RECORD_MODES: tuple[RecordMode, ...] = ("all", "truth", "none")
BIG_FLEET = 1000  # robots from which a run tells the allocator to keep freed blocks (tools.heap)


def run_sim(sc: Scenario, mcap_path: Path | None, *, source_text: str | None = None,
            progress: ProgressFn | None = None, scene_rate: float = DEFAULT_SCENE_RATE,
            record: RecordMode = "all", record_every: int = 1, threads: int | None = None,
            cloud_rate: float = DEFAULT_CLOUD_RATE) -> World:
    """Run ``sc`` to its end, recording to ``mcap_path`` (3D views at ``scene_rate`` Hz); return the final world.

    ``record``: ``all`` (truth, every perception and control, the Foxglove views), ``truth``
    (the plant truth of every ``record_every``-th step and the last, and the fleet as a point
    cloud at ``cloud_rate`` Hz for Foxglove: bus.foxglove.FleetViz), ``none`` (no file).
    ``threads``: the robots' control and integration in that many shards at once
    (tools.shards; the same bits); default one per core for big fleets. A fleet of BIG_FLEET
    robots or more keeps the memory its steps free in the process (tools.heap).
    """
    if record not in RECORD_MODES:
        raise ValueError(f"record: {record!r} is not one of {', '.join(RECORD_MODES)}")
    if record_every < 1 or (record_every > 1 and record != "truth"):
        raise ValueError(f"record_every: {record_every} (decimation is for record='truth' only, >= 1)")
    if record != "none" and mcap_path is None:
        raise ValueError(f"record={record!r} needs an MCAP path")
    if sc.n >= BIG_FLEET:
        keep_freed_blocks()  # its steps' arrays from the heap, not faulted in afresh every step (tools.heap)
    world = World(sc)
    load_kernel()  # before the clock starts: built on this machine's first run (agent.compiled)
    start_ns = time.time_ns()
    dt_ns = int(round(sc.dt * 1e9))
    meta = {"mode": "sim", "dt": repr(sc.dt), "robots": str(sc.n), "start_ns": str(start_ns)}
    if record != "all":
        meta.update(record=record, record_every=str(record_every))
    recording = (nullcontext(None) if record == "none" else
                 Recorder(mcap_path, sc, source_text=source_text, metadata=meta))
    with recording as rec, Fleet(sc, world, default_threads(sc.n) if threads is None else threads) as fleet:
        viz = FoxgloveViz(sc, rec, scene_rate) if record == "all" else None
        fleet_viz = FleetViz(sc, rec, cloud_rate) if record == "truth" else None
        if rec is not None:
            options = ({"scene_rate": scene_rate} if record == "all" else
                       {"record": record, "record_every": record_every, "cloud_rate": cloud_rate})
            me = describe("sim", "sim", options=options, mode="sim")
            rec.add_metadata(METADATA_PREFIX + "sim/sim", me)
            rec.add_attachment(CONFIG_ATTACHMENT, "application/json", config_json({"sim/sim": me}))
        steps = sc.steps
        for k in range(steps + 1):
            t = world.time
            log_ns = start_ns + k * dt_ns
            p = world.sense() if viz is not None else None  # None: the fleet's shards sense their own robots
            # Each robot's control, what its CAN frame carries, what its motor drivers apply, its next state.
            res = fleet.step(p, integrate=k < steps, keep_output=viz is not None)
            f1, f2, out = res.f1, res.f2, res.output
            if rec is not None and (k % record_every == 0 or k == steps):
                truth = truth_message(k, t, world.state, f1, f2, world.contacts())
                rec.write(TRUTH_TOPIC, truth, log_ns)
            if fleet_viz is not None:
                fleet_viz.on_state(k, world.state, log_ns)
            if viz is not None:
                viz.on_truth(truth, log_ns)
                for msg in perception_messages(k, t, p):
                    rec.write(perception_topic(msg.id), msg, log_ns)
                for msg in control_messages(k, t, p.robots, out):
                    rec.write(control_topic(msg.id), msg, log_ns)
            if res.state is not None:
                world.commit(res.state)
            if progress is not None:
                progress(k)
    return world
