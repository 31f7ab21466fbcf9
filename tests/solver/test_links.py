import numpy as np
import pytest

import addon.solver.links as lk
from addon.solver import Material
from addon.solver.evaluate import gather, irradiance_moments, pull_up, push_down, seen_irradiance
from addon.solver.hierarchy import node_geometry
from addon.solver.hierarchy_clusters import build_cluster_tree

from .meshes import ball, grid


@pytest.mark.parametrize("tolerance", [0.02, 0.3])
def test_links_cover_every_pair_of_leaves_once(tolerance):
    """Link completeness with a constant kernel: with the coefficient of
    every link set to its emitter's area (no gradients), the gather must give
    every leaf the total area exactly."""
    v, f = ball(3)
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    m = Material.preset("marble")
    far, _, near, _ = lk.refine(tree, g, m, lk.Oracle.from_tolerance(tolerance))
    n, L = tree.n_nodes, tree.n_leaves
    ones = np.ones((3, n))
    # As the solver gathers: cluster receivers with gradients (here zero),
    # leaf receivers (far and near) the value only.
    cluster = far[far[:, 0] >= L]
    coef = np.zeros((7, 3, cluster.shape[0]))
    coef[0] = g.area[cluster[:, 1]]
    acc = gather(cluster[:, 0], cluster[:, 1], coef, ones, np.zeros((n, 7, 3)))
    B = push_down(tree, g, acc, g.normal[:L])
    leaf = np.concatenate([far[far[:, 0] < L], near])
    leaf_rows = (g.area[leaf[:, 1], None] * np.ones(3)).T[None]
    B += gather(leaf[:, 0], leaf[:, 1], leaf_rows, ones, np.zeros((L, 1, 3)))[:, 0]
    np.testing.assert_allclose(B, g.area[tree.root], rtol=1e-12)
    assert near.shape[0] < tree.n_leaves**2 / 4  # and the hierarchy did link far pairs coarsely


@pytest.mark.parametrize("c", [1, 7])
def test_gather_sums_each_receivers_links(monkeypatch, c):
    """Both gathers (sorted by receiver, in chunks smaller than a receiver's
    run; and unsorted) against a dense sum over a random link set."""
    import addon.solver.evaluate as ev

    monkeypatch.setattr(ev, "_CHUNK", 7 * c)
    rng = np.random.default_rng(3)
    n, k = 40, 900
    recv, emit = np.sort(rng.integers(0, n, k)), rng.integers(0, n, k)
    rows = rng.random((c, 3, k)).astype(np.float32)
    E = rng.random((3, n)).astype(np.float32)
    dense = np.zeros((n, c, 3))
    np.add.at(dense, recv, (rows * E[:, emit]).transpose(2, 0, 1))
    starts = np.flatnonzero(np.r_[True, recv[1:] != recv[:-1]])
    for s in (starts, None):
        out = gather(recv, emit, rows, E, np.zeros((n, c, 3)), s)
        np.testing.assert_allclose(out, dense, rtol=1e-5)


def test_pull_up_is_the_area_weighted_average():
    v, f = grid(6)
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    E = np.random.default_rng(1).random((len(f), 3))
    En = pull_up(tree, g, E)
    area = g.area[np.argsort(tree.order)]  # per face
    np.testing.assert_allclose(En[tree.root], (area[:, None] * E).sum(0) / area.sum())
    np.testing.assert_allclose(En[: tree.n_leaves], E[tree.order])


def test_irradiance_moments_are_first_moments():
    """Against the sums over each node's faces, about its centroid; zero at
    leaves and under an even light."""
    v, f = grid(6)
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    E = np.random.default_rng(1).random((len(f), 3))
    mu = irradiance_moments(tree, g, E)
    area = g.area[np.argsort(tree.order)]
    x = v[f].mean(axis=1)
    for node in range(tree.n_nodes):
        faces = tree.order[tree.leaf_lo[node] : tree.leaf_hi[node]]
        want = np.einsum("k,kc,kj->cj", area[faces], E[faces], x[faces] - g.centroid[node]) / g.area[node]
        np.testing.assert_allclose(mu[node], 0.0 if node < tree.n_leaves else want, atol=1e-12 * np.abs(want).max())
    assert np.abs(mu).max() > 0.1
    np.testing.assert_allclose(irradiance_moments(tree, g, np.ones_like(E)), 0.0, atol=1e-12)


