"""Triangle-mesh arrays for the solver: validation of vertices (V, 3) and faces
(F, 3), per-face geometry (areas, centroids, unit normals, a degenerate mask)
and face-to-vertex averaging.
"""

import numpy as np

from . import compiled

# A face whose doubled area is below this times its squared longest edge has
# no usable normal: it emits nothing and receives its neighbours' average.
DEGENERATE_AREA = 1e-12


def bounds(points):
    """Least and greatest coordinates (d,) of ``points`` (n, d), reduced
    along contiguous columns: numpy's ``min(axis=0)`` over (n, 3) rows is
    about ten times slower (2.6 ms for 65K points)."""
    columns = np.ascontiguousarray(np.asarray(points).T)
    return columns.min(axis=1), columns.max(axis=1)


def check_mesh(vertices, faces):
    """Validated float64 vertices (V, 3) and int64 faces (F, 3).

    Raises
    ------
    ValueError
        Wrong shapes, NaN or infinite positions, out-of-range or negative
        indices, or an empty mesh.
    """
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3) (triangulate quads and n-gons first), got {faces.shape}")
    if faces.shape[0] == 0 or vertices.shape[0] == 0:
        raise ValueError(f"the mesh is empty ({vertices.shape[0]} vertices, {faces.shape[0]} faces)")
    if not np.issubdtype(faces.dtype, np.integer):
        if not np.all(np.mod(faces, 1) == 0):
            raise ValueError("faces must hold integer vertex indices")
    faces = faces.astype(np.int64)
    if faces.min() < 0 or faces.max() >= vertices.shape[0]:
        raise ValueError(f"face indices must lie in [0, {vertices.shape[0]}), got [{faces.min()}, {faces.max()}]")
    vertices = vertices.astype(np.float64)
    if not np.all(np.isfinite(vertices)):
        raise ValueError("vertices contain NaN or infinite positions")
    return vertices, faces


def face_geometry(vertices, faces):
    """Per-face geometry.

    Returns
    -------
    area : (F,) float64
    centroid : (F, 3) float64
    normal : (F, 3) float64
        Unit normals (right-hand rule on the face's vertex order); zero for
        degenerate faces.
    degenerate : (F,) bool
    """
    if compiled.ENABLED:
        vertices, faces = np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64)
        F = faces.shape[0]
        area, centroid, normal, degenerate = np.empty(F), np.empty((F, 3)), np.empty((F, 3)), np.empty(F, bool)
        out = (area, centroid, normal, degenerate)
        compiled.parallel_map(lambda lo, hi: compiled.face_geometry(vertices, faces, DEGENERATE_AREA, *out, lo, hi), F)
        return out
    # Coordinate rows (3, F) rather than (F, 3, 3): 3-5x faster on large
    # meshes; rows by ``np.take``, 5x faster here than indexing by an array.
    a, b, c = (np.take(vertices, faces[:, j], axis=0).T for j in range(3))
    ab, ac, bc = b - a, c - a, c - b
    cross = np.stack([ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2], ab[0] * ac[1] - ab[1] * ac[0]])

    def norm2(x):  # row by row: numpy's sum over the 3 rows took 4x as long
        return x[0] * x[0] + x[1] * x[1] + x[2] * x[2]

    area2 = np.sqrt(norm2(cross))
    edge2 = np.maximum(np.maximum(norm2(ab), norm2(ac)), norm2(bc))
    degenerate = ~(area2 > DEGENERATE_AREA * edge2)
    normal = np.divide(cross, area2, out=np.zeros_like(cross), where=~degenerate).T
    return 0.5 * area2, ((a + b + c) / 3.0).T, normal, degenerate


def vertex_average(faces, n_vertices, values, weights):
    """Weighted average of per-face ``values`` (F, k) at each vertex (V, k);
    vertices in no weighted face get zero. Sums by ``bincount`` over the
    faces' corners (``np.add.at`` took 23 ms for 32K faces, this 4-5.5 ms)."""
    corner = faces.ravel()
    w = np.repeat(np.asarray(weights, np.float64), 3)
    wsum = np.bincount(corner, weights=w, minlength=n_vertices)
    values = np.asarray(values, np.float64)
    acc = np.empty((n_vertices, values.shape[1]))
    for c in range(values.shape[1]):
        acc[:, c] = np.bincount(corner, weights=np.repeat(values[:, c], 3) * w, minlength=n_vertices)
    return np.divide(acc, wsum[:, None], out=np.zeros_like(acc), where=wsum[:, None] > 0)


def neighbour_average(faces, n_vertices, values, donor_weight, targets):
    """For each face in ``targets`` (k,), the average of ``values`` (F, c) over
    the faces sharing a vertex with it, weighted by ``donor_weight`` (F,)
    (zero for faces that must not contribute). Returns (k, c); zero where no
    neighbour contributes."""
    at_vertex = vertex_average(faces, n_vertices, values, donor_weight)
    has = vertex_average(faces, n_vertices, np.ones((len(faces), 1)), donor_weight)[:, 0] > 0
    num = at_vertex[faces[targets]].sum(axis=1)
    cnt = has[faces[targets]].sum(axis=1)
    return np.divide(num, cnt[:, None], out=np.zeros_like(num), where=cnt[:, None] > 0)
