"""Irradiance from lights and environments against closed forms and numerical
integrals, and shadow-map visibility on configurations with known shadows."""

import numpy as np
import pytest

from addon.solver.fresnel import F_t
from addon.solver.irradiance import (
    Light,
    ambient_irradiance,
    ellipse_corners,
    face_irradiance,
    hemispherical_transmittance,
    point_irradiance,
    polygon_irradiance,
    sh9_from_equirect,
    sh9_irradiance,
    sun_irradiance,
    visibility_directional,
    visibility_point,
)

UP = np.array([0.0, 0.0, 1.0])


def _grid(n, half, z=0.0, flip=False):
    """A square grid of 2 n^2 triangles in the plane z, normals +Z (or -Z)."""
    t = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(t, t, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], axis=1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, (f[:, ::-1] if flip else f)


def _numerical_polygon(points, normals, corners, radiance, n=400):
    """Irradiance of a one-sided planar quad by a midpoint sum of
    L cos_r cos_l / r^2 over its area (receiver horizon included)."""
    a, b, _, d = corners
    s = (np.arange(n) + 0.5) / n
    S, T = np.meshgrid(s, s, indexing="ij")
    q = a + S.ravel()[:, None] * (b - a) + T.ravel()[:, None] * (d - a)
    nl = np.cross(b - a, d - a)
    dA = np.linalg.norm(nl) / n**2
    nl /= np.linalg.norm(nl)
    out = []
    for p, nr in zip(points, normals, strict=True):
        r = q - p
        r2 = np.einsum("kc,kc->k", r, r)
        cos_r = np.maximum(r @ nr, 0.0) / np.sqrt(r2)
        cos_l = np.maximum(-(r @ nl), 0.0) / np.sqrt(r2)
        out.append(np.sum(cos_r * cos_l / r2) * dA)
    return np.array(out)[:, None] * radiance


def test_point_light_is_intensity_cosine_over_distance_squared():
    light = Light("POINT", color=[1.0, 2.0, 3.0], position=[0.0, 0.0, 2.0], radius=0.0)
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    n = np.tile(UP, (3, 1))
    d2 = np.array([4.0, 5.0, 13.0])
    cos = 2.0 / np.sqrt(d2)
    expected = (cos / d2)[:, None] * [1.0, 2.0, 3.0]
    assert np.allclose(point_irradiance(p, n, light), expected, rtol=1e-12)
    with_fresnel = point_irradiance(p, n, light, eta=1.3)
    assert np.allclose(with_fresnel, expected * F_t(1.3, cos)[:, None], rtol=1e-12)
    below = point_irradiance(p, -n, light)
    assert np.all(below == 0)


def test_soft_falloff_adds_radius_squared():
    soft = Light("POINT", color=[1.0, 1.0, 1.0], position=[0.0, 0.0, 2.0], radius=0.5, soft_falloff=True)
    sphere = Light("POINT", color=[1.0, 1.0, 1.0], position=[0.0, 0.0, 2.0], radius=0.5, soft_falloff=False)
    p, n = np.zeros((1, 3)), UP[None]
    assert np.isclose(point_irradiance(p, n, soft)[0, 0], 1.0 / (4.0 + 0.25))
    assert np.isclose(point_irradiance(p, n, sphere)[0, 0], 1.0 / 4.0)


def test_spot_cone_and_blend():
    half = np.radians(30.0)
    spot = Light(
        "SPOT",
        color=[1.0, 1.0, 1.0],
        position=[0.0, 0.0, 1.0],
        direction=[0.0, 0.0, -1.0],
        cos_half_angle=np.cos(half),
        blend=0.4,
    )
    point = Light("POINT", color=[1.0, 1.0, 1.0], position=[0.0, 0.0, 1.0])
    # On the axis: the same as a point light of the same intensity.
    p0 = np.zeros((1, 3))
    assert np.allclose(point_irradiance(p0, UP[None], spot), point_irradiance(p0, UP[None], point))
    # Outside the cone: nothing.
    outside = np.array([[np.tan(half) * 1.01, 0.0, 0.0]])
    assert point_irradiance(outside, UP[None], spot)[0, 0] == 0.0
    # Halfway through the blend band (in cosine), smoothstep gives one half.
    cos_mid = np.cos(half) + 0.5 * (1.0 - np.cos(half)) * 0.4
    x = np.tan(np.arccos(cos_mid))
    mid = np.array([[x, 0.0, 0.0]])
    ratio = point_irradiance(mid, UP[None], spot)[0, 0] / point_irradiance(mid, UP[None], point)[0, 0]
    assert np.isclose(ratio, 0.5, atol=1e-9), ratio


