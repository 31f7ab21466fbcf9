"""Per-object settings (``Object.waxwork``) and their conversion to the
solver's inputs: a ``Material`` and millimetres per Blender unit."""

import bpy
import numpy as np
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
)

from ..solver import PRESETS, Material
from ..solver.materials import PRESET_ETA
from ..solver.mesh import bounds
from ..solver.subsurface import DEFAULT_TOLERANCE

PRESET_ITEMS = [
    (name, name.capitalize(), f"Jensen et al. 2001, measured {name} (coefficients in 1/mm, eta {PRESET_ETA})")
    for name in sorted(PRESETS)
]
# The viewport's default tolerance, looser than renders' as Blender's viewport
# samples are fewer. At 0.2 the errors on every benchmark mesh, on the fly and
# incremental, stay within a quarter of the solver's accuracy floors (RMS at
# most 2.5e-3, max 1.2e-2; docs/benchmarks.md, Tolerance by mesh; 0.3 comes
# near a third), for 15% fewer links and faster re-shading while posing
# (docs/blender.md). Under a shadowing back light they are about 2.4 times
# those under even light, within the floors (RMS 5.1e-3, max 4.3e-2 on the
# benchmark's Suzanne; docs/limitations.md, Accuracy under uneven light).
VIEWPORT_TOLERANCE = 0.2
MODES = {"RENDER": "render", "INCREMENTAL": "incremental", "ON_THE_FLY": "on-the-fly"}
HIERARCHIES = {"AUTO": "auto", "CLUSTERS": "clusters", "SUBDIVISION": "subdivision"}


def _request_update(self, context):
    """Any setting change re-evaluates the object, whose depsgraph update
    re-runs the solve (the input guard sees the new settings)."""
    self.id_data.update_tag()


def _preset_changed(self, context):
    """Choosing a preset also loads it into the custom coefficients, so that
    custom values start from it."""
    sigma_s_prime, sigma_a = PRESETS[self.preset]
    self.sigma_s_prime = sigma_s_prime
    self.sigma_a = sigma_a
    self.eta = PRESET_ETA
    self.id_data.update_tag()


class WaxworkPreviousMaterial(bpy.types.PropertyGroup):
    """One material slot's material before "Make Translucent", for "Remove"."""

    material: PointerProperty(type=bpy.types.Material)


