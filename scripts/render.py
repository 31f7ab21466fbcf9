"""Render frames of a .blend file with Waxwork re-shading every frame.

With Blender (the add-on installed and enabled, or not: then it is registered
from this repository):

    blender -b shot.blend -P scripts/render.py -- --frames 1-24 --output //renders/ --format EXR

With the bpy module:

    python scripts/render.py shot.blend --frames 1-24 --output //renders/ --format PNG

Frames are rendered as animations (one per range), so each frame's colours
come from the render depsgraph's ``frame_change_post``; EXR output is 32-bit
linear float, PNG is 8-bit through the scene's view transform.
"""

import argparse
import os
import sys
import time
from pathlib import Path

import bpy

ROOT = Path(__file__).resolve().parents[1]
ENGINES = {
    "EEVEE": "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT",
    "CYCLES": "CYCLES",
    "WORKBENCH": "BLENDER_WORKBENCH",
}


def finish():
    """End a run through the bpy module. The 4.x modules do not exit
    cleanly: 4.2 segfaults at interpreter exit once any property with an
    update callback has been registered (reproduced without Waxwork: one
    ``BoolProperty(update=...)`` registered and unregistered), and 4.5 can
    deadlock at exit in its own delayed file-close thread after a file was
    loaded (docs/blender.md). There the process leaves with ``os._exit``
    once its output is flushed; elsewhere normally."""
    if bpy.app.binary_path == "" and bpy.app.version < (5, 0, 0):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)


def parse_frames(text):
    """'1-24', '5' or '1-3,10-12' -> list of (first, last) ranges."""
    ranges = []
    for part in text.split(","):
        first, _, last = part.strip().partition("-")
        first = int(first)
        last = int(last) if last else first
        if last < first:
            raise argparse.ArgumentTypeError(f"frame range {part!r} ends before it starts")
        ranges.append((first, last))
    return ranges


def parse_args(argv):
    parser = argparse.ArgumentParser(description="Render frames with Waxwork re-shading each frame.")
    parser.add_argument("blend", nargs="?", help="the .blend file (omit when Blender has opened it)")
    parser.add_argument("--frames", type=parse_frames, help="e.g. 1-24 or 1-3,10 (default: the scene's range)")
    parser.add_argument("--output", default="//renders/", help="output path prefix (// is the file's folder)")
    parser.add_argument("--format", choices=("PNG", "EXR"), default="PNG")
    parser.add_argument("--engine", choices=sorted(ENGINES), help="override the scene's render engine")
    parser.add_argument("--samples", type=int, help="override the engine's render samples")
    parser.add_argument("--resolution-percentage", type=int, help="override the output size in percent")
    return parser.parse_args(argv)


def waxwork_runtime():
    """Waxwork's runtime state if its frame handler is installed (from an
    enabled extension or this repository), else None."""
    for h in bpy.app.handlers.frame_change_post:
        module = getattr(h, "__module__", "")
        if getattr(h, "__name__", "") == "on_frame_change" and module.endswith("blender.handlers"):
            return sys.modules[module.rsplit(".", 1)[0] + ".runtime"].RUNTIME
    return None


def ensure_waxwork():
    """Waxwork's runtime state, registering the add-on from this repository
    when no installed copy is enabled; and the function that undoes that
    registration (bpy 4.5 hangs at exit while Python handlers remain)."""
    if waxwork_runtime() is not None:
        return waxwork_runtime(), lambda: None
    sys.path.insert(0, str(ROOT))
    import addon

    addon.register()
    return waxwork_runtime(), addon.unregister


def configure(scene, args):
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):
        settings.media_type = "IMAGE"
    if args.format == "EXR":
        settings.file_format = "OPEN_EXR"
        settings.color_depth = "32"
        settings.exr_codec = "ZIP"
    else:
        settings.file_format = "PNG"
        settings.color_depth = "8"
    if args.engine:
        scene.render.engine = ENGINES[args.engine]
    if args.samples:
        if scene.render.engine == "CYCLES":
            scene.cycles.samples = args.samples
        else:
            scene.eevee.taa_render_samples = args.samples
    if args.resolution_percentage:
        scene.render.resolution_percentage = args.resolution_percentage
    # Waxwork writes colours while the render runs.
    scene.render.use_lock_interface = True


def render(scene, ranges, output):
    """Render each (first, last) range as an animation into ``output``."""
    old = scene.frame_start, scene.frame_end, scene.render.filepath
    scene.render.filepath = output
    try:
        for first, last in ranges:
            scene.frame_start, scene.frame_end = first, last
            bpy.ops.render.render(animation=True)
    finally:
        scene.frame_start, scene.frame_end, scene.render.filepath = old


def main(argv):
    args = parse_args(argv)
    runtime, release = ensure_waxwork()
    try:
        run(args, runtime)
    finally:
        release()


def run(args, runtime):
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    elif not bpy.data.filepath:
        raise SystemExit("render.py: give a .blend file (or open one with blender -b file.blend -P ...)")
    scene = bpy.context.scene
    configure(scene, args)
    ranges = args.frames or [(scene.frame_start, scene.frame_end)]
    t = time.perf_counter()
    render(scene, ranges, args.output)
    frames = sum(last - first + 1 for first, last in ranges)
    seconds = time.perf_counter() - t
    print(
        f"render.py: {frames} frames in {seconds:.1f} s to {bpy.path.abspath(args.output)}; "
        f"Waxwork solves: {runtime.counters['solves']}, problems: {runtime.counters['errors']}"
    )


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    main(argv)
    finish()
