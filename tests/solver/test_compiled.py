"""The compiled kernels (``addon.solver.compiled``, numba) against the numpy
code they stand in for, on the same inputs. The numpy code is itself tested
against independent references in the other modules (and the whole solver
suite runs on it too, in the bpy 4.2 environment, which has no numba)."""

import dataclasses
import itertools
import threading

import numpy as np
import pytest

import addon.solver.links as lk
from addon.solver import Material, SubsurfaceSolver, compiled, form_factor
from addon.solver.evaluate import emitter_table, gather, pull_up, push_down
from addon.solver.hierarchy import NodeGeometry, node_geometry
from addon.solver.hierarchy_clusters import build_cluster_tree

from .configs import near_field
from .meshes import ball, sun

pytestmark = pytest.mark.skipif(
    not compiled.ENABLED, reason="numba is not importable here (or WAXWORK_NUMPY_ONLY is set): only the numpy code runs"
)

MARBLE = Material.preset("marble")


def both(monkeypatch, fn, *args):
    """``fn(*args)`` with the compiled kernels, then with the numpy code."""
    out = fn(*args)
    monkeypatch.setattr(compiled, "ENABLED", False)
    try:
        return out, fn(*args)
    finally:
        monkeypatch.setattr(compiled, "ENABLED", True)


@pytest.fixture(scope="module")
def scene():
    v, f = ball(4)
    tree = build_cluster_tree(v, f)
    return v, f, tree, node_geometry(tree, v[f])


def test_refinement_chooses_the_same_links(monkeypatch, scene):
    """The oracle's decisions, and so the link sets, are the numpy code's
    (which computes them in single precision: a pair exactly on the budget
    could go either way, and none does here)."""
    _, _, tree, g = scene
    oracle = lk.Oracle.from_tolerance(0.1)
    a, b = both(monkeypatch, lambda: lk.refine(tree, g, MARBLE, oracle))
    for x, y in ((a[0], b[0]), (a[2], b[2])):
        assert x.shape == y.shape and x.shape[0] > 1000
        assert np.array_equal(x[np.lexsort(x.T)], y[np.lexsort(y.T)])
    order_a, order_b = np.lexsort(a[0].T), np.lexsort(b[0].T)
    assert np.array_equal(a[1][order_a], b[1][order_b])
    assert a[3] == b[3]


def test_arrangement_matches(monkeypatch, scene):
    """The same links in each run; by receiver within runs, or in the order
    given (then exactly the numpy code's)."""
    _, _, tree, g = scene
    far, cubature, near, _ = lk.refine(tree, g, MARBLE, lk.Oracle.from_tolerance(0.1))
    for by_receiver in (True, False):
        a, b = both(monkeypatch, lk.arrange, tree.n_leaves, far, cubature, near, by_receiver)
        assert np.array_equal(a.bounds, b.bounds)
        if not by_receiver:
            assert np.array_equal(a.recv, b.recv) and np.array_equal(a.emit, b.emit)
            continue
        for lo, hi in zip(a.bounds[:-1], a.bounds[1:], strict=True):
            assert np.all(np.diff(a.recv[lo:hi]) >= 0)
            pa = np.stack([a.recv[lo:hi], a.emit[lo:hi]], 1)
            pb = np.stack([b.recv[lo:hi], b.emit[lo:hi]], 1)
            assert np.array_equal(pa[np.lexsort(pa.T)], pb[np.lexsort(pb.T)])


def test_far_coefficients_match(monkeypatch, scene):
    """Every far-link rule: point or 7-point emitter, with gradients or the
    value only. The kernel's arithmetic is single precision, as the store
    the coefficients go to (measured within 2.5e-6 of the double-precision
    numpy code, 1e-6 of each row's largest)."""
    v, f, tree, g = scene
    far, _, _, _ = lk.refine(tree, g, MARBLE, lk.Oracle.from_tolerance(0.1))
    rng = np.random.default_rng(0)
    pick = far[rng.choice(far.shape[0], 4000, replace=False)]
    leaf_emitters = pick[tree.is_leaf[pick[:, 1]]]
    for r, e, cubature in ((pick[:, 0], pick[:, 1], False), (leaf_emitters[:, 0], leaf_emitters[:, 1], True)):
        dead = rng.random(r.shape[0]) < 0.2
        for gradients in (True, False):
            a, b = both(monkeypatch, lk.far_coefficients, tree, g, v[f], r, e, cubature, MARBLE, gradients)
            assert np.all(np.isfinite(a)) and np.abs(a).max() > 0
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-6 * np.abs(b).max())
            # Links marked dead come out zero, the others as they were.
            c, d = both(monkeypatch, lk.far_coefficients, tree, g, v[f], r, e, cubature, MARBLE, gradients, None, dead)
            for x in (c, d):
                assert np.all(x[:, :, dead] == 0.0)
            assert np.array_equal(c[:, :, ~dead], a[:, :, ~dead]) and np.array_equal(d[:, :, ~dead], b[:, :, ~dead])


def test_far_coefficients_through_indices(monkeypatch, scene):
    """With ``index``, the links ``r[index]``, ``e[index]`` go into the
    columns ``index - shift`` of the store, exactly as computing them alone
    and writing them there would (compiled and numpy alike), and the other
    columns keep what they held."""
    v, f, tree, g = scene
    far, _, _, _ = lk.refine(tree, g, MARBLE, lk.Oracle.from_tolerance(0.1))
    rng = np.random.default_rng(5)
    leaf_emitters = far[tree.is_leaf[far[:, 1]]][:6000]
    r, e = leaf_emitters[:, 0], leaf_emitters[:, 1]
    for (gradients, shift), cubature in itertools.product(((True, 0), (False, 1000)), (False, True)):
        # As a leaf run's links, from ``shift`` on (columns from 0).
        index = np.sort(rng.choice(np.arange(shift, r.shape[0]), 1500, replace=False))
        alone = lk.far_coefficients(tree, g, v[f], r[index], e[index], cubature, MARBLE, gradients)
        for numpy_only in (False, True):
            monkeypatch.setattr(compiled, "ENABLED", not numpy_only)
            store = np.full((7 if gradients else 1, 3, r.shape[0] - shift + 10), -1.0, np.float32)
            lk.far_coefficients(tree, g, v[f], r, e, cubature, MARBLE, gradients, store, index=index, shift=shift)
            kept = np.ones(store.shape[2], bool)
            kept[index - shift] = False
            assert np.all(store[:, :, kept] == -1.0)
            written = store[:, :, index - shift]
            if numpy_only:
                np.testing.assert_allclose(written, alone, rtol=1e-5, atol=2e-6 * np.abs(alone).max())
            else:
                assert np.array_equal(written, alone.astype(np.float32))
        monkeypatch.setattr(compiled, "ENABLED", True)


