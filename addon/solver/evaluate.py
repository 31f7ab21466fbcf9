"""Evaluation over a link set (section 3.2): irradiance pulled up the tree as
area-weighted averages, gathered over links at receiver nodes, pushed down to
the leaves (with the far links' first-order terms), on arrays in tree order.
"""

import numpy as np


def pull_up(tree, geom, E):
    """Area-weighted average irradiance of every node (n, 3) from the per-
    triangle irradiance E (L, 3), through prefix sums over the tree order."""
    a = geom.area[: tree.n_leaves]
    Ea = E[tree.order] * a[:, None]
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(Ea, axis=0)])
    total = cum[tree.leaf_hi] - cum[tree.leaf_lo]
    return np.divide(total, geom.area[:, None], out=np.zeros_like(total), where=geom.area[:, None] > 0)


def gather(recv, emit, coef, E_node, n_nodes):
    """Sum over links of ``coef * E[emit]`` at each receiver node.

    recv, emit (k,), sorted by ``recv``; coef (k, c, 3) or (k, 3); E_node (n, 3).
    Returns (n, c, 3) or (n, 3).

    Links sorted by receiver make this one ``np.add.reduceat`` over
    contiguous runs (several times faster than a bincount per column).
    """
    wide = coef.ndim == 3
    shape = (n_nodes, *coef.shape[1:])
    out = np.zeros(shape)
    if recv.size == 0:
        return out
    vals = coef * (E_node[emit][:, None, :] if wide else E_node[emit])
    starts = np.flatnonzero(np.r_[True, recv[1:] != recv[:-1]])
    out[recv[starts]] = np.add.reduceat(vals, starts, axis=0)
    return out


def gather_unsorted(recv, emit, coef, E_node, n_nodes):
    """``gather`` for links in any order (one bincount per column): cheaper
    than sorting a link set that is used once (on-the-fly mode)."""
    vals = coef * (E_node[emit][:, None, :] if coef.ndim == 3 else E_node[emit])
    flat = vals.reshape(vals.shape[0], -1)
    out = np.stack([np.bincount(recv, weights=flat[:, j], minlength=n_nodes) for j in range(flat.shape[1])], axis=1)
    return out.reshape((n_nodes, *vals.shape[1:]))


def push_down(tree, geom, acc, leaf_normal):
    """Radiosity at every leaf (L, 3) from the far-link sums at nodes
    ``acc`` (n, 7, 3) (value, position gradient, normal gradient).

    A leaf at x with normal N receives, from each ancestor a (itself
    included), ``v_a + g_a.(x - x_a) + h_a.(N - N_a)``; the terms that depend
    on the ancestor only are added over its leaf range with a difference array.
    """
    L = tree.n_leaves
    x_a, N_a = geom.centroid, geom.normal
    const = acc[:, 0] - np.einsum("njc,nj->nc", acc[:, 1:4], x_a) - np.einsum("njc,nj->nc", acc[:, 4:7], N_a)
    parts = np.concatenate([const[:, None, :], acc[:, 1:7]], axis=1).reshape(acc.shape[0], -1)
    leaf_sum = np.empty((L, parts.shape[1]))
    for j in range(parts.shape[1]):
        d = np.bincount(tree.leaf_lo, weights=parts[:, j], minlength=L + 1)
        d -= np.bincount(tree.leaf_hi, weights=parts[:, j], minlength=L + 1)
        leaf_sum[:, j] = np.cumsum(d)[:L]
    leaf_sum = leaf_sum.reshape(L, 7, 3)
    x, N = geom.centroid[:L], leaf_normal
    return leaf_sum[:, 0] + np.einsum("ljc,lj->lc", leaf_sum[:, 1:4], x) + np.einsum("ljc,lj->lc", leaf_sum[:, 4:7], N)
