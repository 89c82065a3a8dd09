"""The decentralized control law (Theorem 1, Eq. 11-14), generalised to m, J.

For each robot: the synthesized force F (structural + target + one-sided obstacle forces,
from what that robot perceives only), its angle phi as the desired heading, estimates of
dphi and ddphi, then

    u   = F . h - k_v v                                   (Eq. 13, NOTES.md sign)
    tau = J (-k_p e - k_d (omega - dphi) + ddphi)           (Eq. 14)

and wheel forces by Eq. 2-3, clipped to the motor limit. All functions work on a batch
of robots (one in an agent, N in ``formation sim``) with identical arithmetic per robot.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..bus.scenario import LatticeLinks, Scenario
from .perception import OMEGA, THETA, V, X, Y, EdgeSubset, PerceptionBatch
from .potential import EdgeGroup, FloatArray, IntArray, accumulate, accumulated_forces, grouped_force_scale, norm
from . import wheels

# 0-d array operands: no conversion of a Python float at every call (one of the costs of a batch of one)
_PI = np.array(np.pi)
_TWO_PI = np.array(2.0 * np.pi)


def wrap_angle(a: FloatArray) -> FloatArray:
    """Wrap angles into (-pi, pi]."""
    return np.subtract(_PI, np.mod(np.subtract(_PI, a), _TWO_PI))


@dataclass(frozen=True, slots=True)
class _Derived:
    """What a ControllerConfig implies, computed once: leader rows, target edges, negated gains, wheel bounds."""

    lead: IntArray            # rows with K_target != 0 (the others' target force is +-0: no bit of F changes)
    lead_rows: IntArray | slice  # the same rows, as a slice where they are one (a view to add to)
    lead_target: FloatArray   # (L, 2) their targets
    lead_d: FloatArray        # (L,) 0: a target edge wants distance 0
    lead_K: FloatArray
    neg_k_p: FloatArray
    neg_dphi_limit: FloatArray
    neg_ddphi_limit: FloatArray
    dt: FloatArray            # 0-d
    wheels: wheels.WheelLimits

    @classmethod
    def of(cls, cfg: "ControllerConfig") -> "_Derived":
        lead = np.flatnonzero(cfg.K_target)
        rows = slice(lead[0], lead[0] + 1) if len(lead) == 1 else lead
        return cls(lead, rows, cfg.target[lead], np.zeros(len(lead)), cfg.K_target[lead], -cfg.k_p, -cfg.dphi_limit,
                   -cfg.ddphi_limit, np.array(float(cfg.dt)), wheels.WheelLimits.of(cfg.wheel_base, cfg.force_limit))


@dataclass(frozen=True, slots=True)
class _Edges:
    """A perception's edge constants: d_ij, K_ij of its neighbours, and the target and obstacle edges as groups.

    Kept while the perception's index arrays are the same arrays (see ControllerConfig.edges).
    """

    nb_owner: IntArray        # the arrays it was built for
    nb_robot: IntArray
    ob_owner: IntArray
    d: FloatArray             # of the neighbour edges
    K: FloatArray
    extra: tuple[EdgeGroup, ...]  # the leader's target edges, then the obstacle edges (where there are any)
    n_lead: int
    n_extra: int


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
    use_ddphi: bool
    saturation: str           # "translation_first" or "clip" (agent.wheels.command)
    dt: float
    lattice: LatticeLinks | None = None  # a lattice formation: d_ij, K_ij looked up per perceived pair
    lattice_rows: LatticeLinks | None = None  # the lattice slots of this batch's robots, row by row
    # The last neighbour list and its d_ij, K_ij (see neighbour_terms), kept while it is the same arrays,
    # the same for the last candidate list of an EdgeSubset, and the last _Edges (see edges).
    _last: list = field(default_factory=lambda: [None, None, None], repr=False, compare=False)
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
            terms = self.pair_terms(owner, robot)
        else:
            cand = self._last[1]
            if cand is None or cand[0] is not subset.cand_owner or cand[1] is not subset.cand_robot:
                cand = (subset.cand_owner, subset.cand_robot, self.pair_terms(subset.cand_owner, subset.cand_robot))
                self._last[1] = cand
            terms = (cand[2][0].take(subset.keep), cand[2][1].take(subset.keep))
        self._last[0] = (owner, robot, terms)
        return terms

    def edges(self, p: PerceptionBatch) -> _Edges:
        """The edge constants of ``p``, kept while ``p``'s index arrays are the same arrays."""
        last = self._last[2]
        if (last is not None and last.nb_owner is p.nb_owner and last.nb_robot is p.nb_robot
                and last.ob_owner is p.ob_owner):
            return last
        d, K = self.neighbour_terms(p.nb_owner, p.nb_robot, p.nb_subset)
        extra: list[EdgeGroup] = []
        lead = self.derived.lead
        if len(lead):
            extra.append((len(lead), self.derived.lead_d, self.derived.lead_K, False))
        ob = p.ob_owner
        if len(ob):
            extra.append((len(ob), self.d_safe.take(ob), self.K_obstacle.take(ob), True))
        edges = _Edges(p.nb_owner, p.nb_robot, ob, d, K, tuple(extra), len(lead), len(lead) + len(ob))
        self._last[2] = edges
        return edges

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
            use_ddphi=c.ddphi == "filtered",
            saturation=c.saturation,
            dt=sc.dt,
            lattice=lattice,
            lattice_rows=None if lattice is None else lattice.subset(idx),
        )


