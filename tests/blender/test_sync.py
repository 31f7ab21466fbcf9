"""Updates: deformations re-shade the deformed object only; updates that change
no input are skipped and counted; bad input gives a message and keeps the
previous colours."""

import bpy
import numpy as np
import pytest

from addon.blender import mesh_io, names, props, sync
from addon.blender.runtime import RUNTIME

from . import scenes


@pytest.fixture
def two_balls():
    """Two translucent spheres side by side under a point light; the first is
    rigged (its upper half follows a bone)."""
    a = scenes.sphere("A", location=(-0.1, 0.0, 0.0))
    b = scenes.sphere("B", location=(0.1, 0.0, 0.0))
    arm = scenes.rig(a)
    scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    scenes.make_translucent(a, b, preset="marble")
    scenes.update()
    assert RUNTIME.solves(a.session_uid) == 1 and RUNTIME.solves(b.session_uid) == 1
    return a, b, arm


def _solves(*obs):
    return [RUNTIME.solves(ob.session_uid) for ob in obs]


def test_make_translucent_adds_attribute_material_and_colours(two_balls):
    a, b, _ = two_balls
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for ob in (a, b):
        attribute = ob.evaluated_get(depsgraph).data.attributes[names.ATTRIBUTE]
        assert attribute.data_type == "FLOAT_COLOR" and attribute.domain == "POINT"
        assert ob.modifiers[-1].name == names.TRANSFER_MODIFIER
        assert ob.data.materials[0].name == names.MATERIAL
        colours = scenes.radiance(ob)
        assert np.all(np.isfinite(colours)) and colours[:, 0].max() > 0.1
        assert np.all(colours[:, 3] == 1.0)
        assert RUNTIME.find(ob.session_uid).message == ""


def test_deformation_recolours_only_the_deformed_object(two_balls):
    a, b, arm = two_balls
    before_a, before_b = scenes.radiance(a).copy(), scenes.radiance(b).copy()
    scenes.pose(arm, 0.8)
    scenes.update()
    assert _solves(a, b) == [2, 1]
    moved = np.abs(scenes.radiance(a) - before_a)[:, :3].max(axis=1)
    assert moved.max() > 1e-2 * before_a[:, :3].max(), moved.max()
    assert np.array_equal(scenes.radiance(b), before_b)


def test_updates_that_change_no_input_do_not_solve(two_balls):
    a, b, _ = two_balls
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    bpy.context.scene.collection.objects.link(cam)
    other = scenes.mesh_object("Other", *scenes.grid(2, 0.1), location=(1.0, 0.0, 0.0))
    scenes.update()
    start = dict(RUNTIME.counters)
    edits = [
        lambda: None,  # a redraw: nothing changed
        lambda: setattr(cam, "location", (1.0, 2.0, 3.0)),
        lambda: other.select_set(True),
        lambda: setattr(other, "location", (2.0, 0.0, 0.0)),
        lambda: other.hide_set(True),
        lambda: bpy.context.scene.frame_set(bpy.context.scene.frame_current),
        lambda: a.select_set(True),
        lambda: a.__setitem__("note", 1),
    ]
    for edit in edits:
        edit()
        scenes.update()
    assert _solves(a, b) == [1, 1]
    skipped = sum(RUNTIME.counters[k] - start.get(k, 0) for k in ("skip:unchanged", "skip:no_relevant_change"))
    assert skipped >= 5, dict(RUNTIME.counters)


def test_writing_colours_does_not_loop(two_balls):
    a, b, arm = two_balls
    scenes.pose(arm, 0.3)
    for _ in range(3):
        scenes.update()
    assert _solves(a, b) == [2, 1]


@pytest.mark.parametrize(
    "change",
    [
        lambda a, light, world: setattr(light.data, "energy", 40.0),
        lambda a, light, world: setattr(light, "location", (0.0, 0.2, 0.3)),
        lambda a, light, world: scenes.set_world(world, (0.2, 0.2, 0.2)),
        lambda a, light, world: setattr(a.waxwork, "preset", "skin1"),
        lambda a, light, world: setattr(a.waxwork, "unit_multiplier", 2.0),
        lambda a, light, world: setattr(a, "rotation_euler", (0.0, 0.0, 1.0)),
    ],
    ids=["light energy", "light move", "world colour", "preset", "scale", "object rotation"],
)
def test_every_input_change_resolves(two_balls, change):
    a, _b, _ = two_balls
    world = scenes.world((0.0, 0.0, 0.0))
    scenes.update()
    solved = _solves(a)[0]
    before = scenes.radiance(a).copy()
    change(a, bpy.data.objects["Key"], world)
    scenes.update()
    assert _solves(a)[0] == solved + 1
    assert not np.allclose(scenes.radiance(a), before, rtol=1e-4, atol=0)


