"""The update: for each translucent object of a depsgraph, compare every input
of the solve with what was last solved (topology, positions, transform,
settings, lights, world), redo only the steps whose inputs changed, and write
the colours. Every call ends without raising: failures become messages in the
panel and the previous colours stay.

Steps, by what changed:

- topology, scale, tolerance (the viewport's or the render's), mode or
  hierarchy: a new ``SubsurfaceSolver``;
- positions or the object's stretch: ``update_geometry``;
- material: ``set_material`` (incremental relinking is the solver's business);
- positions, transform, lights, world, eta or shadow settings: a new
  irradiance E, hence a new gather B (no relinking in render mode).

The solver works in a frame where a rigid motion of the object changes
nothing: object-space positions times the symmetric factor P of the polar
decomposition ``matrix_world = R P`` (distances are those of world space).
Irradiance is gathered in world space.

What Blender holds is read in the main thread into a ``_Job`` of plain
arrays; ``_solve`` (numpy only) runs it, at once, or for viewport updates in
an interactive session in a worker thread, in which case the ``poll`` timer
writes the colours (``_finish``) when it is done.
"""

import time
import traceback
from concurrent.futures import wait
from dataclasses import dataclass

import bpy
import numpy as np

from ..solver import SubsurfaceSolver, warm_up
from ..solver.irradiance import face_irradiance
from ..solver.mesh import bounds
from . import lights as scene_lights
from . import mesh_io, props
from .runtime import RUNTIME

# Events whose viewport solves run in a background thread in an interactive
# session (``Runtime.solves_in_background``), so that posing and editing do
# not wait for them. Frame changes solve at once, so that each frame shows
# its own colours (playback, viewport renders of an animation, scripts that
# step frames); so do "Update now" and renders.
BACKGROUND_EVENTS = ("depsgraph_update", "catch_up", "settle")
# Seconds between looks at background solves.
POLL_SECONDS = 0.05
# Seconds the inputs stay still before solves that only settle (links a
# viewport budget deferred) start: while the artist poses, new poses go first.
SETTLE_SECONDS = 0.3
EDIT_MODE_MESSAGE = "In Edit Mode: colours are kept and update when you leave Edit Mode"
# Updates of these datablock types may change a solve's inputs; updates of
# other objects (cameras, unrelated meshes) cannot.
RELEVANT_ID_TYPES = (
    bpy.types.Mesh,
    bpy.types.Light,
    bpy.types.World,
    bpy.types.Scene,
    bpy.types.NodeTree,
    bpy.types.Collection,
    bpy.types.Image,
)


class SolveError(Exception):
    """A problem with one object's input, shown in its panel."""


def is_relevant(depsgraph):
    """Whether any update in ``depsgraph`` may change a translucent object's
    inputs (its own geometry or transform, a light, the world, the scene)."""
    for update in depsgraph.updates:
        idb = update.id
        if isinstance(idb, bpy.types.Object):
            ob = idb.original
            if ob.type == "LIGHT" or ob.is_instancer or (ob.type == "MESH" and ob.waxwork.enabled):
                return True
        elif isinstance(idb, RELEVANT_ID_TYPES):
            return True
    return False


def translucent_objects(depsgraph):
    """Evaluated translucent mesh objects visible in ``depsgraph``
    (``depsgraph.objects`` leaves out hidden objects, and instances, which
    share their original's colours)."""
    return [ob for ob in depsgraph.objects if ob.type == "MESH" and ob.original.waxwork.enabled]


def polar_stretch(matrix):
    """Symmetric factor P (3, 3) of ``matrix[:3, :3] = R P`` (R orthogonal):
    ``|P x| = |M x|`` for every x, and P is the same after any rotation or
    translation of the object."""
    _, s, Vt = np.linalg.svd(matrix[:3, :3])
    return (Vt.T * s) @ Vt


def _same_positions(p, q):
    """Whether float32 positions (V, 3) agree to float32 rounding of the
    mesh's size: deform modifiers at rest (an armature in its rest pose) move
    vertices by a few ulps when the object moves."""
    lo, hi = bounds(p)
    extent = float(np.max(hi - lo)) if len(p) else 0.0
    return float(np.max(np.abs(p - q))) <= 8.0 * np.finfo(np.float32).eps * extent


def _same_stretch(P, Q):
    """Whether two polar factors agree to the rounding of Blender's float32
    matrices (a rotated matrix is orthogonal only to about 1e-7)."""
    return np.allclose(P, Q, rtol=0.0, atol=1e-6 * max(float(np.abs(P).max()), 1e-300))


