"""Rigid bodies of a deformation (``addon.solver.rigid``): found where a part
of the mesh moved as one rigid body and nowhere else, and their bound on
the staleness of the links within them at least what the per-link test
gives."""

import numpy as np
import pytest

import addon.solver.links as lk
from addon.solver import Material, SubsurfaceSolver, compiled, rigid
from addon.solver.hierarchy import node_geometry
from addon.solver.hierarchy_clusters import build_cluster_tree

from .meshes import ball, sun

MARBLE = Material.preset("marble")


def _turn(axis, angle):
    """Rotation (3, 3) by ``angle`` radians about coordinate ``axis``."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _four_balls(noise=0.0, t=1.0):
    """Four balls 10 mm in radius in a row: the first stays, the second and
    the fourth turn and shift as rigid bodies (differently), the third
    stretches, each by ``t`` of its full motion. Returns vertices before and
    after, faces, each vertex's ball, and the two rotations; ``noise`` (mm)
    jitters the second ball after its motion."""
    v0, f0 = ball(3, radius=10.0)
    centres = np.array([[0.0, 0.0, 0.0], [24.0, 0.0, 0.0], [48.0, 0.0, 0.0], [72.0, 0.0, 0.0]])
    v = np.concatenate([v0 + c for c in centres])
    f = np.concatenate([f0 + i * len(v0) for i in range(4)])
    which = np.repeat(np.arange(4), len(v0))
    R1, R3 = _turn(2, 0.6 * t), _turn(0, -0.4 * t)
    w = v.copy()
    w[which == 1] = v0 @ R1.T + centres[1] + np.multiply(t, [3.0, 1.0, -2.0])
    w[which == 1] += np.random.default_rng(3).normal(scale=noise, size=(len(v0), 3))
    w[which == 2] = v0 * [1.0, 1.0, 1.0 + 0.05 * t] + centres[2]
    w[which == 3] = v0 @ R3.T + centres[3] + np.multiply(t, [0.0, -2.0, 1.0])
    return v, w, f, which, (R1, R3)


def _inputs(tree, v, f):
    """Corners (9, L) float32 and node components (7, n) float32 of ``v``."""
    corners = np.ascontiguousarray(v[f][tree.order].reshape(-1, 9).T, dtype=np.float32)
    return corners, lk.components(node_geometry(tree, v[f]), np.float32)


@pytest.mark.parametrize("kernels", [True, False])
def test_bodies_are_the_parts_that_moved_rigidly(monkeypatch, kernels):
    """The two balls that turned are one body each, with their rotations,
    and slack at float32 rounding; the ball that stayed (which needs no
    body) and the one that stretched are in none, and no body holds leaves
    of two balls."""
    if kernels and not compiled.ENABLED:
        pytest.skip("numba is not importable here: the numpy code is tested by the other case")
    monkeypatch.setattr(compiled, "ENABLED", kernels)
    v, w, f, which, rotations = _four_balls()
    tree = build_cluster_tree(v, f)
    (P0, N0), (P1, N1) = _inputs(tree, v, f), _inputs(tree, w, f)
    label, slack, rotation = rigid.bodies(tree, P0, P1, N0, N1, 1e-3, 6e-4)
    ball_of_leaf = which[f[tree.order, 0]]
    leaf_label = label[: tree.n_leaves]
    assert np.all(leaf_label[(ball_of_leaf == 0) | (ball_of_leaf == 2)] == -1)
    bodies = []
    for b, R in zip((1, 3), rotations, strict=True):
        mine = leaf_label[ball_of_leaf == b]
        assert np.all(mine == mine[0]) and mine[0] >= 0
        bodies.append(mine[0])
        np.testing.assert_allclose(rotation[mine[0]], R, atol=1e-6)
    assert bodies[0] != bodies[1] and slack.shape == (2, 2)
    assert np.all(slack[:, 0] < 1e-4) and np.all(slack[:, 1] < 1e-5), slack
    for node in np.flatnonzero(label >= 0):
        balls = np.unique(ball_of_leaf[tree.leaf_lo[node] : tree.leaf_hi[node]])
        assert balls.size == 1 and label[node] == bodies[(balls[0] - 1) // 2]


def test_the_bound_is_at_least_the_per_link_test():
    """Links within a body that moved rigidly but for a 1e-4 mm jitter: the
    body's bound (``rigid.rigid_bound``) is at least what the per-link test
    (``links.relative_staleness``) gives each of them, near links included."""
    v, w, f, _, _ = _four_balls(noise=1e-4)
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    s.update_geometry(w)
    history, links = s._history, s._links[0]
    body, slack, _ = history.bodies(s.tree, s.geom, s._corners(), [0], 1e-3, 6e-4)
    one = ~links.dead & (body[links.recv] >= 0) & (body[links.recv] == body[links.emit]) & (links.epoch == 0)
    k = np.flatnonzero(one)
    near = k >= links.bounds[4]
    assert k.size > 1000 and 100 < near.sum() < k.size
    r, e = links.recv[k], links.emit[k]
    exact = lk.relative_staleness(s.geom, s._corners(), history, r, e, links.epoch[k], MARBLE, near)
    d = np.linalg.norm(s.geom.centroid[r] - s.geom.centroid[e], axis=1)
    bound = rigid.rigid_bound(slack[body[r]], d, s.geom.radius[r], s.geom.radius[e], MARBLE, near)
    assert slack.shape[0] == 2 and slack[:, 0].max() > 1e-4
    assert exact.max() > 1e-4  # the jitter shows in the per-link test
    # The per-link test's arithmetic is single precision here (1e-7 off).
    assert np.all(bound >= exact - 1e-6), (bound - exact).min()


def test_the_bound_of_a_whole_body_is_at_least_each_links():
    """``rigid.body_bound`` is at least ``rigid.rigid_bound`` for any far
    or near link a body can hold (distance and radii up to twice the
    extent), and for a body with the slack of a Suzanne pose's (normals off
    by 5e-5) the far links' is within half the staleness limit (0.02) of
    the Blender default's tolerance."""
    rng = np.random.default_rng(7)
    extent = 50.0
    slack = np.c_[10.0 ** rng.uniform(-7, -2, 40), 10.0 ** rng.uniform(-8, -3, 40)]
    whole = rigid.body_bound(slack, extent, MARBLE)
    assert whole.shape == (40, 2) and np.all(whole[:, 1] >= whole[:, 0])
    k = 20000
    g = rng.integers(0, 40, k)
    # Distances from 0 to the mesh's span, half of them below a mean free path.
    d = np.where(rng.random(k) < 0.5, rng.uniform(0, 0.5, k), rng.uniform(0, 2 * extent, k))
    radius_r, radius_e = rng.uniform(0, 2 * extent, (2, k)) * rng.choice([1e-3, 1.0], (2, k))
    for near in (0, 1):
        bound = rigid.rigid_bound(slack[g], d, radius_r, radius_e, MARBLE, np.full(k, near == 1))
        assert np.all(whole[g, near] >= bound), (bound - whole[g, near]).max()
        close = np.argmax(bound / whole[g, near])
        assert bound[close] > 0.3 * whole[g[close], near]  # not looser than it must be by much
    assert rigid.body_bound(np.array([[1.3e-5, 5e-5]]), 55.0, MARBLE)[0, 0] < 0.5 * 0.02


