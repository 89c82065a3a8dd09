"""The scenario: the one configuration document of a run, shared by every process.

It is declared once here as msgspec structs. Loading a TOML file validates it against this
declaration (unknown keys, types, ranges, cross-checks) and fails with one
:class:`ScenarioError` that names the key and the problem. The resolved scenario is
attached to every recording as JSON, so a run can be analysed from its MCAP file alone.

Robots are numbered 1..N in the order of ``[[robots]]`` (the paper's numbering); arrays
inside the program are indexed 0..N-1.

Limits, so that no file can hang or exhaust a process: a scenario file is at most
:data:`MAX_FILE_BYTES` (16 MiB; a dense 64-robot formation is 30 kB); a run is at most
:data:`MAX_STEPS` (10^7) steps of ``dt`` (13.9 h of run time at the default 5 ms step, past any
soak; a ``sim`` of them takes hours); numbers are numbers (``duration = "20"`` is an error) and
finite (``inf`` only where a key allows it, never a literal like ``1e400`` that overflows);
``name`` is a run name: 1-64 letters, digits, '_', '.' or '-', not starting with '.'.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from pathlib import Path
from typing import Annotated, Literal, NoReturn

from dataclasses import dataclass

import msgspec
import numpy as np

Positive = Annotated[float, msgspec.Meta(gt=0.0, le=1e9)]
NonNegative = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
Finite = Annotated[float, msgspec.Meta(ge=-1e9, le=1e9)]
PositiveOrInf = Annotated[float, msgspec.Meta(gt=0.0)]
Matrix = list[list[Finite]]

MAX_FILE_BYTES = 16 << 20  # bytes of a scenario file
MAX_STEPS = 10_000_000  # duration / dt
_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$")  # a run id's characters (bus.keys), no leading '.'


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the key and the problem."""

    def __init__(self, message: str, key: str = "") -> None:
        super().__init__(message)
        self.key = key


class _Overflow:
    """A TOML float literal beyond the float range (``1e400``), kept as such so validation names its key."""

    def __init__(self, text: str) -> None:
        self.text = text

    def __repr__(self) -> str:
        return self.text


def _parse_float(text: str) -> float | _Overflow:
    """tomllib's float parser, except that a finite literal that overflows is not taken as infinity."""
    value = float(text)
    return _Overflow(text) if math.isinf(value) and "inf" not in text else value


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
    # Options beyond the paper (docs/any-start.md), off by default: the paper's law, bit for bit.
    safety: bool = False             # collision safety: a push away from every robot and obstacle surface it senses
    safety_gap: Positive = 0.2       # m: surface-to-surface gap where the push starts, k (1/gap - 1/safety_gap) N
    safety_gain: Positive = 0.2      # k, N m
    safety_brake: NonNegative = 2.0  # and while closing in at c: this times m c^2 / (2 gap), what stops it in the gap,
    safety_decel: Positive = 5.0     # m/s^2: from where stopping at this deceleration would need the gap
    escape: bool = False             # local-minimum escape: a stuck robot pushes itself round its neighbours
    stuck_speed: Positive = 0.02     # m/s: slower than this ...
    stuck_error: Positive = 0.1      # m: ... with a link error to a perceived neighbour above this ...
    stuck_time: Positive = 1.0       # s: ... for this long is stuck
    escape_time: Positive = 4.0      # s of push round the centre of its linked neighbours
    escape_force: Positive = 1.0     # N; clockwise for odd robot numbers, counter-clockwise for even ones


class Lattice(_Table):
    """A sparse formation: robot i's slot is the i-th point of a lattice, filled row by row.

    d_ij = |slot_i - slot_j| for every pair; K_ij = gains.K for lattice links and 0 otherwise.
    Links join slots within ``spacing * 1.01`` on a hex lattice (6 neighbours) and within
    ``sqrt(2) * spacing * 1.01`` on a square one (8 neighbours, with the diagonals: a square
    grid without them could shear), so both are rigid. Rows have ceil(sqrt(count)) slots.
    """

    spacing: Positive = 1.0
    kind: Literal["square", "hex"] = "square"
    count: Annotated[int, msgspec.Meta(ge=1, le=10_000_000)] | None = None  # robots (default: the [[robots]])
    jitter: NonNegative = 0.25  # start without poses or box: slot + uniform noise of +-jitter*spacing