@dataclass(slots=True)  # not frozen: made every step, and frozen fields cost 0.2 us each to set
class ControllerState:
    """Memory of the heading estimator, per robot: last phi, dphi, ddphi and validity."""

    phi: FloatArray
    dphi: FloatArray
    ddphi: FloatArray
    tracking: np.ndarray      # bool: phi was defined (not held) at the last step

    @classmethod
    def initial(cls, size: int) -> "ControllerState":
        """Fresh state: no previous phi known."""
        return cls(np.full(size, np.nan), np.zeros(size), np.zeros(size), np.zeros(size, dtype=bool))


@dataclass(slots=True)  # not frozen: made every step, and frozen fields cost 0.2 us each to set
class ControlOutput:
    """Everything the control law computed at one step, per robot."""

    force: FloatArray         # (B, 2) synthesized force F
    phi: FloatArray
    phi_held: np.ndarray      # bool: |F| below phi_hold_force, phi kept from before
    dphi: FloatArray
    ddphi: FloatArray
    e: FloatArray
    u: FloatArray
    tau: FloatArray
    f1: FloatArray            # commanded wheel forces after clipping
    f2: FloatArray
    saturated: np.ndarray     # bool: a wheel force was clipped


def synthesized_force(cfg: ControllerConfig, p: PerceptionBatch) -> FloatArray:
    """F_i = -grad U_i over perceived neighbours, the leader's target and obstacle projections.

    The target and obstacle edges go through one force computation (potential.grouped_force_scale);
    the target force is added to the leader's sum, the obstacle points' sum to all.
    """
    b = p.size
    r = p.state[:, X : Y + 1]
    edges = cfg.edges(p)
    own = r.take(p.nb_owner, axis=0)  # = r[p.nb_owner], three times faster for (B, 2)
    diff = np.subtract(p.nb_pos, own, out=own)
    F = accumulated_forces(p.nb_owner, diff, edges.d, edges.K, b)
    if not edges.extra:
        return F
    n_lead = edges.n_lead
    diff = np.empty((edges.n_extra, 2))
    if n_lead:
        np.subtract(cfg.derived.lead_target, r.take(cfg.derived.lead, axis=0), out=diff[:n_lead])
    if n_lead < edges.n_extra:
        np.subtract(p.ob_pos, r.take(p.ob_owner, axis=0), out=diff[n_lead:])
    f = diff * grouped_force_scale(diff, edges.extra)[:, None]
    if n_lead:
        F[cfg.derived.lead_rows] += f[:n_lead]
    if n_lead < edges.n_extra:  # without obstacle edges their sum is +0 everywhere, which changes no bit of F
        F += accumulate(p.ob_owner, f[n_lead:], b)
    return F


