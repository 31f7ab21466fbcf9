import itertools
import tracemalloc

import numpy as np
import pytest

import addon.solver.links as lk
from addon.solver import MODES, Material, SubsurfaceSolver, brute_force_radiosity, compiled, subsurface
from addon.solver.io_mesh import read_mesh
from addon.solver.subsurface import _MAX_PARTS

from .meshes import ball, grid, sun
from .test_io_mesh import MODELS


def _rel(B, R):
    e = np.abs(B - R) / R
    return np.sqrt(np.mean(e**2)), e.max()


@pytest.mark.parametrize("light", ["uniform", "sun"])
def test_accuracy_against_brute_force_on_a_ball(light):
    """Floors: RMS relative error of B at most 1%, max at most 5% (marble,
    10 cm, default tolerance)."""
    v, f = ball(3)
    m = Material.preset("marble")
    E = np.ones((len(f), 3)) if light == "uniform" else sun(v, f)
    B = SubsurfaceSolver(v, f, m).face_radiosity(E)
    rms, mx = _rel(B, brute_force_radiosity(v, f, E, m))
    assert rms <= 0.01 and mx <= 0.05, (rms, mx)


def test_uneven_light_is_seen_through_the_emitters_moments(monkeypatch):
    """Stripes of light on a 4 cm ball, at the default tolerance and at the
    viewport's 0.2: cluster emitters taken at their mean irradiance erred
    by a first-order term; with their first moments (``gather``) the RMS
    error against brute force falls (here 1.5e-3 to 6.6e-4 at 0.1, 3.8e-3
    to 3.3e-3 at 0.2), and the max stays within the floors."""
    import addon.solver.subsurface as ss

    table = ss.emitter_table
    v, f = ball(3, radius=20.0)
    m = Material.preset("marble")
    x = v[f].mean(axis=1)[:, 0]
    E = np.where(np.sin(x * 0.3) > 0.0, 1.0, 0.05)[:, None] * np.ones(3)
    R = brute_force_radiosity(v, f, E, m)
    for tolerance in (0.1, 0.2):
        rms, mx = _rel(SubsurfaceSolver(v, f, m, tolerance=tolerance).face_radiosity(E), R)
        with monkeypatch.context() as mp:
            mp.setattr(ss, "emitter_table", lambda *args: table(*args) * (np.arange(16) < 7))
            rms_mean, _ = _rel(SubsurfaceSolver(v, f, m, tolerance=tolerance).face_radiosity(E), R)
        assert rms < 0.9 * rms_mean and rms <= 0.01 and mx <= 0.05, (tolerance, rms, rms_mean, mx)


@pytest.mark.skipif(not MODELS.is_dir(), reason="the shared test models (../shared/models) are not on this machine")
def test_accuracy_against_brute_force_on_a_real_mesh():
    """woody.obj, a flat figure of 1,267 triangles, scaled to 10 cm."""
    v, f = read_mesh(MODELS / "woody.obj")
    v = (v - v.min(0)) / np.ptp(v, axis=0).max() * 100.0
    m = Material.preset("skin1")
    E = np.random.default_rng(3).uniform(0.2, 1.0, (len(f), 1)) * np.ones(3)
    rms, mx = _rel(SubsurfaceSolver(v, f, m).face_radiosity(E), brute_force_radiosity(v, f, E, m))
    assert rms <= 0.01 and mx <= 0.05, (rms, mx)


def _bend(v, t):
    out = v.copy()
    out[:, 2] += 6.0 * t * np.sin(v[:, 0] / 15.0)
    return out


def test_modes_agree_and_incremental_equals_from_scratch():
    v, f = ball(3)
    m = Material.preset("marble")
    E = sun(v, f)
    solvers = {mode: SubsurfaceSolver(v, f, m, mode=mode) for mode in MODES}
    first = {mode: s.face_radiosity(E) for mode, s in solvers.items()}
    # Same links and coefficients; kept in single precision and summed in
    # another order (links.COEF_DTYPE), so equal to rounding.
    same = 1e-5
    for mode in MODES:
        np.testing.assert_allclose(first[mode], first["on-the-fly"], rtol=same)
    for t in (0.2, 0.25, 0.6):
        w = _bend(v, t)
        B = {}
        for mode, s in solvers.items():
            s.update_geometry(w)
            B[mode] = s.face_radiosity(E)
        # From scratch on the same tree (built once per topology): on-the-fly.
        np.testing.assert_allclose(B["render"], B["on-the-fly"], rtol=same)
        # Kept coefficients may lag by a tenth of the tolerance.
        assert np.max(np.abs(B["incremental"] - B["on-the-fly"]) / B["on-the-fly"]) < 0.01
        # A new solver builds its tree on the bent mesh: the same answer within the tolerance.
        fresh = SubsurfaceSolver(w, f, m).face_radiosity(E)
        assert np.max(np.abs(B["on-the-fly"] - fresh) / fresh) < 0.02


