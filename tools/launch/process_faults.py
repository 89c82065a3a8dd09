"""Process faults of a distributed run (scenario ``[[faults.process]]``), carried out by the launcher.

Each fault is due at a run time ``at`` (the plant's ``PlantStatus.t``, which the launcher
follows; it fires within one status period, 0.25 s, of it):

- ``kill``: SIGKILL agent ``robot``; with ``restart_after`` start it again that many wall
  seconds later with the same command line (its log is appended to). The plant drops it
  when its liveliness token goes (milliseconds) and takes it back when the new one appears;
  the new agent acts on the newest perception, so it rejoins at the plant's current step.
- ``stop``: SIGSTOP agent ``robot`` (a hung process), SIGCONT after ``resume_after``. The
  plant notices only when the agent's Zenoh lease runs out, so every process of a run with
  a stop fault gets a lease of ``HUNG_LEASE_MS`` (noticed after about 3/4 of it).
- ``kill_recorder``: SIGKILL the recorder; the run goes on and ``run.mcap`` stays
  unfinished, to be salvaged with ``formation recover``.
- ``kill_plant``: SIGKILL the plant; the agents see its liveliness token go, safe-stop
  (zero force, Enable=0) and exit (``--on-plant-loss exit``), then the recorder is stopped.

Every fault is said as a ``FaultEvent`` (source ``launcher``, kind ``process.<what>``) on
``faults/launcher`` before it is done; the exits it causes are not failures of the run.
The command-line form (``formation run --fault``) is ``ACTION[:ROBOT]@AT[+AFTER]``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import msgspec
import zenoh

from ...agent.runtime import PLANT_LOST_EXIT
from ...bus import schemas
from ...bus.keys import Keys
from ...bus.publisher import NumberedPublisher
from ...bus.recording import FLUSH_INTERVAL
from ...bus.scenario import ProcessFault, ScenarioError


class Child(Protocol):
    """A started process of the run, as the faults see it (:class:`.launcher.Child` is one)."""

    @property
    def name(self) -> str: ...

    @property
    def proc(self) -> subprocess.Popen: ...


class Launcher(Protocol):
    """The run the faults act on (:class:`.launcher.Launcher` is one); a Protocol, so that this module
    does not import the launcher that imports it."""

    @property
    def run_id(self) -> str: ...

    @property
    def children(self) -> Sequence[Child]: ...

    @property
    def plant(self) -> Child: ...

    @property
    def recorder(self) -> Child: ...

    def restart_agent(self, robot: int) -> Child:
        """Start agent ``robot`` again, with the arguments of its first start."""
        ...


HUNG_LEASE_MS = 1000  # Zenoh's default lease is 10 s: a stopped agent would be noticed after 9 s, not 0.75 s
KEEP_ALIVE = 4        # keep-alive messages per lease (Zenoh's default)
PLANT_LOSS_TIMEOUT = 1.0  # s an agent of a launched run stays in safe stop without its plant before it exits
AGENTS_GRACE = 10.0   # s the launcher waits for the agents to leave after the plant was killed
PLANT_KILL_DELAY = 0.2  # s between a kill_plant's event and the kill: the event crosses the plant's router
RECORDER_KILL_DELAY = FLUSH_INTERVAL + 0.2  # s: the recorder flushes its event to disk before it dies

SPEC = re.compile(r"(?P<action>kill_recorder|kill_plant|kill|stop)(?::(?P<robot>\d+))?@(?P<at>\d+(?:\.\d*)?)"
                  r"(?:\+(?P<after>\d+(?:\.\d*)?))?")


def parse_fault(spec: str) -> ProcessFault:
    """A ProcessFault from its command-line form, e.g. ``kill:3@5+2``, ``stop:2@4+3``, ``kill_plant@8``."""
    m = SPEC.fullmatch(spec.strip())
    if m is None:
        raise ValueError(f"--fault {spec!r}: expected ACTION[:ROBOT]@AT[+AFTER], e.g. kill:3@5+2 (kill agent 3 at "
                         f"5 s, restart it 2 s later), stop:2@4+3, kill_recorder@6, kill_plant@8")
    action, robot, after = m["action"], m["robot"], m["after"]
    if (action in ("kill", "stop")) != (robot is not None):
        raise ValueError(f"--fault {spec!r}: kill and stop name an agent (kill:3@5), "
                         f"kill_recorder and kill_plant none")
    if after is not None and action not in ("kill", "stop"):
        raise ValueError(f"--fault {spec!r}: only kill (+restart after) and stop (+resume after) take +AFTER")
    data: dict[str, object] = {"action": action, "at": float(m["at"])}
    if robot is not None:
        data["robot"] = int(robot)
    if after is not None:
        data["restart_after" if action == "kill" else "resume_after"] = float(after)
    try:
        return msgspec.convert(data, ProcessFault)
    except msgspec.ValidationError as err:
        raise ValueError(f"--fault {spec!r}: {err}") from None


def fault_override(faults: list[ProcessFault]) -> str:
    """The ``--set`` assignment (TOML) that declares exactly ``faults`` as the scenario's process faults."""
    tables = []
    for f in faults:
        fields = {k: v for k, v in msgspec.to_builtins(f).items() if v is not None}
        tables.append("{" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in fields.items()) + "}")
    return f"faults.process=[{', '.join(tables)}]"


