"""Registration leaves nothing behind, and the built zip installs, works and
uninstalls cleanly in a fresh Blender session."""

import importlib.util
import platform
import subprocess
import sys
import textwrap
from pathlib import Path

import bpy
import pytest

import addon
from addon.blender import handlers
from addon.blender.runtime import RUNTIME

from . import scenes

ROOT = Path(__file__).resolve().parents[2]
OUR_TYPES = (
    "OBJECT_OT_waxwork_make_translucent",
    "OBJECT_OT_waxwork_update",
    "OBJECT_OT_waxwork_remove",
    "MATERIAL_PT_waxwork",
    "MATERIAL_PT_waxwork_stats",
    "WaxworkObjectSettings",
)


def _our_handlers():
    return [
        (event, h.__name__)
        for event, _ in handlers.HANDLERS
        for h in getattr(bpy.app.handlers, event)
        if getattr(h, "__module__", "").endswith("blender.handlers")
    ]


def test_register_installs_each_handler_once():
    assert sorted(_our_handlers()) == sorted((e, cb.__name__) for e, cb in handlers.HANDLERS)
    handlers.register_handlers()
    assert len(_our_handlers()) == len(handlers.HANDLERS)


def test_unregister_leaves_nothing_and_register_restores():
    ob = scenes.sphere("Ball")
    scenes.light("POINT", (0, 0, 0.3), 10.0)
    scenes.make_translucent(ob)
    scenes.update()
    assert RUNTIME.solves(ob.session_uid) == 1
    addon.unregister()
    try:
        assert _our_handlers() == []
        assert not hasattr(bpy.types.Object, "waxwork")
        for name in OUR_TYPES:
            assert not hasattr(bpy.types, name), name
        assert RUNTIME.objects == {} and not RUNTIME.busy
        ob.location.x += 0.1
        scenes.update()  # nothing of Waxwork runs, nothing fails
        bpy.context.scene.frame_set(3)
    finally:
        addon.register()
    assert ob.waxwork.enabled, "settings survive in the file while the add-on is off"
    ob.location.x += 0.1
    scenes.update()
    assert RUNTIME.solves(ob.session_uid) == 1


CHILD = textwrap.dedent(
    """
    import os, sys
    os.environ["BLENDER_USER_RESOURCES"] = sys.argv[2]
    import bpy
    import numpy as np

    module = "bl_ext.user_default.waxwork"
    bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
    assert module in bpy.context.preferences.addons, list(bpy.context.preferences.addons.keys())
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=2, radius=0.05)
    ob = bpy.context.object
    data = bpy.data.lights.new("L", "POINT")
    data.energy = 10.0
    light = bpy.data.objects.new("L", data)
    light.location = (0.0, 0.0, 0.3)
    bpy.context.scene.collection.objects.link(light)
    assert bpy.ops.waxwork.make_translucent(preset="skin1") == {"FINISHED"}
    bpy.context.view_layer.update()
    mesh = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    buf = np.empty(4 * len(mesh.vertices), np.float32)
    mesh.attributes["waxwork_radiance"].data.foreach_get("color", buf)
    print("MAX", float(buf.reshape(-1, 4)[:, 0].max()))
    bpy.ops.preferences.addon_disable(module=module)
    left = [
        (event, h.__name__)
        for event in dir(bpy.app.handlers)
        if isinstance(getattr(bpy.app.handlers, event), list)
        for h in getattr(bpy.app.handlers, event)
        if getattr(h, "__module__", "").startswith(module)
    ]
    print("HANDLERS", left)
    print("PROPERTY", hasattr(bpy.types.Object, "waxwork"))
    print("TYPES", [n for n in dir(bpy.types) if "waxwork" in n.lower()])
    """
)


def _install_in_a_fresh_session(script, zip_path, tmp_path):
    """Run ``script`` (which installs ``zip_path``) in a new Python with
    isolated user resources; returns their folder, the process and its
    upper-case ``KEY value`` lines."""
    user = tmp_path / "user"
    user.mkdir()
    out = subprocess.run(
        [sys.executable, "-c", script, str(zip_path), str(user)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    lines = dict(line.split(" ", 1) for line in out.stdout.splitlines() if line.split(" ", 1)[0].isupper())
    return user, out, lines


@pytest.mark.slow
def test_installed_zip_works_and_disables_cleanly(tmp_path):
    from scripts.build_extension import build

    (zip_path,) = build(tmp_path / "dist")
    user, out, lines = _install_in_a_fresh_session(CHILD, zip_path, tmp_path)
    assert float(lines["MAX"]) > 0.1, out.stdout
    assert lines["HANDLERS"] == "[]"
    assert lines["PROPERTY"] == "False"
    assert lines["TYPES"] == "[]"
    assert (user / "extensions" / "user_default" / "waxwork" / "blender_manifest.toml").is_file()


WHEELS_CHILD = textwrap.dedent(
    """
    import os, sys
    os.environ["BLENDER_USER_RESOURCES"] = sys.argv[2]
    import bpy

    bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
    from bl_ext.user_default.waxwork.solver import compiled

    print("ENABLED", compiled.ENABLED)
    print("NUMBA", compiled.numba.__file__ if compiled.numba else "")
    sys.stdout.flush()
    os._exit(0)  # the bpy 4.x modules may crash or hang at exit (docs/blender.md)
    """
)


@pytest.mark.slow
@pytest.mark.skipif(
    not (sys.platform == "linux" and platform.machine() == "x86_64"), reason="numba's wheels are tested on linux-x64"
)
def test_a_zip_with_numba_installs_the_wheels_for_its_python(tmp_path):
    """The zip built ``--with-numba`` carries numba's wheels; Blender installs
    those for its own Python with the extension, and the solver's kernels
    run compiled (with the bpy 4.2 environment, which has no numba, from
    those wheels)."""
    from scripts.build_extension import build

    had_numba = importlib.util.find_spec("numba") is not None
    (zip_path,) = build(tmp_path / "dist", ("linux-x64",), ROOT / ".cache" / "wheels")
    user, out, lines = _install_in_a_fresh_session(WHEELS_CHILD, zip_path, tmp_path)
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    installed = user / "extensions" / ".local" / "lib" / version / "site-packages"
    assert (installed / "numba").is_dir() and (installed / "llvmlite").is_dir(), out.stdout
    assert lines["ENABLED"] == "True", out.stdout
    if not had_numba:
        assert lines["NUMBA"].startswith(str(installed)), lines["NUMBA"]