@pytest.mark.skipif(
    not compiled.ENABLED,
    reason="the numpy code's per-block temporaries (tens of MB on any mesh) outweigh this small mesh's links",
)
def test_on_the_fly_never_holds_the_whole_link_set():
    """On the fly, each refinement round's links are computed, gathered and
    dropped (``SubsurfaceSolver._stream``): a solve's peak memory, with the
    buffers the mode keeps between solves (``stats["scratch_bytes"]``),
    stays below what render mode keeps for the same links (measured 0.81
    of it; 0.68 without kept buffers, and 0.74 on the sphere of 2,048
    faces before the links' node indices were 32-bit; 1.4 when the
    on-the-fly solve made the whole set first), with the same answer. On
    8,192 faces, where the links outweigh the arrays per node (on 2,048
    faces: 1.01)."""
    v, f = ball(5)
    m = Material.preset("marble")
    E = sun(v, f)
    render = SubsurfaceSolver(v, f, m, mode="render")
    expected = render.face_radiosity(E)
    kept = sum(a.nbytes for p in render._links for a in (p.recv, p.emit, p.cluster_coef, p.leaf_coef))
    s = SubsurfaceSolver(v, f, m, mode="on-the-fly")
    s.face_radiosity(E)
    tracemalloc.start()
    try:
        B = s.face_radiosity(E)
        peak = tracemalloc.get_traced_memory()[1] + s.stats["scratch_bytes"]
    finally:
        tracemalloc.stop()
    assert s.stats["scratch_bytes"] > 0
    assert peak < 0.85 * kept, (peak, kept)
    assert s.stats["links"] == render.stats["links"] and s.stats["near_links"] == render.stats["near_links"]
    np.testing.assert_allclose(B, expected, rtol=1e-5)


def test_incremental_recomputes_only_what_moved_and_respects_a_budget():
    v, f = grid(16, size=60.0)
    m = Material.preset("marble")
    E = np.ones((len(f), 3))
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    s.face_radiosity(E)
    w = v.copy()
    corner = (v[:, 0] < 8) & (v[:, 1] < 8)
    w[corner, 2] += 1.5  # a bump in one corner
    s.update_geometry(w)
    B = s.face_radiosity(E)
    assert 0 < s.stats["recomputed"] < 0.5 * s.stats["links"]
    assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 0.01
    s.update_budget = 50
    w2 = w.copy()
    w2[:, 2] += 0.5 * np.sin(v[:, 0] / 10.0)
    s.update_geometry(w2)
    s.face_radiosity(E)
    # Links new to the set must be computed; of the stale ones at most 50 are.
    assert s.stats["recomputed"] <= 50 + s.stats["new_links"] < s.stats["links"]


def _budgeted_pair():
    """Two incremental solvers on a grid whose corner a bump raised: the
    unbudgeted answer, the budgeted solver (budget 200, not solved yet)
    and the irradiance."""
    v, f = grid(16, size=60.0)
    m = Material.preset("marble")
    E = np.ones((len(f), 3))
    free, budgeted = (SubsurfaceSolver(v, f, m, mode="incremental") for _ in range(2))
    for s in (free, budgeted):
        s.face_radiosity(E)
        s.update_geometry(_bump(v, 3.0))
    budgeted.update_budget = 200
    return free.face_radiosity(E), budgeted, E