class Formation(_Table):
    """Desired distances d_ij (N x N, symmetric, zero diagonal) or a lattice, and the leader (1-based)."""

    d: Matrix | None = None
    lattice: Lattice | None = None
    leader: int | None = None


MAX_START_DRAWS = 100  # draws of a random start (initial.box) before the box counts as too small
DENSE_START_CHECK = 256  # robots up to which a start's overlaps are checked over all pairs


def lattice_slots(kind: str, spacing: float, n: int) -> np.ndarray:
    """(n, 2) slots of a square or hex lattice, ceil(sqrt(n)) per row, row by row from the origin."""
    cols = max(1, math.ceil(math.sqrt(n)))
    row, col = np.divmod(np.arange(n), cols)
    if kind == "square":
        return np.stack([col * spacing, row * spacing], axis=1).astype(float)
    return np.stack([(col + 0.5 * (row % 2)) * spacing, row * (spacing * math.sqrt(3.0) / 2.0)], axis=1)


def lattice_reach(kind: str, spacing: float) -> float:
    """Largest slot distance that is a lattice link (see :class:`Lattice`)."""
    return spacing * 1.01 * (math.sqrt(2.0) if kind == "square" else 1.0)


@dataclass(frozen=True, slots=True)
class LatticeLinks:
    """d_ij and K_ij of a lattice formation for the pairs at hand, O(pairs), never an N x N array."""

    x: np.ndarray   # (N,) slot coordinates, contiguous (1-D gathers are the fast ones)
    y: np.ndarray
    reach: float
    gain: float

    @classmethod
    def of(cls, slots: np.ndarray, reach: float, gain: float) -> "LatticeLinks":
        """The lookup for slots (N, 2)."""
        return cls(np.ascontiguousarray(slots[:, 0]), np.ascontiguousarray(slots[:, 1]), reach, gain)

    @property
    def slots(self) -> np.ndarray:
        """(N, 2) slot positions."""
        return np.stack([self.x, self.y], axis=1)

    def _terms(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d2 = dx * dx + dy * dy
        linked = d2 <= self.reach * self.reach
        linked &= d2 > 0.0
        return np.sqrt(d2, out=d2), np.where(linked, self.gain, 0.0)

    def subset(self, robots: np.ndarray) -> "LatticeLinks":
        """The slots of ``robots`` (0-based), in that order: the ``rows`` of :meth:`pair_terms`."""
        return LatticeLinks(self.x[robots], self.y[robots], self.reach, self.gain)

    def pair_terms(self, i: np.ndarray, j: np.ndarray,
                   rows: "LatticeLinks | None" = None) -> tuple[np.ndarray, np.ndarray]:
        """d_ij and K_ij of the pairs (i[k], j[k]), 0-based robot indices (i: indices into ``rows``, if given)."""
        src = self if rows is None else rows
        dx = self.x.take(j)
        dx -= src.x.take(i)
        dy = self.y.take(j)
        dy -= src.y.take(i)
        return self._terms(dx, dy)

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """The equivalent (N, N) d and K, with the same arithmetic as :meth:`pair_terms` (small N only)."""
        return self._terms(self.x[None, :] - self.x[:, None], self.y[None, :] - self.y[:, None])

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The linked pairs i < j, sorted by (i, j)."""
        from scipy.spatial import cKDTree

        p = cKDTree(self.slots).query_pairs(self.reach, output_type="ndarray").reshape(-1, 2)
        p = np.sort(p, axis=1)
        p = p[np.lexsort((p[:, 1], p[:, 0]))]
        i, j = p[:, 0].astype(np.intp), p[:, 1].astype(np.intp)
        keep = self.pair_terms(i, j)[1] > 0  # the tree's distance test may round differently at the edge
        return i[keep], j[keep]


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
        f = self.formation
        if f.d is not None:
            return len(f.d)
        assert f.lattice is not None
        return f.lattice.count if f.lattice.count is not None else len(self.robots)

    @property
    def leader_index(self) -> int | None:
        """0-based index of the leader, or None."""
        return None if self.formation.leader is None else self.formation.leader - 1

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return int(round(self.duration / self.dt))

    def lattice_links(self) -> LatticeLinks | None:
        """The per-pair lookup of a lattice formation; None for a dense ``formation.d``."""
        lat = self.formation.lattice
        if lat is None:
            return None
        assert not isinstance(self.gains.K, list)
        return LatticeLinks.of(lattice_slots(lat.kind, lat.spacing, self.n), lattice_reach(lat.kind, lat.spacing),
                               float(self.gains.K))

    def pair_terms(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """d_ij and K_ij of the pairs (i[k], j[k]): from the matrices, or per pair for a lattice."""
        links = self.lattice_links()
        if links is not None:
            return links.pair_terms(np.asarray(i, dtype=np.intp), np.asarray(j, dtype=np.intp))
        return self.distance_matrix()[i, j], self.gain_matrix()[i, j]

    def distance_matrix(self) -> np.ndarray:
        """d_ij as an (N, N) array (for a lattice the dense equivalent: small N only)."""
        links = self.lattice_links()
        if links is not None:
            return links.dense()[0]
        return np.asarray(self.formation.d, dtype=float)

    def gain_matrix(self) -> np.ndarray:
        """K_ij as an (N, N) array with a zero diagonal (for a lattice the dense equivalent: small N only)."""
        links = self.lattice_links()
        if links is not None:
            return links.dense()[1]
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
        """(N, 3) initial [x, y, theta]: as listed, drawn from ``initial.box``, or lattice slots plus noise (seeded)."""
        if self.robots and self.initial is None:
            return np.array([r.pose for r in self.robots], dtype=float)
        lat = self.formation.lattice
        if self.initial is None and lat is not None:
            rng = np.random.default_rng(self.seed)
            spread = lat.jitter * lat.spacing
            xy = lattice_slots(lat.kind, lat.spacing, self.n) + rng.uniform(-spread, spread, size=(self.n, 2))
            theta = rng.uniform(-math.pi, math.pi, size=(self.n, 1))
            return np.hstack([xy, theta])
        assert self.initial is not None
        xmin, ymin, xmax, ymax = self.initial.box
        rng = np.random.default_rng(self.seed)
        for _ in range(MAX_START_DRAWS):  # a draw with robots in each other or in an obstacle is not a start: draw again
            xy = rng.uniform((xmin, ymin), (xmax, ymax), size=(self.n, 2))
            theta = rng.uniform(-math.pi, math.pi, size=(self.n, 1))
            if self._clear(xy):
                return np.hstack([xy, theta])
        _fail("initial.box", f"no start of {self.n} robots without overlaps in {list(self.initial.box)} in "
              f"{MAX_START_DRAWS} draws of seed {self.seed}: make the box larger")

    def _clear(self, xy: np.ndarray) -> bool:
        """Whether robots at ``xy`` overlap neither each other nor an obstacle."""
        radius = self.robot_param("radius")
        for o in self.obstacles:
            if (np.hypot(xy[:, 0] - o.center[0], xy[:, 1] - o.center[1]) <= o.radius + radius).any():
                return False
        if self.n < 2:
            return True
        if self.n <= DENSE_START_CHECK:  # all pairs: no scipy import (0.3 s) in every process that reads the scenario
            i, j = np.triu_indices(self.n, 1)
        else:
            from scipy.spatial import cKDTree

            i, j = cKDTree(xy).query_pairs(2.0 * float(radius.max()), output_type="ndarray").T
        return not len(i) or bool((np.hypot(*(xy[j] - xy[i]).T) > radius[i] + radius[j]).all())

    def to_dict(self) -> dict:
        """Plain-data form (for JSON attachments and messages)."""
        return msgspec.to_builtins(self)

    def canonical_json(self) -> bytes:
        """The resolved scenario as JSON with sorted keys and no spaces: what the plant serves, what is digested."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()

    def digest(self) -> str:
        """sha256 (hex) of :meth:`canonical_json`: which scenario a process of a run may accept (--scenario-digest)."""
        return hashlib.sha256(self.canonical_json()).hexdigest()


def _fail(key: str, problem: str) -> NoReturn:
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


def _check_lattice(s: Scenario) -> int:
    """The number of robots of a lattice formation, after its cross-checks."""
    lat = s.formation.lattice
    assert lat is not None
    if lat.count is None and not s.robots:
        _fail("formation.lattice.count", "required without [[robots]]: the number of robots")
    if lat.count is not None and s.robots and lat.count != len(s.robots):
        _fail("formation.lattice.count", f"is {lat.count} but {len(s.robots)} [[robots]] are listed")
    if isinstance(s.gains.K, list):
        _fail("gains.K", "a lattice formation takes a scalar K (K_ij = K on lattice links, 0 otherwise)")
    return s.n


def _check(s: Scenario) -> None:
    if not _NAME.match(s.name):
        _fail("name", f"{s.name!r} is not a run name: use 1-64 letters, digits, '_', '.' or '-', "
              "not starting with '.'")
    f = s.formation
    if f.d is None and f.lattice is None:
        _fail("formation.d", "required key is missing: give formation.d (N x N desired distances) or "
              "formation.lattice ({spacing, kind, count})")
    if f.d is not None and f.lattice is not None:
        _fail("formation", "give exactly one of d (N x N desired distances) or lattice, not both")
    if f.lattice is not None:
        n = _check_lattice(s)
    else:
        assert f.d is not None
        n = len(s.robots) if s.robots else len(f.d)
        if n < 1:
            _fail("formation.d", "needs at least one robot")
        _check_matrix("formation.d", f.d, n)
        if isinstance(s.gains.K, list):
            _check_matrix("gains.K", s.gains.K, n)
    if s.robots and s.initial is not None:
        _fail("initial", "give either [[robots]] poses or [initial] box, not both")
    if not s.robots and s.initial is None and f.lattice is None:
        _fail("robots", "no robots: give [[robots]] with poses or an [initial] box")
    if s.initial is not None:
        xmin, ymin, xmax, ymax = s.initial.box
        if not (xmin < xmax and ymin < ymax):
            _fail("initial.box", f"must be [xmin, ymin, xmax, ymax] with min < max, got {list(s.initial.box)}")
    if s.initial is not None and not s.robots:
        s.initial_poses()  # a box too small for the robots fails here, naming initial.box
    if s.formation.leader is not None and not 1 <= s.formation.leader <= n:
        _fail("formation.leader", f"must be a robot number 1..{n}, got {s.formation.leader}")
    if s.target is not None and s.formation.leader is None:
        _fail("target", "a target needs a leader (formation.leader)")
    if s.dt > s.duration:
        _fail("dt", f"step {s.dt} s is longer than the duration {s.duration} s")
    if s.duration / s.dt > MAX_STEPS:
        _fail("dt", f"step {s.dt} s makes {s.duration / s.dt:.3g} steps of the duration {s.duration} s; "
              f"a run is at most {MAX_STEPS:,} steps (duration / dt)")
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


def _error(source: str, key: str, problem: str) -> ScenarioError:
    return ScenarioError(f"{source}: {key or '(top level)'}: {problem}", key)


def parse_scenario(data: dict, source: str = "<scenario>") -> Scenario:
    """Validate plain data as a Scenario (strictly: a string is never a number); raise ScenarioError naming key and problem."""
    try:
        return msgspec.convert(data, Scenario, strict=True)
    except RecursionError:
        raise _error(source, "", "nested too deeply to be a scenario") from None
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
            if isinstance(value, _Overflow):
                problem = f"{value.text} is beyond the float range: give a finite number (inf where the key allows it)"
            elif isinstance(value, str) and "got `str`" in problem:
                problem = f"{problem} {value[:40]!r}" + (" (a number is written without quotes)"
                                                         if _looks_numeric(value) else "")
            elif value is not ... and "got" not in problem:
                problem = f"{problem}, got {value!r}"
        elif ": " in problem:  # cross-checks raised from __post_init__ already carry "key: problem"
            key, _, rest = problem.partition(": ")
            if where:
                key = f"{where}.{key}" if not key.startswith(where) else key
            where, problem = key, rest
        raise _error(source, where, problem) from None


def _looks_numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]*$")  # --set ddphi=filtered: taken as the string "filtered"
_SET_FORM = "expected KEY=VALUE with a TOML value, e.g. gains.k_v=0.5, 'initial.box=[0,0,4,4]', name='\"v2\"'"


