"""Translucent materials: measured RGB scattering coefficients (1/mm) and the
dipole quantities derived from them (Jensen et al. 2001; method notes section 2).
"""

import numpy as np

from .fresnel import F_dr

# Jensen, Marschner, Levoy, Hanrahan 2001, "A Practical Model for Subsurface Light
# Transport", Table 1: reduced scattering and absorption coefficients in 1/mm for
# the R, G, B channels, all measured with eta = 1.3.
PRESETS = {
    "apple": ((2.29, 2.39, 1.97), (0.0030, 0.0034, 0.046)),
    "chicken1": ((0.15, 0.21, 0.38), (0.015, 0.077, 0.19)),
    "chicken2": ((0.19, 0.25, 0.32), (0.018, 0.088, 0.20)),
    "cream": ((7.38, 5.47, 3.15), (0.0002, 0.0028, 0.0163)),
    "ketchup": ((0.18, 0.07, 0.03), (0.061, 0.97, 1.45)),
    "marble": ((2.19, 2.62, 3.00), (0.0021, 0.0041, 0.0071)),
    "potato": ((0.68, 0.70, 0.55), (0.0024, 0.0090, 0.12)),
    "skimmilk": ((0.70, 1.22, 1.90), (0.0014, 0.0025, 0.0142)),
    "skin1": ((0.74, 0.88, 1.01), (0.032, 0.17, 0.48)),
    "skin2": ((1.09, 1.59, 1.79), (0.013, 0.070, 0.145)),
    "spectralon": ((11.6, 20.4, 14.9), (0.00, 0.00, 0.00)),
    "wholemilk": ((2.55, 3.21, 3.77), (0.0011, 0.0024, 0.014)),
}
PRESET_ETA = 1.3


def _coefficients(name, value):
    """Validated read-only (3,) float64 copy of an RGB coefficient."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numbers in 1/mm, got {value!r}") from exc
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a scalar or RGB triple of shape (3,), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if np.any(arr < 0):
        raise ValueError(f"{name} must be non-negative (1/mm), got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


class Material:
    """A homogeneous translucent material for the dipole model.

    Parameters
    ----------
    sigma_s_prime : float or (3,) float
        Reduced scattering coefficient per RGB channel, 1/mm, strictly positive.
    sigma_a : float or (3,) float
        Absorption coefficient per channel, 1/mm, non-negative (0 is valid:
        spectralon absorbs nothing and has ``sigma_tr = 0``).
    eta : float
        Relative index of refraction, at least 1.

    Raises
    ------
    ValueError
        For negative, NaN or infinite coefficients, ``sigma_s_prime`` of zero,
        ``eta`` below 1, or a shape other than scalar or (3,).

    Notes
    -----
    Instances are immutable and compare equal when every coefficient is equal,
    so a solver can tell a material change from a repeated assignment.
    """

    __slots__ = ("_derived", "eta", "sigma_a", "sigma_s_prime")

    def __init__(self, sigma_s_prime, sigma_a, eta=PRESET_ETA):
        sigma_s_prime = _coefficients("sigma_s_prime", sigma_s_prime)
        sigma_a = _coefficients("sigma_a", sigma_a)
        if np.any(sigma_s_prime <= 0):
            raise ValueError(
                f"sigma_s_prime must be positive in every channel (a material that does not "
                f"scatter has no subsurface transport), got {sigma_s_prime.tolist()}"
            )
        try:
            eta = float(eta)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"eta must be a number, got {eta!r}") from exc
        if not np.isfinite(eta) or eta < 1.0:
            raise ValueError(f"eta must be a finite relative index of at least 1, got {eta}")
        object.__setattr__(self, "sigma_s_prime", sigma_s_prime)
        object.__setattr__(self, "sigma_a", sigma_a)
        object.__setattr__(self, "eta", eta)
        object.__setattr__(self, "_derived", _derived(sigma_s_prime, sigma_a, eta))

    def __setattr__(self, name, value):
        raise AttributeError("Material is immutable; make a new one")

    def __reduce__(self):
        """Pickled by its coefficients (``__setattr__`` refuses the default way)."""
        return (Material, (self.sigma_s_prime, self.sigma_a, self.eta))

    @classmethod
    def preset(cls, name):
        """The measured material ``name`` (a key of ``PRESETS``), eta = 1.3."""
        try:
            sigma_s_prime, sigma_a = PRESETS[name]
        except KeyError:
            raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
        return cls(sigma_s_prime, sigma_a, PRESET_ETA)

    def _key(self):
        return (*self.sigma_s_prime.tolist(), *self.sigma_a.tolist(), self.eta)

    def __eq__(self, other):
        return isinstance(other, Material) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def __repr__(self):
        return f"Material(sigma_s_prime={self.sigma_s_prime.tolist()}, sigma_a={self.sigma_a.tolist()}, eta={self.eta})"

    # The derived quantities are computed once (``_derived``): a solve reads
    # them thousands of times (4,800 on the fly at 32K).

    @property
    def sigma_t_prime(self):
        """(3,) reduced extinction ``sigma_a + sigma_s_prime``, 1/mm."""
        return self._derived["sigma_t_prime"]

    @property
    def alpha_prime(self):
        """(3,) reduced albedo ``sigma_s_prime / sigma_t_prime``."""
        return self._derived["alpha_prime"]

    @property
    def sigma_tr(self):
        """(3,) effective transport coefficient ``sqrt(3 sigma_a sigma_t_prime)``, 1/mm."""
        return self._derived["sigma_tr"]

    @property
    def D(self):
        """(3,) diffusion constant ``1 / (3 sigma_t_prime)``, mm."""
        return self._derived["D"]

    @property
    def F_dr(self):
        """Diffuse Fresnel reflectance of the boundary (Egan and Hilgeman fit)."""
        return self._derived["F_dr"]

    @property
    def A(self):
        """Internal reflection parameter ``(1 + F_dr) / (1 - F_dr)``."""
        return self._derived["A"]

    @property
    def z_r(self):
        """(3,) depth of the real source below the surface, ``1 / sigma_t_prime``, mm."""
        return self._derived["z_r"]

    @property
    def z_v(self):
        """(3,) height of the virtual source above the surface, ``z_r + 4 A D``, mm."""
        return self._derived["z_v"]

    @property
    def total_diffuse_reflectance(self):
        """(3,) ``B / E`` of a uniformly lit half-space: the integral of ``R_d``
        over the plane, ``alpha'/2 (exp(-sigma_tr z_r) + exp(-sigma_tr z_v))``
        (Jensen et al. 2001, equation 10; method notes section 2)."""
        return 0.5 * self.alpha_prime * (np.exp(-self.sigma_tr * self.z_r) + np.exp(-self.sigma_tr * self.z_v))


def _derived(sigma_s_prime, sigma_a, eta):
    """The dipole quantities of ``Material`` (read-only arrays), from its
    coefficients."""
    sigma_t_prime = sigma_a + sigma_s_prime
    F = float(F_dr(eta))
    A = (1.0 + F) / (1.0 - F)
    D = 1.0 / (3.0 * sigma_t_prime)
    z_r = 1.0 / sigma_t_prime
    out = dict(
        sigma_t_prime=sigma_t_prime,
        alpha_prime=sigma_s_prime / sigma_t_prime,
        sigma_tr=np.sqrt(3.0 * sigma_a * sigma_t_prime),
        D=D,
        F_dr=F,
        A=A,
        z_r=z_r,
        z_v=z_r + 4.0 * A * D,
    )
    for value in out.values():
        if isinstance(value, np.ndarray):
            value.setflags(write=False)
    return out
