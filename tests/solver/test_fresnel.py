import numpy as np
import pytest

from addon.solver import F_dr, F_r, F_t


def test_normal_incidence_and_grazing():
    eta = 1.5
    np.testing.assert_allclose(F_r(eta, 1.0), ((eta - 1) / (eta + 1)) ** 2)
    np.testing.assert_allclose(F_r(eta, 0.0), 1.0)
    np.testing.assert_allclose(F_t(1.0, np.linspace(0.01, 1, 5)), 1.0)


def _internal_diffuse_reflectance(eta, n=200_001):
    """Hemispherical average of the reflectance seen from inside the medium,
    2 int_0^{pi/2} F_r cos sin dtheta, using F_r from outside at the refracted
    angle (reciprocity) and total internal reflection past the critical angle."""
    theta = np.linspace(0.0, np.pi / 2, n)
    sin_out = eta * np.sin(theta)
    inside = sin_out < 1
    Fr = np.ones_like(theta)
    Fr[inside] = F_r(eta, np.sqrt(1 - sin_out[inside] ** 2))
    f = 2 * Fr * np.cos(theta) * np.sin(theta)
    return np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(theta))


@pytest.mark.parametrize("eta", [1.1, 1.3, 1.5])
def test_diffuse_fit_matches_the_exact_hemispherical_average(eta):
    """The Egan-Hilgeman fit is quoted as accurate to about a percent."""
    exact = _internal_diffuse_reflectance(eta)
    assert abs(F_dr(eta) - exact) < 0.01, (F_dr(eta), exact)
