"""Slow, independent answers for checking the fast solver: adaptive cubature of
the form factor over each triangle (no edge integrals, no closed forms), on
(m, 3, 3) triangles with (m, 3) receivers, results (m, 3).

Exists for tests and benchmarks only.
"""

import numpy as np

from .dipole import POLE_CLEARANCE, pole_offsets, pole_term
from .form_factor import _check_inputs


def _conical_rule(n):
    """Collapsed (Duffy) Gauss-Legendre product rule on the unit triangle:
    barycentric points (n*n, 3) and weights (n*n,) summing to 1, exact for
    polynomials of total degree 2n - 2 (Stroud 1971, conical product)."""
    x, w = np.polynomial.legendre.leggauss(n)
    x = 0.5 * (x + 1.0)
    w = 0.5 * w
    U, Wu = np.meshgrid(x, x, indexing="ij")
    wu, ww = np.meshgrid(w, w, indexing="ij")
    xi = U.ravel()
    eta = ((1.0 - U) * Wu).ravel()
    weight = (wu * ww * (1.0 - U)).ravel() * 2.0
    bary = np.stack([1.0 - xi - eta, xi, eta], axis=1)
    return bary, weight


_BARY, _WEIGHT = _conical_rule(7)
# Values this small are subnormal-adjacent and carry no relative precision;
# the reference stops refining them (and its users ignore such results).
_UNRESOLVABLE = 1e-280


def _rule(tri, area, d, z, sigma, h_add):
    """The 49-point rule on each triangle: (k,) integrals of the regularised
    kernel, for triangles (k, 3, 3) of the given areas (k,), poles d (k, 3),
    constants (k,). Areas are passed down exactly (a child has a quarter of its
    parent's) because recomputing them from tiny deep triangles loses digits."""
    P = np.einsum("qj,kjc->kqc", _BARY, tri)
    s = np.sqrt(np.sum((P - d[:, None, :]) ** 2, axis=2) + h_add[:, None])
    return area * (pole_term(s, z[:, None], sigma[:, None]) @ _WEIGHT)


def _children(tri):
    """Longest-edge bisection: (k, 3, 3) -> (2k, 3, 3), children of triangle i
    at 2i and 2i + 1. Unlike 4-to-1 splits it does not keep slivers thin."""
    k = tri.shape[0]
    L = np.sum((np.roll(tri, -1, axis=1) - tri) ** 2, axis=2)
    e = np.argmax(L, axis=1)  # the longest edge runs from vertex e to e + 1
    r = np.arange(k)
    a, b, c = tri[r, e], tri[r, (e + 1) % 3], tri[r, (e + 2) % 3]
    mid = 0.5 * (a + b)
    return np.stack([np.stack([a, mid, c], 1), np.stack([mid, b, c], 1)], axis=1).reshape(-1, 3, 3)


