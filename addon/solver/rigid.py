"""Rigid bodies of a deformation: the parts of the mesh that moved as one
rigid body since a kept geometry (a ``links.History`` row), as subtrees of
the cluster tree.

A link with both ends in one body keeps its value (a rigid motion of both
ends changes no distance or angle between them), so the incremental mode's
staleness takes a bound from the body's fit (``rigid_bound``) instead of
testing the link's ends (``links.relative_staleness``). An armature moves
most of a character this way: bones carry the vertices weighted to them
alone. On a posed Suzanne, 1.26M of the 1.62M links whose ends moved were
within one body.

Bodies are found top-down: a node whose leaves' corners all lie within
``delta`` of their image under the node's best rigid fit (Horn's
quaternion method; Kabsch's SVD in the numpy code) is a body's root,
otherwise its children are tried, down to ``MIN_LEAVES``; nodes none of
whose leaves moved are left out (their links to each other are not stale
anyway, and those to others are not within a body). Roots whose fits
agree within ``delta`` over the mesh's extent are one body. Each body's
slack is then measured against its first root's fit, on what the
staleness reads: every member node's centroid, radius and normal and every
member leaf's corners.
"""

import numpy as np

from . import compiled

MIN_LEAVES = 16
"""Nodes with fewer leaves are not tried as a body's root: a smaller body
holds too few links to pay for its fit."""


def bodies(tree, then_corners, now_corners, then_nodes, now_nodes, delta, turn):
    """The rigid bodies of the motion from one kept geometry to now.

    ``then_corners``, ``now_corners`` (9, L) float32: leaf triangles' corners
    (tree order; ``links.History.corners``); ``then_nodes``, ``now_nodes``
    (7, n): node centroid, normal and radius (``links.components``); ``delta``
    mm: how far a corner, a node's centroid or its radius may stray from its
    body's rigid motion, and ``turn`` how far a node's normal may (a node
    beyond either, such as a closed part's, whose normals cancel, is in no
    body, though its subtree is).

    Returns ``label`` (n,) int32, each node's body (-1: none); ``slack``
    (G, 2) float64, each body's largest deviation from its fit of a member
    node's centroid or radius or a member leaf's corner (mm, column 0) and
    of a member node's normal (column 1); and ``rotation`` (G, 3, 3), each
    body's turn (its fit's).
    """
    L, n = tree.n_leaves, tree.n_nodes
    label = np.full(n, -1, dtype=np.int32)
    if compiled.ENABLED:
        slack, R = np.zeros((n, 2)), np.empty((n, 3, 3))
        args = (tree.leaf_lo, tree.leaf_hi, tree.child_ptr, tree.children, tree.root, MIN_LEAVES, float(delta))
        count = compiled.rigid_bodies(then_corners, now_corners, then_nodes, now_nodes, *args, float(turn), label,
                                      slack, R)  # fmt: skip
        return label, slack[:count].copy(), R[:count].copy()
    p = then_corners.astype(np.float64).T
    q = now_corners.astype(np.float64).T
    origin = p.reshape(-1, 3).mean(axis=0)
    p, q = (p.reshape(L, 3, 3) - origin).reshape(L, 9), (q.reshape(L, 3, 3) - origin).reshape(L, 9)
    c0 = then_nodes[0:3].astype(np.float64).T - origin
    c1 = now_nodes[0:3].astype(np.float64).T - origin
    roots, R, t = _roots(tree, p, q, delta)
    if roots.size == 0:
        return label, np.zeros((0, 2)), np.zeros((0, 3, 3))
    body, firsts = _merge(R, t, np.sqrt((p.reshape(-1, 3) ** 2).sum(axis=1).max()), delta)
    by_lo = np.argsort(tree.leaf_lo[roots], kind="stable")
    lo = tree.leaf_lo[roots[by_lo]]
    at = np.searchsorted(lo, tree.leaf_lo, side="right") - 1
    inside = (at >= 0) & (tree.leaf_hi <= tree.leaf_hi[roots[by_lo[np.maximum(at, 0)]]])
    label[inside] = body[by_lo[at[inside]]]
    # Each body's slack against its first root's fit.
    member = np.flatnonzero(label >= 0)
    Rb, tb = R[firsts][label[member]], t[firsts][label[member]]
    n0, n1 = then_nodes[3:6].astype(np.float64).T[member], now_nodes[3:6].astype(np.float64).T[member]
    off = np.sqrt(((c1[member] - np.einsum("kij,kj->ki", Rb, c0[member]) - tb) ** 2).sum(axis=1))
    off = np.maximum(off, np.abs(now_nodes[6, member].astype(np.float64) - then_nodes[6, member]))
    leaf = member < L
    image = np.einsum("kij,kcj->kci", Rb[leaf], p[member[leaf]].reshape(-1, 3, 3)) + tb[leaf][:, None]
    corner = np.sqrt(((image - q[member[leaf]].reshape(-1, 3, 3)) ** 2).sum(axis=2)).max(axis=1)
    off[leaf] = np.maximum(off[leaf], corner)
    dn = np.sqrt(((n1 - np.einsum("kij,kj->ki", Rb, n0)) ** 2).sum(axis=1))
    fits = (off <= delta) & (dn <= turn)
    label[member[~fits]] = -1
    slack = np.zeros((len(firsts), 2))
    np.maximum.at(slack[:, 0], label[member[fits]], off[fits])
    np.maximum.at(slack[:, 1], label[member[fits]], dn[fits])
    return label, slack, R[firsts]


