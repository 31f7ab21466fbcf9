import pickle

import numpy as np
import pytest

from addon.solver import PRESETS, Material, R_d


def test_presets_are_the_twelve_measured_materials():
    assert sorted(PRESETS) == sorted(
        [
            "apple",
            "chicken1",
            "chicken2",
            "cream",
            "ketchup",
            "marble",
            "potato",
            "skimmilk",
            "skin1",
            "skin2",
            "spectralon",
            "wholemilk",
        ]
    )
    marble = Material.preset("marble")
    np.testing.assert_array_equal(marble.sigma_s_prime, [2.19, 2.62, 3.00])
    np.testing.assert_array_equal(marble.sigma_a, [0.0021, 0.0041, 0.0071])
    assert marble.eta == 1.3


def test_derived_quantities_follow_table_1():
    m = Material([1.0, 2.0, 4.0], [0.01, 0.1, 1.0], eta=1.4)
    st = m.sigma_a + m.sigma_s_prime
    np.testing.assert_allclose(m.sigma_t_prime, st)
    np.testing.assert_allclose(m.alpha_prime, m.sigma_s_prime / st)
    np.testing.assert_allclose(m.sigma_tr, np.sqrt(3 * m.sigma_a * st))
    np.testing.assert_allclose(m.z_r, 1 / st)
    F_dr = -1.440 / 1.4**2 + 0.710 / 1.4 + 0.668 + 0.0636 * 1.4
    np.testing.assert_allclose(m.A, (1 + F_dr) / (1 - F_dr))
    np.testing.assert_allclose(m.z_v, 1 / st + 4 * m.A / (3 * st))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_total_diffuse_reflectance_is_the_plane_integral_of_R_d(name):
    """alpha'/2 (e^{-sigma_tr z_r} + e^{-sigma_tr z_v}) against a dense
    quadrature of 2 pi r R_d(r) dr on a logarithmic grid."""
    m = Material.preset(name)
    r = np.geomspace(1e-7, 1e5, 400_001)
    f = 2 * np.pi * r[:, None] * R_d(r, m)
    integral = np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)[:, None], axis=0)
    if name == "spectralon":  # no decay: the tail beyond 1e5 mm is (z_r + z_v) alpha'/2 / r
        integral += 0.5 * m.alpha_prime * (m.z_r + m.z_v) / r[-1]
    np.testing.assert_allclose(integral, m.total_diffuse_reflectance, rtol=1e-6)


def test_units_scale_R_d_per_square_mesh_unit():
    m = Material.preset("skin1")
    r_mm = np.array([0.1, 1.0, 5.0])
    # A mesh in metres: 1 unit = 1000 mm.
    np.testing.assert_allclose(R_d(r_mm / 1000, m, mm_per_unit=1000.0), R_d(r_mm, m) * 1000.0**2)


@pytest.mark.parametrize(
    ("sigma_s_prime", "sigma_a", "eta", "message"),
    [
        ([1, -1, 1], 0.1, 1.3, "non-negative"),
        ([1, np.nan, 1], 0.1, 1.3, "finite"),
        (1.0, np.inf, 1.3, "finite"),
        (1.0, 0.1, 0.9, "at least 1"),
        (1.0, 0.1, np.nan, "at least 1"),
        ([0.0, 1.0, 1.0], 0.1, 1.3, "positive"),
        ([1.0, 1.0], 0.1, 1.3, "shape"),
        ([[1.0, 1.0, 1.0]], 0.1, 1.3, "shape"),
        ("marble", 0.1, 1.3, "numbers"),
    ],
)
def test_bad_coefficients_raise_value_error(sigma_s_prime, sigma_a, eta, message):
    with pytest.raises(ValueError, match=message):
        Material(sigma_s_prime, sigma_a, eta)


def test_spectralon_has_no_decay_and_still_works():
    m = Material.preset("spectralon")
    np.testing.assert_array_equal(m.sigma_tr, 0.0)
    assert np.all(np.isfinite(m.total_diffuse_reflectance))
    np.testing.assert_allclose(m.total_diffuse_reflectance, 1.0)  # alpha' = 1, no absorption


def test_unknown_preset_names_the_choices():
    with pytest.raises(ValueError, match="marble"):
        Material.preset("jade")


def test_materials_are_immutable_values():
    a, b = Material.preset("marble"), Material.preset("marble")
    assert a == b and hash(a) == hash(b)
    assert a != Material.preset("skin1")
    with pytest.raises(AttributeError):
        a.eta = 1.5
    with pytest.raises(ValueError):
        a.sigma_a[0] = 1.0
    # Derived quantities are computed once and cannot be changed through
    # what a property returns either.
    with pytest.raises(ValueError):
        a.z_v[0] = 1.0
    assert a.sigma_tr is a.sigma_tr


def test_materials_pickle_as_equal_values():
    a = Material([1.2, 1.5, 2.0], [0.01, 0.02, 0.05], 1.4)
    b = pickle.loads(pickle.dumps(a))
    assert b == a and b is not a
    assert np.array_equal(b.z_v, a.z_v) and np.array_equal(b.sigma_tr, a.sigma_tr)
    with pytest.raises(AttributeError):
        b.eta = 1.5