@pytest.mark.parametrize("kernels", [True, False])
def test_no_bodies_where_nothing_moved_rigidly(monkeypatch, kernels):
    """A mesh that stays or stretches everywhere has no bodies."""
    if kernels and not compiled.ENABLED:
        pytest.skip("numba is not importable here: the numpy code is tested by the other case")
    monkeypatch.setattr(compiled, "ENABLED", kernels)
    v, f = ball(3, radius=10.0)
    tree = build_cluster_tree(v, f)
    for w in (v, v * [1.0, 1.0, 1.05]):
        (P0, N0), (P1, N1) = _inputs(tree, v, f), _inputs(tree, w, f)
        label, slack, rotation = rigid.bodies(tree, P0, P1, N0, N1, 1e-3, 6e-4)
        assert np.all(label == -1) and slack.shape == (0, 2) and rotation.shape == (0, 3, 3)


@pytest.mark.parametrize("kernels", [True, False])
def test_bodies_are_looked_for_while_they_pay(monkeypatch, kernels):
    """Poses that turn two balls whole search for bodies at every move (the
    bodies decide more links than the search costs); poses that only
    stretch a ball search once, find none, and skip the next moves
    (``_BODY_RETRY``)."""
    if kernels and not compiled.ENABLED:
        pytest.skip("numba is not importable here: the numpy code is tested by the other case")
    monkeypatch.setattr(compiled, "ENABLED", kernels)
    searched = []
    real = lk.History.bodies

    def bodies(self, tree, geom, corners, rows, delta, turn):
        searched.append(len(rows))
        return real(self, tree, geom, corners, rows, delta, turn)

    monkeypatch.setattr(lk.History, "bodies", bodies)
    v, _, f, which, _ = _four_balls()
    turned = [_four_balls(t=t)[1] for t in (0.25, 0.5, 0.75, 1.0)]
    stretched = [np.where((which == 2)[:, None], p, v) for p in turned]
    E = sun(v, f)
    for poses, expect in ((turned, [1, 1, 1, 1]), (stretched, [1, 0, 0, 0])):
        searched.clear()
        s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
        s.face_radiosity(E)
        for p in poses:
            s.update_geometry(p)
            s.face_radiosity(E)
        assert [min(k, 1) for k in searched] == expect, searched
