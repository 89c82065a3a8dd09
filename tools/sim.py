"""``formation sim``: a whole run in one process, with the controller and plant of the runtime.

Every step: the plant senses, the controller (all robots as one batch, each seeing only
its own perception) computes wheel forces, the motor drivers clip and quantize them, the
plant integrates. Truth, every perception and every control output are recorded.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..agent.controller import ControllerConfig, ControllerState, ControlOutput, control_step
from ..agent.perception import PerceptionBatch
from ..bus import schemas
from ..bus.recording import TRUTH_TOPIC, Recorder, control_topic, perception_topic
from ..bus.scenario import Scenario
from ..plant.contacts import Contacts
from ..plant.world import World

ProgressFn = Callable[[int], None]


def perception_messages(step: int, t: float, p: PerceptionBatch) -> list[schemas.Perception]:
    """Wire messages of a perception batch, one per robot (ids 1-based)."""
    state = p.state.tolist()
    nb = [[] for _ in range(p.size)]
    for owner, robot, (x, y) in zip(p.nb_owner.tolist(), p.nb_robot.tolist(), p.nb_pos.tolist()):
        nb[owner].append(schemas.Point(robot + 1, x, y))
    ob = [[] for _ in range(p.size)]
    for owner, obstacle, (x, y) in zip(p.ob_owner.tolist(), p.ob_obstacle.tolist(), p.ob_pos.tolist()):
        ob[owner].append(schemas.Point(obstacle + 1, x, y))
    return [
        schemas.Perception(step=step, t=t, id=rid + 1, state=schemas.RobotState(*state[row]),
                           neighbours=nb[row], obstacles=ob[row])
        for row, rid in enumerate(p.robots.tolist())
    ]


def control_messages(step: int, t: float, robots: np.ndarray, c: ControlOutput) -> list[schemas.Control]:
    """Wire messages of a batch's control outputs, one per robot."""
    cols = zip(robots.tolist(), c.force[:, 0].tolist(), c.force[:, 1].tolist(), c.phi.tolist(),
               c.phi_held.tolist(), c.dphi.tolist(), c.ddphi.tolist(), c.e.tolist(), c.u.tolist(),
               c.tau.tolist(), c.f1.tolist(), c.f2.tolist(), c.saturated.tolist())
    return [
        schemas.Control(step=step, t=t, id=rid + 1, fx=fx, fy=fy, phi=phi, phi_held=held, dphi=dphi,
                        ddphi=ddphi, e=e, u=u, tau=tau, f1=f1, f2=f2, saturated=sat)
        for rid, fx, fy, phi, held, dphi, ddphi, e, u, tau, f1, f2, sat in cols
    ]


def truth_message(step: int, t: float, state: np.ndarray, f1: np.ndarray, f2: np.ndarray,
                  contacts: Contacts) -> schemas.WorldState:
    """Plant truth message for one step."""
    hits = [schemas.Contact(int(a) + 1, int(b) + 1, "robot", float(dp))
            for (a, b), dp in zip(contacts.robot_pairs, contacts.robot_depth)]
    hits += [schemas.Contact(int(a) + 1, int(b) + 1, "obstacle", float(dp))
             for (a, b), dp in zip(contacts.obstacle_pairs, contacts.obstacle_depth)]
    return schemas.WorldState(step=step, t=t, x=state[:, 0].tolist(), y=state[:, 1].tolist(),
                              theta=state[:, 2].tolist(), v=state[:, 3].tolist(), omega=state[:, 4].tolist(),
                              f1=f1.tolist(), f2=f2.tolist(), contacts=hits)


def run_sim(sc: Scenario, mcap_path: Path, *, source_text: str | None = None,
            progress: ProgressFn | None = None) -> World:
    """Run ``sc`` to its end, recording to ``mcap_path``; return the final world."""
    world = World(sc)
    cfg = ControllerConfig.from_scenario(sc)
    mem = ControllerState.initial(sc.n)
    start_ns = time.time_ns()
    dt_ns = int(round(sc.dt * 1e9))
    meta = {"mode": "sim", "dt": repr(sc.dt), "robots": str(sc.n), "start_ns": str(start_ns)}
    with Recorder(mcap_path, sc, source_text=source_text, metadata=meta) as rec:
        for k in range(sc.steps + 1):
            t = world.time
            log_ns = start_ns + k * dt_ns
            p = world.sense()
            out, mem = control_step(cfg, mem, p)
            f1, f2 = world.apply_commands(out.f1, out.f2)
            rec.write(TRUTH_TOPIC, truth_message(k, t, world.state, f1, f2, world.contacts()), log_ns)
            for msg in perception_messages(k, t, p):
                rec.write(perception_topic(msg.id), msg, log_ns)
            for msg in control_messages(k, t, p.robots, out):
                rec.write(control_topic(msg.id), msg, log_ns)
            if k < sc.steps:
                world.advance(f1, f2)
            if progress is not None:
                progress(k)
    return world
