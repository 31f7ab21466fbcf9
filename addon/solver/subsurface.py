"""The solver's driver: ``SubsurfaceSolver`` turns per-face irradiance E (F, 3)
into radiosity B per face (F, 3) or per vertex (V, 3) on a triangle mesh that
deforms, in the evaluation modes of section 5.5:

1. hierarchy: built once per topology (face clusters, or butterfly
   subdivision below the input mesh), node geometry refreshed bottom-up;
2. links: refinement oracle from (root, root) (``links.refine``);
3. coefficients: point samples with corrections far, form factors near;
4. evaluation: pull up E, gather over links, push down, average at vertices.
"""

import threading
import time
import weakref
from dataclasses import dataclass

import numpy as np

from . import compiled
from . import links as lk
from .arena import FRESH, Arena
from .evaluate import emitter_table, gather, gather_runs, pull_up, push_down
from .hierarchy import node_geometry
from .hierarchy_clusters import build_cluster_tree
from .hierarchy_subdivision import build_subdivision_tree, levels_for
from .materials import Material
from .mesh import bounds, check_mesh, face_geometry, neighbour_average, vertex_average
from .reference import _check_irradiance

DEFAULT_TOLERANCE = 0.1
MODES = ("render", "incremental", "on-the-fly")
# Parts a local re-link may accumulate before they are merged (``_merge``).
_MAX_PARTS = 8
# Rows of node geometry the incremental mode keeps (``links.History``).
_HISTORY_ROWS = 16
# Growth of the link set by re-tests in place (which refine, never
# coarsen) beyond which an unbudgeted update links from scratch.
_REGROWTH = 1.1
# Live links per node a history row needs before its rigid bodies are
# looked for (``_bodies``).
_BODY_LINKS = 4
# A search for rigid bodies pays when they decide at least this many links
# per leaf and row searched (its cost, measured: 0.1-1.3 us per leaf and
# row, against 0.06-0.1 us per link the per-link test would take); after one
# that does not, the next ``_BODY_RETRY - 1`` moves look for none.
_BODY_PAYS = 4
_BODY_RETRY = 8
HIERARCHIES = ("auto", "clusters", "subdivision")
# Shares of the links whose coefficients a solve changes, and of the nodes
# whose sums must be gathered again, beyond which all are (``_regather``).
_REGATHER_SHARE = 0.5
_DIRTY_SHARE = 0.8
# A node's irradiance and moments count as changed (``compiled.changed_sources``)
# beyond this much of the largest of them: their prefix sums over the tree
# order (``evaluate.pull_up``, ``emitter_table``) move every node's by
# rounding when one leaf's changes.
_SOURCE_RTOL = 2.0**-20


@dataclass
class _Kept:
    """The sums of the last solve's gather over its parts sorted by receiver
    (``parts``, weak references), and the sources they were gathered from:
    the irradiance per channel, the emitters' moments, the nodes' components
    (``links.components``) and the scale (``SubsurfaceSolver._sums``)."""

    parts: list
    acc: np.ndarray
    leaf: np.ndarray
    E_channels: np.ndarray
    moments: np.ndarray
    components: np.ndarray
    peak: float