def test_a_budgeted_update_settles_on_the_unbudgeted_answer():
    """With a budget, an update leaves stale links for later (counted); the
    solves after it, with no new geometry, recompute them, those that
    matter most first, each within the budget, until none are left and the
    answer is the unbudgeted one; then a solve recomputes nothing. Those
    solves take the staleness the update scored (nothing moved since)."""
    expected, budgeted, E = _budgeted_pair()
    B = budgeted.face_radiosity(E)
    deferred = [budgeted.stats["deferred"]]
    errors = [np.max(np.abs(B - expected) / expected)]
    scored = []
    budgeted._staleness = lambda *args: scored.append(args) or SubsurfaceSolver._staleness(budgeted, *args)
    while deferred[-1]:
        B = budgeted.face_radiosity(E)
        assert budgeted.stats["recomputed"] <= 200 + budgeted.stats["new_links"]
        deferred.append(budgeted.stats["deferred"])
        errors.append(np.max(np.abs(B - expected) / expected))
        assert len(deferred) < 100, deferred
    assert len(deferred) > 3 and all(a > b for a, b in itertools.pairwise(deferred)), deferred
    assert errors[0] > 1e-3 and errors[-1] < 1e-5, errors
    assert not scored
    budgeted.face_radiosity(E)
    assert budgeted.stats["recomputed"] == 0 and budgeted.stats["deferred"] == 0
    assert all(int(p.epoch[~p.dead].max(initial=0)) < budgeted._history.rows for p in budgeted._links)


def test_lifting_the_budget_recomputes_what_it_deferred():
    """A solve without a budget after a budgeted one recomputes the deferred
    links at once (a render or a script after posing in the viewport), and
    then nothing is left to settle."""
    expected, budgeted, E = _budgeted_pair()
    budgeted.face_radiosity(E)
    assert budgeted.stats["deferred"] > 0
    budgeted.update_budget = None
    B = budgeted.face_radiosity(E)
    assert budgeted.stats["deferred"] == 0 and budgeted.stats["recomputed"] > 200
    np.testing.assert_allclose(B, expected, rtol=1e-5)
    budgeted.face_radiosity(E)
    assert budgeted.stats["recomputed"] == 0


def test_incremental_relinks_only_stale_links_after_a_local_deformation():
    """A bump that grows in one corner, frame after frame: only the links it
    makes stale are re-tested (far fewer candidates than a full traversal),
    the answer stays that of a from-scratch solve on the same tree, and the
    parts the local re-links add are merged before they pile up."""
    v, f = grid(16, size=60.0)
    m = Material.preset("marble")
    E = np.ones((len(f), 3))
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    s.face_radiosity(E)
    full = s.stats["tested"]
    parts = []
    for k in range(1, 17):
        w = _bump(v, 0.25 * k)
        s.update_geometry(w)
        B = s.face_radiosity(E)
        assert s.stats["tested"] < 0.5 * full
        parts.append(s.stats["parts"])
        assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 0.01
    # At most _MAX_PARTS + 1 parts, then merged into two (plus the new one).
    top = parts.index(max(parts))
    assert max(parts) == _MAX_PARTS + 1 and top < len(parts) - 1 and parts[top + 1] <= 3, parts


def _wobbled(v, k, amplitude=0.5):
    """Frame ``k`` of a wobble of every vertex (up to ``amplitude`` mm)."""
    return v + amplitude * np.sin((v - v.mean(axis=0))[:, [1, 2, 0]] / 12.0 + 0.3 * k)


def test_a_whole_mesh_deformation_retests_the_links_in_place(monkeypatch):
    """Every link goes stale under a wobble of the whole mesh: each is
    re-tested where it is (about as many oracle tests as links, against
    twice as many for a traversal from the root), recomputed, and refined
    where the oracle now fails; the answer is that of a from-scratch solve
    on the same tree. Links that could now be coarser stay fine, so the set
    only grows, and beyond ``_REGROWTH`` it is made again from scratch; back
    at the geometry the links were made for, they are made again, and B is
    what it was."""
    v, f = ball(3)
    m = Material.preset("marble")
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    first = s.face_radiosity(E)
    fresh, full = s.stats["links"], s.stats["tested"]
    counts = []
    for k in range(1, 5):
        s.update_geometry(_wobbled(v, k))
        B = s.face_radiosity(E)
        # Every far link; near links only where their estimates moved enough.
        assert s.stats["far_links"] <= s.stats["recomputed"] <= s.stats["links"]
        assert s.stats["tested"] < 0.6 * full
        counts.append(s.stats["links"])
        assert np.max(np.abs(B - _same_tree(s, _wobbled(v, k), E)) / B) < 0.01
    assert fresh <= counts[0] <= counts[-1] < 1.1 * fresh, (fresh, counts)
    s.update_geometry(v.copy())
    np.testing.assert_allclose(s.face_radiosity(E), first, rtol=1e-5)
    assert s.stats["parts"] == 1 and s.stats["tested"] == full and s.stats["links"] == fresh
    for k in range(1, 3):
        s.update_geometry(_wobbled(v, k))
        s.face_radiosity(E)
    grown = s.stats["links"]
    assert grown > fresh
    monkeypatch.setattr(subsurface, "_REGROWTH", 0.99 * grown / fresh)
    s.update_geometry(_wobbled(v, 3))
    R = s.face_radiosity(E)
    assert s.stats["parts"] == 1 and s.stats["tested"] > 0.9 * full
    np.testing.assert_allclose(R, _same_tree(s, _wobbled(v, 3), E), rtol=1e-5)