def test_sun_is_strength_times_cosine():
    sun = Light("SUN", color=[2.0, 2.0, 2.0], direction=[0.0, -np.sin(0.3), -np.cos(0.3)])
    n = np.array([UP, [0.0, 1.0, 0.0], -UP])
    E = sun_irradiance(n, sun)[:, 0]
    assert np.allclose(E, [2.0 * np.cos(0.3), 2.0 * np.sin(0.3), 0.0])


@pytest.mark.parametrize("tilt", [0.0, 0.7, 1.4, 2.0])
def test_area_light_matches_numerical_integral_with_horizon(tilt):
    """A 1 x 1 quad facing down at height 0.5, receivers tilted so that part
    of it lies below their horizon (tilt > ~0.4)."""
    corners = np.array([[-0.5, -0.5, 0.5], [-0.5, 0.5, 0.5], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5]])
    light = Light("AREA", color=[1.0, 1.0, 1.0], position=[0, 0, 0.5], direction=[0, 0, -1], corners=corners)
    p = np.array([[0.0, 0.0, 0.0], [0.3, 0.1, 0.1], [0.9, -0.4, 0.2]])
    n = np.tile([np.sin(tilt), 0.0, np.cos(tilt)], (3, 1))
    got = polygon_irradiance(p, n, light)
    want = _numerical_polygon(p, n, corners, np.ones(3))
    assert np.allclose(got, want, rtol=2e-3, atol=1e-6), (got[:, 0], want[:, 0])


def test_area_light_is_one_sided_and_tends_to_pi_l():
    big = 1e4
    corners = np.array([[-big, -big, 1.0], [-big, big, 1.0], [big, big, 1.0], [big, -big, 1.0]])
    light = Light("AREA", color=[1.0, 1.0, 1.0], position=[0, 0, 1.0], direction=[0, 0, -1], corners=corners)
    assert np.isclose(polygon_irradiance(np.zeros((1, 3)), UP[None], light)[0, 0], np.pi, rtol=1e-3)
    behind = polygon_irradiance(np.array([[0.0, 0.0, 2.0]]), -UP[None], light)
    assert behind[0, 0] == 0.0


def test_ellipse_polygon_has_the_ellipse_area():
    c = ellipse_corners(np.zeros(3), np.array([2.0, 0, 0]), np.array([0, 0.5, 0]))
    x, y = c[:, 0], c[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert np.isclose(area, np.pi * 2.0 * 0.5, rtol=1e-12)


def test_hemispherical_transmittance():
    assert np.isclose(hemispherical_transmittance(1.0), 1.0)
    mu = np.linspace(0, 1, 200001)
    f = F_t(1.3, mu) * mu
    trapezoid = 2.0 * np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(mu))
    assert np.isclose(hemispherical_transmittance(1.3), trapezoid, rtol=1e-6)
    assert 0.85 < hemispherical_transmittance(1.3) < 0.95


def test_uniform_environment_gives_pi_l():
    n = np.array([UP, [1.0, 0.0, 0.0]])
    assert np.allclose(ambient_irradiance(n, [0.5, 1.0, 2.0]), np.pi * np.array([0.5, 1.0, 2.0]))


def test_sh_irradiance_is_exact_for_a_linear_environment():
    """L(w) = 1 + 0.5 w_z: SH up to l = 1 represent it exactly, so E(n) =
    pi + (2 pi / 3) 0.5 n_z (Ramamoorthi and Hanrahan 2001)."""
    H, W = 256, 512
    theta = (np.arange(H) + 0.5) / H * np.pi
    L = np.repeat((1.0 + 0.5 * np.cos(theta))[:, None, None], W, axis=1) * np.ones(3)
    coeffs = sh9_from_equirect(L)
    n = np.array([UP, -UP, [1.0, 0.0, 0.0]])
    E = sh9_irradiance(n, coeffs)[:, 0]
    want = np.pi + (2.0 * np.pi / 3.0) * 0.5 * n[:, 2]
    assert np.allclose(E, want, rtol=1e-4), (E, want)


