"""The cluster tree over a triangle mesh, as flat arrays, and the node geometry
recomputed bottom-up after every deformation (section 5.1).

Nodes are numbered leaves first: leaf i is triangle ``order[i]``, and every
node covers the contiguous range ``[leaf_lo, leaf_hi)`` of leaves, so sums over
a node's leaves are differences of prefix sums.
"""

from dataclasses import dataclass, field

import numpy as np

from . import compiled
from .mesh import DEGENERATE_AREA


@dataclass(frozen=True)
class Tree:
    """A rooted tree over L leaf triangles (struct of arrays, built once per topology).

    Attributes
    ----------
    order : (L,) int64
        Triangle index of each leaf, in tree order.
    parent : (n,) int64
        Parent node, -1 for the root.
    child_ptr : (n + 1,) int64
        Children of node i are ``children[child_ptr[i]:child_ptr[i + 1]]``.
    children : (n - 1,) int64
    leaf_lo, leaf_hi : (n,) int64
        Leaves covered by each node.
    depth : (n,) int64
        Root at 0.
    root : int
    """

    order: np.ndarray
    parent: np.ndarray
    child_ptr: np.ndarray
    children: np.ndarray
    leaf_lo: np.ndarray
    leaf_hi: np.ndarray
    depth: np.ndarray
    root: int

    @property
    def n_leaves(self):
        return self.order.shape[0]

    @property
    def n_nodes(self):
        return self.parent.shape[0]

    @property
    def is_leaf(self):
        return self.child_ptr[1:] == self.child_ptr[:-1]


def tree_from_parents(parent_of, n_leaves):
    """Build a ``Tree`` from a parent array over nodes whose first ``n_leaves``
    entries are the leaf triangles (in triangle order) and whose last entry is
    the root (parent -1); internal nodes must come after their children.

    Returns the tree with nodes renumbered leaves-first in tree order, and the
    new index of every old node (n,).
    """
    parent_of = np.asarray(parent_of, dtype=np.int64)
    n = parent_of.shape[0]
    roots = np.flatnonzero(parent_of < 0)
    if roots.shape[0] != 1:
        raise ValueError(f"a tree has one root, got {roots.shape[0]}")
    # Leaf counts bottom-up, one depth at a time.
    count = np.zeros(n, dtype=np.int64)
    count[:n_leaves] = 1
    for_parents = np.flatnonzero(parent_of >= 0)
    depth = _depths(parent_of)
    for d in range(depth.max(), 0, -1):
        nodes = for_parents[depth[for_parents] == d]
        np.add.at(count, parent_of[nodes], count[nodes])
    # Leaf ranges top-down: children of a node split its range in index order.
    lo = np.zeros(n, dtype=np.int64)
    for d in range(1, depth.max() + 1):
        nodes = np.flatnonzero(depth == d)
        nodes = nodes[np.lexsort((nodes, parent_of[nodes]))]
        par = parent_of[nodes]
        csum = np.cumsum(count[nodes])
        first = np.searchsorted(par, par)  # first sibling's position
        before = csum - count[nodes] - np.where(first > 0, csum[first - 1], 0)
        lo[nodes] = lo[par] + before
    hi = lo + count
    # Renumber: leaves by their position, internal nodes after, by (depth desc, lo).
    new = np.empty(n, dtype=np.int64)
    new[:n_leaves] = lo[:n_leaves]
    internal = np.arange(n_leaves, n)
    internal = internal[np.lexsort((lo[internal], -depth[internal]))]
    new[internal] = n_leaves + np.arange(internal.shape[0])
    parent = np.full(n, -1, dtype=np.int64)
    has = parent_of >= 0
    parent[new[has]] = new[parent_of[has]]
    leaf_lo = np.empty(n, dtype=np.int64)
    leaf_hi = np.empty(n, dtype=np.int64)
    leaf_lo[new], leaf_hi[new] = lo, hi
    dep = np.empty(n, dtype=np.int64)
    dep[new] = depth
    order = np.empty(n_leaves, dtype=np.int64)
    order[lo[:n_leaves]] = np.arange(n_leaves)
    kids = np.flatnonzero(parent >= 0)
    kids = kids[np.lexsort((leaf_lo[kids], parent[kids]))]
    child_ptr = np.zeros(n + 1, dtype=np.int64)
    np.add.at(child_ptr, parent[kids] + 1, 1)
    child_ptr = np.cumsum(child_ptr)
    tree = Tree(order, parent, child_ptr, kids, leaf_lo, leaf_hi, dep, int(new[roots[0]]))
    return tree, new