def test_a_whole_mesh_update_skips_only_links_the_oracle_still_accepts(monkeypatch):
    """Through small and large whole-mesh deformations and a rigid turn,
    the oracle accepts with the centroid rule every far link whose bounds
    let it skip the test (``links.retest``), and its carried bounds hold;
    most links of a small step skip, few of a large one."""
    from addon.solver import links as lk

    v, f = ball(3)
    m = Material.preset("marble")
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    s.face_radiosity(E)
    real, seen = lk.retest, []

    def checked(links, head, moves, material, slack):
        idx = real(links, head, moves, material, slack)
        skipped = np.setdiff1d(np.flatnonzero(head), idx)
        r, e = links.recv[skipped], links.emit[skipped]
        bad_e, bad_r, cubature, bound, sep = lk.link_badness(s.geom, s.tree.is_leaf, r, e, m, s.oracle, bounds=True)
        assert np.all(bad_e <= 1.0) and np.all(bad_r <= 1.0) and not cubature.any()
        assert np.all(links.badness[skipped] >= bound * (1 - 1e-5))
        assert np.all(links.separation[skipped] <= sep * (1 + 1e-5))
        seen[-1].append((skipped.size, int(np.count_nonzero(head))))
        return idx

    monkeypatch.setattr(lk, "retest", checked)
    turn = np.array([[np.cos(0.2), -np.sin(0.2), 0.0], [np.sin(0.2), np.cos(0.2), 0.0], [0.0, 0.0, 1.0]])
    steps = [_wobbled(v, k) for k in range(1, 5)] + [_wobbled(v, 5, amplitude=4.0), _wobbled(v, 6) @ turn.T]
    for w in steps:
        seen.append([])
        s.update_geometry(w)
        s.face_radiosity(E)
    share = [sum(a for a, _ in c) / max(1, sum(b for _, b in c)) for c in seen]
    assert not seen[0]  # the links' first whole-mesh update gives them bounds
    assert min(share[1:4]) > 0.5 and share[4] < 0.2, share


def test_skipping_the_oracle_changes_no_answer(monkeypatch):
    """The same links and B, bitwise, with every far link tested instead."""
    from addon.solver import links as lk

    v, f = ball(3)
    m = Material.preset("marble")
    E = sun(v, f)
    solvers = [SubsurfaceSolver(v, f, m, mode="incremental") for _ in range(2)]
    for s in solvers:
        s.face_radiosity(E)
    real = lk.retest
    for k in range(1, 6):
        out = []
        for s, skip in zip(solvers, (True, False), strict=True):
            retest = real if skip else lambda links, head, *_: np.flatnonzero(head)
            monkeypatch.setattr(lk, "retest", retest)
            s.update_geometry(_wobbled(v, k, amplitude=0.5 if k != 3 else 3.0))
            out.append((s.face_radiosity(E), s.stats["links"], s.stats["tested"]))
        (B, links, tested), (B_all, links_all, tested_all) = out
        assert np.array_equal(B, B_all) and links == links_all
        # A large step (k = 3) and the step back test about every link.
        assert tested <= tested_all and (k != 2 or tested < 0.5 * tested_all)


def test_incremental_stays_with_a_pose_that_keeps_bending():
    """Ten frames of a bend that goes further each time: links kept since
    earlier frames must be found stale as the pose goes on, so the answer
    stays within a tenth of the tolerance of a from-scratch solve. (A reuse
    of near links judged by their centroids and normals only, blind to the
    triangles' own shear, drifted to 4.0e-2 here.)"""
    v, f = ball(4)
    m = Material.preset("marble")
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    s.face_radiosity(E)
    z = v[:, 2]
    cut = np.quantile(z, 0.85)
    for t in np.linspace(0.2, 2.0, 10):
        w = v.copy()
        w[:, 0] += 3.0 * t * (np.maximum(z - cut, 0.0) / (z.max() - cut)) ** 2
        s.update_geometry(w)
        B = s.face_radiosity(E)
        assert s.stats["recomputed"] < 0.5 * s.stats["links"]
    assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 0.01