@pytest.mark.parametrize(
    ("u", "direction"), [(0.0, [-1, 0, 0]), (0.25, [0, 1, 0]), (0.5, [1, 0, 0]), (0.75, [0, -1, 0])]
)
def test_environment_direction_convention(u, direction):
    """A bright patch at column fraction u of the horizon lights normals along
    Blender's direction for u, and not the opposite ones."""
    H, W = 64, 128
    img = np.zeros((H, W, 3))
    col = int(u * W) % W
    img[H // 2 - 4 : H // 2 + 4, [(col - 2) % W, (col - 1) % W, col, (col + 1) % W]] = 1.0
    n = np.array([direction, np.negative(direction)], dtype=np.float64)
    E = sh9_irradiance(n, sh9_from_equirect(img))[:, 0]
    assert E[0] > 5 * max(E[1], 1e-9), E


def _two_plates():
    """A lower plate (z = 0, 6 x 6) under an upper one (z = 1, 2 x 2)."""
    v0, f0 = _grid(24, 3.0, 0.0)
    v1, f1 = _grid(8, 1.0, 1.0)
    return np.concatenate([v0, v1]), np.concatenate([f0, f1 + len(v0)])


def test_sun_shadow_of_a_plate():
    vertices, faces = _two_plates()
    p = np.array([[0.0, 0.0, 0.0], [0.5, -0.5, 0.0], [2.0, 0.0, 0.0], [0.0, -2.5, 0.0], [0.1, 0.2, 1.0]])
    n = np.tile(UP, (len(p), 1))
    vis = visibility_directional(p, n, vertices, faces, [0.0, 0.0, -1.0], 256)
    assert np.allclose(vis, [0, 0, 1, 1, 1]), vis


def test_point_shadow_of_a_plate():
    """Light at height 3 above the centre: the 2 x 2 plate at height 1 shadows
    |x|, |y| < 1.5 on the floor."""
    vertices, faces = _two_plates()
    p = np.array([[0.0, 0.0, 0.0], [1.3, 1.3, 0.0], [1.8, 0.0, 0.0], [-2.5, 2.5, 0.0], [0.4, -0.3, 1.0]])
    n = np.tile(UP, (len(p), 1))
    vis = visibility_point(p, n, vertices, faces, [0.0, 0.0, 3.0], 256)
    assert np.allclose(vis, [0, 0, 1, 1, 1]), vis


def _sphere(n_theta=24, n_phi=48):
    th = np.linspace(0, np.pi, n_theta + 1)
    ph = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    idx = np.arange(v.shape[0]).reshape(n_theta + 1, n_phi)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = idx[1:], np.roll(idx[1:], -1, axis=1)
    f = np.concatenate([np.stack([a, c, d], -1).reshape(-1, 3), np.stack([a, d, b], -1).reshape(-1, 3)])
    return v, f


@pytest.mark.parametrize("kind", ["SUN", "POINT"])
def test_convex_object_does_not_shadow_its_lit_side(kind):
    """No shadow acne: every face of a sphere turned towards the light is fully
    lit, and the terminator is the only place with partial visibility."""
    v, f = _sphere()
    if kind == "SUN":
        light = Light("SUN", color=[1, 1, 1], direction=[0.3, 0.2, -1.0] / np.linalg.norm([0.3, 0.2, -1.0]))
    else:
        light = Light("POINT", color=[1, 1, 1], position=[0.5, -0.4, 4.0])
    no_shadow = face_irradiance(v, f, [light], shadow_resolution=0)
    shadowed = face_irradiance(v, f, [light], shadow_resolution=256)
    lit = no_shadow[:, 0] > 0.15 * no_shadow[:, 0].max()
    assert np.allclose(shadowed[lit], no_shadow[lit]), np.min(shadowed[lit, 0] / no_shadow[lit, 0])


def test_shadow_switch_and_face_irradiance():
    vertices, faces = _two_plates()
    light = Light("POINT", color=[4 * np.pi] * 3, position=[0.0, 0.0, 3.0])
    unshadowed = Light("POINT", color=[4 * np.pi] * 3, position=[0.0, 0.0, 3.0], use_shadow=False)
    E_on = face_irradiance(vertices, faces, [light])
    E_off = face_irradiance(vertices, faces, [unshadowed])
    centroid = vertices[faces].mean(axis=1)
    under = (np.abs(centroid[:, 0]) < 1.2) & (np.abs(centroid[:, 1]) < 1.2) & (centroid[:, 2] < 0.5)
    assert np.all(E_on[under] == 0) and np.all(E_off[under] > 0)
    E_env = face_irradiance(vertices, faces, [], environment=[1.0, 1.0, 1.0], eta=1.3)
    assert np.allclose(E_env, np.pi * hemispherical_transmittance(1.3))
    with pytest.raises(ValueError, match="environment"):
        face_irradiance(vertices, faces, [], environment=np.ones(4))


def test_bad_lights_are_refused():
    with pytest.raises(ValueError, match="kind"):
        Light("HEMI", color=[1, 1, 1])
    with pytest.raises(ValueError, match="finite"):
        Light("POINT", color=[np.nan, 1, 1])
    with pytest.raises(ValueError, match="corners"):
        Light("AREA", color=[1, 1, 1])


def test_light_key_tells_changes_apart():
    a = Light("POINT", color=[1, 1, 1], position=[0, 0, 1])
    b = Light("POINT", color=[1, 1, 1], position=[0, 0, 1])
    c = Light("POINT", color=[1, 1, 1], position=[0, 0, 1.0001])
    assert a.key() == b.key() and a.key() != c.key()


def test_degenerate_triangles_receive_nothing():
    v, f = _grid(4, 1.0)
    v = np.concatenate([v, [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]])
    f = np.concatenate([f, [[len(v) - 3, len(v) - 2, len(v) - 1]]])  # collinear: no normal
    E = face_irradiance(v, f, [Light("SUN", color=[1, 1, 1], direction=[0, 0, -1])], environment=[0.1, 0.1, 0.1])
    assert np.all(np.isfinite(E))
    assert np.all(E[-1] == 0) and np.allclose(E[:-1], 1.0 + 0.1 * np.pi)


@pytest.mark.parametrize("perspective", [False, True])
def test_rasterizer_matches_a_texel_by_texel_reference(perspective):
    """Random triangles from sub-texel to map-sized, against testing every
    texel centre against every triangle (plus each centroid's texel)."""
    from addon.solver.irradiance import _rasterize_depth

    rng = np.random.default_rng(4)
    res, T = 32, 60
    centre = rng.uniform(-2, res + 2, size=(T, 1, 2))
    size = 10 ** rng.uniform(-1, 1.3, size=(T, 1, 1))
    xy = centre + size * rng.normal(size=(T, 3, 2))
    depth = rng.uniform(1.0, 5.0, size=(T, 3))
    q = 1.0 / depth if perspective else depth
    x, y = xy[:, :, 0].ravel(), xy[:, :, 1].ravel()
    faces = np.arange(3 * T).reshape(T, 3)
    got = _rasterize_depth(x, y, q.ravel(), faces, res, perspective)
    want = np.full((res, res), np.inf)
    J, I = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5, indexing="ij")
    for t in range(T):
        (ax, ay), (bx, by), (cx, cy) = xy[t]
        det = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if abs(det) < 1e-9:
            continue
        l1 = ((I - ax) * (cy - ay) - (J - ay) * (cx - ax)) / det
        l2 = ((bx - ax) * (J - ay) - (by - ay) * (I - ax)) / det
        inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1)
        w = (1 - l1 - l2) * q[t, 0] + l1 * q[t, 1] + l2 * q[t, 2]
        d = 1.0 / w if perspective else w
        want = np.where(inside, np.minimum(want, d), want)
        ci, cj = int(np.floor((ax + bx + cx) / 3)), int(np.floor((ay + by + cy) / 3))
        if 0 <= ci < res and 0 <= cj < res:
            c = q[t].mean()
            want[cj, ci] = min(want[cj, ci], 1.0 / c if perspective else c)
    finite = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), finite)
    assert np.allclose(got[finite], want[finite], rtol=1e-4)
