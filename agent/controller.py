"""The decentralized control law (Theorem 1, Eq. 11-14), generalised to m, J.

For each robot: the synthesized force F (structural + target + one-sided obstacle forces,
from what that robot perceives only), its angle phi as the desired heading, estimates of
dphi and ddphi, then

    u   = F . h - k_v v                                   (Eq. 13, NOTES.md sign)
    tau = J (-k_p e - k_d (omega - dphi) + ddphi)           (Eq. 14)

and wheel forces by Eq. 2-3, clipped to the motor limit. All functions work on a batch
of robots (one in an agent, N in ``formation sim``) with identical arithmetic per robot:
this module prepares a batch's arrays (edge constants, gains), agent.kernel does the
arithmetic, compiled.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np

from ..bus.scenario import LatticeLinks, Scenario
from .perception import THETA, EdgeSubset, PerceptionBatch
from .potential import FloatArray, IntArray

# Rows of the (10, B) block a control step fills (its output; the first MEMORY are the next step's memory),
# and of the (4, B) flags and the (26, B) gains it takes (agent.kernel).
PHI, DPHI, DDPHI, STUCK, ESCAPE, E, U, TAU, F1, F2 = range(10)
OUTPUTS, MEMORY = 10, 5
HELD, SATURATED, TRACKING, ESCAPING = range(4)
FLAGS = 4
K_V, NEG_K_P, K_D, INERTIA, HOLD, DPHI_ALPHA, DPHI_LIMIT, NEG_DPHI_LIMIT = range(8)
DDPHI_ALPHA, DDPHI_LIMIT, NEG_DDPHI_LIMIT, WHEEL_BASE, LIMIT = range(8, 13)
SAFETY_GAIN, SAFETY_GAP, ROBOT_CONTACT, OBSTACLE_CONTACT = range(13, 17)
ESCAPE_FORCE, STUCK_SPEED, STUCK_TANH, STUCK_TIME, ESCAPE_TIME, ESCAPE_SIGN = range(17, 23)
SAFETY_BRAKE, SAFETY_DECEL, MASS = range(23, 26)
_kernel = None  # agent.kernel compiled (agent.compiled), loaded by the first step, not by every import of this


def load_kernel():
    """The compiled law (agent.kernel's entry points): loaded, or built and cached, on first use."""
    global _kernel
    if _kernel is None:
        from . import compiled
        _kernel = compiled.load()
    return _kernel


def _numpy_tanh_is_cheap() -> bool:
    """Whether numpy's float64 tanh takes its AVX-512 path here: about 1 ns a value, against 6-20 ns on AVX2, where
    taking it of the edges with a gain only pays (docs/bench.md, issue 19 ninth session). The bits are the same."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # another numpy's layout: the choice that is right on every CPU
        return False
    return bool(__cpu_features__.get("X86_V4"))


_tanh_of_every_edge = _numpy_tanh_is_cheap()  # control_step: np.tanh of all edges, not pick/put_linked around it

# 0-d array operands: no conversion of a Python float at every call (one of the costs of a batch of one)
_PI = np.array(np.pi)
_TWO_PI = np.array(2.0 * np.pi)
_contiguous = np.ascontiguousarray  # what the kernels take (agent.kernel: C-contiguous arrays only, unchecked)


def wrap_angle(a: FloatArray) -> FloatArray:
    """Wrap angles into (-pi, pi]."""
    return np.subtract(_PI, np.mod(np.subtract(_PI, a), _TWO_PI))


@dataclass(frozen=True, slots=True)
class _Derived:
    """What a ControllerConfig implies, computed once: leader rows and target edges, the kernel's gain block."""

    lead: IntArray            # rows with K_target != 0 (the others' target force is +-0: no bit of F changes)
    lead_target: FloatArray   # (L, 2) their targets
    lead_d: FloatArray        # (L,) 0: a target edge wants distance 0
    lead_K: FloatArray
    gains: FloatArray         # (13, B), rows K_V ... LIMIT
    translation_first: bool

    @classmethod
    def of(cls, cfg: "ControllerConfig") -> "_Derived":
        lead = np.flatnonzero(cfg.K_target)
        gains = np.stack([cfg.k_v, -cfg.k_p, cfg.k_d, cfg.inertia, cfg.phi_hold_force, cfg.dphi_alpha, cfg.dphi_limit,
                          -cfg.dphi_limit, cfg.ddphi_alpha, cfg.ddphi_limit, -cfg.ddphi_limit, cfg.wheel_base,
                          cfg.force_limit, cfg.safety_gain, cfg.safety_gap, 2.0 * cfg.radius, cfg.radius,
                          cfg.escape_force, cfg.stuck_speed, np.tanh(cfg.stuck_error), cfg.stuck_time,
                          cfg.escape_time, cfg.escape_sign, cfg.safety_brake, cfg.safety_decel,
                          cfg.mass]).astype(float)
        return cls(lead, np.ascontiguousarray(cfg.target[lead], dtype=float), np.zeros(len(lead)),
                   np.ascontiguousarray(cfg.K_target[lead], dtype=float), gains, cfg.saturation != "clip")


@dataclass(slots=True)  # not frozen: made whenever a perception's edges change, and frozen fields cost 0.2 us each
class _Edges:
    """A perception's edge constants: d_ij, K_ij of its neighbours, and the target and obstacle edges as groups.

    Kept while the perception's index arrays are the same arrays (see ControllerConfig.edges).
    """

    nb_owner: IntArray        # the arrays it was built for
    nb_robot: IntArray
    ob_owner: IntArray
    d: FloatArray             # of the neighbour edges
    K: FloatArray
    n_lead: int               # edges after the neighbours': the leaders' targets, then the obstacles'
    n_extra: int
    ob_d: FloatArray          # of the obstacle edges: d_safe and K_obstacle of their owners
    ob_K: FloatArray
    unlinked: int             # edges with K = 0, counted where control_step takes tanh of the linked ones only


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """What each robot of a batch knows about itself and its formation (arrays of B rows)."""

    robots: IntArray          # 0-based robot indices (B,)
    d: FloatArray             # (B, N) desired distances to every robot; (B, 0) for a lattice
    K: FloatArray             # (B, N) structural gains; (B, 0) for a lattice
    target: FloatArray        # (B, 2) goal position (unused where K_target == 0)
    K_target: FloatArray      # (B,)
    K_obstacle: FloatArray    # (B,)
    d_safe: FloatArray        # (B,)
    k_v: FloatArray
    k_p: FloatArray
    k_d: FloatArray
    inertia: FloatArray
    wheel_base: FloatArray
    force_limit: FloatArray
    phi_hold_force: FloatArray
    dphi_alpha: FloatArray    # low-pass coefficient dt / (T + dt)
    dphi_limit: FloatArray
    ddphi_alpha: FloatArray
    ddphi_limit: FloatArray
    radius: FloatArray        # of the robot's body disc: where its safety gap starts
    safety_gain: FloatArray   # collision safety: k of the repulsion k (1/gap - 1/safety_gap)
    safety_gap: FloatArray
    safety_brake: FloatArray  # ... plus safety_brake m c^2 / (2 gap) while closing in at c (agent.kernel._repel)
    safety_decel: FloatArray
    mass: FloatArray
    escape_force: FloatArray  # local-minimum escape: the push while escaping, N
    stuck_speed: FloatArray
    stuck_error: FloatArray
    stuck_time: FloatArray
    escape_time: FloatArray
    escape_sign: FloatArray   # +1 (even robot numbers: counter-clockwise) or -1 (odd: clockwise)
    use_ddphi: bool
    saturation: str           # "translation_first" or "clip" (agent.wheels.command)
    dt: float
    use_safety: bool = False
    use_escape: bool = False
    lattice: LatticeLinks | None = None  # a lattice formation: d_ij, K_ij looked up per perceived pair
    lattice_rows: LatticeLinks | None = None  # the lattice slots of this batch's robots, row by row
    # The last neighbour list and its d_ij, K_ij (see neighbour_terms), kept while it is the same arrays,
    # the same for the last candidate list of an EdgeSubset, the last _Edges (see edges), and the scratch
    # arrays of a step's edges (see scratch).
    _last: list = field(default_factory=lambda: [None, None, None, None], repr=False, compare=False)
    derived: _Derived = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "derived", _Derived.of(self))

    def pair_terms(self, rows: IntArray, robots: IntArray) -> tuple[FloatArray, FloatArray]:
        """d_ij and K_ij of edges from batch rows to 0-based robots, O(edges) for a lattice."""
        if self.lattice is None:
            return self.d[rows, robots], self.K[rows, robots]
        if self.lattice_rows is None:
            return self.lattice.pair_terms(self.robots[rows], robots)
        return self.lattice.pair_terms(rows, robots, self.lattice_rows)

    def neighbour_terms(self, owner: IntArray, robot: IntArray,
                        subset: EdgeSubset | None = None) -> tuple[FloatArray, FloatArray]:
        """:meth:`pair_terms` of a perception's neighbour edges, computed once per neighbour list.

        The plant's sensing hands out the same arrays while the pairs in range stay the
        same; for them the answer of the last call is returned. Edges that are a ``subset``
        of a candidate list take theirs from the terms of the candidates, computed once per
        list (the same elementwise arithmetic: the same bits).
        """
        last = self._last[0]
        if last is not None and last[0] is owner and last[1] is robot:
            return last[2]
        if subset is None:
            terms = self._float_terms(owner, robot)
        else:
            cand = self._last[1]
            if cand is None or cand[0] is not subset.cand_owner or cand[1] is not subset.cand_robot:
                cand = (subset.cand_owner, subset.cand_robot, self._float_terms(subset.cand_owner, subset.cand_robot))
                self._last[1] = cand
            keep = _contiguous(subset.keep)
            terms = (np.empty(len(keep)), np.empty(len(keep)))
            (_kernel or load_kernel()).take_two(*cand[2], keep, *terms)  # both takes in one pass
        self._last[0] = (owner, robot, terms)
        return terms

    def _float_terms(self, rows: IntArray, robots: IntArray) -> tuple[FloatArray, FloatArray]:
        """:meth:`pair_terms` as the kernels read them (take_two, the edge kernels): contiguous float64 arrays."""
        d, K = self.pair_terms(rows, robots)
        return _contiguous(d, dtype=np.float64), _contiguous(K, dtype=np.float64)

    def edges(self, p: PerceptionBatch) -> _Edges:
        """The edge constants of ``p``, kept while ``p``'s index arrays are the same arrays."""
        last = self._last[2]
        if (last is not None and last.nb_owner is p.nb_owner and last.nb_robot is p.nb_robot
                and last.ob_owner is p.ob_owner):
            return last
        d, K = self.neighbour_terms(p.nb_owner, p.nb_robot, p.nb_subset)
        n_lead, ob = len(self.derived.lead), p.ob_owner
        ob_K = self.K_obstacle.take(ob)
        unlinked = 0 if _tanh_of_every_edge else (  # read only where control_step takes tanh of the linked ones
            (len(K) - np.count_nonzero(K)) + (len(ob_K) - np.count_nonzero(ob_K)))  # lead_K: none are 0
        edges = _Edges(p.nb_owner, p.nb_robot, ob, d, K, n_lead, n_lead + len(ob), self.d_safe.take(ob), ob_K,
                       int(unlinked))
        self._last[2] = edges
        return edges

    def scratch(self, n: int, slot: int = 0) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Arrays for a step's n edges (diff (n, 2), dist, q), kept from step to step: no fresh pages each step.

        ``slot`` 1 is a second set (tanh of the linked edges: control_step).
        """
        bufs = self._last[3]
        if bufs is None:
            bufs = self._last[3] = [None, None]  # two float sets: (arrays, n, their first n) each
        buf = bufs[slot]
        if buf is not None and buf[1] == n:
            return buf[2]  # the views of the last step's n (edges change less often than steps come)
        if buf is None or len(buf[0][1]) < n:
            cap = max(n, 16) + n // 4
            arrays = (np.empty((cap, 2)), np.empty(cap), np.empty(cap))
        else:
            arrays = buf[0]
        views = (arrays[0][:n], arrays[1][:n], arrays[2][:n])
        bufs[slot] = (arrays, n, views)
        return views

    def tiled(self, copies: int) -> "ControllerConfig":
        """The configuration of ``copies`` independent copies of this batch: row c*B + r is row r of copy c.

        For many worlds of one formation at once (plant.worlds): their perceptions name
        neighbours by their index within their own world, which d and K are indexed by.
        """
        if self.lattice is not None:
            raise ValueError("a lattice formation's configuration is not tiled (its links are looked up per robot)")

        def tile(a: np.ndarray) -> np.ndarray:
            return np.tile(a, (copies,) + (1,) * (a.ndim - 1))

        per_row = {f.name: tile(getattr(self, f.name)) for f in fields(self)
                   if f.init and f.name != "robots" and isinstance(getattr(self, f.name), np.ndarray)}
        return replace(self, robots=np.arange(copies * len(self.robots), dtype=np.intp),
                       _last=[None, None, None, None], **per_row)

    @classmethod
    def from_scenario(cls, sc: Scenario, robots: IntArray | None = None) -> "ControllerConfig":
        """Configuration for the robots ``robots`` (0-based; default all) of a scenario."""
        idx = np.arange(sc.n) if robots is None else np.asarray(robots, dtype=np.intp)
        b = len(idx)
        g, c = sc.gains, sc.controller
        K_target = np.zeros(b)
        target = np.zeros((b, 2))
        if sc.target is not None and sc.leader_index is not None:
            lead = idx == sc.leader_index
            K_target[lead] = g.K_target
            target[:] = sc.target.position

        def full(value: float) -> FloatArray:
            return np.full(b, float(value))

        lattice = sc.lattice_links()
        return cls(
            robots=idx,
            d=sc.distance_matrix()[idx] if lattice is None else np.zeros((b, 0)),
            K=sc.gain_matrix()[idx] if lattice is None else np.zeros((b, 0)),
            target=target,
            K_target=K_target,
            K_obstacle=full(g.K_obstacle),
            d_safe=full(g.d_safe),
            k_v=full(g.k_v),
            k_p=full(g.k_p),
            k_d=full(g.k_d),
            inertia=sc.robot_param("inertia")[idx],
            wheel_base=sc.robot_param("wheel_base")[idx],
            force_limit=sc.robot_param("force_limit")[idx],
            phi_hold_force=full(c.phi_hold_force),
            dphi_alpha=full(sc.dt / (c.dphi_filter + sc.dt)),
            dphi_limit=full(c.dphi_limit),
            ddphi_alpha=full(sc.dt / (c.ddphi_filter + sc.dt)),
            ddphi_limit=full(c.ddphi_limit),
            radius=sc.robot_param("radius")[idx],
            safety_gain=full(c.safety_gain),
            safety_gap=full(c.safety_gap),
            safety_brake=full(c.safety_brake),
            safety_decel=full(c.safety_decel),
            mass=sc.robot_param("mass")[idx],
            escape_force=full(c.escape_force),
            stuck_speed=full(c.stuck_speed),
            stuck_error=full(c.stuck_error),
            stuck_time=full(c.stuck_time),
            escape_time=full(c.escape_time),
            escape_sign=np.where((idx + 1) % 2 == 0, 1.0, -1.0),
            use_ddphi=c.ddphi == "filtered",
            saturation=c.saturation,
            dt=sc.dt,
            use_safety=c.safety,
            use_escape=c.escape,
            lattice=lattice,
            lattice_rows=None if lattice is None else lattice.subset(idx),
        )


@dataclass(slots=True)  # not frozen: made every step, and frozen fields cost 0.2 us each to set
class ControllerState:
    """Memory of the heading estimator, per robot: last phi, dphi, ddphi (rows of ``values``) and validity."""

    values: FloatArray        # (>= MEMORY, B): rows PHI, DPHI, DDPHI, STUCK, ESCAPE (the last step's output block)
    tracking: np.ndarray      # bool: phi was defined (not held) at the last step

    @property
    def phi(self) -> FloatArray:
        return self.values[PHI]

    @property
    def dphi(self) -> FloatArray:
        return self.values[DPHI]

    @property
    def ddphi(self) -> FloatArray:
        return self.values[DDPHI]

    @classmethod
    def initial(cls, size: int) -> "ControllerState":
        """Fresh state: no previous phi known, not stuck, not escaping."""
        values = np.zeros((MEMORY, size))
        values[PHI] = np.nan
        return cls(values, np.zeros(size, dtype=bool))


def _row(block: str, row: int, doc: str) -> property:
    """A ControlOutput field: row ``row`` of its ``block``, a view made when it is read."""
    return property(lambda self: getattr(self, block)[row], doc=doc)


class ControlOutput:
    """Everything the control law computed at one step, per robot: the kernel's blocks, each field a row of one.

    The rows are views made when a field is read, not at every step (a big fleet's sim reads f1 and
    f2 only, and each view costs as much as a field of a dataclass to set).
    """

    __slots__ = ("force", "values", "flags")

    def __init__(self, force: FloatArray, values: FloatArray, flags: np.ndarray) -> None:
        self.force = force    # (B, 2) synthesized force F
        self.values = values  # (OUTPUTS, B) rows PHI ... F2 (agent.kernel)
        self.flags = flags    # (FLAGS, B) bool rows HELD ... ESCAPING

    phi = _row("values", PHI, "desired heading, the angle of F (held where F is small)")
    phi_held = _row("flags", HELD, "bool: |F| below phi_hold_force, phi kept from before")
    dphi = _row("values", DPHI, "estimate of dphi/dt")
    ddphi = _row("values", DDPHI, "estimate of d2phi/dt2")
    e = _row("values", E, "heading error")
    u = _row("values", U, "translational force (Eq. 13)")
    tau = _row("values", TAU, "torque (Eq. 14)")
    f1 = _row("values", F1, "commanded wheel forces after clipping")
    f2 = _row("values", F2, "commanded wheel forces after clipping")
    saturated = _row("flags", SATURATED, "bool: a wheel force was clipped")
    escaping = _row("flags", ESCAPING, "bool: leaving a local minimum (controller option escape)")

    @classmethod
    def joined(cls, outputs: "list[ControlOutput]") -> "ControlOutput":
        """The outputs of consecutive batches as one, row after row."""
        return cls(np.concatenate([o.force for o in outputs]), np.concatenate([o.values for o in outputs], axis=1),
                   np.concatenate([o.flags for o in outputs], axis=1))


def _output(force: FloatArray, out: FloatArray, flags: np.ndarray) -> tuple[ControlOutput, ControllerState]:
    """The output and the next state of the kernels' blocks (no copies)."""
    return ControlOutput(force, out, flags), ControllerState(out, flags[TRACKING])