def test_changed_links_match(monkeypatch):
    """The tested links the oracle rejects or gives the other emitter rule,
    among all or among ``head``: the numpy code's, and by hand; enough
    links for the compiled pass to run in pieces, whose edges cut runs."""
    monkeypatch.setattr(compiled, "THREADS", 2)
    rng = np.random.default_rng(4)
    k = 2_500_000
    bad_e, bad_r = (rng.random(k).astype(np.float32) * 1.3 for _ in range(2))
    bad_e[::97] = np.inf
    cubature = rng.random(k) < 0.3
    cuts = np.array([0, 500_000, 900_000, 1_500_000, 2_050_000, k])
    head = rng.random(k) < 0.7
    in_cubature = np.zeros(k, bool)
    in_cubature[cuts[1] : cuts[2]] = in_cubature[cuts[3] : cuts[4]] = True
    assert compiled.piece_size(k, 1 << 20) < k
    expect = ~((bad_e <= 1) & (bad_r <= 1) & (cubature == in_cubature))
    for h in (None, head):
        a, b = both(monkeypatch, lk.changed_links, bad_e, bad_r, cubature, cuts, h)
        assert np.array_equal(a, b)
        assert np.array_equal(a, np.flatnonzero(expect if h is None else expect & head))
        assert 100 < a.size < k


def test_form_factors_match(monkeypatch):
    """Near-field configurations of every kind (``configs.near_field``):
    each is within its tolerance of the converged value, so the two are
    close (the quadratures differ: measured within 3e-4 at tolerance 1e-4)."""
    tri, x, N = near_field(np.random.default_rng(5), 3000)
    a, b = both(monkeypatch, lambda: form_factor(tri, x, N, MARBLE, 1.0, 1e-4))
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    big = b > 1e-12 * b.max()
    assert np.abs(a[big] / b[big] - 1).max() < 5e-3
    assert np.median(np.abs(a[big] / b[big] - 1)) < 1e-5


def test_sampled_form_factors_match(monkeypatch):
    """``form_factor_samples``' kernel against its numpy code: the same
    samples, summed in another order."""
    from addon.solver.form_factor import form_factor_samples

    tri, x, N = near_field(np.random.default_rng(6), 400, log10_diam=(-1, 1.3))
    for spacing in (np.inf, 0.7, 0.15):
        a, b = both(monkeypatch, lambda h=spacing: form_factor_samples(tri, x, N, MARBLE, h))
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-300)