class SubsurfaceSolver:
    """Multiple subsurface scattering on a deforming triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
        Positions in mesh units.
    faces : (F, 3) int
        Triangles (quads and n-gons triangulated first, see
        ``io_mesh.triangulate``).
    material : Material
    mm_per_unit : float
        Millimetres per mesh unit.
    tolerance : float
        One accuracy knob: the oracle's thresholds and the near-field form
        factor's tolerance follow from it (``links.Oracle.from_tolerance``).
    mode : {"render", "incremental", "on-the-fly"}
        render: links and coefficients kept, a new irradiance costs a gather,
        a new shape a full relink; incremental: links kept, and after a
        deformation only the links it made stale are re-tested and
        recomputed (all links re-chosen when more than half are stale; at
        most ``update_budget`` per update, if set); on-the-fly: nothing kept,
        a full traversal per solve.
    hierarchy : {"auto", "clusters", "subdivision"}
        clusters: a face-cluster tree over the input faces; subdivision:
        ``levels`` butterfly 4-to-1 splits below the input faces, which become
        the coarse level, with face clusters above it (for coarse cages such
        as the paper's subdivision models: the solved surface is the smooth
        subdivided one); auto: clusters, because the input mesh is the one
        that is rendered.
    levels : int, optional
        Subdivision levels (default: enough to bring the triangles down to
        the diffusion length ``1 / sigma_tr``, within 200,000 leaves:
        ``hierarchy_subdivision.levels_for``).
    face_groups : (F,) int, optional
        With clusters: a label per face, such as the cage polygon each face
        of a subdivided mesh came from; faces are clustered within their
        group first, so each group roots a subtree.

    Attributes
    ----------
    stats : dict
        Figures from the last solve: faces, leaves, nodes, links (far, near),
        candidates tested, recomputed coefficients, seconds per phase, and
        the bytes of the buffers the on-the-fly mode keeps between solves
        (``scratch_bytes``, ``arena.Arena``: the largest refinement round's
        arrays; they spare each solve the page faults of fresh memory).
    face_groups : bool
        Whether the cluster tree was built within ``face_groups``.
    update_budget : int or None
        Incremental mode: most stale coefficients recomputed per solve (links
        new to the set, and the oldest links once the history of geometries
        is full, come on top), those that matter most first
        (``_priority``). The stale links left (``stats["deferred"]``) keep
        their coefficients, and the next solves go on with them, geometry
        changed or not, until none are left: an update's cost is bounded,
        and repeated solves settle on the unbudgeted answer (the paper's
        bound on form factors per frame).
    near_field : {"form factor", "point", "samples"}
        How near links are integrated: the semi-analytic form factor, or, for
        comparison (the paper's Table 5), point samples of the emitter
        triangle: one at its centroid (``form_factor_point``), or
        ``near_spacing`` mm apart (``form_factor_samples``).
    near_spacing : float or None
        Millimetres between the samples of ``near_field = "samples"``; None:
        the material's mean free path ``1 / sigma_t'`` (its shortest), as
        dense as Jensen and Buhler's sampling criterion asks.
    """

    def __init__(
        self,
        vertices,
        faces,
        material,
        mm_per_unit=1.0,
        tolerance=DEFAULT_TOLERANCE,
        mode="render",
        hierarchy="auto",
        levels=None,
        face_groups=None,
    ):
        if not isinstance(material, Material):
            raise TypeError(f"material must be a Material, got {type(material).__name__}")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if hierarchy not in HIERARCHIES:
            raise ValueError(f"hierarchy must be one of {HIERARCHIES}, got {hierarchy!r}")
        mm_per_unit = float(mm_per_unit)
        if not (np.isfinite(mm_per_unit) and mm_per_unit > 0):
            raise ValueError(f"mm_per_unit must be a positive number of millimetres, got {mm_per_unit}")
        tolerance = float(tolerance)
        if not (0 < tolerance < 1):
            raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
        self.vertices, self.faces = check_mesh(vertices, faces)
        self.material = material
        self.mm_per_unit = mm_per_unit
        self.tolerance = tolerance
        self.oracle = lk.Oracle.from_tolerance(tolerance)
        self.mode = mode
        self.update_budget = None
        self.near_field = "form factor"
        self.near_spacing = None
        self.stats = {}
        t = time.perf_counter()
        vmm = self.vertices * mm_per_unit
        if hierarchy != "subdivision":
            levels = 0
        elif levels is None:
            levels = levels_for(vmm, self.faces, material)
        elif int(levels) < 0:
            raise ValueError(f"levels must be a non-negative number of subdivisions, got {levels}")
        self.levels = int(levels)
        if face_groups is not None and hierarchy == "subdivision":
            raise ValueError("face_groups shape the cluster hierarchy; the subdivision hierarchy has its own")
        self.hierarchy = "subdivision" if hierarchy == "subdivision" else "clusters"
        if self.hierarchy == "subdivision":
            self.tree, self.subdivision = build_subdivision_tree(vmm, self.faces, self.levels)
            self._leaf_faces = self.subdivision.fine_faces
        else:
            self.tree, self.subdivision = build_cluster_tree(vmm, self.faces, face_groups), None
            self._leaf_faces = self.faces
        self.face_groups = face_groups is not None
        # Leaf slot (tree order) of each leaf triangle, and of each input face's read-out.
        self._slot = np.empty_like(self.tree.order)
        self._slot[self.tree.order] = np.arange(self.tree.n_leaves)
        self._readout = self._slot if self.subdivision is None else self._slot[self.subdivision.centre]
        self._build_seconds = time.perf_counter() - t
        self._links = None
        self._history = None  # node geometry the kept coefficients were computed at
        self._moved = False
        self._deferred = 0  # stale links an update budget left for later solves
        self._linked = 0  # links made by the last link from scratch (``_link``)
        self._linked_vertices = None  # and the vertices it was made for
        self._returned = False  # update_geometry went back to them
        self._scores = None  # their staleness, by part (``_relink_scored``)
        self._body_wait = 0  # moves left before rigid bodies are looked for again
        self._link_stats = {}
        self._geometry_seconds = 0.0
        self._arena = Arena()  # the on-the-fly mode's rounds' buffers, kept between solves
        # For a partial gather (``_regather``): the last solve's sums, per
        # part (by id) the links recomputed since, and the killed links'
        # receivers.
        self._kept, self._touched, self._killed = None, {}, []
        self._geometry()

    # -- geometry and material -------------------------------------------------

    def _geometry(self):
        self.area, self.centroid, self.normal, self.degenerate = face_geometry(self.vertices, self.faces)
        vmm = self.vertices * self.mm_per_unit
        if self.subdivision is not None:
            vmm = self.subdivision.vertices(vmm)
        self._leaf_vertices_mm = vmm
        self._triangles_mm = np.take(vmm, self._leaf_faces, axis=0)
        self.geom = node_geometry(self.tree, self._triangles_mm)
        self._corner_planes = self._corner_table = None
        self._leaf_normal = lk._unit(self.geom.normal[: self.tree.n_leaves])

    def update_geometry(self, vertices):
        """New positions (V, 3) for the same topology."""
        vertices, _ = check_mesh(vertices, self.faces)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"vertices must keep shape {self.vertices.shape}, got {vertices.shape}")
        # Moved back to where the links were made since the last solve (not
        # merely still there).
        back = self._linked_vertices is not None and np.array_equal(vertices, self._linked_vertices)
        self._returned = back and (self._returned or not np.array_equal(vertices, self.vertices))
        self.vertices = vertices
        t = time.perf_counter()
        self._geometry()
        self._geometry_seconds = time.perf_counter() - t
        self._moved = True

    def set_material(self, material):
        """New coefficients; every link is updated on the next solve."""
        if not isinstance(material, Material):
            raise TypeError(f"material must be a Material, got {type(material).__name__}")
        if material != self.material:
            self.material = material
            self._links = None

    # -- links -----------------------------------------------------------------

    def _coefficients(self, links, redo=None, near=None, reference=True):
        """Fill in the coefficients of ``links``' live links (all, or those
        of the sorted indices ``redo``; or, with ``near``, all far links and
        the near links of those sorted indices); returns the seconds spent on
        far and on near links. With ``reference`` (incremental mode), the
        near links' references too (``links.near_reference``): a pose's
        recomputed near links keep their older ones, a pair as valid, for
        the next whole-mesh deformation."""
        seconds = [0.0, 0.0]
        kc = int(links.bounds[2])
        cuts = None if redo is None else np.searchsorted(redo, links.bounds)
        self._touch(links, redo=slice(None) if redo is None else redo)
        for run in range(len(lk.RUNS)):
            lo, hi = int(links.bounds[run]), int(links.bounds[run + 1])
            # A run whose live links are all redone (``redo`` holds live
            # links only) is computed whole, in place, its dead links zeroed
            # again (by the far kernels, or after); the others' through
            # their indices (the far kernels' in place).
            n_dead = np.count_nonzero(links.dead[lo:hi])
            if run == 4 and near is not None:
                whole = near.size == hi - lo - n_dead
                idx = slice(lo, hi) if whole else near
            else:
                whole = redo is None or cuts[run + 1] - cuts[run] == hi - lo - n_dead
                idx = slice(lo, hi) if whole else redo[cuts[run] : cuts[run + 1]]
            if (hi - lo if whole else idx.size) == 0:
                continue
            t = time.perf_counter()
            # The store's columns of runs 2 on begin at kc.
            store, shift = (links.cluster_coef, 0) if run < 2 else (links.leaf_coef[None], kc)
            columns = slice(lo - shift, hi - shift)  # a whole run's
            if run == 4:
                # Subsets through a copy of the store's type (so the kernel
                # sees the types warm_up compiled).
                r, e = _ends(links, idx)
                out = store[:, :, columns] if whole else np.empty((1, 3, r.size), dtype=store.dtype)
                tol, spacing = self.oracle.form_factor_tolerance, self._spacing()
                args = (self.tree, self._triangles_mm, self.geom, r, e, self.material, tol, out[0], spacing)
                lk.near_coefficients(*args)
                if not whole:
                    compiled.scatter(store, idx - shift, out)
                elif n_dead:
                    links.kill(lo + np.flatnonzero(links.dead[lo:hi]))
                if reference and self.mode == "incremental":
                    pair = lk.near_reference(self.geom, self._corner_rows(), r, e, out[0], self.material)
                    if links.reference is None:
                        links.reference = np.zeros((2, 3, hi - lo), np.float32)
                    if whole:
                        links.reference[:] = pair
                    else:
                        compiled.scatter(links.reference, idx - lo, pair)
            else:
                args = (self.tree, self.geom, self._triangles_mm)
                flags = (run in (1, 3), self.material, run < 2)
                if whole:
                    # A whole run's dead links come out zero, as ``Links.kill`` leaves them.
                    dead = links.dead[lo:hi] if n_dead else None
                    lk.far_coefficients(*args, links.recv[idx], links.emit[idx], *flags, store[:, :, columns], dead)
                else:
                    lk.far_coefficients(*args, links.recv, links.emit, *flags, store, index=idx, shift=shift)
            seconds[run == 4] += time.perf_counter() - t
        return seconds

    def _touch(self, links, redo=None, killed=None):
        """Note for ``_regather`` that the links ``redo`` (indices, or a
        slice) of ``links`` get new coefficients, or that links to the
        receivers ``killed`` die."""
        if redo is not None:
            self._touched[id(links)] = redo
        if killed is not None:
            self._killed.append(killed)

    def _spacing(self):
        """The near links' sample spacing, mm, for ``near_field`` (None: the
        form factor)."""
        if self.near_field == "form factor":
            return None
        if self.near_field == "point":
            return np.inf
        if self.near_field != "samples":
            raise ValueError(f"near_field must be 'form factor', 'point' or 'samples', got {self.near_field!r}")
        spacing = float(self.material.z_r.min()) if self.near_spacing is None else float(self.near_spacing)
        if not spacing > 0:
            raise ValueError(f"near_spacing must be a positive number of millimetres, got {self.near_spacing!r}")
        return spacing

    def _refine(self):
        t = time.perf_counter()
        far, cubature, near, tested = lk.refine(self.tree, self.geom, self.material, self.oracle)
        links = lk.arrange(self.tree.n_leaves, far, cubature, near, by_receiver=True)
        return links, tested, time.perf_counter() - t

    def _stats(self, parts, tested, seconds_refine, seconds, recomputed, new_links):
        near = sum(int(np.count_nonzero(~p.dead[p.bounds[4] :])) for p in parts)
        links = sum(p.count for p in parts)
        return dict(
            tested=tested,
            far_links=links - near,
            near_links=near,
            links=links,
            parts=len(parts),
            recomputed=recomputed,
            new_links=new_links,
            seconds_refine=seconds_refine,
            seconds_far=seconds[0],
            seconds_near=seconds[1],
        )

    def _link(self):
        """Render and incremental modes: refine and compute every coefficient,
        from scratch; the history of geometries starts again with the current
        one."""
        self._history = lk.History(self.geom, self._corners(), _HISTORY_ROWS)
        self._deferred, self._scores, self._returned = 0, None, False
        links, tested, t_refine = self._refine()
        seconds = self._coefficients(links)
        self._link_stats = self._stats([links], tested, t_refine, seconds, links.count, links.count)
        self._linked, self._linked_vertices = links.count, self.vertices.copy()
        return [links]

    def _relink(self, parts, E_node):
        """Incremental: links for the moved geometry from the kept ``parts``
        (a list of ``Links``). Stale links are those whose nodes moved enough
        since their coefficients were computed (their epoch's geometry) to
        change them by more than a tenth of the tolerance
        (``links.staleness``, ``_staleness``); kept links to cluster
        receivers turn their gradients with their ends
        (``links.turn_gradients``). Only the stale links are re-tested
        (``_relink_stale``); when most are (a whole-mesh deformation), all
        are, without scoring them, unless the geometry is back where the
        links were made from scratch (they are made again). Without an
        ``update_budget``, a link set grown by more than ``_REGROWTH`` since
        it was made is made again from scratch (which also coarsens)."""
        if len(parts) > _MAX_PARTS:
            parts = _merge(parts)
        history = self._history
        limit = self._stale_limit
        scores = self._scores
        self._scores = None
        if not self._moved and scores is not None and all(scores.get(id(p), (None,))[0] is p for p in parts):
            # Nothing moved since the last solve, which kept its scores.
            return self._relink_scored(parts, None, E_node, [scores[id(p)][1] for p in parts])
        rows = history.motion(self.geom, self.material)
        motion = (rows, lk.motion_reach(rows, self.material))
        if self.update_budget is None:
            if sum(p.count for p in parts) > _REGROWTH * self._linked:
                return self._link()
            if self._returned:
                # Back at the geometry the links were made for (an undo, an
                # animation's first frame again): those links, not the ones
                # refined since, so that B is what it was.
                return self._link()
            # A 256th of the links first, in runs of 64 (every 64th link is
            # a cache miss each: 16-21 against 7-8 ms on a Suzanne pose; a
            # 64th took 6.5 ms of a 32K wobble's frame): a whole-mesh
            # deformation re-tests every link, without scoring them all.
            sample = []
            for p in parts:
                k = p.recv.shape[0]
                every = (np.arange(0, k, 256 * 64)[:, None] + np.arange(64)).ravel()
                every = every[every < k]
                sample.append(every[~p.dead[every]])
            hits = sum(
                int(np.count_nonzero(self._staleness(p, motion, limit, i) > limit))
                for p, i in zip(parts, sample, strict=True)
            )
            if hits > 0.6 * sum(i.size for i in sample):
                return self._relink_scored(parts, None, E_node)
        bodies, rows = self._bodies(parts) if self._moved else (None, 0)
        decided = []
        # Without a budget, which links are stale is all that is needed.
        mask = self.update_budget is None
        found = [self._staleness(p, (*motion, bodies), limit, decided=decided, mask=mask) for p in parts]
        if rows and sum(decided) < _BODY_PAYS * self.tree.n_leaves * rows:
            self._body_wait = _BODY_RETRY - 1
        if self._moved:
            # Kept links to cluster receivers turn their gradients with their
            # ends (within a rigid body since the last solve, with it); those
            # that cannot turn are stale. Without a budget the stale ones are
            # all recomputed: they are left as they are (60% of a Suzanne
            # pose's turns).
            now, then = lk.components(self.geom), np.ascontiguousarray(history.data[:, history.rows - 1])
            moved = np.any(lk.components(self.geom, np.float32) != then, axis=0)
            body, _, rotation = bodies
            n = self.tree.n_nodes
            last = body[(history.rows - 1) * n : history.rows * n]
            for p, x in zip(parts, found, strict=True):
                bad = np.flatnonzero(lk.turn_gradients(p, now, then, moved, last, rotation, x if mask else None))
                if mask:
                    x[bad] = True
                else:
                    x[bad] = np.maximum(x[bad], 2.0 * limit)
        stale, score = (found, None) if mask else (None, found)
        return self._relink_scored(parts, stale, E_node, score)

    def _relink_scored(self, parts, stale, E_node, score=None):
        """``_relink`` once it is known which links of ``parts`` are
        ``stale`` (k,) bool (live links only), or, with an update budget,
        their staleness ``score`` (k,); with neither (a whole-mesh
        deformation), every live far link is stale, and near links by their
        estimates (``_near_staleness``). Keeps the scores when links are
        left deferred, for the solves that settle them (no motion in
        between: same scores)."""
        history = self._history
        limit = self._stale_limit
        everything = stale is None and score is None
        if everything:
            stale = [~p.dead for p in parts]
            self._near_staleness(parts, stale)
        if stale is None:
            stale = [_stale(p.dead, sc, limit) for p, sc in zip(parts, score, strict=True)]
        n_stale = sum(int(np.count_nonzero(m)) for m in stale)
        # Without a budget every stale link is recomputed, deferred ones included.
        self._deferred = 0
        if self.update_budget is not None:
            priority = self._priority(parts, stale, score, E_node)
            stale = _budget(stale, priority, int(self.update_budget))
            self._deferred = n_stale - sum(int(np.count_nonzero(m)) for m in stale)
        # A solve that goes on with deferred links has its geometry's row already.
        full = self._moved and history.full
        if full:
            same = history.unchanged(0, self._corners(), self.tree)
        now = history.push(self.geom, self._corners()) if self._moved else history.rows - 1
        if full:
            # The oldest links whose ends have not changed at all move to
            # this update's row; the others are recomputed whatever the
            # budget; and the oldest row goes.
            for p, m in zip(parts, stale, strict=True):
                _turnover(p, m, same, now)
        kept = self._relink_stale(parts, stale, now, proof=everything)
        history.compact(kept)
        if self._deferred:
            for sc, m in zip(score, stale, strict=True):
                sc[m] = 0.0  # recomputed now
            self._scores = {id(p): (p, sc) for p, sc in zip(parts, score, strict=True)}
            self._scores.update({id(p): (p, np.zeros(p.recv.shape[0])) for p in kept if id(p) not in self._scores})
        return kept

    def _near_staleness(self, parts, stale):
        """After a whole-mesh deformation, whose bounds find every link
        ``stale`` (per part, (k,) bool, written in place), which near links
        with an estimate are: those whose estimate changed by more than the
        limit since their coefficients were computed (``links.near_estimate``
        against ``Links.reference``). A kept link's coefficient follows its
        estimate (the coefficient then times the estimate's ratio to its
        value then), which leaves it within a small part of that change, and
        its epoch moves to this solve's, as every link's (``_relink_stale``):
        a pose's bounds judge it from the geometry now, where its
        coefficient is what the estimate made it."""
        limit = self._stale_limit
        for p, x in zip(parts, stale, strict=True):
            b, kc = int(p.bounds[4]), int(p.bounds[2])
            if b == p.recv.shape[0] or p.reference is None:
                continue
            r, e = p.recv[b:], p.emit[b:]
            coef = p.leaf_coef[:, b - kc :]
            change = lk.near_estimate(self.geom, self._corner_rows(), r, e, self.material, p.reference, coef)
            dead = p.dead[b:]
            if dead.any():
                coef[:, dead] = 0.0
            x[b:] = ~dead & (change > limit)

    @property
    def _stale_limit(self):
        """Staleness beyond which a coefficient is recomputed: a tenth of the
        tolerance."""
        return 0.1 * self.oracle.relative

    def _priority(self, parts, stale, score, E_node):
        """Per part, the stale links (indices) and their staleness times
        their share of their receiver's radiosity (the largest over
        channels; from the last solve's B and this solve's irradiance
        ``E_node`` (n, 3) at the nodes): what a budget recomputes first."""
        B_node = pull_up(self.tree, self.geom, self._B_leaf[self._slot])
        B_node += 1e-3 * bounds(B_node)[1] + 1e-30
        out = []
        for p, m, sc in zip(parts, stale, score, strict=True):
            idx = np.flatnonzero(m)
            kc = int(p.bounds[2])
            if compiled.ENABLED:
                pr = np.empty(idx.size)
                compiled.priority(idx, sc, p.recv, p.emit, kc, p.cluster_coef, p.leaf_coef, E_node, B_node, pr)
            else:
                cluster = idx < kc
                coef = np.empty((idx.size, 3))
                coef[cluster] = p.cluster_coef[0, :, idx[cluster]]
                coef[~cluster] = p.leaf_coef[:, idx[~cluster] - kc].T
                pr = sc[idx] * np.max(np.abs(coef) * E_node[p.emit[idx]] / B_node[p.recv[idx]], axis=1)
            out.append((idx, pr))
        return out

    def _staleness(self, links, motion, limit, idx=None, decided=None, mask=False):
        """Staleness (k,) of ``links``, or of the links ``idx`` (k,)
        (``links.link_staleness``; ``motion``: ``History.motion``, its
        ``links.motion_reach`` and optionally the bodies of ``_bodies``,
        in which case the number of links their bound decided is appended
        to the list ``decided``); with ``mask`` (all links), the stale live
        links (k,) bool instead. Exact scores only with an update budget,
        which ranks by them. Near links with an estimate are judged by it
        afterwards (``_near_staleness``)."""
        at = slice(None) if idx is None else idx
        r, e, epoch = links.recv[at], links.emit[at], links.epoch[at]
        args = (self.geom, self._corners(), self._history, *motion[:2], r, e, epoch, idx, links.bounds)
        bodies = motion[2] if len(motion) > 2 else None
        exact = self.update_budget is not None
        dead = links.dead if mask else None
        score, n = lk.link_staleness(*args, self.material, limit, bodies, exact, dead)
        if decided is not None:
            decided.append(n)
        return score

    def _bodies(self, parts):
        """The rigid bodies of the motion since each history row that
        ``_BODY_LINKS`` live links per node or more come from (finding a
        row's bodies costs about what testing that many links does), for
        ``_staleness``: a corner may stray from its body's fit by what would
        make a link's staleness the limit at the closest it can be (``z_r``
        apart), and a normal turn by that over ``z_v``; each link gets the
        bound of its body's actual slack. Returns them and the number of
        rows searched: none while ``_body_wait`` counts down after a search
        that did not pay (``_BODY_PAYS``)."""
        history, n = self._history, self.tree.n_nodes
        if self._body_wait:
            self._body_wait -= 1
            rows = []
        else:
            live = history.live  # as the last solve left them, if it kept these rows
            if live is None or live.shape[0] != history.rows:
                live = history.uses(parts)
            rows = np.flatnonzero(live >= _BODY_LINKS * n).tolist()
        m = self.material
        delta = self._stale_limit / (3.0 / float(m.z_r.min()) + float(m.sigma_tr.max()))
        bodies = history.bodies(self.tree, self.geom, self._corners(), rows, delta, delta / float(m.z_v.max()))
        return bodies, len(rows)

    def _corners(self):
        """The leaf triangles' corners (9, L) float32, mm, in tree order (as
        ``links.History`` keeps them), made once per geometry."""
        if self._corner_planes is None:
            self._corner_planes = np.ascontiguousarray(self._corner_rows().T)
        return self._corner_planes

    def _corner_rows(self):
        """``_corners`` as (L, 9) rows: a leaf's corners together, for
        ``links.near_estimate``."""
        if self._corner_table is None:
            rows = np.take(self._triangles_mm, self.tree.order, axis=0).reshape(-1, 9)
            self._corner_table = rows.astype(np.float32)
        return self._corner_table

    def _relink_stale(self, parts, stale, now, proof=False):
        """Re-test the stale links only (at most ``update_budget`` of them,
        those that matter most first; the rest keep their coefficients until
        a later solve): those the oracle still accepts with the same emitter rule get
        new coefficients in place; the others are dropped and refined again
        from themselves, and the links that result form a new part. Links
        that could now be coarser stay as they are (they are accurate, only
        more than needed) until the next full re-link. With ``proof`` (every
        live link stale: a whole-mesh deformation, whose links mostly move
        together), the links whose bounds prove the oracle's answer the same
        are not tested (``links.retest``). The stale links of a scored
        update are those that moved most, for which the proof seldom holds
        (6% of a Suzanne pose's): they are all tested, and the bounds of
        their part dropped."""
        t0 = time.perf_counter()
        is_leaf = self.tree.is_leaf
        single = lk.oracle_geometry(self.geom, self.oracle)
        if proof:
            moves = self._history.moves(self.geom, self.material)
            # The single-precision rounding of the positions and of their
            # shifts, for each of the coordinates a link's motion sums.
            extent = np.abs(self.geom.centroid).max(initial=0.0) + self.geom.radius.max(initial=0.0)
            slack = 16.0 * 2.0**-24 * float(extent)
        restart, switch, switch_cubature, todos, tested = [], [], [], [], 0
        for p, redo in zip(parts, stale, strict=True):
            head = redo[: p.bounds[4]]  # near links stay near
            if proof and p.badness is not None:
                idx = lk.retest(p, head, moves, self.material, slack)
                n_test = idx.size
            elif proof:
                idx, n_test = None, int(np.count_nonzero(head))
            else:
                idx = compiled.flatnonzero(head)
                n_test = idx.size
            if not proof and n_test:
                # Cheaper to drop than to keep for the tested links: the
                # next whole-mesh update tests every link once.
                p.badness = p.separation = None
            elif proof and p.badness is None:
                p.badness, p.separation = (
                    np.full(p.recv.shape[0], np.inf, np.float32),
                    np.zeros(p.recv.shape[0], np.float32),
                )
            keep = p.badness is not None
            # Most far links to test (a whole-mesh deformation after a
            # re-link): all of them in place, the others' answers unused,
            # rather than gathered (two gathers took 5% of such an update).
            dense = 2 * n_test > head.size
            if not dense and idx is None:
                idx = compiled.flatnonzero(head)
            tested += head.size if dense else n_test
            r, e = _ends(p, slice(0, head.size) if dense else idx)
            bad_e, bad_r, cubature, *bounds = lk.link_badness(
                single, is_leaf, r, e, self.material, self.oracle, bounds=keep
            )
            if keep and dense:
                np.copyto(p.badness[: head.size], bounds[0], where=head)
                np.copyto(p.separation[: head.size], bounds[1], where=head)
            elif keep:
                p.badness[idx], p.separation[idx] = bounds
            cuts = p.bounds if dense else np.searchsorted(idx, p.bounds)
            changed = lk.changed_links(bad_e, bad_r, cubature, cuts, head if dense else None)
            fail = ~((bad_e[changed] <= 1.0) & (bad_r[changed] <= 1.0))
            r, e, cubature = r[changed], e[changed], cubature[changed]
            restart.append(np.stack([r[fail], e[fail]], axis=1))
            switch.append(np.stack([r[~fail], e[~fail]], axis=1))
            switch_cubature.append(cubature[~fail])
            # A scored update's links to recompute: the tested far links the
            # oracle kept, then the stale near links (one pass over the near
            # run, not another over the whole part).
            todo = None
            if not (proof or dense):
                b = int(p.bounds[4])
                todo = np.concatenate([np.delete(idx, changed), b + compiled.flatnonzero(redo[b:])])
            todos.append(todo)
            changed = changed if dense else idx[changed]
            p.kill(changed)
            redo[changed] = False
            self._touch(p, killed=p.recv[changed])
        start = np.concatenate(restart)
        far, cubature, near, more = lk.refine(
            self.tree, self.geom, self.material, self.oracle, start=(start[:, 0], start[:, 1])
        )
        far = np.concatenate([far, *switch])
        cubature = np.concatenate([cubature, *switch_cubature])
        new = lk.arrange(self.tree.n_leaves, far, cubature, near, by_receiver=False)
        new.epoch[:] = now
        t_refine = time.perf_counter() - t0
        seconds = [0.0, 0.0]
        recomputed = new.count
        for p, redo, todo in zip(parts, stale, todos, strict=True):
            b = int(p.bounds[4])
            if proof:
                # Every live far link (a whole-mesh deformation) at once,
                # without their indices, and the stale near ones.
                near = b + compiled.flatnonzero(redo[b:])
                n_redo = p.count - (p.recv.shape[0] - b - int(np.count_nonzero(p.dead[b:]))) + near.size
                seconds = np.add(seconds, self._coefficients(p, near=near))
            else:
                n_redo = int(np.count_nonzero(redo)) if todo is None else todo.size
                if n_redo == p.count:
                    todo = None
                elif todo is None:
                    todo = compiled.flatnonzero(redo)
                seconds = np.add(seconds, self._coefficients(p, todo, reference=False))
            # Dead links' epochs count for nothing. After a whole-mesh
            # deformation every live link is at the geometry now: recomputed,
            # or a near link whose coefficient followed its estimate
            # (``_near_staleness``).
            p.epoch[slice(None) if proof or todo is None else todo] = now
            recomputed += n_redo
        seconds = np.add(seconds, self._coefficients(new, reference=proof))
        kept = [p for p in [*parts, new] if p.count]
        self._link_stats = self._stats(kept, tested + more, t_refine, seconds, recomputed, new.count)
        return kept

    # -- evaluation --------------------------------------------------------------

    @property
    def leaf_faces(self):
        """(L, 3) triangles the solver works on: the input faces, or with a
        subdivision hierarchy the finest level's (over ``leaf_vertices``)."""
        return self._leaf_faces

    @property
    def leaf_vertices(self):
        """(Vl, 3) positions of the leaf triangles' vertices, mesh units."""
        return self._leaf_vertices_mm / self.mm_per_unit

    def face_radiosity(self, irradiance):
        """B (F, 3) at each face's centroid along its normal.

        ``irradiance`` is (F, 3) per input face, or (L, 3) per leaf triangle
        (``leaf_faces``), in which case B is per leaf too.
        """
        per_leaf = self.subdivision is not None and np.shape(irradiance) == (self.tree.n_leaves, 3)
        E = _check_irradiance(irradiance, self.tree.n_leaves if per_leaf else len(self.faces))
        self.stats = {
            "faces": len(self.faces),
            "leaves": self.tree.n_leaves,
            "nodes": self.tree.n_nodes,
            "mode": self.mode,
            "hierarchy": self.hierarchy,
            "levels": self.levels,
            "face_groups": self.face_groups,
        }
        t0 = time.perf_counter()
        E_leaf = E if self.subdivision is None or per_leaf else np.repeat(E, 4**self.levels, axis=0)
        E_node = pull_up(self.tree, self.geom, E_leaf)
        parts = self._links
        if self.mode == "on-the-fly":
            B, t_gather = self._stream(E_node, E_leaf, per_leaf)
        else:
            if parts is None or (self._moved and self.mode == "render"):
                parts = self._link()
            elif self._moved or self._deferred:
                parts = self._relink(parts, E_node)
            self._links = parts
            t = time.perf_counter()
            B = self._evaluate(parts, E_node, E_leaf, per_leaf)
            t_gather = time.perf_counter() - t
        self._moved, self._touched, self._killed = False, {}, []
        t2 = time.perf_counter()
        self.stats.update(
            self._link_stats,
            seconds_geometry=self._geometry_seconds,
            seconds_links=t2 - t0 - t_gather,
            seconds_gather=t_gather,
            seconds=t2 - t0,
            links_per_face=self._link_stats["links"] / len(self.faces),
            deferred=self._deferred,
            scratch_bytes=self._arena.nbytes,
        )
        self._link_stats = dict(
            self._link_stats,
            recomputed=0,
            new_links=0,
            seconds_refine=0.0,
            seconds_far=0.0,
            seconds_near=0.0,
        )
        self._geometry_seconds = 0.0
        return B

    def _stream(self, E_node, E_leaf, per_leaf):
        """On the fly: B from refinement rounds whose links get their
        coefficients and are gathered as each round ends, then dropped, so
        that no more than a round's links exist at once (``_evaluate``'s
        result for ``_link``'s links, in a fraction of the memory). Returns B
        and the seconds spent gathering."""
        self._history, self._deferred, self._scores = None, 0, None
        sums = self._sums(E_node, E_leaf, spare=True, arena=self._arena)
        counts = {"links": 0, "near": 0}
        seconds = np.zeros(3)  # far, near, gather

        def consume(links):
            seconds[:2] += self._coefficients(links)
            t = time.perf_counter()
            self._gather(links, sums)
            seconds[2] += time.perf_counter() - t
            counts["links"] += links.count
            counts["near"] += int(links.bounds[5] - links.bounds[4])

        t = time.perf_counter()
        *_, tested = lk.refine(self.tree, self.geom, self.material, self.oracle, consume=consume, arena=self._arena)
        t_refine = time.perf_counter() - t - float(seconds.sum())
        k, near = counts["links"], counts["near"]
        self._link_stats = dict(
            tested=tested, far_links=k - near, near_links=near, links=k, parts=1, recomputed=k, new_links=k,
            seconds_refine=t_refine, seconds_far=float(seconds[0]), seconds_near=float(seconds[1]),
        )  # fmt: skip
        return self._finish(sums, per_leaf), float(seconds[2])

    def _sums(self, E_node, E_leaf, spare=False, arena=FRESH, sources=None):
        """What the gathers add into, from ``E_node`` (n, 3), the irradiance
        pulled up to every node (``pull_up``) from ``E_leaf`` (L, 3): the
        sums at cluster receivers (n, 7, 3; all 7 coefficients) and at
        leaves (L, 1, 3; the value only), with ``spare`` a copy of each per
        extra thread (the compiled gather of unsorted links; ``_finish``
        adds them up), the irradiance per channel in the coefficients'
        precision (a mixed product is twice as slow), scaled to at most 1 so
        that none overflows or underflows it, that scale, and what
        ``gather`` needs for the irradiance that receivers see of cluster
        emitters (their moments), unless given (``_sources``). The sums are
        in buffers of ``arena`` (``arena.Arena``)."""
        threads = compiled.THREADS if spare and compiled.ENABLED else 1
        acc = [arena.zeros(f"acc{i}", (self.tree.n_nodes, 7, 3), np.float64) for i in range(threads)]
        leaf = [arena.zeros(f"leaf{i}", (self.tree.n_leaves, 1, 3), np.float64) for i in range(threads)]
        return acc, leaf, *(sources or self._sources(E_node, E_leaf))

    def _sources(self, E_node, E_leaf):
        """``_sums`` but for the sums: the irradiance per channel, its scale
        and the emitters."""
        peak = float(E_node.max(initial=0.0)) or 1.0
        E_channels = np.ascontiguousarray(E_node.T / peak, dtype=lk.COEF_DTYPE)
        moments = emitter_table(self.tree, self.geom, E_leaf, E_node, peak)
        emitters = moments, np.array([self.material.sigma_tr, self.material.z_r**2], dtype=lk.COEF_DTYPE)
        return E_channels, peak, emitters

    def _gather(self, links, sums, dirty=None):
        """Add the transport of ``links`` to ``sums`` (``_sums``); with
        ``dirty`` (n,) bool, only that of the links to those receivers
        (``links`` sorted by receiver)."""
        acc, leaf, E_channels, _, emitters = sums
        starts = self._gather_starts(links)
        kc = int(links.bounds[2])
        for run in range(len(lk.RUNS)):
            lo, hi = int(links.bounds[run]), int(links.bounds[run + 1])
            if run < 2:
                rows, out = links.cluster_coef[:, :, lo:hi], acc
            else:
                rows, out = links.leaf_coef[None, :, lo - kc : hi - kc], leaf
            point = emitters if run in (0, 2) else None  # the other runs' emitters are leaves
            recv, emit = links.recv[lo:hi], links.emit[lo:hi]
            if dirty is None:
                spare = out[1:] if len(out) > 1 and starts[run] is None else None
                gather(recv, emit, rows, E_channels, out[0], starts[run], spare, point)
            elif starts[run] is not None:
                pick = dirty[recv[starts[run]]]
                ends = np.r_[starts[run][1:], hi - lo]
                gather_runs(recv, emit, rows, E_channels, out[0], starts[run][pick], ends[pick], point)

    def _evaluate(self, parts, E_node, E_leaf, per_leaf=False):
        """B per input face (or per leaf) from ``E_node`` (n, 3), the
        irradiance pulled up to every node (``pull_up``) from ``E_leaf``:
        the gather of ``parts``, or of what changed in them (``_regather``)."""
        sources = self._sources(E_node, E_leaf)
        done = self._regather(parts, sources)
        if done is None:
            sums = self._sums(E_node, E_leaf, sources=sources)[:2]
        elif done < len(parts):
            sums = [self._kept.acc.copy()], [self._kept.leaf.copy()]
        else:
            sums = [self._kept.acc], [self._kept.leaf]  # read only from here on
        sums = (*sums, *sources)
        for links in parts[done or 0 :]:
            self._gather(links, sums)
        return self._finish(sums, per_leaf)

    def _regather(self, parts, sources):
        """The gather of the leading ``parts`` sorted by receiver into the
        kept sums (``_Kept``), again only for the receivers whose sums can
        have changed since the last solve; returns how many parts (None: no
        sums are kept, every part is gathered afresh).

        A receiver's sums change where one of its links got new
        coefficients or was killed (``_relink_stale``), is in a part the
        last solve did not have (a merge's), or one of its ends changed (its
        irradiance, moments or geometry); the others' are the last solve's,
        what a gather now would give (the same sums in the same order), to
        the rounding of sources taken as unchanged (``_SOURCE_RTOL``). On a
        Suzanne pose half the links need it. Not for whole-mesh
        deformations, where every link changes, and not with the numpy code
        (which gathers everything).
        """
        n_sorted = next((i for i, p in enumerate(parts) if not p.by_receiver), len(parts))
        if not compiled.ENABLED or self.mode == "on-the-fly" or n_sorted == 0:
            self._kept = None
            return None
        ordered = parts[:n_sorted]
        touched = [self._touched.get(id(p)) for p in ordered]
        n_touched = sum(k.size for k in self._killed) + sum(
            p.count if isinstance(redo, slice) else redo.size
            for p, redo in zip(ordered, touched, strict=True)
            if redo is not None
        )
        if n_touched > _REGATHER_SHARE * sum(p.count for p in ordered):
            self._kept = None
            return None
        E_channels, peak, (moments, _) = sources
        components = lk.components(self.geom, np.float32)
        kept = self._kept
        alive = {} if kept is None or kept.peak != peak else {id(ref()): ref() for ref in kept.parts}
        old = [alive.get(id(p)) is p for p in ordered]
        dirty = None
        if any(old):
            changed = np.empty(self.tree.n_nodes, bool)
            args = (E_channels, moments, components, kept.E_channels, kept.moments, kept.components)
            compiled.parallel_map(
                lambda lo, hi: compiled.changed_sources(*args, _SOURCE_RTOL, changed, lo, hi), changed.size
            )
            dirty = changed.copy()
            # Also those of the parts gone since (merged into a new one, or
            # emptied).
            for k in self._killed:
                dirty[k] = True
            for p, redo, was in zip(ordered, touched, old, strict=True):
                if not was or isinstance(redo, slice):
                    dirty[p.recv] = True
                    continue
                if redo is not None:
                    compiled.parallel_map(
                        lambda lo, hi, p=p, redo=redo: compiled.mark(p.recv, redo, dirty, lo, hi), redo.size
                    )
                self._dirty_runs(p, changed, dirty)
            if np.count_nonzero(dirty) > _DIRTY_SHARE * dirty.size:
                dirty = None
        if dirty is not None:
            acc, leaf = kept.acc, kept.leaf
            acc[dirty] = 0.0
            leaf[dirty[: self.tree.n_leaves]] = 0.0
        else:
            acc = np.zeros((self.tree.n_nodes, 7, 3))
            leaf = np.zeros((self.tree.n_leaves, 1, 3))
        into = ([acc], [leaf], *sources)
        for p in ordered:
            self._gather(p, into, dirty)
        if dirty is None:
            # This solve's irradiance and moments are its own (made afresh);
            # the components are the geometry's, which it keeps.
            tables = E_channels, moments, components.copy()
        else:
            tables = kept.E_channels, kept.moments, kept.components
        self._kept = _Kept([weakref.ref(p) for p in ordered], acc, leaf, *tables, peak)
        return n_sorted

    def _dirty_runs(self, links, changed, dirty):
        """Mark ``dirty`` (n,) the receivers of ``links`` (sorted) that have
        an emitter ``changed`` (n,) bool."""
        starts = self._gather_starts(links)
        for run in range(len(lk.RUNS)):
            if starts[run] is None:
                continue
            lo, hi = int(links.bounds[run]), int(links.bounds[run + 1])
            args = (links.recv, links.emit, changed, starts[run], lo, hi, dirty)
            compiled.parallel_map(lambda a, b, args=args: compiled.dirty_runs(*args, a, b), starts[run].size)

    def _finish(self, sums, per_leaf):
        """B per input face (or per leaf) from the gathered ``sums``: pushed
        down to the leaves, degenerate faces given their neighbours' average."""
        acc, leaf = (sum(copies[1:], copies[0]) for copies in sums[:2])
        peak = sums[3]
        B_leaf = peak * (push_down(self.tree, self.geom, acc, self._leaf_normal) + leaf[:, 0])
        self._B_leaf = B_leaf
        if per_leaf:
            return np.maximum(np.take(B_leaf, self._slot, axis=0), 0.0)
        B = np.take(B_leaf, self._readout, axis=0)
        if self.degenerate.any():
            bad = np.flatnonzero(self.degenerate)
            B[bad] = neighbour_average(
                self.faces, len(self.vertices), B, np.where(self.degenerate, 0.0, self.area), bad
            )
        return np.maximum(B, 0.0)

    def _gather_starts(self, links):
        """Where each receiver's links begin in each run (for ``reduceat``),
        when the links are sorted by receiver within runs (see
        ``links.arrange``); kept with them. None per run otherwise (on-the-fly
        mode, where the links are used once, and the parts a local re-link
        adds): the gather bincounts."""
        if not links.by_receiver:
            return [None] * len(lk.RUNS)
        starts = getattr(links, "_starts", None)
        if starts is None:
            starts = []
            for run in range(len(lk.RUNS)):
                r = links.recv[links.bounds[run] : links.bounds[run + 1]]
                starts.append(np.flatnonzero(np.r_[True, r[1:] != r[:-1]]) if r.size else None)
            links._starts = starts
        return starts

    def vertex_radiosity(self, irradiance):
        """B (V, 3) at vertices: the area-weighted average of the faces around
        each vertex (Gouraud shading, section 5.4)."""
        B = self.face_radiosity(irradiance)
        if self.subdivision is None:
            return vertex_average(self.faces, len(self.vertices), B, np.where(self.degenerate, 0.0, self.area))
        # Leaves around each input vertex (kept by the interpolating scheme).
        B_fine = np.take(self._B_leaf, self._slot, axis=0)
        a = self.geom.area[self._slot]
        return vertex_average(self._leaf_faces, self._leaf_vertices_mm.shape[0], B_fine, a)[: len(self.vertices)]


