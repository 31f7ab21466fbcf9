"""Benchmark of the Blender glue against issue 4's floors, driven through the
depsgraph (``view_layer.update()`` after each pose change, as the UI does):

1. handler overhead (everything but the solve itself) per update on a
   30K-vertex Suzanne, and the cost of updates that change no input: timed
   with a stub in place of the solver, since the glue's work does not depend
   on the solver's;
2. updates per second posing an armature on a 30K-triangle Suzanne, per
   evaluation mode, with the real solver (unless ``--stub-solver``).

    python scripts/bench_blender.py [--updates 10] [--modes RENDER INCREMENTAL] [--tolerance 0.1]

Prints one line per figure; nothing is asserted.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import bpy
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import demo  # the demo's Suzanne and ear rig

ROOT = Path(__file__).resolve().parents[1]


def suzanne_mesh(levels, triangles=None):
    """Suzanne with ``levels`` of subdivision applied, decimated (collapse) to
    about ``triangles`` triangles when given, with the demo's ear rig."""
    ob = demo.suzanne("Suzanne", levels, (0.0, 0.0, 0.0), apply=True)
    if triangles:
        current = sum(len(p.vertices) - 2 for p in ob.data.polygons)
        mod = ob.modifiers.new("Decimate", "DECIMATE")
        mod.ratio = min(1.0, triangles / current)
        bpy.ops.object.modifier_apply(modifier=mod.name)
    arm = demo.ear_rig(ob, "Rig")
    return ob, arm


def scene(levels, triangles, mode, tolerance=None):
    bpy.ops.wm.read_homefile(use_empty=True)
    ob, arm = suzanne_mesh(levels, triangles)
    for o in bpy.context.selected_objects:
        o.select_set(False)
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.waxwork.make_translucent(preset="marble")
    ob.waxwork.scale_mode = "OBJECT_SIZE"
    ob.waxwork.mode = mode
    if tolerance:
        ob.waxwork.tolerance = tolerance
    back = bpy.data.objects.new("Back", bpy.data.lights.new("Back", "POINT"))
    back.data.energy = 1500.0
    back.location = (0.0, 3.0, 0.8)
    cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    for o in (back, cam):
        bpy.context.scene.collection.objects.link(o)
    return ob, arm, cam


class StubSolver:
    """Stands in for ``SubsurfaceSolver`` with the same interface and almost
    no work, to time the glue alone."""

    def __init__(self, vertices, faces, material, mm_per_unit=1.0, mode="render", **settings):
        self.n, self.mode, self.stats = len(vertices), mode, {}

    def update_geometry(self, vertices):
        pass

    def set_material(self, material):
        pass

    def vertex_radiosity(self, irradiance):
        return np.full((self.n, 3), float(irradiance.mean()))


class HandlerClock:
    """Wall time spent inside Waxwork's sync, per call."""

    def __init__(self, sync_module):
        self.module = sync_module
        self.original = sync_module.sync
        self.seconds = []

    def __enter__(self):
        def timed(*args, **kwargs):
            t = time.perf_counter()
            try:
                return self.original(*args, **kwargs)
            finally:
                self.seconds.append(time.perf_counter() - t)

        self.module.sync = timed
        return self

    def __exit__(self, *exc):
        self.module.sync = self.original


def pose_updates(ob, arm, n, runtime):
    """Pose the ears ``n`` times; per update: wall seconds and the state's stats."""
    walls, stats = [], []
    for i in range(n):
        demo.flap(arm, -0.3 + 0.7 * ((i * 0.37) % 1.0))
        t = time.perf_counter()
        bpy.context.view_layer.update()
        walls.append(time.perf_counter() - t)
        state = runtime.find(ob.session_uid)
        stats.append(dict(state.stats) if state else {})
    return walls, stats