class _Scene:
    """Inputs shared by every object of one update, read once and on demand."""

    def __init__(self, depsgraph):
        self.depsgraph = depsgraph
        self._lights = None
        self._environment = False

    @property
    def lights(self):
        if self._lights is None:
            self._lights = scene_lights.lights_blender_to_solver(self.depsgraph)
        return self._lights

    @property
    def environment(self):
        if self._environment is False:
            world = self.depsgraph.scene_eval.world
            self._environment = scene_lights.environment_blender_to_solver(world, RUNTIME.environment_cache)
        return self._environment


def sync(scene, depsgraph, event, force=()):
    """Bring every translucent object of ``depsgraph`` up to date.

    Parameters
    ----------
    scene : bpy.types.Scene
    depsgraph : bpy.types.Depsgraph
        Viewport or render; its evaluated data are the inputs.
    event : str
        What called: "depsgraph_update", "frame_change", "update_now", ...
        (counted in ``RUNTIME.counters``).
    force : collection of int
        ``session_uid``s of objects to rebuild and solve even if no input
        changed.
    """
    if RUNTIME.busy:
        RUNTIME.counters["skip:reentrant"] += 1
        return
    RUNTIME.busy = True
    try:
        RUNTIME.counters[event] += 1
        if event == "depsgraph_update" and not force and not is_relevant(depsgraph):
            RUNTIME.counters["skip:no_relevant_change"] += 1
            return
        shared = _Scene(depsgraph)
        asynchronous = RUNTIME.solves_in_background() and depsgraph.mode == "VIEWPORT" and event in BACKGROUND_EVENTS
        for ob_eval in translucent_objects(depsgraph):
            uid = ob_eval.original.session_uid
            update_object(scene, ob_eval, shared, uid in force, asynchronous and uid not in force, event)
        RUNTIME.prune({ob.session_uid for ob in bpy.data.objects if ob.type == "MESH" and ob.waxwork.enabled})
        RUNTIME.message = ""
    except Exception as exc:  # never into Blender's event loop
        RUNTIME.counters["errors"] += 1
        RUNTIME.message = f"{type(exc).__name__}: {exc}"
        traceback.print_exc()
    finally:
        RUNTIME.busy = False


def update_object(scene, ob_eval, shared, force=False, asynchronous=False, event=""):
    """Update one evaluated object, in a background thread if
    ``asynchronous`` (``poll`` finishes it); problems go to its state's
    message. Links a budget deferred are settled on the "settle" event
    (``poll``) or by a solve for new inputs, not on other events (such as
    the update that writing the colours causes)."""
    ob = ob_eval.original
    state = RUNTIME.state(ob.session_uid, shared.depsgraph.mode)
    state.name = ob.name
    if ob.mode == "EDIT":
        state.message = EDIT_MODE_MESSAGE
        state.deferred = 0  # leaving Edit Mode solves again
        RUNTIME.counters["skip:edit_mode"] += 1
        return
    if force:
        if state.job is not None:
            # Its result is about to be replaced: let it end, unused.
            wait([state.job])
            state.job = state.job_inputs = None
        state.solver = None

    def step():
        if _update(scene, ob, ob_eval, state, shared, asynchronous, event != "settle"):
            state.message = ""

    _guarded(ob, state, step)


def _guarded(ob, state, step):
    """Run ``step()``; an exception becomes ``state``'s message (the previous
    colours stay), never Blender's."""
    try:
        step()
    except (SolveError, ValueError, TypeError) as exc:
        RUNTIME.counters["errors"] += 1
        state.message = f"{ob.name}: {exc}; previous colours kept"
    except Exception as exc:
        RUNTIME.counters["errors"] += 1
        state.message = f"{ob.name}: unexpected {type(exc).__name__}: {exc}; previous colours kept"
        traceback.print_exc()