def _roots(tree, p, q, delta):
    """Body roots (k,) top-down, level by level, with their rigid fits R
    (k, 3, 3) and t (k, 3) (q = R p + t), from prefix sums of the corners'
    moments (``p``, ``q`` (L, 9): then and now)."""
    L = tree.n_leaves
    pc, qc = p.reshape(L, 3, 3), q.reshape(L, 3, 3)
    moments = np.concatenate([pc.sum(1), qc.sum(1), np.einsum("lci,lcj->lij", pc, qc).reshape(L, 9)], axis=1)
    S = np.concatenate([np.zeros((1, 15)), np.cumsum(moments, axis=0)])
    moved = np.concatenate([[0], np.cumsum(np.any(p != q, axis=1))])
    front = np.array([tree.root])
    roots, fits_R, fits_t = [], [], []
    while front.size:
        lo, hi = tree.leaf_lo[front], tree.leaf_hi[front]
        front = front[(hi - lo >= MIN_LEAVES) & (moved[hi] > moved[lo])]
        if front.size == 0:
            break
        lo, hi = tree.leaf_lo[front], tree.leaf_hi[front]
        sums = S[hi] - S[lo]
        count = 3.0 * (hi - lo)[:, None]
        pm, qm = sums[:, 0:3] / count, sums[:, 3:6] / count
        M = sums[:, 6:].reshape(-1, 3, 3) - count[:, :, None] * pm[:, :, None] * qm[:, None, :]
        U, _, Vt = np.linalg.svd(M)
        flip = np.sign(np.linalg.det(np.einsum("kji,kjl->kil", Vt, U.transpose(0, 2, 1))))
        Vt[:, 2] *= np.where(flip == 0, 1.0, flip)[:, None]
        R = np.einsum("kji,klj->kil", Vt, U)
        t = qm - np.einsum("kij,kj->ki", R, pm)
        sizes = hi - lo
        which = np.repeat(np.arange(front.size), sizes)
        leaf = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes) + np.repeat(lo, sizes)
        image = np.einsum("kij,kcj->kci", R[which], pc[leaf]) + t[which][:, None]
        worst = np.zeros(front.size)
        np.maximum.at(worst, which, np.sqrt(((image - qc[leaf]) ** 2).sum(axis=2)).max(axis=1))
        ok = worst <= delta
        roots.append(front[ok])
        fits_R.append(R[ok])
        fits_t.append(t[ok])
        rest = front[~ok]
        kids = [tree.children[tree.child_ptr[i] : tree.child_ptr[i + 1]] for i in rest]
        front = np.concatenate(kids) if kids else np.zeros(0, dtype=np.int64)
    if not roots:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3, 3)), np.zeros((0, 3))
    return np.concatenate(roots), np.concatenate(fits_R), np.concatenate(fits_t)