def ms(seconds):
    return 1000.0 * statistics.median(seconds)


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--modes", nargs="*", default=["RENDER", "INCREMENTAL"], help="none: skip part 2")
    parser.add_argument("--overhead-levels", type=int, default=3, help="Suzanne levels for the 30K-vertex mesh")
    parser.add_argument("--rate-levels", type=int, default=3)
    parser.add_argument("--rate-triangles", type=int, default=30000)
    parser.add_argument("--stub-solver", action="store_true", help="part 2 with the stub solver too")
    parser.add_argument("--tolerance", type=float, help="the objects' solver tolerance (default: the solver's)")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    import addon
    from addon.blender import sync
    from addon.blender.runtime import RUNTIME
    from addon.solver import compiled, warm_up

    addon.register()
    warm_up()  # compilation (or loading numba's cache) is not timed
    real_solver = sync.SubsurfaceSolver
    kernels = f"compiled (numba {compiled.numba.__version__})" if compiled.ENABLED else "numpy only"
    print(f"bench_blender: bpy {bpy.app.version_string}, {args.updates} updates per figure (medians), {kernels}")

    # 1. Handler overhead, 30K vertices.
    sync.SubsurfaceSolver = StubSolver
    ob, arm, cam = scene(args.overhead_levels, None, "RENDER", args.tolerance)
    n_vertices = len(ob.data.vertices)
    ob.waxwork.enabled = False
    bpy.context.view_layer.update()
    baseline, _ = pose_updates(ob, arm, args.updates, RUNTIME)
    ob.waxwork.enabled = True
    bpy.context.view_layer.update()
    with HandlerClock(sync) as clock:
        walls, stats = pose_updates(ob, arm, args.updates, RUNTIME)
    solve = [s["ms_solve"] / 1000 for s in stats]
    irradiance = [s["ms_irradiance"] / 1000 for s in stats]
    overhead = [s["ms_overhead"] / 1000 for s in stats]
    handler_minus_solve = [h - s for h, s in zip(clock.seconds, solve, strict=True)]
    print(f"overhead mesh: {n_vertices} vertices, {stats[-1]['triangles']} triangles, stub solver")
    print(f"  Blender's own evaluation per pose (Waxwork off): {ms(baseline):.1f} ms")
    print(f"  update wall time with Waxwork: {ms(walls):.1f} ms")
    print(f"  handler minus solve: {ms(handler_minus_solve):.1f} ms")
    print(
        f"    of which read, compare and write: {ms(overhead):.1f} ms; lights and shadow maps: {ms(irradiance):.1f} ms"
    )
    print(f"  solve (update_geometry + vertex_radiosity): {ms(solve):.1f} ms")
    print(f"  re-evaluation after the write: {ms(walls) - ms(baseline) - ms(clock.seconds):.1f} ms")
    ob.waxwork.use_self_shadowing = False
    bpy.context.view_layer.update()
    _, stats = pose_updates(ob, arm, args.updates, RUNTIME)
    print(f"  lights without shadow maps: {ms([s['ms_irradiance'] / 1000 for s in stats]):.1f} ms")
    ob.waxwork.use_self_shadowing = True
    bpy.context.view_layer.update()
    solves_before = RUNTIME.counters["solves"]
    with HandlerClock(sync) as clock:
        for i in range(args.updates):
            cam.location = (i * 0.1, -5.0, 0.0)
            bpy.context.view_layer.update()
            ob.select_set(i % 2 == 0)
            bpy.context.view_layer.update()
    print(
        f"  updates changing no input (camera, selection): {len(clock.seconds)} updates, "
        f"{RUNTIME.counters['solves'] - solves_before} solves, handler {ms(clock.seconds):.2f} ms each"
    )

    # 2. Update rate, 30K triangles.
    if not args.stub_solver:
        sync.SubsurfaceSolver = real_solver
    for mode in args.modes:
        ob, arm, _ = scene(args.rate_levels, args.rate_triangles, mode, args.tolerance)
        t = time.perf_counter()
        bpy.context.view_layer.update()
        first = time.perf_counter() - t
        walls, stats = pose_updates(ob, arm, args.updates, RUNTIME)
        state = RUNTIME.find(ob.session_uid)
        solver = "stub solver" if args.stub_solver else f"tolerance {ob.waxwork.tolerance:g}"
        print(
            f"rate mesh: {state.stats['triangles']} triangles, {solver}, mode {mode.lower()}: "
            f"first solve {first:.2f} s, "
            f"then {1.0 / statistics.median(walls):.2f} updates/s (median update {ms(walls):.0f} ms, "
            f"solve {ms([s['ms_solve'] / 1000 for s in stats]):.0f} ms, links {state.stats.get('links', 0):,})"
        )
        if state.message:
            print(f"  message: {state.message}")
    addon.unregister()


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
