"""The solver's driver: ``SubsurfaceSolver`` turns per-face irradiance E (F, 3)
into radiosity B per face (F, 3) or per vertex (V, 3) on a triangle mesh that
deforms, in the evaluation modes of section 5.5:

1. hierarchy: built once per topology (face clusters, or butterfly
   subdivision below the input mesh), node geometry refreshed bottom-up;
2. links: refinement oracle from (root, root) (``links.refine``);
3. coefficients: point samples with corrections far, form factors near;
4. evaluation: pull up E, gather over links, push down, average at vertices.
"""

import time

import numpy as np

from . import links as lk
from .evaluate import gather, pull_up, push_down
from .hierarchy import node_geometry
from .hierarchy_clusters import build_cluster_tree
from .hierarchy_subdivision import build_subdivision_tree, levels_for
from .materials import Material
from .mesh import check_mesh, face_geometry, neighbour_average, vertex_average
from .reference import _check_irradiance

DEFAULT_TOLERANCE = 0.1
MODES = ("render", "incremental", "on-the-fly")
HIERARCHIES = ("auto", "clusters", "subdivision")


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
        render: links and coefficients kept, a new irradiance costs a gather;
        incremental: after a change the links are re-chosen and only the
        coefficients of links whose nodes moved are recomputed (at most
        ``update_budget`` of them per update, if set); on-the-fly: nothing
        kept, a full traversal per solve.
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

    Attributes
    ----------
    stats : dict
        Figures from the last solve: faces, leaves, nodes, links (far, near),
        candidates tested, recomputed coefficients, seconds per phase.
    update_budget : int or None
        Incremental mode: most coefficients recomputed per update.
    near_field : {"form factor", "point"}
        How near links are integrated: the semi-analytic form factor, or (for
        comparison, as in the paper's Table 5) one point sample at the
        emitter's centroid with its second-moment correction.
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
        self.hierarchy = "subdivision" if hierarchy == "subdivision" else "clusters"
        if self.hierarchy == "subdivision":
            self.tree, self.subdivision = build_subdivision_tree(vmm, self.faces, self.levels)
            self._leaf_faces = self.subdivision.fine_faces
        else:
            self.tree, self.subdivision = build_cluster_tree(vmm, self.faces), None
            self._leaf_faces = self.faces
        # Leaf slot (tree order) of each leaf triangle, and of each input face's read-out.
        self._slot = np.empty_like(self.tree.order)
        self._slot[self.tree.order] = np.arange(self.tree.n_leaves)
        self._readout = self._slot if self.subdivision is None else self._slot[self.subdivision.centre]
        self._build_seconds = time.perf_counter() - t
        self._links = None
        self._reference = None  # node geometry the kept coefficients were computed at
        self._moved = False
        self._link_stats = {}
        self._geometry_seconds = 0.0
        self._geometry()

    # -- geometry and material -------------------------------------------------

    def _geometry(self):
        self.area, self.centroid, self.normal, self.degenerate = face_geometry(self.vertices, self.faces)
        vmm = self.vertices * self.mm_per_unit
        if self.subdivision is not None:
            vmm = self.subdivision.vertices(vmm)
        self._leaf_vertices_mm = vmm
        self._triangles_mm = vmm[self._leaf_faces]
        self.geom = node_geometry(self.tree, self._triangles_mm)
        self._leaf_normal = lk._unit(self.geom.normal[: self.tree.n_leaves])

    def update_geometry(self, vertices):
        """New positions (V, 3) for the same topology."""
        vertices, _ = check_mesh(vertices, self.faces)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"vertices must keep shape {self.vertices.shape}, got {vertices.shape}")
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

    def _coefficients(self, far, cubature, near):
        t0 = time.perf_counter()
        far_coef = lk.far_coefficients(
            self.tree, self.geom, self._triangles_mm, far[:, 0], far[:, 1], cubature, self.material
        )
        t1 = time.perf_counter()
        if self.near_field == "point":
            point = np.zeros(near.shape[0], dtype=bool)
            near_coef = lk.far_coefficients(
                self.tree, self.geom, self._triangles_mm, near[:, 0], near[:, 1], point, self.material
            )[0].T
        else:
            near_coef = lk.near_coefficients(
                self.tree,
                self._triangles_mm,
                self.geom,
                near[:, 0],
                near[:, 1],
                self.material,
                self.oracle.form_factor_tolerance,
            )
        return far_coef, near_coef, t1 - t0, time.perf_counter() - t1

    def _link(self):
        """Refine and compute every coefficient (render and on-the-fly)."""
        t0 = time.perf_counter()
        far, cubature, near, tested = lk.refine(self.tree, self.geom, self.material, self.oracle)
        t1 = time.perf_counter()
        far_coef, near_coef, t_far, t_near = self._coefficients(far, cubature, near)
        links = lk.Links(far[:, 0], far[:, 1], far_coef, near[:, 0], near[:, 1], near_coef, cubature)
        self._link_stats = dict(
            tested=tested,
            far_links=far.shape[0],
            near_links=near.shape[0],
            links=links.count,
            recomputed=links.count,
            new_links=links.count,
            seconds_refine=t1 - t0,
            seconds_far=t_far,
            seconds_near=t_near,
        )
        return links

    def _relink(self):
        """Incremental: re-run the oracle (which promotes and demotes links),
        keep the coefficients of links whose nodes have not moved enough to
        change them beyond a tenth of the tolerance since they were computed,
        recompute the rest (at most ``update_budget``, stalest first)."""
        old = self._links
        t0 = time.perf_counter()
        far, cubature, near, tested = lk.refine(self.tree, self.geom, self.material, self.oracle)
        t1 = time.perf_counter()
        n = self.tree.n_nodes
        far_key = far[:, 0] * n + far[:, 1] + n * n * cubature
        near_key = near[:, 0] * n + near[:, 1]
        far_coef = np.zeros((7, 3, far.shape[0]))
        near_coef = np.zeros((near.shape[0], 3))
        missing_far = _reuse(
            old.far_recv * n + old.far_emit + n * n * old.cubature, old.far_coef, far_key, far_coef, axis=-1
        )
        missing_near = _reuse(old.near_recv * n + old.near_emit, old.near_coef, near_key, near_coef)
        moved = lk.node_motion(self._reference, self.geom, self.material)
        stale_far = lk.staleness(self.geom, moved, far[:, 0], far[:, 1], self.material)
        stale_near = lk.staleness(self.geom, moved, near[:, 0], near[:, 1], self.material)
        limit = 0.1 * self.oracle.relative
        redo_far = missing_far | (stale_far > limit)
        redo_near = missing_near | (stale_near > limit)
        if self.update_budget is not None:
            redo_far, redo_near = _budget(
                redo_far, missing_far, stale_far, redo_near, missing_near, stale_near, int(self.update_budget)
            )
        f, j = np.flatnonzero(redo_far), np.flatnonzero(redo_near)
        fc, nc, t_far, t_near = self._coefficients(far[f], cubature[f], near[j])
        far_coef[:, :, f], near_coef[j] = fc, nc
        # Nodes none of whose links kept an old coefficient are fresh again.
        kept = np.zeros(n, dtype=bool)
        for recv, emit, redo in ((far[:, 0], far[:, 1], redo_far), (near[:, 0], near[:, 1], redo_near)):
            kept[recv[~redo]] = True
            kept[emit[~redo]] = True
        lk.refresh(self._reference, self.geom, ~kept)
        links = lk.Links(far[:, 0], far[:, 1], far_coef, near[:, 0], near[:, 1], near_coef, cubature)
        self._link_stats = dict(
            tested=tested,
            far_links=far.shape[0],
            near_links=near.shape[0],
            links=links.count,
            recomputed=f.size + j.size,
            new_links=int(missing_far.sum() + missing_near.sum()),
            seconds_refine=t1 - t0,
            seconds_far=t_far,
            seconds_near=t_near,
        )
        return links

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
        }
        t0 = time.perf_counter()
        links = self._links
        if self.mode == "on-the-fly" or links is None or (self._moved and self.mode == "render"):
            links = self._link()
            self._reference = lk.snapshot(self.geom)
        elif self._moved:
            links = self._relink()
        self._moved = False
        self._links = None if self.mode == "on-the-fly" else links
        t1 = time.perf_counter()
        B = self._evaluate(links, E, per_leaf)
        t2 = time.perf_counter()
        self.stats.update(
            self._link_stats,
            seconds_geometry=self._geometry_seconds,
            seconds_links=t1 - t0,
            seconds_gather=t2 - t1,
            seconds=t2 - t0,
            links_per_face=links.count / len(self.faces),
        )
        self._link_stats = dict(
            self._link_stats, recomputed=0, new_links=0, seconds_refine=0.0, seconds_far=0.0, seconds_near=0.0
        )
        self._geometry_seconds = 0.0
        return B

    def _evaluate(self, links, E, per_leaf=False):
        E_leaf = E if self.subdivision is None or per_leaf else np.repeat(E, 4**self.levels, axis=0)
        n, L = self.tree.n_nodes, self.tree.n_leaves
        E_node = pull_up(self.tree, self.geom, E_leaf)
        g = self._gather_plan(links)
        # Leaf receivers need only the value; clusters also their gradients.
        acc = gather(g["c_recv"], g["c_emit"], g["c_rows"], E_node, n, g["c_starts"])
        B_leaf = push_down(self.tree, self.geom, acc, self._leaf_normal)
        B_leaf += gather(g["l_recv"], g["l_emit"], g["l_rows"], E_node, L, g["l_starts"])[:, 0]
        self._B_leaf = B_leaf
        if per_leaf:
            return np.maximum(B_leaf[self._slot], 0.0)
        B = B_leaf[self._readout]
        if self.degenerate.any():
            bad = np.flatnonzero(self.degenerate)
            B[bad] = neighbour_average(
                self.faces, len(self.vertices), B, np.where(self.degenerate, 0.0, self.area), bad
            )
        return np.maximum(B, 0.0)

    def _gather_plan(self, links):
        """Links regrouped for the gather: far links with cluster receivers
        (all 7 coefficients) and those with leaf receivers (the value only,
        with the near links), as contiguous rows (see ``evaluate.gather``);
        sorted by receiver and kept with the links, except in on-the-fly mode
        where they are used once."""
        plan = getattr(links, "_plan", None)
        if plan is not None:
            return plan
        L = self.tree.n_leaves
        leaf = links.far_recv < L
        c, lf = np.flatnonzero(~leaf), np.flatnonzero(leaf)
        # np.take keeps the rows contiguous (a boolean index on the last axis
        # would make the link axis the outermost in memory).
        groups = {
            "c": (links.far_recv[c], links.far_emit[c], np.take(links.far_coef, c, axis=-1)),
            "l": (
                np.concatenate([links.far_recv[lf], links.near_recv]),
                np.concatenate([links.far_emit[lf], links.near_emit]),
                np.concatenate([np.take(links.far_coef[0], lf, axis=-1), links.near_coef.T], axis=1)[None],
            ),
        }
        keep = self.mode != "on-the-fly"
        plan = {}
        for key, (recv, emit, rows) in groups.items():
            starts = None
            if keep:
                order = np.argsort(recv, kind="stable")
                recv, emit, rows = recv[order], emit[order], np.take(rows, order, axis=-1)
                starts = np.flatnonzero(np.r_[True, recv[1:] != recv[:-1]]) if recv.size else None
            plan.update({f"{key}_recv": recv, f"{key}_emit": emit, f"{key}_starts": starts, f"{key}_rows": rows})
        if keep:
            links._plan = plan
        return plan

    def vertex_radiosity(self, irradiance):
        """B (V, 3) at vertices: the area-weighted average of the faces around
        each vertex (Gouraud shading, section 5.4)."""
        B = self.face_radiosity(irradiance)
        if self.subdivision is None:
            return vertex_average(self.faces, len(self.vertices), B, np.where(self.degenerate, 0.0, self.area))
        # Leaves around each input vertex (kept by the interpolating scheme).
        B_fine = self._B_leaf[self._slot]
        a = self.geom.area[self._slot]
        return vertex_average(self._leaf_faces, self._leaf_vertices_mm.shape[0], B_fine, a)[: len(self.vertices)]


