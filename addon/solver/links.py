"""Links between tree nodes (section 5.2): which (receiver, emitter) pairs the
radiosity gather uses, chosen level by level from the (root, root) link by a
refinement oracle, and their transport coefficients.

Two kinds, as flat arrays:

- **far** links (any nodes): the emitter point-sampled at its centroid with a
  second-order correction from its second moments, and the first-order
  variation over the receiver (in position and normal) kept as gradients, so
  that the push-down is exact to first order: 7 coefficients per channel.
- **near** links (leaf receiver, leaf emitter): the form factor of the emitter
  triangle at the receiver's centroid (``form_factor``).
"""

from dataclasses import dataclass

import numpy as np

from . import compiled, rigid
from .arena import FRESH
from .cubature import TRIANGLE_BARY, TRIANGLE_W
from .dipole import POLE_CLEARANCE, pole_offsets, pole_term
from .form_factor import (
    _DEGENERATE,
    compiled_form_factor,
    compiled_form_factor_samples,
    form_factor,
    form_factor_samples,
    sample_sides,
)

# Links per block in coefficient computations.
_BLOCK = 8192
# How closely a near link's estimate must read its coefficient for the
# coefficient to follow it (``near_reference``): where it did within 1%,
# its change tracked the coefficient's within half of it (balls of 8K and
# 32K triangles, marble, skin1 and ketchup, a smooth deformation of 4%).
NEAR_FIT = 0.01


def _for_blocks(fn, n, size):
    """``fn(lo, hi)`` over consecutive blocks of ``range(n)``."""
    for lo in range(0, n, size):
        fn(lo, min(lo + size, n))


@dataclass(frozen=True)
class Oracle:
    """Thresholds of the refinement oracle, all set from one tolerance.

    A far link is accepted when, in every channel, its estimated error is
    below ``relative`` of its own value or below ``absolute`` times the
    channel's uniform-light response ``R_d total`` (so links whose transport is
    negligible may be coarse: the paper's suggested magnitude-aware oracle).
    The error estimates are scaled by ``emitter_scale`` and
    ``receiver_scale``, measured ratios of actual to estimated error
    (docs/design.md).

    Attributes
    ----------
    relative : float
    absolute : float
    emitter_scale : float
    receiver_scale : float
    form_factor_tolerance : float
        Tolerance passed to ``form_factor`` for near links.
    """

    relative: float
    absolute: float
    emitter_scale: float = 1.0
    receiver_scale: float = 1.0
    form_factor_tolerance: float = 1e-3

    @classmethod
    def from_tolerance(cls, tolerance):
        # The estimates are bounds, and the two sides err differently. An
        # emitter's error (centroid plus second moment) has no fixed sign and
        # is far below its bound q^3/6 (compact clusters have small third
        # moments): its scale barely moves B's error. A cluster receiver's
        # linear push-down of a convex kernel always errs low, so its errors
        # add up over the receiver's links. Measured on spot, woody and the
        # 8K sphere (docs/design.md): from (0.2, 0.2) to (0.0125, 0.25) the
        # links fell by 8 to 12% and the worst error halved.
        return cls(
            relative=tolerance,
            absolute=0.02 * tolerance,
            emitter_scale=0.0125,
            receiver_scale=0.25,
            form_factor_tolerance=min(1e-3, 0.01 * tolerance),
        )


@dataclass(frozen=True)
class SolidAngleOracle:
    """The paper's oracle (section 5.2, after Jensen and Buhler 2002), for
    comparison: open the receiver when the solid angle of the emitter seen from
    the receiver's extent varies by more than ``e1``, the emitter when its
    solid angle seen from the receiver exceeds ``e2``, and an emitter cluster
    whose projected-area ratio A'/A is below ``flatness``. Coefficients are
    those of the default oracle's links.
    """

    e1: float
    e2: float
    flatness: float = 0.5
    form_factor_tolerance: float = 1e-3


# ``retest`` skips a link whose badness provably stays below this: below 1
# by far more than the single-precision rounding of the oracle's estimates.
_RETEST_MARGIN = 0.999

# Kept coefficients are single precision (computed in double): their
# rounding (6e-8) is far below any tolerance, and memory and gather time halve.
COEF_DTYPE = np.float32
RUNS = ("cluster point", "cluster cubature", "leaf point", "leaf cubature", "near")

NODE_DTYPE = np.int32
"""Node indices of refinement candidates with the compiled kernels (2^31
nodes would be a billion triangles, far beyond memory)."""


@dataclass
class Links:
    """The link set of one solve, in five runs (``RUNS``): far links to
    cluster receivers (7 coefficients: value, gradients in position and
    normal) with a point-sampled or a 7-point emitter, the same to leaf
    receivers (the value only), and near links (form factors, leaf to leaf).

    Attributes
    ----------
    recv, emit : (k,) int32 (``NODE_DTYPE``)
        Node indices; run i is ``[bounds[i], bounds[i + 1])``, sorted by
        receiver within it when the links are kept (``arrange``). Half the
        bytes of int64, which every pass over the links reads (the gather of
        a 32K sphere's far links to cluster receivers 12.4 against 16.0 ms
        on one thread).
    bounds : (6,) int64
    cluster_coef : (7, 3, bounds[2]) float32
        Per coefficient, channel and link, per unit irradiance of the emitter
        (rows contiguous over links, as the gather wants).
    leaf_coef : (3, k - bounds[2]) float32
    by_receiver : bool
        Sorted by receiver within runs.
    dead : (k,) bool
        Links dropped by a local re-link (incremental mode): their
        coefficients are zero and they count for nothing.
    epoch : (k,) uint8
        Row of the ``History`` whose geometry each coefficient was computed
        at (incremental mode).
    reference : (2, 3, k - bounds[4]) float32 or None
        Each near link's ``near_estimate`` and its coefficient at the
        geometry the coefficient was computed at (incremental mode; None in
        the others): its staleness is the estimate's change since, and until
        it is recomputed its coefficient follows the estimate.
    badness, separation : (k,) float32
        For a far link with the centroid rule, at its epoch's geometry: an
        upper bound on its badness (``link_badness(..., bounds=True)``; inf
        where not known) and a lower bound on its separation, mm, from which
        ``retest`` proves that the oracle still accepts it as it is
        (incremental mode, from a whole-mesh update on; None before, in a
        merged set, and after an update that tests only some of the links).
    """

    recv: np.ndarray
    emit: np.ndarray
    bounds: np.ndarray
    cluster_coef: np.ndarray
    leaf_coef: np.ndarray
    by_receiver: bool = True
    dead: np.ndarray = None
    epoch: np.ndarray = None
    reference: np.ndarray = None
    badness: np.ndarray = None
    separation: np.ndarray = None

    def __post_init__(self):
        self.recv = np.ascontiguousarray(self.recv, dtype=NODE_DTYPE)
        self.emit = np.ascontiguousarray(self.emit, dtype=NODE_DTYPE)
        if self.dead is None:
            self.dead = np.zeros(self.recv.shape[0], dtype=bool)
        if self.epoch is None:
            self.epoch = np.zeros(self.recv.shape[0], dtype=np.uint8)
        self._live = None

    @property
    def count(self):
        """Live links (counted again only after ``kill``, which alone marks
        links dead: a pass over a pose's 4.8M links took 0.3-0.5 ms, several
        times a solve)."""
        if self._live is None:
            self._live = self.recv.shape[0] - int(np.count_nonzero(self.dead))
        return self._live

    def kill(self, idx):
        """Drop links ``idx``: zero coefficients, marked dead."""
        self.dead[idx] = True
        self._live = None
        kc = int(self.bounds[2])
        self.cluster_coef[:, :, idx[idx < kc]] = 0.0
        self.leaf_coef[:, idx[idx >= kc] - kc] = 0.0

    @property
    def kind(self):
        """Run of each link (k,) int64."""
        return np.repeat(np.arange(len(RUNS)), np.diff(self.bounds))

    @property
    def nbytes(self):
        arrays = (self.recv, self.emit, self.cluster_coef, self.leaf_coef, self.dead, self.epoch)
        return sum(a.nbytes for a in (*arrays, self.reference, self.badness, self.separation) if a is not None)


def arrange(n_leaves, far, cubature, near, by_receiver):
    """Links (without coefficients) from ``refine``'s output, in runs, and
    sorted by receiver within each run if ``by_receiver`` (for a gather by
    ``reduceat``, when the links are kept)."""
    if compiled.ENABLED:
        n = max(int(far[:, 0].max(initial=0)), int(near[:, 0].max(initial=0))) + 1
        recv, emit, bounds = compiled.arrange(far, cubature, near, n_leaves, n, by_receiver)
        return _without_coefficients(recv, emit, bounds, by_receiver)
    leaf = far[:, 0] < n_leaves
    kind = np.concatenate([2 * leaf + cubature, np.full(near.shape[0], 4)]).astype(np.int64)
    recv = np.concatenate([far[:, 0], near[:, 0]])
    emit = np.concatenate([far[:, 1], near[:, 1]])
    if by_receiver:
        n = int(recv.max(initial=0)) + 1
        key = kind * n + recv
        # An unstable sort of 32-bit keys is several times faster (SIMD), and
        # the order of a receiver's links does not matter.
        order = np.argsort(key.astype(np.int32) if len(RUNS) * n < 2**31 else key)
    else:
        order = np.argsort(kind.astype(np.uint8), kind="stable")
    bounds = np.searchsorted(kind[order], np.arange(len(RUNS) + 1))
    return _without_coefficients(recv[order], emit[order], bounds, by_receiver)


