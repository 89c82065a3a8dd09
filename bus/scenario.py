"""The scenario: the one configuration document of a run, shared by every process.

It is declared once here as msgspec structs. Loading a TOML file validates it against this
declaration (unknown keys, types, ranges, cross-checks) and fails with one
:class:`ScenarioError` that names the key and the problem. The resolved scenario is
attached to every recording as JSON, so a run can be analysed from its MCAP file alone.

Robots are numbered 1..N in the order of ``[[robots]]`` (the paper's numbering); arrays
inside the program are indexed 0..N-1.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np

Positive = Annotated[float, msgspec.Meta(gt=0.0, le=1e9)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
Finite = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
PositiveOrInf = Annotated[float, msgspec.Meta(gt=0.0)]
Matrix = list[list[Finite]]


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the key and the problem."""


class _Table(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, omit_defaults=False):
    pass


class RobotParams(_Table):
    """Physical parameters of a robot (Eq. 1-3) and of its motor drivers."""

    mass: Positive = 1.0
    inertia: Positive = 1.0
    wheel_base: Positive = 0.5
    radius: NonNegative = 0.1
    force_limit: Positive = 10.0


class Robot(_Table):
    """One robot: its initial pose [x, y, theta] and optional parameter overrides."""

    pose: tuple[Finite, Finite, Finite]
    mass: Positive | None = None
    inertia: Positive | None = None
    wheel_base: Positive | None = None
    radius: NonNegative | None = None
    force_limit: Positive | None = None


class Gains(_Table):
    """Controller gains: structural K (scalar or N x N), target, obstacle, k_v, k_p, k_d."""

    K: NonNegative | Matrix = 1.0
    K_target: NonNegative = 0.2
    K_obstacle: NonNegative = 1.0
    d_safe: NonNegative = 0.5
    k_v: Positive = 2.0
    k_p: Positive = 4.0
    k_d: Positive = 4.0


class Controller(_Table):
    """How the agent estimates phi, dphi and ddphi (NOTES.md: gating and filtering)."""

    phi_hold_force: NonNegative = 0.05
    dphi_filter: NonNegative = 0.0
    dphi_limit: Positive = 10.0
    ddphi: Literal["filtered", "zero"] = "zero"
    ddphi_filter: NonNegative = 0.05
    ddphi_limit: Positive = 20.0
    saturation: Literal["translation_first", "clip"] = "translation_first"


class Formation(_Table):
    """Desired distances d_ij (N x N, symmetric, zero diagonal) and the leader (1-based)."""

    d: Matrix
    leader: int | None = None


class Target(_Table):
    """The leader's goal and the distance within which it counts as reached."""

    position: tuple[Finite, Finite]
    tolerance: Positive = 0.1


class Obstacle(_Table):
    """A circular obstacle."""

    center: tuple[Finite, Finite]
    radius: Positive


class Sensing(_Table):
    """Range-limited sensing (Eq. 4): who sees whom and which obstacle projections."""

    radius: PositiveOrInf = 5.0


class Initial(_Table):
    """Random initial poses in a box [xmin, ymin, xmax, ymax], drawn with the seed."""

    box: tuple[Finite, Finite, Finite, Finite]


class Metrics(_Table):
    """Thresholds the report uses."""

    formation_threshold: Positive = 0.05
    rest_speed: Positive = 0.01
    rest_turn_rate: Positive = 0.05
    rest_window: Positive = 1.0


Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
RobotList = list[Annotated[int, msgspec.Meta(ge=1, le=64)]]


class ZenohFault(_Table):
    """Mess with the Zenoh messages of some key kinds and robots in a window of run time [start, end)."""

    action: Literal["drop", "delay", "duplicate", "reorder"]
    keys: list[Literal["perception", "control", "status", "truth"]] = msgspec.field(
        default_factory=lambda: ["perception"])
    robots: RobotList = []               # empty: every robot
    start: NonNegative = 0.0             # s of run (simulated) time
    end: PositiveOrInf = math.inf
    probability: Probability = 1.0       # of each message in the window
    delay: NonNegative = 0.0             # s (delay; reorder holds a message this long)
    jitter: NonNegative = 0.0            # s, uniform extra delay


class CanFault(_Table):
    """Mess with the agents' WheelCommand frames (or flood the bus) in a window of run time."""

    action: Literal["drop", "corrupt", "stale_alive", "wrong_dlc", "flood"]
    robots: RobotList = []
    start: NonNegative = 0.0
    end: PositiveOrInf = math.inf
    probability: Probability = 1.0
    load: Probability = 0.3              # flood: share of the bitrate taken by unrelated frames
    flood_id: Annotated[int, msgspec.Meta(ge=0, le=0x7FF)] = 0x7FF


