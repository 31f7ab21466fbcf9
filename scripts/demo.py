"""Waxwork's demo: two subdivided Suzannes, marble and skin, back-lit so that
light shines through their ears, which an armature flaps. Builds the scene
from nothing, saves it, renders a still and a short animation.

    python scripts/demo.py                      # bpy module, EEVEE, quick
    python scripts/demo.py --levels 2 --frames 24 --resolution 640 360
    blender -b -P scripts/demo.py -- --engine CYCLES

Writes ``renders/demo/demo.blend``, ``still.png`` and ``frame_####.png``
(``--output`` changes the folder).
"""

import argparse
import math
import sys
import time
from pathlib import Path

import bpy
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENGINES = {"EEVEE": "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT", "CYCLES": "CYCLES"}
EARS = {"Ear.L": 1.0, "Ear.R": -1.0}  # bone -> side (sign of x)


def suzanne(name, levels, location, apply=False):
    """Blender's Suzanne with a Subdivision Surface modifier of ``levels``
    (in the viewport and renders), or with it applied."""
    bpy.ops.mesh.primitive_monkey_add(location=location)
    ob = bpy.context.object
    ob.name = ob.data.name = name
    bpy.ops.object.shade_smooth()
    if levels:
        mod = ob.modifiers.new("Subdivision", "SUBSURF")
        mod.levels = mod.render_levels = levels
        if apply:
            bpy.ops.object.modifier_apply(modifier=mod.name)
    return ob


def ear_rig(ob, name):
    """An armature whose two bones bend Suzanne's ears (vertex weights ramp
    from 0 at the ear's root to 1 at its tip)."""
    data = bpy.data.armatures.new(name)
    arm = bpy.data.objects.new(name, data)
    arm.location = ob.location
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for bone, side in EARS.items():
        b = data.edit_bones.new(bone)
        b.head = (side * 0.85, 0.38, 0.2)
        b.tail = (side * 1.35, 0.45, 0.2)
    bpy.ops.object.mode_set(mode="OBJECT")
    n = len(ob.data.vertices)
    co = np.empty(3 * n, dtype=np.float32)
    ob.data.vertices.foreach_get("co", co)
    x = co.reshape(n, 3)[:, 0]
    for bone, side in EARS.items():
        weight = np.clip((side * x - 0.8) / 0.3, 0.0, 1.0)
        group = ob.vertex_groups.new(name=bone)
        for w in np.unique(np.round(weight[weight > 0], 3)):
            group.add(np.flatnonzero(np.round(weight, 3) == w).tolist(), float(w), "REPLACE")
    ob.modifiers.new("Armature", "ARMATURE").object = arm
    ob.modifiers.move(len(ob.modifiers) - 1, 0)  # deform before subdividing
    for bone in EARS:
        arm.pose.bones[bone].rotation_mode = "XYZ"
    return arm


def flap(arm, angle):
    """Bend both ears by ``angle`` radians (up for positive)."""
    for bone in EARS:
        arm.pose.bones[bone].rotation_euler = (angle, 0.0, 0.0)


def ensure_waxwork():
    """Register Waxwork from this repository unless an installed copy runs;
    returns the function that undoes it (bpy 4.5 hangs at exit while Python
    handlers remain)."""
    if any(getattr(h, "__name__", "") == "on_frame_change" for h in bpy.app.handlers.frame_change_post):
        return lambda: None
    sys.path.insert(0, str(ROOT))
    import addon

    addon.register()
    return addon.unregister


def build(levels, frames, resolution, engine):
    """The demo scene, animated over ``frames`` frames."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    heads = []
    for name, preset, x, size in (("Marble", "marble", -1.6, 0.10), ("Skin", "skin1", 1.6, 0.15)):
        ob = suzanne(name, levels, (x, 0.0, 0.0))
        arm = ear_rig(ob, name + " Rig")
        ob.waxwork.preset = preset
        ob.waxwork.scale_mode = "OBJECT_SIZE"
        ob.waxwork.object_size = size
        heads.append((ob, arm))
    for _, arm in heads:
        for f, angle in ((1, -0.25), (1 + frames // 2, 0.45), (frames, -0.25)):
            flap(arm, angle)
            for bone in EARS:
                arm.pose.bones[bone].keyframe_insert("rotation_euler", frame=f)
    for ob in bpy.context.selected_objects:
        ob.select_set(False)
    for ob, _ in heads:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = heads[0][0]
    bpy.ops.waxwork.make_translucent()
    back = bpy.data.objects.new("Back Light", bpy.data.lights.new("Back Light", "POINT"))
    back.data.energy = 2500.0
    back.data.shadow_soft_size = 0.2
    back.location = (0.0, 3.0, 0.8)
    fill = bpy.data.objects.new("Fill Light", bpy.data.lights.new("Fill Light", "AREA"))
    fill.data.energy = 250.0
    fill.data.size = 3.0
    fill.location = (-3.0, -5.0, 3.0)
    fill.rotation_euler = (math.radians(55), 0.0, math.radians(-30))
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    cam.location = (0.0, -8.0, 0.3)
    cam.rotation_euler = (math.radians(89), 0.0, 0.0)
    cam.data.lens = 45
    for ob in (back, fill, cam):
        scene.collection.objects.link(ob)
    scene.camera = cam
    world = bpy.data.worlds.new("Dim")
    if bpy.app.version < (5, 0, 0):
        world.use_nodes = True
    background = next(n for n in world.node_tree.nodes if n.bl_idname == "ShaderNodeBackground")
    background.inputs["Color"].default_value = (0.02, 0.025, 0.03, 1.0)
    scene.world = world
    scene.frame_start, scene.frame_end = 1, frames
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.engine = engine
    scene.eevee.taa_render_samples = 8
    scene.cycles.samples = 16
    scene.view_settings.view_transform = "Standard"
    scene.render.image_settings.file_format = "PNG"
    return heads


def main(argv):
    parser = argparse.ArgumentParser(description="Build and render Waxwork's demo scene.")
    parser.add_argument("--levels", type=int, default=1, help="Subdivision Surface levels (1: 3,936 triangles each)")
    parser.add_argument("--frames", type=int, default=6, help="frames of the animation")
    parser.add_argument("--resolution", type=int, nargs=2, default=(320, 180), metavar=("W", "H"))
    parser.add_argument("--engine", choices=sorted(ENGINES), default="EEVEE")
    parser.add_argument("--output", default=str(ROOT / "renders" / "demo"))
    args = parser.parse_args(argv)
    release = ensure_waxwork()
    try:
        run(args)
    finally:
        release()


def run(args):
    out = Path(args.output).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    build(args.levels, args.frames, tuple(args.resolution), ENGINES[args.engine])
    scene = bpy.context.scene
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "demo.blend"))
    scene.frame_set(1 + args.frames // 2)
    scene.render.filepath = str(out / "still.png")
    bpy.ops.render.render(write_still=True)
    scene.render.filepath = str(out / "frame_")
    bpy.ops.render.render(animation=True)
    print(f"demo.py: {out / 'still.png'} and {args.frames} frames in {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from render import finish

    finish()
