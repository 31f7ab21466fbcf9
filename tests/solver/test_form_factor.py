import importlib
import itertools

import numpy as np
import pytest

from addon.solver import PRESETS, Material, form_factor, form_factor_reference
from addon.solver.form_factor import (
    _SERIES_MAX_U,
    form_factor_midpoint,
    form_factor_monte_carlo,
    form_factor_point,
    form_factor_samples,
)
from addon.solver.io_mesh import sphere

from .configs import near_field, relative_error, solid_angle

UP = np.array([0.0, 0.0, 1.0])


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_near_field_matches_converged_cubature(name):
    """Random near-field configurations, triangles from 1e-3 mm to 1e4 mm,
    against adaptive cubature converged to 1e-11. The floors are a median
    relative error of 1e-4 and a 99th percentile of 1e-2; values below 1e-250
    carry no relative precision in double and are left out."""
    m = Material.preset(name)
    tri, x, N = near_field(np.random.default_rng(sorted(PRESETS).index(name)), 40)
    ref = form_factor_reference(tri, x, N, m, rel_tol=1e-11)
    F = form_factor(tri, x, N, m)
    assert np.all(np.isfinite(F)) and np.all(F >= 0)
    keep = ref > 1e-250
    err = relative_error(F[keep], ref[keep])
    assert np.median(err) <= 1e-4 and np.percentile(err, 99) <= 1e-2, (np.median(err), np.percentile(err, 99))
    # Far better than the floors at the default tolerance (measured: ~1e-9, ~1e-5).
    assert np.median(err) <= 1e-6, np.median(err)


@pytest.mark.parametrize("mm_per_unit", [1.0, 1000.0, 0.001])
def test_units_are_millimetres_per_mesh_unit(mm_per_unit):
    m = Material.preset("marble")
    tri, x, N = near_field(np.random.default_rng(7), 50, log10_diam=(-1, 2))
    F_mm = form_factor(tri, x, N, m)
    F_units = form_factor(tri / mm_per_unit, x / mm_per_unit, N, m, mm_per_unit=mm_per_unit)
    np.testing.assert_allclose(F_units, F_mm, rtol=1e-9)


def _square(half, z=0.0):
    c = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return np.stack([c[[0, 1, 2]], c[[0, 2, 3]]])


def _fan(radius, rings, sectors):
    """A disc of triangles, finer near its centre: rings at geometric radii."""
    radii = np.concatenate([[0.0], np.geomspace(radius * 1e-4, radius, rings)])
    angles = np.linspace(0, 2 * np.pi, sectors + 1)
    tris = []
    for r0, r1 in itertools.pairwise(radii):
        for a0, a1 in itertools.pairwise(angles):
            p = [np.array([r * np.cos(a), r * np.sin(a), 0.0]) for r, a in ((r0, a0), (r1, a0), (r1, a1), (r0, a1))]
            tris.append([p[0], p[1], p[2]])
            if r0 > 0:
                tris.append([p[0], p[2], p[3]])
    return np.array(tris)


@pytest.mark.parametrize("tolerance", [1e-5, 1e-8])
@pytest.mark.parametrize("name", sorted(PRESETS))
def test_large_plane_returns_the_total_diffuse_reflectance(name, tolerance):
    """B/E over a plane far larger than the diffusion length is Jensen's total
    diffuse reflectance (method notes section 2). Spectralon does not decay:
    there the exact value for the finite disc is the solid angle sum."""
    m = Material.preset(name)
    sigma_min = m.sigma_tr.min()
    radius = 45.0 / sigma_min if sigma_min > 0 else 1e4
    tri = _fan(radius, 60, 24)
    k = tri.shape[0]
    F = form_factor(tri, np.zeros((k, 3)), np.tile(UP, (k, 1)), m, tolerance=tolerance).sum(axis=0)
    if sigma_min > 0:
        expected = m.total_diffuse_reflectance
    else:
        d_r = np.tile(-m.z_r[:, None] * UP, (k, 1, 1)).transpose(1, 0, 2)
        d_v = np.tile(m.z_v[:, None] * UP, (k, 1, 1)).transpose(1, 0, 2)
        omega = np.array([solid_angle(tri, d_r[c]).sum() + solid_angle(tri, d_v[c]).sum() for c in range(3)])
        expected = m.alpha_prime / (4 * np.pi) * omega
    # Over some 3,000 triangles the per-triangle tolerance adds up to about itself.
    np.testing.assert_allclose(F, expected, rtol=max(tolerance, 1e-7))