def _update(scene, ob, ob_eval, state, shared, asynchronous=False, inputs_only=True):
    """The steps of one update; returns whether it solved or wrote (or,
    ``asynchronous``, started a background solve). ``inputs_only``: solve
    only if an input changed, not to settle deferred links."""
    t0 = time.perf_counter()
    mesh = ob_eval.data
    if not isinstance(mesh, bpy.types.Mesh):
        raise SolveError("the evaluated object is not a mesh")
    counts = mesh_io.counts(mesh)
    corner_verts = mesh_io.read_corner_verts(mesh)
    topology_changed = counts != state.counts or not np.array_equal(corner_verts, state.corner_verts)
    positions = mesh_io.read_positions(mesh)
    matrix = np.array(ob_eval.matrix_world, dtype=np.float64)
    settings = ob.waxwork
    material = props.material_from_settings(settings)
    transformed = state.matrix is None or not np.array_equal(matrix, state.matrix)
    stretch = polar_stretch(matrix) if transformed else state.stretch
    extent = 0.0
    if settings.scale_mode == "OBJECT_SIZE":
        extent = props.rest_extent(mesh_io.read_positions(ob.data), stretch)
    mm_per_unit = props.mm_per_unit(settings, scene, extent)
    tolerance = settings.tolerance if shared.depsgraph.mode == "RENDER" else settings.viewport_tolerance
    solver_key = (mm_per_unit, tolerance, settings.mode, settings.hierarchy)
    shadow_resolution = settings.shadow_resolution if settings.use_self_shadowing else 0
    environment = shared.environment if settings.use_world_light else None
    irradiance_key = (
        tuple(light.key() for light in shared.lights),
        scene_lights.environment_key(environment),
        material.eta,
        shadow_resolution,
    )
    moved = topology_changed or not _same_positions(positions, state.positions)
    stretched = transformed and (state.stretch is None or not _same_stretch(stretch, state.stretch))
    rebuild = topology_changed or state.solver is None or solver_key != state.solver_key
    regeometry = moved or stretched
    rematerial = material != state.material
    reirradiate = moved or transformed or irradiance_key != state.irradiance_key
    changed = rebuild or regeometry or rematerial or reirradiate
    settle = state.deferred > 0 and not rebuild and not inputs_only
    if not (changed or settle):
        if state.needs_write and state.B is not None:
            _write(ob, state)
            state.needs_write = False
            return True
        RUNTIME.counters["skip:unchanged"] += 1
        return False
    if changed and asynchronous:
        RUNTIME.last_input = time.monotonic()
    if state.job is not None:
        # A background solve of this object runs: look again when it ends.
        state.pending = True
        RUNTIME.counters["skip:solving"] += 1
        return False
    faces = state.faces
    if topology_changed:
        faces = mesh_io.read_triangles(mesh)
        if len(faces) == 0:
            raise SolveError("the mesh has no faces")
    build = None
    if rebuild:
        # Automatic: a subdivided mesh's faces are clustered by cage polygon first.
        groups = None
        if settings.hierarchy == "AUTO":
            groups = mesh_io.cage_groups(ob, mesh, shared.depsgraph.mode == "RENDER")
        build = dict(
            mm_per_unit=mm_per_unit,
            tolerance=tolerance,
            mode=props.MODES[settings.mode],
            hierarchy=props.HIERARCHIES[settings.hierarchy],
            face_groups=groups,
        )
    job = _Job(
        solver=None if rebuild else state.solver,
        build=build,
        regeometry=regeometry,
        rematerial=rematerial,
        stretch=stretch,
        lights=shared.lights,
        environment=environment,
        shadow_resolution=shadow_resolution,
        counts=counts,
        corner_verts=corner_verts.copy(),
        faces=faces,
        positions=positions.copy(),
        matrix=matrix,
        solver_key=solver_key,
        material=material,
        irradiance_key=irradiance_key,
        irradiance=None if reirradiate else state.E,
        budget=(settings.viewport_budget or None) if asynchronous and settings.mode == "INCREMENTAL" else None,
        ms_read=1000.0 * (time.perf_counter() - t0),
    )
    if asynchronous:
        state.job = RUNTIME.submit(_solve, job)
        state.job_inputs = job
        if not bpy.app.timers.is_registered(poll):
            bpy.app.timers.register(poll, first_interval=POLL_SECONDS)
        return True
    _finish(ob, state, job, _solve(job))
    return True


@dataclass
class _Job:
    """Everything one solve needs, read from Blender beforehand (plain
    arrays and numbers: a background thread runs it): what to redo, and the
    inputs, which ``_finish`` records as the ones last solved
    (``_RECORDED``). ``irradiance``: E of the last solve, when its inputs
    did not change; ``budget``: the solver's ``update_budget`` (interactive
    viewport solves only)."""

    solver: object
    build: dict | None
    regeometry: bool
    rematerial: bool
    stretch: np.ndarray
    lights: list
    environment: object
    shadow_resolution: int
    counts: tuple
    corner_verts: np.ndarray
    faces: np.ndarray
    positions: np.ndarray
    matrix: np.ndarray
    solver_key: tuple
    material: object
    irradiance_key: tuple
    irradiance: np.ndarray | None
    budget: int | None
    ms_read: float


# The inputs of a job that ``ObjectState`` keeps to compare the next update with.
_RECORDED = (
    "counts",
    "corner_verts",
    "faces",
    "positions",
    "matrix",
    "stretch",
    "solver_key",
    "material",
    "irradiance_key",
)


