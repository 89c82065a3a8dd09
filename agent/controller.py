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
from .potential import FloatArray, IntArray, accumulated_forces, edge_forces, norm
from . import wheels


def wrap_angle(a: FloatArray) -> FloatArray:
    """Wrap angles into (-pi, pi]."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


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
    # and the same for the last candidate list of an EdgeSubset.
    _last: list = field(default_factory=lambda: [None, None], repr=False, compare=False)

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


@dataclass(frozen=True, slots=True)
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


@dataclass(frozen=True, slots=True)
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
    """F_i = -grad U_i over perceived neighbours, the leader's target and obstacle projections."""
    b = p.size
    r = p.state[:, X : Y + 1]
    own = np.take(r, p.nb_owner, axis=0)  # = r[p.nb_owner], three times faster for (B, 2)
    diff = np.subtract(p.nb_pos, own, out=own)
    F = accumulated_forces(p.nb_owner, diff, *cfg.neighbour_terms(p.nb_owner, p.nb_robot, p.nb_subset), b)
    lead = np.flatnonzero(cfg.K_target)  # the others' target force is +-0, which changes no bit of F
    if len(lead):
        F[lead] += edge_forces(cfg.target[lead] - r[lead], np.zeros(len(lead)), cfg.K_target[lead])
    if len(p.ob_owner):  # without obstacle edges their sum is +0 everywhere, which changes no bit of F
        ob = p.ob_owner
        F += accumulated_forces(ob, p.ob_pos - r[ob], cfg.d_safe[ob], cfg.K_obstacle[ob], b, one_sided=True)
    return F


def estimate_heading(cfg: ControllerConfig, mem: ControllerState, force: FloatArray,
                     theta: FloatArray) -> tuple[FloatArray, np.ndarray, FloatArray, FloatArray, ControllerState]:
    """Desired heading phi and its derivatives, with gating of phi where |F| is near zero.

    Below ``phi_hold_force`` the angle of F is noise: phi is held (or set to the heading if
    no phi was known yet) and its derivatives are zero. dphi is a low-passed, clipped finite
    difference; ddphi a low-passed, clipped difference of dphi (or zero), both restarted
    whenever tracking restarts, so that jumps of phi do not become torque spikes.
    """
    held = norm(force) < cfg.phi_hold_force
    raw = np.arctan2(force[:, 1], force[:, 0])
    fallback = np.where(np.isnan(mem.phi), theta, mem.phi)
    phi = np.where(held, fallback, raw)
    tracking = ~held
    continuing = tracking & mem.tracking
    rate = wrap_angle(phi - fallback) / cfg.dt
    dphi = np.where(continuing, mem.dphi + cfg.dphi_alpha * (rate - mem.dphi), 0.0)
    dphi = np.minimum(np.maximum(dphi, -cfg.dphi_limit), cfg.dphi_limit)  # = np.clip, without its wrapper
    if cfg.use_ddphi:
        accel = (dphi - mem.dphi) / cfg.dt
        ddphi = np.where(continuing, mem.ddphi + cfg.ddphi_alpha * (accel - mem.ddphi), 0.0)
        ddphi = np.minimum(np.maximum(ddphi, -cfg.ddphi_limit), cfg.ddphi_limit)
    else:
        ddphi = np.zeros_like(dphi)
    return phi, held, dphi, ddphi, ControllerState(phi, dphi, ddphi, tracking)


def control_step(cfg: ControllerConfig, mem: ControllerState,
                 p: PerceptionBatch) -> tuple[ControlOutput, ControllerState]:
    """One control step for a batch of robots: perception in, wheel forces out."""
    force = synthesized_force(cfg, p)
    theta, v, omega = p.state[:, THETA], p.state[:, V], p.state[:, OMEGA]
    phi, held, dphi, ddphi, mem = estimate_heading(cfg, mem, force, theta)
    e = wrap_angle(theta - phi)
    u = force[:, 0] * np.cos(theta) + force[:, 1] * np.sin(theta) - cfg.k_v * v
    tau = cfg.inertia * (-cfg.k_p * e - cfg.k_d * (omega - dphi) + ddphi)
    f1, f2, saturated = wheels.command(u, tau, cfg.wheel_base, cfg.force_limit, cfg.saturation)
    out = ControlOutput(force, phi, held, dphi, ddphi, e, u, tau, f1, f2, saturated)
    return out, mem