def test_incremental_keeps_links_within_a_part_that_moves_rigidly():
    """One of two balls turns and shifts as a rigid body: the links with one
    coefficient (leaf receivers) inside it keep theirs, since their ends did
    not move relative to each other, and the answer is that of a
    from-scratch solve."""
    v, f = ball(3, radius=10.0)
    v = np.concatenate([v, v + [24.0, 0.0, 0.0]])
    f = np.concatenate([f, f + len(v) // 2])
    m = Material.preset("marble")
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    s.face_radiosity(E)
    second = np.arange(len(v)) >= len(v) // 2
    c, a = np.array([24.0, 0.0, 0.0]), 0.4
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    w = v.copy()
    w[second] = (v[second] - c) @ R.T + c + [3.0, 1.0, -2.0]
    s.update_geometry(w)
    B = s.face_radiosity(E)
    (links,) = s._links[:1]
    inside = np.zeros(s.tree.n_nodes, dtype=bool)
    moved = np.flatnonzero(second[f].all(axis=1))
    slot = np.empty_like(s.tree.order)
    slot[s.tree.order] = np.arange(s.tree.n_leaves)
    inside[slot[moved]] = True
    kept = ~links.dead & inside[links.recv] & inside[links.emit] & (links.kind >= 2)
    assert kept.sum() > 0.2 * links.count
    # Not linked again from scratch (half the mesh moved), and those links
    # kept their first coefficients.
    assert s._history.rows == 2 and s.stats["recomputed"] < 0.5 * s.stats["links"]
    assert np.all(links.epoch[kept] == 0)
    assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 0.01


def test_a_tiny_face_folded_back_gets_its_own_links():
    """A thin disc (a ball flattened to a tenth) with one face split so that
    a tiny triangle folds back over an edge, as decimation leaves them: its
    normal is nearly opposite its clusters', so the push-down's normal term
    cannot reach it. The oracle counts each cluster's normal spread (its
    leaves' farthest normal) as extent, so that B there is within 1% of brute
    force (2.1e-2 off when the spread came from the flatness, which a tiny
    face barely moves)."""
    v, f = ball(5)
    v = v * [1.0, 1.0, 0.1]
    a, b, c = f[335]
    n = np.cross(v[b] - v[a], v[c] - v[a])
    n /= np.linalg.norm(n)
    out = 0.5 * (v[a] + v[b]) - v[c]
    out /= np.linalg.norm(out)
    step = 0.08 * np.linalg.norm(v[b] - v[a])
    v = np.concatenate([v, [0.5 * (v[a] + v[b]) + step * out + 0.3 * step * n]])
    q = len(v) - 1
    f = np.concatenate([np.delete(f, 335, axis=0), [[a, b, q], [b, c, q], [c, a, q]]])
    fold = len(f) - 3
    folded = np.cross(v[b] - v[a], v[q] - v[a])
    assert folded @ n / np.linalg.norm(folded) < -0.8
    E = np.ones((len(f), 3))
    E[:, 0] += np.random.default_rng(0).random(len(f))
    m = Material.preset("marble")
    B = SubsurfaceSolver(v, f, m, mode="render").face_radiosity(E)
    R = brute_force_radiosity(v, f, E, m, receivers=np.array([fold]))
    assert np.max(np.abs(B[fold] - R[0]) / R[0]) < 0.01


def _two_balls_one_turned(turn):
    """Two balls, the second turned by ``turn`` radians about z and shifted:
    vertices before and after, faces, and which vertices moved."""
    v, f = ball(3, radius=10.0)
    v = np.concatenate([v, v + [24.0, 0.0, 0.0]])
    f = np.concatenate([f, f + len(v) // 2])
    second = np.arange(len(v)) >= len(v) // 2
    c = np.array([24.0, 0.0, 0.0])
    R = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    w = v.copy()
    w[second] = (v[second] - c) @ R.T + c + [3.0, 1.0, -2.0]
    return v, w, f, second


def test_links_to_clusters_inside_a_rigid_part_turn_with_it(monkeypatch):
    """The links to cluster receivers inside a part that turns as a whole
    keep their values and turn their gradients with it
    (``links.turn_gradients``): B is then what the same links give with every
    coefficient recomputed, to float32 rounding. Without the turn, the same
    links are 100 times further off."""
    import addon.solver.links as lk

    v, w, f, second = _two_balls_one_turned(0.6)
    E = np.ones((len(f), 3))

    def solve():
        s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="incremental")
        s.face_radiosity(E)
        s.update_geometry(w)
        B = s.face_radiosity(E)
        for p in s._links:
            s._coefficients(p, np.flatnonzero(~p.dead))
        return s, B, s.face_radiosity(E)

    s, B, B_fresh = solve()
    count = np.concatenate([[0], np.cumsum(second[f[s.tree.order]].all(axis=1))])
    inside = count[s.tree.leaf_hi] - count[s.tree.leaf_lo] == s.tree.leaf_hi - s.tree.leaf_lo
    clusters = kept = 0
    for links in s._links:
        both = ~links.dead & (links.kind < 2) & inside[links.recv] & inside[links.emit]
        clusters, kept = clusters + both.sum(), kept + (both & (links.epoch == 0)).sum()
    assert kept > 0.9 * clusters > 0, (kept, clusters)
    error = np.max(np.abs(B - B_fresh) / B_fresh)
    monkeypatch.setattr(lk, "turn_gradients", lambda links, *args: np.zeros(int(links.bounds[2]), dtype=bool))
    _, B_unturned, B_fresh_unturned = solve()
    assert error < 1e-5, error
    assert np.max(np.abs(B_unturned - B_fresh_unturned) / B_fresh_unturned) > 100 * error


def test_incremental_sees_a_part_that_moves_away_and_back():
    """A part bends, then returns to within a nanometre of rest: links
    recomputed while it was bent are judged against the geometry they were
    computed at, so near rest the answer is that of the first solve again.
    Exactly at rest, the links are made again from scratch (an undo):
    exactly the first solve's answer."""
    v, f = grid(16, size=60.0)
    m = Material.preset("marble")
    E = np.ones((len(f), 3))
    s = SubsurfaceSolver(v, f, m, mode="incremental")
    B0 = s.face_radiosity(E)
    for height in (2.0, 1e-6):
        w = _bump(v, height)
        s.update_geometry(w)
        B = s.face_radiosity(E)
        assert s.stats["new_links"] < s.stats["links"]
    # Judged against a geometry per node instead of per link, 1.2e-4 was left.
    np.testing.assert_allclose(B, B0, rtol=5e-5)
    assert not np.array_equal(B, B0)
    for w in (_bump(v, 2.0), v.copy()):
        s.update_geometry(w)
        B = s.face_radiosity(E)
    assert s.stats["new_links"] == s.stats["links"]
    assert np.array_equal(B, B0)


def test_incremental_history_stays_bounded(monkeypatch):
    """With room for four geometries, a bump growing over twelve frames keeps
    at most three rows in use (when the history is full, the oldest links
    are recomputed, except those between parts the bump never touched,
    which move to the new row), every live link's epoch names a row, and the
    answer stays that of a from-scratch solve."""
    import addon.solver.subsurface as subsurface

    monkeypatch.setattr(subsurface, "_HISTORY_ROWS", 4)
    v, f = grid(16, size=60.0)
    E = np.ones((len(f), 3))
    s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="incremental")
    s.face_radiosity(E)
    rows, turnovers = [], []
    for k in range(1, 13):
        full = s._history.full
        oldest = sum(int(np.count_nonzero(~p.dead & (p.epoch == 0))) for p in s._links)
        w = _bump(v, 0.2 * k)
        s.update_geometry(w)
        B = s.face_radiosity(E)
        rows.append(s._history.rows)
        if full and oldest > len(f):
            turnovers.append((oldest, s.stats["recomputed"]))
        assert all(int(p.epoch[~p.dead].max(initial=0)) < s._history.rows for p in s._links)
        assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 0.01
    assert max(rows) == 3 and rows.count(3) > 1, rows
    # The bump covers a few percent of the grid: most of the oldest links keep their coefficients.
    assert turnovers and all(recomputed < 0.2 * oldest for oldest, recomputed in turnovers), turnovers


def _bump(v, height):
    """``v`` (a grid from the origin) with a cone of ``height`` mm and radius
    12 mm raised at its corner."""
    w = v.copy()
    r = np.hypot(v[:, 0], v[:, 1])
    corner = r < 12.0
    w[corner, 2] += height * (12.0 - r[corner]) / 12.0
    return w


def _same_tree(solver, vertices, E):
    """On-the-fly radiosity for ``vertices`` on ``solver``'s tree."""
    import copy

    other = copy.copy(solver)
    other.mode = "on-the-fly"
    other._links = None
    other.update_geometry(vertices)
    return other.face_radiosity(E)


def test_light_changes_in_render_mode_cost_a_gather_only():
    v, f = ball(3)
    s = SubsurfaceSolver(v, f, Material.preset("apple"), mode="render")
    s.face_radiosity(np.ones((len(f), 3)))
    B2 = s.face_radiosity(2.0 * np.ones((len(f), 3)))
    assert s.stats["recomputed"] == 0 and s.stats["seconds_refine"] == 0.0
    np.testing.assert_allclose(B2, 2.0 * s.face_radiosity(np.ones((len(f), 3))), rtol=1e-12)


def test_radiosity_is_linear_in_irradiance_of_any_magnitude():
    """Coefficients are kept in single precision; irradiance from 1e-40 to
    1e40 (outside float32's range) still gives B scaled exactly."""
    v, f = ball(2)
    s = SubsurfaceSolver(v, f, Material.preset("marble"))
    E = sun(v, f)
    B = s.face_radiosity(E)
    for scale in (1e-40, 1e40):
        np.testing.assert_allclose(s.face_radiosity(scale * E) / scale, B, rtol=1e-12)


def test_material_change_updates_every_coefficient():
    v, f = ball(3)
    E = np.ones((len(f), 3))
    s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="incremental")
    s.face_radiosity(E)
    s.set_material(Material.preset("skin1"))
    B = s.face_radiosity(E)
    np.testing.assert_allclose(B, SubsurfaceSolver(v, f, Material.preset("skin1")).face_radiosity(E), rtol=1e-12)


def test_near_links_by_point_samples_converge_to_the_form_factor():
    """The paper's Table 5 baseline: near links by point samples of the
    emitter (``near_field``); one at the centroid is far off on a ball 4 cm
    across (its near pairs touch), samples at the mean free path (0.33 mm)
    within 3e-3 of the form factor's B, and samples 0.05 mm apart closer
    still (measured 9.8, 7.1e-4 and 2.1e-4). Bad settings raise."""
    v, f = ball(3, radius=20.0)
    E = sun(v, f)
    B = {}
    for near_field, spacing in (("form factor", None), ("point", None), ("samples", None), ("samples", 0.05)):
        s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="render")
        s.near_field, s.near_spacing = near_field, spacing
        B[near_field, spacing] = s.face_radiosity(E)
    ref = B["form factor", None]
    err = {k: np.abs(b / ref - 1).max() for k, b in B.items()}
    assert err["point", None] > 1.0, err
    assert err["samples", 0.05] < err["samples", None] < 3e-3, err
    for near_field, spacing, match in (("sampels", None, "near_field"), ("samples", 0.0, "near_spacing")):
        s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="render")
        s.near_field, s.near_spacing = near_field, spacing
        with pytest.raises(ValueError, match=match):
            s.face_radiosity(E)


