"""Subdivision hierarchy (section 5.1.2): the input mesh is the coarse level
and 4-to-1 splits with the interpolating butterfly rule build finer levels
below it, so finer triangles lie on the surface their coarser ones span. Each
level is a sparse prolongation (rows, cols, weights) from the previous level's
vertices, built once per topology: a deformation costs one sparse product per
level.
"""

from dataclasses import dataclass

import numpy as np

from .hierarchy import tree_from_parents
from .hierarchy_clusters import build_cluster_tree


@dataclass(frozen=True)
class Prolongation:
    """New vertex positions as weighted sums of old ones: ``P @ V``.

    Attributes
    ----------
    rows, cols : (k,) int64
    weights : (k,) float64
    n_rows : int
    """

    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    n_rows: int

    def apply(self, V):
        """(n_old, 3) -> (n_rows, 3)."""
        return np.stack(
            [np.bincount(self.rows, weights=self.weights * V[self.cols, j], minlength=self.n_rows) for j in range(3)],
            axis=1,
        )


def _edges(faces):
    """Unique edges (E, 2) and, per face, the index of its edges (F, 3):
    edge j of face f joins corners j and j + 1."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(e, axis=1)
    uniq, inv = np.unique(key, axis=0, return_inverse=True)
    F = faces.shape[0]
    return uniq, inv.reshape(3, F).T


def butterfly_level(faces, n_vertices):
    """One 4-to-1 split with the butterfly rule (Dyn, Levin, Gregory 1990, as
    used by the paper): a new vertex on edge (a, b) with opposite vertices c, d
    and wing vertices e, f, g, h is ``1/2 (a + b) + 1/8 (c + d) - 1/16 (e + f
    + g + h)``; where the stencil is incomplete (boundaries, non-manifold or
    missing wings) it falls back to the edge midpoint, which keeps it
    interpolating everywhere.

    Returns
    -------
    fine_faces : (4F, 3) int64
        Children of coarse face f are rows 4f .. 4f + 3 (the middle one last).
    prolongation : Prolongation
        Old vertices are kept (first ``n_vertices`` rows); edge vertices follow.
    """
    F = faces.shape[0]
    edges, face_edges = _edges(faces)
    E = edges.shape[0]
    # For each edge, the faces on it and their opposite corners.
    owner = np.repeat(np.arange(F), 3)
    slot = np.tile(np.arange(3), F)
    eid = face_edges.ravel()
    opposite = faces[owner, (slot + 2) % 3]
    order = np.argsort(eid, kind="stable")
    eid_s, owner_s, opp_s = eid[order], owner[order], opposite[order]
    count = np.bincount(eid_s, minlength=E)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    manifold = count == 2
    c = np.where(manifold, opp_s[first], -1)
    d = np.where(manifold, opp_s[np.minimum(first + 1, eid_s.size - 1)], -1)
    f1 = np.where(manifold, owner_s[first], -1)
    f2 = np.where(manifold, owner_s[np.minimum(first + 1, eid_s.size - 1)], -1)
    # Wings: across the other two edges of each adjacent face, the vertex
    # opposite in the neighbouring face.
    edge_faces = np.full((E, 2), -1, dtype=np.int64)
    edge_faces[manifold, 0], edge_faces[manifold, 1] = f1[manifold], f2[manifold]
    edge_opp = np.full((E, 2), -1, dtype=np.int64)
    edge_opp[manifold, 0], edge_opp[manifold, 1] = c[manifold], d[manifold]

    def across(face, va, vb):
        """Vertex opposite edge (va, vb) in the face on its other side, -1 if none."""
        out = np.full(face.shape, -1, dtype=np.int64)
        ok = face >= 0
        key = np.sort(np.stack([va, vb], axis=1), axis=1)
        idx = np.searchsorted(edges[:, 0] * (n_vertices + 1) + edges[:, 1], key[:, 0] * (n_vertices + 1) + key[:, 1])
        idx = np.minimum(idx, E - 1)
        found = ok & np.all(edges[idx] == key, axis=1) & manifold[idx]
        other = np.where(edge_faces[idx, 0] == face, 1, 0)
        out[found] = edge_opp[idx[found], other[found]]
        return out

    a, b = edges[:, 0], edges[:, 1]
    wings = [across(f1, a, c), across(f1, b, c), across(f2, a, d), across(f2, b, d)]
    full = manifold & np.all(np.stack(wings) >= 0, axis=0)
    rows, cols, weights = [np.arange(n_vertices)], [np.arange(n_vertices)], [np.ones(n_vertices)]
    new = n_vertices + np.arange(E)
    half = np.where(full, 0.5, 0.5)
    rows += [new, new]
    cols += [a, b]
    weights += [half, half]
    k = np.flatnonzero(full)
    for v, w in [(c, 0.125), (d, 0.125)] + [(wg, -0.0625) for wg in wings]:
        rows.append(new[k])
        cols.append(v[k])
        weights.append(np.full(k.size, w))
    P = Prolongation(np.concatenate(rows), np.concatenate(cols), np.concatenate(weights), n_vertices + E)
    m = n_vertices + face_edges  # edge j of a face joins corners j, j + 1
    v0, v1, v2 = faces[:, 0], faces[:, 1], faces[:, 2]
    m01, m12, m20 = m[:, 0], m[:, 1], m[:, 2]
    fine = np.stack(
        [
            np.stack([v0, m01, m20], 1),
            np.stack([m01, v1, m12], 1),
            np.stack([m20, m12, v2], 1),
            np.stack([m01, m12, m20], 1),
        ],
        axis=1,
    ).reshape(-1, 3)
    return fine, P


@dataclass(frozen=True)
class Subdivision:
    """A butterfly subdivision of an input mesh, ``levels`` times.

    Attributes
    ----------
    levels : int
    prolongations : tuple of Prolongation
        One per level, coarse to fine.
    fine_faces : (F 4^levels, 3) int64
        Leaf triangles; descendants of input face f are rows
        ``f 4^levels .. (f + 1) 4^levels - 1``.
    centre : (F,) int64
        The descendant of each input face at its centre (the middle child at
        every level), where its radiosity is read.
    """

    levels: int
    prolongations: tuple
    fine_faces: np.ndarray
    centre: np.ndarray

    def vertices(self, coarse_vertices):
        V = coarse_vertices
        for P in self.prolongations:
            V = P.apply(V)
        return V


def subdivide(faces, n_vertices, levels):
    """``Subdivision`` of ``faces`` (F, 3) over ``n_vertices``, ``levels`` times."""
    F = faces.shape[0]
    Ps = []
    fine, n = faces, n_vertices
    for _ in range(levels):
        fine, P = butterfly_level(fine, n)
        Ps.append(P)
        n = P.n_rows
    centre = np.arange(F) * 4**levels
    step = 4**levels
    for _ in range(levels):
        step //= 4
        centre = centre + 3 * step  # the middle child is the fourth
    return Subdivision(levels, tuple(Ps), fine, centre)


def levels_for(vertices_mm, faces, material, max_leaves=200_000):
    """Levels that bring the longest edges of most triangles (90th
    percentile) down to the diffusion length ``1 / sigma_tr`` of the most
    opaque channel, within ``max_leaves`` leaves (0 when they already are)."""
    sigma = float(material.sigma_tr.max())
    if sigma <= 0:
        return 0
    tri = vertices_mm[faces]
    edge = np.max(np.linalg.norm(np.roll(tri, -1, axis=1) - tri, axis=2), axis=1)
    need = int(np.ceil(np.log2(max(np.percentile(edge, 90) * sigma, 1.0))))
    cap = int(np.floor(np.log(max_leaves / faces.shape[0]) / np.log(4))) if faces.shape[0] < max_leaves else 0
    return max(0, min(need, cap))


def build_subdivision_tree(vertices, faces, levels):
    """Tree over the leaves of ``subdivide(faces, levels)``: each input face
    is the root of a complete 4-ary tree of its descendants, and a face-cluster
    hierarchy over the input faces joins them (section 5.1.3).

    Returns
    -------
    tree : Tree
    subdivision : Subdivision
    """
    F = faces.shape[0]
    sub = subdivide(faces, vertices.shape[0], levels)
    top = build_cluster_tree(vertices, faces)
    L = sub.fine_faces.shape[0]
    # Nodes: leaves (fine faces) 0..L-1, then for each level from fine to
    # coarse the 4-to-1 parents, then the cluster tree's internal nodes.
    parent = [np.full(L, -1, dtype=np.int64)]
    offset = L
    count = L
    ids = np.arange(L)
    for _ in range(levels):
        count //= 4
        par = offset + np.arange(count)
        parent[0][ids] = np.repeat(par, 4)
        parent[0] = np.concatenate([parent[0], np.full(count, -1, dtype=np.int64)])
        ids = par
        offset += count
    # ids are now the input faces' nodes, in face order; graft the cluster tree.
    top_parent = top.parent.copy()
    leaf_node_of_face = np.empty(F, dtype=np.int64)
    leaf_node_of_face[top.order] = np.arange(F)  # top's leaf node of each face
    internal = np.flatnonzero(~top.is_leaf)
    remap = np.empty(top.n_nodes, dtype=np.int64)
    remap[leaf_node_of_face] = ids
    remap[internal] = offset + np.arange(internal.size)
    full = np.concatenate([parent[0], np.full(internal.size, -1, dtype=np.int64)])
    has = top_parent >= 0
    full[remap[has]] = remap[top_parent[has]]
    tree, _ = tree_from_parents(full, L)
    return tree, sub