def with_cli_faults(faults: list[ProcessFault], specs: list[str]) -> list[str]:
    """Overrides adding the ``--fault`` specs to the scenario's own process faults (none if there are no specs)."""
    if not specs:
        return []
    try:
        extra = [parse_fault(s) for s in specs]
    except ValueError as err:
        raise ScenarioError(str(err)) from None
    return [fault_override([*faults, *extra])]


def lease_settings(faults: list[ProcessFault]) -> dict[str, object]:
    """Zenoh settings for every process of a run with these faults: a short lease if an agent will hang."""
    if any(f.action == "stop" for f in faults):
        return {"transport/link/tx/lease": HUNG_LEASE_MS, "transport/link/tx/keep_alive": KEEP_ALIVE}
    return {}


def write_zenoh_config(path: Path, base: dict, settings: dict[str, object]) -> Path:
    """Write ``base`` (a Zenoh config as data) with ``settings`` (slash-separated keys) set, mode 0600."""
    conf = json.loads(json.dumps(base))
    for key, value in settings.items():
        node = conf
        *parents, last = key.split("/")
        for part in parents:
            node = node.setdefault(part, {})
        node[last] = value
    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # a secure run's base holds a password
    with os.fdopen(fd, "w") as f:
        f.write("// Zenoh config written by formation run for its process faults\n" + json.dumps(conf, indent=2) + "\n")
    return path


@dataclass
class _Later:
    """Something to do at a wall-clock time (monotonic s)."""

    due: float
    act: Callable[[], None]