class WaxworkObjectSettings(bpy.types.PropertyGroup):
    """Waxwork settings of one mesh object (``Object.waxwork``)."""

    enabled: BoolProperty(
        name="Translucent",
        description="Shade this object with Waxwork's subsurface scattering, re-solved as it deforms",
        default=False,
        update=_request_update,
    )
    preset: EnumProperty(
        name="Material",
        description="Measured translucent material",
        items=PRESET_ITEMS,
        default="marble",
        update=_preset_changed,
    )
    use_custom_coefficients: BoolProperty(
        name="Custom Coefficients",
        description="Use the coefficients below instead of the preset's",
        default=False,
        update=_request_update,
    )
    sigma_s_prime: FloatVectorProperty(
        name="Reduced Scattering",
        description="Reduced scattering coefficient per RGB channel, in 1/mm",
        size=3,
        min=1e-6,
        soft_max=30.0,
        precision=4,
        default=PRESETS["marble"][0],
        update=_request_update,
    )
    sigma_a: FloatVectorProperty(
        name="Absorption",
        description="Absorption coefficient per RGB channel, in 1/mm",
        size=3,
        min=0.0,
        soft_max=2.0,
        precision=4,
        default=PRESETS["marble"][1],
        update=_request_update,
    )
    eta: FloatProperty(
        name="IOR",
        description="Relative index of refraction of the surface (Fresnel terms and the dipole's boundary)",
        default=PRESET_ETA,
        min=1.0,
        max=4.0,
        update=_request_update,
    )
    scale_mode: EnumProperty(
        name="Scale",
        description="How big the object is physically (the coefficients are per millimetre)",
        items=[
            ("SCENE", "Scene Units", "One Blender unit is the scene's unit scale times the multiplier"),
            ("OBJECT_SIZE", "Object Size", "The object's largest rest dimension measures the given size"),
        ],
        default="SCENE",
        update=_request_update,
    )
    unit_multiplier: FloatProperty(
        name="Multiplier",
        description="Physical size of one scene unit, as a multiple of the scene's unit scale",
        default=1.0,
        min=1e-6,
        soft_min=1e-3,
        soft_max=1e3,
        update=_request_update,
    )
    object_size: FloatProperty(
        name="Size",
        description="Physical size of the object's largest rest dimension (the paper's marble is 10 cm)",
        subtype="DISTANCE",
        unit="LENGTH",
        default=0.1,
        min=1e-9,
        update=_request_update,
    )
    tolerance: FloatProperty(
        name="Tolerance",
        description=(
            "Quality of renders: smaller is slower and more accurate (objects of a few centimetres need about 0.02)"
        ),
        default=DEFAULT_TOLERANCE,
        min=1e-5,
        max=0.5,
        precision=4,
        update=_request_update,
    )
    viewport_tolerance: FloatProperty(
        name="Viewport Tolerance",
        description=(
            "Quality in the viewport (editing, posing, playback), as Blender's viewport samples: "
            "larger is faster and less accurate"
        ),
        default=VIEWPORT_TOLERANCE,
        min=1e-5,
        max=0.5,
        precision=4,
        update=_request_update,
    )
    mode: EnumProperty(
        name="Mode",
        description="How the solver reuses work between updates",
        items=[
            ("RENDER", "Render", "Keep links; a new light costs a gather, a new shape a full relink"),
            (
                "INCREMENTAL",
                "Incremental",
                "Keep links; a new light costs a gather, a new shape updates only the links it made stale",
            ),
            ("ON_THE_FLY", "On the Fly", "Keep nothing; traverse the hierarchy on every update"),
        ],
        default="INCREMENTAL",
        update=_request_update,
    )
    viewport_budget: IntProperty(
        name="Viewport Budget",
        description=(
            "Incremental mode, while you edit in the viewport: most links a solve recomputes (0: no limit). "
            "With a limit each solve recomputes less, a little less exactly, and the shading settles over "
            "the solves that follow; renders, playback and scripts always solve in full"
        ),
        default=0,
        min=0,
        soft_max=5_000_000,
        step=10_000,
    )
    hierarchy: EnumProperty(
        name="Hierarchy",
        description="Hierarchy of elements the solver links",
        items=[
            (
                "AUTO",
                "Automatic",
                "Face clusters over the mesh that is rendered, grown within each cage face first when that mesh "
                "comes from a Subdivision Surface modifier",
            ),
            ("CLUSTERS", "Clusters", "A tree of face clusters over the mesh that is rendered"),
            (
                "SUBDIVISION",
                "Subdivision",
                "Butterfly subdivision below the mesh, with clusters above: for coarse meshes, "
                "solves a smoother, finer surface",
            ),
        ],
        default="AUTO",
        update=_request_update,
    )
    use_world_light: BoolProperty(
        name="World Light",
        description="Light from the world's colour enters the object as ambient light",
        default=True,
        update=_request_update,
    )
    use_self_shadowing: BoolProperty(
        name="Self-Shadowing",
        description="The object shadows itself from point, spot and sun lights (shadow maps)",
        default=True,
        update=_request_update,
    )
    shadow_resolution: IntProperty(
        name="Shadow Resolution",
        description="Texels per side of each shadow map",
        default=256,
        min=16,
        max=2048,
        update=_request_update,
    )
    previous_materials: CollectionProperty(type=WaxworkPreviousMaterial, options={"HIDDEN"})


def material_from_settings(settings):
    """The solver's ``Material`` for ``settings`` (raises ``ValueError`` on
    coefficients the solver refuses)."""
    if settings.use_custom_coefficients:
        return Material(tuple(settings.sigma_s_prime), tuple(settings.sigma_a), settings.eta)
    sigma_s_prime, sigma_a = PRESETS[settings.preset]
    return Material(sigma_s_prime, sigma_a, settings.eta)


def mm_per_unit(settings, scene, rest_extent):
    """Millimetres per Blender unit of world space.

    ``rest_extent`` is the largest side of the object's rest bounding box in
    world units (used by the "Object Size" scale only).
    """
    mm_per_bu = 1000.0 * scene.unit_settings.scale_length
    if settings.scale_mode == "OBJECT_SIZE":
        if not rest_extent > 0:
            raise ValueError("the object has no extent, so it has no size to scale to")
        return settings.object_size * mm_per_bu / rest_extent
    return mm_per_bu * settings.unit_multiplier


def rest_extent(positions, stretch):
    """Largest side (float) of the bounding box of ``positions`` (V, 3) after
    the linear map ``stretch`` (3, 3); 0 for no positions. A diagonal
    ``stretch`` (no rotated non-uniform scale) scales the box of
    ``positions`` itself, in a quarter of the time (0.10 against 0.37 ms at
    31K vertices)."""
    if len(positions) == 0:
        return 0.0
    diagonal = np.diag(stretch)
    if np.abs(stretch - np.diag(diagonal)).max() <= 1e-12 * np.abs(stretch).max():
        lo, hi = bounds(positions)
        return float(np.max((hi.astype(np.float64) - lo) * np.abs(diagonal)))
    p = positions.astype(np.float64) @ stretch.T
    lo, hi = bounds(p)
    return float(np.max(hi - lo))


classes = (WaxworkPreviousMaterial, WaxworkObjectSettings)


def register():
    bpy.types.Object.waxwork = PointerProperty(type=WaxworkObjectSettings)


def unregister():
    del bpy.types.Object.waxwork
