"""The reference is checked against closed forms before anything is checked against it."""

import numpy as np
import pytest

from addon.solver.reference import pole_integral_reference

from .configs import relative_error, solid_angle


@pytest.mark.parametrize("height", [1.0, 0.05, 1e-3])
def test_no_decay_gives_the_solid_angle(height):
    """With sigma = 0 and the pole at height h = z over the plane, equation 8
    is the solid angle of the triangle seen from the pole."""
    rng = np.random.default_rng(11)
    k = 60
    tri = rng.normal(size=(k, 3, 3))
    tri[:, :, 2] = 0
    d = np.c_[rng.normal(size=(k, 2)) * 0.7, np.full(k, height)]
    I = pole_integral_reference(tri, d, np.full(k, height), np.zeros(k), rel_tol=1e-12)
    err = relative_error(I, solid_angle(tri, d))
    assert err.max() < 1e-10, err.max()


@pytest.mark.parametrize("sigma", [0.1, 2.5])
def test_a_large_square_under_the_pole_gives_the_half_space(sigma):
    """Over a plane, int z (1 + sigma s) e^{-sigma s} / s^3 dA = 2 pi e^{-sigma z};
    a square of half-side 40/sigma differs by less than e^{-40}."""
    z = 0.7
    half = 40.0 / sigma
    corners = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    tri = np.stack([corners[[0, 1, 2]], corners[[0, 2, 3]]])
    d = np.tile([0.3 * z, -0.2 * z, z], (2, 1))
    I = pole_integral_reference(tri, d, np.full(2, z), np.full(2, sigma), rel_tol=1e-12).sum()
    assert relative_error(I, 2 * np.pi * np.exp(-sigma * z)) < 1e-9
