"""Irradiance E (m, 3) entering a translucent surface at points (m, 3) with unit
normals (m, 3): point, spot, sun and area lights and a distant environment, in
Blender's light units, optionally times the Fresnel transmittance on entry
``F_t(eta, cos)`` (equation 5), with self-shadowing from shadow maps.

Conventions follow Cycles (``intern/cycles/scene/light.cpp`` and
``kernel/light/*.h``), which is the judge in the tests: a point or spot light of
power P has radiant intensity ``P / (4 pi)``; an area light of power P and
area A has radiance ``P / (pi A)`` on its front side (local -Z); a sun of
strength S gives irradiance S on a surface facing it; an Emission shader of
strength 1 shows its colour. A white diffuse surface therefore renders as
``E / pi``.
"""

import functools
from dataclasses import dataclass, field

import numpy as np

from . import compiled
from .fresnel import F_t
from .mesh import DEGENERATE_AREA, bounds

LIGHT_KINDS = ("POINT", "SPOT", "SUN", "AREA")

# Shadow-map lookups: a receiver is pushed off its surface along its normal by
# NORMAL_OFFSET texels and compared with a slack of DEPTH_BIAS texels plus the
# depth its own surface gains across the filter (slope-scaled bias, the tangent
# capped at MAX_SLOPE): the usual cures for self-shadowing "acne" on surfaces
# seen at a slant. Percentage-closer filtering over a PCF_RADIUS neighbourhood
# softens the texel staircase.
NORMAL_OFFSET = 1.5
DEPTH_BIAS = 1.0
PCF_RADIUS = 1
MAX_SLOPE = 10.0
# The rasterizer handles triangles whose bounding box spans at most this many
# texels each way in broadcast blocks of the box's shape.
MAX_BLOCK = 4
DEFAULT_SHADOW_RESOLUTION = 256
# Disks and ellipses are integrated as polygons of this many sides, rescaled to
# the true area (the 64-gon's inscribed area is 0.16% short).
ELLIPSE_SIDES = 64


@dataclass(frozen=True, eq=False)
class Light:
    """One light in world units, already converted from Blender's settings.

    Attributes
    ----------
    kind : {"POINT", "SPOT", "SUN", "AREA"}
    color : (3,) float64
        POINT/SPOT: radiant intensity (power / 4 pi); SUN: irradiance on a
        facing surface; AREA: radiance of the front face.
    position : (3,) float64
        POINT/SPOT/AREA: the light's centre.
    direction : (3,) float64
        Unit vector along which the light travels: the spot's axis, the sun's
        rays, the area light's front normal.
    radius : float
        Point/spot sphere radius (``shadow_soft_size``).
    soft_falloff : bool
        Point/spot: Blender's soft falloff, ``1 / (d^2 + r^2)`` instead of
        ``1 / d^2``.
    cos_half_angle, blend : float
        Spot cone: cosine of half of ``spot_size``, and ``spot_blend``.
    corners : (k, 3) float64
        AREA: the emitting polygon, counter-clockwise seen from the front.
    use_shadow : bool
        Whether the light casts (self-)shadows.
    """

    kind: str
    color: np.ndarray
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    radius: float = 0.0
    soft_falloff: bool = True
    cos_half_angle: float = -1.0
    blend: float = 0.0
    corners: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    use_shadow: bool = True

    def __post_init__(self):
        if self.kind not in LIGHT_KINDS:
            raise ValueError(f"light kind must be one of {LIGHT_KINDS}, got {self.kind!r}")
        for name in ("color", "position", "direction", "corners"):
            value = np.array(getattr(self, name), dtype=np.float64)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"light {name} must be finite, got {value.tolist()}")
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if self.color.shape != (3,):
            raise ValueError(f"light color must have shape (3,), got {self.color.shape}")
        if self.kind == "AREA" and (self.corners.ndim != 2 or self.corners.shape[0] < 3):
            raise ValueError(f"an area light needs corners of shape (k >= 3, 3), got {self.corners.shape}")

    def key(self):
        """A hashable summary: equal keys mean equal irradiance."""
        return (
            self.kind,
            self.color.tobytes(),
            self.position.tobytes(),
            self.direction.tobytes(),
            self.radius,
            self.soft_falloff,
            self.cos_half_angle,
            self.blend,
            self.corners.tobytes(),
            self.use_shadow,
        )


