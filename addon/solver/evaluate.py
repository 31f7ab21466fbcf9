"""Evaluation over a link set (section 3.2): irradiance pulled up the tree as
area-weighted averages, gathered over links at receiver nodes, pushed down to
the leaves (with the far links' first-order terms), on arrays in tree order.
"""

import itertools

import numpy as np

from . import compiled

# Links per chunk of the sorted gather, divided by the coefficients per link.
_CHUNK = 1 << 16
# ``gather``'s moments when its emitters are leaves.
_NO_MOMENTS, _NO_POLE = np.zeros((0, 16), np.float32), np.zeros((2, 3), np.float32)
_NO_RANGES, _NO_ENDS = np.zeros((0, 2), np.int64), np.zeros(0, np.int64)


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


def irradiance_moments(tree, geom, E):
    """First moment of the irradiance over every node (n, 3, 3: channel,
    axis): ``sum_k A_k E_k (x_k - x_n) / A_n`` over its leaves k, about its
    centroid ``x_n``; zero at leaves and under an even irradiance. From the
    per-triangle irradiance E (L, 3), through prefix sums over the tree
    order, about the root's centroid (which keeps the sums' magnitudes
    small)."""
    L = tree.n_leaves
    x = geom.centroid - geom.centroid[tree.root]
    a = geom.area[:L]
    Ea = E[tree.order] * a[:, None]
    cum = np.concatenate([np.zeros((1, 3, 4)), np.cumsum(Ea[:, :, None] * np.c_[np.ones(L), x[:L]][:, None], axis=0)])
    total = cum[tree.leaf_hi] - cum[tree.leaf_lo]
    mu = total[:, :, 1:] - total[:, :, :1] * x[:, None, :]
    mu = np.divide(mu, geom.area[:, None, None], out=np.zeros_like(mu), where=geom.area[:, None, None] > 0)
    mu[:L] = 0.0
    return mu


def emitter_table(tree, geom, E, E_node, peak):
    """What ``gather`` reads of each node (n, 16) in single precision: its
    mean irradiance ``E_node`` (n, 3) over ``peak``, a zero, its centroid,
    and its first moment (``irradiance_moments`` of E (L, 3),
    channel-major) over ``peak``. One row a node (64 bytes, a cache
    line)."""
    out = np.empty((len(geom.area), 16), np.float32)
    out[:, 3] = 0.0
    if compiled.ENABLED:
        x = geom.centroid - geom.centroid[tree.root]
        E = np.ascontiguousarray(E, np.float64)
        cum = np.empty((tree.n_leaves + 1, 3, 4))
        compiled.emitter_sums(tree.order, geom.area, x, E, cum)
        args = (cum, geom.area, x, geom.centroid, tree.leaf_lo, tree.leaf_hi, tree.n_leaves, E_node, 1.0 / peak, out)
        compiled.parallel_map(lambda lo, hi: compiled.emitter_table(*args, lo, hi), len(geom.area))
        return out
    out[:, :3], out[:, 4:7] = E_node / peak, geom.centroid
    out[:, 7:] = irradiance_moments(tree, geom, E).reshape(-1, 9) / peak
    return out


def seen_irradiance(E_emit, recv, emit, moments, pole):
    """The irradiance (3, k) of each leaf receiver's emitter as the receiver
    sees it, in place of ``E_emit`` (3, k), its mean: a cluster emitter's
    first moment ``mu`` (``irradiance_moments``) adds ``grad F . mu / F``,
    with ``F`` the real pole's term of the dipole at the centroids'
    distance d (``s^2 = d^2 + z_r^2``), whose relative gradient is
    ``-(sigma_tr^2 / (1 + sigma_tr s) + 3 / s^2) w`` along the offset w to
    the emitter. An emitter lit on the receiver's side counts for more than
    its mean, one lit on the far side for less (the mean alone errs by a
    first-order term where the light is uneven, docs/design.md). Never
    negative, and bounded where the centroids meet.

    recv, emit (k,); ``moments`` as ``gather``'s; pole (2, 3): ``sigma_tr``
    and ``z_r^2`` per channel."""
    return _seen(E_emit, recv, emit, _columns(moments), pole)


def _columns(moments):
    """``moments``' centroids (3, n) and first moments (9, n), a contiguous
    row per coordinate (``np.take`` from a row is several times faster
    than of rows or from a strided column)."""
    return np.ascontiguousarray(moments[:, 4:7].T), np.ascontiguousarray(moments[:, 7:].T)


def _seen(E_emit, recv, emit, columns, pole):
    """``seen_irradiance`` from ``_columns``, for every link (a leaf's
    moment is zero: selecting the clusters' links cost more than it
    saved)."""
    x, mu = columns
    w = [np.take(x[j], emit) - np.take(x[j], recv) for j in range(3)]
    dd = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    for c in range(3):
        s2 = dd + pole[1, c]
        dots = sum(w[j] * np.take(mu[3 * c + j], emit) for j in range(3))
        factor = pole[0, c] ** 2 / (1.0 + pole[0, c] * np.sqrt(s2)) + 3.0 / s2
        E_emit[c] = np.maximum(E_emit[c] - factor * dots, 0.0)
    return E_emit


