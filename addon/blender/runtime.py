"""Waxwork's runtime state: everything the glue remembers between updates that
is not saved in the .blend file, in one object (``RUNTIME``) that tests reset.

It holds arrays and numbers only, never Blender datablocks (which undo and
file loading free): objects are keyed by ``ID.session_uid`` (stable across
renames and undo within a session) and the depsgraph mode, since a render's
evaluated mesh (render subdivision levels, animated values) differs from the
viewport's.
"""

import threading
from collections import Counter
from concurrent.futures import Future
from dataclasses import dataclass, field

import numpy as np


@dataclass
class ObjectState:
    """What was last seen and solved for one object in one depsgraph mode.

    Attributes
    ----------
    name : str
        The object's name when last seen (for messages).
    corner_verts : (L,) int32 or None
        Vertex of each face corner: with the vertex and face counts, the
        topology key.
    counts : tuple
        (vertices, faces, corners) of the evaluated mesh.
    faces : (F, 3) int64
        Triangles of the evaluated mesh, fixed per topology.
    positions : (V, 3) float32
        Evaluated vertex positions in object space.
    matrix : (4, 4) float64
        ``matrix_world`` of the evaluated object.
    stretch : (3, 3) float64 or None
        Its polar stretch (``sync.polar_stretch``).
    solver : SubsurfaceSolver or None
    solver_key : tuple
        (mm_per_unit, tolerance, mode, hierarchy) the solver was built with.
    material : Material or None
    irradiance_key : tuple
        Everything E depends on besides positions: lights, world, eta,
        shadow settings.
    E : (F, 3) float64 or None
        Irradiance per face of the last successful solve (a solve that only
        settles reuses it).
    B : (V, 3) float32 or None
        Radiosity at the vertices from the last successful solve.
    deferred : int
        Stale links the last solve left for later, within its budget
        (``viewport_budget``): solves follow until none are left.
    rgba : (4 V,) float32 or None
        The buffer ``B`` is written from (RGBA, reused between writes).
    needs_write : bool
        Write ``B`` again even if no input changed (after undo).
    solves : int
        Number of solves of this object.
    stats : dict
        The solver's figures from the last solve, plus this glue's timings.
    message : str
        Why the last update failed or was skipped ("" when it worked).
    job : concurrent.futures.Future or None
        The background solve in flight (``sync.poll`` finishes it).
    job_inputs : object
        What that solve was given (``sync._Job``).
    pending : bool
        An update came while the solve was in flight: look again after it.
    """

    name: str = ""
    corner_verts: np.ndarray | None = None
    counts: tuple = ()
    faces: np.ndarray | None = None
    positions: np.ndarray | None = None
    matrix: np.ndarray | None = None
    stretch: np.ndarray | None = None
    solver: object = None
    solver_key: tuple = ()
    material: object = None
    irradiance_key: tuple = ()
    E: np.ndarray | None = None
    B: np.ndarray | None = None
    deferred: int = 0
    rgba: np.ndarray | None = None
    needs_write: bool = False
    solves: int = 0
    stats: dict = field(default_factory=dict)
    message: str = ""
    job: object = None
    job_inputs: object = None
    pending: bool = False


class Runtime:
    """The glue's state between updates.

    Attributes
    ----------
    objects : dict
        ``(session_uid, depsgraph mode) -> ObjectState``.
    busy : bool
        Set while Waxwork updates the scene: a callback that Blender runs
        meanwhile (because the colours were written) returns at once.
    counters : collections.Counter
        Events seen and what was done with them: "depsgraph_update",
        "frame_change", "solves", "skip:<reason>", "errors".
    message : str
        The last error outside any one object.
    environment_cache : dict
        SH coefficients of environment images, by image.
    background : bool or None
        Whether viewport solves run in a worker thread; None (the default):
        as ``interactive``, which ``register`` sets to ``not
        bpy.app.background``. Tests set it.
    last_input : float
        ``time.monotonic()`` of the last viewport update that changed a
        background solve's inputs: solves that only settle wait until the
        inputs stay still.
    """

    def __init__(self):
        self.background = None
        self.interactive = False
        self.last_input = 0.0
        self._one_at_a_time = threading.Lock()
        self.reset()

    def solves_in_background(self):
        return self.interactive if self.background is None else self.background

    def submit(self, fn, *args):
        """Run ``fn(*args)`` in a new daemon thread, one such call at a time;
        returns its future. (A thread per solve, not a pool: the bpy 4.2
        module loses an idle pool's worker between calls, and a daemon
        thread does not hold up Blender's exit.)"""
        future = Future()

        def run():
            with self._one_at_a_time:
                if not future.set_running_or_notify_cancel():
                    return
                try:
                    future.set_result(fn(*args))
                except BaseException as exc:
                    future.set_exception(exc)

        threading.Thread(target=run, name="waxwork solve", daemon=True).start()
        return future

    def reset(self):
        """Forget everything (file load, tests, unregister); results of
        solves still in flight go unused."""
        self.objects = {}
        self.busy = False
        self.counters = Counter()
        self.message = ""
        self.environment_cache = {}

    def state(self, uid, mode):
        """The ``ObjectState`` of object ``uid`` in depsgraph ``mode``, created if new."""
        key = (uid, mode)
        if key not in self.objects:
            self.objects[key] = ObjectState()
        return self.objects[key]

    def find(self, uid):
        """The viewport state of object ``uid`` if any, else its render state, else None."""
        return self.objects.get((uid, "VIEWPORT")) or self.objects.get((uid, "RENDER"))

    def mark_for_write(self):
        """Have every object's colours written again at its next update, even
        if no input changed (undo may bring back older colours)."""
        for state in self.objects.values():
            state.needs_write = True

    def prune(self, alive):
        """Drop the states of objects whose ``session_uid`` is not in ``alive``
        (deleted, or no longer translucent): their solvers hold memory."""
        for key in [k for k in self.objects if k[0] not in alive]:
            del self.objects[key]

    def forget(self, uid):
        """Drop every state of object ``uid``."""
        for key in [k for k in self.objects if k[0] == uid]:
            del self.objects[key]

    def solves(self, uid):
        """Solves of object ``uid`` over all depsgraph modes."""
        return sum(s.solves for k, s in self.objects.items() if k[0] == uid)


RUNTIME = Runtime()