def _closest_barycentric(tri, d):
    """Barycentric coordinates (k, 3) of the point of each triangle nearest to
    its pole's projection (Ericson, Real-Time Collision Detection, 5.1.5, by
    cases: inside, else the nearest point of the three edges)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, d - a
    d00 = np.einsum("kc,kc->k", v0, v0)
    d01 = np.einsum("kc,kc->k", v0, v1)
    d11 = np.einsum("kc,kc->k", v1, v1)
    d20 = np.einsum("kc,kc->k", v2, v0)
    d21 = np.einsum("kc,kc->k", v2, v1)
    denom = d00 * d11 - d01**2
    l1 = (d11 * d20 - d01 * d21) / denom
    l2 = (d00 * d21 - d01 * d20) / denom
    lam = np.stack([1.0 - l1 - l2, l1, l2], axis=1)
    inside = np.all(lam >= 0, axis=1)
    best = np.full(tri.shape[0], np.inf)
    out = lam.copy()
    for i in range(3):
        p, q = tri[:, i], tri[:, (i + 1) % 3]
        e = q - p
        tau = np.clip(np.einsum("kc,kc->k", d - p, e) / np.einsum("kc,kc->k", e, e), 0.0, 1.0)
        dist = np.sum((p + tau[:, None] * e - d) ** 2, axis=1)
        better = ~inside & (dist < best)
        best = np.where(better, dist, best)
        edge_lam = np.zeros_like(lam)
        edge_lam[:, i] = 1.0 - tau
        edge_lam[:, (i + 1) % 3] = tau
        out[better] = edge_lam[better]
    return out


def _seed(tri, area, d):
    """Split each triangle at its point nearest the pole into three (some of
    zero area), so that the kernel's peak sits at a vertex, where the rule's
    points approach it, instead of being missed inside a large triangle.
    Returns triangles (3k, 3, 3), areas (3k,), owners (3k,) and the split
    points (k, 3)."""
    lam = _closest_barycentric(tri, d)
    c = np.einsum("kj,kjc->kc", lam, tri)
    sub = np.stack([np.stack([c, tri[:, i], tri[:, (i + 1) % 3]], axis=1) for i in range(3)], axis=1)
    # Sub-triangle i lies opposite vertex i + 2, so its area is that coordinate's share.
    sub_area = area[:, None] * lam[:, [2, 0, 1]]
    owner = np.repeat(np.arange(tri.shape[0]), 3)
    return sub.reshape(-1, 3, 3), sub_area.ravel(), owner, c


def pole_integral_reference(tri, d, z, sigma, rel_tol=1e-10, max_depth=80, block=64, min_depth=4):
    """Adaptive cubature of equation 8 for one pole per triangle.

    Each triangle is first split at its point nearest the pole, then bisected
    until the 49-point rule and the sum over its two children agree to within
    ``rel_tol`` of the children's own sum or of its share (by area) of the
    running estimate of the whole integral (so the total error is at most about
    twice ``rel_tol``), or to rounding level.

    Parameters
    ----------
    tri : (k, 3, 3) float64
        Triangles, mm.
    d : (k, 3) float64
        Pole positions, mm.
    z, sigma : (k,) float64
        Pole depth constant (mm) and decay (1/mm).
    rel_tol : float
        Relative accuracy sought.
    max_depth : int
        Most splits along any path.
    block : int
        Triangles refined together (bounds memory).
    min_depth : int
        Bisections before any triangle may be accepted (a parent and its
        children can agree by chance on a coarse triangle).

    Returns
    -------
    I : (k,) float64
    """
    k = tri.shape[0]
    if k > block:
        return np.concatenate(
            [
                pole_integral_reference(
                    tri[i : i + block],
                    d[i : i + block],
                    z[i : i + block],
                    sigma[i : i + block],
                    rel_tol,
                    max_depth,
                    block,
                    min_depth,
                )
                for i in range(0, k, block)
            ]
        )
    # Pole-centred coordinates keep |x - d| free of cancellation at depth.
    tri = tri - d[:, None, :]
    d = np.zeros_like(d)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    ok = area2 > 0
    n = np.divide(cross, area2[:, None], out=np.zeros_like(cross), where=ok[:, None])
    h = np.abs(np.einsum("kc,kc->k", n, d - tri[:, 0]))
    h_add = np.maximum((POLE_CLEARANCE * z) ** 2 - h**2, 0.0)

    live = np.nonzero(ok)[0]
    cur, area, owner, c = _seed(tri[live], 0.5 * area2[live], d[live])
    owner = live[owner]
    peak = np.zeros((k, 3))
    peak[live] = c
    # A triangle touching the peak is not accepted until it is small next to
    # the pole's distance: farther out, its rule points may all underflow to 0.
    peak_dist = np.sqrt(np.sum(peak**2, axis=1) + h_add)
    keep = area > 0
    cur, area, owner = cur[keep], area[keep], owner[keep]
    q = _rule(cur, area, d[owner], z[owner], sigma[owner], h_add[owner])
    frac = area / (0.5 * area2[owner])
    done = np.zeros(k)
    estimate = np.bincount(owner, weights=q, minlength=k)
    for depth in range(max_depth):
        if owner.size == 0:
            break
        kids = _children(cur)
        kid_owner = np.repeat(owner, 2)
        kid_area = np.repeat(0.5 * area, 2)
        qk = _rule(kids, kid_area, d[kid_owner], z[kid_owner], sigma[kid_owner], h_add[kid_owner])
        q2 = qk.reshape(-1, 2).sum(axis=1)
        # The second bound stops at rounding level, where q and q4 agree to ~1e-12.
        err = np.abs(q2 - q)
        accept = err <= rel_tol * np.maximum(frac * np.abs(estimate[owner]), np.abs(q2))
        accept |= err <= 1e-12 * np.abs(q2)
        accept &= depth >= min_depth
        touches = np.any(np.all(cur == peak[owner, None, :], axis=2), axis=1)
        size = np.sqrt(np.max(np.sum((np.roll(cur, -1, axis=1) - cur) ** 2, axis=2), axis=1))
        accept &= ~touches | (size <= 0.5 * peak_dist[owner])
        accept |= np.abs(q2) < _UNRESOLVABLE
        done += np.bincount(owner[accept], weights=q2[accept], minlength=k)
        refine = np.repeat(~accept, 2)
        owner, cur, q, area = kid_owner[refine], kids[refine], qk[refine], kid_area[refine]
        frac = np.repeat(frac[~accept] / 2.0, 2)
        estimate = done + np.bincount(owner, weights=q, minlength=k)
    return done + np.bincount(owner, weights=q, minlength=k)


def form_factor_reference(triangles, points, normals, material, mm_per_unit=1.0, rel_tol=1e-10):
    """Converged form factors by adaptive cubature (see ``pole_integral_reference``).

    Same parameters and result as ``form_factor.form_factor``; orders of
    magnitude slower.
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    m = triangles.shape[0]
    offset, z, sigma = pole_offsets(material)
    tri = np.repeat(triangles, 6, axis=0)
    d = (points[:, None, :] + offset[None, :, None] * normals[:, None, :]).reshape(-1, 3)
    I = pole_integral_reference(tri, d, np.tile(z, m), np.tile(sigma, m), rel_tol).reshape(m, 6)
    return material.alpha_prime / (4.0 * np.pi) * (I[:, :3] + I[:, 3:])