def _solve(job):
    """Run ``job`` (numpy only, no bpy: it may run in a worker thread);
    returns the solver, E (F, 3), B (V, 3) float32 and timings (ms)."""
    warm_up()
    t1 = time.perf_counter()
    solver_vertices = job.positions.astype(np.float64) @ job.stretch.T
    solver = job.solver
    if job.build is not None:
        solver = SubsurfaceSolver(solver_vertices, job.faces, job.material, **job.build)
    else:
        if job.regeometry:
            solver.update_geometry(solver_vertices)
        if job.rematerial:
            solver.set_material(job.material)
    solver.update_budget = job.budget
    t2 = time.perf_counter()
    E = job.irradiance
    if E is None:
        m = job.matrix
        world_vertices = job.positions.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        world_faces = job.faces if np.linalg.det(m[:3, :3]) > 0 else job.faces[:, ::-1]
        eta, shadows = job.material.eta, job.shadow_resolution
        E = face_irradiance(world_vertices, world_faces, job.lights, job.environment, eta, shadows)
    t3 = time.perf_counter()
    B = solver.vertex_radiosity(E)
    t4 = time.perf_counter()
    if not np.all(np.isfinite(B)):
        raise SolveError("the solver returned values that are not finite")
    times = dict(ms_solve=1000.0 * ((t2 - t1) + (t4 - t3)), ms_irradiance=1000.0 * (t3 - t2))
    return solver, E, B.astype(np.float32), times


def _finish(ob, state, job, result):
    """Record a finished ``job``'s inputs and ``result`` in ``state`` and
    write the colours."""
    t = time.perf_counter()
    solver, E, B, times = result
    for name in _RECORDED:
        setattr(state, name, getattr(job, name))
    state.solver, state.E, state.B = solver, E, B
    state.deferred = int(solver.stats.get("deferred", 0))
    state.solves += 1
    RUNTIME.counters["solves"] += 1
    state.message = ""
    if ob.mode == "EDIT":
        state.needs_write = True
    else:
        _write(ob, state)
        state.needs_write = False
    state.stats = dict(solver.stats)
    state.stats.update(
        times,
        triangles=len(job.faces),
        ms_overhead=job.ms_read + 1000.0 * (time.perf_counter() - t),
        mode=solver.mode,
    )


def poll():
    """Timer: finish the background solves that are done (write their
    colours, in the main thread), and look again at objects that changed
    meanwhile, or, once the inputs have stayed still for
    ``SETTLE_SECONDS``, that have deferred links to settle; runs again while
    any solve is in flight or any object has links to settle."""
    if RUNTIME.busy:
        return POLL_SECONDS
    again = False
    for (uid, _), state in list(RUNTIME.objects.items()):
        future = state.job
        if future is None or not future.done():
            continue
        job, state.job, state.job_inputs = state.job_inputs, None, None
        again |= state.pending
        state.pending = False
        ob = next((o for o in bpy.data.objects if o.session_uid == uid), None)
        if ob is None or ob.type != "MESH" or not ob.waxwork.enabled:
            continue
        RUNTIME.busy = True
        # A failed solve leaves nothing to settle: the next update tries again.
        state.deferred = 0
        try:
            _guarded(ob, state, lambda: _finish(ob, state, job, future.result()))  # noqa: B023 (called at once)
        finally:
            RUNTIME.busy = False
    idle = all(state.job is None for state in RUNTIME.objects.values())
    settle = idle and any(state.deferred for state in RUNTIME.objects.values())
    if again or (settle and time.monotonic() - RUNTIME.last_input >= SETTLE_SECONDS):
        # A timer's context has no editor; the scene's first view layer is the
        # one a window without one shows.
        scene = bpy.context.scene
        view_layer = bpy.context.view_layer or scene.view_layers[0]
        sync(scene, view_layer.depsgraph, "catch_up" if again else "settle")
        if not again:
            # What this could not settle (hidden, failed, in Edit Mode) waits for the next change.
            for state in RUNTIME.objects.values():
                if state.job is None:
                    state.deferred = 0
    for window in getattr(bpy.context.window_manager, "windows", ()):
        for area in window.screen.areas:
            if area.type == "PROPERTIES":
                area.tag_redraw()
    busy = any(state.job is not None or state.deferred for state in RUNTIME.objects.values())
    return POLL_SECONDS if busy else None


def _write(ob, state):
    """Deliver ``state.B`` to the object's evaluated mesh."""
    state.rgba = mesh_io.radiance_solver_to_blender(state.B, state.rgba)
    mesh_io.write_radiance(ob, state.rgba)


def rewrite_viewport():
    """Write every object's viewport colours again (after a render wrote the
    render depsgraph's colours into the same meshes)."""
    if RUNTIME.busy:
        return
    RUNTIME.busy = True
    try:
        for ob in bpy.data.objects:
            if ob.type != "MESH" or not ob.waxwork.enabled or ob.mode == "EDIT":
                continue
            state = RUNTIME.objects.get((ob.session_uid, "VIEWPORT"))
            if state is not None and state.B is not None:
                try:
                    _write(ob, state)
                except (ValueError, RuntimeError) as exc:
                    state.message = f"{ob.name}: {exc}"
    finally:
        RUNTIME.busy = False