def test_frame_changes_follow_a_shape_key_animation():
    ob = scenes.sphere("Blob")
    scenes.light("SUN", (0, 0, 1), 3.0)
    ob.shape_key_add(name="Basis")
    key = ob.shape_key_add(name="Squash")
    co = np.array([v.co for v in ob.data.vertices])
    co[:, 2] *= np.where(co[:, 2] > 0, 0.3, 1.0)
    key.data.foreach_set("co", co.astype(np.float32).ravel())
    key.value = 0.0
    key.keyframe_insert("value", frame=1)
    key.value = 1.0
    key.keyframe_insert("value", frame=5)
    scenes.make_translucent(ob)
    scene = bpy.context.scene
    scene.frame_set(1)
    first = scenes.radiance(ob).copy()
    n = RUNTIME.solves(ob.session_uid)
    scene.frame_set(5)
    assert RUNTIME.solves(ob.session_uid) == n + 1
    assert not np.allclose(scenes.radiance(ob), first, rtol=1e-3)
    scene.frame_set(5)
    assert RUNTIME.solves(ob.session_uid) == n + 1
    scene.frame_set(1)
    assert np.allclose(scenes.radiance(ob), first, rtol=1e-5)


def test_hidden_objects_are_not_solved_and_catch_up_when_shown(two_balls):
    a, b, _ = two_balls
    light = bpy.data.objects["Key"]
    b.hide_set(True)
    light.data.energy = 5.0
    scenes.update()
    assert _solves(a, b) == [2, 1]
    b.hide_set(False)
    scenes.update()
    assert _solves(a, b) == [2, 2]
    quarter = scenes.radiance(b).copy()
    light.data.energy = 20.0
    scenes.update()
    assert np.allclose(scenes.radiance(b)[:, :3], 4.0 * quarter[:, :3], rtol=1e-4)


def test_hidden_light_no_longer_lights(two_balls):
    a, _, _ = two_balls
    bpy.data.objects["Key"].hide_set(True)
    scenes.update()
    assert np.allclose(scenes.radiance(a)[:, :3], 0.0)
    bpy.data.objects["Key"].hide_set(False)
    scenes.update()
    assert scenes.radiance(a)[:, 0].max() > 0.1


def test_self_shadowing_follows_the_light_shadow_switch():
    """A small plate 2 cm above a large one, both one mesh, lit from above:
    the lower plate's centre is in shadow unless the light's shadow is off."""
    v0, q0 = scenes.grid(12, 0.06, 0.0)
    v1, q1 = scenes.grid(4, 0.02, 0.02)
    ob = scenes.mesh_object("Plates", np.concatenate([v0, v1]), np.concatenate([q0, q1 + len(v0)]))
    lamp = scenes.light("POINT", (0.0, 0.0, 0.3), 20.0)
    scenes.make_translucent(ob)
    ob.waxwork.use_world_light = False
    scenes.update()
    centre = np.flatnonzero(np.linalg.norm(v0[:, :2], axis=1) < 1e-9)[0]
    shadowed = scenes.radiance(ob)[centre, 0]
    lamp.data.use_shadow = False
    scenes.update()
    lit = scenes.radiance(ob)[centre, 0]
    assert lit > 3.0 * shadowed, (lit, shadowed)
    lamp.data.use_shadow = True
    ob.waxwork.use_self_shadowing = False
    scenes.update()
    assert scenes.radiance(ob)[centre, 0] == pytest.approx(lit, rel=1e-5)


def test_edit_mode_keeps_colours_and_says_why(two_balls):
    _a, b, _ = two_balls
    before = scenes.radiance(b).copy()
    bpy.context.view_layer.objects.active = b
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.data.objects["Key"].data.energy = 7.0
    scenes.update()
    assert RUNTIME.find(b.session_uid).message == sync.EDIT_MODE_MESSAGE
    assert RUNTIME.counters["skip:edit_mode"] >= 1
    bpy.ops.object.mode_set(mode="OBJECT")
    scenes.update()
    assert RUNTIME.find(b.session_uid).message == ""
    assert np.allclose(scenes.radiance(b)[:, :3], before[:, :3] * 7.0 / 20.0, rtol=1e-4)


def test_bad_geometry_gives_a_message_and_keeps_colours(two_balls):
    _a, b, _ = two_balls
    before = scenes.radiance(b).copy()
    co = np.empty(3 * len(b.data.vertices), dtype=np.float32)
    b.data.vertices.foreach_get("co", co)
    co[0] = np.nan
    b.data.vertices.foreach_set("co", co)
    b.data.update()
    scenes.update()
    state = RUNTIME.find(b.session_uid)
    assert "NaN" in state.message and "previous colours kept" in state.message
    assert np.array_equal(scenes.radiance(b), before)
    assert RUNTIME.counters["errors"] >= 1


def test_mesh_without_faces_gives_a_message():
    ob = scenes.mesh_object("Dots", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [])
    scenes.light("POINT", (0, 0, 1), 10.0)
    scenes.make_translucent(ob)
    scenes.update()
    assert "no faces" in RUNTIME.find(ob.session_uid).message


