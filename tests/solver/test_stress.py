"""Numerical stability: seeded bad meshes, every preset at every scale, both
float widths; and a long incremental run that must not drift or grow."""

import tracemalloc

import numpy as np
import pytest

from addon.solver import PRESETS, Material, SubsurfaceSolver, warm_up

from .meshes import ball, grid, sun


def _noisy(rng):
    v, f = ball(3)
    return v + rng.normal(scale=1.5, size=v.shape), f


def _slivers(rng):
    v, f = grid(10, size=30.0)
    v[::3, 1] += 2.99  # rows of nearly collapsed triangles
    return v, f


def _near_coincident(rng):
    v, f = grid(8, size=20.0)
    dup = v[f[:, 0]] + rng.normal(scale=1e-12, size=(len(f), 3))  # each face gets its own copy of a corner
    f = f.copy()
    f[:, 0] = len(v) + np.arange(len(f))
    return np.concatenate([v, dup]), f


def _folded(rng):
    v, f = grid(10, size=40.0)
    x = v[:, 0]
    v = np.c_[np.where(x > 20.0, 40.0 - x, x), v[:, 1], np.where(x > 20.0, 0.3, 0.0)]  # folded onto itself
    return v, f


def _non_manifold(rng):
    v, f = grid(6, size=20.0)
    fin = np.array([[0.0, 0.0, 5.0], [0.0, 3.3, 5.0], [0.0, 0.0, -5.0]])
    a, b = 0, 1  # grid edge shared by a fin of two more faces
    n = len(v)
    v = np.concatenate([v, fin])
    f = np.concatenate([f, [[a, b, n], [b, a, n + 2], [a, n, n + 1]]])
    return v, f


def _pieces(rng):
    v1, f1 = ball(2, radius=10.0)
    v2, f2 = grid(4, size=10.0)
    return np.concatenate([v1, v2 + 40.0, v2 - 60.0]), np.concatenate([f1, f2 + len(v1), f2 + len(v1) + len(v2)])


MESHES = {
    "noisy": _noisy,
    "slivers": _slivers,
    "near-coincident": _near_coincident,
    "folded": _folded,
    "non-manifold": _non_manifold,
    "pieces": _pieces,
}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("name", sorted(MESHES))
def test_bad_meshes_give_finite_non_negative_radiosity(name, dtype):
    rng = np.random.default_rng(sorted(MESHES).index(name))
    v, f = MESHES[name](rng)
    for mode in ("render", "on-the-fly"):
        s = SubsurfaceSolver(v.astype(dtype), f, Material.preset("marble"), mode=mode)
        E = sun(v, f)
        B = s.face_radiosity(E)
        assert B.shape == (len(f), 3) and np.all(np.isfinite(B)) and np.all(B >= 0), name
        assert np.all(np.isfinite(s.vertex_radiosity(E)))
    assert B.max() > 0


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_at_every_scale(name):
    v, f = ball(2, radius=0.5)  # 1 unit across
    m = Material.preset(name)
    for mm_per_unit in (1.0, 10.0, 100.0, 1000.0):  # 1 mm to 1 m
        B = SubsurfaceSolver(v, f, m, mm_per_unit=mm_per_unit).face_radiosity(sun(v, f))
        assert np.all(np.isfinite(B)) and np.all(B >= 0), (name, mm_per_unit)
        Bu = SubsurfaceSolver(v, f, m, mm_per_unit=mm_per_unit).face_radiosity(np.ones((len(f), 3)))
        assert np.all(Bu > 0), (name, mm_per_unit)
        if mm_per_unit == 1000.0:  # a 1 m sphere is locally a plane: B / E = R_d total
            np.testing.assert_allclose(Bu, np.broadcast_to(m.total_diffuse_reflectance, Bu.shape), rtol=0.05)


@pytest.mark.slow
def test_a_thousand_incremental_updates_do_not_drift_or_grow():
    """Along a slow wobble, incremental B stays within the tolerance's tenth of
    on-the-fly B on the same tree; the error does not grow over the run and
    neither does memory (kernels compiled first: numba's compiler allocates)."""
    warm_up()
    v, f = ball(2)
    m = Material.preset("skin2")
    E = sun(v, f)
    inc = SubsurfaceSolver(v, f, m, mode="incremental")
    otf = SubsurfaceSolver(v, f, m, mode="on-the-fly")
    otf.tree, otf._slot, otf._readout = inc.tree, inc._slot, inc._readout
    errors = []
    tracemalloc.start()
    for step in range(1000):
        t = step / 1000.0
        w = v * (1.0 + 0.05 * np.sin(2 * np.pi * t) * np.sin(v[:, [2, 0, 1]] / 15.0 + 3 * t))
        inc.update_geometry(w)
        B = inc.face_radiosity(E)
        if step % 100 == 0 or step == 999:
            otf.update_geometry(w)
            R = otf.face_radiosity(E)
            errors.append(np.max(np.abs(B - R) / R))
        if step == 100:
            base = tracemalloc.get_traced_memory()[0]
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert max(errors) < 0.01, errors
    assert errors[-1] <= 2 * max(errors[:3]) + 1e-3, errors
    assert grown < 5e6, grown
