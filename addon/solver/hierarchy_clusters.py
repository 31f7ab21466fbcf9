"""Face-cluster hierarchy (section 5.1.1): neighbouring faces merged bottom-up
into compact clusters up to one root, for meshes with no subdivision
structure. Returns a ``hierarchy.Tree`` over the F faces.

Merging is level-synchronous: at each level every cluster proposes to the
neighbour whose union has the smallest bounding sphere, mutual proposals merge,
a second round pairs the rest, and leftovers join their best neighbour's new
cluster. Pieces with no shared edges are joined through their neighbours in
Morton (Z-curve) order, so disconnected meshes and triangle soups get one root.
Like the paper, the measure only asks for compactness: curvature is the
linking oracle's business, at run time.

With ``groups`` (a label per face, such as the cage polygon a subdivided face
came from), faces merge only within their group until no group can merge
further, and the groups' clusters then merge freely: each group roots a
subtree, as each coarse face does in a subdivision hierarchy.
"""

import numpy as np

from .hierarchy import tree_from_parents


def dual_edges(faces):
    """Pairs (k, 2) of faces sharing an edge (each pair once). Non-manifold
    edges chain their faces in index order."""
    F = faces.shape[0]
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    owner = np.tile(np.arange(F), 3)
    idx = np.lexsort((owner, e[:, 1], e[:, 0]))
    e, owner = e[idx], owner[idx]
    same = np.all(e[1:] == e[:-1], axis=1) & (owner[1:] != owner[:-1])
    pairs = np.stack([owner[:-1][same], owner[1:][same]], axis=1)
    return np.unique(np.sort(pairs, axis=1), axis=0)


def _morton(points):
    """30-bit Morton codes (k,) of points (k, 3) in their bounding box."""
    lo = points.min(axis=0)
    span = np.maximum(points.max(axis=0) - lo, 1e-300)
    q = np.minimum(((points - lo) / span * 1023).astype(np.int64), 1023)
    code = np.zeros(points.shape[0], dtype=np.int64)
    for bit in range(10):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code


def _merged_radius(area, centroid, radius, u, v):
    w_u = area[u] + 1e-300
    w_v = area[v] + 1e-300
    c = (w_u[:, None] * centroid[u] + w_v[:, None] * centroid[v]) / (w_u + w_v)[:, None]
    r = np.maximum(
        np.linalg.norm(c - centroid[u], axis=1) + radius[u], np.linalg.norm(c - centroid[v], axis=1) + radius[v]
    )
    return r


def _best(u, v, cost, tie, n, allowed):
    """Each allowed node's neighbour of least cost (-1 if none), over directed
    pairs (u, v); ``tie`` (the undirected pair's index) orders equal costs the
    same way from both ends, so the cheapest pair left is always mutual."""
    keep = allowed[u] & allowed[v]
    u, v, cost, tie = u[keep], v[keep], cost[keep], tie[keep]
    best = np.full(n, -1, dtype=np.int64)
    if u.size:
        idx = np.lexsort((tie, cost, u))
        first = np.unique(u[idx], return_index=True)[1]
        best[u[idx][first]] = v[idx][first]
    return best


