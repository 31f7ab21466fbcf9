"""The update: for each translucent object of a depsgraph, compare every input
of the solve with what was last solved (topology, positions, transform,
settings, lights, world), redo only the steps whose inputs changed, and write
the colours. Every call ends without raising: failures become messages in the
panel and the previous colours stay.

Steps, by what changed:

- topology, scale, tolerance, mode or hierarchy: a new ``SubsurfaceSolver``;
- positions or the object's stretch: ``update_geometry``;
- material: ``set_material`` (incremental relinking is the solver's business);
- positions, transform, lights, world, eta or shadow settings: a new
  irradiance E, hence a new gather B (no relinking in render mode).

The solver works in a frame where a rigid motion of the object changes
nothing: object-space positions times the symmetric factor P of the polar
decomposition ``matrix_world = R P`` (distances are those of world space).
Irradiance is gathered in world space.
"""

import time
import traceback

import bpy
import numpy as np

from ..solver import SubsurfaceSolver
from ..solver.irradiance import face_irradiance
from . import lights as scene_lights
from . import mesh_io, props
from .runtime import RUNTIME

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
    extent = float(np.max(p.max(axis=0) - p.min(axis=0))) if len(p) else 0.0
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
        for ob_eval in translucent_objects(depsgraph):
            update_object(scene, ob_eval, shared, ob_eval.original.session_uid in force)
        RUNTIME.prune({ob.session_uid for ob in bpy.data.objects if ob.type == "MESH" and ob.waxwork.enabled})
        RUNTIME.message = ""
    except Exception as exc:  # never into Blender's event loop
        RUNTIME.counters["errors"] += 1
        RUNTIME.message = f"{type(exc).__name__}: {exc}"
        traceback.print_exc()
    finally:
        RUNTIME.busy = False


def update_object(scene, ob_eval, shared, force=False):
    """Update one evaluated object; problems go to its state's message."""
    ob = ob_eval.original
    state = RUNTIME.state(ob.session_uid, shared.depsgraph.mode)
    state.name = ob.name
    try:
        if ob.mode == "EDIT":
            state.message = EDIT_MODE_MESSAGE
            RUNTIME.counters["skip:edit_mode"] += 1
            return
        if force:
            state.solver = None
        if _update(scene, ob, ob_eval, state, shared):
            state.message = ""
    except (SolveError, ValueError, TypeError) as exc:
        RUNTIME.counters["errors"] += 1
        state.message = f"{ob.name}: {exc}; previous colours kept"
    except Exception as exc:
        RUNTIME.counters["errors"] += 1
        state.message = f"{ob.name}: unexpected {type(exc).__name__}: {exc}; previous colours kept"
        traceback.print_exc()


def _update(scene, ob, ob_eval, state, shared):
    """The steps of one update; returns whether it solved or wrote."""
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
    stretch = polar_stretch(matrix)
    extent = 0.0
    if settings.scale_mode == "OBJECT_SIZE":
        extent = props.rest_extent(mesh_io.read_positions(ob.data), stretch)
    mm_per_unit = props.mm_per_unit(settings, scene, extent)
    solver_key = (mm_per_unit, settings.tolerance, settings.mode, settings.hierarchy)
    shadow_resolution = settings.shadow_resolution if settings.use_self_shadowing else 0
    environment = shared.environment if settings.use_world_light else None
    irradiance_key = (
        tuple(light.key() for light in shared.lights),
        scene_lights.environment_key(environment),
        material.eta,
        shadow_resolution,
    )
    moved = topology_changed or not _same_positions(positions, state.positions)
    transformed = state.matrix is None or not np.array_equal(matrix, state.matrix)
    stretched = transformed and (state.matrix is None or not _same_stretch(stretch, polar_stretch(state.matrix)))
    rebuild = topology_changed or state.solver is None or solver_key != state.solver_key
    regeometry = moved or stretched
    rematerial = material != state.material
    reirradiate = moved or transformed or irradiance_key != state.irradiance_key
    if not (rebuild or regeometry or rematerial or reirradiate):
        if state.needs_write and state.B is not None:
            _write(ob, state)
            state.needs_write = False
            return True
        RUNTIME.counters["skip:unchanged"] += 1
        return False
    faces = state.faces
    if topology_changed:
        faces = mesh_io.read_triangles(mesh)
        if len(faces) == 0:
            raise SolveError("the mesh has no faces")
    solver_vertices = positions.astype(np.float64) @ stretch.T
    t1 = time.perf_counter()
    solver = state.solver
    if rebuild:
        # Automatic: a subdivided mesh's faces are clustered by cage polygon first.
        groups = None
        if settings.hierarchy == "AUTO":
            groups = mesh_io.cage_groups(ob, mesh, shared.depsgraph.mode == "RENDER")
        solver = SubsurfaceSolver(
            solver_vertices,
            faces,
            material,
            mm_per_unit=mm_per_unit,
            tolerance=settings.tolerance,
            mode=props.MODES[settings.mode],
            hierarchy=props.HIERARCHIES[settings.hierarchy],
            face_groups=groups,
        )
    else:
        if regeometry:
            solver.update_geometry(solver_vertices)
        if rematerial:
            solver.set_material(material)
    t2 = time.perf_counter()
    world_vertices = positions.astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    world_faces = faces if np.linalg.det(matrix[:3, :3]) > 0 else faces[:, ::-1]
    E = face_irradiance(world_vertices, world_faces, shared.lights, environment, material.eta, shadow_resolution)
    t3 = time.perf_counter()
    B = solver.vertex_radiosity(E)
    t4 = time.perf_counter()
    if not np.all(np.isfinite(B)):
        raise SolveError("the solver returned values that are not finite")
    state.counts, state.corner_verts, state.faces = counts, corner_verts.copy(), faces
    state.positions = positions.copy()
    state.matrix = matrix
    state.solver, state.solver_key, state.material = solver, solver_key, material
    state.irradiance_key = irradiance_key
    state.B = B.astype(np.float32)
    state.solves += 1
    RUNTIME.counters["solves"] += 1
    _write(ob, state)
    t5 = time.perf_counter()
    state.stats = dict(solver.stats)
    state.stats.update(
        triangles=len(faces),
        ms_solve=1000.0 * ((t2 - t1) + (t4 - t3)),
        ms_irradiance=1000.0 * (t3 - t2),
        ms_overhead=1000.0 * ((t1 - t0) + (t5 - t4)),
        mode=solver.mode,
    )
    state.needs_write = False
    return True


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