def _reuse(old_keys, old_values, new_keys, out, axis=0):
    """Copy into ``out`` the values of links kept from before (matched by key;
    links along ``axis``); returns the mask of new links that had none."""
    order = np.argsort(old_keys)
    sk = old_keys[order]
    pos = np.minimum(np.searchsorted(sk, new_keys), max(sk.size - 1, 0))
    found = (sk.size > 0) & (sk[pos] == new_keys) if sk.size else np.zeros(new_keys.shape, dtype=bool)
    src = np.take(old_values, order[pos[found]], axis=axis)
    idx = np.flatnonzero(found)
    if axis == 0:
        out[idx] = src
    else:
        out[..., idx] = src
    return ~found


def _budget(redo_far, todo_far, stale_far, redo_near, todo_near, stale_near, budget):
    """At most ``budget`` recomputations: links without a coefficient first,
    then the stalest."""
    need = int(todo_far.sum() + todo_near.sum())
    left = max(budget - need, 0)
    stale = np.concatenate(
        [np.where(redo_far & ~todo_far, stale_far, -1.0), np.where(redo_near & ~todo_near, stale_near, -1.0)]
    )
    pick = np.zeros(stale.shape, dtype=bool)
    cand = np.flatnonzero(stale > 0)
    if cand.size and left:
        pick[cand[np.argsort(-stale[cand])[:left]]] = True
    nf = redo_far.shape[0]
    return todo_far | pick[:nf], todo_near | pick[nf:]
