"""Saving and reopening a file, and undo: handlers survive, colours follow."""

import bpy
import numpy as np

from addon.blender import handlers, mesh_io, names
from addon.blender.runtime import RUNTIME

from . import scenes


def _scene():
    ob = scenes.sphere("Ball")
    arm = scenes.rig(ob)
    scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    scenes.make_translucent(ob, preset="skin2")
    scenes.update()
    return ob, arm


def test_save_and_reopen_keeps_colours_and_handlers(tmp_path):
    ob, arm = _scene()
    saved = scenes.radiance(ob).copy()
    path = str(tmp_path / "ball.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    assert RUNTIME.objects == {}, "load_post forgets the previous file"
    for event, callback in handlers.HANDLERS:
        assert sum(h.__name__ == callback.__name__ for h in getattr(bpy.app.handlers, event)) == 1, event
    ob, arm = bpy.data.objects["Ball"], bpy.data.objects["Rig"]
    assert ob.waxwork.enabled and ob.waxwork.preset == "skin2"
    assert np.array_equal(scenes.radiance(ob), saved)
    scenes.pose(arm, 0.7)
    scenes.update()
    assert RUNTIME.solves(ob.session_uid) == 1
    assert not np.allclose(scenes.radiance(ob), saved, rtol=1e-3)


def test_undo_brings_back_matching_colours():
    ob, arm = _scene()
    bpy.ops.ed.undo_push(message="rest")
    rest = scenes.radiance(ob).copy()
    scenes.pose(arm, 0.9)
    scenes.update()
    bpy.ops.ed.undo_push(message="posed")
    posed = scenes.radiance(ob).copy()
    assert not np.allclose(posed, rest, rtol=1e-3)
    bpy.ops.ed.undo()
    scenes.update()
    ob = bpy.data.objects["Ball"]
    assert np.allclose(scenes.radiance(ob), rest, rtol=1e-5)
    bpy.ops.ed.redo()
    scenes.update()
    ob = bpy.data.objects["Ball"]
    assert np.allclose(scenes.radiance(ob), posed, rtol=1e-5)


def test_undo_of_a_preset_change():
    ob, _ = _scene()
    bpy.ops.ed.undo_push(message="skin2")
    skin = scenes.radiance(ob).copy()
    ob.waxwork.preset = "ketchup"
    scenes.update()
    bpy.ops.ed.undo_push(message="ketchup")
    assert not np.allclose(scenes.radiance(ob), skin, rtol=1e-3)
    bpy.ops.ed.undo()
    scenes.update()
    ob = bpy.data.objects["Ball"]
    assert ob.waxwork.preset == "skin2"
    assert np.allclose(scenes.radiance(ob), skin, rtol=1e-5)


def test_undo_step_saved_before_the_solve_gets_fresh_colours():
    """An undo step pushed between an edit and its solve holds the old colours
    with the new pose; undoing back to it must show the new pose's colours."""
    ob, arm = _scene()
    scenes.pose(arm, 0.9)
    bpy.ops.ed.undo_push(message="posed, not solved yet")
    scenes.update()
    posed = scenes.radiance(ob).copy()
    ob.select_set(not ob.select_get())
    bpy.ops.ed.undo_push(message="selection")
    bpy.ops.ed.undo()
    scenes.update()
    ob = bpy.data.objects["Ball"]
    assert np.allclose(scenes.radiance(ob), posed, rtol=1e-5)


def test_undo_handler_rewrites_colours_whose_inputs_did_not_change():
    """Undo may restore colours older than the inputs it restores; the undo
    handler has the cached colours written again without a solve."""
    ob, _ = _scene()
    good = scenes.radiance(ob).copy()
    carrier = mesh_io.ensure_transfer(ob).data
    carrier.attributes[names.ATTRIBUTE].data.foreach_set("color", np.zeros(good.size, np.float32))
    handlers.on_undo()
    scenes.update()
    assert RUNTIME.solves(ob.session_uid) == 1
    assert np.array_equal(scenes.radiance(ob), good)
