import numpy as np
import pytest

from addon.solver.hierarchy import node_geometry
from addon.solver.hierarchy_clusters import build_cluster_tree, dual_edges
from addon.solver.hierarchy_subdivision import build_subdivision_tree, subdivide

from .meshes import ball, grid


def _check_tree(tree, n_leaves):
    assert tree.n_leaves == n_leaves
    np.testing.assert_array_equal(np.sort(tree.order), np.arange(n_leaves))
    assert tree.parent[tree.root] == -1 and np.sum(tree.parent < 0) == 1
    assert tree.leaf_lo[tree.root] == 0 and tree.leaf_hi[tree.root] == n_leaves
    internal = np.flatnonzero(~tree.is_leaf)
    for i in internal:
        kids = tree.children[tree.child_ptr[i] : tree.child_ptr[i + 1]]
        assert np.all(tree.parent[kids] == i)
        lo, hi = tree.leaf_lo[kids], tree.leaf_hi[kids]
        order = np.argsort(lo)
        # Children tile their parent's leaf range exactly.
        assert lo[order][0] == tree.leaf_lo[i] and hi[order][-1] == tree.leaf_hi[i]
        np.testing.assert_array_equal(lo[order][1:], hi[order][:-1])
    assert np.all(tree.leaf_hi[:n_leaves] - tree.leaf_lo[:n_leaves] == 1)
    assert np.all(tree.depth[tree.children] == tree.depth[tree.parent[tree.children]] + 1)


@pytest.mark.parametrize("mesh", ["ball", "grid", "pieces", "soup", "single"])
def test_cluster_tree_is_a_tree_over_every_face(mesh):
    rng = np.random.default_rng(0)
    if mesh == "ball":
        v, f = ball(3)
    elif mesh == "grid":
        v, f = grid(12)
    elif mesh == "pieces":  # three disconnected pieces
        v1, f1 = ball(2)
        v2, f2 = grid(4)
        v, f = np.concatenate([v1, v2 + 200.0, v2 - 300.0]), np.concatenate([f1, f2 + len(v1), f2 + len(v1) + len(v2)])
    elif mesh == "soup":  # no shared vertices at all
        v = rng.normal(size=(300, 3)) * 20.0
        f = np.arange(300).reshape(100, 3)
    else:
        v, f = np.eye(3), np.array([[0, 1, 2]])
    tree = build_cluster_tree(v, f)
    _check_tree(tree, len(f))


@pytest.mark.parametrize("mesh", ["ball", "grid"])
def test_cluster_tree_is_balanced(mesh):
    """Every level merges almost every cluster (a maximal matching): the
    depth stays near log2 F and no node gathers many children. A matching
    that stalls leaves clusters unmerged until they all fall into one flat
    root, and the links at the top of the tree then grow as its square."""
    v, f = ball(5) if mesh == "ball" else grid(48)
    tree = build_cluster_tree(v, f)
    _check_tree(tree, len(f))
    assert tree.depth.max() <= np.log2(len(f)) + 3
    assert np.diff(tree.child_ptr).max() <= 6


def test_face_groups_each_root_a_subtree():
    """Faces labelled by the coarse cell they lie in (as a subdivided mesh's
    faces by cage polygon, here in scrambled order, one group in two pieces)
    are clustered within their group first: every connected group is the
    leaf set of one node."""
    v, f = grid(12)
    centroid = v[f].mean(axis=1)
    cell = np.floor(centroid[:, :2] / (50.0 / 3)).astype(int)
    cells = cell[:, 0] * 3 + cell[:, 1]
    groups = np.where(cells == 8, 0, cells)  # two opposite corners share a label
    perm = np.random.default_rng(1).permutation(len(f))
    f, groups, cells = f[perm], groups[perm], cells[perm]
    tree = build_cluster_tree(v, f, groups)
    _check_tree(tree, len(f))
    # Every connected group (each corner piece of label 0 on its own) is one node's leaves.
    leaf_cell = cells[tree.order]
    for c in range(9):
        members = np.flatnonzero(leaf_cell == c)
        lo, hi = members.min(), members.max() + 1
        assert hi - lo == members.size  # contiguous in tree order
        assert np.any((tree.leaf_lo == lo) & (tree.leaf_hi == hi))
    for bad in (groups[:-1], groups + 0.5):
        with pytest.raises(ValueError, match="one integer label per face"):
            build_cluster_tree(v, f, bad)


