"""Triangle meshes from OBJ and PLY files as plain arrays: vertices (V, 3)
float64 and faces (F, 3) int64, polygons fan-triangulated. For scripts,
tests and benchmarks that run the solver outside Blender.
"""

import numpy as np


def triangulate(polygons):
    """Fan-triangulate polygons given as lists of vertex indices.

    Parameters
    ----------
    polygons : sequence of sequences of int
        Each polygon's vertex indices, in order, at least three each.

    Returns
    -------
    faces : (F, 3) int64
    """
    tris = [(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)]
    if not tris:
        return np.zeros((0, 3), dtype=np.int64)
    return np.asarray(tris, dtype=np.int64)


def read_obj(path):
    """Vertices and triangulated faces of a Wavefront OBJ file (``v`` and
    ``f`` records; texture and normal indices are ignored, negative indices
    count from the end)."""
    vertices, polygons = [], []
    with open(path, encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                polygons.append([i - 1 if i > 0 else len(vertices) + i for i in idx])
    return np.asarray(vertices, dtype=np.float64).reshape(-1, 3), triangulate(polygons)


def read_ply(path):
    """Vertices and triangulated faces of a PLY file (ASCII or binary little
    endian, float or double coordinates, ``vertex_indices`` lists)."""
    with open(path, "rb") as fh:
        header = []
        while True:
            line = fh.readline().decode("ascii", errors="replace").strip()
            header.append(line)
            if line == "end_header" or not line:
                break
        body = fh.read()
    fmt = next(h.split()[1] for h in header if h.startswith("format"))
    elements, current = [], None
    for h in header:
        parts = h.split()
        if parts and parts[0] == "element":
            current = {"name": parts[1], "count": int(parts[2]), "props": []}
            elements.append(current)
        elif parts and parts[0] == "property" and current is not None:
            current["props"].append(parts[1:])
    types = {
        "char": "i1",
        "uchar": "u1",
        "short": "i2",
        "ushort": "u2",
        "int": "i4",
        "uint": "u4",
        "float": "f4",
        "double": "f8",
        "int8": "i1",
        "uint8": "u1",
        "int16": "i2",
        "uint16": "u2",
        "int32": "i4",
        "uint32": "u4",
        "float32": "f4",
        "float64": "f8",
    }
    if fmt == "ascii":
        tokens = body.decode("ascii").split()
        pos = 0
        vertices, polygons = None, []
        for el in elements:
            if el["name"] == "vertex":
                width = len(el["props"])
                block = np.asarray(tokens[pos : pos + width * el["count"]], dtype=np.float64).reshape(-1, width)
                names = [p[-1] for p in el["props"]]
                vertices = block[:, [names.index(c) for c in "xyz"]]
                pos += width * el["count"]
            elif el["name"] == "face":
                for _ in range(el["count"]):
                    k = int(tokens[pos])
                    polygons.append([int(t) for t in tokens[pos + 1 : pos + 1 + k]])
                    pos += 1 + k
        return vertices, triangulate(polygons)
    if fmt != "binary_little_endian":
        raise ValueError(f"unsupported PLY format {fmt!r} in {path}")
    offset = 0
    vertices, faces = None, None
    for el in elements:
        if el["name"] == "vertex":
            dtype = np.dtype([(p[-1], "<" + types[p[0]]) for p in el["props"]])
            data = np.frombuffer(body, dtype=dtype, count=el["count"], offset=offset)
            offset += dtype.itemsize * el["count"]
            vertices = np.stack([data[c].astype(np.float64) for c in "xyz"], axis=1)
        elif el["name"] == "face":
            count_t, index_t = (types[t] for t in el["props"][0][1:3])
            count_size = np.dtype(count_t).itemsize
            index_size = np.dtype(index_t).itemsize
            # Fast path: every face a triangle.
            row = np.dtype([("n", "<" + count_t), ("i", "<" + index_t, (3,))])
            data = np.frombuffer(body, dtype=row, count=el["count"], offset=offset)
            if np.all(data["n"] == 3):
                faces = data["i"].astype(np.int64)
                offset += row.itemsize * el["count"]
            else:
                polygons = []
                for _ in range(el["count"]):
                    k = int(np.frombuffer(body, "<" + count_t, 1, offset)[0])
                    offset += count_size
                    polygons.append(np.frombuffer(body, "<" + index_t, k, offset).tolist())
                    offset += index_size * k
                faces = triangulate(polygons)
        else:
            raise ValueError(f"unsupported PLY element {el['name']!r} in {path}")
    return vertices, faces


def read_mesh(path):
    """``read_obj`` or ``read_ply`` by the file's extension."""
    path = str(path)
    if path.lower().endswith(".obj"):
        return read_obj(path)
    if path.lower().endswith(".ply"):
        return read_ply(path)
    raise ValueError(f"unsupported mesh file {path!r} (OBJ or PLY)")


def sphere(level, radius=1.0):
    """A sphere of 8 * 4^level triangles: an octahedron split 4-to-1 ``level``
    times with the new vertices pushed to the sphere (a test and benchmark
    mesh of known size, like the paper's subdivision models).

    Returns vertices (V, 3) float64 and faces (F, 3) int64.
    """
    from .hierarchy_subdivision import butterfly_level

    v = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)
    f = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]])
    for _ in range(level):
        f_new, P = butterfly_level(f, v.shape[0])
        v = P.apply(v)
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        f = f_new
    return v * radius, f