def _without_coefficients(recv, emit, bounds, by_receiver, arena=None):
    """``Links`` of arranged receivers, emitters and bounds, coefficients
    zero; or undefined, in buffers of ``arena`` (``arena.Arena``), for
    links used once and all computed."""
    k, kc = recv.shape[0], int(bounds[2])
    shapes = ((7, 3, kc), (3, k - kc))
    if arena is None:
        coef = tuple(np.zeros(shape, dtype=COEF_DTYPE) for shape in shapes)
    else:
        coef = tuple(arena.local(shape, COEF_DTYPE) for shape in shapes)
    return Links(recv, emit, bounds, *coef, by_receiver=by_receiver)


def concatenate(parts):
    """One link set of the live links of ``parts`` (a list of ``Links``),
    coefficients and epochs included, sorted by receiver within runs (so
    that it is gathered by runs, as a full link set is)."""
    n = max(int(p.recv.max(initial=0)) for p in parts) + 1
    if compiled.ENABLED:
        start = np.zeros(len(RUNS) * n + 1, dtype=np.int64)
        for p in parts:
            compiled.merge_count(p.recv, p.bounds, p.dead, n, start)
        np.cumsum(start, out=start)
        bounds = start[::n].copy()
        k, kc = int(bounds[-1]), int(bounds[2])
        out = np.empty((3, k), dtype=NODE_DTYPE)
        cluster = np.empty((7, 3, kc), dtype=COEF_DTYPE)
        leaf = np.empty((3, k - kc), dtype=COEF_DTYPE)
        reference = np.empty((2, 3, k - int(bounds[4])), dtype=np.float32)
        for p in parts:
            args = (p.recv, p.emit, p.epoch, p.bounds, p.dead, p.cluster_coef, p.leaf_coef, _references(p))
            compiled.merge_write(*args, n, start, out, cluster, leaf, reference)
        recv, emit, epoch = out[0], out[1], out[2].astype(np.uint8)
        return Links(recv, emit, bounds, cluster, leaf, by_receiver=True, epoch=epoch, reference=reference)
    run = np.concatenate([p.kind for p in parts])
    recv = np.concatenate([p.recv for p in parts])
    live = np.flatnonzero(~np.concatenate([p.dead for p in parts]))
    order = live[np.argsort(run[live] * n + recv[live], kind="stable")]
    bounds = np.searchsorted(run[order], np.arange(len(RUNS) + 1))
    # Each link's column in the coefficients of all parts side by side.
    kc = [int(p.bounds[2]) for p in parts]
    at_c, at_l = np.cumsum([0, *kc]), np.cumsum([0] + [p.recv.shape[0] - c for p, c in zip(parts, kc, strict=True)])
    column = np.concatenate(
        [
            np.r_[np.arange(c) + at_c[i], np.arange(p.recv.shape[0] - c) + at_l[i]]
            for i, (p, c) in enumerate(zip(parts, kc, strict=True))
        ]
    )
    k_c = int(bounds[2])
    cluster = np.concatenate([p.cluster_coef for p in parts], axis=-1)
    leaf = np.concatenate([p.leaf_coef for p in parts], axis=-1)
    # Each near link's column in the references side by side.
    b4 = [int(p.bounds[4]) for p in parts]
    at_n = np.cumsum([0] + [p.recv.shape[0] - b for p, b in zip(parts, b4, strict=True)])
    near = np.concatenate(
        [
            np.r_[np.zeros(b, np.int64), np.arange(p.recv.shape[0] - b) + at_n[i]]
            for i, (p, b) in enumerate(zip(parts, b4, strict=True))
        ]
    )
    reference = np.concatenate([_references(p) for p in parts], axis=-1)
    return Links(
        recv[order],
        np.concatenate([p.emit for p in parts])[order],
        bounds,
        np.ascontiguousarray(cluster[:, :, column[order[:k_c]]]),
        np.ascontiguousarray(leaf[:, column[order[k_c:]]]),
        by_receiver=True,
        epoch=np.concatenate([p.epoch for p in parts])[order],
        reference=np.ascontiguousarray(reference[:, :, near[order[int(bounds[4]) :]]]),
    )


def _references(links):
    """``links.reference``, or zeros where it has none (links made in a pose,
    or in another mode): no estimates, so they are recomputed at the next
    whole-mesh deformation."""
    if links.reference is not None:
        return links.reference
    return np.zeros((2, 3, links.recv.shape[0] - int(links.bounds[4])), np.float32)


