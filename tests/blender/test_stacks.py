"""Modifier stacks that change the topology, shared meshes and several
objects: the rendered (evaluated) mesh carries the colours solved on it."""

import bpy
import numpy as np
import pytest

from addon.blender import names
from addon.blender.runtime import RUNTIME

from . import scenes


def _lit_sphere(name="Ball", location=(0.0, 0.0, 0.0)):
    ob = scenes.sphere(name, location=location)
    if "Key" not in bpy.data.objects:
        scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    return ob


def test_subdivision_is_solved_at_the_rendered_resolution():
    ob = _lit_sphere()
    ob.modifiers.new("Subdivision", "SUBSURF").levels = 1
    scenes.make_translucent(ob)
    depsgraph = scenes.update()
    evaluated = ob.evaluated_get(depsgraph).data
    state = RUNTIME.find(ob.session_uid)
    assert len(evaluated.vertices) > len(ob.data.vertices)
    assert state.B.shape == (len(evaluated.vertices), 3)
    assert state.stats["triangles"] == len(evaluated.loop_triangles)
    assert ob.modifiers[-1].name == names.TRANSFER_MODIFIER
    assert np.array_equal(scenes.radiance(ob)[:, :3], state.B)
    assert state.B[:, 0].max() > 10 * state.B[:, 0].min() + 1e-6


def test_subdivision_structure_groups_the_solver_hierarchy():
    """Automatic hierarchy on a subdivided cube: every loop triangle gets the
    cage face it came from (its normal is that face's, on a cube's flat
    sides), and the solver's tree is built within those groups; a stack that
    is not a plain subdivision gets plain clusters."""
    from addon.blender import mesh_io

    bpy.ops.mesh.primitive_cube_add(size=0.1)
    ob = bpy.context.object
    bpy.ops.object.select_all(action="DESELECT")
    mod = ob.modifiers.new("Subdivision", "SUBSURF")
    mod.levels, mod.subdivision_type = 2, "SIMPLE"
    scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    scenes.make_translucent(ob)
    depsgraph = scenes.update()
    mesh = ob.evaluated_get(depsgraph).data
    groups = mesh_io.cage_groups(ob, mesh, render=False)
    assert groups is not None and groups.shape == (len(mesh.loop_triangles),)
    assert np.array_equal(np.bincount(groups), np.full(6, 32))  # 16 quads, 32 triangles per side
    tri_normals = np.empty(3 * len(mesh.loop_triangles), dtype=np.float32)
    mesh.loop_triangles.foreach_get("normal", tri_normals)
    cage_normals = np.array([p.normal for p in ob.data.polygons])
    assert np.all(np.einsum("fc,fc->f", tri_normals.reshape(-1, 3), cage_normals[groups]) > 0.99)
    assert RUNTIME.find(ob.session_uid).stats["face_groups"]
    ob.modifiers.new("Bevel", "BEVEL")
    depsgraph = scenes.update()
    assert mesh_io.cage_groups(ob, ob.evaluated_get(depsgraph).data, render=False) is None
    assert not RUNTIME.find(ob.session_uid).stats["face_groups"]


def test_transfer_stays_last_and_follows_topology_changes():
    ob = _lit_sphere()
    scenes.make_translucent(ob)
    scenes.update()
    n = len(ob.data.vertices)
    assert RUNTIME.find(ob.session_uid).B.shape[0] == n
    ob.modifiers.new("Subdivision", "SUBSURF").levels = 1
    ob.modifiers.new("Triangulate", "TRIANGULATE")
    depsgraph = scenes.update()
    assert ob.modifiers[-1].name == names.TRANSFER_MODIFIER
    state = RUNTIME.find(ob.session_uid)
    assert state.B.shape[0] == len(ob.evaluated_get(depsgraph).data.vertices) > n
    assert np.array_equal(scenes.radiance(ob)[:, :3], state.B)
    assert names.CARRIER_PREFIX + ob.name not in bpy.context.scene.objects
    ob.modifiers.clear()
    scenes.update()
    assert ob.modifiers[-1].name == names.TRANSFER_MODIFIER, "the solve puts a deleted transfer back"
    state = RUNTIME.find(ob.session_uid)
    assert state.B.shape[0] == n
    assert np.array_equal(scenes.radiance(ob)[:, :3], state.B)


def test_linked_duplicates_each_get_their_own_colours():
    a = _lit_sphere("A", location=(-0.15, 0.0, 0.0))
    b = bpy.data.objects.new("B", a.data)
    b.location = (0.15, 0.0, 0.0)
    bpy.context.scene.collection.objects.link(b)
    bpy.data.objects["Key"].location = (-0.15, 0.0, 0.2)
    scenes.make_translucent(a, b)
    scenes.update()
    ca, cb = scenes.radiance(a), scenes.radiance(b)
    assert ca[:, 0].max() > 2.0 * cb[:, 0].max()
    assert np.array_equal(ca[:, :3], RUNTIME.find(a.session_uid).B)
    assert np.array_equal(cb[:, :3], RUNTIME.find(b.session_uid).B)


def test_each_object_keeps_its_own_material():
    a = _lit_sphere("A", location=(-0.1, 0.0, 0.0))
    b = _lit_sphere("B", location=(0.1, 0.0, 0.0))
    bpy.data.objects["Key"].location = (0.0, 0.0, 0.3)
    scenes.make_translucent(a, preset="marble")
    scenes.make_translucent(b, preset="ketchup")
    scenes.update()
    marble, ketchup = scenes.radiance(a)[:, :3], scenes.radiance(b)[:, :3]
    # Mirror images under a light between them: same geometry, same light.
    # Ketchup absorbs green and blue far more than marble does.
    assert ketchup[:, 1].sum() < 0.5 * marble[:, 1].sum()
    assert a.waxwork.preset == "marble" and b.waxwork.preset == "ketchup"


def test_renders_solve_at_render_levels_and_give_the_viewport_its_colours_back(tmp_path):
    ob = _lit_sphere()
    mod = ob.modifiers.new("Subdivision", "SUBSURF")
    mod.levels, mod.render_levels = 0, 1
    scenes.make_translucent(ob)
    scenes.update()
    viewport = RUNTIME.objects[(ob.session_uid, "VIEWPORT")]
    assert viewport.B.shape[0] == len(ob.data.vertices)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0.0, -1.0, 0.0)
    cam.rotation_euler = (1.5708, 0.0, 0.0)
    scene = bpy.context.scene
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 1
    scene.render.resolution_x = scene.render.resolution_y = 8
    scene.render.filepath = str(tmp_path / "still.png")
    bpy.ops.render.render(write_still=True)
    render = RUNTIME.objects[(ob.session_uid, "RENDER")]
    assert render.B.shape[0] > viewport.B.shape[0]
    assert np.array_equal(scenes.radiance(ob)[:, :3], viewport.B)
    # Each solves at its own tolerance; changing the viewport's rebuilds its solver only.
    settings = ob.waxwork
    assert settings.viewport_tolerance != settings.tolerance
    assert viewport.solver.tolerance == pytest.approx(settings.viewport_tolerance)
    assert render.solver.tolerance == pytest.approx(settings.tolerance)
    before = viewport.solver, render.solver
    settings.viewport_tolerance = 0.3
    scenes.update()
    assert viewport.solver is not before[0] and viewport.solver.tolerance == pytest.approx(0.3)
    assert render.solver is before[1]
