"""Benchmark of the Blender glue against issue 4's floors, driven through the
depsgraph (``view_layer.update()`` after each pose change, as the UI does):

1. handler overhead (everything but the solve itself) per update on a
   30K-vertex Suzanne, and the cost of updates that change no input: timed
   with a stub in place of the solver, since the glue's work does not depend
   on the solver's;
2. updates per second posing an armature on a 30K-triangle Suzanne, per
   evaluation mode, with the real solver (unless ``--stub-solver``), each
   update solved in full before the next; and the last pose's error
   against brute force (``accuracy``);
3. an interactive drag (``drag``): the ears bent continuously for some
   seconds, solves in the background, incremental mode with a viewport
   budget: colours written per second, the time from a pose to its colours,
   and each write's error against a converged solve (on-the-fly, from
   scratch, of the same inputs); then how long the shading takes to settle
   after letting go, and its error then.

    python scripts/bench_blender.py [--updates 10] [--modes RENDER INCREMENTAL] [--budgets 0 200000]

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
from benchdocs import host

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
        ob.waxwork.tolerance = ob.waxwork.viewport_tolerance = tolerance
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


def converged(job, s, E):
    """A from-scratch (on-the-fly) solve of ``job``'s inputs and irradiance
    ``E``, with solver ``s``'s settings: B (V, 3)."""
    from addon.solver import SubsurfaceSolver

    vertices = job.positions.astype(np.float64) @ job.stretch.T
    reference = SubsurfaceSolver(vertices, job.faces, job.material, s.mm_per_unit, s.tolerance, mode="on-the-fly")
    return reference.vertex_radiosity(E)


def accuracy(state, tolerance=None, receivers=300):
    """Per-face B of ``state``'s last pose on the fly against
    ``brute_force_radiosity`` on random receivers, in the scene's light
    (the back light and the shadows it casts) and in a uniform one, at the
    viewport's and the render's default tolerances (or ``tolerance``):
    RMS and max relative error over the receivers brighter than 5% of the
    brightest, and the largest error relative to the brightest."""
    from addon.blender.props import VIEWPORT_TOLERANCE
    from addon.solver import DEFAULT_TOLERANCE, SubsurfaceSolver, brute_force_radiosity

    s = state.solver
    faces = np.random.default_rng(0).choice(len(s.faces), receivers, replace=False)
    for light, E in (("scene", state.E), ("uniform", np.ones_like(state.E))):
        R = brute_force_radiosity(s.vertices, s.faces, E, s.material, s.mm_per_unit, receivers=faces)
        bright = R.max(axis=1) > 0.05 * R.max()
        for tol in (tolerance,) if tolerance else (VIEWPORT_TOLERANCE, DEFAULT_TOLERANCE):
            B = SubsurfaceSolver(s.vertices, s.faces, s.material, s.mm_per_unit, tol, mode="on-the-fly")
            B = B.face_radiosity(E)[faces]
            rel = np.abs(B - R)[bright] / R[bright]
            print(
                f"  accuracy, {light} light, tolerance {tol:g}: {bright.sum()} of {receivers} receivers above 5% "
                f"of the brightest: RMS {np.sqrt(np.mean(rel**2)):.1e}, max {rel.max():.1e}; "
                f"largest error of all relative to the brightest {np.abs(B - R).max() / R.max():.1e}"
            )


def error(B, reference):
    """RMS and max of |B - reference| per vertex and channel, relative to
    the reference or, where darker, to 1% of its brightest vertex."""
    rel = np.abs(B - reference) / np.maximum(reference, 0.01 * reference.max(axis=0))
    return float(np.sqrt(np.mean(rel**2))), float(rel.max())


