"""Range-limited sensing is symmetric, identical for both neighbour searches; contacts are found."""

from __future__ import annotations

import numpy as np
import pytest

from formation.plant import contacts, sensing


@pytest.mark.parametrize("n", [5, 40, 300])
def test_sensing_is_symmetric_and_within_range(n: int) -> None:
    rng = np.random.default_rng(n)
    pos = rng.uniform(0, 10, size=(n, 2))
    i, j = sensing.close_pairs(pos, 2.5)
    pairs = set(zip(i.tolist(), j.tolist()))
    assert pairs == {(b, a) for a, b in pairs}
    dist = np.hypot(*(pos[:, None] - pos[None]).transpose(2, 0, 1))
    expected = {(a, b) for a in range(n) for b in range(n) if a != b and dist[a, b] <= 2.5}
    assert pairs == expected
    assert list(zip(i.tolist(), j.tolist())) == sorted(pairs)


def test_kdtree_and_dense_search_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    pos = np.random.default_rng(3).uniform(0, 20, size=(500, 2))
    tree = sensing.close_pairs(pos, 1.7)
    monkeypatch.setattr(sensing, "DENSE_LIMIT", 10_000)
    dense = sensing.close_pairs(pos, 1.7)
    assert np.array_equal(tree[0], dense[0]) and np.array_equal(tree[1], dense[1])


def test_obstacle_projection_lies_on_surface_and_respects_range() -> None:
    state = np.zeros((3, 5))
    state[:, :2] = [[3.0, 0.0], [0.0, 8.0], [0.0, -1.5]]
    centers, radii = np.array([[0.0, 0.0]]), np.array([1.0])
    p = sensing.sense(state, 5.0, centers, radii)
    assert p.ob_owner.tolist() == [0, 2]  # robot 1 at 8 m from the obstacle centre is 7 m from its surface
    assert np.allclose(p.ob_pos, [[1.0, 0.0], [0.0, -1.0]])
    assert np.allclose(np.hypot(*p.ob_pos.T), 1.0)


def test_contacts_detect_overlaps() -> None:
    pos = np.array([[0.0, 0.0], [0.15, 0.0], [5.0, 5.0], [2.0, 0.0]])
    radius = np.full(4, 0.1)
    c = contacts.detect(pos, radius, np.array([[2.0, 1.0]]), np.array([0.95]))
    assert c.robot_pairs.tolist() == [[0, 1]]
    assert np.allclose(c.robot_depth, [0.05])
    assert c.obstacle_pairs.tolist() == [[3, 0]]
    assert np.allclose(c.obstacle_depth, [0.05])
    assert c.count == 2