def estimate_heading(cfg: ControllerConfig, mem: ControllerState, force: FloatArray,
                     theta: FloatArray) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray, ControllerState]:
    """Desired heading phi and its derivatives, with gating of phi where |F| is near zero.

    Below ``phi_hold_force`` the angle of F is noise: phi is held (or set to the heading if
    no phi was known yet) and its derivatives are zero. dphi is a low-passed, clipped finite
    difference; ddphi a low-passed, clipped difference of dphi (or zero), both restarted
    whenever tracking restarts, so that jumps of phi do not become torque spikes.
    """
    phi, held, dphi, ddphi, _, mem = _heading(cfg, mem, force, theta)
    return phi, held, dphi, ddphi, mem


def _heading(cfg: ControllerConfig, mem: ControllerState, force: FloatArray, theta: FloatArray
             ) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray, FloatArray, ControllerState]:
    """:func:`estimate_heading` and the heading error ``e = wrap(theta - phi)`` (Eq. 14), wrapped with phi's step."""
    derived = cfg.derived
    held = norm(force) < cfg.phi_hold_force
    phi = np.arctan2(force[:, 1], force[:, 0])
    fallback = mem.phi.copy()
    np.copyto(fallback, theta, where=np.isnan(mem.phi))  # = np.where, without its wrapper (as below)
    np.copyto(phi, fallback, where=held)
    tracking = ~held
    continuing = tracking & mem.tracking
    turns = np.empty((2, len(phi)))  # both angles through one wrap_angle
    np.subtract(phi, fallback, out=turns[0])
    np.subtract(theta, phi, out=turns[1])
    turns = wrap_angle(turns)
    rate = turns[0] / derived.dt
    dphi = _low_pass(mem.dphi, rate, cfg.dphi_alpha, continuing)
    dphi = np.minimum(np.maximum(dphi, derived.neg_dphi_limit), cfg.dphi_limit)  # = np.clip, without its wrapper
    if cfg.use_ddphi:
        accel = (dphi - mem.dphi) / derived.dt
        ddphi = _low_pass(mem.ddphi, accel, cfg.ddphi_alpha, continuing)
        ddphi = np.minimum(np.maximum(ddphi, derived.neg_ddphi_limit), cfg.ddphi_limit)
    else:
        ddphi = np.zeros(len(dphi))
    return phi, held, dphi, ddphi, turns[1], ControllerState(phi, dphi, ddphi, tracking)


def _low_pass(last: FloatArray, x: FloatArray, alpha: FloatArray, continuing: np.ndarray) -> FloatArray:
    """``last + alpha (x - last)`` where ``continuing``, 0 elsewhere."""
    out = np.zeros(len(x))
    np.copyto(out, last + alpha * (x - last), where=continuing)
    return out


def control_step(cfg: ControllerConfig, mem: ControllerState,
                 p: PerceptionBatch) -> tuple[ControlOutput, ControllerState]:
    """One control step for a batch of robots: perception in, wheel forces out."""
    force = synthesized_force(cfg, p)
    state = p.state
    theta, v, omega = state[:, THETA], state[:, V], state[:, OMEGA]
    phi, held, dphi, ddphi, e, mem = _heading(cfg, mem, force, theta)
    u = force[:, 0] * np.cos(theta) + force[:, 1] * np.sin(theta) - cfg.k_v * v
    tau = cfg.inertia * (cfg.derived.neg_k_p * e - cfg.k_d * (omega - dphi) + ddphi)
    f1, f2, saturated = wheels.command_within(u, tau, cfg.derived.wheels, cfg.saturation)
    out = ControlOutput(force, phi, held, dphi, ddphi, e, u, tau, f1, f2, saturated)
    return out, mem
