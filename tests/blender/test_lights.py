"""Light units against Cycles: a white diffuse plane lit by each light type
renders as E / pi, with E from ``lights_blender_to_solver`` and the solver's
irradiance functions (no Fresnel factor)."""

import math

import bpy
import numpy as np
import OpenEXR
import pytest

from addon.blender import lights as scene_lights
from addon.solver.irradiance import ambient_irradiance, point_irradiance, polygon_irradiance, sun_irradiance

from . import scenes

N = 16  # pixels per side; the plane is 2 x 2 and fills the frame


def _render_plane(tmp_path, samples):
    """Render the white diffuse plane from above with Cycles; (N, N, 3) linear
    pixels and the plane points (N, N, 3) their centres look at."""
    scene = bpy.context.scene
    ob = scenes.mesh_object("Plane", [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], [[0, 1, 2, 3]])
    material = bpy.data.materials.new("White")
    if bpy.app.version < (5, 0, 0):
        material.use_nodes = True
    tree = material.node_tree
    tree.nodes.clear()
    diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
    diffuse.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    out = tree.nodes.new("ShaderNodeOutputMaterial")
    tree.links.new(diffuse.outputs["BSDF"], out.inputs["Surface"])
    ob.data.materials.append(material)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 2.0
    cam.location = (0.0, 0.0, 5.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = 0
    scene.cycles.filter_width = 0.01
    scene.cycles.sample_clamp_direct = 0.0
    scene.render.resolution_x = scene.render.resolution_y = N
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(tmp_path / "cycles.exr")
    bpy.ops.render.render(write_still=True)
    pixels = OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels[..., :3]
    t = -1.0 + (np.arange(N) + 0.5) * 2.0 / N
    X, Y = np.meshgrid(t, -t)  # row 0 is the top of the image (+Y)
    points = np.stack([X, Y, np.zeros_like(X)], axis=-1)
    return np.asarray(pixels, dtype=np.float64), points


def _waxwork_radiance(points):
    """E / pi (N, N, 3) at ``points`` from the scene's lights and world."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    p = points.reshape(-1, 3)
    n = np.tile([0.0, 0.0, 1.0], (len(p), 1))
    E = np.zeros_like(p)
    for light in scene_lights.lights_blender_to_solver(depsgraph):
        if light.kind == "SUN":
            E += sun_irradiance(n, light)
        elif light.kind == "AREA":
            E += polygon_irradiance(p, n, light)
        else:
            E += point_irradiance(p, n, light)
    environment = scene_lights.environment_blender_to_solver(depsgraph.scene_eval.world, {})
    if environment is not None:
        E += ambient_irradiance(n, environment)
    return (E / math.pi).reshape(points.shape)


CASES = {
    "point": ("POINT", (0.3, -0.2, 1.0), (0, 0, 0), {"energy": 100.0, "shadow_soft_size": 0.0}, 1, 1e-4),
    "point soft falloff": (
        "POINT",
        (0.3, -0.2, 1.0),
        (0, 0, 0),
        {"energy": 100.0, "shadow_soft_size": 0.3, "use_soft_falloff": True},
        256,
        3e-3,
    ),
    "point sphere": (
        "POINT",
        (0.3, -0.2, 1.0),
        (0, 0, 0),
        {"energy": 100.0, "shadow_soft_size": 0.3, "use_soft_falloff": False},
        256,
        3e-3,
    ),
    "spot cone and blend": (
        "SPOT",
        (0.1, 0.0, 1.2),
        (0.2, 0.0, 0.0),
        {"energy": 200.0, "shadow_soft_size": 0.0, "spot_size": math.radians(50.0), "spot_blend": 0.4},
        1,
        1e-4,
    ),
    "point colour and exposure": (
        "POINT",
        (-0.2, 0.3, 0.9),
        (0, 0, 0),
        {"energy": 20.0, "shadow_soft_size": 0.0, "color": (1.0, 0.5, 0.25), "exposure": 1.5},
        1,
        1e-4,
    ),
    "sun with angle": ("SUN", (0, 0, 3), (0.5, 0.3, 0.0), {"energy": 3.0, "angle": math.radians(5.0)}, 64, 3e-3),
    "sun": ("SUN", (0, 0, 3), (0.5, 0.3, 0.0), {"energy": 3.0, "angle": 0.0}, 1, 1e-4),
    "area square": (
        "AREA",
        (0.2, 0.1, 0.6),
        (0.3, 0.0, 0.0),
        {"energy": 50.0, "shape": "SQUARE", "size": 0.8},
        512,
        3e-3,
    ),
    "area rectangle": (
        "AREA",
        (-0.3, 0.1, 0.7),
        (0.0, 0.4, 0.0),
        {"energy": 50.0, "shape": "RECTANGLE", "size": 1.2, "size_y": 0.4},
        512,
        3e-3,
    ),
    "area not normalized": (
        "AREA",
        (0.2, 0.1, 0.6),
        (0.3, 0.0, 0.0),
        {"energy": 5.0, "shape": "SQUARE", "size": 0.8, "normalize": False},
        512,
        3e-3,
    ),
    "area disk": ("AREA", (0.0, 0.2, 0.5), (0.0, 0.0, 0.0), {"energy": 30.0, "shape": "DISK", "size": 0.6}, 512, 3e-3),
}


@pytest.mark.parametrize("case", list(CASES))
def test_white_diffuse_plane_renders_as_irradiance_over_pi(tmp_path, case):
    kind, location, rotation, settings, samples, rtol = CASES[case]
    settings = dict(settings)
    rna = getattr(bpy.types, f"{kind.capitalize()}Light").bl_rna.properties
    missing = [key for key in settings if key not in rna]
    if missing:
        pytest.skip(f"bpy {bpy.app.version_string} lights have no {', '.join(missing)} setting")
    ob = scenes.light(kind, location, settings.pop("energy"), **settings)
    ob.rotation_euler = rotation
    ob.visible_camera = False
    pixels, points = _render_plane(tmp_path, samples)
    expected = _waxwork_radiance(points)
    bright = expected[..., 0] > 0.05 * expected[..., 0].max()
    assert bright.sum() > 20
    error = np.abs(pixels[bright] - expected[bright]) / expected[bright]
    assert np.median(error) < rtol, (case, np.median(error), error.max())
    assert np.quantile(error, 0.9) < 3 * rtol, (case, np.quantile(error, 0.9))
    dark = expected[..., 0] == 0
    assert np.all(pixels[dark] < 1e-3 * expected.max())


def test_uniform_world_renders_as_its_colour(tmp_path):
    scenes.world((0.3, 0.5, 0.7), strength=2.0)
    pixels, points = _render_plane(tmp_path, 64)
    expected = _waxwork_radiance(points)
    assert np.allclose(expected, [0.6, 1.0, 1.4])
    assert np.allclose(pixels, expected, rtol=0.02), np.abs(pixels / expected - 1).max()
