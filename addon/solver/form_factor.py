"""Point-to-triangle form factors ``F(A, x_o) = integral over A of R_d``
(equation 7) for m (triangle, receiver) pairs at once: triangles (m, 3, 3),
receivers (m, 3) with unit normals (m, 3), results (m, 3) per RGB channel.

``form_factor`` is the semi-analytic method of section 4: for each of the six
poles (real and virtual, per channel) the radial integral is done in closed
form about the pole's projection ``d'`` and what remains is a sum of smooth
integrals along the triangle's edges, computed by Gauss-Legendre quadrature on
segments chosen by an a-priori error criterion. ``form_factor_point``,
``form_factor_monte_carlo`` and ``form_factor_midpoint`` (the paper's own
leading-order rule) are the estimates it is compared with.

Derivation (per pole, method notes section 4, notation of Table 2). With
``G(q) = (exp(-sigma h)/h - exp(-sigma s)/s) / q`` for ``q = R^2 + t^2``,
``s = sqrt(h^2 + q)``, equations 10-13 combine into

    I = sum over edges of  z R * integral_{t1}^{t2} G(R^2 + t^2) dt.

The ``I1`` terms ``(z/h) e^{-sigma h} dtheta`` are absorbed: no angle, no
inside test, no ``atan2`` branch. ``G`` is analytic at ``q = 0``; its only
singularity is at ``t = +-iS``, so after ``t = S sinh(v)`` the integrand

    z R e^{-sigma h}/h * [1 + h (1 - e^{-sigma delta})/delta] / (2h + delta),
    delta = s - h = R^2/(S + h) + 2 S sinh^2(v/2)

is analytic in the strip ``|Im v| < arccos(-h/S)`` (at least pi/2) whatever
the geometry ("G form"). It is free of cancellation when ``d'`` lies inside
or near the triangle. When ``d'`` is well outside, the constant part of the
edge terms cancels between near and far edges, so there the untransformed form
``I = -z sum_e sign(R) integral e^{-sigma s}/(s cosh u) du`` with
``t = |R| sinh(u)`` is used ("outside form"; analytic for ``|Im u| < pi/2``).
Triangles far from the pole compared with their size use a 7-point cubature
rule, and degenerate ones a point sample (their area is zero or nearly so).

Where the kernel's decay across the triangle is mild (``u = sigma s_far``
at most ``_SERIES_MAX_U``, ``s_far`` the pole's distance to the farthest
vertex), the pole is integrated in closed form instead ("series form", the
common case of near links, two to three times faster for marble): with
``(1 + x) e^{-x} = sum_n a_n x^n``, ``a_n = (-1)^n (1 - n) / n!``,

    I = z sum_n a_n sigma^n I_{n-3},   I_m = integral over A of s^m dA,

and each ``I_m`` is exact. ``I_{-3} = Omega / h``, the solid angle by Van
Oosterom and Strackee's formula (one ``atan2``). For ``m >= -1``, the same
edge decomposition (``r dr = s ds``) gives ``I_m = P_m / (m + 2)`` with
``P_m = D_m + h^2 P_{m-2}``, ``P_{-3} = -Omega / h``, ``P_{-2} = 0``, and
``D_m = sum over edges of R (Q_m(t2) - Q_m(t1))`` for ``Q_m = integral of
S^m dt``, ``S^2 = R^2 + h^2 + t^2``: ``Q_{-1} = asinh(t / a)``, ``Q_0 = t``,
``Q_m = (t S^m + m a^2 Q_{m-2}) / (m + 1)``, ``a^2 = R^2 + h^2``. The series
stops at the first ``N`` whose tail bound (twice its next term, times
``area h / (s_far^3 Omega)``, the part of ``I_{-3}`` that ``s_far`` bounds)
is below the tolerance times the smallest kernel factor ``(1 + u) e^{-u}``.
"""

import numpy as np

from . import compiled
from .cubature import GL_ORDERS, TRIANGLE_BARY, TRIANGLE_W
from .dipole import POLE_CLEARANCE, R_d_inverse, pole_offsets, pole_term

DEFAULT_TOLERANCE = 1e-5
"""Target relative error of each form factor (of the quadrature, before
rounding); the benchmark shows the errors reached."""

_ORDER_ARRAY = np.array(GL_ORDERS)
# Fraction of the strip of analyticity the error model relies on.
_STRIP_MARGIN = 0.75
# Orders of the broadcast path that most poles take (see _edge_integrals):
# two groups keep the regrouping cheap (measured faster than five).
_FAST_ORDERS = (4, 8)
_GL = {p: np.polynomial.legendre.leggauss(p) for p in GL_ORDERS}

# Exponential decay beyond which a contribution is dropped (or, in the G form,
# replaced by its exact exponential-free limit): e^{-40} ~ 4e-18.
_DECAY_CUTOFF = 40.0
# Growth of exp(-sigma s) off the real axis that the error model tolerates:
# it bounds the strip of analyticity used to plan segments (see _narrow_strip).
_GROWTH = 1.0
# Triangles whose doubled area is below this times the squared longest edge
# have no usable normal: they are point-sampled (their area is ~0 anyway).
_DEGENERATE = 1e-12
# The series form's reach: the largest decay across the triangle, and the
# most terms (beyond, the edge quadrature).
_SERIES_MAX_U = 8.0
_SERIES_MAX_TERMS = 30
# Chunk of pairs handled at once: bounds temporaries to a few MB and lets the
# threads share work (numpy releases the GIL inside each ufunc).
_CHUNK = 8192


