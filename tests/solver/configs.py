"""Seeded random triangle/receiver configurations for form-factor tests, in mm."""

import numpy as np


def near_field(rng, m, log10_diam=(-3.0, 4.0)):
    """m random (triangle, receiver, normal) configurations with the receiver
    within three triangle diameters: on the triangle, in its plane nearby, off
    it, at a vertex or an edge midpoint; normals along the triangle's (either
    side) or tilted at random. Triangle diameters are log-uniform.

    Returns triangles (m, 3, 3), points (m, 3), normals (m, 3).
    """
    tri = rng.normal(size=(m, 3, 3))
    tri[:, :, 2] *= rng.choice([0.0, 0.0, 0.3], size=(m, 1))
    tri -= tri.mean(axis=1, keepdims=True)
    diam = np.max(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2), axis=1)
    target = 10 ** rng.uniform(*log10_diam, size=m)
    tri *= (target / diam)[:, None, None]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    kind = rng.integers(0, 3, size=m)
    on = np.einsum("mk,mkc->mc", rng.dirichlet([1, 1, 1], size=m), tri)
    off = rng.normal(size=(m, 3))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    r = rng.uniform(0, 3, size=m) * target
    inplane = off - np.einsum("mc,mc->m", off, n)[:, None] * n
    inplane /= np.linalg.norm(inplane, axis=1, keepdims=True)
    x = np.where((kind == 0)[:, None], on, np.where((kind == 1)[:, None], inplane, off) * r[:, None])
    vertex = rng.random(m) < 0.05
    x[vertex] = tri[vertex, 0]
    edge = rng.random(m) < 0.05
    x[edge] = 0.5 * (tri[edge, 0] + tri[edge, 1])
    N = n * rng.choice([1.0, -1.0], size=(m, 1))
    tilt = rng.random(m) < 0.5
    N[tilt] += rng.normal(size=(tilt.sum(), 3)) * rng.uniform(0, 1, size=(tilt.sum(), 1))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    return tri, x, N


def solid_angle(tri, d):
    """Solid angle (k,) of triangles (k, 3, 3) seen from points d (k, 3)
    (Van Oosterom and Strackee 1983): the exact integral of h/s^3 over a
    plane at height h, an analytic expectation independent of the solver."""
    a, b, c = (tri[:, i] - d for i in range(3))
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    num = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return np.abs(2.0 * np.arctan2(num, den))


def relative_error(value, reference):
    return np.abs(value - reference) / np.abs(reference)