class ProcessFault(_Table):
    """Do something to a process at run time ``at``: kill (and restart), stop (and continue)."""

    action: Literal["kill", "stop", "kill_recorder", "kill_plant"]
    at: NonNegative
    robot: Annotated[int, msgspec.Meta(ge=1, le=64)] | None = None  # kill/stop: the agent
    restart_after: NonNegative | None = None   # kill: restart the agent this many s later (wall time)
    resume_after: NonNegative | None = None    # stop: SIGCONT this many s later (wall time)


class Faults(_Table):
    """Faults to inject during a distributed run (``formation sim`` ignores them); each is recorded."""

    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    zenoh: list[ZenohFault] = []
    can: list[CanFault] = []
    process: list[ProcessFault] = []


class Scenario(_Table):
    """A complete run description."""

    name: str
    formation: Formation
    description: str = ""
    duration: Annotated[float, msgspec.Meta(gt=0.0, le=1e6)] = 30.0
    dt: Annotated[float, msgspec.Meta(gt=0.0, le=1.0)] = 0.005
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    robot: RobotParams = msgspec.field(default_factory=RobotParams)
    robots: list[Robot] = []
    initial: Initial | None = None
    gains: Gains = msgspec.field(default_factory=Gains)
    controller: Controller = msgspec.field(default_factory=Controller)
    sensing: Sensing = msgspec.field(default_factory=Sensing)
    target: Target | None = None
    obstacles: list[Obstacle] = []
    metrics: Metrics = msgspec.field(default_factory=Metrics)
    faults: Faults = msgspec.field(default_factory=Faults)

    def __post_init__(self) -> None:
        _check(self)

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.formation.d)

    @property
    def leader_index(self) -> int | None:
        """0-based index of the leader, or None."""
        return None if self.formation.leader is None else self.formation.leader - 1

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return int(round(self.duration / self.dt))

    def distance_matrix(self) -> np.ndarray:
        """d_ij as an (N, N) array."""
        return np.asarray(self.formation.d, dtype=float)

    def gain_matrix(self) -> np.ndarray:
        """K_ij as an (N, N) array with a zero diagonal."""
        K = self.gains.K
        if isinstance(K, list):
            return np.asarray(K, dtype=float)
        out = np.full((self.n, self.n), float(K))
        np.fill_diagonal(out, 0.0)
        return out

    def robot_param(self, name: str) -> np.ndarray:
        """One physical parameter for every robot, overrides applied, shape (N,)."""
        default = getattr(self.robot, name)
        if not self.robots:
            return np.full(self.n, float(default))
        return np.array([default if getattr(r, name) is None else getattr(r, name) for r in self.robots], dtype=float)

    def initial_poses(self) -> np.ndarray:
        """(N, 3) initial [x, y, theta]: as listed, or drawn from ``initial.box`` with the seed."""
        if self.robots and self.initial is None:
            return np.array([r.pose for r in self.robots], dtype=float)
        assert self.initial is not None
        xmin, ymin, xmax, ymax = self.initial.box
        rng = np.random.default_rng(self.seed)
        xy = rng.uniform((xmin, ymin), (xmax, ymax), size=(self.n, 2))
        theta = rng.uniform(-math.pi, math.pi, size=(self.n, 1))
        return np.hstack([xy, theta])

    def to_dict(self) -> dict:
        """Plain-data form (for JSON attachments and messages)."""
        return msgspec.to_builtins(self)


def _fail(key: str, problem: str) -> None:
    raise ValueError(f"{key}: {problem}")


def _check_matrix(key: str, m: list[list[float]], n: int) -> None:
    if len(m) != n or any(len(row) != n for row in m):
        lengths = sorted({len(r) for r in m})
        _fail(key, f"must be {n} x {n} (one row and column per robot), got {len(m)} rows "
              f"of {' or '.join(map(str, lengths)) if lengths else 0} entries")
    a = np.asarray(m, dtype=float)
    if np.any(a < 0):
        i, j = np.argwhere(a < 0)[0]
        _fail(key, f"entries must be >= 0, [{i}][{j}] is {a[i, j]}")
    if np.any(np.diag(a) != 0):
        i = int(np.flatnonzero(np.diag(a) != 0)[0])
        _fail(key, f"diagonal must be 0, [{i}][{i}] is {a[i, i]}")
    asym = np.argwhere(a != a.T)
    if len(asym):
        i, j = asym[0]
        _fail(key, f"must be symmetric, [{i}][{j}] is {a[i, j]} but [{j}][{i}] is {a[j, i]}")