def test_plain_arithmetic_exponentials_logarithms_and_arctangents():
    """The vectorisable functions the oracle, the far coefficients and the
    series form use, against numpy's, over the ranges they meet and beyond:
    within a few units in the last place; beyond ``exp``'s clamp the value
    stays tiny and positive, and a logarithm of anything but a positive
    normal number is NaN (the series then hands over to the quadrature)."""
    rng = np.random.default_rng(7)
    n = 20000
    x = np.concatenate([rng.uniform(0.0, 750.0, n // 2), np.exp(rng.uniform(-40.0, 6.0, n // 2)), [0.0]])
    k = x.size
    out, bits = np.empty(k), np.empty((2, k), np.int64)
    compiled._exp_into(x, out, bits, k)
    kept = x <= 700.0
    np.testing.assert_allclose(out[kept], np.exp(-x[kept]), rtol=3e-15)
    assert np.all((out[~kept] > 0.0) & (out[~kept] < 1e-300))
    x32 = x.astype(np.float32)
    e32 = np.array([float(np.float32(p) * np.int32(b).view(np.float32)) for p, b in map(compiled._exp_parts, x32)])
    kept = x32 <= 87.0
    np.testing.assert_allclose(e32[kept], np.exp(-x32[kept].astype(np.float64)), rtol=4e-7)
    assert np.all((e32[~kept] > 0.0) & (e32[~kept] < 2e-38))

    y = np.concatenate([np.exp(rng.uniform(-700.0, 700.0, n)), 1.0 + rng.uniform(-1e-9, 1e-9, n), [1.0, 0.0, -1.0]])
    y = np.concatenate([y, [np.inf, np.nan, 1e-310]])
    k = y.size
    out, bits = np.empty(k), np.empty((2, k), np.int64)
    compiled._log_into(y, out, bits, k)
    good = np.isfinite(y) & (y >= 2.3e-308)
    np.testing.assert_allclose(out[good], np.log(y[good]), rtol=5e-16, atol=1e-300)
    assert np.all(np.isnan(out[~good]))

    b = np.exp(rng.uniform(-30.0, 30.0, n))
    a = rng.standard_normal(n) * np.exp(rng.uniform(-30.0, 30.0, n))
    a[:4] = [0.0, -0.0, b[2], -b[3]]
    out = np.empty(n)
    compiled._atan2_into(b, a, out, n)
    np.testing.assert_allclose(out, np.arctan2(b, a), rtol=5e-16)

    # Single precision, as the series form's float32 lanes use them.
    y32 = np.exp(rng.uniform(-80.0, 80.0, n)).astype(np.float32)
    y32 = np.concatenate([y32, np.float32([1.0, 0.0, -1.0, np.inf, np.nan, 1e-40])])
    k = y32.size
    out32, bits32 = np.empty(k, np.float32), np.empty((2, k), np.int32)
    compiled._log32_into(y32, out32, bits32, k)
    good = np.isfinite(y32) & (y32 >= np.finfo(np.float32).tiny)
    np.testing.assert_allclose(out32[good], np.log(y32[good].astype(np.float64)), rtol=3e-7, atol=2e-7)
    assert np.all(np.isnan(out32[~good]))
    b32 = np.exp(rng.uniform(-30.0, 30.0, n)).astype(np.float32)
    a32 = (rng.standard_normal(n) * np.exp(rng.uniform(-30.0, 30.0, n))).astype(np.float32)
    a32[:4] = [0.0, -0.0, b32[2], -b32[3]]
    out32 = np.empty(n, np.float32)
    compiled._atan2_32_into(b32, a32, out32, n)
    np.testing.assert_allclose(out32, np.arctan2(b32.astype(np.float64), a32.astype(np.float64)), rtol=3e-7)


def _series_lanes(rng, m, material):
    """The series form's inputs for the six poles of ``m`` near-field
    configurations (``configs.near_field``), as ``compiled.form_factor``
    lays them out: per edge the pole's signed distance to the edge's line
    ``R`` and its first vertex's place along it ``t1``, the edge lengths, the
    height (at least half the pole's depth), ``sigma``, the farthest vertex's
    distance and the area."""
    tri, x, N = near_field(rng, m)
    V, E = tri, np.roll(tri, -1, axis=1) - tri
    L = np.linalg.norm(E, axis=2)
    u = E / L[..., None]
    c = np.cross(E[:, 0], V[:, 2] - V[:, 0])
    area = 0.5 * np.linalg.norm(c, axis=1)
    c /= 2.0 * area[:, None]
    m_in = np.cross(c[:, None, :], u)
    out = []
    for z, offset, sigma in zip([*material.z_r, *material.z_v], [*-material.z_r, *material.z_v],
                                [*material.sigma_tr] * 2, strict=True):  # fmt: skip
        P = x + offset * N
        R = np.einsum("mkc,mkc->km", m_in, P[:, None, :] - V)
        t1 = np.einsum("mkc,mkc->km", u, V - P[:, None, :])
        h = np.maximum(np.abs(np.einsum("mc,mc->m", c, P - V[:, 0])), 0.5 * z)
        far = np.sqrt((np.linalg.norm(V - P[:, None], axis=2) ** 2).max(axis=1))
        out.append((R, t1, L.T, h, np.full(m, sigma), far, area))
    R, t1, L, h, sigma, far, area = (np.concatenate(a, axis=-1) for a in zip(*out, strict=True))
    keep = (sigma * far <= 8.0) & (area > 1e-12 * L.max(axis=0) ** 2)
    return [np.ascontiguousarray(a[..., keep]) for a in (R, t1, L, h, sigma, far, area)]


@pytest.mark.parametrize("tol", [1e-4, 1e-3])
def test_single_precision_series_where_its_rounding_allows(tol):
    """The series form's float32 lanes against its float64 ones, on the
    poles that ``compiled.form_factor`` gives to float32 (rounding bound
    ``_SERIES32_KAPPA``): within a tenth of the tolerance. Of these poles
    (triangles from 1 um to 10 m) 42% qualify at 1e-3 and 11% at 1e-4 (all
    of the 32K wobble's near links at 1e-3); and the bound is not vacuous:
    among the poles it refuses, float32 errs by more than the tolerance."""
    R, t1, L, h, sigma, far, area = _series_lanes(np.random.default_rng(11), 20000, MARBLE)
    n, T = h.size, 30
    v64 = np.empty(n)
    compiled._series_block(n, np.ones(n), R, t1, L, h, sigma, far, area, tol, T, np.empty((28, n)),
                           np.empty((T + 2, n)), np.empty(n), np.empty((2, n), np.int64), v64)  # fmt: skip
    f = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    v32 = np.empty(n, np.float32)
    compiled._series_block32(n, f(R / far), f(t1 / far), f(L / far), f(h / far), f(sigma * far), f(area / far**2),
                             tol, T, np.zeros((29, n), np.float32), np.zeros((T + 2, n), np.float32),
                             np.zeros((2, n), np.int32), v32)  # fmt: skip
    v32 = v32 / far
    both = np.isfinite(v64) & np.isfinite(v32)
    assert both.mean() > 0.95
    # As the kernel bounds it: e^{2u} <= (1 - u/4)^-8 for u < 4.
    decay = np.maximum(1.0 - 0.25 * sigma * far, 0.0) ** 8
    single = both & (L.sum(axis=0) * far <= compiled._SERIES32_KAPPA * tol * area * decay)
    err = np.abs(v32[both] / v64[both] - 1.0)
    assert single.mean() > (0.3 if tol == 1e-3 else 0.05)
    assert err[single[both]].max() <= 0.1 * tol
    assert err[~single[both]].max() > tol


@pytest.mark.parametrize("c", [1, 7])
def test_gather_matches(monkeypatch, c):
    """Sorted (runs of one receiver) and unsorted."""
    rng = np.random.default_rng(3)
    n, k = 50, 5000
    recv, emit = np.sort(rng.integers(0, n, k)), rng.integers(0, n, k)
    rows = rng.random((c, 3, k)).astype(np.float32)
    E = rng.random((3, n)).astype(np.float32)
    starts = np.flatnonzero(np.r_[True, recv[1:] != recv[:-1]])
    for s in (starts, None):
        a, b = both(monkeypatch, lambda s: gather(recv, emit, rows, E, np.zeros((n, c, 3)), s), s)
        np.testing.assert_allclose(a, b, rtol=1e-5)


def test_emitter_table_matches(monkeypatch):
    """Means, centroids and first moments, under a random light (the nodes
    in pieces on two threads)."""
    v, f = ball(3)
    s = SubsurfaceSolver(v, f, MARBLE)
    E = np.random.default_rng(5).random((len(f), 3))
    E_node = pull_up(s.tree, s.geom, E)
    monkeypatch.setattr(compiled, "THREADS", 2)
    monkeypatch.setattr(compiled, "piece_size", lambda n, chunk=None: max(1, -(-n // 3)))
    a, b = both(monkeypatch, emitter_table, s.tree, s.geom, E, E_node, 2.0)
    assert np.abs(b[s.tree.n_leaves :, 7:]).max() > 0.1
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6 * np.abs(b).max())


@pytest.mark.parametrize("c", [1, 7])
def test_gather_with_moments_matches(monkeypatch, c):
    """The irradiance receivers see of cluster emitters (``gather_seen`` for
    leaf receivers, the gradient rows for clusters), sorted and unsorted,
    with moments large enough to clamp some at zero."""
    rng = np.random.default_rng(4)
    n, k = 50, 5000
    recv, emit = np.sort(rng.integers(0, n, k)), rng.integers(0, n, k)
    rows = rng.random((c, 3, k)).astype(np.float32)
    E = rng.random((3, n)).astype(np.float32)
    moments = np.zeros((n, 16), np.float32)
    moments[:, :3] = E.T
    moments[:, 4:7] = rng.uniform(-10.0, 10.0, (n, 3))
    moments[n // 2 :, 7:] = rng.uniform(-0.3, 0.3, (n - n // 2, 9))
    pole = np.float32([[0.2, 0.5, 1.0], [0.1, 0.3, 0.5]])
    starts = np.flatnonzero(np.r_[True, recv[1:] != recv[:-1]])
    for s in (starts, None):
        a, b = both(
            monkeypatch, lambda s: gather(recv, emit, rows, E, np.zeros((n, c, 3)), s, None, (moments, pole)), s
        )
        np.testing.assert_allclose(a, b, rtol=1e-5)
        plain = gather(recv, emit, rows, E, np.zeros((n, c, 3)), s)
        assert np.abs(a - plain).max() > 1e-2 * np.abs(plain).max()


def test_node_tables_match(monkeypatch, scene):
    """The rows the kernels read of each node (``NodeGeometry.components``
    in both precisions, ``far_table``, the oracle's table), byte for byte."""
    _, _, tree, g = scene

    def tables():
        fresh = NodeGeometry(g.area, g.centroid, g.normal, g.flatness, g.radius, g.second_moment, g.normal_spread)
        oracle = lk.oracle_geometry(fresh, lk.Oracle.from_tolerance(0.1)).table(tree.is_leaf)
        return [fresh.components(), fresh.components(np.float32), *fresh.far_table(), oracle]

    a, b = both(monkeypatch, tables)
    assert all(x.dtype == y.dtype and x.tobytes() == y.tobytes() for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("hierarchy", ["clusters", "subdivision"])
def test_node_geometry_matches(monkeypatch, hierarchy):
    """Every node's area, centroid, normal, flatness, radius, second moment
    and normal spread, with a zero-area leaf and a folded pair among the
    faces."""
    v, f = ball(3)
    v = v.copy()
    v[f[0, 1]] = v[f[0, 0]]
    v[f[5, 2]] = v[f[5, 0]] + 0.5 * (v[f[5, 1]] - v[f[5, 0]])
    s = SubsurfaceSolver(v, f, MARBLE, hierarchy=hierarchy)
    a, b = both(monkeypatch, node_geometry, s.tree, s._triangles_mm)
    assert hierarchy == "subdivision" or (a.area == 0).any()
    for name in ("area", "centroid", "radius"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-9, err_msg=name)
    # The numpy code's prefix sums lose a sliver's area (1e-15 mm^2) and
    # cancel to about 1e-11 of the squared coordinates (mm^2), and a closed
    # surface's area vector to about 1e-13 of its area, where its direction
    # means nothing; the kernels sum directly.
    sized = b.area > 1e-9 * b.area.max()
    np.testing.assert_allclose(a.flatness[sized], b.flatness[sized], rtol=1e-9, atol=1e-12)
    scale = np.abs(b.centroid).max() ** 2
    np.testing.assert_allclose(a.second_moment[sized], b.second_moment[sized], rtol=1e-9, atol=1e-10 * scale)
    oriented = b.flatness > 1e-9
    np.testing.assert_allclose(a.normal[oriented], b.normal[oriented], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(a.normal_spread[oriented], b.normal_spread[oriented], rtol=1e-9, atol=1e-9)
    assert b.normal_spread.max() > 1.0


def _bumped(steps, height, E=None):
    """An incremental solver on a grid whose corner a bump raises by
    ``height`` mm more at each of ``steps`` solves (parts, dead links and
    several epochs kept); with its irradiance and last B."""
    from .meshes import grid
    from .test_subsurface import _bump

    v, f = grid(16, size=60.0)
    E = np.ones((len(f), 3)) if E is None else E(len(f))
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    B = s.face_radiosity(E)
    for k in range(1, steps + 1):
        s.update_geometry(_bump(v, height * k))
        B = s.face_radiosity(E)
    return s, v, E, B


def test_concatenate_matches(monkeypatch):
    """Merging the parts of an incremental solve (dead links among them, and
    several epochs) gives the same links, coefficients and epochs, sorted by
    receiver within runs, and the same radiosity."""
    s, _, E, B = _bumped(4, 0.5)
    parts = s._links
    assert len(parts) > 2 and any(p.dead.any() for p in parts) and max(int(p.epoch.max()) for p in parts) > 0
    a, b = both(monkeypatch, lk.concatenate, parts)
    for name in ("recv", "emit", "bounds", "epoch", "cluster_coef", "leaf_coef", "reference"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.count == sum(p.count for p in parts) and not a.dead.any()
    # Each near link's reference goes with it (zeros from parts without any).
    before = {}
    for p in parts:
        b4 = int(p.bounds[4])
        for j in np.flatnonzero(~p.dead[b4:]):
            before[(int(p.recv[b4 + j]), int(p.emit[b4 + j]))] = lk._references(p)[:, :, j]
    b4 = int(a.bounds[4])
    assert len(before) == a.recv.shape[0] - b4 > 0
    for j in range(0, a.recv.shape[0] - b4, 97):
        np.testing.assert_array_equal(a.reference[:, :, j], before[(int(a.recv[b4 + j]), int(a.emit[b4 + j]))])
    for run in range(len(lk.RUNS)):
        r = a.recv[a.bounds[run] : a.bounds[run + 1]]
        assert np.all(np.diff(r) >= 0)
    np.testing.assert_allclose(s._evaluate([a], pull_up(s.tree, s.geom, E), E), B, rtol=1e-5)


def test_near_estimate_matches(monkeypatch):
    """A wobbled incremental solve's near links: their estimates, which of
    them fit their coefficients, their change from their references (inf
    where a reference is zero) and the coefficients that follow them,
    compiled and in numpy (single against double precision, and the
    compiled code's own exponential and arc tangent)."""
    from .test_subsurface import _wobbled

    v, f = ball(4)
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    s.update_geometry(_wobbled(v, 2))
    p = s._links[0]
    b, kc = int(p.bounds[4]), int(p.bounds[2])
    r, e, rows = p.recv[b:], p.emit[b:], s._corner_rows()
    reference = p.reference.copy()
    assert 0 < np.count_nonzero(reference[0, 0] == 0) < r.size

    def run():
        coef = np.zeros((3, r.size), np.float32)
        estimate = lk.near_estimate(s.geom, rows, r, e, MARBLE)
        fitted = lk.near_reference(s.geom, rows, r, e, p.leaf_coef[:, b - kc :].copy(), MARBLE)
        return estimate, fitted, lk.near_estimate(s.geom, rows, r, e, MARBLE, reference, coef), coef

    (g1, r1, c1, f1), (g2, r2, c2, f2) = both(monkeypatch, run)
    np.testing.assert_allclose(g1, g2, rtol=5e-5)
    # Which estimates fit their coefficients (none exactly on the bound here).
    assert np.array_equal(r1[0] == 0, r2[0] == 0) and 0 < np.count_nonzero(r1[0, 0]) < r.size
    np.testing.assert_allclose(r1, r2, rtol=5e-5)
    assert np.array_equal(np.isinf(c1), np.isinf(c2)) and np.array_equal(c1 == 0, c2 == 0)
    finite = np.isfinite(c1)
    np.testing.assert_allclose(c1[finite], c2[finite], rtol=1e-3, atol=2e-6)
    np.testing.assert_allclose(f1, f2, rtol=1e-4, atol=1e-12)


def test_budget_priority_matches(monkeypatch):
    """The priority a budget ranks stale links by (staleness times share of
    the receiver's radiosity), on an incremental solve's parts."""
    from .test_subsurface import _bump

    s, v, E, _ = _bumped(0, 0.0, lambda F: np.random.default_rng(2).uniform(0.5, 1.5, (F, 3)))
    s.update_geometry(_bump(v, 2.0))
    parts = s._links
    rng = np.random.default_rng(3)
    stale = [rng.random(p.recv.shape[0]) < 0.3 for p in parts]
    score = [rng.random(p.recv.shape[0]) for p in parts]
    a, b = both(monkeypatch, s._priority, parts, stale, score, pull_up(s.tree, s.geom, E))
    for (ia, pa), (ib, pb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_allclose(pa, pb, rtol=1e-6)
        assert pa.size and (pa > 0).mean() > 0.9


def test_history_motion_and_uses_match(monkeypatch):
    """Each node's motion since each kept geometry (the staleness' input)
    and the live links per row, in pieces on two threads (three pieces
    each, so that one thread takes two)."""
    from types import SimpleNamespace

    from .test_subsurface import _bump

    monkeypatch.setattr(compiled, "THREADS", 2)
    monkeypatch.setattr(compiled, "piece_size", lambda n, chunk=None: max(1, -(-n // 3)))
    s, v, _, _ = _bumped(3, 0.7)
    s.update_geometry(_bump(v, 3.0) * 1.01)
    history = s._history
    assert history.rows > 1
    a, b = both(monkeypatch, history.motion, s.geom, MARBLE)
    assert a.shape == b.shape == (history.rows, s.tree.n_nodes) and a.max() > 0
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    rng = np.random.default_rng(7)
    parts = [
        SimpleNamespace(epoch=rng.integers(0, history.rows, k).astype(np.uint8), dead=rng.random(k) < 0.3)
        for k in (1000, 4, 0)
    ]
    c, d = both(monkeypatch, history.uses, parts)
    expected = sum(np.bincount(p.epoch[~p.dead], minlength=history.rows) for p in parts)
    assert np.array_equal(c, expected) and np.array_equal(d, expected) and c.sum() > 0


def test_retest_and_history_moves_match(monkeypatch):
    """Each node's change since each kept geometry, and the far links whose
    bounds prove the oracle's answer (in pieces on two threads), with the
    compiled kernels and the numpy code: the same links skip, and their new
    bounds agree."""
    from .test_subsurface import _wobbled

    monkeypatch.setattr(compiled, "THREADS", 2)
    monkeypatch.setattr(compiled, "piece_size", lambda n, chunk=None: max(1, -(-n // 3)))
    v, f = ball(3)
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    E = sun(v, f)
    s.face_radiosity(E)
    for k in (1, 2):
        s.update_geometry(_wobbled(v, k))
        s.face_radiosity(E)
    s.update_geometry(_wobbled(v, 3) + 0.01 * np.random.default_rng(2).normal(size=v.shape))
    history = s._history
    history.push(s.geom, s._corners())
    a, b = both(monkeypatch, history.moves, s.geom, MARBLE)
    assert a.shape == b.shape == (history.rows, s.tree.n_nodes, 8) and np.abs(a[..., :5]).max() > 0
    np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-7)
    p = max(s._links, key=lambda p: p.recv.shape[0])
    assert p.badness is not None
    head = ~p.dead[: p.bounds[4]]
    head[::7] = False
    saved = p.badness.copy(), p.separation.copy()
    idx_c = lk.retest(p, head, a, MARBLE, 1e-5)
    after_c = p.badness.copy(), p.separation.copy()
    p.badness, p.separation = saved[0].copy(), saved[1].copy()
    monkeypatch.setattr(compiled, "ENABLED", False)
    idx_n = lk.retest(p, head, a, MARBLE, 1e-5)
    assert np.array_equal(idx_c, idx_n) and 0 < idx_c.size < 0.9 * np.count_nonzero(head)
    np.testing.assert_allclose(after_c[0], p.badness, rtol=1e-6)
    np.testing.assert_allclose(after_c[1], p.separation, rtol=1e-6)
    # Only the skipped links' bounds move.
    still = np.ones(p.recv.shape[0], bool)
    still[np.setdiff1d(np.flatnonzero(head), idx_c)] = False
    for after in (after_c, (p.badness, p.separation)):
        assert np.array_equal(after[0][still], saved[0][still]) and np.array_equal(after[1][still], saved[1][still])
        assert np.all(after[0][~still] > saved[0][~still]) and np.all(after[1][~still] < saved[1][~still])


def test_face_geometry_matches(monkeypatch):
    """Areas, centroids, normals and the degenerate mask, bitwise, with a
    face on a repeated vertex and one on two coincident vertices among them."""
    from addon.solver.mesh import face_geometry

    v, f = ball(3)
    f, v = f.copy(), v.copy()
    f[5] = [1, 1, 2]
    v[f[7, 0]] = v[f[7, 1]]
    a, b = both(monkeypatch, face_geometry, v, f)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[3][5] and a[3][7] and np.count_nonzero(a[3]) == 2 and not np.any(a[2][a[3]])


def test_link_masks_indices_and_turnover_match(monkeypatch):
    """The bookkeeping of an incremental update on all cores (in pieces on
    two threads) against numpy: indices of a mask, gathers and scatters by
    indices, the stale mask, and a full history's turnover of the oldest
    links."""
    import addon.solver.subsurface as subsurface

    monkeypatch.setattr(compiled, "THREADS", 2)
    monkeypatch.setattr(compiled, "piece_size", lambda n, chunk=None: max(1, -(-n // 3)))
    rng = np.random.default_rng(4)
    k, n = 10_007, 500
    for mask in (rng.random(k) < 0.2, np.zeros(k, bool), np.ones(k, bool)):
        a, b = both(monkeypatch, compiled.flatnonzero, mask)
        assert a.dtype == np.int64 and np.array_equal(a, b) and np.array_equal(a, np.flatnonzero(mask))
    source, index = rng.integers(0, n, k), np.flatnonzero(rng.random(k) < 0.3)
    a, b = both(monkeypatch, compiled.take, source, index)
    assert np.array_equal(a, source[index]) and np.array_equal(b, source[index])
    values = rng.normal(size=(7, 3, index.size)).astype(np.float32)
    stores = [np.zeros((7, 3, k), np.float32) for _ in range(2)]
    each = iter(stores)
    both(monkeypatch, lambda: compiled.scatter(next(each), index, values))
    expected = np.zeros((7, 3, k), np.float32)
    expected[:, :, index] = values
    assert all(np.array_equal(store, expected) for store in stores)
    score, dead = rng.random(k), rng.random(k) < 0.1
    a, b = both(monkeypatch, subsurface._stale, dead, score, 0.5)
    assert np.array_equal(a, ~dead & (score > 0.5)) and np.array_equal(a, b)

    def turnover():
        links = lk.Links.__new__(lk.Links)
        links.epoch, links.dead = np.where(rng.random(k) < 0.4, 0, 2).astype(np.uint8), dead.copy()
        links.recv, links.emit = rng.integers(0, n, k), rng.integers(0, n, k)
        stale = rng.random(k) < 0.1
        subsurface._turnover(links, stale, rng.random(n) < 0.7, 3)
        return links.epoch, stale

    rng_state = rng.bit_generator.state
    a = turnover()
    rng.bit_generator.state = rng_state
    monkeypatch.setattr(compiled, "ENABLED", False)
    b = turnover()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert 0 < np.count_nonzero(a[0] == 3) < np.count_nonzero(a[0] != 2)


def test_push_down_matches(monkeypatch, scene):
    _, _, tree, g = scene
    acc = np.random.default_rng(1).normal(size=(tree.n_nodes, 7, 3))
    a, b = both(monkeypatch, lambda: push_down(tree, g, acc, g.normal[: tree.n_leaves]))
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_pull_up_matches(monkeypatch, scene):
    """Area-weighted averages, a node of zero area among them (0 there)."""
    _, _, tree, g = scene
    area = g.area.copy()
    area[[3, tree.n_nodes - 2]] = 0.0
    g = dataclasses.replace(g, area=area)
    E = np.random.default_rng(5).random((tree.n_leaves, 3))
    a, b = both(monkeypatch, lambda: pull_up(tree, g, E))
    assert np.all(a[[3, tree.n_nodes - 2]] == 0.0)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)


def _bent_ball():
    """An incremental solver after the top of a ball bent, its links and
    their motion (``History.motion``, ``links.motion_reach``)."""
    v, f = ball(4)
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    bent = v.copy()
    top = v[:, 2] > 20
    bent[top, 0] += 0.05 * (v[top, 2] - 20)
    s.update_geometry(bent)
    motion = s._history.motion(s.geom, s.material)
    return s, s._links[0], (motion, lk.motion_reach(motion, s.material))


def test_staleness_matches(monkeypatch):
    """The incremental mode's staleness scores after a pose (single
    precision components in both)."""
    s, links, motion = _bent_ball()
    limit = 0.01
    a, b = both(monkeypatch, lambda: s._staleness(links, motion, limit))
    assert 0 < np.count_nonzero(a > limit) < a.size
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
    some = np.arange(0, a.size, 7)
    c, d = both(monkeypatch, lambda: s._staleness(links, motion, limit, some))
    np.testing.assert_allclose(c, a[some], rtol=1e-12)
    np.testing.assert_allclose(d, b[some], rtol=1e-12)


def test_staleness_without_a_budget_keeps_the_stale_set(monkeypatch):
    """Without an update budget the relative test stops at the ends'
    change of distance and radii where that alone makes a link stale: the
    same stale links as the exact scores a budget ranks by, lower scores
    for many of them and the same scores for the others, in the kernel and
    in the numpy code alike."""
    s, links, motion = _bent_ball()
    limit = 0.01
    a, b = both(monkeypatch, lambda: s._staleness(links, motion, limit))
    s.update_budget = 10**9
    c, d = both(monkeypatch, lambda: s._staleness(links, motion, limit))
    for inexact, exact in ((a, c), (b, d)):
        stale = exact > limit
        assert np.array_equal(inexact > limit, stale)
        assert np.array_equal(inexact[~stale], exact[~stale])
        assert np.all(inexact[stale] <= exact[stale] * (1 + 1e-6))
        assert np.count_nonzero(inexact < 0.99 * exact) > 0.3 * np.count_nonzero(stale)
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)


def test_stale_mask_matches_the_scores(monkeypatch):
    """Without a budget the staleness pass can give the stale live links
    instead of their scores: exactly the live links whose score is above
    the limit, in the kernel and in the numpy code, dead links never."""
    s, links, motion = _bent_ball()
    limit = 0.01
    links.dead[::5] = True
    score = both(monkeypatch, lambda: s._staleness(links, motion, limit))
    mask = both(monkeypatch, lambda: s._staleness(links, motion, limit, mask=True))
    for x, m in zip(score, mask, strict=True):
        assert m.dtype == bool and m.shape == x.shape
        assert np.array_equal(m, ~links.dead & (x > limit))
        assert 0 < np.count_nonzero(m) < np.count_nonzero(x > limit)
    assert np.array_equal(mask[0], mask[1])


@pytest.mark.parametrize("mode", ["render", "incremental", "on-the-fly"])
def test_solver_matches(monkeypatch, mode):
    """The whole solve, first and after a deformation: the same links, and
    near-link form factors that differ within their tolerance (1e-3 at the
    default tolerance; measured 1.5e-4 apart in B)."""
    v, f = ball(3)
    E = sun(v, f)
    w = v * np.array([1.0, 1.0, 1.1])

    def solve():
        s = SubsurfaceSolver(v, f, MARBLE, mode=mode)
        first = s.face_radiosity(E)
        s.update_geometry(w)
        return first, s.face_radiosity(E)

    a, b = both(monkeypatch, solve)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-3)


@pytest.mark.parametrize("perspective", [False, True])
def test_shadow_map_rasterizer_matches(monkeypatch, perspective):
    """A random triangle soup, small and large triangles, some off the map."""
    from addon.solver.irradiance import _rasterize_depth

    rng = np.random.default_rng(2)
    res, V, T = 64, 600, 400
    x, y = rng.uniform(-8, 72, V), rng.uniform(-8, 72, V)
    q = rng.uniform(1.0, 5.0, V)
    faces = rng.integers(0, V, (3, T))
    faces[:, : T // 2] = np.arange(3 * (T // 2)).reshape(3, -1) % V  # some small, neighbouring ones
    a, b = both(monkeypatch, _rasterize_depth, x, y, q, faces.T, res, perspective)
    covered = np.isfinite(b)
    assert covered.mean() > 0.5
    assert np.array_equal(np.isfinite(a), covered)
    np.testing.assert_allclose(a[covered], b[covered], rtol=1e-5)


def test_warm_up_compiles_every_kernel_a_solve_uses():
    """After ``warm_up`` (which an interactive Blender runs when the add-on
    is enabled), in a fresh interpreter, a sequence of solves on another
    mesh in every mode (a pose, whole-mesh deformations frame after frame, a
    budget, new irradiance, lights with shadows) adds machine code to no
    kernel: no first solve waits for numba. (Counted by the kernels'
    signatures, which a load from numba's disk cache adds too. A whole-mesh
    deformation's second frame, ``links.retest``, once compiled during a
    32K wobble's third frame: 1 s.) The kernels that only many updates
    reach (a history's turnover, the merge of parts) have machine code
    after ``warm_up`` too."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = """
import json
import numpy as np
from numba.core.registry import CPUDispatcher
from addon.solver import Material, SubsurfaceSolver, compiled, warm_up
from addon.solver.io_mesh import sphere
from addon.solver.irradiance import Light, face_irradiance

kernels = {n: k for n, k in vars(compiled).items() if isinstance(k, CPUDispatcher)}
rare = ["oldest_links", "renumber_epochs", "merge_count", "merge_write", "priority", "epoch_count"]
before = sum(len(k.signatures) for k in kernels.values())
warm_up()
after = {n: len(k.signatures) for n, k in kernels.items()}
v, f = sphere(4, 50.0)
E = np.ones((len(f), 3))
E[: len(f) // 2] *= 0.3
wobble = lambda t: v + 0.5 * np.sin((v - v.mean(0))[:, [1, 2, 0]] / 12.0 + t)
pose = v.copy()
pose[v[:, 2] > 35.0, 0] += 2.0
for mode in ("render", "incremental", "on-the-fly"):
    s = SubsurfaceSolver(v, f, Material.preset("skin1"), mode=mode)
    for w in (pose, wobble(0.0), wobble(0.3), wobble(0.6), wobble(0.9), pose):
        s.update_geometry(w)
        s.face_radiosity(E)
    s.update_budget = 200
    s.update_geometry(wobble(1.2))
    s.vertex_radiosity(E * 2.0)
lights = [Light("POINT", np.ones(3), position=np.array([200.0, 0.0, 0.0])), Light("SUN", np.ones(3)),
          Light("SPOT", np.ones(3), position=np.array([0.0, 0.0, 200.0]), cos_half_angle=0.9, blend=0.2),
          Light("AREA", np.ones(3), position=np.array([0.0, 200.0, 0.0]), direction=np.array([0.0, -1.0, 0.0]),
                corners=np.array([[-5.0, 200.0, -5.0], [5.0, 200.0, -5.0], [5.0, 200.0, 5.0], [-5.0, 200.0, 5.0]]))]
face_irradiance(v, f, lights, np.ones((9, 3)), 1.4)
grown = sorted(n for n, k in kernels.items() if len(k.signatures) > after[n])
print(json.dumps([before, len(kernels), grown, [n for n in rare if not after[n]], compiled.FAILURE]))
"""
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    before, n_kernels, grown, uncompiled, failure = json.loads(out.stdout.splitlines()[-1])
    # A kernel that raised in ``warm_up`` turns them all off, and the rest
    # of the sequence would then compile nothing.
    assert failure == "", failure
    assert before == 0 and n_kernels > 40, out.stdout + out.stderr
    assert grown == [] and uncompiled == [], out.stdout + out.stderr


def test_a_kernel_that_fails_hands_over_to_the_numpy_code(monkeypatch):
    """If numba cannot compile or run a kernel on some machine, ``warm_up``
    (the first Blender solve's, or the add-on's at start) switches to the
    numpy code and keeps the reason, rather than every solve failing."""
    import addon.solver.subsurface as ss

    monkeypatch.setattr(ss, "_warmed", False)
    monkeypatch.setattr(compiled, "FAILURE", "")

    def broken(*args):
        raise RuntimeError("no machine code here")

    monkeypatch.setattr(compiled, "gather", broken)
    monkeypatch.setattr(compiled, "ENABLED", True)
    ss.warm_up()
    assert not compiled.ENABLED and "no machine code here" in compiled.FAILURE
    v, f = ball(2)
    B = SubsurfaceSolver(v, f, MARBLE).face_radiosity(sun(v, f))
    assert np.all(np.isfinite(B)) and B.min() > 0


def test_face_irradiance_matches(monkeypatch):
    """Face frames and point, spot (smooth and hard edge) and sun light, with
    and without Fresnel transmittance, soft falloff or not, on a ball with
    degenerate faces (zero E) and receivers facing away (zero E)."""
    from addon.solver.irradiance import Light, face_irradiance

    v, f = ball(3)
    v = v.copy()
    v[f[0, 1]] = v[f[0, 0]]
    v[f[3, 2]] = v[f[3, 0]] + 1e-9 * (v[f[3, 1]] - v[f[3, 0]])
    up = np.array([0.0, 0.0, -1.0])
    lights = [
        Light("POINT", np.array([1.0, 0.5, 0.2]) * 1e3, position=np.array([0.0, 20.0, 90.0]), radius=5.0),
        Light("POINT", np.array([1.0, 1.0, 1.0]) * 1e3, position=np.array([60.0, 0.0, 0.0]), soft_falloff=False),
        Light(
            "SPOT", np.full(3, 2e3), position=np.array([0.0, 0.0, 120.0]), direction=up, cos_half_angle=0.95, blend=0.3
        ),
        Light(
            "SPOT", np.full(3, 2e3), position=np.array([0.0, 0.0, 120.0]), direction=up, cos_half_angle=0.97, blend=0.0
        ),
        Light("SUN", np.array([3.0, 2.0, 1.0]), direction=np.array([0.6, 0.0, -0.8])),
    ]
    for eta in (None, 1.3):
        a, b = both(monkeypatch, face_irradiance, v, f, lights, None, eta, 0)
        assert (a[0] == 0).all() and (a[3] == 0).all() and (a == 0).any(axis=1).sum() > 10 and a.max() > 0
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15 * b.max())


@pytest.mark.parametrize("kind", ["SUN", "POINT", "POINT_INSIDE"])
def test_shadow_lookups_match(monkeypatch, kind):
    """Three balls in a row, lit along the row, so that each shadows the next:
    orthographic (sun), one perspective map (a point light outside) and the
    cube (a point light between two balls). Visibility is a count of PCF
    taps: a tap whose depth ties its threshold may round either way."""
    from addon.solver.irradiance import Light, face_irradiance

    b0, f0 = ball(3)
    v = np.concatenate([b0 + [120.0 * k, 0.0, 0.0] for k in range(3)])
    f = np.concatenate([f0 + k * len(b0) for k in range(3)])
    position = {"POINT": [600.0, 10.0, 5.0], "POINT_INSIDE": [190.0, 10.0, 5.0]}.get(kind, [0.0, 0.0, 0.0])
    light = Light(kind[:5], np.ones(3), position=np.array(position), direction=np.array([-1.0, -0.1, 0.05]))
    a, b = both(monkeypatch, face_irradiance, v, f, [light], None, 1.3, 64)
    unshadowed = face_irradiance(v, f, [light], None, 1.3, 0)
    assert (b < 0.5 * unshadowed).all(axis=1).mean() > 0.05
    same = np.isclose(a, b, rtol=1e-12, atol=1e-15).all(axis=1)
    assert same.mean() > 0.99, same.mean()
    np.testing.assert_allclose(a, b, atol=unshadowed.max() / 9 + 1e-15)


def test_turned_gradients_match(monkeypatch):
    """``links.turn_gradients`` on the links of two balls, one of which then
    turns and shifts: the same gradients turned, the same links refused."""
    v, f = ball(3, radius=10.0)
    v = np.concatenate([v, v + [24.0, 0.0, 0.0]])
    f = np.concatenate([f, f + len(v) // 2])
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    a = 0.6
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    w = v.copy()
    w[len(v) // 2 :] = (v[len(v) // 2 :] - [24.0, 0.0, 0.0]) @ R.T + [27.0, 1.0, -2.0]
    s.update_geometry(w)
    links, then = s._links[0], np.ascontiguousarray(s._history.data[:, 0])
    moved = np.any(lk.components(s.geom, np.float32) != then, axis=0)

    def turned():
        copy = dataclasses.replace(links, cluster_coef=links.cluster_coef.copy())
        return copy.cluster_coef, lk.turn_gradients(copy, lk.components(s.geom), then, moved)

    (coef_a, bad_a), (coef_b, bad_b) = both(monkeypatch, turned)
    assert np.array_equal(bad_a, bad_b)
    assert not np.allclose(coef_a, links.cluster_coef)
    np.testing.assert_allclose(coef_a, coef_b, rtol=1e-5, atol=1e-6 * np.abs(coef_b).max())

    # Given which are stale, those links are left as they were and the
    # others turn as before.
    kc = int(links.bounds[2])
    score = np.zeros(links.recv.shape[0])
    score[:kc:3] = 1.0

    def turned_fresh():
        copy = dataclasses.replace(links, cluster_coef=links.cluster_coef.copy())
        return copy.cluster_coef, lk.turn_gradients(copy, lk.components(s.geom), then, moved, stale=score > 0.5)

    stale = score[:kc] > 0.5
    before = links.cluster_coef[:, :, :kc]
    assert not np.allclose(coef_a[:, :, :kc][:, :, stale], before[:, :, stale])  # they would turn
    for (coef, bad), ref in zip(both(monkeypatch, turned_fresh), (coef_a, coef_b), strict=True):
        assert np.array_equal(coef[:, :, :kc][:, :, stale], before[:, :, stale])
        assert np.array_equal(coef[:, :, :kc][:, :, ~stale], ref[:, :, :kc][:, :, ~stale])
        assert not bad[stale].any() and np.array_equal(bad[~stale], bad_a[~stale])


@pytest.mark.parametrize("threads", [1, 2, 4])
def test_parallel_pieces_are_equal_and_a_multiple_of_the_threads(monkeypatch, threads):
    """Every thread gets the same share (fixed 32K pieces split 40K items as
    32K and 8K), no piece is over the chunk, small calls stay whole, and
    ``parallel_map`` covers [0, n) once with those pieces, the last
    ``threads`` of them in quarters unless small (so that the threads
    finish together)."""
    monkeypatch.setattr(compiled, "THREADS", threads)
    for n in (2_000, 5_000, 40_000, 70_000, 1_000_003):
        size = compiled.piece_size(n)
        pieces = -(-n // size)
        if threads == 1 or n <= compiled.CHUNK // 16:
            assert pieces == 1, (n, size)
            continue
        assert size <= compiled.CHUNK and pieces % threads == 0, (n, size)
        assert n - (pieces - 1) * size >= 0.99 * size, (n, size)  # the last piece is as big as the others
        calls = []
        compiled.parallel_map(lambda lo, hi, calls=calls: calls.append((lo, hi)), n)
        calls.sort()
        assert calls[0][0] == 0 and calls[-1][1] == n
        assert all(a[1] == b[0] for a, b in itertools.pairwise(calls))
        if size < compiled._TAPER_MIN:
            assert [hi - lo for lo, hi in calls] == [size] * (pieces - 1) + [n - (pieces - 1) * size]
            continue
        whole, quarter = pieces - threads, -(-size // 4)
        assert [hi - lo for lo, hi in calls[:whole]] == [size] * whole
        tail = [hi - lo for lo, hi in calls[whole:]]
        assert len(tail) == -(-(n - whole * size) // quarter) and max(tail) == quarter


def test_parallel_map_does_not_wait_for_busy_pool_threads():
    """The caller takes pieces itself and waits only for pieces a pool thread
    began: with every pool thread held up, a call still covers [0, n) (when
    the pool alone ran the pieces, this call waited for the held threads)."""
    pool = compiled._pool()
    release = threading.Event()
    held = [pool.submit(release.wait, 30.0) for _ in range(pool._max_workers)]
    try:
        done, calls = [], []
        caller = threading.Thread(
            target=lambda: (compiled.parallel_map(lambda lo, hi: calls.append((lo, hi)), 10_000, 1_000), done.append(1))
        )
        caller.start()
        caller.join(10.0)
        assert done, "parallel_map waited for pool threads that never began a piece"
        assert sorted(calls) == [(i, i + 1_000) for i in range(0, 10_000, 1_000)]
    finally:
        release.set()
        for f in held:
            f.result()


def test_parallel_map_raises_a_piece_error_after_every_piece_ran():
    """An exception in one piece reaches the caller; the other pieces still run."""
    calls = []

    def piece(lo, hi):
        calls.append(lo)
        if lo == 3_000:
            raise ZeroDivisionError("piece 3")

    with pytest.raises(ZeroDivisionError, match="piece 3"):
        compiled.parallel_map(piece, 10_000, 1_000)
    assert sorted(calls) == list(range(0, 10_000, 1_000))


def test_rigid_bodies_match(monkeypatch):
    """``rigid.bodies`` (Horn's fit, depth first per subtree) and its numpy
    code (Kabsch's SVD, level by level): the same bodies, slack and turns."""
    from addon.solver import rigid

    from .test_rigid import _four_balls, _inputs

    v, w, f, _, _ = _four_balls(noise=1e-4)
    tree = build_cluster_tree(v, f)
    (P0, N0), (P1, N1) = _inputs(tree, v, f), _inputs(tree, w, f)
    a, b = both(monkeypatch, lambda: rigid.bodies(tree, P0, P1, N0, N1, 1e-3, 6e-4))
    assert np.array_equal(a[0], b[0]) and a[1].shape[0] == 2
    np.testing.assert_allclose(a[1], b[1], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(a[2], b[2], atol=1e-9)


def test_staleness_with_rigid_bodies_matches(monkeypatch):
    """After two balls turn as rigid bodies (one jittered by 1e-4 mm), the
    staleness with their bodies' bound: the kernel's and the numpy code's
    agree, on the scores and on how many the bound decided, the bound
    decides many links, and the stale links are those of the per-link test
    alone."""
    from .test_rigid import _four_balls

    v, w, f, _, _ = _four_balls(noise=1e-4)
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    s.update_geometry(w)
    links, limit = s._links[0], 0.01
    motion = s._history.motion(s.geom, s.material)
    motion = (motion, lk.motion_reach(motion, s.material))
    bodies = s._history.bodies(s.tree, s.geom, s._corners(), [0], 1e-3, 6e-4)
    decided = []
    a, b = both(monkeypatch, lambda: s._staleness(links, (*motion, bodies), limit, decided=decided))
    np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-6)
    assert np.array_equal(a > limit, b > limit)
    alone = s._staleness(links, motion, limit)
    assert np.array_equal(a > limit, alone > limit)
    assert decided[0] == decided[1] > 0.1 * links.count
    assert np.count_nonzero(a != alone) > 0.1 * links.count
    assert 0 < np.count_nonzero(a > limit) < a.size


def test_turned_gradients_with_rigid_bodies_match(monkeypatch):
    """The turn of gradients within a rigid body by the body's rotation:
    the kernel's and the numpy code's agree, and both are what the pair
    frames give, to float32 rounding."""
    from .test_rigid import _four_balls

    v, w, f, _, _ = _four_balls()
    s = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    s.face_radiosity(sun(v, f))
    s.update_geometry(w)
    links, then = s._links[0], np.ascontiguousarray(s._history.data[:, 0])
    moved = np.any(lk.components(s.geom, np.float32) != then, axis=0)
    body, _, rotation = s._history.bodies(s.tree, s.geom, s._corners(), [0], 1e-3, 6e-4)

    def turned(*bodies):
        copy = dataclasses.replace(links, cluster_coef=links.cluster_coef.copy())
        return copy.cluster_coef, lk.turn_gradients(copy, lk.components(s.geom), then, moved, *bodies)

    (coef_a, bad_a), (coef_b, bad_b) = both(monkeypatch, lambda: turned(body, rotation))
    assert np.array_equal(bad_a, bad_b)
    scale = np.abs(coef_b).max()
    np.testing.assert_allclose(coef_a, coef_b, rtol=1e-5, atol=1e-6 * scale)
    coef_frames, bad_frames = turned()
    within = np.zeros(links.cluster_coef.shape[2], dtype=bool)
    kc = int(links.bounds[2])
    within[:kc] = (body[links.recv[:kc]] >= 0) & (body[links.recv[:kc]] == body[links.emit[:kc]])
    assert within.sum() > 1000
    assert not np.allclose(coef_a[:, :, within], links.cluster_coef[:, :, within])
    # Where the frames are ill-defined the links are refused (and recomputed);
    # the body turns them all.
    assert np.all(~bad_a[within[:kc]]) and bad_frames[within[:kc]].any()
    turnable = np.ones(within.shape[0], dtype=bool)
    turnable[:kc] = ~bad_frames
    np.testing.assert_allclose(coef_a[:, :, turnable], coef_frames[:, :, turnable], rtol=1e-4, atol=1e-5 * scale)


def test_partial_gather_is_the_full_gather(monkeypatch):
    """Gathering again only the receivers whose sums can have changed
    (``SubsurfaceSolver._regather``) gives the B of gathering every link,
    to the rounding of the sources it takes as unchanged, over bumps
    (partial gathers), a light change alone, a brighter light (a new scale:
    a full gather), an update budget's deferred links and the solve that
    settles them, a merge of parts, and a new material. It does gather
    partly (counted), and a detection that misses the receivers of changed
    emitters shows."""
    import addon.solver.subsurface as ss

    from .meshes import grid
    from .test_subsurface import _bump

    v, f = grid(16, size=60.0)
    E = np.random.default_rng(3).uniform(0.5, 1.0, (len(f), 3))
    dim = E.copy()
    dim[np.flatnonzero(E.max(axis=1) < 0.9)[:20]] *= 0.5  # the peak stays
    heights = [0.4 * k for k in range(1, 16)]

    def sequence(s):
        out = [s.face_radiosity(E)]
        for k, h in enumerate(heights):
            if k == 3:
                out += [s.face_radiosity(dim), s.face_radiosity(2.0 * dim), s.face_radiosity(E)]
            s.update_budget = 200 if k == 5 else None
            s.update_geometry(_bump(v, h))
            out.append(s.face_radiosity(E))
            if k == 5:
                out.append(s.face_radiosity(E))
            if k == 12:
                s.set_material(Material.preset("skin1"))
        return out

    partial, merges = [], []
    runs, merge = ss.gather_runs, ss._merge
    monkeypatch.setattr(ss, "gather_runs", lambda *a: partial.append(a[5].size) or runs(*a))
    monkeypatch.setattr(ss, "_merge", lambda parts: merges.append(len(parts)) or merge(parts))
    fast = sequence(SubsurfaceSolver(v, f, MARBLE, mode="incremental"))
    counted = len(partial)
    full_solver = SubsurfaceSolver(v, f, MARBLE, mode="incremental")
    monkeypatch.setattr(full_solver, "_regather", lambda parts, sources: None)
    full = sequence(full_solver)
    assert len(partial) == counted > 10 and sum(partial) > 0
    assert merges
    # Sources that changed by less than ``_SOURCE_RTOL`` keep the sums of
    # those the last gather read.
    error = max(float(np.abs(a - b).max() / b.max()) for a, b in zip(fast, full, strict=True))
    assert error < 1e-5, error
    monkeypatch.setattr(compiled, "dirty_runs", lambda *args: None)
    missed = sequence(SubsurfaceSolver(v, f, MARBLE, mode="incremental"))
    assert max(float(np.abs(a - b).max() / b.max()) for a, b in zip(missed, full, strict=True)) > 1e-3
