"""Background solves (interactive sessions): a viewport update starts the
solve in a worker thread and returns; ``sync.poll`` (a timer in Blender)
writes the colours when it is done. These tests switch it on in the bpy
module, where it is off (``bpy.app.background``), and call ``poll`` in place
of the timer."""

import itertools
from concurrent.futures import wait

import bpy
import numpy as np
import pytest

import addon
from addon.blender import sync
from addon.blender.runtime import RUNTIME

from . import scenes


@pytest.fixture
def ball(monkeypatch):
    """A rigged translucent sphere under a point light, in render mode (a
    pose's links do not depend on the poses before), first solved at once;
    then viewport solves go to the background."""
    ob = scenes.sphere("A")
    arm = scenes.rig(ob)
    scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    scenes.make_translucent(ob, preset="marble")
    ob.waxwork.mode = "RENDER"
    scenes.update()
    monkeypatch.setattr(RUNTIME, "background", True)
    return ob, arm


def _finish(ob):
    """Wait for ``ob``'s background solve and run the timer once."""
    state = RUNTIME.find(ob.session_uid)
    wait([state.job])
    return sync.poll()


def _solved_at_once(ob, arm, angle):
    """``ob``'s colours at pose ``angle`` solved in this thread, then the
    rest pose again, also solved at once."""
    RUNTIME.background = False
    scenes.pose(arm, angle)
    scenes.update()
    colours = scenes.radiance(ob).copy()
    scenes.pose(arm, 0.0)
    scenes.update()
    RUNTIME.background = True
    return colours


def test_a_pose_is_solved_in_the_background_and_written_when_done(ball):
    ob, arm = ball
    expected = _solved_at_once(ob, arm, 0.8)
    solves = RUNTIME.solves(ob.session_uid)
    before = scenes.radiance(ob).copy()
    scenes.pose(arm, 0.8)
    scenes.update()
    state = RUNTIME.find(ob.session_uid)
    assert state.job is not None and RUNTIME.solves(ob.session_uid) == solves
    assert np.array_equal(scenes.radiance(ob), before), "nothing written before the solve ends"
    assert _finish(ob) is None, "the timer stops when no solve is in flight"
    assert state.job is None and RUNTIME.solves(ob.session_uid) == solves + 1 and state.message == ""
    after = scenes.radiance(ob)
    assert np.abs(after - before).max() > 1e-3
    np.testing.assert_array_equal(after, expected)


def test_updates_during_a_background_solve_make_one_more_solve(ball):
    """Poses that come while a solve is in flight wait for it; then only the
    last one is solved."""
    ob, arm = ball
    expected = _solved_at_once(ob, arm, 1.2)
    solves = RUNTIME.solves(ob.session_uid)
    for angle in (0.4, 0.8, 1.2):
        scenes.pose(arm, angle)
        scenes.update()
    assert RUNTIME.counters["skip:solving"] == 2
    assert _finish(ob) is not None, "the timer runs on for the catch-up solve"
    assert _finish(ob) is None
    assert RUNTIME.solves(ob.session_uid) == solves + 2
    np.testing.assert_array_equal(scenes.radiance(ob), expected)
    assert RUNTIME.counters["errors"] == 0


def test_deleting_or_loading_during_a_background_solve_drops_it(ball):
    ob, arm = ball
    scenes.pose(arm, 0.8)
    scenes.update()
    uid, job = ob.session_uid, RUNTIME.find(ob.session_uid).job
    bpy.data.objects.remove(ob)
    scenes.update()
    wait([job])
    assert sync.poll() is None and RUNTIME.find(uid) is None
    ob = scenes.sphere("B")
    scenes.make_translucent(ob, preset="marble")
    scenes.update()
    job = RUNTIME.find(ob.session_uid).job
    bpy.ops.wm.read_homefile(use_empty=True)
    wait([job])
    assert sync.poll() is None and not RUNTIME.objects
    assert RUNTIME.counters["errors"] == 0


def test_unregister_during_a_background_solve_leaves_no_timer(ball):
    ob, arm = ball
    scenes.pose(arm, 0.8)
    scenes.update()
    job = RUNTIME.find(ob.session_uid).job
    assert bpy.app.timers.is_registered(sync.poll)
    addon.unregister()
    try:
        assert not bpy.app.timers.is_registered(sync.poll) and not RUNTIME.objects
        wait([job])
    finally:
        addon.register()


def test_a_background_solve_that_fails_keeps_the_colours_and_says_why(ball, monkeypatch):
    ob, arm = ball
    before = scenes.radiance(ob).copy()

    def fail(job):
        raise ValueError("vertices contain NaN")

    monkeypatch.setattr(sync, "_solve", fail)
    scenes.pose(arm, 0.8)
    scenes.update()
    _finish(ob)
    assert "NaN" in RUNTIME.find(ob.session_uid).message
    assert np.array_equal(scenes.radiance(ob), before)


