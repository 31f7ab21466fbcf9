"""Waxwork's solver: multiple subsurface scattering with the dipole BSSRDF on
triangle meshes, in numpy (Mertens et al. 2003), with compiled kernels for
its per-link loops when numba is installed (``compiled``).

Glossary (one spelling per symbol; lengths in mm inside the solver):

- ``sigma_s_prime``, ``sigma_a``: reduced scattering and absorption, 1/mm.
- ``sigma_t_prime = sigma_a + sigma_s_prime``; ``alpha_prime = sigma_s_prime / sigma_t_prime``.
- ``sigma_tr = sqrt(3 sigma_a sigma_t_prime)``: effective transport coefficient, 1/mm.
- ``D = 1 / (3 sigma_t_prime)``: diffusion constant, mm.
- ``eta``: relative index of refraction; ``F_dr``: diffuse Fresnel reflectance;
  ``A = (1 + F_dr) / (1 - F_dr)``; ``F_t``: Fresnel transmittance.
- ``z_r = 1 / sigma_t_prime``, ``z_v = z_r + 4 A D``: depths of the real and
  virtual poles, mm.
- ``R_d``: diffuse reflectance profile, per mm^2 (or per square mesh unit).
- ``E``: irradiance; ``B``: radiosity (``B = sum_k E_k F(A_k, x_o)``, eq. 6).
- ``F``: form factor, the integral of ``R_d`` over an element (eq. 7), dimensionless.
- ``x_o``, ``N_o``: receiver point and normal; ``d``, ``d'``: a pole and its
  projection on the emitter's plane; ``h``: the pole's height above that plane;
  ``R``, ``t``, ``S``: edge distances of Table 2.
- ``mm_per_unit``: millimetres per mesh unit, taken by every entry point.
"""

from .dipole import POLE_CLEARANCE, R_d, R_d_inverse
from .form_factor import DEFAULT_TOLERANCE as FORM_FACTOR_TOLERANCE
from .form_factor import form_factor
from .fresnel import F_dr, F_r, F_t
from .materials import PRESETS, Material
from .reference import brute_force_radiosity, form_factor_reference
from .subsurface import DEFAULT_TOLERANCE, MODES, SubsurfaceSolver, warm_up

__all__ = [
    "DEFAULT_TOLERANCE",
    "FORM_FACTOR_TOLERANCE",
    "MODES",
    "POLE_CLEARANCE",
    "PRESETS",
    "F_dr",
    "F_r",
    "F_t",
    "Material",
    "R_d",
    "R_d_inverse",
    "SubsurfaceSolver",
    "brute_force_radiosity",
    "form_factor",
    "form_factor_reference",
    "warm_up",
]