def _fresnel(eta, cos_theta):
    """``F_t(eta, cos)`` (m,) on entry, or ones when ``eta`` is None."""
    if eta is None:
        return np.ones_like(cos_theta)
    return F_t(eta, cos_theta)


def _smoothstep(x):
    """Cycles' ``smoothstepf``: 3x^2 - 2x^3 on [0, 1], clamped outside."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def point_irradiance(points, normals, light, eta=None):
    """E (m, 3) from a POINT or SPOT ``light``.

    Parameters
    ----------
    points, normals : (m, 3) float64
    light : Light
    eta : float, optional
        Relative index of the surface; None for no Fresnel factor.

    Notes
    -----
    The sphere (or Blender's soft-falloff disk) of radius r is treated as
    fully above the receiver's horizon: E = I cos / d^2 for a true sphere
    (exact there), E = I cos / (d^2 + r^2) with soft falloff (exact on axis).
    The spot cone attenuates by ``smoothstep((cos - cos_half) / ((1 - cos_half) blend))``
    of the direction from the light's centre (``kernel/light/spot.h``).
    """
    return _point_scale(points, normals, light, eta)[:, None] * light.color


def _point_scale(points, normals, light, eta):
    """``point_irradiance`` per unit colour (m,)."""
    if compiled.ENABLED:
        points, normals = np.ascontiguousarray(points), np.ascontiguousarray(normals)
        scale = np.empty(len(points))
        spot = light.kind == "SPOT"
        width = (1.0 - light.cos_half_angle) * light.blend
        args = (light.position, light.radius**2, light.soft_falloff, spot, light.direction, light.cos_half_angle)
        compiled.parallel_map(
            lambda lo, hi: compiled.point_scale(points, normals, *args, width, eta or 0.0, scale, lo, hi), len(points)
        )
        return scale
    # By coordinate rows: fast when the caller passes transposed (3, m)
    # arrays, as face_irradiance does.
    x, y, z = (light.position[k] - points[:, k] for k in range(3))
    nx, ny, nz = normals[:, 0], normals[:, 1], normals[:, 2]
    d2 = x * x + y * y + z * z
    inv_d = 1.0 / np.sqrt(np.maximum(d2, 1e-300))
    cos_theta = (x * nx + y * ny + z * nz) * inv_d
    falloff = 1.0 / (d2 + light.radius**2) if light.soft_falloff else 1.0 / np.maximum(d2, 1e-300)
    scale = np.maximum(cos_theta, 0.0) * falloff
    if light.kind == "SPOT":
        a = light.direction
        cos_axis = -(x * a[0] + y * a[1] + z * a[2]) * inv_d
        width = (1.0 - light.cos_half_angle) * light.blend
        if width > 0:
            scale *= _smoothstep((cos_axis - light.cos_half_angle) / width)
        else:
            scale *= cos_axis > light.cos_half_angle
    return scale * _fresnel(eta, cos_theta)


def sun_irradiance(normals, light, eta=None):
    """E (m, 3) from a SUN ``light`` (a delta direction; ``angle`` is ignored:
    a disk entirely above the horizon gives the same E)."""
    return _sun_scale(normals, light, eta)[:, None] * light.color


def _sun_scale(normals, light, eta):
    """``sun_irradiance`` per unit colour (m,)."""
    cos_theta = -(normals @ light.direction)
    return np.maximum(cos_theta, 0.0) * _fresnel(eta, cos_theta)


def _clip_above(corners, points, normals):
    """The part of a polygon above each receiver's tangent plane.

    corners (k, 3) -> vertices (m, 2k, 3) relative to each point and a mask
    (m, 2k) of valid ones (Sutherland-Hodgman against one plane, vectorised:
    every edge emits its start if above, and its crossing if it crosses).
    """
    rel = corners[None, :, :] - points[:, None, :]
    nxt = np.roll(rel, -1, axis=1)
    h0 = np.einsum("mkc,mc->mk", rel, normals)
    h1 = np.roll(h0, -1, axis=1)
    crossing = (h0 > 0) != (h1 > 0)
    t = np.divide(h0, h0 - h1, out=np.zeros_like(h0), where=crossing)
    cut = rel + t[..., None] * (nxt - rel)
    verts = np.stack([rel, cut], axis=2).reshape(len(points), -1, 3)
    valid = np.stack([h0 > 0, crossing], axis=2).reshape(len(points), -1)
    return verts, valid


def polygon_irradiance(points, normals, light, eta=None):
    """E (m, 3) from an AREA ``light``: a one-sided polygon of uniform
    radiance ``light.color``, clipped to each receiver's horizon.

    Lambert's formula (Arvo 1994, "The irradiance Jacobian for partially
    occluded polyhedral sources", eq. 1): the vector irradiance of a polygon
    with vertices v_i (relative to the receiver) is
    ``Phi = L / 2 * sum_i angle(v_i, v_{i+1}) * unit(v_i x v_{i+1})`` and
    ``E = -N . Phi`` for the ordering used here. The Fresnel factor is taken
    along Phi (exact for small lights).
    """
    return _polygon_scale(points, normals, light, eta)[:, None] * light.color


def _polygon_scale(points, normals, light, eta):
    """``polygon_irradiance`` per unit radiance (m,)."""
    front = np.einsum("mc,c->m", points - light.position, light.direction) > 0
    E = np.zeros(len(points))
    if not front.any():
        return E
    p, n = points[front], normals[front]
    verts, valid = _clip_above(light.corners, p, n)
    # Compact each row's valid vertices by repeating the last valid one over
    # the invalid slots (leading slots take the first): repeated vertices make
    # zero-length edges, which contribute nothing.
    slot = np.where(valid, np.arange(valid.shape[1]), -1)
    slot = np.maximum.accumulate(slot, axis=1)
    first = np.argmax(valid, axis=1)
    slot = np.where(slot < 0, first[:, None], slot)
    v = np.take_along_axis(verts, slot[..., None], axis=1)
    u = v / np.maximum(np.linalg.norm(v, axis=2, keepdims=True), 1e-300)
    u_next = np.roll(u, -1, axis=1)
    cross = np.cross(u, u_next)
    sin_a = np.linalg.norm(cross, axis=2)
    angle = np.arctan2(sin_a, np.einsum("mkc,mkc->mk", u, u_next))
    gamma = np.divide(cross, sin_a[..., None], out=np.zeros_like(cross), where=sin_a[..., None] > 1e-12)
    phi = 0.5 * np.einsum("mk,mkc->mc", angle, gamma)
    form = np.abs(np.einsum("mc,mc->m", phi, n)) * valid.any(axis=1)
    cos_eff = np.abs(np.einsum("mc,mc->m", phi, n)) / np.maximum(np.linalg.norm(phi, axis=1), 1e-300)
    E[front] = form * _fresnel(eta, cos_eff)
    return E


def ellipse_corners(center, axis_u, axis_v, sides=ELLIPSE_SIDES):
    """(sides, 3) polygon with the area of the ellipse ``center + cos t
    axis_u + sin t axis_v`` (semi-axes as vectors)."""
    t = 2.0 * np.pi * np.arange(sides) / sides
    inscribed = 0.5 * sides * np.sin(2.0 * np.pi / sides) / np.pi
    r = 1.0 / np.sqrt(inscribed)
    return center + r * (np.cos(t)[:, None] * axis_u + np.sin(t)[:, None] * axis_v)


@functools.lru_cache(maxsize=64)
def hemispherical_transmittance(eta):
    """``2 * integral_0^1 F_t(eta, mu) mu dmu``: the fraction of uniform
    incident radiance that enters (1 for ``eta`` None). Gauss-Legendre, 64
    points (F_t is smooth in mu)."""
    if eta is None:
        return 1.0
    x, w = np.polynomial.legendre.leggauss(64)
    mu = 0.5 * (x + 1.0)
    return float(np.sum(w * F_t(eta, mu) * mu))


def ambient_irradiance(normals, radiance, eta=None):
    """E (m, 3) from a uniform environment of ``radiance`` (3,) over the whole
    hemisphere (unoccluded): ``pi L`` times the hemispherical transmittance."""
    return np.broadcast_to(_ambient(radiance, eta), (len(normals), 3)).copy()


def _ambient(radiance, eta):
    """``ambient_irradiance`` at any normal (3,)."""
    return np.pi * hemispherical_transmittance(eta) * np.asarray(radiance, dtype=np.float64)


def sh9_basis(directions):
    """Real spherical harmonics up to l = 2 at unit ``directions`` (m, 3) ->
    (m, 9), in the order (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1), (2,0),
    (2,1), (2,2) (Ramamoorthi and Hanrahan 2001, eq. 3)."""
    x, y, z = directions[:, 0], directions[:, 1], directions[:, 2]
    return np.stack(
        [
            np.full_like(x, 0.282095),
            0.488603 * y,
            0.488603 * z,
            0.488603 * x,
            1.092548 * x * y,
            1.092548 * y * z,
            0.315392 * (3.0 * z * z - 1.0),
            1.092548 * x * z,
            0.546274 * (x * x - y * y),
        ],
        axis=1,
    )


def sh9_from_equirect(radiance):
    """SH coefficients (9, 3) of an environment given as an equirectangular
    image ``radiance`` (H, W, 3) in Blender's Environment Texture mapping:
    row 0 at the zenith (+Z); column fraction u looks along azimuth
    ``a = pi - 2 pi u`` (-X at the left edge, +Y a quarter in, +X in the
    middle)."""
    radiance = np.asarray(radiance, dtype=np.float64)
    H, W = radiance.shape[:2]
    theta = (np.arange(H) + 0.5) / H * np.pi
    a = np.pi - 2.0 * np.pi * (np.arange(W) + 0.5) / W
    st, ct = np.sin(theta), np.cos(theta)
    d = np.stack(
        [np.outer(st, np.cos(a)), np.outer(st, np.sin(a)), np.broadcast_to(ct[:, None], (H, W))],
        axis=-1,
    ).reshape(-1, 3)
    solid_angle = np.repeat(st * (np.pi / H) * (2.0 * np.pi / W), W)  # for each texel, row-major
    Y = sh9_basis(d)
    return (Y * solid_angle[:, None]).T @ radiance.reshape(-1, 3)


# Convolution with the clamped cosine (Ramamoorthi and Hanrahan 2001, eq. 8):
# A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4 (method notes section 7).
_SH_COSINE = np.array([np.pi] + [2.0 * np.pi / 3.0] * 3 + [np.pi / 4.0] * 5)


def sh9_irradiance(normals, coefficients, eta=None):
    """E (m, 3) from an environment's SH ``coefficients`` (9, 3) (unoccluded);
    the Fresnel factor is applied as the hemispherical transmittance."""
    E = (sh9_basis(normals) * _SH_COSINE) @ np.asarray(coefficients, dtype=np.float64)
    return np.maximum(E, 0.0) * hemispherical_transmittance(eta)


def _rasterize_depth(x, y, q, faces, res, perspective):
    """Minimum depth per texel (res, res) of triangles; +inf where nothing
    covers.

    ``x``, ``y`` (V,) are the vertices' texel coordinates (texel (i, j) has
    its centre at (i + 0.5, j + 0.5)) and ``faces`` (T, 3) the triangles'
    vertex indices. ``q`` (V,) is the per-vertex quantity that is linear in
    screen space: the depth itself for an orthographic map, 1 / depth for a
    perspective one (``perspective=True``, exact for planar triangles). Each
    triangle also writes the texel under its centroid, so triangles smaller
    than a texel still occlude. Candidate texels are tested against
    per-triangle plane equations (barycentrics and q as affine functions of
    the texel centre): one gather per candidate. Arrays are one contiguous
    row per coordinate: strided (T, 3, 2) slices made every operation 3-10x
    slower (63K triangles, numpy 2.5).
    """
    x, y, q = (np.asarray(a, dtype=np.float32) for a in (x, y, q))
    if compiled.ENABLED:
        # A map per thread over its share of the triangles, then the nearest.
        faces = np.ascontiguousarray(faces, np.int64)
        T = len(faces)
        share = max(-(-T // compiled.THREADS), 1)
        bufs = np.full((max(-(-T // share), 1), res * res), np.inf, dtype=np.float32)

        def part(lo, hi):
            compiled.rasterize_depth(x, y, q, faces, res, perspective, bufs[lo // share], lo, hi)

        compiled.parallel_map(part, T, share)
        return (bufs[0] if len(bufs) == 1 else bufs.min(axis=0)).reshape(res, res)
    corners = np.ascontiguousarray(np.asarray(faces).T)
    x0, x1, x2 = np.take(x, corners)
    y0, y1, y2 = np.take(y, corners)
    q0, q1, q2 = np.take(q, corners)
    buf = np.full(res * res, np.inf, dtype=np.float32)
    lo_x = np.clip(np.ceil(np.minimum(np.minimum(x0, x1), x2) - 0.5), 0, res).astype(np.int64)
    lo_y = np.clip(np.ceil(np.minimum(np.minimum(y0, y1), y2) - 0.5), 0, res).astype(np.int64)
    hi_x = np.clip(np.floor(np.maximum(np.maximum(x0, x1), x2) - 0.5), -1, res - 1).astype(np.int64)
    hi_y = np.clip(np.floor(np.maximum(np.maximum(y0, y1), y2) - 0.5), -1, res - 1).astype(np.int64)
    nx = np.maximum(hi_x - lo_x + 1, 0)
    ny = np.maximum(hi_y - lo_y + 1, 0)
    det = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    good = np.abs(det) > 1e-12
    count = np.where(good, nx * ny, 0)
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=good)
    # l1 = A1 x + B1 y + C1, l2 = A2 x + B2 y + C2, q = Aq x + Bq y + Cq.
    A1, B1 = (y2 - y0) * inv, (x0 - x2) * inv
    A2, B2 = (y0 - y1) * inv, (x1 - x0) * inv
    C1, C2 = -(A1 * x0 + B1 * y0), -(A2 * x0 + B2 * y0)
    dq1, dq2 = q1 - q0, q2 - q0
    Aq, Bq, Cq = A1 * dq1 + A2 * dq2, B1 * dq1 + B2 * dq2, q0 + C1 * dq1 + C2 * dq2
    plane = np.stack([A1, B1, C1, A2, B2, C2, Aq, Bq, Cq], 1)

    def splat(ix, iy, c):
        """Test candidate texels ``ix``, ``iy`` of triangles with planes ``c``
        (broadcast against them) and keep the nearest depths."""
        px = ix.astype(np.float32) + 0.5
        py = iy.astype(np.float32) + 0.5
        l1 = c[:, 0] * px + c[:, 1] * py + c[:, 2]
        l2 = c[:, 3] * px + c[:, 4] * py + c[:, 5]
        inside = (l1 >= -1e-6) & (l2 >= -1e-6) & (l1 + l2 <= 1.0 + 1e-6)
        value = (c[:, 6] * px + c[:, 7] * py + c[:, 8])[inside]
        np.minimum.at(buf, (iy * res + ix)[inside], 1.0 / value if perspective else value)

    # Triangles with small boxes, grouped by box shape (w x h texels): all
    # w h candidates of a group at once by broadcasting, with no
    # per-candidate gathers or divisions. Larger boxes: a flat candidate list.
    small = (count > 0) & (nx <= MAX_BLOCK) & (ny <= MAX_BLOCK)
    shape = np.where(small, nx * (MAX_BLOCK + 1) + ny, -1)
    order = np.argsort(shape, kind="stable")
    sorted_shape = shape[order]
    for key in np.unique(shape[small]):
        w, h = divmod(int(key), MAX_BLOCK + 1)
        lo_k, hi_k = np.searchsorted(sorted_shape, [key, key + 1])
        sel = order[lo_k:hi_k]
        oy, ox = np.divmod(np.arange(w * h), w)
        ix = np.take(lo_x, sel)[:, None] + ox
        iy = np.take(lo_y, sel)[:, None] + oy
        splat(ix, iy, np.take(plane, sel, axis=0)[:, :, None])
    placed = small | (count == 0)
    rest = np.flatnonzero(~placed)
    for first, stop in _chunks(count[rest], 4_000_000):
        sel = rest[first:stop]
        n = count[sel]
        tri = np.repeat(sel, n)  # triangle of each candidate texel
        k = np.arange(tri.size) - np.repeat(np.cumsum(n) - n, n)
        w = np.take(nx, tri)
        iy = k // w
        ix = np.take(lo_x, tri) + (k - iy * w)
        iy += np.take(lo_y, tri)
        splat(ix, iy, np.take(plane, tri, axis=0))
    cx = np.floor((x0 + x1 + x2) / 3.0).astype(np.int64)
    cy = np.floor((y0 + y1 + y2) / 3.0).astype(np.int64)
    on = (cx >= 0) & (cx < res) & (cy >= 0) & (cy < res)
    centre = (q0[on] + q1[on] + q2[on]) / 3.0
    np.minimum.at(buf, cy[on] * res + cx[on], 1.0 / centre if perspective else centre)
    return buf.reshape(res, res)


def _chunks(count, budget):
    """Consecutive index ranges of ``count`` whose sums stay near ``budget``."""
    total = np.cumsum(count)
    start = 0
    while start < len(count):
        base = total[start - 1] if start else 0
        stop = int(np.searchsorted(total, base + budget, side="right"))
        stop = max(stop, start + 1)
        yield start, stop
        start = stop


def _slack(texel, cos_theta):
    """Depth slack (m,) for receivers whose normals make cosine ``cos_theta``
    (m,) with the direction to the light, on texels of width ``texel``."""
    c = np.clip(cos_theta, 1e-6, 1.0)
    tan = np.minimum(np.sqrt(1.0 - c * c) / c, MAX_SLOPE)
    return texel * (DEPTH_BIAS + (PCF_RADIUS + 1.0) * tan)


def _lookup(depth_map, uv, z, slack):
    """Fraction (m,) of the PCF neighbourhood of texel coordinates ``uv``
    (m, 2) whose stored depth is at least ``z - slack`` (m,)."""
    res = depth_map.shape[0]
    flat = depth_map.ravel()
    i0 = np.floor(uv[:, 0]).astype(np.int64)
    j0 = np.floor(uv[:, 1]).astype(np.int64)
    threshold = z - slack
    lit = np.zeros(len(z))
    taps = 0
    for dj in range(-PCF_RADIUS, PCF_RADIUS + 1):
        row = np.clip(j0 + dj, 0, res - 1) * res
        for di in range(-PCF_RADIUS, PCF_RADIUS + 1):
            lit += np.take(flat, row + np.clip(i0 + di, 0, res - 1)) >= threshold
            taps += 1
    return lit / taps


def _compiled_visibility(points, normals, R, depth_map, perspective, tan_half=0.0, origin=(0.0, 0.0), texel=0.0,
                         near=0.0):  # fmt: skip
    """The lookups of ``visibility_directional`` and ``_perspective_visibility``
    in one kernel (``compiled.shadow_visibility``)."""
    points, normals = np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(normals, dtype=np.float64)
    res = depth_map.shape[0]
    depth, origin, out = depth_map.ravel(), np.asarray(origin, dtype=np.float64), np.empty(len(points))
    args = (R, perspective, tan_half, origin, texel, near, depth, res, NORMAL_OFFSET, DEPTH_BIAS, PCF_RADIUS, MAX_SLOPE)
    compiled.parallel_map(lambda lo, hi: compiled.shadow_visibility(points, normals, *args, out, lo, hi), len(points))
    return out


def _frame(forward):
    """Rows (right, up, forward) of a rotation whose third axis is ``forward``."""
    f = forward / np.linalg.norm(forward)
    helper = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    r = np.cross(helper, f)
    r /= np.linalg.norm(r)
    return np.stack([r, np.cross(f, r), f])


def visibility_directional(points, normals, vertices, faces, direction, resolution=DEFAULT_SHADOW_RESOLUTION):
    """Fraction (m,) of each point lit by parallel light travelling along
    ``direction`` (3,), from an orthographic shadow map of the triangles
    ``vertices[faces]`` covering their bounding box."""
    R = _frame(np.asarray(direction, dtype=np.float64))
    view = vertices @ R.T
    lo, hi = bounds(view[:, :2])
    extent = max(float(np.max(hi - lo)), 1e-12) * (1.0 + 2.0 / resolution)
    texel = extent / resolution
    origin = 0.5 * (lo + hi) - 0.5 * extent
    columns = np.ascontiguousarray(view.T)
    x, y = (columns[0] - origin[0]) / texel, (columns[1] - origin[1]) / texel
    depth_map = _rasterize_depth(x, y, columns[2], faces, resolution, perspective=False)
    if compiled.ENABLED:
        return _compiled_visibility(points, normals, R, depth_map, False, origin=origin, texel=texel)
    pv = (points + NORMAL_OFFSET * texel * normals) @ R.T
    uv = (pv[:, :2] - origin) / texel
    cos_theta = -normals @ R[2]
    return _lookup(depth_map, uv, pv[:, 2], _slack(texel, cos_theta))


def _perspective_visibility(points, normals, vertices, faces, position, R, tan_half, resolution, near):
    """Visibility (m,) of points (m, 3), given relative to the light at
    ``position`` (3,), through one perspective shadow map of the triangles
    ``vertices[faces]`` (``faces`` (T, 3)) looking along ``R[2]`` with
    half-width ``tan_half`` (tangent of the half angle). Triangles crossing
    the near plane are left out."""
    if compiled.ENABLED:
        n = len(vertices)
        x, y, q = np.empty(n, np.float32), np.empty(n, np.float32), np.empty(n, np.float32)
        # A count per piece: threads adding to one would lose counts.
        size = compiled.piece_size(n)
        behind = np.zeros(-(-n // size), np.int64)
        args = (vertices, position, R, tan_half, near, resolution, x, y, q)
        compiled.parallel_map(lambda lo, hi: compiled.project_perspective(*args, behind[lo // size :], lo, hi), n, size)
        if behind.any():
            z = (vertices - position) @ R[2]
            faces = faces[np.all(np.take(z, faces) > near, axis=1)]
        depth_map = _rasterize_depth(x, y, q, faces, resolution, True)
        return _compiled_visibility(points, normals, R, depth_map, True, tan_half=tan_half, near=near)
    x, y, z = np.ascontiguousarray(((vertices - position) @ R.T).T)
    keep = np.all(np.take(z, faces) > near, axis=1)
    if not keep.all():
        faces = faces[keep]
    scale = (0.5 * resolution) / (tan_half * np.maximum(z, near))
    depth_map = _rasterize_depth(
        x * scale + 0.5 * resolution, y * scale + 0.5 * resolution, 1.0 / np.maximum(z, near), faces, resolution, True
    )
    rel = points @ R.T
    d = np.linalg.norm(rel, axis=1)
    texel = 2.0 * tan_half * d / resolution  # world width of a texel at the point
    pv = rel + (NORMAL_OFFSET * texel)[:, None] * (normals @ R.T)
    zr = np.maximum(pv[:, 2], near)
    uv = (0.5 * resolution) * (pv[:, :2] / (tan_half * zr)[:, None] + 1.0)
    cos_theta = -np.einsum("mc,mc->m", rel, normals @ R.T) / np.maximum(d, 1e-300)
    return _lookup(depth_map, uv, zr, _slack(texel, cos_theta))


# The six faces of a cube map: forward axes; each covers a 90-degree frustum.
_CUBE_FORWARD = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


def visibility_point(points, normals, vertices, faces, position, resolution=DEFAULT_SHADOW_RESOLUTION):
    """Fraction (m,) of each point lit from ``position`` (3,), from
    perspective shadow maps of the triangles ``vertices[faces]``: one frustum
    around the mesh's bounding sphere when the light is outside it, else a
    cube (one map per face with receivers)."""
    position = np.asarray(position, dtype=np.float64)
    vertices = np.ascontiguousarray(vertices, dtype=np.float64)
    faces = np.ascontiguousarray(faces)
    lo, hi = bounds(vertices)
    centre = 0.5 * (lo + hi) - position
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    dist = float(np.linalg.norm(centre))
    near = 1e-6 * max(radius, 1e-12)
    mesh = (vertices, faces, position)
    if dist > 1.05 * radius:
        tan_half = 1.02 * radius / np.sqrt(dist**2 - radius**2)
        return _perspective_visibility(points - position, normals, *mesh, _frame(centre), tan_half, resolution, near)
    rel = points - position
    axis = np.argmax(np.abs(rel), axis=1)
    sign = np.take_along_axis(rel, axis[:, None], axis=1)[:, 0] < 0
    cube_face = 2 * axis + sign
    vis = np.ones(len(points))
    for f in np.unique(cube_face):
        mine = np.flatnonzero(cube_face == f)
        R = _frame(_CUBE_FORWARD[f])
        vis[mine] = _perspective_visibility(rel[mine], normals[mine], *mesh, R, 1.0, resolution, near)
    return vis


def _face_frames(vertices, faces):
    """Centroids (F, 3), unit normals (F, 3) and a mask (F,) of triangles with
    a usable normal (``mesh.DEGENERATE_AREA``, against the two edges from
    vertex 0). The kernel writes (F, 3) rows; the numpy code's are
    transposed views of contiguous (3, F) rows: computed by rows, it takes a
    fifth of the time of ``mesh.face_geometry``'s numpy code on 63K
    triangles (strided (F, 3) columns made every operation several times
    slower)."""
    if compiled.ENABLED:
        vertices, faces = np.ascontiguousarray(vertices, dtype=np.float64), np.ascontiguousarray(faces)
        F = len(faces)
        centroid, normal, live = np.empty((F, 3)), np.empty((F, 3)), np.empty(F, dtype=bool)
        compiled.parallel_map(
            lambda lo, hi: compiled.face_frames(vertices, faces, DEGENERATE_AREA, centroid, normal, live, lo, hi), F
        )
        return centroid, normal, live
    columns = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).T)
    corners = np.ascontiguousarray(faces.T)
    ax, bx, cx = np.take(columns[0], corners)
    ay, by, cy = np.take(columns[1], corners)
    az, bz, cz = np.take(columns[2], corners)
    e1 = (bx - ax, by - ay, bz - az)
    e2 = (cx - ax, cy - ay, cz - az)
    n = np.stack([e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]])
    area2 = np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
    scale = np.maximum(e1[0] ** 2 + e1[1] ** 2 + e1[2] ** 2, e2[0] ** 2 + e2[1] ** 2 + e2[2] ** 2)
    live = area2 > DEGENERATE_AREA * scale
    n /= np.where(live, area2, 1.0)
    centroid = np.stack([ax + bx + cx, ay + by + cy, az + bz + cz]) / 3.0
    return centroid.T, n.T, live


def face_irradiance(vertices, faces, lights, environment=None, eta=None, shadow_resolution=DEFAULT_SHADOW_RESOLUTION):
    """E (F, 3) at each triangle's centroid along its normal, from every
    light and the environment, with self-shadowing of the triangles
    themselves for lights whose ``use_shadow`` is set.

    Parameters
    ----------
    vertices : (V, 3) float
        World positions.
    faces : (F, 3) int
    lights : sequence of Light
    environment : None, (3,) or (9, 3) float
        Uniform radiance, or SH coefficients (``sh9_from_equirect``).
    eta : float, optional
        Relative index for the Fresnel transmittance on entry.
    shadow_resolution : int
        Texels per side of each shadow map; 0 turns self-shadowing off.

    Returns
    -------
    E : (F, 3) float64
        Zero for degenerate triangles (no normal).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    centroid, normal, live = _face_frames(vertices, faces)
    every = bool(live.all())
    p, n = (centroid, normal) if every else (centroid[live], normal[live])
    # Each light's E per unit colour, then all colours at once: (F, 3) passes
    # per light cost more than the lights' own arithmetic.
    scales = np.empty((len(lights), len(p)))
    for scale, light in zip(scales, lights, strict=True):
        if light.kind == "SUN":
            scale[:] = _sun_scale(n, light, eta)
        elif light.kind == "AREA":
            scale[:] = _polygon_scale(p, n, light, eta)
        else:
            scale[:] = _point_scale(p, n, light, eta)
        if light.use_shadow and shadow_resolution > 0:
            lit = np.flatnonzero(scale > 0)
            if lit.size:
                points, normals = compiled.take(p, lit), compiled.take(n, lit)
                if light.kind == "SUN":
                    v = visibility_directional(points, normals, vertices, faces, light.direction, shadow_resolution)
                else:
                    v = visibility_point(points, normals, vertices, faces, light.position, shadow_resolution)
                scale[lit] *= v
    colors = np.array([light.color for light in lights], dtype=np.float64).reshape(-1, 3)
    if compiled.ENABLED:
        E_live = np.empty((len(p), 3))
        compiled.parallel_map(lambda lo, hi: compiled.light_sum(scales, colors, E_live, lo, hi), len(p))
    else:
        E_live = scales.T @ colors
    if environment is not None:
        env = np.asarray(environment, dtype=np.float64)
        if env.shape == (3,):
            E_live += _ambient(env, eta)
        elif env.shape == (9, 3):
            E_live += sh9_irradiance(n, env, eta)
        else:
            raise ValueError(f"environment must be a (3,) radiance or (9, 3) SH coefficients, got {env.shape}")
    if every:
        return E_live
    E = np.zeros((len(faces), 3))
    E[live] = E_live
    return E
