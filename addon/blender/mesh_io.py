"""Mesh data in and out of Blender as float32/int32 numpy buffers: evaluated
positions, corners and triangles in; the ``waxwork_radiance`` colours out.

Colours never go into the object's own mesh. They go into a carrier mesh (one
point per evaluated vertex, in an object linked to no scene) that a
geometry-nodes modifier, kept last in the object's stack, samples by index
onto the evaluated mesh. This one path covers stacks that change the topology
(the colours are solved on, and delivered to, the mesh that is rendered),
meshes shared by several objects, and renders: writing the object's own mesh
during an animation render makes the render depsgraph copy that mesh again
from the original data, whose animated shape-key values are a previous
frame's (measured with bpy 5.3: the render showed frame 1's shape at frame 3).

Timings measured with bpy 5.3 on 100K vertices (``../shared/notes/blender.md``):
``attributes["position"].data.foreach_get("vector", float32)`` 0.05 ms, against
2 ms for ``vertices.foreach_get("co")``; ``foreach_set("color", float32)``
0.1 ms, against 3-6 ms for ``"color_srgb"``.
"""

import bpy
import numpy as np

from . import names

# Attribute type -> (numpy dtype, values per element, foreach key).
ATTRIBUTE_LAYOUT = {
    "FLOAT_VECTOR": (np.float32, 3, "vector"),
    "FLOAT_COLOR": (np.float32, 4, "color"),
    "INT": (np.int32, 1, "value"),
}


def _read(attribute, n, kind):
    """Flat buffer of ``attribute``'s ``n`` elements of type ``kind``."""
    dtype, width, key = ATTRIBUTE_LAYOUT[kind]
    buf = np.empty(n * width, dtype=dtype)
    attribute.data.foreach_get(key, buf)
    return buf


def read_positions(mesh):
    """Positions (V, 3) float32 of ``mesh``, in object space."""
    n = len(mesh.vertices)
    return _read(mesh.attributes["position"], n, "FLOAT_VECTOR").reshape(n, 3)


def read_corner_verts(mesh):
    """Vertex (L,) int32 of each face corner of ``mesh``."""
    attribute = mesh.attributes.get(".corner_vert")
    if attribute is not None:
        return _read(attribute, len(mesh.loops), "INT")
    buf = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", buf)
    return buf


def read_triangles(mesh):
    """Triangles (F, 3) int64 of ``mesh`` (its loop triangles, as vertex indices)."""
    tris = mesh.loop_triangles
    buf = np.empty(len(tris) * 3, dtype=np.int32)
    tris.foreach_get("vertices", buf)
    return buf.reshape(-1, 3).astype(np.int64)


# Modifiers that move vertices and keep the topology.
DEFORM_ONLY = frozenset(
    {
        "ARMATURE",
        "CAST",
        "CORRECTIVE_SMOOTH",
        "CURVE",
        "DISPLACE",
        "HOOK",
        "LAPLACIANDEFORM",
        "LAPLACIANSMOOTH",
        "LATTICE",
        "MESH_DEFORM",
        "SHRINKWRAP",
        "SIMPLE_DEFORM",
        "SMOOTH",
        "SURFACE_DEFORM",
        "WARP",
        "WAVE",
    }
)