def refine(tree, geom, material, oracle, start=None, consume=None, arena=FRESH):
    """Link set by level-synchronous refinement from (root, root), or from
    the candidate links ``start`` (receivers (k,), emitters (k,)).

    Every candidate link of a round is tested at once; those that fail open
    the larger of the receiver and the emitter that is over budget and not a
    leaf, and the children form the next round. Links whose nodes
    overlap (self links) always open; leaf pairs that fail become near links.
    With ``consume``, each round's links go to ``consume(links)`` instead, a
    ``Links`` in runs as ``arrange`` leaves them unsorted, and none are
    returned (the on-the-fly mode keeps no more than a round's); their
    arrays, and the rounds', are in buffers of ``arena`` (``arena.Arena``,
    with the compiled kernels; ``consume`` then computes every coefficient
    and keeps none of them).

    Returns
    -------
    far : (k, 2) int64
        (receiver, emitter) node pairs for point-sampled links.
    cubature : (k,) bool
        Far links whose leaf emitter takes the 7-point rule.
    near : (j, 2) int64
        (receiver, emitter) leaf pairs for form-factor links.
    candidates : int
        Links tested in all.
    """
    is_leaf = tree.is_leaf
    nchild = np.diff(tree.child_ptr)
    single = oracle_geometry(geom, oracle)
    r_cand, e_cand = (np.array([tree.root]), np.array([tree.root])) if start is None else start
    far, cub, near = [np.zeros((0, 2), dtype=np.int64)], [np.zeros(0, dtype=bool)], [np.zeros((0, 2), dtype=np.int64)]
    tested, parity = 0, 0
    if compiled.ENABLED:
        # Rounds append to arrays grown in place: joining per-round arrays
        # took a quarter of the refinement at 32K (50 MB copied to fresh pages).
        links = _no_links()
        # Candidates (and on-the-fly rounds' links) as 32-bit node indices:
        # half the memory traffic of the rounds, which at 131K triangles
        # stream 28M candidates.
        r_cand, e_cand = r_cand.astype(NODE_DTYPE), e_cand.astype(NODE_DTYPE)
    while r_cand.size:
        tested += r_cand.size
        if compiled.ENABLED:
            size = compiled.piece_size(r_cand.size)
            counts = np.zeros((-(-r_cand.size // size), 6), np.int64)
            action = arena.local(r_cand.size, np.int8)
            rounds = (tree, geom.radius, action, counts, size)
            mark = arena.mark()
            link_badness(single, is_leaf, r_cand, e_cand, material, oracle, rounds, arena=arena)
            arena.release(mark)  # the badness, once the round's actions are decided
            args = (r_cand, e_cand, action, tree.child_ptr, tree.children, counts, size)
            if consume is None:
                r_cand, e_cand = compiled.refine_round(*args, links)
            else:
                parity = 1 - parity
                arranged, (r_cand, e_cand) = compiled.refine_round_runs(*args, arena, parity)
                consume(_without_coefficients(*arranged, by_receiver=False, arena=arena))
                arena.release()
            continue
        bad_e, bad_r, cubature = link_badness(single, is_leaf, r_cand, e_cand, material, oracle)
        ok = (bad_e <= 1.0) & (bad_r <= 1.0)
        leaf_r, leaf_e = is_leaf[r_cand], is_leaf[e_cand]
        both = ~ok & leaf_r & leaf_e
        far.append(np.stack([r_cand[ok], e_cand[ok]], axis=1))
        cub.append(cubature[ok])
        near.append(np.stack([r_cand[both], e_cand[both]], axis=1))
        if consume is not None:
            consume(arrange(tree.n_leaves, far.pop(), cub.pop(), near.pop(), by_receiver=False))
        go = ~ok & ~both
        r, e = r_cand[go], e_cand[go]
        # Open the larger node (as in hierarchical radiosity), of those that
        # are over budget and can open; a leaf never (its link would vanish).
        size_e = np.where(is_leaf[e] | (bad_e[go] <= 1.0), -1.0, geom.radius[e])
        size_r = np.where(is_leaf[r] | (bad_r[go] <= 1.0), -1.0, geom.radius[r])
        open_e = ~is_leaf[e] & ((size_e >= size_r) | is_leaf[r])
        r1, e1 = _open(tree, nchild, r[open_e], e[open_e], side="emitter")
        r2, e2 = _open(tree, nchild, r[~open_e], e[~open_e], side="receiver")
        r_cand = np.concatenate([r1, r2])
        e_cand = np.concatenate([e1, e2])
    if compiled.ENABLED:
        return *links, tested
    return np.concatenate(far), np.concatenate(cub), np.concatenate(near), tested


def changed_links(bad_e, bad_r, cubature, cuts, head=None):
    """The tested far links (indices into the (k,) results of
    ``link_badness``) that the oracle now rejects or would give the other
    emitter rule, those of runs 1 and 3 (``cuts`` (6,): where the runs
    begin among the tested links) being the 7-point ones; only among
    ``head`` (k,) bool if given."""
    if compiled.ENABLED:
        # In pieces on all cores, each into its own part of ``out``.
        k = bad_e.shape[0]
        out, found = np.empty(k, np.int64), {}
        head = np.zeros(0, bool) if head is None else head

        def part(lo, hi):
            found[lo] = compiled.changed_links(bad_e, bad_r, cubature, cuts, head, lo, hi, out)

        compiled.parallel_map(part, k, compiled.piece_size(k, 1 << 20))
        return np.concatenate([out[lo : lo + n] for lo, n in sorted(found.items())] or [out[:0]])
    in_cubature = np.zeros(bad_e.shape[0], dtype=bool)
    in_cubature[cuts[1] : cuts[2]] = in_cubature[cuts[3] : cuts[4]] = True
    same = (bad_e <= 1.0) & (bad_r <= 1.0) & (cubature == in_cubature)
    if head is not None:
        same |= ~head
    return np.flatnonzero(~same)


def retest(links, head, moves, material, slack):
    """The far links of ``links`` among ``head`` (bounds[4],) bool that the
    oracle must test again (sorted indices): all but those whose bounds
    (``Links.badness``, ``Links.separation``) prove that it still accepts
    them with the centroid rule after their nodes' changes since their
    epoch (``History.moves`` (rows, n, 8)); those get bounds for the
    geometry now (their coefficients are recomputed at it). ``slack``: mm
    added to each link's motion for the single-precision rounding of the
    positions.

    The proof: the separation ``s`` from the receiver's poles shrinks by at
    most ``D``, the ends' relative shift plus the receiver's poles' shift
    from its turn plus both radii's changes; so the kernel's length
    ``1 / kappa`` by at most ``rho = s / (s - D)``; the transport at the
    closest approach (the budget's inverse) grows by at most
    ``rho^3 e^(sigma D)`` times the emitter's area ratio; the emitter's
    error (``q^3``) by ``rho^3`` and the receiver's (``q^2``, ``q``) by
    less, times their extents' ratios cubed. So the badness grows by at most
    ``rho^6 e^(sigma D) g_r g_e`` (``e^x <= 1 / (1 - x)``), and a link whose
    bound stays below ``_RETEST_MARGIN`` needs no test. 7-point links are
    always tested (the oracle may now give them the centroid rule)."""
    n_far = int(links.bounds[4])
    sigma = float(material.sigma_tr.max())
    if compiled.ENABLED:
        out = np.empty(n_far, np.int64)
        found = {}
        args = (links.recv, links.emit, links.epoch, links.badness, links.separation, head, links.bounds, moves)

        def part(lo, hi):
            found[lo] = compiled.retest(*args, sigma, slack, _RETEST_MARGIN, lo, hi, out)

        compiled.parallel_map(part, n_far)
        return np.concatenate([out[lo : lo + n] for lo, n in sorted(found.items())] or [out[:0]])
    idx = np.flatnonzero(head)
    point = ~(((links.bounds[1] <= idx) & (idx < links.bounds[2])) | (links.bounds[3] <= idx))
    h = links.epoch[idx].astype(np.int64)
    point &= h < moves.shape[0]
    h = np.minimum(h, moves.shape[0] - 1)
    a, b = moves[h, links.recv[idx]].astype(np.float64), moves[h, links.emit[idx]].astype(np.float64)
    D = np.linalg.norm(b[:, :3] - a[:, :3], axis=1) + a[:, 3] + a[:, 4] + b[:, 4] + slack
    s = links.separation[idx].astype(np.float64)
    x = sigma * D
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        rho = s / (s - D)
        bound = links.badness[idx] * (rho**6 * a[:, 5] * b[:, 5] / (1.0 - x))
    skip = point & (s - D > 1e-9) & (x < 0.5) & (bound <= _RETEST_MARGIN)
    at = idx[skip]
    links.badness[at] = (bound[skip] * (1.0 + 1e-6)).astype(np.float32)
    links.separation[at] = ((s - D)[skip] * (1.0 - 1e-6)).astype(np.float32)
    return idx[~skip]


def _no_links():
    """Empty far (k, 2), cubature (k,) and near (j, 2) arrays that own their
    data (``compiled.refine_round`` grows them in place)."""
    return np.empty((0, 2), np.int64), np.empty(0, bool), np.empty((0, 2), np.int64)


def link_badness(geom, is_leaf, r, e, material, oracle, round_counts=None, bounds=False, arena=FRESH):
    """``_link_badness`` in blocks small enough for the temporaries to stay
    in cache, in single precision: the oracle compares estimates with
    budgets, which need no more (and it runs twice as fast). With the
    compiled kernels, ``round_counts`` (the tree, its nodes' radii in double
    precision, an ``action`` (k,) int8 and ``counts`` (pieces, 6) to fill,
    the piece size) also has each piece decide and count its candidates'
    parts in their refinement round (in ``compiled.link_badness``'s pass, or
    ``compiled.round_counts`` after the solid-angle oracle) while its links
    are in cache.

    With ``bounds``, also each link's ``Links.badness`` and
    ``Links.separation`` (k,) float32 at this geometry, for ``retest``: the
    largest over channels of the centroid rule's emitter badness and of the
    receiver badness (inf where the nodes overlap, and for the solid-angle
    oracle, whose links are always re-tested), and the smallest separation
    from the receiver's poles. The results are in buffers of ``arena``
    (``arena.Arena``)."""
    k = r.shape[0]
    bad_e, bad_r, cubature = arena.local(k, np.float32), arena.local(k, np.float32), arena.local(k, bool)
    bound, separation = (np.empty(k, np.float32), np.empty(k, np.float32)) if bounds else (None, None)
    geom = oracle_geometry(geom, oracle)
    if round_counts is None:
        # No round to decide: an empty ``action`` tells the kernel so.
        n_leaves, child_ptr, radius64, action, size = 0, np.zeros(1, np.int64), np.empty(0), np.empty(0, np.int8), None
        counts = np.zeros((1, 6), np.int64)
    else:
        tree, radius64, action, counts, size = round_counts
        n_leaves, child_ptr = tree.n_leaves, tree.child_ptr

    def count(lo, hi):
        args = (r, e, bad_e, bad_r, cubature, is_leaf, radius64, child_ptr, n_leaves)
        compiled.round_counts(*args, lo, hi, counts[lo // size], action)

    if compiled.ENABLED and isinstance(oracle, Oracle):
        m = material
        # The material's derived arrays once per call, not once per block.
        transport, budget = m.alpha_prime / (4.0 * np.pi), oracle.absolute * m.total_diffuse_reflectance
        constants = tuple(np.asarray(x, np.float32) for x in (m.z_r, m.z_v, m.sigma_tr, transport, budget))
        scalars = tuple(np.float32(x) for x in (oracle.relative, oracle.emitter_scale, oracle.receiver_scale))
        table = geom.table(is_leaf)

        def part(lo, hi):
            compiled.link_badness(
                table, geom.normal, r[lo:hi], e[lo:hi],
                *constants, *scalars, bad_e[lo:hi], bad_r[lo:hi], cubature[lo:hi], n_leaves, radius64, child_ptr,
                action[lo:hi] if action.size else action, counts[lo // size if size else 0],
                None if bound is None else bound[lo:hi], None if bound is None else separation[lo:hi],
            )  # fmt: skip

        compiled.parallel_map(part, k, size)
        return (bad_e, bad_r, cubature, bound, separation) if bounds else (bad_e, bad_r, cubature)

    def block(lo, hi):
        out = _link_badness(geom, is_leaf, r[lo:hi], e[lo:hi], material, oracle)
        bad_e[lo:hi], bad_r[lo:hi], cubature[lo:hi] = out[:3]
        if bounds:
            bound[lo:hi], separation[lo:hi] = out[3:]

    _for_blocks(block, k, _BLOCK)
    if round_counts is not None:
        compiled.parallel_map(count, k, size)
    return (bad_e, bad_r, cubature, bound, separation) if bounds else (bad_e, bad_r, cubature)


class _Single:
    """The node geometry the oracle reads, in single precision."""

    def __init__(self, geom):
        for name in ("centroid", "normal", "radius", "area", "normal_spread"):
            setattr(self, name, getattr(geom, name).astype(np.float32))
        self._table = None

    def table(self, is_leaf):
        """Per node (n, 8): centroid, radius, area, leaf flag (1 or 0),
        normal spread, one 32-byte row on a 32-byte boundary, made once: the
        compiled oracle reads an emitter's from one cache line (four
        arrays took four)."""
        if self._table is None:
            n = self.radius.shape[0]
            buf = np.zeros(n * 8 + 8, dtype=np.float32)
            skip = (-buf.ctypes.data % 32) // 4
            t = buf[skip : skip + n * 8].reshape(n, 8)
            if compiled.ENABLED:
                args = (self.centroid, self.radius, self.area, is_leaf, self.normal_spread, t)
                compiled.parallel_map(lambda lo, hi: compiled.oracle_rows(*args, lo, hi), n)
            else:
                t[:, :3], t[:, 3], t[:, 4] = self.centroid, self.radius, self.area
                t[:, 5], t[:, 6] = is_leaf, self.normal_spread
            self._table = t
        return self._table


def oracle_geometry(geom, oracle):
    """``geom`` as ``link_badness`` reads it (single precision for the
    default oracle), converted once for callers that test many rounds."""
    if isinstance(oracle, SolidAngleOracle) or isinstance(geom, _Single):
        return geom
    return _Single(geom)


def _open(tree, nchild, r, e, side):
    """Replace each (r, e) by (r, child of e) or (child of r, e)."""
    node = e if side == "emitter" else r
    other = r if side == "emitter" else e
    counts = nchild[node]
    first = np.repeat(tree.child_ptr[node], counts)
    within = np.arange(first.size) - np.repeat(np.cumsum(counts) - counts, counts)
    kids = tree.children[first + within]
    rep = np.repeat(other, counts)
    return (rep, kids) if side == "emitter" else (kids, rep)


def _solid_angle_badness(geom, is_leaf, r, e, oracle):
    """``_link_badness`` for a ``SolidAngleOracle``: solid angles ``A / d^2``
    of the emitter from the receiver's centroid and from its near and far
    side."""
    d = np.linalg.norm(geom.centroid[e] - geom.centroid[r], axis=1)
    r_r = np.where(is_leaf[r], 0.0, geom.radius[r])
    sep = d - geom.radius[r] - geom.radius[e]
    overlap = ~(sep > 0)
    A = geom.area[e]
    with np.errstate(divide="ignore", invalid="ignore"):
        omega_e = np.minimum(A / sep**2, 2 * np.pi)
        spread = A * (1.0 / np.maximum(d - r_r, 1e-300) ** 2 - 1.0 / (d + r_r) ** 2)
    bad_e = omega_e / oracle.e2
    flat = np.where(is_leaf[e], 1.0, geom.flatness[e])
    bad_e = np.where(flat < oracle.flatness, np.maximum(bad_e, 2.0), bad_e)
    bad_r = np.minimum(spread, 2 * np.pi) / oracle.e1
    bad_e[overlap] = np.inf
    bad_r[overlap] = np.inf
    k = r.shape[0]
    return bad_e, bad_r, np.zeros(k, dtype=bool), np.full(k, np.inf, np.float32), np.zeros(k, np.float32)


def _link_badness(geom, is_leaf, r, e, material, oracle):
    """How far a far link (r, e) would be over the oracle's budget, on the
    emitter side and the receiver side (k,) each (at most 1 is acceptable,
    ``inf`` where the nodes overlap), and whether a leaf emitter needs the
    7-point rule rather than its centroid (k,) bool.

    Per channel, separations are measured from the receiver's real and virtual
    poles (z_r below and z_v above its centroid), the kernel's singularities,
    and the kernel varies on the length ``1 / kappa``, ``kappa = 3/sep +
    sigma_tr``: a node of radius r spans ``q = r kappa`` of it. A cluster
    emitter's error after its second-moment correction is about ``q^3 / 6``;
    a leaf emitter can instead take the 7-point rule, whose error is below
    ``0.1 (eta/2)^6``, ``eta = 2 r / sep`` (``form_factor``). A cluster
    receiver's error after the first-order push-down is about ``q^2 / 2``
    (the normal term moves a leaf's poles by up to ``z_v`` times the node's
    ``normal_spread``, which counts as its extent where larger); a leaf
    receiver's is zero (it is evaluated at its own centroid). The link's transport is bounded by a point sample at
    the closest approach.

    Also returns the bounds of ``link_badness(..., bounds=True)`` (k,) each.
    """
    if isinstance(oracle, SolidAngleOracle):
        return _solid_angle_badness(geom, is_leaf, r, e, oracle)
    w = np.take(geom.centroid, e, axis=0) - np.take(geom.centroid, r, axis=0)
    wN = np.einsum("kc,kc->k", w, np.take(geom.normal, r, axis=0))
    ww = np.einsum("kc,kc->k", w, w)
    radius_r, r_e = np.take(geom.radius, r), np.take(geom.radius, e)
    leaf_r = np.take(is_leaf, r)
    # A leaf receiver is one point (its centroid): only the emitter's extent counts.
    reach = np.where(leaf_r, 0.0, radius_r) + r_e
    spread = float(material.z_v.max()) * np.take(geom.normal_spread, r)
    r_r = np.where(leaf_r, 0.0, np.maximum(radius_r, spread))
    leaf_e = np.take(is_leaf, e)
    area = np.take(geom.area, e)
    k = r.shape[0]
    bad_e, bad_r = np.zeros(k, dtype=w.dtype), np.zeros(k, dtype=w.dtype)
    cubature = np.zeros(k, dtype=bool)
    overlap = np.zeros(k, dtype=bool)
    bad_point, least = np.zeros(k, dtype=w.dtype), np.full(k, 1e5, dtype=w.dtype)
    R_total = material.total_diffuse_reflectance
    for c in range(3):
        # Python floats, which keep single-precision arrays single.
        z_r, z_v, sigma = float(material.z_r[c]), float(material.z_v[c]), float(material.sigma_tr[c])
        near_r = np.sqrt(np.maximum(ww + 2.0 * z_r * wN + z_r**2, 0.0)) - reach
        near_v = np.sqrt(np.maximum(ww - 2.0 * z_v * wN + z_v**2, 0.0)) - reach
        sep = np.minimum(near_r, near_v)
        least = np.minimum(least, sep)
        over = ~(sep > 1e-9)  # touching counts as overlapping (and 3 / sep stays finite)
        overlap |= over
        sep = np.where(over, 1.0, sep)
        kappa = 3.0 / sep + sigma
        # A leaf takes the centroid (with its exact second moment) where that
        # is good enough, else the 7-point rule.
        # Ratios capped where any would fail anyway, so that no power
        # overflows single precision.
        q_e, q_r, eta = (np.minimum(x, 1e5) for x in (r_e * kappa, r_r * kappa, r_e / sep))
        # The scale is measured for the moments' estimate; the 7-point
        # rule's bound is a measured one already.
        err_point = oracle.emitter_scale * q_e**3 / 6.0
        err_cubature = 0.1 * eta**6 + np.minimum(sigma * r_e, 1e5) ** 6 / 720.0
        err_e = np.where(leaf_e, np.minimum(err_point, err_cubature), err_point)
        err_r = q_r**2 / 2.0
        # At the closest approach: the kernel there bounds it over both nodes.
        transport = (
            area
            * float(material.alpha_prime[c] / (4.0 * np.pi))
            * (pole_term(np.maximum(near_r, z_r), z_r, sigma) + pole_term(np.maximum(near_v, z_v), z_v, sigma))
        )
        # Budget per channel: relative to the link, or absolute against R_d total.
        budget = np.maximum(oracle.relative, float(oracle.absolute * R_total[c]) / np.maximum(transport, 1e-30))
        bad_e = np.maximum(bad_e, err_e / budget)
        # Whatever the budget, the receiver may span at most q = 5 of the
        # kernel's length: beyond that the linear push-down of e^{-q} is
        # meaningless (and can go negative).
        bad_r = np.maximum(bad_r, np.maximum(oracle.receiver_scale * err_r / budget, 0.2 * q_r))
        bad_point = np.maximum(bad_point, err_point / budget)
        cubature |= leaf_e & (err_point > budget)
    bad_e[overlap] = np.inf
    bad_r[overlap] = np.inf
    bound = np.where(overlap, np.inf, np.maximum(bad_point, bad_r))
    return bad_e, bad_r, cubature, bound.astype(np.float32), least.astype(np.float32)


def far_coefficients(
    tree, geom, triangles, r, e, cubature, material, gradients=True, out=None, dead=None, index=None, shift=0
):
    """Coefficients (7, 3, k) of far links (``Links.cluster_coef``), or
    (1, 3, k) without ``gradients`` (leaf receivers, evaluated at their own
    centroid); written into ``out`` if given; zero for links ``dead`` (k,)
    bool if given (``Links.kill``'s, without a pass of its own). With
    ``index`` (j,), only the links ``r[index]``, ``e[index]``, into the
    columns ``index - shift`` of ``out`` (which must be given; ``dead`` is
    not).

    An emitter is its centroid with a second-order correction from its second
    moment M, or, if ``cubature`` (bool, for all k links), its triangle's
    7-point rule; a cluster receiver's value takes the same correction from
    its own second moment (the mean over its leaves). For pole
    ``p = x + c N`` of the receiver, emitter point y with weight A, ``f`` the
    pole kernel at ``s = |y - p|`` and ``w = (y - p)/s``:

        value    = A [f + (f'' w.Mw + f'/s (tr M - w.Mw)) / 2]
        d/dx     = -A f' w            (the pole moves with x)
        d/dN     = -A c f' w          (and with the normal, by c)

    summed over the poles and points, times ``alpha'/(4 pi)``.
    """
    if index is not None and not compiled.ENABLED:
        out[:, :, index - shift] = far_coefficients(tree, geom, triangles, r[index], e[index], cubature, material,
                                                    gradients)  # fmt: skip
        return out
    k = r.shape[0] if index is None else index.shape[0]
    if out is None:
        out = np.empty((7 if gradients else 1, 3, k))
    if compiled.ENABLED:
        offset, z, sigma = pole_offsets(material)
        dead = np.zeros(0, bool) if dead is None else dead
        table = geom.far_table()
        in_order = np.zeros(0, np.int64)

        def part(lo, hi):
            if index is None:
                links, cols = (r[lo:hi], e[lo:hi], in_order, 0), out[:, :, lo:hi]
            else:
                links, cols = (r, e, index[lo:hi], int(shift)), out
            compiled.far_coefficients(
                *table, triangles, tree.order, *links, bool(cubature), bool(gradients), offset, z, sigma,
                material.alpha_prime / (4.0 * np.pi), POLE_CLEARANCE, dead[lo:hi], cols,
            )  # fmt: skip

        compiled.parallel_map(part, k)
        return out

    def block(lo, hi):
        rr, ee = r[lo:hi], e[lo:hi]
        if cubature:
            tri = triangles[np.take(tree.order, ee)]
            pts = (
                TRIANGLE_BARY[:, 0, None] * tri[:, None, 0]
                + TRIANGLE_BARY[:, 1, None] * tri[:, None, 1]
                + TRIANGLE_BARY[:, 2, None] * tri[:, None, 2]
            )
            w, M = np.take(geom.area, ee)[:, None] * TRIANGLE_W[None, :], None
        else:
            pts = np.take(geom.centroid, ee, axis=0)[:, None, :]
            w, M = np.take(geom.area, ee)[:, None], np.take(geom.second_moment, ee, axis=0)
        _sampled(
            np.take(geom.centroid, rr, axis=0),
            np.take(geom.normal, rr, axis=0),
            pts,
            w,
            np.take(geom.normal, ee, axis=0),
            M,
            material,
            out[:, :, lo:hi],
            np.take(geom.second_moment, rr, axis=0) if gradients else None,
        )

    # Blocks small enough for the temporaries to stay in cache (3x faster).
    _for_blocks(block, k, _BLOCK // 7 if cubature else _BLOCK)
    if dead is not None:
        out[:, :, dead] = 0.0
    return out


def _sampled(x, N, y, A, n_e, M, material, coef, M_r=None):
    """Far-link coefficients into ``coef`` (7, 3, k), or (1, 3, k) for values
    only, from emitter sample points y (k, q, 3) of weights A (k, q) on a
    plane of normal n_e (k, 3) (and, for single points, second moments
    M (k, 6)); with the receivers' second moments ``M_r`` (k, 6), the value
    is their leaves' mean to second order rather than the centroid's. The
    pole clearance from the emitter's plane is that of ``form_factor``
    (``dipole.POLE_CLEARANCE``).

    With ``D = y - x``, pole p at ``x + c_p N`` sees ``y`` at
    ``s^2 = |D|^2 - 2 c_p D.N + c_p^2``, so the per-point products are shared
    by the six poles, and the gradients need only two contractions over the
    points per channel (2.5 us -> 0.3 us per link, measured).
    """
    offset, z, sigma = pole_offsets(material)
    k = x.shape[0]
    D = np.moveaxis(y - x[:, None, :], -1, 0)  # (3, k, q)
    dd = D[0] * D[0] + D[1] * D[1] + D[2] * D[2]
    dN = D[0] * N[:, 0, None] + D[1] * N[:, 1, None] + D[2] * N[:, 2, None]
    dn = D[0] * n_e[:, 0, None] + D[1] * n_e[:, 1, None] + D[2] * n_e[:, 2, None]
    Nn = np.einsum("kc,kc->k", N, n_e)[:, None]
    if M is not None:
        # Quadratic forms of M with D and N, for w.Mw at every pole.
        Dk, Nk = D[:, :, 0], N.T
        MD = _sym_mul(M, Dk)
        MN = _sym_mul(M, Nk)
        DMD = np.sum(Dk * MD, axis=0)[:, None]
        DMN = np.sum(Dk * MN, axis=0)[:, None]
        NMN = np.sum(Nk * MN, axis=0)[:, None]
        trM = (M[:, 0] + M[:, 1] + M[:, 2])[:, None]
    if M_r is not None:
        # The receiver's second moment: its leaves' mean of the kernel's
        # second-order term, which the linear push-down misses (and which,
        # the kernel being convex, would make every cluster receiver err low).
        MrD = _sym_mul(M_r, D)
        MrN = _sym_mul(M_r, N.T)
        DrD = np.sum(D * MrD, axis=0)
        DrN = np.sum(D * MrN[:, :, None], axis=0)
        NrN = np.sum(N.T * MrN, axis=0)[:, None]
        trMr = (M_r[:, 0] + M_r[:, 1] + M_r[:, 2])[:, None]
    gradients = coef.shape[0] == 7
    scale = material.alpha_prime / (4.0 * np.pi)
    for ch in range(3):
        U = np.zeros(dd.shape)  # sum over the channel's poles of A f'/s
        cU = np.zeros(k)
        c2U = np.zeros(k)
        UN = np.zeros(dd.shape)  # sum of c A f'/s, for the normal gradient
        value = np.zeros(k)
        for p in (ch, ch + 3):
            c = offset[p]
            h = dn - c * Nn
            s2 = dd - 2.0 * c * dN + c * c + np.maximum((POLE_CLEARANCE * z[p]) ** 2 - h * h, 0.0)
            s = np.sqrt(s2)
            ss = sigma[p] * s
            ex = np.exp(-ss) * z[p]
            inv = 1.0 / s
            inv3 = inv * inv * inv
            f0 = ex * (1.0 + ss) * inv3
            f1 = -ex * (3.0 + ss * (3.0 + ss)) * inv3 * inv
            v = f0
            if M is not None or M_r is not None:
                f2 = ex * (12.0 + ss * (12.0 + ss * (5.0 + ss))) * inv3 * inv * inv
            if M is not None:
                wMw = (DMD - 2.0 * c * DMN + c * c * NMN) / s2
                v = v + 0.5 * (f2 * wMw + f1 * inv * (trM - wMw))
            if M_r is not None:
                wMw = (DrD - 2.0 * c * DrN + c * c * NrN) / s2
                v = v + 0.5 * (f2 * wMw + f1 * inv * (trMr - wMw))
            value += np.sum(A * v, axis=1)
            if not gradients:
                continue
            u = A * f1 * inv
            U += u
            UN += c * u
            su = u.sum(axis=1)
            cU += c * su
            c2U += c * c * su
        coef[0, ch] = scale[ch] * value
        if gradients:
            # d/dx = -sum A f' (D - c N)/s ; d/dN = -sum c A f' (D - c N)/s
            for j in range(3):
                coef[1 + j, ch] = scale[ch] * (cU * N[:, j] - np.sum(U * D[j], axis=1))
                coef[4 + j, ch] = scale[ch] * (c2U * N[:, j] - np.sum(UN * D[j], axis=1))
    return coef


def _sym_mul(M, v):
    """Symmetric 3x3 matrices M (k, 6) (xx, yy, zz, xy, xz, yz) times vectors
    v (3, k, ...) -> (3, k, ...)."""
    m = M.reshape(M.shape + (1,) * (v.ndim - 2)).swapaxes(0, 1) if v.ndim > 2 else M.T
    return np.stack(
        [
            m[0] * v[0] + m[3] * v[1] + m[4] * v[2],
            m[3] * v[0] + m[1] * v[1] + m[5] * v[2],
            m[4] * v[0] + m[5] * v[1] + m[2] * v[2],
        ]
    )


def near_coefficients(tree, triangles, geom, r, e, material, tolerance, out=None, spacing=None):
    """Form factors (3, j) of near links: emitter leaf triangle at the receiver
    leaf's centroid and normal (mm); written into ``out`` if given. With a
    ``spacing`` (mm), point samples that far apart instead
    (``form_factor_samples``; ``inf``: one, at the centroid, as
    ``form_factor_point``), which the paper's Table 5 compares."""
    if out is None:
        out = np.empty((3, r.shape[0]))
    if compiled.ENABLED:
        t = np.take(tree.order, e)
        side = None if spacing is None else sample_sides(np.take(triangles, t, axis=0), spacing)

        def part(lo, hi):
            if side is None:
                compiled_form_factor(
                    triangles, t[lo:hi], geom.centroid, r[lo:hi], geom.normal, material, tolerance, out[:, lo:hi]
                )
            else:
                args = (triangles, t[lo:hi], geom.centroid, r[lo:hi], geom.normal, material, side[lo:hi])
                compiled_form_factor_samples(*args, out[:, lo:hi])

        compiled.parallel_map(part, r.shape[0], compiled.CHUNK // 8)
        return out

    def block(lo, hi):
        tri = triangles[np.take(tree.order, e[lo:hi])]
        x = np.take(geom.centroid, r[lo:hi], axis=0)
        N = _unit(np.take(geom.normal, r[lo:hi], axis=0))
        if spacing is None:
            F = form_factor(tri, x, N, material, 1.0, tolerance)
        else:
            F = form_factor_samples(tri, x, N, material, spacing)
        out[:, lo:hi] = F.T

    _for_blocks(block, r.shape[0], _BLOCK // 2)
    return out


def near_estimate(geom, tri, r, e, material, reference=None, coef=None, fit=None):
    """A near link's coefficient estimated cheaply enough to tell how much it
    changed (its staleness): per channel (3, k) float32 (with ``coef`` (3,
    k) and ``fit``, zero where the estimate does not read ``coef`` within
    ``fit`` in every channel); or, with its ``reference`` (2, 3, k)
    (``Links.reference``), the largest relative change (k,) of the estimate
    from it over the channels (inf where not finite, or where the estimate
    or the reference is not positive), and into ``coef`` (3, k), where the
    change is finite, the reference's coefficient times the estimate's
    ratio to its own. Links r, e (k,) of leaves (dead ones must not be
    given a ``coef``); ``tri`` (L, 9) float32: the leaf triangles' corners
    (mm, tree order).

    A degenerate emitter (``form_factor``'s test) or a receiver without a
    normal has no estimate (NaN, so its change reads inf).

    Per pole, the solid angle of the emitter's triangle from the pole over
    the pole's height above its plane (``I_{-3}`` of the series form,
    ``form_factor``: the integral of ``z / s^3``), times the kernel's decay
    ``(1 + u) e^(-u)`` at the distance to the triangle's centroid. On the
    32K wobble's 376K near links it reads their exact coefficients within
    0.9% (0.1-0.4% at the median), and their change from one frame to the
    next within 4e-4 of it (the change 0.36% at the median); over seven
    frames within 1.3e-3 of a 2% change (docs/design.md, Modes)."""
    offset, z, sigma = (a.astype(np.float32) for a in pole_offsets(material))
    clearance = np.float32(POLE_CLEARANCE) * z
    k = r.shape[0]
    compare = reference is not None
    scale = (material.alpha_prime / (4.0 * np.pi)).astype(np.float32)
    if compiled.ENABLED:
        out = np.empty((1 if compare else 3, k), np.float32)
        ref = reference if compare else np.zeros((2, 3, 0), np.float32)
        into = np.zeros((3, 0), np.float32) if coef is None else coef
        flags = (np.float32(_DEGENERATE), ref, into, scale, np.float32(0.0 if fit is None else fit))
        args = (tri, *geom.far_table(), r, e, offset, z, sigma, clearance, *flags)
        compiled.parallel_map(lambda lo, hi: compiled.near_estimate(*args, lo, hi, out), k, compiled.CHUNK // 4)
        return out[0] if compare else out
    corner = np.take(tri, e, axis=0).astype(np.float64).T
    x, N = np.take(geom.centroid, r, axis=0).T, np.take(geom.normal, r, axis=0).T
    u = [[corner[3 * j + i] - x[i] for i in range(3)] for j in range(3)]
    edges = [[u[(j + 1) % 3][i] - u[j][i] for i in range(3)] for j in range(3)]
    plane = _cross_rows(edges[0], [-c for c in edges[2]])
    area2 = _dot(plane, plane) ** 0.5
    longest = np.max([_dot(w, w) for w in edges], axis=0)
    flat = ~(area2 > _DEGENERATE * longest) | ~(_dot(N, N) > 0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv_m = np.where(flat, np.nan, 1.0 / area2)
        centroid = [(u[0][i] + u[1][i] + u[2][i]) / 3.0 for i in range(3)]
        G = np.zeros((3, k))
        for p in range(6):
            w = [[u[j][i] - offset[p] * N[i] for i in range(3)] for j in range(3)]
            length = [_dot(v, v) ** 0.5 for v in w]
            num = _dot(w[0], _cross_rows(w[1], w[2]))
            den = (length[0] * length[1] * length[2] + _dot(w[0], w[1]) * length[2] + _dot(w[0], w[2]) * length[1]
                   + _dot(w[1], w[2]) * length[0])  # fmt: skip
            h = np.maximum(np.abs(num) * inv_m, clearance[p])  # NaN stays NaN
            c = [centroid[i] - offset[p] * N[i] for i in range(3)]
            t = sigma[p] * _dot(c, c) ** 0.5
            G[p % 3] += z[p] * 2.0 * np.arctan2(np.abs(num), den) / h * (1.0 + t) * np.exp(-t)
        if not compare:
            if coef is not None:
                G[:, ~np.all(np.abs(G * scale[:, None] - coef) <= fit * coef, axis=0)] = 0.0
            return G.astype(np.float32)
        then = reference[0].astype(np.float64)
        change = np.abs(G - then) / then
        bad = ~((then > 0) & np.isfinite(change))
        out = np.max(np.where(bad, np.inf, change), axis=0, initial=0.0)
        follow = np.isfinite(out)
        if coef is not None:
            coef[:, follow] = (reference[1][:, follow] * (G[:, follow] / then[:, follow])).astype(coef.dtype)
    return out


def near_reference(geom, tri, r, e, coef, material):
    """``Links.reference`` (2, 3, k) float32 of near links r, e (k,) whose
    coefficients ``coef`` (3, k) float32 were just computed: their
    estimates (``near_estimate``) and those coefficients. An estimate that
    reads its coefficient less closely than ``NEAR_FIT`` in any channel is
    zero (the link is recomputed at every whole-mesh deformation): its
    change then tracks the coefficient's poorly (where the kernel decays
    much across the triangle: large triangles, or skin's short diffusion
    length)."""
    return np.stack([near_estimate(geom, tri, r, e, material, coef=coef, fit=NEAR_FIT), coef])


def _cross_rows(a, b):
    """Cross product of three components (lists of (k,) arrays)."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _unit(n):
    """Normals with zero rows (degenerate leaves) replaced by +z: such
    receivers are overwritten by their neighbours' average afterwards."""
    out = n.copy()
    bad = ~(np.linalg.norm(n, axis=1) > 0.5)
    out[bad] = [0.0, 0.0, 1.0]
    return out


class History:
    """Node geometry at the updates whose coefficients are still in use
    (incremental mode): row h holds every node's centroid, normal and radius
    at the update where the links of epoch h (``Links.epoch``) got their
    coefficients, so each link is judged against the geometry it was
    computed at. Rows no live link uses are dropped (``compact``); when
    ``full`` (one row short of ``capacity``, kept for the update at hand),
    the oldest links move to the update at hand where both their ends are
    bitwise as they were (``unchanged``), the update recomputes the others,
    and their row goes.

    ``data`` (7, capacity, n) float32: centroid x, y, z, normal x, y, z and
    radius, one component per plane; ``extent`` (2, capacity, n) float32:
    area and normal spread (for ``moves``); ``corners`` (9, capacity, L)
    float32: each leaf triangle's vertices (tree order; x, y, z of the
    first, ...), for the near links (``relative_staleness``).
    """

    def __init__(self, geom, corners, capacity=16):
        self.data = np.empty((7, capacity, geom.centroid.shape[0]), dtype=np.float32)
        self.extent = np.empty((2, capacity, geom.centroid.shape[0]), dtype=np.float32)
        self.corners = np.empty((9, capacity, corners.shape[1]), dtype=np.float32)
        self.rows = 0
        self.live = None  # live links per row at the last compaction
        self.push(geom, corners)

    @property
    def full(self):
        return self.rows >= self.data.shape[1] - 1

    def push(self, geom, corners):
        """Add the current geometry (``corners`` (9, L): a row of
        ``History.corners``); returns its row (the new epoch)."""
        h = self.rows
        self.data[:, h] = components(geom)
        self.extent[:, h] = geom.area, geom.normal_spread
        self.corners[:, h] = corners
        self.rows += 1
        return h

    def unchanged(self, row, corners, tree):
        """Nodes (n,) bool all of whose leaf triangles are as in ``row``
        (bitwise, in the float32 kept): their geometry, and so a coefficient
        between two of them, is what it was then. ``corners`` (9, L): now."""
        moved = np.any(self.corners[:, row] != corners, axis=0)
        count = np.concatenate([[0], np.cumsum(moved)])
        return count[tree.leaf_hi] == count[tree.leaf_lo]

    def uses(self, parts):
        """Live links (rows,) of ``parts`` whose coefficients come from each
        row (as ``live`` keeps them from the last ``compact``)."""
        count = np.zeros(256, dtype=np.int64)
        for p in parts:
            if compiled.ENABLED:
                # In pieces on all cores, each into its own histogram.
                k = p.epoch.shape[0]
                size = compiled.piece_size(k, 1 << 20)
                counts = np.zeros((-(-k // size), 256), dtype=np.int64)

                def part(lo, hi, p=p, size=size, counts=counts):
                    compiled.epoch_count(p.epoch[lo:hi], p.dead[lo:hi], counts[lo // size])

                compiled.parallel_map(part, k, size)
                count += counts.sum(axis=0)
            else:
                count += np.bincount(p.epoch[~p.dead], minlength=256)
        return count[: self.rows]

    def compact(self, parts):
        """Drop the rows no live link of ``parts`` uses, renumbering epochs;
        the newest (the geometry now, which a solve with deferred links
        goes on from) stays."""
        count = self.uses(parts)
        used = count > 0
        used[-1] = True
        self.live = count[used]
        if used.all():
            return
        keep = np.flatnonzero(used)
        renumber = np.zeros(256, dtype=np.uint8)
        renumber[: self.rows] = np.cumsum(used) - 1
        for p in parts:
            # Dead links' rows may be gone: they take row 0 (and count for nothing).
            if keep.size == 1:
                p.epoch.fill(0)  # one row left (a whole-mesh update's): every epoch is 0
            elif compiled.ENABLED:
                compiled.parallel_map(lambda lo, hi, p=p: compiled.renumber_epochs(p.epoch, p.dead, renumber, lo, hi),
                                      p.epoch.shape[0], compiled.piece_size(p.epoch.shape[0], 1 << 20))  # fmt: skip
            else:
                p.epoch = np.where(p.dead, 0, renumber[p.epoch]).astype(np.uint8)
        # Rows move down in place, only those after the first dropped one
        # (copying every kept row through a temporary took 2-4% of a pose).
        for to, row in enumerate(keep):
            if to != row:
                self.data[:, to] = self.data[:, row]
                self.extent[:, to] = self.extent[:, row]
                self.corners[:, to] = self.corners[:, row]
        self.rows = keep.size

    def bodies(self, tree, geom, corners, rows, delta, turn):
        """The rigid bodies (``rigid.bodies``) of the motion since each of
        ``rows`` (list of int; the others get none) to ``geom`` and
        ``corners`` (9, L) now: each node's body since each row (rows n,)
        int32, numbered across rows (-1: none), their slack (G, 2) and their
        rotations (G, 3, 3); with no rows, all three empty."""
        if not rows:
            return np.zeros(0, dtype=np.int32), np.zeros((0, 2)), np.zeros((0, 3, 3))
        n = geom.radius.shape[0]
        body = np.full((self.rows, n), -1, dtype=np.int32)
        now = components(geom, np.float32)
        found = [None] * len(rows)

        def part(lo, hi):
            for i in range(lo, hi):
                then_corners, then = self.corners[:, rows[i]], self.data[:, rows[i]]
                found[i] = rigid.bodies(tree, then_corners, corners, then, now, delta, turn)

        compiled.parallel_map(part, len(rows), 1)
        slack, rotation, count = [np.zeros((0, 2))], [np.zeros((0, 3, 3))], 0
        for h, (label, s, R) in zip(rows, found, strict=True):
            body[h] = np.where(label >= 0, label + count, -1)
            slack.append(s)
            rotation.append(R)
            count += s.shape[0]
        return body.ravel(), np.concatenate(slack), np.concatenate(rotation)

    def motion(self, geom, material):
        """How far each node has moved since each row (rows, n), mm: centroid
        shift, radius change, and the poles' shift from its normal's turn."""
        if compiled.ENABLED:
            now, n = components(geom), geom.centroid.shape[0]
            out = np.empty((self.rows, n))
            args = (now, self.data, self.rows, float(material.z_v.max()), out)
            compiled.parallel_map(lambda lo, hi: compiled.motion(*args, lo, hi), n)
            return out
        d = components(geom)[:, None, :] - self.data[:, : self.rows]
        return (
            np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
            + np.abs(d[6])
            + float(material.z_v.max()) * np.sqrt(d[3] ** 2 + d[4] ** 2 + d[5] ** 2)
        )

    def moves(self, geom, material):
        """Each node's change since each row (rows, n, 8) float32, for
        ``retest``: its centroid's shift (3), its poles' shift from its
        normal's turn (``z_v |n - n_then|``), its radius change, and its
        growth: its area's ratio (at least 1) times the cube of the largest
        ratio (at least 1) of its radius and of its receiver extent
        ``max(radius, z_v normal_spread)`` (inf where one grew from zero);
        two more for a row of 32 bytes. Each rounded away from zero."""
        z_v = float(material.z_v.max())
        n = geom.radius.shape[0]
        out = np.zeros((self.rows, n, 8), dtype=np.float32)
        if compiled.ENABLED:
            now = components(geom)
            args = (now, geom.area, geom.normal_spread, self.data, self.extent, self.rows, z_v, out)
            compiled.parallel_map(lambda lo, hi: compiled.moves(*args, lo, hi), n)
            return out
        then, (then_area, then_spread) = self.data[:, : self.rows].astype(np.float64), self.extent[:, : self.rows]
        d = components(geom)[:, None, :] - then
        extent = np.maximum(geom.radius, z_v * geom.normal_spread)
        size = (
            _ratio(geom.radius, then[6]),
            _ratio(extent, np.maximum(then[6], z_v * then_spread.astype(np.float64))),
        )
        out[..., :3] = np.moveaxis(d[:3], 0, -1)
        out[..., 3] = z_v * np.sqrt(d[3] ** 2 + d[4] ** 2 + d[5] ** 2) * (1.0 + 1e-6)
        out[..., 4] = np.abs(d[6]) * (1.0 + 1e-6)
        out[..., 5] = _ratio(geom.area, then_area) * np.maximum(*size) ** 3 * (1.0 + 1e-6)
        return out


def _ratio(now, then):
    """``now / then``, at least 1 (inf where ``then`` is 0 and ``now`` not)."""
    then = then.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(now <= then, 1.0, now / then)


def components(geom, dtype=np.float64):
    """Node centroid, normal and radius as (7, n): one component per row
    (``NodeGeometry.components``)."""
    return geom.components(dtype)


def motion_reach(motion, material):
    """Each node's largest motion over the history's rows (``History.motion``
    (rows, n)) times the kernel's largest log-derivative (n,): a bound on
    the staleness it can give a link, shared by every link of a solve."""
    return (3.0 / float(material.z_r.min()) + float(material.sigma_tr.max())) * motion.max(axis=0)


def link_staleness(
    geom,
    corners,
    history,
    motion,
    reach,
    r,
    e,
    epoch,
    position,
    bounds,
    material,
    limit,
    bodies=None,
    exact=True,
    dead=None,
):
    """Staleness (k,) of links (r, e, epoch (k,) each) of a ``Links`` with
    run ``bounds``, at ``position`` (k,) in it (None: all of it, in order):
    from each end's motion (``staleness``; ``reach``: ``motion_reach``), and for links that this finds
    stale, from the ends' motion relative to each other: for links within
    one rigid body of ``bodies`` (``History.bodies``), the bound of every
    link of the body (``rigid.body_bound``) or the link's own
    (``rigid.rigid_bound``), the first within ``limit``, else
    ``relative_staleness`` (cluster receivers' gradients then follow the
    pair's turn, ``turn_gradients``). ``corners`` (9, L) float32: the leaf
    triangles now (a row of ``History.corners``). Unless ``exact``, a link
    that the relative test's change of distance and radii alone makes stale
    scores that part of it: the stale links are the same, their scores lower
    (what a budget ranks by wants them ``exact``). Returns the scores and how
    many of them are a body's bound; with ``dead`` (k,) bool (all the links,
    ``position`` None), the stale links (k,) bool (live, score above
    ``limit``) instead of the scores: without an update budget nothing
    else reads them (a byte a link, not eight)."""
    body, slack = (np.zeros(0, np.int32), np.zeros((0, 2))) if bodies is None else bodies[:2]
    whole = rigid.body_bound(slack, geom.radius.max(initial=0.0), material)
    if compiled.ENABLED:
        z_r, z_v, sigma = float(material.z_r.min()), float(material.z_v.max()), float(material.sigma_tr.max())
        now = components(geom, np.float32)
        then, hist_corners = history.data.reshape(7, -1), history.corners.reshape(9, -1)
        given = np.zeros(0, np.int64) if position is None else position
        k, decided, masked = r.shape[0], [], dead is not None
        if masked:
            score, stale = np.empty(0), np.empty(k, bool)
        else:
            score, stale, dead = np.empty(k), np.zeros(0, bool), np.zeros(0, bool)

        def part(lo, hi):
            decided.append(compiled.staleness(
                reach, motion, geom.radius, geom.centroid, r[lo:hi], e[lo:hi], epoch[lo:hi],
                given[lo:hi] if given.size else given, lo, int(bounds[4]), now, then, corners,
                hist_corners, body, slack, whole, z_r, z_v, sigma, float(limit), exact,
                score[lo:hi], dead, stale[lo:hi],
            ))  # fmt: skip

        compiled.parallel_map(part, k, compiled.piece_size(k, 1 << 16))
        return (stale if masked else score), sum(decided)
    score, close = _staleness(geom, motion, reach, r, e, epoch, material, limit)
    decided = 0
    if close.size and whole.size:
        n = geom.radius.shape[0]
        row = epoch[close].astype(np.int64) * n
        g = body[row + r[close]]
        one = (g >= 0) & (g == body[row + e[close]])
        at = close if position is None else position[close]
        bound = whole[np.maximum(g, 0), (at >= bounds[4]).astype(np.int64)]
        one &= bound <= limit
        score[close[one]] = bound[one]
        decided = int(np.count_nonzero(one))
    k = np.flatnonzero(score > limit)
    at = k if position is None else position[k]
    if k.size and body.size:
        n = geom.radius.shape[0]
        row = epoch[k].astype(np.int64) * n
        g = body[row + r[k]]
        one = np.flatnonzero((g >= 0) & (g == body[row + e[k]]))
        ri, ei = r[k[one]], e[k[one]]
        d = np.sqrt(((np.take(geom.centroid, ri, axis=0) - np.take(geom.centroid, ei, axis=0)) ** 2).sum(axis=1))
        args = (slack[g[one]], d, geom.radius[ri], geom.radius[ei], material, at[one] >= bounds[4])
        bound = rigid.rigid_bound(*args)
        by_body = bound <= limit
        decided += int(np.count_nonzero(by_body))
        score[k[one[by_body]]] = bound[by_body]
        rest = np.ones(k.size, dtype=bool)
        rest[one[by_body]] = False
        k, at = k[rest], at[rest]
    if k.size:
        args = (corners, history, r[k], e[k], epoch[k], material, at >= bounds[4])
        score[k] = relative_staleness(geom, *args, None if exact else limit)
    return (score if dead is None else ~dead & (score > limit)), decided


def staleness(geom, motion, reach, r, e, epoch, material, limit):
    """Estimated relative change (k,) of link coefficients since their epoch:
    the kernel's log-derivative ``3/d + sigma_tr`` times the motion of both
    ends (``History.motion``; d the centroid distance, at least the node
    radii plus z_r). Values that cannot exceed ``limit`` are left at a bound
    (d at its least, and then each node's largest motion over the rows,
    ``reach``: ``motion_reach``)."""
    return _staleness(geom, motion, reach, r, e, epoch, material, limit)[0]


def _staleness(geom, motion, reach, r, e, epoch, material, limit):
    """``staleness``, and the links (indices) that both of its bounds left
    to the test by distance."""
    n = motion.shape[1]
    z, sigma = float(material.z_r.min()), float(material.sigma_tr.max())
    # First the bound: most links of a pose end where nothing moved.
    out = np.take(reach, r) + np.take(reach, e)
    idx = np.flatnonzero(out > limit)
    if idx.size == 0:
        return out, idx
    ri, ei = np.take(r, idx), np.take(e, idx)
    row = np.take(epoch, idx).astype(np.int64) * n
    flat = motion.ravel()
    m = np.take(flat, row + ri) + np.take(flat, row + ei)
    bound = (3.0 / (np.take(geom.radius, ri) + np.take(geom.radius, ei) + z) + sigma) * m
    out[idx] = bound
    close = np.flatnonzero(bound > limit)
    if close.size:
        out[idx[close]] = _log_derivative(geom, np.take(ri, close), np.take(ei, close), material) * m[close]
    return out, idx[close]


def relative_staleness(geom, corners, history, r, e, epoch, material, near, limit=None):
    """Like ``staleness``, but from how the two ends moved relative to each
    other, since a rigid motion of both leaves a link's value as it was (and
    turns a cluster receiver's gradients with it: ``turn_gradients``). The
    relative motion, mm, is the change since the link's epoch of the
    ends' distance and radii, and of the poles relative to the other end
    (the normals against the centroid offset and against each other). For
    ``near`` links (k,) bool, whose leaf emitter is integrated over its
    triangle, it adds the change of the emitter's corners' distances and
    heights from the receiver and of its edges, so that a triangle's own
    shear, or a turn in its plane, counts. ``corners`` (9, L) float32: the
    leaf triangles now, as a row of ``History.corners``. With a ``limit``,
    links whose change of distance and radii alone exceeds it score that
    part (``link_staleness``)."""
    n = history.data.shape[2]
    row = epoch.astype(np.int64) * n
    now, then = components(geom, np.float32), history.data.reshape(7, -1)
    ends = []
    for x in (r, e):
        at = row + x
        ends.append([[np.take(now[i], x) for i in range(7)], [np.take(then[i], at) for i in range(7)]])
    invariants = []
    for a, b in zip(*ends, strict=True):
        d = [a[i] - b[i] for i in range(3)]
        invariants.append([_dot(d, d) ** 0.5, _dot(a[3:6], d), _dot(b[3:6], d), _dot(a[3:6], b[3:6]), a[6], b[6]])
    (d1, Nd1, nd1, Nn1, r1, e1), (d0, Nd0, nd0, Nn0, r0, e0) = invariants
    z = np.float32(material.z_v.max())
    scale = np.maximum(d1, r1 + e1 + np.float32(material.z_r.min()))
    m = np.abs(d1 - d0) + np.abs(r1 - r0) + np.abs(e1 - e0)
    log_derivative = 3.0 / scale + np.float32(material.sigma_tr.max())
    part = log_derivative * m
    m += z * ((np.abs(Nd1 - Nd0) + np.abs(nd1 - nd0)) / scale + np.abs(Nn1 - Nn0))
    k = np.flatnonzero(near)
    if k.size:
        receiver = [[c[k] for c in end] for end in ends[0]]
        m[k] += _corner_change(corners, history, e[k], epoch[k].astype(np.int64), receiver)
    score = log_derivative * m
    return score if limit is None else np.where(part > limit, part, score)


# Below this sine between a receiver's normal and the vector that fixes its
# pair frame's second axis, the frame turns too erratically to carry
# gradients: such a link is recomputed instead.
MIN_FRAME_SINE = 0.1


def turn_gradients(links, now, then, moved, body=None, rotation=None, stale=None):
    """Turn the position and normal gradients of ``links``' cluster-receiver
    links (runs 0 and 1) that have an end ``moved`` (n,) bool, in place, by
    the rotation that takes each link's pair frame in ``then`` to its pair
    frame in ``now``, node components (7, n) (``components``) of the last
    solve's geometry (a ``History`` row) and of this one's. The frame's
    first axis is the receiver's normal, its second the offset to the
    emitter (or, where that is nearly along the normal, the emitter's
    normal), less their part along the first. A rigid motion of both ends
    turns their frames, the gradients and the receiver's children alike, so
    the push-down gives what recomputed coefficients would; links whose
    ends moved relative to each other are recomputed anyway
    (``relative_staleness``). Links within one rigid body of ``body`` (n,)
    int32 (``History.bodies``, since ``then``; None: none) turn by the
    body's ``rotation`` (G, 3, 3) instead, what their frames would give.
    ``stale``: None, or which links (k,) bool are stale, to leave them
    unturned (their coefficients are to be recomputed).

    Returns (kc,) bool: the links whose frame is too ill-defined to turn
    them (``MIN_FRAME_SINE``); they are to be recomputed.
    """
    kc = int(links.bounds[2])
    bad = np.zeros(kc, dtype=bool)
    if kc == 0:
        return bad
    r, e, dead, coef = links.recv[:kc], links.emit[:kc], links.dead[:kc], links.cluster_coef
    if body is None:
        body, rotation = np.zeros(0, dtype=np.int32), np.zeros((0, 3, 3))
    left = np.zeros(0, bool) if stale is None else stale[:kc]
    if compiled.ENABLED:

        def part(lo, hi):
            compiled.turn_gradients(
                r, e, dead, moved, now, then, MIN_FRAME_SINE, body, rotation, left, coef, bad, lo, hi
            )

        compiled.parallel_map(part, kc, compiled.piece_size(kc))
        return bad
    live = ~dead & (moved[r] | moved[e])
    k = np.flatnonzero(live if stale is None else live & ~left)
    if body.size:
        g = body[r[k]]
        one = (g >= 0) & (g == body[e[k]])
        _turn(coef, k[one], rotation[g[one]])
        k = k[~one]
    F0, s0 = _pair_frames(then, r[k], e[k], np.zeros(k.size, dtype=bool))
    pick = s0 < MIN_FRAME_SINE
    if pick.any():
        F0[pick], s0[pick] = _pair_frames(then, r[k[pick]], e[k[pick]], np.ones(int(pick.sum()), dtype=bool))
    F1, s1 = _pair_frames(now, r[k], e[k], pick)
    ok = (s0 >= MIN_FRAME_SINE) & (s1 >= MIN_FRAME_SINE)
    bad[k[~ok]] = True
    _turn(coef, k[ok], np.einsum("kip,kiq->kpq", F1[ok], F0[ok]))
    return bad


def _turn(coef, k, Q):
    """Turn the gradients of links ``k`` (k,) in ``coef`` (7, 3, m) by ``Q`` (k, 3, 3)."""
    for block in (slice(1, 4), slice(4, 7)):
        g = coef[block][:, :, k].astype(np.float64)  # (3, 3 channels, k)
        coef[block, :, k] = np.einsum("kpq,qck->pck", Q, g)


def _pair_frames(src, r, e, pick):
    """Frames (k, 3, 3) of ``turn_gradients`` (rows: receiver normal, second
    axis, their cross product) from node components ``src`` (7, n), the
    second axis from the emitter's normal where ``pick`` (k,), and the sines
    (k,) between the normal and the vector the second axis came from."""
    a = src[3:6, r].T.astype(np.float64)
    v = np.where(pick[:, None], src[3:6, e].T, (src[0:3, e] - src[0:3, r]).T).astype(np.float64)
    na, nv = np.linalg.norm(a, axis=1), np.linalg.norm(v, axis=1)
    good = (na > 0) & (nv > 0)
    a = a / np.where(good, na, 1.0)[:, None]
    b = v - np.einsum("kc,kc->k", v, a)[:, None] * a
    nb = np.linalg.norm(b, axis=1)
    good &= nb > 0
    b = b / np.where(good, nb, 1.0)[:, None]
    sine = np.where(good, nb / np.where(good, nv, 1.0), 0.0)
    return np.stack([a, b, np.cross(a, b)], axis=1), sine


def _dot(a, b):
    """Sum over three components (lists of (k,) arrays)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _corner_change(corners, history, e, row, receiver):
    """Largest change (k,), mm, of near links' emitter corners' distances and
    heights (along the receiver's normal) from the receiver's centroid, and
    of the emitter's edges; ``receiver``: its components now and then."""
    L = history.corners.shape[2]
    flat = history.corners.reshape(9, -1)
    shapes = []
    for src, at, c in ((corners, e, receiver[0]), (flat, row * L + e, receiver[1])):
        u = [[np.take(src[3 * j + i], at) - c[i] for i in range(3)] for j in range(3)]
        edges = [[u[(j + 1) % 3][i] - u[j][i] for i in range(3)] for j in range(3)]
        shapes.append([_dot(w, w) ** 0.5 for w in u + edges] + [_dot(c[3:6], w) for w in u])
    out = np.zeros(e.shape[0], dtype=np.float32)
    for x1, x0 in zip(*shapes, strict=True):
        np.maximum(out, np.abs(x1 - x0), out=out)
    return out


def _log_derivative(geom, r, e, material):
    """``3/d + sigma_tr`` (k,): the kernel's relative change per mm of motion
    (d the centroid distance, at least the node radii plus z_r)."""
    dd = np.zeros(r.shape[0])
    for axis in geom.centroid.T:
        dd += (np.take(axis, r) - np.take(axis, e)) ** 2
    d = np.maximum(np.sqrt(dd), np.take(geom.radius, r) + np.take(geom.radius, e) + float(material.z_r.min()))
    return 3.0 / d + float(material.sigma_tr.max())