def apply_override(data: dict, assignment: str) -> None:
    """Apply ``dotted.key=TOML-value`` (e.g. ``gains.k_v=0.5``, ``initial.box=[0,0,4,4]``) in place."""
    key, sep, text = assignment.partition("=")
    key, text = key.strip(), text.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {assignment!r}: {_SET_FORM}")
    try:
        parsed = tomllib.loads(f"v = {text}", parse_float=_parse_float)
        if list(parsed) != ["v"]:
            raise tomllib.TOMLDecodeError("more than one value")
        value = parsed["v"]
    except RecursionError:
        raise ScenarioError(f"--set {assignment!r}: the value is nested too deeply") from None
    except tomllib.TOMLDecodeError as err:
        if not _BARE_WORD.match(text):
            raise ScenarioError(f"--set {assignment!r}: {text!r} is not a valid TOML value "
                                f"({str(err).split(' (at ')[0]}); {_SET_FORM}") from None
        value = text  # a bare word is taken as a string
    if isinstance(value, _Overflow):
        raise ScenarioError(f"--set {assignment!r}: {text} is beyond the float range: give a finite number "
                            "(inf where the key allows it)")
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"--set {assignment!r}: {part} is not a table")
        node = child
    node[parts[-1]] = value


def _overlaps(a: str, b: str) -> bool:
    """Whether scenario keys ``a`` and ``b`` are the same, or one holds the other (``gains`` / ``gains.k_p``)."""
    a, b = re.sub(r"\[\d+\]", "", a), re.sub(r"\[\d+\]", "", b)
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def read_text(path: Path) -> str:
    """The text of a scenario file, read with a bound (/dev/zero and endless FIFOs end too); ScenarioError if unusable."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read: {err.strerror or err}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ScenarioError(f"{path}: larger than {MAX_FILE_BYTES >> 20} MiB, too large to be a scenario file")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: not UTF-8 text (byte {err.start}): not a scenario file") from None


def read_scenario(path: str | Path, overrides: list[str] = ()) -> tuple[Scenario, str]:
    """Read, override and validate a scenario TOML file; also return its source text.

    An error in a key that a ``--set`` override gave is said to come from that override.
    """
    path = Path(path)
    text = read_text(path)
    try:
        data = tomllib.loads(text, parse_float=_parse_float)
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply to be a scenario") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    for assignment in overrides:
        apply_override(data, assignment)
    try:
        return parse_scenario(data, str(path)), text
    except ScenarioError as err:
        blamed = [a for a in overrides if _overlaps(a.partition("=")[0].strip(), err.key)]
        if not overrides:
            raise
        message = str(err).removeprefix(f"{path}: ")
        if blamed:
            raise ScenarioError(f"--set {blamed[-1]!r}: {message}", err.key) from None
        sets = " ".join(f"--set {a!r}" for a in overrides)
        raise ScenarioError(f"{path} with {sets}: {message}", err.key) from None


_DIGEST = re.compile(r"^[0-9a-f]{64}$")


def check_digest(text: str | None) -> str | None:
    """A --scenario-digest value: 64 hex digits (sha256), lower-cased; empty or None is none; else ValueError."""
    if not text:
        return None
    if not _DIGEST.match(text.strip().lower()):
        raise ValueError(f"--scenario-digest {text!r}: expected the 64 hex digits of a scenario's sha256 "
                         "(formation certs --scenario or formation compose print it)")
    return text.strip().lower()


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    return read_scenario(path)[0]