def _depths(parent_of):
    """Depth of every node (root 0) by pointer jumping: ``dist`` is the depth
    difference to ``anc``, which doubles its reach each round."""
    n = parent_of.shape[0]
    anc = np.where(parent_of >= 0, parent_of, np.arange(n))
    dist = (parent_of >= 0).astype(np.int64)
    while not np.array_equal(anc[anc], anc):
        dist = dist + dist[anc]
        anc = anc[anc]
    return dist


def _node_leaf_pairs(tree):
    """(node, leaf) index pairs, every internal node with every leaf it covers
    (cached on the tree: topology only)."""
    cache = tree.__dict__.get("_pairs")
    if cache is None:
        internal = np.flatnonzero(~tree.is_leaf)
        counts = tree.leaf_hi[internal] - tree.leaf_lo[internal]
        node = np.repeat(internal, counts)
        leaf = (
            np.arange(node.size)
            - np.repeat(np.cumsum(counts) - counts, counts)
            + np.repeat(tree.leaf_lo[internal], counts)
        )
        cache = (node, leaf)
        object.__setattr__(tree, "_pairs", cache)
    return cache


@dataclass
class NodeGeometry:
    """Geometry of every node for the current vertex positions (mm).

    Attributes
    ----------
    area : (n,) float64
        Total area of the node's triangles.
    centroid : (n, 3) float64
        Area-weighted centroid.
    normal : (n, 3) float64
        Unit average normal (zero where the normals cancel).
    flatness : (n,) float64
        Projected-area ratio A'/A = |sum a n| / sum a, 1 for a flat node.
    radius : (n,) float64
        Radius of a sphere about ``centroid`` containing the node's triangles.
    second_moment : (n, 6) float64
        Area-weighted covariance of the node's surface about its centroid
        (xx, yy, zz, xy, xz, yz), mm^2.
    normal_spread : (n,) float64
        Largest ``|n_l - normal|`` over the unit normals n_l of the node's
        leaves (those with an area): how far the push-down's normal term
        reaches for any one of them. 0 for a leaf. A tiny face folded back
        in a flat cluster barely moves ``flatness``, but this sees it.
    """

    area: np.ndarray
    centroid: np.ndarray
    normal: np.ndarray
    flatness: np.ndarray
    radius: np.ndarray
    second_moment: np.ndarray
    normal_spread: np.ndarray
    _components: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def components(self, dtype=np.float64):
        """Centroid, normal and radius as (7, n) rows of ``dtype``, one
        component per row: what the incremental bookkeeping reads of each
        node, several times an update (made once per geometry and type)."""
        key = np.dtype(dtype).str
        if key not in self._components:
            if compiled.ENABLED:
                rows = np.empty((7, self.radius.shape[0]), dtype)
                args = (self.centroid, self.normal, self.radius, rows)
                compiled.parallel_map(lambda lo, hi: compiled.component_rows(*args, lo, hi), rows.shape[1])
            else:
                rows = np.concatenate([self.centroid.T, self.normal.T, self.radius[None]]).astype(dtype, copy=False)
            self._components[key] = rows
        return self._components[key]

    def far_table(self):
        """What a far link reads of each node, one 64-byte row on a 64-byte
        boundary (one cache line; five arrays took five): as (n, 8) float64,
        the centroid in columns 0-2; as (n, 16) float32 (the same memory),
        the normal in 6-8, the area in 9 and the second moment in 10-15
        (made once per geometry)."""
        if "far" not in self._components:
            n = self.area.shape[0]
            buf = np.zeros(n * 8 + 8)
            skip = (-buf.ctypes.data % 64) // 8
            t64 = buf[skip : skip + n * 8].reshape(n, 8)
            t32 = t64.view(np.float32)
            if compiled.ENABLED:
                args = (self.centroid, self.normal, self.area, self.second_moment, t64, t32)
                compiled.parallel_map(lambda lo, hi: compiled.far_rows(*args, lo, hi), n)
            else:
                t64[:, :3] = self.centroid
                t32[:, 6:9], t32[:, 9], t32[:, 10:] = self.normal, self.area, self.second_moment
            self._components["far"] = t64, t32
        return self._components["far"]