def test_dual_edges_join_faces_sharing_an_edge():
    _, f = grid(2)
    pairs = dual_edges(f)
    shared = [len(set(f[a]) & set(f[b])) for a, b in pairs]
    assert all(s == 2 for s in shared)
    assert len(pairs) == 3 * len(f) // 2 - 4  # interior edges of a 2x2 grid of split squares


def test_node_geometry_sums_and_bounds():
    v, f = ball(3)
    tree = build_cluster_tree(v, f)
    tri = v[f]
    g = node_geometry(tree, tri)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose(g.area[tree.root], area.sum())
    np.testing.assert_allclose(g.centroid[tree.root], (area[:, None] * tri.mean(1)).sum(0) / area.sum(), atol=1e-9)
    # Every vertex of every node's triangles lies within its radius.
    for i in np.flatnonzero(~tree.is_leaf)[::7]:
        pts = tri[tree.order[tree.leaf_lo[i] : tree.leaf_hi[i]]].reshape(-1, 3)
        assert np.linalg.norm(pts - g.centroid[i], axis=1).max() <= g.radius[i] * (1 + 1e-12)
    # A closed sphere's normals cancel at the root; a leaf is flat.
    assert g.flatness[tree.root] < 1e-3
    np.testing.assert_allclose(g.flatness[: tree.n_leaves], 1.0)
    # The normal spread is the farthest leaf normal from each node's, by
    # brute force over the leaves; a leaf's is 0.
    assert np.all(g.normal_spread[: tree.n_leaves] == 0)
    unit = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    for i in np.flatnonzero(~tree.is_leaf)[::5]:
        mine = unit[tree.order[tree.leaf_lo[i] : tree.leaf_hi[i]]]
        np.testing.assert_allclose(g.normal_spread[i], np.linalg.norm(mine - g.normal[i], axis=1).max(), rtol=1e-9)


def test_normal_spread_sees_a_tiny_folded_face():
    """A tiny face folded back in a flat sheet leaves the flatness of the
    clusters above its nearest at about 1, but all their normal spreads near
    2."""
    v, f = grid(16, size=60.0)
    # On edge 0-1 of the sheet's rim, a point just inside, over the sheet.
    v = np.concatenate([v, [[0.1, 1.9, 0.05]]])
    f = np.concatenate([f, [[0, 1, len(v) - 1]]])
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    leaf = np.flatnonzero(tree.order == len(f) - 1)[0]
    node, above = leaf, []
    while tree.parent[node] >= 0:
        node = tree.parent[node]
        above.append(node)
    assert g.normal[leaf] @ g.normal[above[0]] < -0.85
    assert np.all(g.flatness[above[2:]] > 0.99) and np.all(g.normal_spread[above] > 1.9)


def test_second_moment_of_a_flat_square():
    """Uniform square of side s: variance s^2 / 12 along each side, 0 across."""
    v, f = grid(8, size=6.0)
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    np.testing.assert_allclose(g.second_moment[tree.root], [3.0, 3.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_butterfly_keeps_vertices_and_approaches_a_smooth_surface():
    v, f = ball(2, radius=1.0)
    sub = subdivide(f, len(v), 2)
    fine = sub.vertices(v)
    np.testing.assert_array_equal(fine[: len(v)], v)  # interpolating
    r = np.linalg.norm(fine, axis=1)
    mid = np.linalg.norm(0.5 * (v[f[:, 0]] + v[f[:, 1]]), axis=1).min()
    assert r.min() > mid  # new points leave the flat facets, towards the sphere
    assert np.abs(r - 1).max() < 0.02
    assert sub.fine_faces.shape == (len(f) * 16, 3)


def test_subdivision_tree_groups_four_children_under_each_face():
    v, f = ball(1)
    tree, _ = build_subdivision_tree(v, f, 2)
    _check_tree(tree, len(f) * 16)
    # The 16 descendants of input face 5 are one subtree.
    leaves = tree.order.argsort()[5 * 16 : 6 * 16]  # their leaf slots
    node = tree.parent[tree.parent[leaves]]
    assert np.unique(node).size == 1
    assert np.diff(tree.child_ptr)[tree.parent[leaves]].tolist() == [4] * 16
