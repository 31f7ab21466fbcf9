import numpy as np

from addon.solver import Material, R_d, R_d_inverse
from addon.solver.dipole import POLE_CLEARANCE


def test_inverse_interpretation_on_a_plane_is_the_planar_profile():
    """Receiver and emitter on one plane: the 3D distances to the poles are
    sqrt(r^2 + z^2), so R_d_inverse must equal R_d(r)."""
    m = Material.preset("skin2")
    rng = np.random.default_rng(3)
    x_i = np.c_[rng.uniform(-5, 5, (50, 2)), np.zeros(50)]
    x_o = np.c_[rng.uniform(-5, 5, (50, 2)), np.zeros(50)]
    up = np.tile([0.0, 0.0, 1.0], (50, 1))
    r = np.linalg.norm(x_i - x_o, axis=1)
    np.testing.assert_allclose(R_d_inverse(x_i, up, x_o, up, m), R_d(r, m), rtol=1e-12)


def test_profile_is_finite_positive_and_decreasing():
    for name in ("marble", "ketchup", "spectralon"):
        m = Material.preset(name)
        r = np.geomspace(1e-9, 1e3, 200)
        v = R_d(r, m)
        assert np.all(np.isfinite(v)) and np.all(v >= 0) and np.all(v[r < 10] > 0)
        assert np.all(np.diff(v, axis=0) <= 0)


def test_clearance_bounds_a_pole_lying_in_the_emitter_plane():
    """An emitter plane through the real pole: the distance is kept at least
    POLE_CLEARANCE z_r, so the value is finite and equals the kernel there."""
    m = Material.preset("marble")
    x_o = np.zeros((1, 3))
    N_o = np.array([[0.0, 0.0, 1.0]])
    # Emitter point at the real pole of channel R, plane normal along x.
    x_i = np.array([[0.0, 0.0, -m.z_r[0]]])
    n_i = np.array([[1.0, 0.0, 0.0]])
    value = R_d_inverse(x_i, n_i, x_o, N_o, m)
    assert np.all(np.isfinite(value))
    s_r = POLE_CLEARANCE * m.z_r[0]
    s_v = np.hypot(m.z_r[0] + m.z_v[0], POLE_CLEARANCE * m.z_v[0])
    expected = (
        m.alpha_prime[0]
        / (4 * np.pi)
        * sum(
            z * (1 + m.sigma_tr[0] * s) * np.exp(-m.sigma_tr[0] * s) / s**3
            for z, s in ((m.z_r[0], s_r), (m.z_v[0], s_v))
        )
    )
    np.testing.assert_allclose(value[0, 0], expected, rtol=1e-12)