_WARM = threading.Lock()
_warmed = False


def warm_up():
    """Compile the solver's kernels (``compiled``, when numba is there) with
    a small solve in every mode, so that a first real solve does not wait for
    it (seconds, once per installation: numba caches the machine code). Once
    per process; callers in other threads wait for the first. If a kernel
    fails here (numba cannot compile or run it on this machine), the solver
    uses its numpy code from then on (``compiled.FAILURE`` says why). The
    lights' kernels (``irradiance``) compile here too."""
    global _warmed
    with _WARM:
        if _warmed or not compiled.ENABLED:
            return
        from .io_mesh import sphere
        from .irradiance import Light, face_irradiance

        v, f = sphere(3, 50.0)
        E = np.ones((f.shape[0], 3))
        cap = v.copy()
        cap[v[:, 2] > 40.0, 0] += 1.0
        try:
            for mode in MODES:
                s = SubsurfaceSolver(v, f, Material.preset("marble"), mode=mode)
                s.face_radiosity(E)
                # A pose, then two whole-mesh deformations (the second re-tests
                # links by the bounds the first kept: ``links.retest``).
                for w in (cap, v * np.array([1.0, 1.0, 1.2]), v * np.array([1.0, 1.1, 1.3])):
                    s.update_geometry(w)
                    s.face_radiosity(E)
                # Two new irradiances that differ in a patch: the second
                # gathers only what changed (``_regather``).
                for k in (1, 2):
                    s.face_radiosity(np.where(np.arange(len(f))[:, None] < 8 * k, 0.5, 1.0) * E)
                if mode == "incremental":
                    # An update budget's ranking, and the merge of parts
                    # that many updates lead to.
                    s.update_budget = 1000
                    s.update_geometry(cap)
                    s.face_radiosity(E)
                    lk.concatenate(s._links)
            # A full history's turnover, which takes many updates to reach,
            # the renumbering of epochs when rows go but more than one stays
            # (the sequence above leaves one), and the partial gather's
            # receivers of recomputed links.
            one, none = np.zeros(1, np.int64), np.zeros(1, bool)
            compiled.oldest_links(np.zeros(1, np.uint8), none, one, one, none, 0, none.copy(), 0, 1)
            compiled.renumber_epochs(np.zeros(1, np.uint8), none, np.zeros(256, np.uint8), 0, 1)
            compiled.mark(np.zeros(1, lk.NODE_DTYPE), one, none.copy(), 0, 1)
            lights = [Light("POINT", np.ones(3), position=np.array([200.0, 0.0, 0.0])), Light("SUN", np.ones(3))]
            face_irradiance(v, f, lights, None, 1.3)
        except Exception as exc:
            compiled.disable(f"{type(exc).__name__}: {exc}")
        _warmed = True