def _merge(R, t, extent, delta):
    """Body (k,) of each root: the first earlier root whose fit moves every
    point within ``extent`` of the origin to within ``delta`` of where this
    root's fit does (Frobenius norm, at least the spectral one), else a new
    body; and each body's first root."""
    body = np.empty(R.shape[0], dtype=np.int32)
    firsts = []  # each body's first root
    for i in range(R.shape[0]):
        for b, j in enumerate(firsts):
            if np.sqrt(((R[i] - R[j]) ** 2).sum()) * extent + np.sqrt(((t[i] - t[j]) ** 2).sum()) <= delta:
                body[i] = b
                break
        else:
            body[i] = len(firsts)
            firsts.append(i)
    return body, np.array(firsts, dtype=np.int64)


def rigid_bound(slack, d, radius_r, radius_e, material, near):
    """A bound (k,) on ``links.relative_staleness`` for links whose ends are
    in one body of ``slack`` (k, 2) (``bodies``): ``d`` (k,) their centroid
    distance now, ``radius_r``, ``radius_e`` (k,) their radii, ``near`` (k,)
    bool the links whose leaf emitter's corners count. Each invariant the
    relative staleness compares moves by at most what the body's slack lets
    it: the distance and radii by 2 delta and delta, a normal against the
    offset by nu (d + 2 delta) + 2 delta (1 + nu), the normals against each
    other by 2 nu + nu^2, and an emitter corner's height by
    nu (d + r_e + 3 delta) + 2 delta (1 + nu)."""
    delta, nu = slack[:, 0], slack[:, 1]
    z_r, z_v, sigma = float(material.z_r.min()), float(material.z_v.max()), float(material.sigma_tr.max())
    scale = np.maximum(d, radius_r + radius_e + z_r)
    w = 2.0 * delta * (1.0 + nu)
    m = 4.0 * delta + z_v * (2.0 * (nu * (d + 2.0 * delta) + w) / scale + 2.0 * nu + nu * nu)
    m = m + np.where(near, np.maximum(2.0 * delta, nu * (d + radius_e + 3.0 * delta) + w), 0.0)
    return (3.0 / scale + sigma) * m


def body_bound(slack, extent, material):
    """``rigid_bound`` of every link within each body of ``slack`` (G, 2)
    at once, whatever its ends' distance and radii, for a mesh whose nodes
    all lie within ``extent`` mm of one point (distances and radii at most
    twice that): (G, 2), for far links and for near ones. The scale is at
    least ``z_r`` and the distance at most the scale; a near link's corner
    term is split into its part in ``nu d``, which the scale's ``3 / d``
    bounds by ``3 nu``, and the rest. What the staleness takes for a body
    small enough before it reads a link's ends: a Suzanne pose's bodies'
    far links (their normals' slack, 5e-5 to 1e-4, times the mesh's span
    leaves the near links' bound above the limit)."""
    delta, nu = slack[:, 0], slack[:, 1]
    z_r, z_v, sigma = float(material.z_r.min()), float(material.z_v.max()), float(material.sigma_tr.max())
    reach = 2.0 * float(extent)
    w = 2.0 * delta * (1.0 + nu)
    kappa = 3.0 / z_r + sigma
    far = kappa * (4.0 * delta + z_v * (2.0 * nu + 2.0 * (2.0 * nu * delta + w) / z_r + 2.0 * nu + nu * nu))
    corner = np.maximum(2.0 * delta, nu * (reach + 3.0 * delta) + w)
    near = far + kappa * corner + nu * (3.0 + sigma * reach)
    return np.stack([far, near], axis=1)