def control_step(cfg: ControllerConfig, mem: ControllerState,
                 p: PerceptionBatch) -> tuple[ControlOutput, ControllerState]:
    """One control step for a batch of robots: perception in, wheel forces out (agent.kernel's arithmetic).

    F_i = -grad U_i over the perceived neighbours, the leader's target and the obstacle
    projections; then phi, its derivatives, u, tau (Eq. 13-14) and wheel forces (Eq. 2-3).
    """
    k = _kernel or load_kernel()
    edges = cfg.edges(p)
    dv = cfg.derived
    b, n = p.size, len(p.nb_owner) + edges.n_extra
    diff, dist, q = cfg.scratch(n)  # only this step reads them
    # The edge kernels take C-contiguous arrays (agent.kernel) and the compiled module does not check: a copy of
    # any other (numpy's nonzero gives strided ones), else the same array.
    state, nb_owner, ob_owner = _contiguous(p.state), _contiguous(p.nb_owner), _contiguous(p.ob_owner)
    k.edge_errors(state, nb_owner, _contiguous(p.nb_pos), edges.d, dv.lead, dv.lead_target, dv.lead_d,
                  ob_owner, _contiguous(p.ob_pos), edges.ob_d, diff, dist, q)
    if edges.unlinked and not _tanh_of_every_edge:  # tanh(q) of the edges with a gain only (agent.kernel.put_linked)
        t = cfg.scratch(n - edges.unlinked + 1, 1)[2]  # one more: pick_linked writes before it counts
        m = k.pick_linked(q, edges.K, dv.lead_K, edges.ob_K, t)
        np.tanh(t[:m], out=t[:m])  # numpy's own, as the law always had it (see agent.kernel)
        k.put_linked(q, edges.K, dv.lead_K, edges.ob_K, t)
    else:
        np.tanh(q, out=q)
    force, out, flags = np.empty((b, 2)), np.empty((OUTPUTS, b)), np.empty((FLAGS, b), dtype=bool)
    k.control(state, nb_owner, edges.K, dv.lead, dv.lead_K, ob_owner, edges.ob_K, diff, dist, q,
              _contiguous(mem.values), _contiguous(mem.tracking), dv.gains, cfg.use_ddphi, dv.translation_first,
              cfg.use_safety, cfg.use_escape, cfg.dt, force, out, flags)
    return _output(force, out, flags)