def test_planar_reciprocity():
    """On a plane R_d is symmetric, so the transport between two triangles,
    int over A_i of F(A_j, x) dx, is the same in both directions. The receiver
    integral is a 4-level 7-point product; the triangles are a diameter apart."""
    m = Material.preset("potato")
    rng = np.random.default_rng(5)
    for _ in range(5):
        a = np.c_[rng.normal(size=(3, 2)), np.zeros(3)]
        b = np.c_[rng.normal(size=(3, 2)) + [3.0, 0.5], np.zeros(3)]

        def transport(src, dst):
            pts, w = _triangle_points(dst, levels=3)
            k = len(pts)
            F = form_factor(np.repeat(src[None], k, 0), pts, np.tile(UP, (k, 1)), m)
            return (w[:, None] * F).sum(axis=0)

        np.testing.assert_allclose(transport(a, b), transport(b, a), rtol=1e-6)


def _triangle_points(t, levels):
    """Points and area weights of the 7-point rule on a triangle split 4^levels times."""
    from addon.solver.cubature import TRIANGLE_BARY, TRIANGLE_W

    tris = t[None]
    for _ in range(levels):
        a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tris = np.concatenate([np.stack(v, 1) for v in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    pts = np.einsum("qj,kjc->kqc", TRIANGLE_BARY, tris).reshape(-1, 3)
    return pts, (area[:, None] * TRIANGLE_W).ravel()


@pytest.mark.parametrize("where", ["vertex", "edge", "inside", "on_plane_outside"])
@pytest.mark.parametrize("diam_mm", [1e-3, 1.0, 1e4])
def test_receivers_on_the_triangle(where, diam_mm):
    m = Material.preset("skin1")
    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.3, 0.8, 0.0]]]) * diam_mm
    x = {
        "vertex": tri[:, 1],
        "edge": 0.5 * (tri[:, 0] + tri[:, 2]),
        "inside": tri.mean(axis=1),
        "on_plane_outside": tri[:, 1] + [[0.2 * min(diam_mm, 10.0), -0.1 * min(diam_mm, 10.0), 0.0]],
    }[where]
    N = UP[None]
    F = form_factor(tri, x, N, m)
    ref = form_factor_reference(tri, x, N, m, rel_tol=1e-12)
    assert np.all(np.isfinite(F))
    assert relative_error(F, ref).max() < 1e-4, (F, ref)


def test_emitter_plane_through_a_pole():
    """A triangle standing upright below the receiver, its plane through the
    real poles (h = 0): finite, and equal to the reference with the same
    clearance (dipole.POLE_CLEARANCE)."""
    m = Material.preset("marble")
    depth = m.z_r[0]
    tri = np.array([[[-1.0, 0.0, -depth - 1.0], [1.0, 0.0, -depth - 1.0], [0.0, 0.0, 1.0]]])
    for shift in (0.0, 1e-9, 1e-5, 0.1):
        t = tri + [0.0, shift, 0.0]
        F = form_factor(t, np.zeros((1, 3)), UP[None], m)
        ref = form_factor_reference(t, np.zeros((1, 3)), UP[None], m, rel_tol=1e-12)
        assert np.all(np.isfinite(F))
        assert relative_error(F, ref).max() < 1e-4, (shift, F, ref)