def cage_groups(ob, mesh, render):
    """The cage polygon (F,) of each loop triangle of the evaluated ``mesh``
    when it is one Subdivision Surface modifier's result over ``ob``'s own
    mesh (deform-only modifiers aside), else None.

    Blender's subdivision emits each cage polygon's faces together, in cage
    order: an n-gon gives n quads at level 1 and 4 times as many per further
    level. The counts are checked against the evaluated mesh, so GPU
    subdivision (whose CPU mesh is the cage) and any other stack give None.
    """
    levels = None
    for mod in ob.modifiers:
        if not (mod.show_render if render else mod.show_viewport) or _is_transfer(mod):
            continue
        if mod.type == "SUBSURF" and levels is None:
            levels = mod.render_levels if render else mod.levels
        elif mod.type not in DEFORM_ONLY:
            return None
    if not levels:
        return None
    cage = ob.data
    sides = np.empty(len(cage.polygons), dtype=np.int64)
    cage.polygons.foreach_get("loop_total", sides)
    per_polygon = sides * 4 ** (levels - 1)
    if int(per_polygon.sum()) != len(mesh.polygons):
        return None
    polygon = np.empty(len(mesh.loop_triangles), dtype=np.int32)
    mesh.loop_triangles.foreach_get("polygon_index", polygon)
    return np.repeat(np.arange(len(sides)), per_polygon)[polygon]


def counts(mesh):
    """(vertices, faces, corners) of ``mesh``."""
    return (len(mesh.vertices), len(mesh.polygons), len(mesh.loops))


def radiance_solver_to_blender(B, out=None):
    """Linear radiosity B (V, 3) -> flat RGBA float32 (4 V,) for
    ``foreach_set("color")``, alpha 1, reusing ``out`` when its size fits."""
    n = B.shape[0]
    if out is None or out.size != 4 * n:
        out = np.ones(4 * n, dtype=np.float32)
    rgba = out.reshape(n, 4)  # for each vertex: R, G, B, A
    rgba[:, :3] = B
    rgba[:, 3] = 1.0
    return out


def ensure_attribute(mesh):
    """The ``waxwork_radiance`` FLOAT_COLOR point attribute of ``mesh``,
    created (or recreated with the right type and domain) when needed."""
    attribute = mesh.attributes.get(names.ATTRIBUTE)
    if attribute is not None and (attribute.data_type != "FLOAT_COLOR" or attribute.domain != "POINT"):
        mesh.attributes.remove(attribute)
        attribute = None
    if attribute is None:
        attribute = mesh.attributes.new(names.ATTRIBUTE, "FLOAT_COLOR", "POINT")
    return attribute


def _is_transfer(mod):
    return mod.type == "NODES" and mod.node_group is not None and mod.node_group.name.startswith(names.TRANSFER_GROUP)


def _socket(sockets, name, kind):
    """The enabled socket called ``name`` of type ``kind``: node sockets are
    found by identifier where it is stable; these nodes' typed value sockets
    are called "Value" in 5.x but carry type suffixes in some 4.x versions."""
    for s in sockets:
        if s.name == name and s.type == kind and s.enabled:
            return s
    raise KeyError(f"no enabled {kind} socket {name!r} among {[s.identifier for s in sockets]}")


