"""Motor-driver stand-in: what a driver does to a received wheel force before applying it.

`apply` clips to the limit (the in-process simulator uses it); `DriverBank` is the drivers of
a fleet on one CAN bus, as the plant process runs them. Its alive-counter check follows
AUTOSAR E2E: delta 1 (mod 16) is ok, 2-3 accepted and counted as alive_skip, 0 rejected
(alive_repeat), 4-15 rejected (alive_jump); the reference is the last counter received with
a good checksum, and the first command, or the first after the watchdog fired,
resynchronizes counter and Step. A Step older than the applied one (mod 65536, half range)
is rejected (stale). Rejections and skips are counted by kind in `counts` (every frame) and
`robot_counts[node - 1]` (frames with that robot's WheelCommand ID); the error flags they
raise stay in the robot's faults until the next `status_frames`.

Lockstep holds a robot's command once it answers the step the plant waits for (`held`): later
valid frames of that same step (the safe-stop frames of an agent that hears nothing while the
plant waits for the others) only advance the alive counter, so the step gets the command its
agent computed for it, as in `formation sim`.
"""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

import can
import numpy as np
from numpy.typing import NDArray

from ..agent import controller
from ..agent.potential import FloatArray
from ..bus.can_frames import Fault, FrameError, WheelCommand, decode_frame, node_of, status_frame
from ..bus.rejections import Rejections



