"""``scripts/render.py`` in a fresh bpy process: the frames' translucency
follows the deformation, EXR output is 32-bit float."""

import math
import os
import subprocess
import sys
from pathlib import Path

import bpy
import numpy as np
import OpenEXR
import pytest

from . import scenes

ROOT = Path(__file__).resolve().parents[2]


def _animated_scene(path):
    """A marble sphere whose +X half bulges out between frames 1 and 3, seen
    from -Y by an orthographic camera, lit by a sun from the camera's side."""
    ob = scenes.sphere("Blob", subdivisions=3)
    ob.shape_key_add(name="Basis")
    key = ob.shape_key_add(name="Bulge")
    co = np.array([v.co for v in ob.data.vertices])
    co[:, 0] *= np.where(co[:, 0] > 0, 1.6, 1.0)
    key.data.foreach_set("co", co.astype(np.float32).ravel())
    for frame, value in ((1, 0.0), (3, 1.0)):
        key.value = value
        key.keyframe_insert("value", frame=frame)
    sun = scenes.light("SUN", (0, 0, 0), 3.0)
    sun.rotation_euler = (math.radians(70), 0.0, math.radians(20))
    scenes.make_translucent(ob, preset="marble")
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 0.2
    cam.location = (0.0, -1.0, 0.0)
    cam.rotation_euler = (math.radians(90), 0.0, 0.0)
    scene = bpy.context.scene
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x = scene.render.resolution_y = 40
    scene.frame_start, scene.frame_end = 1, 3
    scene.cycles.use_denoising = False
    scene.cycles.filter_width = 0.01
    bpy.ops.wm.save_as_mainfile(filepath=str(path))


def _run(*args, user):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(user))
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "render.py"), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "problems: 0" in out.stdout, out.stdout[-2000:]
    return out.stdout


@pytest.mark.slow
def test_render_script_frames_follow_the_deformation(tmp_path):
    blend = tmp_path / "blob.blend"
    _animated_scene(blend)
    user = tmp_path / "user"
    user.mkdir()
    out = _run(
        blend, "--frames", "1-3", "--output", tmp_path / "exr" / "f_", "--format", "EXR",
        "--engine", "CYCLES", "--samples", "1", user=user,
    )  # fmt: skip
    assert "3 frames" in out
    frames = []
    for f in (1, 2, 3):
        channels = OpenEXR.File(str(tmp_path / "exr" / f"f_{f:04d}.exr")).channels()
        pixels = channels["RGBA"].pixels
        assert pixels.dtype == np.float32
        frames.append(pixels[..., :3].astype(np.float64))
    assert frames[0].max() > 0.05, "the sphere is lit"
    W = frames[0].shape[1]
    # The shape itself is rendered deformed (writing colours during a render
    # must not bring back an earlier frame's shape).
    right_edge = [np.flatnonzero(f.max(axis=(0, 2)) > 1e-3).max() for f in frames]
    assert right_edge[0] < right_edge[1] < right_edge[2], right_edge
    moved = np.abs(frames[2] - frames[0])
    # The camera looks along +Y, so image columns right of the centre are +X.
    right, left = moved[:, W // 2 + 4 :].mean(), moved[:, : W // 2 - 4].mean()
    assert right > 5.0 * left, (right, left)
    assert np.abs(frames[1] - frames[0]).mean() > 0, "frame 2 is between"
    _run(blend, "--frames", "2", "--output", tmp_path / "png" / "f_", "--format", "PNG", "--engine", "CYCLES",
         "--samples", "1", user=user)  # fmt: skip
    assert (tmp_path / "png" / "f_0002.png").is_file()