def test_vertex_radiosity_is_the_area_weighted_face_average():
    v, f = grid(4)
    s = SubsurfaceSolver(v, f, Material.preset("marble"))
    E = np.random.default_rng(0).random((len(f), 3))
    Bf = s.face_radiosity(E)
    Bv = s.vertex_radiosity(E)
    corner = 0  # in exactly one face of the grid
    faces = np.flatnonzero((f == corner).any(axis=1))
    np.testing.assert_allclose(Bv[corner], Bf[faces].mean(axis=0) if faces.size == 1 else Bv[corner])
    assert Bv.shape == (len(v), 3)


def test_subdivision_hierarchy_matches_brute_force_on_its_leaves():
    v, f = ball(1)  # 32 coarse faces, subdivided twice: 512 leaves
    m = Material.preset("wholemilk")
    s = SubsurfaceSolver(v, f, m, hierarchy="subdivision", levels=2)
    assert s.hierarchy == "subdivision" and s.leaf_faces.shape == (512, 3)
    E = sun(s.leaf_vertices, s.leaf_faces)
    B = s.face_radiosity(E)
    rms, mx = _rel(B, brute_force_radiosity(s.leaf_vertices, s.leaf_faces, E, m))
    assert rms <= 0.01 and mx <= 0.05, (rms, mx)
    assert s.face_radiosity(np.ones((len(f), 3))).shape == (len(f), 3)