def test_seen_irradiance_follows_the_kernel_across_a_cluster():
    """A cluster of two points, one lit, seen by a receiver on their line,
    far and near (0.6 mm): the first moment moves its irradiance to the
    real pole's kernel-weighted sum of its points' (``F(r) E / F(d)``,
    ``F`` at ``s = sqrt(r^2 + z_r^2)``) to first order: within a fifth of
    the mean's error (at 0.6 mm, 0.09-0.12 of it; the rest is of second
    order); a receiver at the cluster's centroid sees its mean."""
    m = Material.preset("marble")
    sigma, z2 = m.sigma_tr, m.z_r**2
    pole = np.array([sigma, z2], np.float32)

    def F(r):
        s = np.sqrt(r**2 + z2)
        return (1.0 + sigma * s) * np.exp(-sigma * s) / s**3

    h = 0.05  # the points at d - h and d + h from the receiver along x
    E_points = np.array([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    mean = E_points.mean(axis=0)
    mu = 0.5 * (E_points[0] * -h + E_points[1] * h)  # per channel, along x
    for d in (8.0, 0.6, 0.0):
        moments = np.zeros((2, 16), np.float32)  # a leaf receiver at the origin, the cluster
        moments[1, 4] = d
        moments[1, 7::3] = mu
        E_mean = mean[:, None].astype(np.float32)
        seen = seen_irradiance(E_mean, np.array([0]), np.array([1]), moments, pole)[:, 0]
        if d == 0.0:
            np.testing.assert_allclose(seen, mean)
            continue
        exact = (F(d - h) * E_points[0] + F(d + h) * E_points[1]) / (2 * F(d))
        assert np.all(np.abs(seen - exact) < 0.2 * np.abs(mean - exact)), (d, seen, exact, mean)


def test_far_coefficients_match_the_form_factor_sum_where_far():
    """A far link's value and gradient against a direct sum of form factors
    over its emitter leaves, at receiver leaves displaced from the centroid."""
    from addon.solver import form_factor

    v, f = ball(4)
    tree = build_cluster_tree(v, f)
    tri = v[f]
    g = node_geometry(tree, tri)
    m = Material.preset("skimmilk")
    oracle = lk.Oracle.from_tolerance(0.05)
    far, cub, _, _ = lk.refine(tree, g, m, oracle)
    coef = np.zeros((7, 3, len(far)))
    for flag in (False, True):
        i = np.flatnonzero(cub == flag)
        coef[:, :, i] = lk.far_coefficients(tree, g, tri, far[i, 0], far[i, 1], flag, m)
    rng = np.random.default_rng(0)
    checked = 0
    for i in rng.permutation(len(far))[:200]:
        r, e = far[i]
        leaves = np.arange(tree.leaf_lo[r], tree.leaf_hi[r])
        emit = tree.order[tree.leaf_lo[e] : tree.leaf_hi[e]]
        if leaves.size * emit.size > 2000:
            continue
        x, N = g.centroid[leaves], g.normal[leaves]
        c = coef[:, :, i]
        val = c[0] + (x - g.centroid[r]) @ c[1:4] + (N - g.normal[r]) @ c[4:7]
        rr, ee = np.repeat(np.arange(leaves.size), emit.size), np.tile(emit, leaves.size)
        exact = form_factor(tri[ee], x[rr], N[rr], m).reshape(leaves.size, emit.size, 3).sum(1)
        # The oracle's budget: a fraction of the link, or of R_d total.
        budget = np.maximum(oracle.relative * exact, oracle.absolute * m.total_diffuse_reflectance)
        assert np.all(np.abs(val - exact) <= budget), np.max(np.abs(val - exact) / budget)
        checked += 1
    assert checked > 50


@pytest.mark.parametrize("light", ["uniform", "sun"])
def test_magnitude_aware_oracle_beats_the_solid_angle_oracle(light):
    """With fewer links than the paper's oracle (section 5.2, e1 = e2 =
    0.2) uses, the default oracle's largest error is smaller by more than a
    third, on a 2K-triangle ball. (Measured: 195K links and 5.0e-4 against
    232K and 8.5e-4 under uniform light; 1.0e-3 against 2.3e-3 under the
    sun. At e = 0.3 the paper's oracle takes 190K links and errs 1.6e-3 and
    3.9e-3. On the 512-triangle ball, mostly near links, the paper's oracle
    errs less under uniform light, 1.5e-4 against 2.5e-4 at 48K links; an
    earlier version of this test found the opposite there under the sun
    only, where an emitter's error from its geometry and the one from the
    sun's gradient across it, not then accounted for, happened to cancel.)"""
    from addon.solver import SubsurfaceSolver, brute_force_radiosity

    from .meshes import sun

    v, f = ball(4)
    m = Material.preset("marble")
    E = np.ones((len(f), 3)) if light == "uniform" else sun(v, f)
    R = brute_force_radiosity(v, f, E, m)

    def solve(oracle):
        s = SubsurfaceSolver(v, f, m, mode="on-the-fly")
        s.oracle = oracle
        B = s.face_radiosity(E)
        return s.stats["links"], np.max(np.abs(B - R) / R)

    links_p, err_p = solve(lk.SolidAngleOracle(0.2, 0.2))
    links_o, err_o = solve(lk.Oracle.from_tolerance(0.1))
    assert links_o < links_p and err_o < err_p / 1.5, (links_p, err_p, links_o, err_o)


@pytest.mark.parametrize("kernels", [True, False])
def test_turned_gradients_follow_a_rotation_and_refuse_an_undefined_frame(monkeypatch, kernels):
    """Two links to a cluster receiver at the origin (normal +z): one from an
    emitter off to the side, one from an emitter straight above it with the
    same normal (a frame about the normal that nothing fixes). After all
    three nodes turn by R, the first link's gradients are R times what they
    were; the second is refused and left alone; a third link whose ends did
    not move is left alone."""
    from types import SimpleNamespace

    from addon.solver import compiled
    from addon.solver.hierarchy import NodeGeometry

    if kernels and not compiled.ENABLED:
        pytest.skip("numba is not importable here: the numpy code is tested by the other case")
    monkeypatch.setattr(compiled, "ENABLED", kernels)

    def geometry(centroid, normal):
        n = len(centroid)
        return NodeGeometry(np.ones(n), centroid, normal, np.ones(n), np.ones(n), np.zeros((n, 6)), np.zeros(n))

    c0 = np.array([[0.0, 0.0, 0.0], [10.0, 2.0, 1.0], [0.0, 0.0, 8.0], [30.0, 0.0, 0.0]])
    n0 = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    a = 0.7
    R = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    c1, n1 = c0 @ R.T, n0 @ R.T
    c1[3], n1[3] = c0[3], n0[3]
    rng = np.random.default_rng(1)
    coef = rng.normal(size=(7, 3, 3)).astype(np.float32)
    links = SimpleNamespace(
        bounds=np.array([0, 3, 3, 3, 3, 3]), recv=np.array([0, 0, 3]), emit=np.array([1, 2, 3]),
        dead=np.zeros(3, dtype=bool), cluster_coef=coef.copy(),
    )  # fmt: skip
    then = lk.components(geometry(c0, n0), np.float32)
    moved = np.array([True, True, True, False])
    bad = lk.turn_gradients(links, lk.components(geometry(c1, n1)), then, moved)
    assert bad.tolist() == [False, True, False]
    for block in (slice(1, 4), slice(4, 7)):
        np.testing.assert_allclose(links.cluster_coef[block, :, 0], R @ coef[block, :, 0], atol=1e-6)
    np.testing.assert_array_equal(links.cluster_coef[0], coef[0])
    np.testing.assert_array_equal(links.cluster_coef[:, :, 1:], coef[:, :, 1:])


def _near_pairs(v, f, m):
    """A ball's near links (receivers, emitters) and its tree."""
    tree = build_cluster_tree(v, f)
    g = node_geometry(tree, v[f])
    _, _, near, _ = lk.refine(tree, g, m, lk.Oracle.from_tolerance(0.1))
    return tree, near[:, 0], near[:, 1]


def _exact_and_estimate(tree, v, f, r, e, m):
    """Near coefficients (3, k) converged (form-factor tolerance 1e-6), their
    estimates (``near_estimate``) and what it reads, at vertices ``v``."""
    tri = v[f]
    g = node_geometry(tree, tri)
    rows = np.take(tri, tree.order, axis=0).reshape(-1, 9).astype(np.float32)
    exact = lk.near_coefficients(tree, tri, g, r, e, m, 1e-6)
    return exact, lk.near_estimate(g, rows, r, e, m), (g, rows)


@pytest.mark.parametrize("preset", ["marble", "skin1"])
def test_near_estimate_follows_the_form_factor(preset):
    """Where a near link's estimate reads its coefficient within
    ``NEAR_FIT`` (``near_reference``), it tracks the coefficient's change
    under a smooth deformation of every vertex (4% strain at most) within
    half of it, so the coefficient then times the estimate's ratio stays
    within the staleness limit of the converged form factor at the new
    geometry while the change is within it (and within 2e-3 for marble,
    where the coefficients moved by up to several percent)."""
    v, f = ball(5)
    m = Material.preset(preset)
    tree, r, e = _near_pairs(v, f, m)
    F0, G0, (g, rows) = _exact_and_estimate(tree, v, f, r, e, m)
    reference = lk.near_reference(g, rows, r, e, F0.astype(np.float32), m)
    fit = reference[0, 0] > 0
    assert np.array_equal(reference[0][:, fit], G0[:, fit]) and np.all(reference[0][:, ~fit] == 0)
    # Skin's diffusion length is short against these triangles: none follow.
    assert fit.mean() > 0.1 if preset == "marble" else fit.mean() < 0.01
    w = v + 0.5 * np.sin((v - v.mean(axis=0))[:, [1, 2, 0]] / 12.0 + 0.9)
    F1, _, now = _exact_and_estimate(tree, w, f, r, e, m)
    actual = np.max(np.abs(F1 - F0) / F0, axis=0)
    assert np.percentile(actual, 90) > 0.01
    coef = np.zeros((3, r.size), np.float32)
    change = lk.near_estimate(*now, r, e, m, reference, coef)
    assert np.all(np.isinf(change[~fit]))
    assert np.all(np.abs(change[fit] - actual[fit]) <= 0.5 * actual[fit] + 2e-4)
    followed = np.max(np.abs(coef[:, fit] - F1[:, fit]) / F1[:, fit], axis=0, initial=0.0)
    kept = change[fit] <= 0.01
    assert np.all(followed[kept] < 0.01)
    if preset == "marble":
        assert followed.max() < 2e-3 < actual[fit].max()


def test_near_estimate_of_a_collapsed_emitter():
    """A near link whose emitter collapsed (two corners on one point) reads a
    change of 100% or more (it is recomputed; the form factor of a line is
    zero); never NaN. The changes of links between other triangles stay
    finite."""
    v, f = ball(3)
    m = Material.preset("marble")
    tree, r, e = _near_pairs(v, f, m)
    F0, G0, _ = _exact_and_estimate(tree, v, f, r, e, m)
    w = v.copy()
    leaf = int(e[0])
    a, _, c = f[tree.order[leaf]]
    w[c] = w[a]
    F1, G1, now = _exact_and_estimate(tree, w, f, r, e, m)
    coef = np.full((3, r.size), -1.0, np.float32)
    change = lk.near_estimate(*now, r, e, m, np.stack([G0, F0]).astype(np.float32), coef)
    # Every triangle with corners c and a collapsed, the one linked among them.
    tri = w[f][tree.order]
    collapsed = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) == 0.0
    assert collapsed[leaf] and collapsed.sum() == 2
    flat, either = collapsed[e], collapsed[r] | collapsed[e]
    assert not np.isnan(change).any() and np.all(change[flat] > 0.99) and np.isfinite(change[~either]).all()
    # No estimate (NaN, the coefficient left as it was), or one whose
    # rounding (the compiled code's fused products) left it near zero.
    none = np.isnan(G1[0])
    assert np.all(np.isinf(change[flat & none])) and np.all(coef[:, flat & none] == -1.0)
    assert np.all(np.abs(coef[:, flat & ~none]) <= 1e-5 * F0[:, flat & ~none])
    assert np.all(F1[:, flat] <= 1e-5 * F0[:, flat])