def transfer_group():
    """The geometry-nodes group that stores, on every point of the evaluated
    mesh, the ``waxwork_radiance`` value of the same index in the carrier
    object's mesh (Object Info -> Sample Index -> Store Named Attribute)."""
    group = bpy.data.node_groups.get(names.TRANSFER_GROUP)
    if group is not None and group.bl_idname == "GeometryNodeTree":
        return group
    group = bpy.data.node_groups.new(names.TRANSFER_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Carrier", in_out="INPUT", socket_type="NodeSocketObject")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    inputs = nodes.new("NodeGroupInput")
    inputs.location = (-600, 0)
    info = nodes.new("GeometryNodeObjectInfo")
    info.location = (-400, -150)
    attribute = nodes.new("GeometryNodeInputNamedAttribute")
    attribute.location = (-400, -350)
    attribute.data_type = "FLOAT_COLOR"
    attribute.inputs["Name"].default_value = names.ATTRIBUTE
    index = nodes.new("GeometryNodeInputIndex")
    index.location = (-400, -500)
    sample = nodes.new("GeometryNodeSampleIndex")
    sample.location = (-150, -200)
    sample.data_type = "FLOAT_COLOR"
    sample.domain = "POINT"
    store = nodes.new("GeometryNodeStoreNamedAttribute")
    store.location = (100, 0)
    store.data_type = "FLOAT_COLOR"
    store.domain = "POINT"
    store.inputs["Name"].default_value = names.ATTRIBUTE
    outputs = nodes.new("NodeGroupOutput")
    outputs.location = (320, 0)
    links.new(inputs.outputs[1], info.inputs["Object"])
    links.new(info.outputs["Geometry"], sample.inputs["Geometry"])
    links.new(_socket(attribute.outputs, "Attribute", "RGBA"), _socket(sample.inputs, "Value", "RGBA"))
    links.new(index.outputs["Index"], sample.inputs["Index"])
    links.new(inputs.outputs[0], store.inputs["Geometry"])
    links.new(_socket(sample.outputs, "Value", "RGBA"), _socket(store.inputs, "Value", "RGBA"))
    links.new(store.outputs["Geometry"], outputs.inputs[0])
    return group


def _carrier_identifier(group):
    return next(s.identifier for s in group.interface.items_tree if getattr(s, "socket_type", "") == "NodeSocketObject")


def _get_input(mod, identifier):
    """A geometry-nodes modifier's input value: ``mod.properties.inputs`` in
    5.x, an ID property of the modifier in 4.x."""
    properties = getattr(mod, "properties", None)
    if properties is not None and hasattr(properties, "inputs"):
        item = getattr(properties.inputs, identifier, None)
        return None if item is None else item.value
    return mod.get(identifier)


def _set_input(mod, identifier, value):
    properties = getattr(mod, "properties", None)
    if properties is not None and hasattr(properties, "inputs"):
        getattr(properties.inputs, identifier).value = value
    else:
        mod[identifier] = value


def transfer_modifier(obj):
    """``obj``'s transfer modifier, or None."""
    return next((m for m in obj.modifiers if _is_transfer(m)), None)


def ensure_transfer(obj):
    """``obj``'s carrier object, creating it and the transfer modifier (kept
    last in the stack) when missing."""
    group = transfer_group()
    ident = _carrier_identifier(group)
    mod = transfer_modifier(obj)
    if mod is None:
        mod = obj.modifiers.new(names.TRANSFER_MODIFIER, "NODES")
        mod.node_group = group
        if hasattr(mod, "use_pin_to_last"):
            mod.use_pin_to_last = True
    last = len(obj.modifiers) - 1
    index = list(obj.modifiers).index(mod)
    if index != last:
        obj.modifiers.move(index, last)
    carrier = _get_input(mod, ident)
    if not isinstance(carrier, bpy.types.Object) or carrier.type != "MESH":
        mesh = bpy.data.meshes.new(names.CARRIER_PREFIX + obj.name)
        carrier = bpy.data.objects.new(names.CARRIER_PREFIX + obj.name, mesh)
        _set_input(mod, ident, carrier)
    return carrier


def write_radiance(obj, rgba):
    """Deliver flat RGBA float32 ``rgba`` (4 V,), one colour per vertex of the
    evaluated mesh, through ``obj``'s carrier."""
    mesh = ensure_transfer(obj).data
    n = rgba.size // 4
    if len(mesh.vertices) != n:
        mesh.clear_geometry()
        mesh.vertices.add(n)
    ensure_attribute(mesh).data.foreach_set("color", rgba)
    # 5.x tags the mesh in foreach_set; 4.2 does not, and would keep showing
    # the old colours.
    mesh.update_tag()


def remove_transfer(obj):
    """Remove ``obj``'s transfer modifier and its carrier object and mesh."""
    mod = transfer_modifier(obj)
    if mod is None:
        return
    carrier = _get_input(mod, _carrier_identifier(mod.node_group)) if mod.node_group is not None else None
    obj.modifiers.remove(mod)
    if isinstance(carrier, bpy.types.Object):
        mesh = carrier.data
        bpy.data.objects.remove(carrier)
        if mesh is not None and mesh.users == 0:
            bpy.data.meshes.remove(mesh)
