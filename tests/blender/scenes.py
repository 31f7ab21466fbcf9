"""Small scenes for the Blender tests, built from numpy arrays."""

import bpy
import numpy as np

from addon.blender import names


def mesh_object(name, vertices, faces, location=(0.0, 0.0, 0.0)):
    """A mesh object linked to the scene, from (V, 3) vertices and faces."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices, dtype=float).tolist(), [], np.asarray(faces).tolist())
    mesh.update()
    ob = bpy.data.objects.new(name, mesh)
    ob.location = location
    bpy.context.scene.collection.objects.link(ob)
    return ob


def grid(n, half, z=0.0):
    """(V, 3) vertices and (n^2, 4) quads of a square grid in the plane z."""
    t = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(t, t, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    q = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)
    return v, q


def slab(n, half, thickness):
    """A closed box (V, 3), (F, 4): an n x n grid on top and on the bottom,
    joined by one band of side quads; call ``outward`` on the mesh after."""
    v_top, q = grid(n, half, 0.5 * thickness)
    v = np.concatenate([v_top, v_top * [1.0, 1.0, -1.0]])
    off = len(v_top)
    m = n + 1
    ring = [i * m for i in range(n)] + [n * m + j for j in range(n)]
    ring += [(n - i) * m + n for i in range(n)] + [n - j for j in range(n)]
    sides = [[a, b, b + off, a + off] for a, b in zip(ring, ring[1:] + ring[:1], strict=True)]
    return v, q.tolist() + (q[:, ::-1] + off).tolist() + sides


def outward(ob):
    """Make the face normals of ``ob``'s closed mesh point outwards."""
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(ob.data)
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    bm.to_mesh(ob.data)
    bm.free()


def sphere(name, subdivisions=2, radius=0.05, location=(0.0, 0.0, 0.0)):
    """An icosphere (80 triangles at subdivisions 2, 320 at 3)."""
    bpy.ops.mesh.primitive_ico_sphere_add(subdivisions=subdivisions, radius=radius, location=location)
    ob = bpy.context.object
    ob.name = name
    return ob


def light(kind, location, energy, name=None, **settings):
    """A light object of ``kind`` linked to the scene."""
    data = bpy.data.lights.new(name or kind.lower(), kind)
    data.energy = energy
    for key, value in settings.items():
        setattr(data, key, value)
    ob = bpy.data.objects.new(name or kind.lower(), data)
    ob.location = location
    bpy.context.scene.collection.objects.link(ob)
    return ob


def make_translucent(*objects, preset="KEEP"):
    for ob in bpy.context.selected_objects:
        ob.select_set(False)
    for ob in objects:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]
    assert bpy.ops.waxwork.make_translucent(preset=preset) == {"FINISHED"}


def update():
    """Evaluate the depsgraph (runs depsgraph_update_post) and return it."""
    bpy.context.view_layer.update()
    return bpy.context.evaluated_depsgraph_get()


def radiance(ob):
    """The ``waxwork_radiance`` colours (V, 4) of ``ob``'s evaluated mesh."""
    mesh = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).data
    attribute = mesh.attributes[names.ATTRIBUTE]
    buf = np.empty(len(mesh.vertices) * 4, dtype=np.float32)
    attribute.data.foreach_get("color", buf)
    return buf.reshape(-1, 4)


def rig(ob, name="Rig", length=0.05, weight=lambda co: co[:, 2] > 0):
    """An armature with one bone at the origin deforming the vertices of
    ``ob`` for which ``weight(co)`` holds."""
    data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    bone = data.edit_bones.new("Bone")
    bone.head, bone.tail = (0.0, 0.0, 0.0), (0.0, 0.0, length)
    bpy.ops.object.mode_set(mode="OBJECT")
    co = np.array([v.co for v in ob.data.vertices])
    group = ob.vertex_groups.new(name="Bone")
    group.add(np.flatnonzero(weight(co)).tolist(), 1.0, "REPLACE")
    ob.modifiers.new("Armature", "ARMATURE").object = arm
    arm.pose.bones["Bone"].rotation_mode = "XYZ"
    return arm


def pose(arm, angle):
    arm.pose.bones["Bone"].rotation_euler = (angle, 0.0, 0.0)


def world(rgb, strength=1.0):
    """A scene world of uniform colour ``rgb`` (through its Background node)."""
    w = bpy.data.worlds.new("World")
    if bpy.app.version < (5, 0, 0):
        w.use_nodes = True
    background = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    background.inputs["Color"].default_value = (*rgb, 1.0)
    background.inputs["Strength"].default_value = strength
    bpy.context.scene.world = w
    return w


def set_world(w, rgb):
    background = next(n for n in w.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    background.inputs["Color"].default_value = (*rgb, 1.0)
