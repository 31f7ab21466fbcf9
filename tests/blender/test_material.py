"""The Waxwork shader in renders: a back-lit thin slab glows through with
Waxwork on (EEVEE and Cycles), and falls back to an unlit diffuse surface when
Waxwork is off for the object or the add-on is disabled."""

import math

import bpy
import numpy as np
import OpenEXR
import pytest

import addon
from addon.blender import names
from addon.solver import Material
from addon.solver.fresnel import F_t

from . import scenes

ENGINE_EEVEE = "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"


def _backlit_slab():
    """A 6 cm marble slab, 4 mm thick, lit from below by a sun; an
    orthographic camera looks down on its top face; no world."""
    ob = scenes.mesh_object("Slab", *scenes.slab(8, 0.03, 0.004))
    scenes.outward(ob)
    sun = scenes.light("SUN", (0.0, 0.0, -1.0), 5.0)
    sun.rotation_euler = (math.pi, 0.0, 0.0)  # travelling up (+Z)
    scenes.make_translucent(ob, preset="marble")
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 0.04
    cam.location = (0.0, 0.0, 1.0)
    scene = bpy.context.scene
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x = scene.render.resolution_y = 32
    scenes.update()
    return ob


def _render(tmp_path, engine, name):
    scene = bpy.context.scene
    scene.render.engine = engine
    scene.eevee.taa_render_samples = 1
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = str(tmp_path / f"{name}.exr")
    bpy.ops.render.render(write_still=True)
    return np.asarray(OpenEXR.File(scene.render.filepath).channels()["RGBA"].pixels[..., :3], dtype=np.float64)


@pytest.mark.slow
def test_eevee_backlit_thin_slab_is_brighter_with_waxwork_on(tmp_path):
    ob = _backlit_slab()
    on = _render(tmp_path, ENGINE_EEVEE, "on")
    cycles = _render(tmp_path, "CYCLES", "cycles")
    ob.waxwork.enabled = False
    scenes.update()
    off = _render(tmp_path, ENGINE_EEVEE, "off")
    assert on.mean() > 0.02, on.mean()
    assert on.mean() > 20.0 * off.mean(), (on.mean(), off.mean())
    # EEVEE stores half floats; the shader is the same graph in both engines.
    assert np.allclose(on, cycles, rtol=0.01, atol=1e-3), np.abs(on - cycles).max()


def test_cycles_shows_ft_b_over_pi_on_the_top_face(tmp_path):
    """Looking straight down the normal, the emission is F_t(eta, 1) B / pi;
    the glossy lobe reflects nothing (no world, the sun is behind)."""
    ob = _backlit_slab()
    pixels = _render(tmp_path, "CYCLES", "cycles")
    depsgraph = bpy.context.evaluated_depsgraph_get()
    mesh = ob.evaluated_get(depsgraph).data
    buf = np.empty(4 * len(mesh.vertices), np.float32)
    mesh.attributes[names.ATTRIBUTE].data.foreach_get("color", buf)
    B = buf.reshape(-1, 4)[:, :3]
    co = np.array([v.co for v in mesh.vertices])
    centre = np.flatnonzero((np.abs(co[:, 0]) < 0.008) & (np.abs(co[:, 1]) < 0.008) & (co[:, 2] > 0))
    eta = Material.preset("marble").eta
    expected = F_t(eta, 1.0) * B[centre].mean(axis=0) / math.pi
    seen = pixels[12:20, 12:20].reshape(-1, 3).mean(axis=0)
    assert np.allclose(seen, expected, rtol=0.05), (seen, expected)


def test_disabling_the_add_on_falls_back_to_diffuse(tmp_path):
    ob = _backlit_slab()
    on = _render(tmp_path, "CYCLES", "on")
    addon.unregister()
    try:
        ob.update_tag()
        off = _render(tmp_path, "CYCLES", "off")
    finally:
        addon.register()
    assert on.mean() > 0.02
    assert off.mean() < 0.05 * on.mean(), (on.mean(), off.mean())
