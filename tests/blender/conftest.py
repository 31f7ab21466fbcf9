"""Blender tests: one bpy session with Waxwork registered from the source
tree, isolated user resources (set before bpy is imported), and an empty
scene plus fresh runtime state for every test."""

import os
import sys
import tempfile

os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="waxwork-user-"))

import bpy
import pytest

import addon
from addon.blender.runtime import RUNTIME


@pytest.fixture(scope="session", autouse=True)
def waxwork_registered():
    addon.register()
    yield
    addon.unregister()


@pytest.fixture(autouse=True)
def empty_scene(waxwork_registered):
    bpy.ops.wm.read_homefile(use_empty=True)
    RUNTIME.reset()
    yield bpy.context.scene


_EXIT = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    """The bpy 4.x modules do not exit cleanly (4.2 segfaults, 4.5 can
    deadlock: ``scripts/render.py: finish``): there, leave with pytest's own
    exit status once everything is reported."""
    if bpy.app.binary_path == "" and bpy.app.version < (5, 0, 0) and "status" in _EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
