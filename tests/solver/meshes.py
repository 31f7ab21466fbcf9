"""Small seeded test meshes (arrays, mm) for solver tests."""

import numpy as np

from addon.solver.io_mesh import sphere


def ball(level=3, radius=50.0):
    """A sphere of 8 * 4^level triangles, 10 cm across by default."""
    return sphere(level, radius)


def grid(n, size=50.0, z=None):
    """An n x n grid of squares split into triangles (a flat open sheet)."""
    xs = np.linspace(0.0, size, n + 1)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    v = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size) if z is None else z(X, Y).ravel()]
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def sun(vertices, faces, direction=(0.3, 0.5, -0.8), ambient=0.1):
    """Irradiance (F, 3) of a directional light plus ambient, per face."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    return (np.maximum(0.0, n @ -d) + ambient)[:, None] * np.ones(3)