def _check_inputs(triangles, points, normals, mm_per_unit):
    triangles = np.asarray(triangles)
    points = np.asarray(points)
    normals = np.asarray(normals)
    if triangles.ndim != 3 or triangles.shape[1:] != (3, 3):
        raise ValueError(f"triangles must have shape (m, 3, 3), got {triangles.shape}")
    m = triangles.shape[0]
    if points.shape != (m, 3):
        raise ValueError(f"points must have shape ({m}, 3) to match triangles {triangles.shape}, got {points.shape}")
    if normals.shape != (m, 3):
        raise ValueError(f"normals must have shape ({m}, 3) to match triangles {triangles.shape}, got {normals.shape}")
    mm_per_unit = float(mm_per_unit)
    if not np.isfinite(mm_per_unit) or mm_per_unit <= 0:
        raise ValueError(f"mm_per_unit must be a positive number of millimetres, got {mm_per_unit}")
    for name, arr in (("triangles", triangles), ("points", points), ("normals", normals)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or infinite values")
    triangles = triangles.astype(np.float64) * mm_per_unit
    points = points.astype(np.float64) * mm_per_unit
    normals = normals.astype(np.float64)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    if np.any(np.abs(length - 1.0) > 1e-3):
        raise ValueError("normals must be unit vectors (within 1e-3)")
    return triangles, points, normals / length, mm_per_unit


def form_factor(triangles, points, normals, material, mm_per_unit=1.0, tolerance=DEFAULT_TOLERANCE):
    """Semi-analytic form factor of each triangle seen from its receiver.

    Parameters
    ----------
    triangles : (m, 3, 3) float
        Emitter triangles, mesh units; winding does not matter.
    points : (m, 3) float
        Receiver points ``x_o``, mesh units.
    normals : (m, 3) float
        Unit receiver normals ``N_o`` (outward); the dipole sits along them.
    material : Material
    mm_per_unit : float
        Millimetres per mesh unit.
    tolerance : float
        Target relative error of the edge quadrature; smaller is slower.

    Returns
    -------
    F : (m, 3) float64
        ``integral over the triangle of R_d`` per channel (dimensionless),
        finite and non-negative; zero for zero-area triangles.

    Notes
    -----
    Poles closer than ``POLE_CLEARANCE * z`` to an emitter's plane are moved to
    that clearance (see ``dipole.POLE_CLEARANCE``).
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    tolerance = float(tolerance)
    if not (0 < tolerance < 1):
        raise ValueError(f"tolerance must be in (0, 1), got {tolerance}")
    m = triangles.shape[0]
    if compiled.ENABLED:
        every, out = np.arange(m), np.empty((3, m))

        def part(lo, hi):
            pairs = every[lo:hi]
            compiled_form_factor(triangles, pairs, points, pairs, normals, material, tolerance, out[:, lo:hi])

        compiled.parallel_map(part, m, compiled.CHUNK // 8)
        return out.T
    F = np.zeros((m, 3))
    offset, z, sigma_tr = pole_offsets(material)
    scale = material.alpha_prime / (4.0 * np.pi)

    def run(lo, hi):
        I = _pole_integrals(triangles[lo:hi], points[lo:hi], normals[lo:hi], offset, z, sigma_tr, tolerance)
        F[lo:hi] = scale * (I[:, :3] + I[:, 3:])

    compiled.parallel_map(run, m, _CHUNK)
    return F


def compiled_form_factor(triangles, tri_index, points, point_index, normals, material, tolerance, out):
    """``form_factor`` by ``compiled.form_factor`` into ``out`` (3, k), for
    the triangles ``triangles[tri_index]`` (mm) seen from ``points[point_index]``
    (mm) and normals ``normals[point_index]``, inputs checked by the caller."""
    offset, z, sigma = pole_offsets(material)
    return compiled.form_factor(
        triangles, tri_index, points, point_index, normals, offset, z, sigma, material.alpha_prime / (4.0 * np.pi),
        float(tolerance), POLE_CLEARANCE, _DEGENERATE, _DECAY_CUTOFF, _GROWTH, _STRIP_MARGIN, _SERIES_MAX_U,
        _SERIES_MAX_TERMS, out,
    )  # fmt: skip


def compiled_form_factor_samples(triangles, tri_index, points, point_index, normals, material, side, out):
    """``form_factor_samples`` by ``compiled.sampled_form_factor`` into
    ``out`` (3, k), as ``compiled_form_factor``; ``side`` (k,) from
    ``sample_sides``."""
    offset, z, sigma = pole_offsets(material)
    return compiled.sampled_form_factor(
        triangles, tri_index, points, point_index, normals, side, offset, z, sigma,
        material.alpha_prime / (4.0 * np.pi), POLE_CLEARANCE, out,
    )  # fmt: skip


def _pole_integrals(tri, x, N, offset, z, sigma, tol):
    """Equation 8 for P poles per pair (six in ``form_factor``): (m, P) values
    of ``integral over A of z (1 + sigma s) e^{-sigma s} / s^3 dA``.

    tri (m, 3, 3), x (m, 3), N (m, 3) in mm; offset, z, sigma (P,).

    Arrays are edge-major, (3, ...) with edges or coordinates first, so that
    per-edge work is on contiguous rows (measured 1.5x faster than (..., 3)).
    """
    m, P = tri.shape[0], offset.shape[0]
    V = np.ascontiguousarray(tri.transpose(1, 2, 0))  # (vertex, coordinate, pair)
    xc = np.ascontiguousarray(x.T)
    Nc = np.ascontiguousarray(N.T)
    E = np.roll(V, -1, axis=0) - V  # edge k runs from vertex k to k+1
    L = np.sqrt(_dot(E, E))  # (3, m)
    nrm = _cross(V[1] - V[0], V[2] - V[0])
    area2 = np.sqrt(_dot(nrm, nrm))
    L_max = np.maximum(np.maximum(L[0], L[1]), L[2])
    degenerate = (area2 <= _DEGENERATE * L_max**2) | (L_max == 0)
    n = nrm / np.where(degenerate, 1.0, area2)
    u = E / np.where(L > 0, L, 1.0)[:, None, :]
    m_in = _cross(n[None], u)  # in-plane edge normals, towards the interior

    # Geometry of pole d = x + c N is affine in the offset c (Table 2 symbols):
    # R = m_in.(d - p1), t1 = u.(p1 - d), signed height = n.(d - p0).
    w1 = V - xc[None]
    R0, RN = -_dot(m_in, w1), _dot(m_in, Nc[None])
    T0, TN = _dot(u, w1), -_dot(u, Nc[None])
    H0, HN = -_dot(n, w1[0]), _dot(n, Nc)
    K = m * P
    R = (R0[..., None] + RN[..., None] * offset).reshape(3, K)  # pole k = pair * P + p
    t1 = (T0[..., None] + TN[..., None] * offset).reshape(3, K)
    t2 = t1 + np.repeat(L, P, axis=1)
    zz = np.tile(z, m)
    sg = np.tile(sigma, m)
    h = np.maximum(np.abs(H0[:, None] + HN[:, None] * offset).ravel(), POLE_CLEARANCE * zz)
    diam = np.repeat(L_max, P)
    area = np.repeat(0.5 * area2, P)

    # Distance from d' to the triangle: zero inside, else to the nearest edge.
    inside = (R[0] >= 0) & (R[1] >= 0) & (R[2] >= 0)
    t_near = np.minimum(np.maximum(t1, 0.0), t2)
    d2 = R * R + t_near * t_near
    rho2 = np.where(inside, 0.0, np.minimum(np.minimum(d2[0], d2[1]), d2[2]))
    s_near = np.sqrt(rho2 + h * h)
    eta = diam / s_near  # size of the triangle seen from the pole

    deg = np.repeat(degenerate, P)
    # Far: a smooth integrand over the triangle. The 7-point rule's error was
    # measured below 0.1 (eta/2)^6 (docs/benchmarks.md); the exponential's
    # variation across the triangle counts like eta.
    far = ~deg & (0.1 * (0.5 * (eta + sg * diam)) ** 6 <= tol)
    # Edge terms cancel when d' is outside: their sum is smaller than their
    # sizes by about 2 min(pi, diam/rho) s_near^2 / area, so the quadrature
    # must be that much more accurate there.
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = 2.0 * np.minimum(np.pi, diam / np.sqrt(rho2)) * s_near**2 / np.where(deg, 1.0, area)
    tol_e = tol / np.where(inside | deg, 1.0, 1.0 + spread)
    I = np.zeros(K)
    # Series form where the decay across the triangle is mild and its terms few.
    s_far = np.sqrt(np.max(R * R + t1 * t1, axis=0) + h * h)
    series = ~deg & ~far & (sg * s_far <= _SERIES_MAX_U)
    k = np.flatnonzero(series)
    if k.size:
        I[k], ok = _series_form(R[:, k], t1[:, k], t2[:, k] - t1[:, k], h[k], zz[k], sg[k], area[k], s_far[k], tol)
        series[k[~ok]] = False
    # G form where d' is inside or within a pole height of the triangle and
    # the constant e^{-sigma h}/h it subtracts is not much larger than the result.
    g_form = ~deg & ~far & ~series & (inside | ((rho2 <= h * h) & (sg * (s_near - h) <= 3.0)))
    outside = ~deg & ~far & ~series & ~g_form

    k = np.flatnonzero(deg)
    if k.size:
        r, p = k // P, k % P
        I[k] = _point_sample(tri[r], x[r] + offset[p, None] * N[r], z[p], sigma[p])
    far = far.reshape(m, P)
    pairs = np.flatnonzero(far.any(axis=1))
    if pairs.size:
        Ic = _cubature(
            w1[:, :, pairs],
            n[:, pairs],
            0.5 * area2[pairs],
            Nc[:, pairs],
            H0[pairs],
            HN[pairs],
            h.reshape(m, P)[pairs],
            offset,
            z,
            sigma,
        )
        I.reshape(m, P)[pairs] = np.where(far[pairs], Ic, I.reshape(m, P)[pairs])
    k = np.flatnonzero(g_form)
    if k.size:
        I[k] = _g_form(R[:, k], t1[:, k], t2[:, k], h[k], zz[k], sg[k], diam[k], tol_e[k])
    k = np.flatnonzero(outside)
    if k.size:
        I[k] = _outside_form(R[:, k], t1[:, k], t2[:, k], h[k], zz[k], sg[k], s_near[k], diam[k], tol_e[k])
    return I.reshape(m, P)


def _dot(a, b):
    """Dot product over the coordinate axis of coordinate-major arrays
    (..., 3, n) -> (..., n)."""
    return a[..., 0, :] * b[..., 0, :] + a[..., 1, :] * b[..., 1, :] + a[..., 2, :] * b[..., 2, :]


def _cross(a, b):
    """Cross product of broadcastable coordinate-major arrays (..., 3, n)."""
    a0, a1, a2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    b0, b1, b2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-2)


def _point_sample(tri, d, z, sigma):
    """Area times the kernel at the centroid, for (near-)degenerate triangles
    (k, 3, 3) and poles d (k, 3)."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    s = np.maximum(np.linalg.norm(tri.mean(axis=1) - d, axis=1), POLE_CLEARANCE * z)
    return area * pole_term(s, z, sigma)


def _cubature(w, n, area, N, H0, HN, h, offset, z, sigma):
    """7-point cubature of the (clearance-regularised) kernel for all P poles
    of k pairs: vertices minus receiver w (3, 3, k), triangle normals n (3, k),
    areas (k,), receiver normals N (3, k), signed pole height ``H0 + c HN``
    (k,), clamped heights h (k, P). Returns (k, P).

    For pole ``d = x + c N`` and cubature point ``q``,
    ``|q - d|^2 = |q - x|^2 - 2 c (q - x).N + c^2``: the points are shared
    by the six poles of a pair.
    """
    Q = np.tensordot(TRIANGLE_BARY, w, axes=(1, 0))  # cubature points minus x, (7, 3, k)
    qq = _dot(Q, Q)[..., None]  # (7, k, 1)
    qN = _dot(Q, N[None])[..., None]
    h_true = H0[:, None] + HN[:, None] * offset
    s2 = qq - 2.0 * offset * qN + offset**2 + (h * h - h_true * h_true)
    values = pole_term(np.sqrt(s2), z, sigma)  # (7, k, P)
    return area[:, None] * _weighted_sum(TRIANGLE_W, values)


def _weighted_sum(w, values):
    """``sum_i w[i] values[i]`` over the leading axis (faster than tensordot
    on these shapes, which copies)."""
    acc = w[0] * values[0]
    for i in range(1, len(w)):
        acc += w[i] * values[i]
    return acc


def _order_needed(length, beta, tol):
    """Gauss-Legendre points one segment of ``length`` needs.

    A p-point rule on a segment of length l whose integrand is analytic in the
    strip |Im| < beta errs by about rho^{-2p}, rho = b + sqrt(b^2 + 1),
    b = 2 beta / l (the Bernstein ellipse through the strip's edge). The
    integrands have poles on the strip's edge, so only ``_STRIP_MARGIN`` of
    it is used: the bound needs the integrand bounded on the ellipse.
    """
    with np.errstate(divide="ignore"):
        b = 2.0 * _STRIP_MARGIN * beta / length
    return np.log(1.0 / tol) / (2.0 * np.log(b + np.sqrt(b * b + 1.0)))


def _b_for(order, tol):
    """The b = 2 beta / l at which ``order`` points reach ``tol`` (inverse of
    ``_order_needed``)."""
    rho = np.exp(np.log(1.0 / tol) / (2.0 * order))
    return 0.5 * (rho - 1.0 / rho)


def _plan(length, beta, tol):
    """Gauss-Legendre order and segment count per range: one segment of the
    lowest order that suffices (``_order_needed``), else segments of the
    highest order. Returns order (k,) int and n_seg (k,) int."""
    slot = np.searchsorted(_ORDER_ARRAY, _order_needed(length, beta, tol))
    order = _ORDER_ARRAY[np.minimum(slot, len(GL_ORDERS) - 1)]
    b_max = _b_for(GL_ORDERS[-1], tol)
    n_seg = np.where(slot < len(GL_ORDERS), 1, np.ceil(length * b_max / (2.0 * _STRIP_MARGIN * beta)))
    return order, n_seg.astype(np.int64)


def _integrate(lo, hi, beta, tol, integrand, params):
    """Composite Gauss-Legendre integral of ``integrand(x, *params)`` over the
    ranges [lo, hi] (k,), with segments planned for strip half-width ``beta``
    (``_plan``). ``params`` are (k,) arrays. Returns (k,)."""
    k = lo.shape[0]
    length = hi - lo
    order, n_seg = _plan(length, beta, tol)
    total = np.zeros(k)
    for p in GL_ORDERS:
        sel = np.flatnonzero(order == p)
        if sel.size == 0:
            continue
        counts = n_seg[sel]
        owner = np.repeat(sel, counts)  # range of each segment
        j = np.arange(owner.size) - np.repeat(np.cumsum(counts) - counts, counts)
        seg_len = length[owner] / n_seg[owner]
        mid = lo[owner] + (j + 0.5) * seg_len
        nodes, weights = _GL[p]
        xq = nodes[:, None] * (0.5 * seg_len) + mid
        vals = integrand(xq, *(q[owner] for q in params))
        total += np.bincount(owner, weights=_weighted_sum(weights, vals) * (0.5 * seg_len), minlength=k)
    return total


def _edge_integrals(lo, hi, beta, tol, expo, c, cut, integrand, params):
    """Integrals of ``integrand`` over the edge ranges [lo, hi] (3, k) of k
    poles, with strips ``beta`` (3, k) and per-pole ``tol`` (k,).

    Poles whose three edges each need at most ``_FAST_ORDERS[-1]`` points on a
    single range take one broadcast evaluation at the smallest of
    ``_FAST_ORDERS`` that their neediest edge allows; the rest go through
    ``_edge_ranges`` and ``_integrate``. ``expo``
    (k,) marks poles whose exponential factor may narrow the strip or cross
    the cutoff; their ``c``, ``cut`` (3, k) are read. ``params`` are (3, k)
    or (k,) arrays.

    Returns the integrals (3, k) and the cut-off parts (flat edge index, lo,
    hi) of ``expo`` poles, or None.
    """
    k = lo.shape[1]
    length = hi - lo
    strip = beta
    e = np.flatnonzero(expo)
    if e.size:
        # Only where c > 1/2 can the exponential narrow the strip below pi/3.
        e = e[np.any(c[:, e] > 0.5, axis=0)]
    if e.size:
        strip = beta.copy()
        strip[:, e] = np.minimum(beta[:, e], _narrow_strip(c[:, e], lo[:, e], hi[:, e]))
    # Order p suffices on one segment where length * b_p <= 2 margin beta
    # (the inverse of _order_needed, without its logarithms).
    with np.errstate(divide="ignore"):
        reach = (2.0 * _STRIP_MARGIN) * strip / length  # inf for empty ranges
    worst = np.minimum(np.minimum(reach[0], reach[1]), reach[2])
    b_small, b_big = _b_for(_FAST_ORDERS[0], tol), _b_for(_FAST_ORDERS[1], tol)
    order = np.where(worst >= b_small, _FAST_ORDERS[0], np.where(worst >= b_big, _FAST_ORDERS[1], 0))
    x = np.flatnonzero(expo)
    if x.size:
        crosses = (np.maximum(-lo[:, x], hi[:, x]) > cut[:, x]).any(axis=0)
        order[x[crosses]] = 0
    out = np.zeros(lo.shape)
    for p in _FAST_ORDERS:
        sel = order == p
        if not sel.any():
            continue
        nodes, weights = _GL[p]
        every = sel.all()
        f = slice(None) if every else np.flatnonzero(sel)
        half = 0.5 * length[:, f]
        xq = nodes[:, None, None] * half + (lo[:, f] + half)  # (p, 3, kf)
        vals = integrand(xq, *(q if every else q[..., f] for q in params))
        out[:, f] = _weighted_sum(weights, vals) * half
    slow = np.flatnonzero(order == 0)
    if slow.size == 0:
        return out, None
    ex = (np.arange(3)[:, None] * k + slow).ravel()  # flat (edge-major) indices
    (q_lo, q_hi, q_strip, owner), tails = _edge_ranges(
        lo.ravel()[ex], hi.ravel()[ex], beta.ravel()[ex], c.ravel()[ex], cut.ravel()[ex], np.tile(expo[slow], 3)
    )
    flat = [np.broadcast_to(q, lo.shape).ravel()[ex][owner] for q in params]
    vals = _integrate(q_lo, q_hi, q_strip, np.tile(tol[slow], 3)[owner], integrand, flat)
    out.ravel()[ex] += np.bincount(owner, weights=vals, minlength=ex.size)
    if tails is not None:
        tails = (ex[tails[0]], tails[1], tails[2])
    return out, tails


def _edge_ranges(lo, hi, beta, c, cut, expo):
    """Quadrature ranges for edges (n,) with variable range [lo, hi] whose
    origin is the pole's foot.

    Edges not flagged ``expo`` are one range with strip ``beta``. Flagged
    edges are split into zones where the exponential factor narrows the strip
    (``_narrow_strip``, with its constant ``c``): |x| <= x_n, where it is
    narrowest, and x_n <= |x| <= cut, where it is at least pi/3; |x| > cut,
    beyond the decay cutoff, is returned apart (not integrated).

    Returns ranges (lo, hi, strip, owner) and the cut-off parts as (owner,
    lo, hi) for the flagged edges.
    """
    plain = np.flatnonzero(~expo & (hi > lo))
    e = np.flatnonzero(expo)
    if e.size == 0:
        return (lo[plain], hi[plain], beta[plain], plain), None
    lo_e, hi_e, c_e, cut_e, beta_e = lo[e], hi[e], c[e], cut[e], beta[e]
    x_n = np.minimum(np.arccosh(np.maximum(2.0 * c_e, 1.0)), cut_e)
    bounds = [(-cut_e, -x_n), (-x_n, x_n), (x_n, cut_e)]
    parts_lo = [np.maximum(lo_e, a) for a, _ in bounds]
    parts_hi = [np.minimum(hi_e, b) for _, b in bounds]
    strips = [np.minimum(beta_e, _narrow_strip(c_e, a, b)) for a, b in zip(parts_lo, parts_hi, strict=True)]
    q_lo = np.concatenate([lo[plain], *parts_lo])
    q_hi = np.concatenate([hi[plain], *parts_hi])
    strip = np.concatenate([beta[plain], *strips])
    owner = np.concatenate([plain, e, e, e])
    keep = q_hi > q_lo
    tails = (
        np.concatenate([e, e]),
        np.concatenate([lo_e, np.maximum(lo_e, cut_e)]),
        np.concatenate([np.minimum(hi_e, -cut_e), hi_e]),
    )
    return (q_lo[keep], q_hi[keep], strip[keep], owner[keep]), tails


def _narrow_strip(c, lo, hi):
    """Strip allowed by the exponential factor on the range [lo, hi].

    On ``x + iy`` the factor ``exp(-sigma S cosh(v))`` grows by
    ``exp(sigma S cosh(x) (1 - cos y))`` over its real-axis value; keeping
    ``Re(sigma (S cosh v - h))`` above ``-_GROWTH`` gives
    ``cos y >= c / cosh x`` with ``c = (h - _GROWTH/sigma) / S`` (G form; the
    outside form is alike). The narrowest point is the one nearest the origin;
    beyond ``|x| = arccosh(2c)`` the strip is at least pi/3.
    """
    x0 = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return np.arccos(np.clip(c / np.cosh(x0), 0.0, 1.0))


def _g_integrand(v, S, h, sigma, q0):
    """[1 + h (1 - e^{-sigma delta})/delta] / (2h + delta), delta = s - h."""
    sh = np.exp(0.5 * v)
    sh -= 1.0 / sh
    sh *= sh
    sh *= 0.5 * S
    delta = sh
    delta += q0
    f = -sigma * delta
    np.expm1(f, out=f)
    f *= h
    f /= delta
    np.subtract(1.0, f, out=f)
    delta += 2.0 * h
    f /= delta
    return f


def _series_terms(u, weight, tol):
    """Terms N (k,) the series form needs for decay ``u`` (k,) and tail
    weight ``weight`` (k,) (module docstring), ``_SERIES_MAX_TERMS + 1``
    where more would be needed. The terms fall at least twofold from
    ``n >= 2u`` on, so the tail is at most twice its first term."""
    N = np.full(u.shape, _SERIES_MAX_TERMS + 1)
    bound = tol * (1.0 + u) * np.exp(-u) / np.maximum(weight, 1e-300)
    term = u * u / 2.0  # |a_n| u^n at n = 2
    for n in range(3, _SERIES_MAX_TERMS + 2):
        term = term * u * (n - 1) / (n * (n - 2))
        met = (N > _SERIES_MAX_TERMS) & (n >= 2.0 * u) & (2.0 * term <= bound)
        N[met] = n - 1
    return N


def _series_form(R, t1, L, h, z, sigma, area, s_far, tol):
    """Poles where the kernel's decay across the triangle is mild: the
    series form (module docstring). R, t1, L (edge lengths) (3, k) per edge;
    h, z, sigma, area, s_far (k,). Returns the integrals (k,) and whether
    the series met ``tol`` within ``_SERIES_MAX_TERMS`` terms (k,) bool
    (where not, the values are not to be used)."""
    h2 = h * h
    S = np.sqrt(R * R + t1 * t1 + h2)  # pole to each edge's first vertex
    S_end = np.roll(S, -1, axis=0)
    dots = 0.5 * (S * S + S_end * S_end - L * L)  # a_k . a_{k+1}
    omega = 2.0 * np.arctan2(2.0 * area * h, S[0] * S[1] * S[2] + dots[0] * S[2] + dots[1] * S[0] + dots[2] * S[1])
    N = _series_terms(sigma * s_far, area * h / (s_far**3 * np.maximum(omega, 1e-300)), tol)
    ok = N <= _SERIES_MAX_TERMS
    out = np.zeros(h.shape)
    if not ok.any():
        return out, ok
    if not ok.all():
        R, t1, L, S, S_end, h, h2, z, sigma, omega, N = (
            a[..., ok] for a in (R, t1, L, S, S_end, h, h2, z, sigma, omega, N)
        )
    M = int(N.max()) - 3
    t2 = t1 + L
    a2 = R * R + h2
    # asinh(t2 / a) - asinh(t1 / a) as the log of a ratio, free of cancellation for t < 0.
    w1 = np.where(t1 >= 0, t1 + S, a2 / (S - np.minimum(t1, 0.0)))
    w2 = np.where(t2 >= 0, t2 + S_end, a2 / (S_end - np.minimum(t2, 0.0)))
    q = [np.log(w2 / w1), L]  # Q_{-1}, Q_0 differences per edge
    D = [np.sum(R * q[0], axis=0), np.sum(R * L, axis=0)]  # D_{-1}, D_0
    power1, power2 = [1.0 / S, np.ones_like(S)], [1.0 / S_end, np.ones_like(S)]
    for m in range(1, M + 1):
        j = m % 2 == 0
        power1[j] = power1[j] * S * S
        power2[j] = power2[j] * S_end * S_end
        q[j] = (t2 * power2[j] - t1 * power1[j] + m * a2 * q[j]) / (m + 1)
        D.append(np.sum(R * q[j], axis=0))
    total = omega / h
    P = [-omega / h, np.zeros_like(h)]  # P_{-3}, P_{-2}: the odd and even chains
    coef = np.ones_like(sigma)  # sigma^n / n!
    for n in range(1, M + 4):
        coef = coef * sigma / n
        if n < 2:
            continue
        m = n - 3
        P[m % 2 == 0] = D[m + 1] + h2 * P[m % 2 == 0]
        term = (1 - n) * coef * P[m % 2 == 0] / (m + 2)
        total = total + np.where(n <= N, term if n % 2 == 0 else -term, 0.0)
    out[ok] = z * total
    return out, ok


def _g_form(R, t1, t2, h, z, sigma, diam, tol):
    """Poles whose projection is inside or near the triangle.

    R, t1, t2 (3, k) per edge; h, z, sigma, diam, tol (k,). Returns (k,).

    Beyond the decay cutoff (``sigma delta > 40``) the integrand is ``s/q``
    to within e^{-40}, whose integral ``R int s/q dv = atan(t/R)`` is exact.
    """
    S = np.sqrt(R * R + h * h)
    q0 = R * R / (S + h)
    live = q0 > 0  # R = 0: the edge line passes through d', zero angle
    q0 = np.where(live, q0, h)  # any positive value: the range is empty
    v1 = np.arcsinh(t1 / S)
    v2 = np.where(live, np.arcsinh(t2 / S), v1)
    beta = np.arccos(-h / S)
    # The exponential shapes the integrand where sigma h > _GROWTH or where
    # the triangle reaches beyond the decay cutoff.
    expo = (sigma * h > _GROWTH) | (sigma * (diam + h) > _DECAY_CUTOFF)
    c = np.zeros(R.shape)
    cut = np.full(R.shape, np.inf)
    e = np.flatnonzero(expo)
    if e.size:
        he, se = h[e], sigma[e]
        c[:, e] = (he - _GROWTH / se) / S[:, e]
        cut[:, e] = np.arccosh(np.maximum((he + _DECAY_CUTOFF / se) / S[:, e], 1.0))
    edge, tails = _edge_integrals(v1, v2, beta, tol, expo, c, cut, _g_integrand, (S, h, sigma, q0))
    edge *= R
    if tails is not None:
        # Cut-off parts: R int s/q dv = atan(t_b / R) - atan(t_a / R), t = S sinh(v).
        o, a, b = tails
        Ro, So = R.ravel()[o], S.ravel()[o]
        with np.errstate(divide="ignore", invalid="ignore"):
            part = np.where(b > a, np.arctan(So * np.sinh(b) / Ro) - np.arctan(So * np.sinh(a) / Ro), 0.0)
        edge += np.bincount(o, weights=part, minlength=edge.size).reshape(edge.shape)
    return z * np.exp(-sigma * h) / h * (edge[0] + edge[1] + edge[2])


def _outside_integrand(u, a, h2, sigma, s_near):
    """e^{-sigma (s - s_near)} / (s cosh u), s^2 = h^2 + a^2 cosh^2 u."""
    # In place: the quadrature nodes are the bulk of the form factor's work.
    ch = np.exp(u)
    ch += 1.0 / ch
    ch *= 0.5
    s = a * ch
    s *= s
    s += h2
    np.sqrt(s, out=s)
    f = s - s_near
    f *= -sigma
    np.exp(f, out=f)
    s *= ch
    f /= s
    return f


def _outside_form(R, t1, t2, h, z, sigma, s_near, diam, tol):
    """Poles whose projection is well outside the triangle.

    R, t1, t2 (3, k) per edge; h, z, sigma, s_near, diam, tol (k,). Returns (k,).
    """
    a = np.abs(R)
    live = a > 0  # R = 0: zero angle, no contribution
    a = np.where(live, a, 1.0)
    u1 = np.arcsinh(t1 / a)
    u2 = np.where(live, np.arcsinh(t2 / a), u1)
    expo = (sigma * (s_near - h) > _GROWTH) | (sigma * diam > _DECAY_CUTOFF)
    c = np.zeros(R.shape)
    cut = np.full(R.shape, np.inf)
    e = np.flatnonzero(expo)
    if e.size:
        # Beyond s > s_near + cutoff/sigma the integrand is below e^{-40} of its peak;
        # Re(s) >= s_near - _GROWTH/sigma on the ellipse, with s ~ a cosh(u).
        he2, se, sn = h[e] ** 2, sigma[e], s_near[e]
        reach = np.sqrt(np.maximum((sn + _DECAY_CUTOFF / se) ** 2 - he2, 0.0))
        cut[:, e] = np.arccosh(np.maximum(reach / a[:, e], 1.0))
        c[:, e] = np.sqrt(np.maximum(np.maximum(sn - _GROWTH / se, 0.0) ** 2 - he2, 0.0)) / a[:, e]
    beta = np.full(R.shape, 0.5 * np.pi)
    edge, _ = _edge_integrals(u1, u2, beta, tol, expo, c, cut, _outside_integrand, (a, h * h, sigma, s_near))
    edge *= np.sign(R)
    return -z * np.exp(-sigma * s_near) * (edge[0] + edge[1] + edge[2])


def _triangle_frames(triangles):
    """Areas (m,) and unit normals (m, 3) of triangles (m, 3, 3); a zero-area
    triangle gets a zero normal."""
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    n = np.divide(cross, area2[:, None], out=np.zeros_like(cross), where=area2[:, None] > 0)
    return 0.5 * area2, n


def form_factor_point(triangles, points, normals, material, mm_per_unit=1.0):
    """Point-sampled form factor: area times ``R_d`` at the centroid.

    The single-sample estimate that far links use (section 3.1). Same
    parameters and result shape as ``form_factor``.
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    area, n = _triangle_frames(triangles)
    return area[:, None] * R_d_inverse(triangles.mean(axis=1), n, points, normals, material)


# Sub-triangles per side of ``form_factor_samples`` at most (65,536 samples).
MAX_SIDE = 256


def sample_sides(triangles, spacing):
    """Sub-triangles per side (m,) int64 of each triangle (m, 3, 3), mm, for
    samples ``spacing`` mm apart: its longest edge over the spacing, rounded
    up, between 1 and ``MAX_SIDE``."""
    edges = triangles - np.roll(triangles, 1, axis=1)
    longest = np.sqrt((edges**2).sum(axis=2).max(axis=1))
    return np.clip(np.ceil(longest / spacing), 1, MAX_SIDE).astype(np.int64)


def _sub_centroids(n):
    """Barycentric (u, v) (n^2, 2) of the centroids of a triangle's n^2
    congruent sub-triangles (n per side): n(n+1)/2 upright, n(n-1)/2 inverted."""
    i, j = np.triu_indices(n)
    i, j = j - i, i  # all i + j <= n - 1
    up = np.stack([i + 1.0 / 3.0, j + 1.0 / 3.0], axis=1)
    down = up[i + j <= n - 2] + 1.0 / 3.0
    return np.concatenate([up, down]) / n


def form_factor_samples(triangles, points, normals, material, spacing, mm_per_unit=1.0):
    """Point-sampled form factor at a uniform density: each triangle split
    into n^2 congruent sub-triangles (n its longest edge over ``spacing``,
    rounded up, at most ``MAX_SIDE``), each taking ``R_d`` at its centroid
    times its area (the midpoint rule). Point sampling the surface at a
    density, as Jensen and Buhler's hierarchy does, is what the paper's
    Table 5 compares the form factor with; it converges to ``form_factor``
    as the spacing shrinks, as O(spacing^2) away from the kernel's peak.

    ``spacing`` : float, mm (not mesh units); ``inf`` takes one sample, at
    the centroid (``form_factor_point``). Other parameters and the result
    are those of ``form_factor``.
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    spacing = float(spacing)
    if not spacing > 0:
        raise ValueError(f"spacing must be a positive number of millimetres (or inf), got {spacing}")
    side = sample_sides(triangles, spacing)
    m = triangles.shape[0]
    if compiled.ENABLED:
        every, out = np.arange(m), np.empty((3, m))

        def part(lo, hi):
            pairs = every[lo:hi]
            compiled_form_factor_samples(triangles, pairs, points, pairs, normals, material, side[lo:hi], out[:, lo:hi])

        compiled.parallel_map(part, m, 256)
        return out.T
    area, n_e = _triangle_frames(triangles)
    F = np.zeros((m, 3))
    for n in np.unique(side):
        uv = _sub_centroids(int(n))
        q, pairs = uv.shape[0], np.flatnonzero(side == n)
        step = max(1, 65536 // q)
        for chunk in (pairs[lo : lo + step] for lo in range(0, pairs.size, step)):
            a, b, c = (triangles[chunk, None, k] for k in range(3))
            y = a + uv[:, :1] * (b - a) + uv[:, 1:] * (c - a)
            R = R_d_inverse(
                y.reshape(-1, 3), np.repeat(n_e[chunk], q, axis=0), np.repeat(points[chunk], q, axis=0),
                np.repeat(normals[chunk], q, axis=0), material,
            )  # fmt: skip
            F[chunk] = area[chunk, None] * R.reshape(-1, q, 3).mean(axis=1)
    return F


def form_factor_monte_carlo(triangles, points, normals, material, n_samples, mm_per_unit=1.0, rng=None):
    """Monte Carlo form factor: area times the mean of ``R_d`` at ``n_samples``
    points uniformly distributed on each triangle (as Jensen et al. sample).

    Parameters
    ----------
    n_samples : int
        Samples per triangle.
    rng : numpy.random.Generator, optional
        Source of the samples (a fixed seed by default, for repeatable runs).

    Other parameters and the result are those of ``form_factor``.
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    n_samples = int(n_samples)
    if n_samples < 1:
        raise ValueError(f"n_samples must be at least 1, got {n_samples}")
    rng = np.random.default_rng(0) if rng is None else rng
    area, n = _triangle_frames(triangles)
    m = triangles.shape[0]
    F = np.zeros((m, 3))
    rows_per_chunk = max(1, 65536 // n_samples)
    for lo in range(0, m, rows_per_chunk):
        hi = min(lo + rows_per_chunk, m)
        k = hi - lo
        # Uniform points on a triangle: sqrt of the first variate (Turk 1990).
        r1 = np.sqrt(rng.random((k, n_samples)))
        r2 = rng.random((k, n_samples))
        bary = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=2)
        x_i = np.einsum("kqj,kjc->kqc", bary, triangles[lo:hi]).reshape(-1, 3)
        rep = np.repeat(np.arange(lo, hi), n_samples)
        values = R_d_inverse(x_i, n[rep], points[rep], normals[rep], material)
        F[lo:hi] = area[lo:hi, None] * values.reshape(k, n_samples, 3).mean(axis=1)
    return F


def form_factor_midpoint(triangles, points, normals, material, mm_per_unit=1.0, max_splits=16):
    """The paper's own leading-order rule (equations 10-19), for comparison.

    ``I2`` of each edge is the midpoint rule (17) on segments halved until
    ``L/s0 < L/r0 < 2/5`` and ``L < 2/(5 sigma)`` (19), at most ``max_splits``
    times; ``I1`` uses the exact angle. Same parameters and result as
    ``form_factor`` (with the same pole clearance).
    """
    triangles, points, normals, _ = _check_inputs(triangles, points, normals, mm_per_unit)
    offset, z, sigma = pole_offsets(material)
    area, n = _triangle_frames(triangles)
    E = np.roll(triangles, -1, axis=1) - triangles
    L = np.linalg.norm(E, axis=2)
    u = E / np.where(L > 0, L, 1.0)[..., None]
    m_in = np.cross(n[:, None, :], u)
    d = points[:, None, :] + offset[None, :, None] * normals[:, None, :]  # (m, P, 3)
    w = d[:, :, None, :] - triangles[:, None, :, :]  # d - p1 per edge (m, P, 3, 3)
    R = np.einsum("mek,mpek->mpe", m_in, w)
    t1 = -np.einsum("mek,mpek->mpe", u, w)
    h = np.abs(np.einsum("mk,mpk->mp", n, w[:, :, 0]))
    h = np.maximum(h, POLE_CLEARANCE * z[None, :])
    zz = np.broadcast_to(z[None, :, None], R.shape)
    sg = np.broadcast_to(sigma[None, :, None], R.shape)
    hh = np.broadcast_to(h[:, :, None], R.shape)
    # I1 (eq. 10): (z/h) e^{-sigma h} times the signed angle of each edge.
    a = np.abs(R)
    with np.errstate(divide="ignore", invalid="ignore"):
        dtheta = np.where(a > 0, np.sign(R) * (np.arctan(t1 / a + L[:, None, :] / a) - np.arctan(t1 / a)), 0.0)
    I1 = np.sum(zz / hh * np.exp(-sg * hh) * dtheta, axis=2)
    # I2 (eq. 17) on segments refined by the criterion (19).
    seg_R, seg_lo, seg_L = R.ravel(), t1.ravel(), np.broadcast_to(L[:, None, :], R.shape).ravel()
    seg_owner = np.arange(R.size)
    seg_h, seg_z, seg_s = hh.ravel(), zz.ravel(), sg.ravel()
    I2 = np.zeros(R.size)
    for level in range(max_splits + 1):
        t0 = seg_lo + 0.5 * seg_L
        r0 = np.sqrt(seg_R**2 + t0**2)
        s0 = np.sqrt(r0**2 + seg_h[seg_owner] ** 2)
        ok = (seg_L < 0.4 * r0) & (seg_L * seg_s[seg_owner] < 0.4)
        if level == max_splits:
            ok[:] = True
        zo = seg_z[seg_owner]
        with np.errstate(divide="ignore", invalid="ignore"):
            term = np.where(r0 > 0, zo * seg_R * np.exp(-seg_s[seg_owner] * s0) / (r0**2 * s0) * seg_L, 0.0)
        I2 += np.bincount(seg_owner[ok], weights=term[ok], minlength=R.size)
        split = ~ok
        if not split.any():
            break
        half = 0.5 * seg_L[split]
        seg_owner = np.repeat(seg_owner[split], 2)
        seg_R = np.repeat(seg_R[split], 2)
        seg_lo = np.stack([seg_lo[split], seg_lo[split] + half], axis=1).ravel()
        seg_L = np.repeat(half, 2)
    I = I1 - I2.reshape(R.shape).sum(axis=2)
    I = np.where(area[:, None] > 0, I, 0.0)
    return material.alpha_prime / (4.0 * np.pi) * (I[:, :3] + I[:, 3:])