def build_cluster_tree(vertices, faces, groups=None):
    """Face-cluster tree over ``faces`` (F, 3) of ``vertices`` (V, 3), merging
    within ``groups`` (F,) int first if given.

    Returns
    -------
    Tree
        Leaves are the faces; internal nodes have two or more children.
    """
    tri = vertices[faces]
    F = faces.shape[0]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    centroid = tri.mean(axis=1)
    radius = np.sqrt(np.max(np.sum((tri - centroid[:, None, :]) ** 2, axis=2), axis=1))
    parent_of = [np.full(F, -1, dtype=np.int64)]
    active = np.arange(F)  # cluster ids alive at this level
    pairs = dual_edges(faces)
    n_total = F
    label = None
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape != (F,) or groups.dtype.kind not in "iu":
            raise ValueError(f"groups must be one integer label per face, ({F},), got {groups.dtype} {groups.shape}")
        label = groups.astype(np.int64)
    while active.size > 1:
        # Local ids 0..k-1 for the active clusters.
        k = active.size
        a, c, r = area[active], centroid[active], radius[active]
        local = np.full(n_total, -1, dtype=np.int64)
        local[active] = np.arange(k)
        p = local[pairs] if pairs.size else np.zeros((0, 2), dtype=np.int64)
        if label is not None:
            within = label[active][p[:, 0]] == label[active][p[:, 1]]
            if not within.any():
                label = None  # every group is one cluster (or cannot merge): merge freely
                continue
            p = p[within]
        degree = np.bincount(p.ravel(), minlength=k)
        if label is None and np.any(degree == 0):
            # Isolated pieces: connect them to their Morton-order neighbours.
            order = np.argsort(_morton(c), kind="stable")
            lonely = degree[order] == 0
            link = lonely[:-1] | lonely[1:]
            extra = np.stack([order[:-1][link], order[1:][link]], axis=1)
            p = np.unique(np.sort(np.concatenate([p, extra]), axis=1), axis=0)
        u = np.concatenate([p[:, 0], p[:, 1]])
        v = np.concatenate([p[:, 1], p[:, 0]])
        # One cost per undirected pair, so both ends see the same number.
        cost = np.tile(_merged_radius(a, c, r, p[:, 0], p[:, 1]), 2)
        tie = np.tile(np.arange(p.shape[0]), 2)
        group = np.full(k, -1, dtype=np.int64)
        n_groups = 0
        # Mutual best pairs among the free clusters, round after round, until
        # no two free clusters are neighbours (a maximal matching): with one
        # or two rounds only, the matching stalls on meshes whose clusters
        # differ in size, and the rest would fall into one flat root.
        while True:
            free = group < 0
            best = _best(u, v, cost, tie, k, free)
            ok = best >= 0
            mutual = np.flatnonzero(ok & (best[np.maximum(best, 0)] == np.arange(k)) & (np.arange(k) < best))
            if mutual.size == 0:
                break
            group[mutual] = n_groups + np.arange(mutual.size)
            group[best[mutual]] = group[mutual]
            n_groups += mutual.size
        # Leftovers join the group of their best neighbour, if it has one.
        free = group < 0
        best = _best(u, v, cost, tie, k, np.ones(k, dtype=bool))
        join = free & (best >= 0) & (group[np.maximum(best, 0)] >= 0)
        group[join] = group[best[join]]
        if n_groups == 0:
            # No pair merged (cannot happen with a connected graph, but be safe):
            # merge everything left into the root.
            group[:] = 0
            n_groups = 1
        merged = group >= 0
        # New cluster ids for the groups; unmerged clusters carry over.
        new_ids = n_total + np.arange(n_groups)
        members = active[merged]
        gid = new_ids[group[merged]]
        parent_of[0] = np.concatenate([parent_of[0], np.full(n_groups, -1, dtype=np.int64)])
        parent_of[0][members] = gid
        g_area = np.bincount(group[merged], weights=a[merged], minlength=n_groups)
        w = a[merged] + 1e-300
        g_w = np.bincount(group[merged], weights=w, minlength=n_groups)
        g_c = (
            np.stack(
                [np.bincount(group[merged], weights=w * c[merged, j], minlength=n_groups) for j in range(3)], axis=1
            )
            / g_w[:, None]
        )
        g_r = np.zeros(n_groups)
        np.maximum.at(g_r, group[merged], np.linalg.norm(c[merged] - g_c[group[merged]], axis=1) + r[merged])
        if label is not None:
            g_label = np.zeros(n_groups, dtype=np.int64)
            g_label[group[merged]] = label[members]
            label = np.concatenate([label, g_label])
        area = np.concatenate([area, g_area])
        centroid = np.concatenate([centroid, g_c])
        radius = np.concatenate([radius, g_r])
        relabel = np.arange(n_total + n_groups)
        relabel[members] = gid
        n_total += n_groups
        active = np.concatenate([active[~merged], new_ids])
        if pairs.size:
            pairs = relabel[pairs]
            pairs = pairs[pairs[:, 0] != pairs[:, 1]]
            pairs = np.unique(np.sort(pairs, axis=1), axis=0)
    tree, _ = tree_from_parents(parent_of[0], F)
    return tree
