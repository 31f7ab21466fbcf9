"""The buffers an on-the-fly solve keeps between solves (``arena.Arena``)."""

import numpy as np
import pytest

from addon.solver import Material, SubsurfaceSolver, compiled
from addon.solver.arena import FRESH, Arena

from .meshes import ball, sun


def _round(arena, sizes):
    """A round's arrays, each filled with its index."""
    out = [arena.local(n, np.float32) for n in sizes]
    for i, a in enumerate(out):
        a.fill(i)
    return out


def test_a_rounds_arrays_are_apart_aligned_and_reused_after_release():
    arena = Arena()
    sizes = (1000, 7, 4096, 3)
    first = _round(arena, sizes)  # the block is empty: fresh memory
    arena.release()
    block = arena._block
    assert block.nbytes >= sum(4 * n for n in sizes)
    second = _round(arena, sizes)
    for i, a in enumerate(second):
        assert a.shape == (sizes[i],) and a.dtype == np.float32 and a.ctypes.data % 64 == 0
        assert np.shares_memory(a, block) and np.all(a == i)
        assert not any(np.shares_memory(a, b) for b in second[:i])
    arena.release()
    third = _round(arena, sizes)
    assert arena._block is block  # nothing new allocated
    assert all(a.ctypes.data == b.ctypes.data for a, b in zip(second, third, strict=True))
    assert all(np.all(a == i) for i, a in enumerate(first))  # fresh memory, untouched since


def test_release_to_a_mark_keeps_what_came_before():
    arena = Arena()
    _round(arena, (5000,))
    arena.release()
    kept = arena.local(100, np.int8)
    kept.fill(7)
    mark = arena.mark()
    gone = arena.local(200, np.float64)
    arena.release(mark)
    again = arena.local(200, np.float64)
    assert again.ctypes.data == gone.ctypes.data
    again.fill(-1.0)
    assert np.all(kept == 7)


def test_a_round_beyond_the_block_grows_it_to_that_rounds_need():
    arena = Arena()
    _round(arena, (100,))
    arena.release()
    small = arena._block.nbytes
    big = _round(arena, (100, 10_000))
    assert not np.shares_memory(big[1], arena._block)  # past the block's end
    assert np.all(big[0] == 0) and np.all(big[1] == 1)
    arena.release()
    assert arena._block.nbytes > small
    assert all(np.shares_memory(a, arena._block) for a in _round(arena, (100, 10_000)))


def test_named_buffers_are_reused_and_grow():
    arena = Arena()
    a = arena.take("x", (10, 3), np.int32)
    b = arena.take("x", (5,), np.float64)
    assert a.shape == (10, 3) and b.shape == (5,) and b.ctypes.data == a.ctypes.data
    c = arena.take("x", (1000,), np.float64)
    assert c.shape == (1000,) and arena.nbytes >= c.nbytes
    z = arena.zeros("y", (4, 4), np.float64)
    assert np.all(z == 0.0) and not np.shares_memory(z, c)


def test_fresh_memory_has_the_arenas_interface():
    a, b = FRESH.take("x", (4, 2), np.int32), FRESH.take("x", (4, 2), np.int32)
    assert a.shape == (4, 2) and a.dtype == np.int32 and not np.shares_memory(a, b)
    assert np.all(FRESH.zeros("y", 5, np.float64) == 0.0) and FRESH.local(3, bool).shape == (3,)
    FRESH.release(FRESH.mark())
    assert FRESH.nbytes == 0


@pytest.mark.skipif(not compiled.ENABLED, reason="the kept buffers serve the compiled refinement rounds only")
def test_on_the_fly_solves_reuse_their_buffers_and_read_nothing_left_in_them():
    """A second solve takes every round's arrays from the buffers the first
    left (whose contents are the first solve's last rounds'), and gives the
    same B to the bit; the render mode's B within rounding."""
    v, f = ball(4)
    m = Material.preset("skin1")
    E = sun(v, f)
    s = SubsurfaceSolver(v, f, m, mode="on-the-fly")
    first = s.face_radiosity(E)
    kept = s.stats["scratch_bytes"]
    block = s._arena._block
    second = s.face_radiosity(E)
    assert kept > 0 and s.stats["scratch_bytes"] == kept and s._arena._block is block
    assert np.array_equal(first, second)
    np.testing.assert_allclose(second, SubsurfaceSolver(v, f, m, mode="render").face_radiosity(E), rtol=1e-5)