def _check_irradiance(irradiance, n_faces):
    E = np.asarray(irradiance, dtype=np.float64)
    if E.shape != (n_faces, 3):
        raise ValueError(f"irradiance must have shape ({n_faces}, 3), one RGB value per face, got {E.shape}")
    if not np.all(np.isfinite(E)):
        raise ValueError("irradiance contains NaN or infinite values")
    return E


def brute_force_radiosity(
    vertices, faces, irradiance, material, mm_per_unit=1.0, receivers=None, tolerance=1e-6, block=64
):
    """Radiosity by the full sum ``B_i = sum_k E_k F(A_k, x_i)`` (equation 6)
    over every pair of faces, with the semi-analytic form factor: O(F^2), the
    answer the hierarchical solver approximates.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    irradiance : (F, 3) float
        E per face.
    material : Material
    mm_per_unit : float
    receivers : (R,) int, optional
        Faces to compute B at (all by default).
    tolerance : float
        Form-factor tolerance.
    block : int
        Receivers per batch (bounds memory at F pairs each).

    Returns
    -------
    B : (R, 3) float64
        At each receiver face's centroid, along its normal. Degenerate faces
        emit nothing and receive the average of their neighbours.
    """
    from .form_factor import form_factor
    from .mesh import check_mesh, face_geometry, neighbour_average

    vertices, faces = check_mesh(vertices, faces)
    E = _check_irradiance(irradiance, len(faces))
    area, centroid, normal, degenerate = face_geometry(vertices, faces)
    tri = vertices[faces]
    receivers = np.arange(len(faces)) if receivers is None else np.asarray(receivers, dtype=np.int64)
    # Degenerate receivers take their neighbours' average: compute those too.
    bad = receivers[degenerate[receivers]]
    touching = np.isin(faces, faces[bad]).any(axis=1) & ~degenerate
    wanted = np.union1d(receivers[~degenerate[receivers]], np.flatnonzero(touching))
    live = np.flatnonzero(~degenerate)
    B = np.zeros((len(faces), 3))
    for lo in range(0, len(wanted), block):
        r = wanted[lo : lo + block]
        rr = np.repeat(r, live.size)
        ee = np.tile(live, r.size)
        F = form_factor(tri[ee], centroid[rr], normal[rr], material, mm_per_unit, tolerance)
        B[r] = (F * E[ee]).reshape(r.size, live.size, 3).sum(axis=1)
    if bad.size:
        donors = np.zeros(len(faces))
        donors[wanted] = area[wanted]
        B[bad] = neighbour_average(faces, len(vertices), B, donors, bad)
    return B[receivers]
