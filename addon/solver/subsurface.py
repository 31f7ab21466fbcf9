"""The solver's driver: ``SubsurfaceSolver`` turns per-face irradiance E (F, 3)
into radiosity B per face (F, 3) or per vertex (V, 3) on a triangle mesh that
deforms, in one of the evaluation modes of section 5.5.
"""

import time

import numpy as np

from .materials import Material
from .mesh import check_mesh, face_geometry, vertex_average
from .reference import _check_irradiance

DEFAULT_TOLERANCE = 0.02
MODES = ("render", "incremental", "on-the-fly")
HIERARCHIES = ("auto", "clusters", "subdivision")


class SubsurfaceSolver:
    """Multiple subsurface scattering on a deforming triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
        Positions in mesh units.
    faces : (F, 3) int
        Triangles (quads and n-gons triangulated first, see
        ``io_mesh.triangulate``).
    material : Material
    mm_per_unit : float
        Millimetres per mesh unit.
    tolerance : float
        One accuracy knob: the target relative error of B.
    mode : {"render", "incremental", "on-the-fly"}
    hierarchy : {"auto", "clusters", "subdivision"}

    Notes
    -----
    This first engine sums every pair (``reference.brute_force_radiosity``);
    the hierarchical engine replaces it behind the same interface.
    """

    def __init__(
        self, vertices, faces, material, mm_per_unit=1.0, tolerance=DEFAULT_TOLERANCE, mode="render", hierarchy="auto"
    ):
        if not isinstance(material, Material):
            raise TypeError(f"material must be a Material, got {type(material).__name__}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if hierarchy not in HIERARCHIES:
            raise ValueError(f"hierarchy must be one of {HIERARCHIES}, got {hierarchy!r}")
        mm_per_unit = float(mm_per_unit)
        if not (np.isfinite(mm_per_unit) and mm_per_unit > 0):
            raise ValueError(f"mm_per_unit must be a positive number of millimetres, got {mm_per_unit}")
        tolerance = float(tolerance)
        if not (0 < tolerance < 1):
            raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
        self.vertices, self.faces = check_mesh(vertices, faces)
        self.material = material
        self.mm_per_unit = mm_per_unit
        self.tolerance = tolerance
        self.mode = mode
        self.hierarchy = hierarchy
        self.stats = {}
        self._geometry()

    def _geometry(self):
        self.area, self.centroid, self.normal, self.degenerate = face_geometry(self.vertices, self.faces)

    def update_geometry(self, vertices):
        """New positions (V, 3) for the same topology."""
        vertices, _ = check_mesh(vertices, self.faces)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"vertices must keep shape {self.vertices.shape}, got {vertices.shape}")
        self.vertices = vertices
        self._geometry()

    def set_material(self, material):
        if not isinstance(material, Material):
            raise TypeError(f"material must be a Material, got {type(material).__name__}")
        self.material = material

    def face_radiosity(self, irradiance):
        """B (F, 3) at each face's centroid along its normal."""
        from .reference import brute_force_radiosity

        E = _check_irradiance(irradiance, len(self.faces))
        t = time.perf_counter()
        B = brute_force_radiosity(self.vertices, self.faces, E, self.material, self.mm_per_unit)
        self.stats = {
            "faces": len(self.faces),
            "links": len(self.faces) ** 2,
            "seconds": time.perf_counter() - t,
            "mode": self.mode,
        }
        return B

    def vertex_radiosity(self, irradiance):
        """B (V, 3) at vertices: the area-weighted average of the faces around
        each vertex (Gouraud shading, section 5.4)."""
        B = self.face_radiosity(irradiance)
        w = np.where(self.degenerate, 0.0, self.area)
        return vertex_average(self.faces, len(self.vertices), B, w)