def test_object_size_scale_of_a_flat_point_is_refused():
    ob = scenes.sphere("Ball")
    scenes.light("POINT", (0, 0, 1), 10.0)
    scenes.make_translucent(ob)
    ob.waxwork.scale_mode = "OBJECT_SIZE"
    ob.scale = (0.0, 0.0, 0.0)
    scenes.update()
    assert "no extent" in RUNTIME.find(ob.session_uid).message


def test_object_size_scale_sets_millimetres_per_unit():
    ob = scenes.sphere("Ball", radius=1.0)
    scenes.light("POINT", (0, 0, 3), 10.0)
    scenes.make_translucent(ob)
    ob.waxwork.scale_mode = "OBJECT_SIZE"
    ob.waxwork.object_size = 0.1
    scenes.update()
    extent = max(ob.dimensions)
    assert RUNTIME.find(ob.session_uid).solver.mm_per_unit == pytest.approx(100.0 / extent, rel=1e-6)


@pytest.mark.parametrize("rotated", [False, True])
def test_rest_extent_is_the_box_of_the_stretched_positions(rotated):
    """Scaled along the object's axes (then the box of the positions,
    scaled) or along rotated axes: the largest side of the box of every
    position mapped by the stretch."""
    rng = np.random.default_rng(7)
    positions = rng.normal(size=(500, 3)).astype(np.float32)
    turn = np.linalg.qr(rng.normal(size=(3, 3)))[0] if rotated else np.eye(3)
    matrix = np.eye(4)
    matrix[:3, :3] = turn @ np.diag([2.0, 0.5, 3.0]) @ turn.T
    stretch = sync.polar_stretch(matrix)
    mapped = positions.astype(np.float64) @ stretch.T
    expected = float(np.max(mapped.max(axis=0) - mapped.min(axis=0)))
    assert props.rest_extent(positions, stretch) == pytest.approx(expected, rel=1e-9)


def test_update_now_rebuilds_and_remove_cleans_up(two_balls):
    a, b, _ = two_balls
    bpy.context.view_layer.objects.active = a
    old = RUNTIME.find(a.session_uid).solver
    assert bpy.ops.waxwork.update() == {"FINISHED"}
    assert RUNTIME.find(a.session_uid).solver is not old
    assert _solves(a)[0] == 2
    for ob in bpy.context.selected_objects:
        ob.select_set(False)
    a.select_set(True)
    assert bpy.ops.waxwork.remove() == {"FINISHED"}
    assert not a.waxwork.enabled
    assert mesh_io.transfer_modifier(a) is None
    assert names.CARRIER_PREFIX + a.name not in bpy.data.objects
    assert names.ATTRIBUTE not in a.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.attributes
    assert len(a.data.materials) == 0
    assert RUNTIME.find(a.session_uid) is None
    assert RUNTIME.find(b.session_uid) is not None


def test_deleting_and_renaming_objects(two_balls):
    a, b, arm = two_balls
    b.name = "B renamed"
    scenes.pose(arm, 0.5)
    scenes.update()
    assert _solves(a, b) == [2, 1]
    uid = b.session_uid
    bpy.data.objects.remove(b)
    bpy.data.objects["Key"].data.energy = 3.0
    scenes.update()
    assert _solves(a)[0] == 3
    assert RUNTIME.counters["errors"] == 0
    assert RUNTIME.find(uid) is None, "a deleted object's solver is freed"


class _Spy:
    """Counts calls of a solver's methods, passing them through."""

    def __init__(self, solver):
        self.calls = {"update_geometry": 0, "set_material": 0}
        for name in self.calls:
            method = getattr(solver, name)

            def wrapped(*args, _name=name, _method=method, **kwargs):
                self.calls[_name] += 1
                return _method(*args, **kwargs)

            setattr(solver, name, wrapped)


def test_lights_and_rigid_moves_keep_the_geometry_and_materials_update_coefficients(two_balls):
    a, _, arm = two_balls
    solver = RUNTIME.find(a.session_uid).solver
    spy = _Spy(solver)
    bpy.data.objects["Key"].data.energy = 30.0
    scenes.update()
    a.location = (-0.3, 0.1, 0.0)
    a.rotation_euler = (0.2, 0.0, 0.5)
    scenes.update()
    assert spy.calls == {"update_geometry": 0, "set_material": 0}
    a.waxwork.preset = "skin1"
    scenes.update()
    assert spy.calls == {"update_geometry": 0, "set_material": 1}
    scenes.pose(arm, 0.4)
    scenes.update()
    assert spy.calls == {"update_geometry": 1, "set_material": 1}
    a.scale = (1.0, 1.0, 2.0)
    scenes.update()
    assert spy.calls["update_geometry"] == 2, "a stretch changes the distances"
    assert RUNTIME.find(a.session_uid).solver is solver
    assert _solves(a)[0] == 6