def drag(ob, arm, seconds, runtime, sync, hz=30.0):
    """Bend the ears for ``seconds`` as an artist drags a bone in an
    interactive Blender: a new pose and a depsgraph update every ``1 / hz``
    s, and ``sync.poll`` after each (the timer; solves run in the
    background). Then the artist lets go, and the timer runs until the
    shading has settled.

    Returns per write during the drag (seconds since its pose was read,
    its job's inputs, B, E), and for the settling after it: seconds from
    the last pose, solves, and the last write's (job, B, E)."""
    from concurrent.futures import wait

    state = runtime.find(ob.session_uid)
    posed, writes = {}, []

    def watch(t):
        job = state.job_inputs
        if job is not None and id(job) not in posed:
            posed[id(job)] = (t, job)

    def poll(t):
        solves, job = state.solves, state.job_inputs
        sync.poll()
        if state.solves > solves:
            writes.append((t - posed[id(job)][0], job, state.B.copy(), state.E))
        watch(t)

    start = time.perf_counter()
    while (t := time.perf_counter() - start) < seconds:
        demo.flap(arm, -0.3 + 0.7 * (0.5 - 0.5 * np.cos(np.pi * t)))
        bpy.context.view_layer.update()
        watch(t)
        poll(time.perf_counter() - start)
        time.sleep(max(0.0, 1.0 / hz - (time.perf_counter() - start - t)))
    during, let_go = len(writes), time.perf_counter() - start
    while state.job is not None or state.deferred:
        if state.job is not None:
            wait([state.job])
        else:
            time.sleep(sync.POLL_SECONDS)
        poll(time.perf_counter() - start)
    settle = (time.perf_counter() - start - let_go, len(writes) - during, writes[-1][1:])
    return writes[:during], settle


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
    parser.add_argument("--budgets", nargs="*", type=int, default=[0, 100000, 200000], help="part 3's viewport budgets")
    parser.add_argument("--drag-seconds", type=float, default=6.0, help="part 3's drag")
    parser.add_argument(
        "--no-accuracy", dest="accuracy", action="store_false", help="skip part 2's errors against brute force"
    )
    parser.add_argument(
        "--tolerance", type=float, help="the objects' tolerance, viewport and render (default: the add-on's defaults)"
    )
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
    print(f"host: {host()}")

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
        solver = "stub solver" if args.stub_solver else f"viewport tolerance {state.solver.tolerance:g}"
        print(
            f"rate mesh: {state.stats['triangles']} triangles, {solver}, mode {mode.lower()}: "
            f"first solve {first:.2f} s, "
            f"then {1.0 / statistics.median(walls):.2f} updates/s (median update {ms(walls):.0f} ms, "
            f"solve {ms([s['ms_solve'] / 1000 for s in stats]):.0f} ms, links {state.stats.get('links', 0):,})"
        )
        if state.message:
            print(f"  message: {state.message}")
        if args.accuracy and not args.stub_solver and mode == args.modes[-1]:
            accuracy(state, args.tolerance)

    # 3. Interactive: background solves, incremental mode, viewport budgets.
    sync.SubsurfaceSolver = real_solver
    for budget in args.budgets:
        ob, arm, _ = scene(args.rate_levels, args.rate_triangles, "INCREMENTAL", args.tolerance)
        ob.waxwork.viewport_budget = budget
        bpy.context.view_layer.update()
        RUNTIME.background = True
        try:
            writes, (settle_s, settle_n, last) = drag(ob, arm, args.drag_seconds, RUNTIME, sync)
        finally:
            RUNTIME.background = None
        state = RUNTIME.find(ob.session_uid)
        errors = np.array([error(B, converged(job, state.solver, E)) for _, job, B, E in writes])
        final = error(last[1], converged(last[0], state.solver, last[2]))
        latency = [w[0] for w in writes]
        print(
            f"interactive, budget {budget or 'none'}: {len(writes) / args.drag_seconds:.2f} updates/s over a "
            f"{args.drag_seconds:g} s drag (pose to colours: median {ms(latency):.0f} ms, slowest "
            f"{1000 * max(latency):.0f} ms); error of each against a converged solve: RMS "
            f"{errors[:, 0].min():.1e}-{errors[:, 0].max():.1e}, "
            f"max {errors[:, 1].min():.1e}-{errors[:, 1].max():.1e}; "
            f"settled {settle_s:.2f} s after letting go ({settle_n} solves, {sync.SETTLE_SECONDS:g} s of it "
            f"waiting for still inputs): RMS {final[0]:.1e}, max {final[1]:.1e}"
        )
    addon.unregister()


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:])