def node_geometry(tree, triangles):
    """Bottom-up node geometry from leaf triangles (L, 3, 3) in triangle order
    (mm), vectorised: prefix sums over the tree order for the sums, and one
    pass per depth for the radii.

    Returns
    -------
    NodeGeometry
    """
    tri = np.take(triangles, tree.order, axis=0)
    if compiled.ENABLED:
        return _compiled_geometry(tree, np.ascontiguousarray(tri, dtype=np.float64))
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a = 0.5 * np.linalg.norm(cross, axis=1)
    c = tri.mean(axis=1)
    d = tri - c[:, None, :]
    # Second moment of a uniform triangle about its centroid: sum_i d_i d_i^T / 12.
    m_leaf = (
        np.stack(
            [
                (d[..., 0] ** 2).sum(1),
                (d[..., 1] ** 2).sum(1),
                (d[..., 2] ** 2).sum(1),
                (d[..., 0] * d[..., 1]).sum(1),
                (d[..., 0] * d[..., 2]).sum(1),
                (d[..., 1] * d[..., 2]).sum(1),
            ],
            axis=1,
        )
        / 12.0
    )
    cc = np.stack(
        [c[:, 0] ** 2, c[:, 1] ** 2, c[:, 2] ** 2, c[:, 0] * c[:, 1], c[:, 0] * c[:, 2], c[:, 1] * c[:, 2]], axis=1
    )
    lo, hi = tree.leaf_lo, tree.leaf_hi

    def node_sum(values):
        cum = np.concatenate([np.zeros((1,) + values.shape[1:]), np.cumsum(values, axis=0)])
        return cum[hi] - cum[lo]

    area = node_sum(a)
    safe = np.where(area > 0, area, 1.0)
    centroid = node_sum(a[:, None] * c) / safe[:, None]
    # Nodes of zero area (degenerate leaves) sit at their vertices' mean.
    zero = area <= 0
    if zero.any():
        centroid[zero] = node_sum(c)[zero] / (hi - lo)[zero, None]
    nsum = node_sum(cross * 0.5)
    nlen = np.linalg.norm(nsum, axis=1)
    normal = np.divide(nsum, nlen[:, None], out=np.zeros_like(nsum), where=nlen[:, None] > 0)
    flatness = np.where(area > 0, nlen / safe, 0.0)
    s2 = node_sum(a[:, None] * (m_leaf + cc)) / safe[:, None]
    cn = np.stack(
        [
            centroid[:, 0] ** 2,
            centroid[:, 1] ** 2,
            centroid[:, 2] ** 2,
            centroid[:, 0] * centroid[:, 1],
            centroid[:, 0] * centroid[:, 2],
            centroid[:, 1] * centroid[:, 2],
        ],
        axis=1,
    )
    second = np.where(area[:, None] > 0, s2 - cn, 0.0)
    # Radii: the farthest leaf vertex from each node's centroid, over the
    # (node, leaf) pairs of the tree (L x depth of them): tight bounds, where
    # bottom-up sums of child radii grow loose with every level.
    L = tree.n_leaves
    leaf_r = np.sqrt(np.max(np.sum((tri - c[:, None, :]) ** 2, axis=2), axis=1))
    node, leaf = _node_leaf_pairs(tree)
    reach = np.linalg.norm(c[leaf] - centroid[node], axis=1) + leaf_r[leaf]
    radius = np.zeros(tree.n_nodes)
    starts = np.flatnonzero(np.r_[True, node[1:] != node[:-1]])
    radius[node[starts]] = np.maximum.reduceat(reach, starts)
    radius[:L] = np.sqrt(np.max(np.sum((tri - centroid[:L, None, :]) ** 2, axis=2), axis=1))
    # Slivers' normals mean nothing (mesh.DEGENERATE_AREA).
    sized = area[:L] > DEGENERATE_AREA * leaf_r**2
    turned = np.where(sized[leaf, None], normal[leaf] - normal[node], 0.0)
    spread = np.zeros(tree.n_nodes)
    spread[node[starts]] = np.maximum.reduceat(np.linalg.norm(turned, axis=1), starts)
    return NodeGeometry(area, centroid, normal, flatness, radius, second, spread)


def _compiled_geometry(tree, tri):
    """``node_geometry`` by the compiled kernels: leaf sums, summed up the
    tree, then each node's geometry (nodes shared between threads)."""
    n, L = tree.n_nodes, tree.n_leaves
    sums, leaf = np.empty((n, 16)), np.empty((8, L))
    compiled.parallel_map(lambda lo, hi: compiled.leaf_sums(tri, DEGENERATE_AREA, lo, hi, sums, leaf), L)
    compiled.sum_up(sums, tree.child_ptr, tree.children, L)
    geom = NodeGeometry(*(np.empty(shape) for shape in (n, (n, 3), (n, 3), n, n, (n, 6), n)))
    out = (geom.area, geom.centroid, geom.normal, geom.flatness, geom.radius, geom.second_moment, geom.normal_spread)
    args = (sums, leaf, tree.leaf_lo, tree.leaf_hi)
    compiled.parallel_map(lambda lo, hi: compiled.node_geometry(*args, lo, hi, *out), n, 1 << 11)
    return geom