class ProcessFaults:
    """The process faults of one run, done from the launcher's supervising loop.

    Everything runs on that loop's thread, restarts too: a child's PR_SET_PDEATHSIG fires when
    the thread that started it ends, so a helper thread would take its agents with it.
    """

    def __init__(self, launcher: Launcher, faults: list[ProcessFault]) -> None:
        self.launcher = launcher
        self.todo = sorted(faults, key=lambda f: f.at)
        self.later: list[_Later] = []
        self.events: list[schemas.FaultEvent] = []
        self.caused: set[int] = set()  # pids of the processes a fault killed
        self.plant_killed: float | None = None  # monotonic time of the kill
        self.recorder_killed = False
        self.recorder_stopped = False
        self._status: schemas.PlantStatus | None = None
        self._pub: NumberedPublisher | None = None
        self._session: zenoh.Session | None = None

    # -- what the launcher asks ---------------------------------------------------------

    def expected(self, child: Child, code: int) -> bool:
        """Whether ``child`` exiting with ``code`` was caused by a fault (then it is no failure of the run)."""
        if child.proc.pid in self.caused:
            return True
        return self.plant_killed is not None and child.name.startswith("agent-") and code == PLANT_LOST_EXIT

    def tick(self, status: schemas.PlantStatus | None, session: zenoh.Session | None) -> None:
        """Do whatever is due: faults by the plant's run time, restarts and continues by wall time."""
        self._status, self._session = status or self._status, session or self._session
        now = time.monotonic()
        for item in [x for x in self.later if now >= x.due]:
            self.later.remove(item)
            item.act()
        while self.todo and status is not None and status.state == "running" and status.t >= self.todo[0].at:
            self._do(self.todo.pop(0))
        if self.plant_killed is not None and not self.recorder_stopped:
            agents = [c for c in self.launcher.children if c.name.startswith("agent-")]
            if all(c.proc.poll() is not None for c in agents) or now - self.plant_killed > AGENTS_GRACE:
                self.recorder_stopped = True  # nothing more can arrive: let it finalize what it has
                if self.launcher.recorder.proc.poll() is None:
                    self.launcher.recorder.proc.send_signal(signal.SIGTERM)

    def summary(self) -> list[str]:
        """One line per fault done, then the faults the run never reached."""
        lines = [f"t={e.t:.2f} s (step {e.step}): {e.kind} {e.target}" + (f": {e.detail}" if e.detail else "")
                 for e in self.events]
        lines += [f"not reached: {f.action} at {f.at:g} s" + (f" (agent {f.robot})" if f.robot else "")
                  for f in self.todo]
        return lines

    # -- doing it -----------------------------------------------------------------------

    def _say(self, kind: str, target: str, detail: str) -> None:
        """Publish a FaultEvent on faults/launcher (the recorder records it) and keep it for the summary."""
        st = self._status
        event = schemas.FaultEvent(t=st.t if st else 0.0, step=st.step if st else 0, source="launcher",
                                   kind=f"process.{kind}", target=target, detail=detail)
        self.events.append(event)
        if self._pub is None and self._session is not None:
            self._pub = NumberedPublisher(self._session, Keys(self.launcher.run_id).faults("launcher"))
        if self._pub is not None:
            try:
                self._pub.put(schemas.encode(event))
            except zenoh.ZError:  # the session went with the plant: the summary still has it
                pass

    def _agent(self, robot: int) -> Child | None:
        return next((c for c in self.launcher.children if c.name == f"agent-{robot}"), None)

    def _do(self, f: ProcessFault) -> None:
        if f.action == "kill_plant":
            plant = self.launcher.plant
            self._say("kill_plant", "plant", f"SIGKILL pid {plant.proc.pid}; agents safe-stop and exit, "
                                             f"then the recorder finalizes")
            self.later.append(_Later(time.monotonic() + PLANT_KILL_DELAY, lambda: self._kill_plant(plant)))
            return
        if f.action == "kill_recorder":
            rec = self.launcher.recorder
            self._say("kill_recorder", "recorder", f"SIGKILL pid {rec.proc.pid} {RECORDER_KILL_DELAY:.1f} s after "
                                                   f"this event; the run goes on, formation recover salvages the file")
            self.later.append(_Later(time.monotonic() + RECORDER_KILL_DELAY, lambda: self._kill(rec)))
            self.recorder_killed = True
            return
        assert f.robot is not None  # the scenario's check: kill and stop name an agent
        child = self._agent(f.robot)
        if child is None or child.proc.poll() is not None:
            self._say(f.action, f"agent-{f.robot}", "not running: nothing done")
            return
        if f.action == "kill":
            then = f" restart in {f.restart_after:g} s" if f.restart_after is not None else " no restart"
            self._say("kill", child.name, f"SIGKILL pid {child.proc.pid};{then}")
            self._kill(child)
            if f.restart_after is not None:
                self.later.append(_Later(time.monotonic() + f.restart_after, lambda: self._restart(f.robot)))
        else:
            then = f" SIGCONT in {f.resume_after:g} s" if f.resume_after is not None else " never continued"
            self._say("stop", child.name, f"SIGSTOP pid {child.proc.pid};{then}")
            child.proc.send_signal(signal.SIGSTOP)
            if f.resume_after is not None:
                self.later.append(_Later(time.monotonic() + f.resume_after, lambda: self._continue(child)))

    def _kill(self, child: Child) -> None:
        self.caused.add(child.proc.pid)
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGKILL)

    def _kill_plant(self, plant: Child) -> None:
        self._kill(plant)
        self.plant_killed = time.monotonic()

    def _continue(self, child: Child) -> None:
        if child.proc.poll() is None:
            self._say("continue", child.name, f"SIGCONT pid {child.proc.pid}")
            child.proc.send_signal(signal.SIGCONT)

    def _restart(self, robot: int) -> None:
        if self.launcher.plant.proc.poll() is not None:
            self._say("restart", f"agent-{robot}", "plant gone: not restarted")
            return
        child = self.launcher.restart_agent(robot)
        self._say("restart", child.name, f"started again as pid {child.proc.pid}")
