"""Dielectric Fresnel terms: the diffuse reflectance fit ``F_dr(eta)`` and the
transmittance ``F_t(eta, cos_theta)`` of light crossing a smooth boundary from
air into a medium of relative index ``eta`` (arrays broadcast).
"""

import numpy as np


def F_dr(eta):
    """Diffuse Fresnel reflectance of a boundary with relative index ``eta``.

    Parameters
    ----------
    eta : float or ndarray
        Relative index of refraction, ``eta >= 1``.

    Returns
    -------
    F_dr : float or ndarray
        Fraction of diffuse light reflected back inside the medium.

    References
    ----------
    Egan and Hilgeman 1973, the polynomial fit quoted by Jensen et al. 2001
    (Table 1 of the seed paper); method notes section 2.
    """
    eta = np.asarray(eta, dtype=np.float64)
    return -1.440 / eta**2 + 0.710 / eta + 0.668 + 0.0636 * eta


def F_r(eta, cos_theta):
    """Unpolarised Fresnel reflectance for light arriving from air at angle
    ``acos(cos_theta)`` to the normal of a medium of relative index ``eta``.

    Parameters
    ----------
    eta : float
        Relative index of refraction, ``eta >= 1``.
    cos_theta : (...) float64
        Cosine of the incident angle; values are clipped to [0, 1].

    Returns
    -------
    F_r : (...) float64
        Reflected fraction, 1 at grazing incidence.

    References
    ----------
    The exact dielectric Fresnel equations (Born and Wolf, Principles of Optics,
    section 1.5.2), averaging the s and p polarisations.
    """
    cos_i = np.clip(np.asarray(cos_theta, dtype=np.float64), 0.0, 1.0)
    sin_t2 = (1.0 - cos_i**2) / eta**2
    cos_t = np.sqrt(np.maximum(1.0 - sin_t2, 0.0))
    # At grazing incidence with eta = 1 both ratios are 0/0; their limit is 1.
    den_s = cos_i + eta * cos_t
    den_p = eta * cos_i + cos_t
    r_s = np.divide(cos_i - eta * cos_t, den_s, out=np.ones_like(den_s), where=den_s > 0)
    r_p = np.divide(eta * cos_i - cos_t, den_p, out=np.ones_like(den_p), where=den_p > 0)
    return 0.5 * (r_s**2 + r_p**2)


def F_t(eta, cos_theta):
    """Fresnel transmittance ``1 - F_r`` (the ``Ft(eta, w)`` of equations 2-5).

    Parameters
    ----------
    eta : float
        Relative index of refraction, ``eta >= 1``.
    cos_theta : (...) float64
        Cosine of the angle to the normal.

    Returns
    -------
    F_t : (...) float64
    """
    return 1.0 - F_r(eta, cos_theta)
