"""The Waxwork shader, one node graph shared by every translucent object:
``L = F_t(eta, w_o) * B / pi + F_r(eta, w_o) * glossy`` (section 5.4 of the
paper), with B the ``waxwork_radiance`` colour attribute (linear, unclamped)
and eta the object's ``waxwork.eta``.

A Mix Shader with the Fresnel reflectance as factor gives exactly
``(1 - F_r) * emission + F_r * glossy``; the emission's strength 1/pi turns
radiosity into radiance. The per-object values come through Attribute nodes of
type OBJECT that read ``waxwork.*`` properties, so one material serves every
object. When Waxwork is off for the object, or the add-on is disabled (the
property path no longer resolves and reads 0), the graph falls back to a plain
diffuse surface instead of showing colours that no longer follow the mesh.
"""

import math

import bpy

from . import names

FALLBACK_COLOR = (0.8, 0.8, 0.8, 1.0)
SPECULAR_ROUGHNESS = 0.2


def _node(nodes, kind, x, y, label=""):
    node = nodes.new(kind)
    node.location = (x, y)
    if label:
        node.label = label
    return node


def build_material(material):
    """Fill ``material``'s node tree with the Waxwork graph (nodes by type id,
    sockets by identifier)."""
    if bpy.app.version < (5, 0, 0):
        material.use_nodes = True  # 5.x materials always have a tree (and deprecate the switch)
    tree = material.node_tree
    nodes, links = tree.nodes, tree.links
    nodes.clear()
    output = _node(nodes, "ShaderNodeOutputMaterial", 700, 0)
    radiance = _node(nodes, "ShaderNodeAttribute", -500, 200, "Radiosity B")
    radiance.attribute_type = "GEOMETRY"
    radiance.attribute_name = names.ATTRIBUTE
    emission = _node(nodes, "ShaderNodeEmission", -250, 200, "B / pi")
    emission.inputs["Strength"].default_value = 1.0 / math.pi
    eta = _node(nodes, "ShaderNodeAttribute", -500, -50, "IOR")
    eta.attribute_type = "OBJECT"
    eta.attribute_name = "waxwork.eta"
    fresnel = _node(nodes, "ShaderNodeFresnel", -250, -50)
    glossy = _node(nodes, "ShaderNodeBsdfGlossy", -250, -200, "Specular")
    glossy.inputs["Roughness"].default_value = SPECULAR_ROUGHNESS
    translucent = _node(nodes, "ShaderNodeMixShader", 100, 100, "Fresnel-weighted")
    enabled = _node(nodes, "ShaderNodeAttribute", 100, 350, "Waxwork on")
    enabled.attribute_type = "OBJECT"
    enabled.attribute_name = "waxwork.enabled"
    fallback = _node(nodes, "ShaderNodeBsdfDiffuse", 100, -150, "Waxwork off")
    fallback.inputs["Color"].default_value = FALLBACK_COLOR
    switch = _node(nodes, "ShaderNodeMixShader", 450, 0)
    links.new(radiance.outputs["Color"], emission.inputs["Color"])
    links.new(eta.outputs["Fac"], fresnel.inputs["IOR"])
    links.new(fresnel.outputs["Fac"], translucent.inputs["Fac"])
    links.new(emission.outputs["Emission"], translucent.inputs[1])
    links.new(glossy.outputs["BSDF"], translucent.inputs[2])
    links.new(enabled.outputs["Fac"], switch.inputs["Fac"])
    links.new(fallback.outputs["BSDF"], switch.inputs[1])
    links.new(translucent.outputs["Shader"], switch.inputs[2])
    links.new(switch.outputs["Shader"], output.inputs["Surface"])
    return material


def waxwork_material():
    """The shared Waxwork material, created on first use."""
    material = bpy.data.materials.get(names.MATERIAL)
    if material is None or material.library is not None:
        material = build_material(bpy.data.materials.new(names.MATERIAL))
    return material


def assign(obj):
    """Give every material slot of ``obj``'s mesh the Waxwork material (one
    slot if it has none), remembering the previous ones in
    ``obj.waxwork.previous_materials``."""
    material = waxwork_material()
    slots = obj.data.materials
    settings = obj.waxwork
    if any(m == material for m in slots) and len(settings.previous_materials):
        return
    settings.previous_materials.clear()
    for m in slots:
        settings.previous_materials.add().material = m
    if len(slots) == 0:
        slots.append(material)
    for i in range(len(slots)):
        slots[i] = material


def restore(obj):
    """Put back the materials ``assign`` replaced."""
    settings = obj.waxwork
    slots = obj.data.materials
    previous = [item.material for item in settings.previous_materials]
    slots.clear()
    for m in previous:
        slots.append(m)
    settings.previous_materials.clear()


classes = ()