def _merge(parts):
    """Fewer parts: all but the largest merged into one, which leaves the
    bulk of the links where they are; or all of them, once a quarter of the
    links are dead (``links.concatenate``)."""
    size = [p.recv.shape[0] for p in parts]
    if sum(int(np.count_nonzero(p.dead)) for p in parts) > 0.25 * sum(size):
        return [lk.concatenate(parts)]
    big = int(np.argmax(size))
    return [parts[big], lk.concatenate(parts[:big] + parts[big + 1 :])]


def _ends(links, idx):
    """Receivers and emitters of ``links``' links ``idx`` (a slice, or
    indices on all cores)."""
    if isinstance(idx, slice):
        return links.recv[idx], links.emit[idx]
    return compiled.take(links.recv, idx), compiled.take(links.emit, idx)


def _turnover(links, stale, same, now):
    """The oldest live links (epoch 0) of ``links`` whose ends are both
    ``same`` (n,) bool move to epoch ``now``; the others become ``stale``
    (k,) bool (on all cores)."""
    if compiled.ENABLED:
        args = (links.epoch, links.dead, links.recv, links.emit, same, now, stale)
        compiled.parallel_map(lambda lo, hi: compiled.oldest_links(*args, lo, hi), stale.shape[0])
        return
    oldest = ~links.dead & (links.epoch == 0)
    keep = oldest & same[links.recv] & same[links.emit]
    links.epoch[keep] = now
    stale |= oldest & ~keep


def _stale(dead, score, limit):
    """``~dead & (score > limit)``: the stale links (k,) bool, on all cores."""
    if not compiled.ENABLED:
        return ~dead & (score > limit)
    out = np.empty(dead.shape[0], bool)
    compiled.parallel_map(lambda lo, hi: compiled.stale_links(score, dead, limit, out, lo, hi), dead.shape[0])
    return out


def _budget(stale, ranked, budget):
    """The ``budget`` links of highest priority among the stale ones (masks
    per part); ``ranked``: per part, the stale links' indices and
    priorities (``SubsurfaceSolver._priority``)."""
    scores = np.concatenate([pr for _, pr in ranked])
    if scores.size <= budget:
        return stale
    cut = np.partition(scores, scores.size - budget)[scores.size - budget]
    # Exactly ``budget`` of them, whatever the ties at the cut.
    ties = budget - int(np.count_nonzero(scores > cut))
    picked = []
    for m, (idx, pr) in zip(stale, ranked, strict=True):
        pick = np.zeros_like(m)
        pick[idx[pr > cut]] = True
        at = idx[pr == cut][:ties]
        pick[at] = True
        ties -= at.size
        picked.append(pick)
    return picked
