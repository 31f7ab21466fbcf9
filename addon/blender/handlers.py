"""Waxwork's application handlers, in one table. All are persistent: the
add-on stays enabled across file loads, so its handlers must too (Blender
removes non-persistent handlers when a file is loaded)."""

import bpy
from bpy.app.handlers import persistent

from . import sync
from .runtime import RUNTIME


@persistent
def on_depsgraph_update(scene, depsgraph):
    """Solve when a translucent object's evaluated inputs changed. Blender
    calls this after each evaluation triggered by an edit (a pose, a light, a
    setting); colours written here cause one more evaluation pass without
    callbacks, so writing does not call it again."""
    sync.sync(scene, depsgraph, "depsgraph_update")


@persistent
def on_frame_change(scene, depsgraph):
    """Solve for the new frame. Playback, ``frame_set`` and animation renders
    call this and not ``depsgraph_update_post``; during a render
    ``depsgraph.mode == 'RENDER'`` and animated values exist only in its
    evaluated data, which is what ``sync`` reads."""
    sync.sync(scene, depsgraph, "frame_change")


@persistent
def on_load(*args):
    """A new file: nothing solved before applies to it."""
    RUNTIME.reset()


@persistent
def on_undo(*args):
    """Undo and redo bring back the colours saved with the undo step, which
    may predate the last solve: write the cached colours again."""
    RUNTIME.mark_for_write()


@persistent
def on_render_done(*args):
    """A render wrote the render depsgraph's colours into the meshes; put the
    viewport's back."""
    sync.rewrite_viewport()


HANDLERS = (
    ("depsgraph_update_post", on_depsgraph_update),
    ("frame_change_post", on_frame_change),
    ("load_post", on_load),
    ("undo_post", on_undo),
    ("redo_post", on_undo),
    ("render_complete", on_render_done),
    ("render_cancel", on_render_done),
)


def register_handlers():
    for event, callback in HANDLERS:
        handlers = getattr(bpy.app.handlers, event)
        if callback not in handlers:
            handlers.append(callback)


def unregister_handlers():
    """Remove Waxwork's own callbacks (compared by name and module, so that
    copies from an earlier load of the add-on go too)."""
    for event, callback in HANDLERS:
        handlers = getattr(bpy.app.handlers, event)
        for h in list(handlers):
            if h is callback or (
                getattr(h, "__name__", None) == callback.__name__
                and getattr(h, "__module__", None) == callback.__module__
            ):
                handlers.remove(h)


classes = ()
