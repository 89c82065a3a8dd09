"""The Zenoh key space of a run. Every key starts with ``formation/<run id>/`` so runs never mix.

    formation/<run>/robot/<id>/perception   plant -> agent   formation.Perception
    formation/<run>/robot/<id>/controls     agent -> all     formation.ControlBatch (telemetry of a few steps;
                                                             recorded per step as robot/<id>/control, formation.Control)
    formation/<run>/robot/<id>/status       agent -> all     formation.AgentStatus
    formation/<run>/plant/truth             plant -> all     formation.WorldState
    formation/<run>/plant/status            plant -> all     formation.PlantStatus
    formation/<run>/plant/stats             plant -> all     formation.PlantStats (once, at the end)
    formation/<run>/scenario                plant queryable  the resolved scenario (JSON)
    formation/<run>/can/<channel>           CAN frames of the fallback transport (bus.zenoh_can)
    formation/<run>/alive/<role>/<name>     liveliness token of every process
    formation/<run>/info/<role>/<name>      queryable of every process: who it is (bus.meta)
    formation/<run>/faults/<source>         injected faults, said by who injected them  formation.FaultEvent

The recording's topic of a key is the part after ``formation/<run>/`` (e.g. ``plant/truth``),
the same topics ``formation sim`` records.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PREFIX = "formation"
_RUN_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_run_id(run: str) -> str:
    """A run id is 1-64 characters of letters, digits, '_', '.', '-' (no key separators or wildcards)."""
    if not _RUN_ID.match(run):
        raise ValueError(f"run id {run!r}: use 1-64 letters, digits, '_', '.' or '-'")
    return run


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run_id(self.run)

    @property
    def root(self) -> str:
        """``formation/<run>``."""
        return f"{PREFIX}/{self.run}"

    @property
    def everything(self) -> str:
        """Every key of the run (what access-control rules allow; the recorder takes :attr:`recorded`)."""
        return f"{self.root}/**"

    @property
    def recorded(self) -> tuple[str, ...]:
        """The data keys the recorder subscribes to: everything but the CAN transport, tokens and queryables.

        The CAN frames reach the recorder through its own CAN bus; a subscription on ``**`` would
        bring each of them a second time, only to be dropped.
        """
        return f"{self.root}/robot/**", f"{self.root}/plant/**", f"{self.root}/faults/**"

    def perception(self, robot_id: int) -> str:
        return f"{self.root}/robot/{robot_id}/perception"

    def control(self, robot_id: int) -> str:
        """One step's telemetry (formation.Control): the recording's topic; nothing of a run publishes it."""
        return f"{self.root}/robot/{robot_id}/control"

    def controls(self, robot_id: int) -> str:
        """An agent's telemetry, a few steps in each message (formation.ControlBatch)."""
        return f"{self.root}/robot/{robot_id}/controls"

    def agent_status(self, robot_id: int) -> str:
        return f"{self.root}/robot/{robot_id}/status"

    @property
    def truth(self) -> str:
        return f"{self.root}/plant/truth"

    @property
    def live_truth(self) -> str:
        """The plant's truth at the live-view rate (every few steps; not recorded: the recorder has plant/truth)."""
        return f"{self.root}/live/truth"

    @property
    def plant_status(self) -> str:
        return f"{self.root}/plant/status"

    @property
    def plant_stats(self) -> str:
        return f"{self.root}/plant/stats"

    @property
    def scenario(self) -> str:
        return f"{self.root}/scenario"

    def can(self, channel: str) -> str:
        return f"{self.root}/can/{channel}"

    def alive(self, role: str, name: str | int) -> str:
        return f"{self.root}/alive/{role}/{name}"

    def faults(self, source: str) -> str:
        return f"{self.root}/faults/{source}"

    def info(self, role: str, name: str | int) -> str:
        return f"{self.root}/info/{role}/{name}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/**"

    def topic(self, key: str) -> str:
        """Recording topic of a key of this run: the key without ``formation/<run>/``."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise ValueError(f"key {key!r} is not in run {self.run!r}")
        return key[len(prefix):]