def _check(s: Scenario) -> None:
    n = len(s.robots) if s.robots else len(s.formation.d)
    if n < 1:
        _fail("formation.d", "needs at least one robot")
    _check_matrix("formation.d", s.formation.d, n)
    if isinstance(s.gains.K, list):
        _check_matrix("gains.K", s.gains.K, n)
    if s.robots and s.initial is not None:
        _fail("initial", "give either [[robots]] poses or [initial] box, not both")
    if not s.robots and s.initial is None:
        _fail("robots", "no robots: give [[robots]] with poses or an [initial] box")
    if s.initial is not None:
        xmin, ymin, xmax, ymax = s.initial.box
        if not (xmin < xmax and ymin < ymax):
            _fail("initial.box", f"must be [xmin, ymin, xmax, ymax] with min < max, got {list(s.initial.box)}")
    if s.formation.leader is not None and not 1 <= s.formation.leader <= n:
        _fail("formation.leader", f"must be a robot number 1..{n}, got {s.formation.leader}")
    if s.target is not None and s.formation.leader is None:
        _fail("target", "a target needs a leader (formation.leader)")
    if s.dt > s.duration:
        _fail("dt", f"step {s.dt} s is longer than the duration {s.duration} s")
    for kind, faults in (("zenoh", s.faults.zenoh), ("can", s.faults.can)):
        for k, f in enumerate(faults):
            if f.end <= f.start:
                _fail(f"faults.{kind}[{k}]", f"end {f.end} s must be after start {f.start} s")
            if any(r > n for r in f.robots):
                _fail(f"faults.{kind}[{k}].robots", f"robots are 1..{n}, got {f.robots}")
    for k, f in enumerate(s.faults.process):
        if f.action in ("kill", "stop") and (f.robot is None or f.robot > n):
            _fail(f"faults.process[{k}].robot", f"{f.action} needs an agent 1..{n}, got {f.robot}")


def _path_of(err: msgspec.ValidationError) -> tuple[str, str]:
    """Split msgspec's 'problem - at `$.a.b[0]`' into ('a.b[0]', 'problem')."""
    text = str(err)
    if " - at `$" in text:
        problem, _, where = text.rpartition(" - at `$")
        return where.rstrip("`").lstrip("."), problem
    return "", text


def _value_at(data: object, where: str) -> object:
    """The value at a msgspec path such as ``obstacles[0].radius`` (``...`` if absent)."""
    node = data
    for part in re.findall(r"[^.\[\]]+|\[\d+\]", where):
        try:
            node = node[int(part[1:-1])] if part.startswith("[") else node[part]  # type: ignore[index]
        except (KeyError, IndexError, TypeError):
            return ...
    return node


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate plain data as a Scenario; raise ScenarioError naming key and problem."""
    try:
        return msgspec.convert(data, Scenario, strict=False)
    except msgspec.ValidationError as err:
        where, problem = _path_of(err)
        if problem.startswith("Object contains unknown field"):
            field = problem.split("`")[1]
            where = f"{where}.{field}" if where else field
            problem = "unknown key"
        elif problem.startswith("Object missing required field"):
            field = problem.split("`")[1]
            where = f"{where}.{field}" if where else field
            problem = "required key is missing"
        elif problem.startswith(("Expected", "Invalid enum")):
            value = _value_at(data, where)
            if value is not ... and "got" not in problem:
                problem = f"{problem}, got {value!r}"
        # Cross-checks raised from __post_init__ already carry "key: problem".
        if ": " in problem and not problem.startswith(("Expected", "Invalid enum")):
            key, _, rest = problem.partition(": ")
            if where:
                key = f"{where}.{key}" if not key.startswith(where) else key
            where, problem = key, rest
        raise ScenarioError(f"{source}: {where or '(top level)'}: {problem}") from None


def apply_override(data: dict, assignment: str) -> None:
    """Apply ``dotted.key=TOML-value`` (e.g. ``gains.k_v=0.5``, ``initial.box=[0,0,4,4]``) in place."""
    key, sep, text = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {assignment!r}: expected KEY=VALUE, e.g. gains.k_v=0.5")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()  # a bare word is taken as a string
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"--set {assignment!r}: {part} is not a table")
        node = child
    node[parts[-1]] = value


def read_scenario(path: str | Path, overrides: list[str] = ()) -> tuple[Scenario, str]:
    """Read, override and validate a scenario TOML file; also return its source text."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror or err}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    for assignment in overrides:
        apply_override(data, assignment)
    return parse_scenario(data, str(path)), text


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    return read_scenario(path)[0]
