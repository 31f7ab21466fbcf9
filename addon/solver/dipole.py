"""The dipole diffusion profile ``R_d`` of Jensen et al. 2001 (method notes
section 2), per RGB channel: planar ``R_d(r)`` and the three-dimensional inverse
interpretation used on meshes (section 3), as arrays of shape (..., 3).

Distances inside the solver are in millimetres; entry points take
``mm_per_unit`` and convert.
"""

import numpy as np

# Regularisation of the inverse interpretation (a documented choice, not in the
# paper): on a curved or folded mesh an emitter's plane can pass through a pole,
# where the 1/s^3 kernel is not integrable. A pole of depth constant z is kept
# at least POLE_CLEARANCE * z from the emitter's plane by moving it along that
# plane's normal. A flat surface has the pole at exactly z, so flat and gently
# curved geometry is unaffected; only folds closer than z/2 to a pole are, and
# there no single emitter can send more than about 4 pi z/z e^{-sigma z} / (4 pi).
POLE_CLEARANCE = 0.5


def pole_term(s, z, sigma_tr):
    """One pole's share of ``R_d`` before the ``alpha'/(4 pi)`` factor:
    ``z (1 + sigma_tr s) exp(-sigma_tr s) / s^3`` (Table 1; integrand of eq. 8).

    Parameters
    ----------
    s : (...) float64
        Distance from the pole, mm, positive.
    z : (...) float64
        Depth constant of the pole (``z_r`` or ``z_v``), mm.
    sigma_tr : (...) float64
        Effective transport coefficient, 1/mm.

    Returns
    -------
    term : (...) float64, 1/mm^2
    """
    sigma_s = sigma_tr * s
    return z * (1.0 + sigma_s) * np.exp(-sigma_s) / s**3


def R_d(r, material, mm_per_unit=1.0):
    """Planar diffuse reflectance profile ``R_d(r)``.

    Parameters
    ----------
    r : (...) float
        Distance between entry and exit points on a plane, in mesh units.
    material : Material
    mm_per_unit : float
        Millimetres per mesh unit.

    Returns
    -------
    R_d : (..., 3) float64
        Per channel, per square mesh unit, so that its integral over an area in
        square mesh units is the dimensionless fraction of light transported.

    References
    ----------
    Jensen et al. 2001, equation 4; seed paper Table 1.
    """
    r_mm = np.asarray(r, dtype=np.float64)[..., None] * mm_per_unit
    z_r, z_v, sigma_tr = material.z_r, material.z_v, material.sigma_tr
    s_r = np.sqrt(r_mm**2 + z_r**2)
    s_v = np.sqrt(r_mm**2 + z_v**2)
    value = material.alpha_prime / (4.0 * np.pi) * (pole_term(s_r, z_r, sigma_tr) + pole_term(s_v, z_v, sigma_tr))
    return value * mm_per_unit**2


def pole_offsets(material):
    """Signed offsets of the six poles along the receiver normal and their
    constants: the real pole of each channel at ``-z_r``, the virtual at ``+z_v``.

    Returns
    -------
    offset : (6,) float64
        Position of each pole along ``N_o``, mm: ``[-z_r (RGB), +z_v (RGB)]``.
    z : (6,) float64
        Depth constant of each pole, mm.
    sigma_tr : (6,) float64
        Decay of each pole, 1/mm.
    """
    z = np.concatenate([material.z_r, material.z_v])
    offset = np.concatenate([-material.z_r, material.z_v])
    sigma_tr = np.concatenate([material.sigma_tr, material.sigma_tr])
    return offset, z, sigma_tr


def R_d_inverse(x_i, n_i, x_o, N_o, material, mm_per_unit=1.0):
    """``R_d`` between entry points ``x_i`` and exit points ``x_o`` on a mesh,
    with the dipole placed at the receiver along its normal (inverse
    interpretation, method notes section 3) and the pole clearance from the
    emitter plane through ``x_i`` with normal ``n_i``.

    Parameters
    ----------
    x_i : (m, 3) float
        Entry (emitter) points, mesh units.
    n_i : (m, 3) float
        Unit normals of the emitter planes.
    x_o : (m, 3) float
        Exit (receiver) points, mesh units.
    N_o : (m, 3) float
        Unit receiver normals.
    material : Material
    mm_per_unit : float

    Returns
    -------
    R_d : (m, 3) float64
        Per channel, per square mesh unit.
    """
    offset, z, sigma_tr = pole_offsets(material)
    w = (np.asarray(x_i, np.float64) - np.asarray(x_o, np.float64)) * mm_per_unit
    N_o = np.asarray(N_o, np.float64)
    n_i = np.asarray(n_i, np.float64)
    # Pole d = x_o + offset N_o, so x_i - d = w - offset N_o, for each of six poles.
    w_dot_N = np.einsum("ij,ij->i", w, N_o)[:, None]
    s2 = np.einsum("ij,ij->i", w, w)[:, None] - 2.0 * offset * w_dot_N + offset**2
    h = np.abs(np.einsum("ij,ij->i", w, n_i)[:, None] - offset * np.einsum("ij,ij->i", N_o, n_i)[:, None])
    s2 = s2 + np.maximum((POLE_CLEARANCE * z) ** 2 - h**2, 0.0)
    term = pole_term(np.sqrt(s2), z, sigma_tr)
    value = material.alpha_prime / (4.0 * np.pi) * (term[:, :3] + term[:, 3:])
    return value * mm_per_unit**2
