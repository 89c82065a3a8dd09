"""One robot's control program: a Perception message in, its wheel command out.

The agent process (``agent.runtime``) runs it on every perception it acts on and
``formation verify`` re-drives it with a recording's perceptions, so both go through this
one code path: wire message -> batch of one -> control law -> wheel-command frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

from ..bus import schemas
from ..bus.can_frames import command_frame
from ..bus.scenario import Scenario
from ..bus.wire import control_messages, perception_batch
from .controller import ControlOutput, ControllerConfig, ControllerState, control_step, load_kernel
from .perception import PerceptionBatch


def wheel_frame(node: int, f1: float, f2: float, step: int, alive: int, enable: bool) -> can.Message:
    """The WheelCommand frame an agent sends: forces in N, step and alive counter wrapped."""
    return command_frame(node, f1, f2, step, alive, enable)


@dataclass(slots=True)  # not frozen: made every step, and frozen fields cost 0.2 us each to set
class Command:
    """What the program decided for one perception: wheel forces and the control output behind them."""

    step: int
    t: float
    robots: np.ndarray        # the batch's 0-based robot index (one row)
    output: ControlOutput

    @property
    def f1(self) -> float:
        """Wheel 1 force commanded, N."""
        return float(self.output.f1[0])

    @property
    def f2(self) -> float:
        """Wheel 2 force commanded, N."""
        return float(self.output.f2[0])

    def frame(self, alive: int) -> can.Message:
        """The enabled WheelCommand frame for this step with the given alive counter."""
        return wheel_frame(int(self.robots[0]) + 1, self.f1, self.f2, self.step, alive, enable=True)

    def telemetry(self) -> schemas.Control:
        """The control telemetry message of this step."""
        return control_messages(self.step, self.t, self.robots, self.output)[0]


class RobotProgram:
    """Robot ``robot_id``'s controller configuration and heading-estimator memory."""

    def __init__(self, sc: Scenario, robot_id: int) -> None:
        self.id = robot_id
        load_kernel()  # now, not in the first step's deadline
        self.cfg = ControllerConfig.from_scenario(sc, [robot_id - 1])
        self.mem = ControllerState.initial(1)
        self.batch: PerceptionBatch | None = None  # of the last perception (bus.wire.perception_batch)

    def step(self, msg: schemas.Perception) -> Command:
        """Act on one perception: run the control law on it and advance the memory."""
        self.batch = perception_batch(msg, self.batch)
        out, self.mem = control_step(self.cfg, self.mem, self.batch)
        return Command(msg.step, msg.t, self.cfg.robots, out)