def test_degenerate_triangles_give_zero_not_nan():
    m = Material.preset("marble")
    collinear = np.array([[[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]])
    point = np.zeros((1, 3, 3))
    sliver = np.array([[[0.0, 0, 0], [1.0, 0, 0], [0.5, 1e-13, 0]]])
    x = np.array([[0.5, 0.0, 0.0]])
    for t in (collinear, point, sliver):
        F = form_factor(t, x, UP[None], m)
        assert np.all(np.isfinite(F)) and np.all(F >= 0)
        assert np.all(F <= 1e-11), F  # area 5e-14 mm^2 or less


def test_no_decay_material_matches_the_solid_angle():
    """sigma_tr = 0 (spectralon), receiver on the triangle's plane: each pole
    integral is a solid angle, so F is known in closed form."""
    m = Material.preset("spectralon")
    tri, x, _ = near_field(np.random.default_rng(2), 80, log10_diam=(-1, 1))
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    x = x - np.einsum("mc,mc->m", x - tri[:, 0], n)[:, None] * n  # onto the plane
    F = form_factor(tri, x, n, m)
    for c in range(3):
        expected = (
            m.alpha_prime[c] / (4 * np.pi) * (solid_angle(tri, x - m.z_r[c] * n) + solid_angle(tri, x + m.z_v[c] * n))
        )
        assert relative_error(F[:, c], expected).max() < 1e-5


def _adjacent_pairs(v, f):
    """Each face with every face sharing a vertex with it, itself included
    (a fine mesh's near links): triangles, receiver centroids and normals."""
    pairs = np.array([(a, b) for a in range(len(f)) for b in range(len(f)) if np.intersect1d(f[a], f[b]).size])
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return tri[pairs[:, 1]], tri[pairs[:, 0]].mean(axis=1), n[pairs[:, 0]]


@pytest.mark.parametrize("name", ["marble", "skin1", "apple"])
def test_series_form_on_adjacent_triangles_matches_converged_cubature(name, monkeypatch):
    """The series form (module docstring) takes the poles of a fine mesh's
    adjacent triangles (0.8 mm; marble, skin, apple): within the tolerance of
    adaptive cubature converged to 1e-11, at the solver's near-field
    tolerance and the default, as the edge quadrature it replaces."""
    m = Material.preset(name)
    v, f = sphere(2, 3.0)  # 128 triangles, edges about 0.8 mm
    tri, x, N = _adjacent_pairs(v, f)
    ref = form_factor_reference(tri, x, N, m, rel_tol=1e-11)
    reach = np.linalg.norm(tri - x[:, None], axis=2).max(axis=1)[:, None] + m.z_v  # bounds s_far per channel
    assert np.all(m.sigma_tr * reach <= _SERIES_MAX_U)  # every pole may take the series
    for tol in (1e-3, 1e-5):
        series = form_factor(tri, x, N, m, tolerance=tol)
        assert relative_error(series, ref).max() <= tol, relative_error(series, ref).max()
    # The package's ``form_factor`` is the function; the module by its name.
    monkeypatch.setattr(importlib.import_module("addon.solver.form_factor"), "_SERIES_MAX_U", -1.0)
    quadrature = form_factor(tri, x, N, m, tolerance=1e-5)
    assert relative_error(quadrature, ref).max() <= 1e-5
    assert not np.array_equal(series, quadrature)  # the switch took effect


def test_float32_input_gives_the_float64_answer():
    m = Material.preset("wholemilk")
    tri, x, N = near_field(np.random.default_rng(4), 100, log10_diam=(-1, 2))
    tri, x, N = (a.astype(np.float32) for a in (tri, x, N))
    F32 = form_factor(tri, x, N, m)
    F64 = form_factor(tri.astype(np.float64), x.astype(np.float64), N.astype(np.float64), m)
    assert F32.dtype == np.float64
    np.testing.assert_allclose(F32, F64, rtol=1e-9)


def test_tolerance_trades_accuracy_for_time():
    m = Material.preset("skimmilk")
    tri, x, N = near_field(np.random.default_rng(9), 150, log10_diam=(-1, 3))
    ref = form_factor_reference(tri, x, N, m, rel_tol=1e-12)
    errors = [np.percentile(relative_error(form_factor(tri, x, N, m, tolerance=t), ref), 99) for t in (1e-2, 1e-8)]
    assert errors[1] < errors[0] / 100, errors
    assert errors[1] < 1e-7, errors


def test_estimates_converge_where_they_should():
    """Point sampling converges quadratically as the triangle shrinks; Monte
    Carlo approaches the answer as samples grow; the paper's midpoint rule is
    close in the near field but not as close as the semi-analytic form."""
    m = Material.preset("marble")
    tri = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    far = np.array([[5.0, 3.0, 0.0]])
    point_err = []
    for scale in (1.0, 0.1):
        ref_far = form_factor_reference(tri * scale, far, UP[None], m, rel_tol=1e-12)
        point_err.append(relative_error(form_factor_point(tri * scale, far, UP[None], m), ref_far).max())
    assert point_err[1] < point_err[0] / 50, point_err

    near = np.array([[0.3, 0.3, 0.0]])
    ref = form_factor_reference(tri, near, UP[None], m, rel_tol=1e-12)
    mc = [relative_error(form_factor_monte_carlo(tri, near, UP[None], m, n), ref).max() for n in (12, 10000)]
    assert mc[1] < mc[0] and mc[1] < 0.05, mc
    mid = relative_error(form_factor_midpoint(tri, near, UP[None], m), ref).max()
    ours = relative_error(form_factor(tri, near, UP[None], m), ref).max()
    assert mid < 0.5 and ours < mid / 100, (mid, ours)


def test_point_samples_at_a_density_converge_to_the_form_factor():
    """``form_factor_samples`` (the paper's Table 5 baseline): one sample at
    a spacing beyond the triangle is ``form_factor_point``; denser samples
    approach the converged value at second order (median error 9.8e-3, 2.3e-3
    and 3.0e-4 at 1, 0.3 and 0.1 mm measured on these pairs, up to 20 mm)."""
    m = Material.preset("marble")
    tri, x, N = near_field(np.random.default_rng(3), 300, log10_diam=(-1, 1.3))
    ref = form_factor(tri, x, N, m, tolerance=1e-8)
    ok = ref > 1e-200
    np.testing.assert_allclose(form_factor_samples(tri, x, N, m, 1e9), form_factor_point(tri, x, N, m), rtol=1e-12)
    err = [np.median(relative_error(form_factor_samples(tri, x, N, m, h)[ok], ref[ok])) for h in (1.0, 0.3, 0.1)]
    assert err[2] < 1e-3 and err[2] < err[1] / 4 < err[0] / 16, err
    zero = np.zeros((1, 3, 3))
    assert np.array_equal(form_factor_samples(zero, np.ones((1, 3)), UP[None], m, 0.1), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="spacing"):
        form_factor_samples(tri, x, N, m, 0.0)


@pytest.mark.parametrize(
    ("tri", "x", "N", "match"),
    [
        (np.zeros((2, 3)), np.zeros((2, 3)), np.tile(UP, (2, 1)), "triangles"),
        (np.zeros((2, 3, 3)), np.zeros((3, 3)), np.tile(UP, (2, 1)), "points"),
        (np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros((2, 3)), "unit"),
        (np.full((1, 3, 3), np.nan), np.zeros((1, 3)), UP[None], "NaN"),
    ],
)
def test_bad_input_raises_value_error(tri, x, N, match):
    with pytest.raises(ValueError, match=match):
        form_factor(tri, x, N, Material.preset("marble"))


def test_bad_units_and_tolerance_raise():
    m = Material.preset("marble")
    args = (np.zeros((1, 3, 3)), np.zeros((1, 3)), UP[None], m)
    with pytest.raises(ValueError, match="mm_per_unit"):
        form_factor(*args, mm_per_unit=0.0)
    with pytest.raises(ValueError, match="tolerance"):
        form_factor(*args, tolerance=2.0)
