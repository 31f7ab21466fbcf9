"""``scripts/demo.py`` builds its scene from nothing and renders a still and
frames in which the back-lit ears glow."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_demo_renders_a_still_and_frames(tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    args = ["--levels", "0", "--frames", "2", "--resolution", "64", "36", "--engine", "CYCLES"]
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "demo.py"), *args, "--output", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    for name in ("demo.blend", "still.png", "frame_0001.png", "frame_0002.png"):
        assert (tmp_path / "demo" / name).is_file(), name
    import bpy

    image = bpy.data.images.load(str(tmp_path / "demo" / "still.png"))
    channels = image.channels
    pixels = np.empty(image.size[0] * image.size[1] * channels, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    rgb = pixels.reshape(-1, channels)[:, :3]
    assert rgb.max() > 0.5, "something is lit"
    assert (rgb[:, 0] > rgb[:, 2] + 0.2).sum() > 10, "the skin head shows red light"
