"""Blender tests: one bpy session with Waxwork registered from the source
tree, isolated user resources (set before bpy is imported), and an empty
scene plus fresh runtime state for every test."""

import os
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