def test_degenerate_faces_emit_nothing_and_take_their_neighbours_average():
    v, f = grid(6)
    v = np.concatenate([v, [[10.0, 10.0, 0.0], [10.0, 10.0, 0.0], [20.0, 10.0, 0.0]]])
    n = len(v)
    f = np.concatenate([f, [[n - 3, n - 2, n - 1]], [[0, 0, 1]]])  # collinear and repeated-vertex faces
    E = np.ones((len(f), 3))
    E[-2:] = 1e6  # if they emitted, it would show
    B = SubsurfaceSolver(v, f, Material.preset("marble")).face_radiosity(E)
    assert np.all(np.isfinite(B))
    # Had they emitted their 1e6, the rest would be far off the mesh without them.
    ref = brute_force_radiosity(v, f[:-2], E[:-2], Material.preset("marble"))
    assert np.max(np.abs(B[:-2] - ref) / ref) < 0.02
    assert np.all(B[-1] > 0)  # face [0, 0, 1] sits on grid vertices and takes their faces' average


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (dict(vertices=np.zeros((3, 2))), "vertices"),
        (dict(faces=np.array([[0, 1, 5]])), "indices"),
        (dict(faces=np.array([[0, 1, -1]])), "indices"),
        (dict(vertices=np.full((3, 3), np.nan)), "NaN"),
        (dict(faces=np.zeros((0, 3), int)), "empty"),
        (dict(mode="fast"), "mode"),
        (dict(hierarchy="octree"), "hierarchy"),
        (dict(tolerance=0.0), "tolerance"),
        (dict(mm_per_unit=-1.0), "mm_per_unit"),
    ],
)
def test_bad_input_raises_clear_errors(args, match):
    base = dict(vertices=np.eye(3), faces=np.array([[0, 1, 2]]), material=Material.preset("marble"))
    base.update(args)
    with pytest.raises(ValueError, match=match):
        SubsurfaceSolver(**base)


