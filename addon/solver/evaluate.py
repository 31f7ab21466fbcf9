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


def gather(recv, emit, rows, E_channels, out, starts=None):
    """Add to ``out`` (n, c, 3) the sum over links of ``coefficient *
    E[emit]`` at each receiver node.

    recv, emit (k,); rows (c, 3, k): coefficient c, channel, link, each row
    contiguous (numpy is several times slower on a (k, c, 3) layout, whose
    inner loops run over 3 elements); E_channels (3, n): irradiance per
    channel, contiguous (``np.take`` from it is ten times faster than
    indexing rows of an (n, 3) array), of the dtype of ``rows``.
    ``starts`` (g,): where each receiver's run begins if the links are
    sorted by receiver, to sum runs with ``reduceat``; else one bincount per
    row.
    """
    if recv.size == 0:
        return out
    n, c = out.shape[0], rows.shape[0]
    heads = None if starts is None else recv[starts]
    for ch in range(3):
        vals = rows[:, ch, :] * np.take(E_channels[ch], emit)
        if starts is None:
            for j in range(c):
                out[:, j, ch] += np.bincount(recv, weights=vals[j], minlength=n)
        else:
            out[heads, :, ch] += np.add.reduceat(vals, starts, axis=1).T
    return out


def push_down(tree, geom, acc, leaf_normal):
    """Radiosity at every leaf (L, 3) from the far-link sums at nodes
    ``acc`` (n, 7, 3) (value, position gradient, normal gradient).

    A leaf at x with normal N receives, from each ancestor a (itself
    included), ``v_a + g_a.(x - x_a) + h_a.(N - N_a)``; the terms that depend
    on the ancestor only are summed down the tree, one depth at a time.
    """
    L = tree.n_leaves
    x_a, N_a = geom.centroid, geom.normal
    const = acc[:, 0] - np.einsum("njc,nj->nc", acc[:, 1:4], x_a) - np.einsum("njc,nj->nc", acc[:, 4:7], N_a)
    parts = np.concatenate([const[:, None, :], acc[:, 1:7]], axis=1).reshape(acc.shape[0], -1)
    # Top-down: each node adds its parent's running sum. Internal nodes are
    # numbered after the leaves by decreasing depth, so each depth is a slice.
    minus_depth = -tree.depth[L:]
    below_root = -np.arange(1, 1 - minus_depth.min(initial=0))
    starts = L + np.searchsorted(minus_depth, below_root, side="left")
    stops = L + np.searchsorted(minus_depth, below_root, side="right")
    for lo, hi in zip(starts, stops, strict=True):
        parts[lo:hi] += parts[tree.parent[lo:hi]]
    parts[:L] += parts[tree.parent[:L]]
    leaf_sum = parts[:L].reshape(L, 7, 3)
    x, N = geom.centroid[:L], leaf_normal
    return leaf_sum[:, 0] + np.einsum("ljc,lj->lc", leaf_sum[:, 1:4], x) + np.einsum("ljc,lj->lc", leaf_sum[:, 4:7], N)
