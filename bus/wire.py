"""Between numpy batches and wire messages: the one place where arrays become messages and back.

The plant turns its sensing batch into one Perception per robot, an agent turns its
Perception back into a batch of one; the arithmetic on the numbers is identical in
``formation sim`` and the distributed runtime because both go through these functions.
"""

from __future__ import annotations

import numpy as np

from ..agent.controller import ControlOutput
from ..agent.perception import PerceptionBatch
from ..plant.contacts import Contacts
from . import schemas

_NO_POINTS = np.zeros((0, 2))
_NO_POINTS.flags.writeable = False


def perception_messages(step: int, t: float, p: PerceptionBatch) -> list[schemas.Perception]:
    """Wire messages of a perception batch, one per robot (ids 1-based)."""
    Point, RobotState, Perception = schemas.Point, schemas.RobotState, schemas.Perception
    nb = [[] for _ in range(p.size)]
    for owner, robot, (x, y) in zip(p.nb_owner.tolist(), p.nb_robot.tolist(), p.nb_pos.tolist()):
        nb[owner].append(Point(robot + 1, x, y))
    ob = [[] for _ in range(p.size)]
    for owner, obstacle, (x, y) in zip(p.ob_owner.tolist(), p.ob_obstacle.tolist(), p.ob_pos.tolist()):
        ob[owner].append(Point(obstacle + 1, x, y))
    return [
        Perception(step=step, t=t, id=rid + 1, state=RobotState(*s), neighbours=n, obstacles=o)
        for rid, s, n, o in zip(p.robots.tolist(), p.state.tolist(), nb, ob)
    ]


def control_messages(step: int, t: float, robots: np.ndarray, c: ControlOutput) -> list[schemas.Control]:
    """Wire messages of a batch's control outputs, one per robot."""
    cols = zip(robots.tolist(), c.force[:, 0].tolist(), c.force[:, 1].tolist(), c.phi.tolist(),
               c.phi_held.tolist(), c.dphi.tolist(), c.ddphi.tolist(), c.e.tolist(), c.u.tolist(),
               c.tau.tolist(), c.f1.tolist(), c.f2.tolist(), c.saturated.tolist(), c.escaping.tolist())
    return [
        schemas.Control(step=step, t=t, id=rid + 1, fx=fx, fy=fy, phi=phi, phi_held=held, dphi=dphi,
                        ddphi=ddphi, e=e, u=u, tau=tau, f1=f1, f2=f2, saturated=sat, escaping=esc)
        for rid, fx, fy, phi, held, dphi, ddphi, e, u, tau, f1, f2, sat, esc in cols
    ]


def contact_list(contacts: Contacts) -> list[schemas.Contact]:
    """The overlaps of one instant as the truth message lists them (robot and obstacle ids 1-based)."""
    Contact = schemas.Contact
    hits = [Contact(a + 1, b + 1, "robot", dp)
            for (a, b), dp in zip(contacts.robot_pairs.tolist(), contacts.robot_depth.tolist())]
    hits += [Contact(a + 1, b + 1, "obstacle", dp)
             for (a, b), dp in zip(contacts.obstacle_pairs.tolist(), contacts.obstacle_depth.tolist())]
    return hits


def truth_message(step: int, t: float, state: np.ndarray, f1: np.ndarray, f2: np.ndarray,
                  contacts: Contacts) -> schemas.WorldState:
    """Plant truth message for one step."""
    x, y, theta, v, omega = state.T.tolist()
    return schemas.WorldState(step=step, t=t, x=x, y=y, theta=theta, v=v, omega=omega,
                              f1=f1.tolist(), f2=f2.tolist(), contacts=contact_list(contacts))


def perception_batch(msg: schemas.Perception, previous: PerceptionBatch | None = None) -> PerceptionBatch:
    """The batch of one robot that a Perception message describes (inverse of perception_messages).

    ``previous``: the batch of the same robot's previous message. Its index arrays are taken
    over where this message lists the same robots (obstacles), so that what the controller
    derived from them is kept (agent.controller); the numbers are the same either way.
    """
    s = msg.state
    nb, ob = msg.neighbours, msg.obstacles
    values = [s.x, s.y, s.theta, s.v, s.omega]
    for point in nb:
        values.append(point.x)
        values.append(point.y)
    for point in ob:
        values.append(point.x)
        values.append(point.y)
    flat = np.fromiter(values, float, len(values))  # one array for the state and all points: rows are views of it
    split = 5 + 2 * len(nb)
    nb_robot = [point.id - 1 for point in nb]
    ob_obstacle = [point.id - 1 for point in ob]
    robot = msg.id - 1
    if previous is not None and previous.robots.item() == robot:
        robots = previous.robots
    else:
        robots = np.array([robot], dtype=np.intp)
    if previous is not None and nb_robot == previous.nb_robot.tolist():
        nb_index = previous.nb_owner, previous.nb_robot
    else:
        nb_index = np.zeros(len(nb), dtype=np.intp), np.array(nb_robot, dtype=np.intp)
    if previous is not None and ob_obstacle == previous.ob_obstacle.tolist():
        ob_index = previous.ob_owner, previous.ob_obstacle
    else:
        ob_index = np.zeros(len(ob), dtype=np.intp), np.array(ob_obstacle, dtype=np.intp)
    ob_pos = flat[split:].reshape(-1, 2) if ob else _NO_POINTS
    return PerceptionBatch(robots, flat[:5].reshape(1, 5), *nb_index, flat[5:split].reshape(-1, 2), *ob_index, ob_pos)