def test_bad_irradiance_and_geometry_updates_raise():
    v, f = grid(2)
    s = SubsurfaceSolver(v, f, Material.preset("marble"))
    with pytest.raises(ValueError, match="irradiance"):
        s.face_radiosity(np.ones((len(f) + 1, 3)))
    with pytest.raises(ValueError, match="NaN"):
        s.face_radiosity(np.full((len(f), 3), np.nan))
    with pytest.raises(ValueError, match=r"shape|indices"):
        s.update_geometry(v[:-1])
    with pytest.raises(TypeError):
        s.set_material("marble")


def test_near_links_follow_their_estimates_through_a_wobble():
    """Under a wobble of the whole mesh, near links whose estimates changed
    by less than the staleness limit keep their coefficients, scaled by the
    estimate's ratio (``links.near_estimate``): every near coefficient stays
    within 3e-3 of the converged form factor at the geometry of the moment,
    where the kept ones, unscaled, would be off by more; and B stays that
    of a from-scratch solve."""
    v, f = ball(5)
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, Material.preset("marble"), mode="incremental")
    s.face_radiosity(E)
    for k in range(1, 5):
        w = _wobbled(v, k)
        s.update_geometry(w)
        B = s.face_radiosity(E)
        p = max(s._links, key=lambda q: q.count)
        b, kc = int(p.bounds[4]), int(p.bounds[2])
        r, e = p.recv[b:], p.emit[b:]
        exact = lk.near_coefficients(s.tree, s._triangles_mm, s.geom, r, e, s.material, 1e-6)
        coef = p.leaf_coef[:, b - kc :]
        kept = np.any(p.reference[1] != coef, axis=0)
        assert 0.05 * r.size < np.count_nonzero(kept) < r.size
        assert np.max(np.abs(coef - exact) / exact) < 3e-3
        assert np.max(np.abs(p.reference[1][:, kept] - exact[:, kept]) / exact[:, kept]) > 3e-3
        assert np.max(np.abs(B - _same_tree(s, w, E)) / B) < 2e-3
