"""Evaluation over a link set (section 3.2): irradiance pulled up the tree as
area-weighted averages, gathered over links at receiver nodes, pushed down to
the leaves (with the far links' first-order terms), on arrays in tree order.
"""

import itertools

import numpy as np

from . import compiled

# Links per chunk of the sorted gather, divided by the coefficients per link.
_CHUNK = 1 << 16


def pull_up(tree, geom, E):
    """Area-weighted average irradiance of every node (n, 3) from the per-
    triangle irradiance E (L, 3), through prefix sums over the tree order."""
    if compiled.ENABLED:
        out = np.empty((len(geom.area), 3))
        compiled.pull_up(tree.order, geom.area, tree.leaf_lo, tree.leaf_hi, np.ascontiguousarray(E, np.float64), out)
        return out
    a = geom.area[: tree.n_leaves]
    Ea = E[tree.order] * a[:, None]
    cum = np.concatenate([np.zeros((1, 3)), np.cumsum(Ea, axis=0)])
    total = cum[tree.leaf_hi] - cum[tree.leaf_lo]
    return np.divide(total, geom.area[:, None], out=np.zeros_like(total), where=geom.area[:, None] > 0)


def gather(recv, emit, rows, E_channels, out, starts=None, spare=None):
    """Add to ``out`` (n, c, 3) the sum over links of ``coefficient *
    E[emit]`` at each receiver node.

    recv, emit (k,); rows (c, 3, k): coefficient c, channel, link, each row
    contiguous (numpy is several times slower on a (k, c, 3) layout, whose
    inner loops run over 3 elements); E_channels (3, n): irradiance per
    channel, contiguous (``np.take`` from it is ten times faster than
    indexing rows of an (n, 3) array), of the dtype of ``rows``.
    ``starts`` (g,): where each receiver's run begins if the links are
    sorted by receiver, to sum runs with ``reduceat``; else one bincount per
    row. ``spare``: with the compiled kernels and unsorted links, arrays like
    ``out`` for the other threads to add into, which the caller sums into
    ``out`` once all its gathers are done (the on-the-fly mode gathers
    round by round).
    """
    if recv.size == 0:
        return out
    if compiled.ENABLED and rows.shape[0] in (1, 7):
        if starts is None:
            # Unsorted links: each thread adds into its own copy of ``out``,
            # when there are links enough to pay for the copies (a relink's
            # part, small beside the nodes, is summed on one thread).
            if spare is not None:
                threads = 1 + len(spare) if recv.size >= compiled.CHUNK // 8 else 1
            else:
                threads = compiled.THREADS if recv.size >= 2 * out.shape[0] else 1
            share = -(-recv.size // threads)
            outs = [out] + (spare if spare is not None else [np.zeros_like(out) for _ in range(1, threads)])
            none = np.zeros(0, np.int64)

            def piece(lo, hi):
                compiled.gather(recv[lo:hi], emit[lo:hi], rows[:, :, lo:hi], E_channels, outs[lo // share], none)

            compiled.parallel_map(piece, recv.size, share)
            if spare is None:
                for other in outs[1:]:
                    out += other
            return out
        # Threads take whole receivers, so that none adds to another's rows.
        cut = np.unique(np.r_[np.searchsorted(starts, np.arange(0, recv.size, compiled.CHUNK)), starts.size])
        ends = np.r_[starts, recv.size]

        def part(a, b):
            lo, hi = cut[a], cut[b]
            span = slice(ends[lo], ends[hi])
            compiled.gather(recv[span], emit[span], rows[:, :, span], E_channels, out, starts[lo:hi] - ends[lo])

        compiled.parallel_map(part, cut.size - 1, 1)
        return out
    n, c = out.shape[0], rows.shape[0]
    if starts is None:
        vals = np.take(E_channels, emit, axis=1)
        vals = np.multiply(vals, rows[0], out=vals)[None] if c == 1 else rows * vals[None]
        for j in range(c):
            for ch in range(3):
                out[:, j, ch] += np.bincount(recv, weights=vals[j, ch], minlength=n)
        return out
    # In chunks of whole receivers that keep the products in cache, with one
    # take for the three channels and one reduceat for all rows.
    cut = np.searchsorted(starts, np.arange(0, recv.size, _CHUNK // c))
    cut = np.unique(np.r_[cut, starts.size])
    ends = np.r_[starts, recv.size]
    for a, b in itertools.pairwise(cut):
        lo, hi = ends[a], ends[b]
        vals = np.take(E_channels, emit[lo:hi], axis=1)
        vals = np.multiply(vals, rows[0, :, lo:hi], out=vals)[None] if c == 1 else rows[:, :, lo:hi] * vals[None]
        sums = np.add.reduceat(vals.reshape(c * 3, -1), starts[a:b] - lo, axis=1)
        out[recv[starts[a:b]]] += sums.reshape(c, 3, -1).transpose(2, 0, 1)
    return out


def push_down(tree, geom, acc, leaf_normal):
    """Radiosity at every leaf (L, 3) from the far-link sums at nodes
    ``acc`` (n, 7, 3) (value, position gradient, normal gradient), of which
    only the internal nodes' are read (leaves receive their own links
    directly).

    A leaf at x with normal N receives, from each ancestor a,
    ``v_a + g_a.(x - x_a) + h_a.(N - N_a)``; the terms that depend on the
    ancestor only are summed down the tree, one depth at a time.
    """
    L, n = tree.n_leaves, acc.shape[0]
    if n == L:
        return np.zeros((L, 3))
    if compiled.ENABLED:
        return compiled.push_down(tree.parent, geom.centroid, geom.normal, acc, leaf_normal, np.empty((L, 3)))
    inner = acc[L:]
    xN = np.concatenate([geom.centroid[L:], geom.normal[L:]], axis=1)
    const = inner[:, 0] - np.einsum("njc,nj->nc", inner[:, 1:7], xN)
    parts = np.concatenate([const[:, None, :], inner[:, 1:7]], axis=1).reshape(n - L, -1)
    # Top-down: each node adds its parent's running sum. Internal nodes are
    # numbered after the leaves by decreasing depth, so each depth is a slice.
    minus_depth = -tree.depth[L:]
    below_root = -np.arange(1, 1 - minus_depth.min(initial=0))
    starts = np.searchsorted(minus_depth, below_root, side="left")
    stops = np.searchsorted(minus_depth, below_root, side="right")
    for lo, hi in zip(starts, stops, strict=True):
        parts[lo:hi] += parts[tree.parent[L + lo : L + hi] - L]
    leaf_sum = parts[tree.parent[:L] - L].reshape(L, 7, 3)
    xN_leaf = np.concatenate([geom.centroid[:L], leaf_normal], axis=1)
    return leaf_sum[:, 0] + np.einsum("ljc,lj->lc", leaf_sum[:, 1:7], xN_leaf)
