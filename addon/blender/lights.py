"""The scene's lights and world, read from an evaluated depsgraph, as the
solver's ``Light`` records and environment radiance (world units; Blender's
light units, which ``addon/solver/irradiance.py`` documents)."""

import math

import bpy
import numpy as np

from ..solver.irradiance import Light, ellipse_corners, sh9_from_equirect

# An environment image is reduced to SH from at most this many rows (SH up to
# l = 2 are smooth, so a coarse image gives the same coefficients).
ENVIRONMENT_ROWS = 64


def _emitted_color(light):
    """Colour times power (or sun strength) times 2^exposure, times the
    blackbody colour when the light uses a temperature
    (``intern/cycles/blender/light.cpp``)."""
    color = np.array(light.color[:3], dtype=np.float64) * light.energy * 2.0 ** getattr(light, "exposure", 0.0)
    if getattr(light, "use_temperature", False):
        color *= np.array(light.temperature_color[:3], dtype=np.float64)
    return color


def light_blender_to_solver(light, matrix):
    """A ``Light`` for Blender light data ``light`` placed by ``matrix``
    (4, 4) float64, or None for a light that emits nothing."""
    color = _emitted_color(light)
    if not np.any(color > 0):
        return None
    position = matrix[:3, 3]
    axis_z = matrix[:3, 2]
    norm = np.linalg.norm(axis_z)
    if not norm > 0:
        return None
    direction = -axis_z / norm
    common = {"position": position, "direction": direction, "use_shadow": bool(light.use_shadow)}
    if light.type in {"POINT", "SPOT"}:
        extra = {}
        if light.type == "SPOT":
            extra = {"cos_half_angle": math.cos(0.5 * light.spot_size), "blend": float(light.spot_blend)}
        return Light(
            light.type,
            color=color / (4.0 * math.pi),
            radius=float(light.shadow_soft_size),
            soft_falloff=bool(getattr(light, "use_soft_falloff", True)),
            **common,
            **extra,
        )
    if light.type == "SUN":
        return Light("SUN", color=color, **common)
    if light.type == "AREA":
        size_x = light.size
        size_y = light.size_y if light.shape in {"RECTANGLE", "ELLIPSE"} else light.size
        u = matrix[:3, 0] * (0.5 * size_x)
        v = matrix[:3, 1] * (0.5 * size_y)
        if light.shape in {"DISK", "ELLIPSE"}:
            corners = ellipse_corners(position, u, v)
            area = math.pi * np.linalg.norm(np.cross(u, v))
        else:
            corners = position + np.array([-u - v, u - v, u + v, -u + v])
            area = 4.0 * np.linalg.norm(np.cross(u, v))
        if not area > 0:
            return None
        inv_area = 1.0 / area if getattr(light, "normalize", True) else 1.0
        return Light("AREA", color=color * inv_area / math.pi, corners=corners, **common)
    return None


def lights_blender_to_solver(depsgraph):
    """Every visible light of ``depsgraph`` (instances included), as ``Light``s."""
    lights = []
    for inst in depsgraph.object_instances:
        ob = inst.object
        if ob.type != "LIGHT":
            continue
        light = light_blender_to_solver(ob.data, np.array(inst.matrix_world, dtype=np.float64))
        if light is not None:
            lights.append(light)
    return lights


def _background(world):
    """(color socket, strength) of the Background node feeding the active
    World Output, or None."""
    tree = world.node_tree
    if tree is None or (bpy.app.version < (5, 0, 0) and not world.use_nodes):
        return None
    outputs = [n for n in tree.nodes if n.bl_idname == "ShaderNodeOutputWorld"]
    active = next((n for n in outputs if n.is_active_output), outputs[0] if outputs else None)
    if active is None or not active.inputs["Surface"].is_linked:
        return None
    node = active.inputs["Surface"].links[0].from_node
    if node.bl_idname != "ShaderNodeBackground":
        return None
    strength = node.inputs["Strength"]
    return node.inputs["Color"], (1.0 if strength.is_linked else float(strength.default_value))


def environment_blender_to_solver(world, cache):
    """Radiance of ``world`` for the solver: (3,) for a uniform colour, (9, 3)
    SH coefficients for an Environment Texture, or None for no world.

    A Background colour driven by any other node graph falls back to the
    world's viewport colour. ``cache`` (a dict) keeps SH coefficients per
    image, since reading an image's pixels is slow.
    """
    if world is None:
        return None
    found = _background(world)
    if found is None:
        return np.array(world.color[:3], dtype=np.float64)
    color, strength = found
    if not color.is_linked:
        return np.array(color.default_value[:3], dtype=np.float64) * strength
    node = color.links[0].from_node
    image = getattr(node, "image", None)
    if node.bl_idname != "ShaderNodeTexEnvironment" or image is None or node.projection != "EQUIRECTANGULAR":
        return np.array(world.color[:3], dtype=np.float64) * strength
    key = (image.name_full, tuple(image.size), image.filepath)
    if key not in cache:
        width, height = image.size
        if width == 0 or height == 0:
            return np.array(world.color[:3], dtype=np.float64) * strength
        pixels = np.empty(width * height * image.channels, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        rgb = pixels.reshape(height, width, image.channels)[::-1, :, :3]  # Blender stores rows bottom-up
        step = max(1, height // ENVIRONMENT_ROWS)
        cache[key] = sh9_from_equirect(rgb[::step, ::step])
    return cache[key] * strength


def environment_key(environment):
    """Hashable form of an environment from ``environment_blender_to_solver``."""
    return None if environment is None else np.asarray(environment).tobytes()
