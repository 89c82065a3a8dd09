"""Energy of a group: the translational Lyapunov function W_trans and the formation-link errors.

One implementation for a whole recorded series (``tools.logs.metrics``) and for a single step
(the recorder's live ``viz/lyapunov`` channel): every function takes positions of shape
(T, N, 2), T = 1 for one step. :class:`Lyapunov` prepares the scenario's constants once,
which is what a per-step caller wants; :func:`lyapunov` is the one-shot form.
"""

from __future__ import annotations

import numpy as np

from ..agent.potential import FloatArray, IntArray, edge_potentials
from ..bus.scenario import Scenario
from .sensing import obstacle_projections


def linked_pairs(sc: Scenario) -> tuple[IntArray, IntArray]:
    """Pairs i < j joined in the formation (K_ij > 0), sorted; a lattice's without an N x N array."""
    links = sc.lattice_links()
    if links is not None:
        return links.pairs()
    K = sc.gain_matrix()
    i, j = np.triu_indices(sc.n, 1)
    keep = K[i, j] > 0
    return i[keep], j[keep]


def link_errors(positions: FloatArray, i: IntArray, j: IntArray, d: FloatArray) -> FloatArray:
    """(T, P): |q_ij| = | |r_j - r_i| - d_ij | of the pairs (i, j) with desired distances d (P,)."""
    dist = np.hypot(*(positions[:, j] - positions[:, i]).transpose(2, 0, 1))
    return np.abs(dist - d)


class Lyapunov:
    """W_trans of one scenario: potentials of the pairs in sensing range, target and visible obstacles, plus kinetic energy."""

    def __init__(self, sc: Scenario) -> None:
        n = sc.n
        self.radius = sc.sensing.radius
        links = sc.lattice_links()
        if links is None:
            self.i, self.j = np.triu_indices(n, 1)
            self.K = sc.gain_matrix()[self.i, self.j]
            self.d = sc.distance_matrix()[self.i, self.j]
        else:  # only linked pairs carry potential (K_ij = 0 elsewhere): O(links), not O(N^2)
            self.i, self.j = links.pairs()
            self.d, self.K = links.pair_terms(self.i, self.j)
        lead = sc.leader_index
        self.leader = lead if sc.target is not None else None
        self.goal = np.asarray(sc.target.position, dtype=float) if sc.target is not None else None
        self.K_target = sc.gains.K_target
        self.centers = np.array([o.center for o in sc.obstacles], dtype=float).reshape(-1, 2)
        self.radii = np.array([o.radius for o in sc.obstacles], dtype=float)
        self.d_safe = sc.gains.d_safe
        self.K_obstacle = sc.gains.K_obstacle
        self.mass = sc.robot_param("mass")

    def __call__(self, positions: FloatArray, v: FloatArray) -> FloatArray:
        """W_trans at every step of positions (T, N, 2) and speeds (T, N), shape (T,)."""
        T, n = v.shape
        pos = positions
        i, j = self.i, self.j
        diff = (pos[:, j] - pos[:, i]).reshape(-1, 2)
        in_range = (np.hypot(diff[:, 0], diff[:, 1]) <= self.radius).reshape(T, -1)
        V = edge_potentials(diff, np.tile(self.d, T), np.tile(self.K, T)).reshape(T, -1)
        W = np.where(in_range, V, 0.0).sum(axis=1)
        if self.leader is not None:
            W += edge_potentials(self.goal - pos[:, self.leader], np.zeros(T), np.full(T, self.K_target))
        m = len(self.radii)
        if m:
            flat = pos.reshape(-1, 2)
            proj, gap = obstacle_projections(flat, self.centers, self.radii)
            rel = (proj - flat[:, None, :]).reshape(-1, 2)
            Vo = edge_potentials(rel, np.full(len(rel), self.d_safe), np.full(len(rel), self.K_obstacle),
                                 one_sided=True).reshape(-1, m)
            W += np.where(gap <= self.radius, Vo, 0.0).sum(axis=1).reshape(T, n).sum(axis=1)
        W += 0.5 * (self.mass[None, :] * v**2).sum(axis=1)
        return W


def lyapunov(sc: Scenario, positions: FloatArray, v: FloatArray) -> FloatArray:
    """W_trans(t) for positions (T, N, 2) and speeds (T, N): one value per step, shape (T,)."""
    return Lyapunov(sc)(positions, v)