def synthesized_force(cfg: ControllerConfig, p: PerceptionBatch) -> FloatArray:
    """F_i of every robot of the batch (control_step's, which does not depend on the memory)."""
    return control_step(cfg, ControllerState.initial(p.size), p)[0].force


def estimate_heading(cfg: ControllerConfig, mem: ControllerState, force: FloatArray,
                     theta: FloatArray) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray, ControllerState]:
    """Desired heading phi and its derivatives for given forces, with gating of phi where |F| is near zero.

    Below ``phi_hold_force`` the angle of F is noise: phi is held (or set to the heading if
    no phi was known yet) and its derivatives are zero. dphi is a low-passed, clipped finite
    difference; ddphi a low-passed, clipped difference of dphi (or zero), both restarted
    whenever tracking restarts, so that jumps of phi do not become torque spikes.
    """
    b = len(theta)
    state = np.zeros((b, 5))
    state[:, THETA] = theta
    out, flags = np.empty((OUTPUTS, b)), np.empty((FLAGS, b), dtype=bool)
    dv = cfg.derived
    load_kernel().law(state, _contiguous(force, dtype=float), _contiguous(mem.values), _contiguous(mem.tracking),
                      dv.gains, cfg.use_ddphi, dv.translation_first, cfg.dt, out, flags)
    o, mem = _output(np.asarray(force), out, flags)
    return o.phi, o.phi_held, o.dphi, o.ddphi, mem