def test_frame_changes_solve_at_once(ball):
    """Each frame shows its own colours (playback, viewport renders of an
    animation, scripts stepping frames): frame changes do not go to the
    background."""
    ob, arm = ball
    bone = arm.pose.bones["Bone"]
    for frame, angle in ((1, 0.0), (10, 0.8)):
        bone.rotation_euler = (angle, 0.0, 0.0)
        bone.keyframe_insert("rotation_euler", frame=frame)
    scene = bpy.context.scene
    scene.frame_set(1)
    before, solves = scenes.radiance(ob).copy(), RUNTIME.solves(ob.session_uid)
    scene.frame_set(10)
    state = RUNTIME.find(ob.session_uid)
    assert state.job is None and RUNTIME.solves(ob.session_uid) == solves + 1
    assert np.abs(scenes.radiance(ob) - before).max() > 1e-3


def _rigged(budget, monkeypatch):
    """A rigged translucent sphere (320 triangles) under a point light in
    incremental mode with viewport budget ``budget``, first solved at once;
    then viewport solves go to the background."""
    ob = scenes.sphere("A", subdivisions=3)
    arm = scenes.rig(ob)
    scenes.light("POINT", (0.0, -0.1, 0.3), 20.0, name="Key")
    scenes.make_translucent(ob, preset="marble")
    ob.waxwork.mode = "INCREMENTAL"
    ob.waxwork.viewport_budget = budget
    scenes.update()
    monkeypatch.setattr(RUNTIME, "background", True)
    return ob, arm


def test_a_budgeted_pose_settles_in_the_solves_after_it(monkeypatch):
    """Incremental mode with a viewport budget: a pose is shown after a
    solve that recomputes at most the budget; once the inputs stay still,
    the solves after it (started by the timer) settle on what a solve
    without a budget shows; then updates that change nothing solve
    nothing."""
    ob, arm = _rigged(0, monkeypatch)
    uid = ob.session_uid
    scenes.pose(arm, 0.8)
    scenes.update()
    assert _finish(ob) is None and RUNTIME.find(uid).deferred == 0
    unbudgeted = scenes.radiance(ob).copy()
    scenes.pose(arm, 0.0)
    scenes.update()
    _finish(ob)

    ob.waxwork.viewport_budget = 300
    solves, settles = RUNTIME.solves(uid), RUNTIME.counters["settle"]
    monkeypatch.setattr(sync, "SETTLE_SECONDS", 3600.0)
    scenes.pose(arm, 0.8)
    scenes.update()
    assert _finish(ob) is not None, "the timer runs on while links are left"
    state = RUNTIME.find(uid)
    first, left = scenes.radiance(ob).copy(), [state.deferred]
    assert state.stats["recomputed"] <= 300 + state.stats["new_links"] and left[0] > 0
    scenes.update()
    assert state.job is None, "no settling while the inputs may still change, nor on the colours' own update"
    monkeypatch.setattr(sync, "SETTLE_SECONDS", 0.0)
    assert sync.poll() is not None and state.job is not None
    while state.job is not None:
        _finish(ob)
        left.append(state.deferred)
        assert len(left) < 200, left
    assert left[-1] == 0 and all(a > b for a, b in itertools.pairwise(left)), left
    assert RUNTIME.solves(uid) - solves == len(left) and RUNTIME.counters["settle"] - settles == len(left) - 1
    settled = scenes.radiance(ob)

    def error(colours):
        """Largest difference per channel, relative to its brightest vertex
        (the oracle's absolute budget is a fraction of the total)."""
        return np.max(np.abs(colours - unbudgeted)[:, :3].max(axis=0) / unbudgeted[:, :3].max(axis=0))

    # Kept coefficients may lag by a tenth of the tolerance.
    assert error(settled) < 0.01 < error(first), (error(settled), error(first))
    scenes.update()
    assert state.job is None and RUNTIME.solves(uid) - solves == len(left)
    assert RUNTIME.counters["errors"] == 0


def test_links_left_on_a_hidden_object_do_not_keep_the_timer(monkeypatch):
    """An object hidden before its deferred links settle: one settling pass
    finds nothing to solve, and the timer stops."""
    ob, arm = _rigged(300, monkeypatch)
    monkeypatch.setattr(sync, "SETTLE_SECONDS", 0.0)
    scenes.pose(arm, 0.8)
    scenes.update()
    state = RUNTIME.find(ob.session_uid)
    wait([state.job])
    ob.hide_viewport = True
    scenes.update()
    solves = RUNTIME.solves(ob.session_uid)
    sync.poll()
    assert state.job is None and state.deferred == 0 and RUNTIME.solves(ob.session_uid) == solves + 1
    assert sync.poll() is None


def test_a_solve_at_once_after_a_budgeted_one_leaves_nothing_to_settle(monkeypatch):
    """A budgeted viewport solve, then a change solved at once (here a
    light's, as a script would make it: no new geometry): that solve has no
    budget, recomputes what was deferred, and the timer has nothing left to
    do."""
    ob, arm = _rigged(300, monkeypatch)
    monkeypatch.setattr(sync, "SETTLE_SECONDS", 3600.0)
    scenes.pose(arm, 0.8)
    scenes.update()
    _finish(ob)
    state = RUNTIME.find(ob.session_uid)
    assert state.deferred > 0
    monkeypatch.setattr(RUNTIME, "background", False)
    solves = RUNTIME.solves(ob.session_uid)
    bpy.data.lights["Key"].energy *= 1.5
    scenes.update()
    assert state.job is None and RUNTIME.solves(ob.session_uid) == solves + 1 and state.deferred == 0
    monkeypatch.setattr(sync, "SETTLE_SECONDS", 0.0)
    assert sync.poll() is None