def _moment_rows(products, rows, emit, columns):
    """For cluster receivers (``rows`` (7, 3, k)), ``seen_irradiance`` in
    the value ``products[0]`` (3, k) through the links' own position
    gradient (minus the gradient in the emitter's position): exact for both
    poles; clamped at zero where the moment moves it."""
    mu = columns[1]
    for c in range(3):
        change = sum(rows[1 + j, c] * np.take(mu[3 * c + j], emit) for j in range(3))
        v = products[0, c]
        products[0, c] = np.maximum(v - change, np.minimum(v, 0.0))


def gather(recv, emit, rows, E_channels, out, starts=None, spare=None, emitters=None):
    """Add to ``out`` (n, c, 3) the sum over links of ``coefficient *
    E[emit]`` at each receiver node. With ``emitters``, the irradiance each
    receiver sees of its emitter instead (``seen_irradiance`` for leaf
    receivers, ``_moment_rows`` for clusters): moments (n, 16), per node as
    ``emitter_table`` makes them; pole (2, 3), ``sigma_tr`` and ``z_r^2``
    per channel.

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
    moments, pole = emitters if emitters is not None else (_NO_MOMENTS, _NO_POLE)
    if compiled.ENABLED and rows.shape[0] in (1, 7):
        seen = rows.shape[0] == 1 and moments.shape[0] > 0

        def kernel(span, into, run_starts):
            if seen:
                compiled.gather_seen(recv[span], emit[span], rows[:, :, span], moments, pole, into, _NO_RANGES)
            else:
                compiled.gather(
                    recv[span], emit[span], rows[:, :, span], E_channels, moments, into, run_starts, _NO_ENDS
                )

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
            compiled.parallel_map(lambda lo, hi: kernel(slice(lo, hi), outs[lo // share], none), recv.size, share)
            if spare is None:
                for other in outs[1:]:
                    out += other
            return out
        # Threads take whole receivers, so that none adds to another's rows.
        cut = np.unique(np.r_[np.searchsorted(starts, np.arange(0, recv.size, compiled.CHUNK)), starts.size])
        ends = np.r_[starts, recv.size]

        def part(a, b):
            lo, hi = cut[a], cut[b]
            kernel(slice(ends[lo], ends[hi]), out, starts[lo:hi] - ends[lo])

        compiled.parallel_map(part, cut.size - 1, 1)
        return out
    n, c = out.shape[0], rows.shape[0]
    columns = _columns(moments) if moments.shape[0] else None

    def products(r, e, coef):
        vals = np.take(E_channels, e, axis=1)
        if c == 1:
            if columns is not None:
                vals = _seen(vals, r, e, columns, pole)
            return np.multiply(vals, coef[0], out=vals)[None]
        vals = coef * vals[None]
        if columns is not None:
            _moment_rows(vals, coef, e, columns)
        return vals

    if starts is None:
        vals = products(recv, emit, rows)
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
        vals = products(recv[lo:hi], emit[lo:hi], rows[:, :, lo:hi])
        sums = np.add.reduceat(vals.reshape(c * 3, -1), starts[a:b] - lo, axis=1)
        out[recv[starts[a:b]]] += sums.reshape(c, 3, -1).transpose(2, 0, 1)
    return out


def gather_runs(recv, emit, rows, E_channels, out, starts, ends, emitters=None):
    """``gather`` (compiled kernels) of the receivers' runs ``[starts[i],
    ends[i])`` (sorted, each one receiver's links: some of a sorted run's)
    only: the same sums, in the same order, as a ``gather`` of the whole
    run gives those receivers."""
    if starts.size == 0:
        return out
    moments, pole = emitters if emitters is not None else (_NO_MOMENTS, _NO_POLE)
    seen = rows.shape[0] == 1 and moments.shape[0] > 0
    # Pieces of whole runs, about ``compiled.CHUNK`` links each.
    total = np.cumsum(ends - starts)
    cut = np.unique(np.r_[0, np.searchsorted(total, np.arange(compiled.CHUNK, total[-1], compiled.CHUNK)), starts.size])

    def part(a, b):
        lo, hi = cut[a], cut[b]
        if seen:
            # Consecutive runs as one range.
            s, e = starts[lo:hi], ends[lo:hi]
            new = np.r_[True, s[1:] != e[:-1]]
            ranges = np.stack([s[new], np.r_[e[:-1][new[1:]], e[-1]]], axis=1)
            compiled.gather_seen(recv, emit, rows, moments, pole, out, ranges)
        else:
            compiled.gather(recv, emit, rows, E_channels, moments, out, starts[lo:hi], ends[lo:hi])

    compiled.parallel_map(part, cut.size - 1, 1)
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