def apply(f1: FloatArray, f2: FloatArray, limit: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Applied wheel forces: the received ones, clipped to the driver's limit (plant.kernel's clip_forces)."""
    a1, a2 = np.asarray(f1, dtype=np.float64), np.asarray(f2, dtype=np.float64)
    n = len(a1)
    if a1.shape != (n,) or a2.shape != (n,):  # the kernel checks no bounds
        raise ValueError(f"wheel forces of shapes {a1.shape} and {a2.shape}: two 1-d arrays of one length")
    o1, o2 = np.empty(n), np.empty(n)
    (controller._kernel or controller.load_kernel()).clip_forces(
        a1, a2, np.broadcast_to(np.asarray(limit, dtype=np.float64), (n,)), o1, o2)
    return o1, o2


_FAULT_OF_REJECTION: dict[str, Fault] = {
    "checksum": Fault.CHECKSUM_ERROR,
    "dlc": Fault.DLC_ERROR,
    "alive_repeat": Fault.ALIVE_ERROR,
    "alive_jump": Fault.ALIVE_ERROR,
    "alive_skip": Fault.ALIVE_SKIP,
    "stale": Fault.STALE_COMMAND,
}


def _fault_codes() -> NDArray[np.int64]:
    """The output Fault bits by a code: bit 0 fresh (within the watchdog), bit 1 enabled, bit 2 beyond the limit."""
    codes = np.zeros(8, dtype=np.int64)
    for code in range(8):
        fresh, enabled, beyond = code & 1, code & 2, code & 4
        codes[code] = (Fault.WATCHDOG if not fresh else Fault.DISABLED if not enabled
                       else Fault.CLIPPED if beyond else 0)
    codes.flags.writeable = False
    return codes


_FAULT_CODES = _fault_codes()


class Applied(NamedTuple):
    """What the drivers apply at one instant, per robot: forces (N), the Step of the command and the Fault bits."""

    f1: FloatArray
    f2: FloatArray
    step: NDArray[np.int64]
    faults: NDArray[np.int64]


class DriverBank:
    """The motor drivers of robots 1..n on one CAN bus: check each WheelCommand frame, apply the latest valid one."""

    def __init__(self, n: int, force_limit: FloatArray, watchdog: float = 0.05,
                 rejections: Rejections | None = None) -> None:
        self.n = n
        self.rejections = rejections
        self.force_limit = np.broadcast_to(np.asarray(force_limit, dtype=np.float64), (n,)).copy()
        self.watchdog = watchdog
        self._forces = np.zeros((2, n))  # f1 and f2 below are its rows: one array for the kernel in `applied`
        self.f1, self.f2 = self._forces
        self.enable = np.zeros(n, dtype=bool)
        self.received = np.full(n, -np.inf)  # receive time of the latest valid command, -inf before the first
        self.step = np.zeros(n, dtype=np.int64)  # its Step
        self.alive = np.zeros(n, dtype=np.int64)  # the last alive counter received
        self.events = np.zeros(n, dtype=np.int64)  # error flags seen since the last status
        self.counts: Counter[str] = Counter()
        self.robot_counts: list[Counter[str]] = [Counter() for _ in range(n)]
        self.held: set[int] = set()  # robot indices whose command of their current step is final (lockstep)

    def _robot_of(self, frame: can.Message) -> int | None:
        """Index of the robot whose WheelCommand ID the frame has, for blame."""
        if frame.is_extended_id:
            return None
        try:
            kind, node = node_of(frame.arbitration_id)
        except FrameError:
            return None
        return node - 1 if kind == "command" and node <= self.n else None

    def _count(self, kind: str, robot: int | None, detail: str = "") -> None:
        self.counts[kind] += 1
        if self.rejections is not None and kind != "alive_skip":  # a skip is applied, only noted
            who = f"robot {robot + 1}" if robot is not None else "unattributed frame"
            self.rejections.reject(kind, f"{who}: {detail}" if detail else who)
        if robot is not None:
            self.robot_counts[robot][kind] += 1
            self.events[robot] |= int(_FAULT_OF_REJECTION.get(kind, 0))

    def accept(self, frame: can.Message, now: float) -> WheelCommand | None:
        """The command of a frame received at `now` if it passes every check (then it is applied), else None."""
        try:
            cmd = decode_frame(frame)
        except FrameError as e:
            self._count(e.kind, self._robot_of(frame), e.detail)
            return None
        if not isinstance(cmd, WheelCommand):
            self._count("not_command", None)
            return None
        if not 1 <= cmd.node <= self.n:
            self._count("node", None, f"node {cmd.node} (robots 1..{self.n})")
            return None
        i = cmd.node - 1
        if now - self.received.item(i) <= self.watchdog:  # .item: Python numbers, the same arithmetic
            delta, self.alive[i] = (cmd.alive - self.alive.item(i)) % 16, cmd.alive
            problem = "alive_repeat" if delta == 0 else "alive_jump" if delta > 3 else None
            if problem is None and (cmd.step - self.step.item(i)) % 65536 >= 32768:
                problem = "stale"
            if problem is not None:
                self._count(problem, i, f"alive {cmd.alive}, step {cmd.step}")
                return None
            if delta > 1:
                self._count("alive_skip", i)
            if i in self.held and cmd.step == self.step.item(i):
                self.alive[i] = cmd.alive
                return None
        self.alive[i], self.step[i], self.received[i] = cmd.alive, cmd.step, now
        self.f1[i], self.f2[i], self.enable[i] = cmd.f1, cmd.f2, cmd.enable
        return cmd

    def last_step(self, robot: int) -> int | None:
        """Step of the latest valid command of robot index `robot` (node - 1), None before the first."""
        return int(self.step[robot]) if np.isfinite(self.received[robot]) else None

    def rejected_counts(self) -> dict[str, int]:
        """Rejected frames by kind over all robots (counts also holds alive_skip, which is accepted)."""
        return {kind: c for kind, c in self.counts.items() if kind != "alive_skip"}

    def applied(self, now: float) -> tuple[FloatArray, FloatArray, NDArray[np.int64]]:
        """Forces the drivers apply at `now` and each robot's Fault bits (DriverStatus layout).

        A command applies while fresh (received within the watchdog) and enabled, clipped to
        the limit (plant.kernel's clip, as `apply`); else the wheel gets 0. The Fault bits are
        the errors seen since the last status and those of _FAULT_CODES.
        """
        n = self.n
        f1, f2, faults = np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
        (controller._kernel or controller.load_kernel()).drivers_apply(
            self._forces, self.received, self.enable, self.force_limit, float(now), float(self.watchdog),
            self.events, _FAULT_CODES, f1, f2, faults)
        return f1, f2, faults

    def snapshot(self, now: float) -> Applied:
        """What `applied` gives at `now`, with each robot's command Step, kept for the status frames of that step."""
        f1, f2, faults = self.applied(now)
        return Applied(f1, f2, self.step.copy(), faults)

    def status_frames(self, a: Applied, step: int) -> list[can.Message]:
        """One DriverStatus frame per robot for plant step `step` (its Alive is step mod 16); clears the error flags.

        The frames report exactly the forces, Steps and faults of the `snapshot` `a` (the one
        the step's truth was made from).
        """
        frames = [status_frame(node, f1, f2, s, step, faults)
                  for node, f1, f2, s, faults in zip(range(1, len(a.f1) + 1), a.f1.tolist(), a.f2.tolist(),
                                                     a.step.tolist(), a.faults.tolist())]
        self.events &= ~a.faults  # the errors reported; any seen since the snapshot wait for the next status
        return frames
