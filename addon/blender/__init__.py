"""Waxwork's Blender glue: settings, panel, operators, handlers, mesh and
light conversion, and the shader. Classes register in the order listed and
unregister in reverse; errors during registration propagate."""

import bpy

from .. import solver
from . import handlers, material, operators, props, sync, ui
from .runtime import RUNTIME

_MODULES = (props, material, operators, ui, handlers)


def register():
    for module in _MODULES:
        for cls in module.classes:
            bpy.utils.register_class(cls)
    props.register()
    handlers.register_handlers()
    RUNTIME.interactive = not bpy.app.background
    if RUNTIME.interactive:
        # The solver's kernels compile (or load from numba's cache) behind the
        # interface, before the first object needs them.
        RUNTIME.submit(solver.warm_up)


def unregister():
    handlers.unregister_handlers()
    if bpy.app.timers.is_registered(sync.poll):
        bpy.app.timers.unregister(sync.poll)
    props.unregister()
    for module in reversed(_MODULES):
        for cls in reversed(module.classes):
            bpy.utils.unregister_class(cls)
    RUNTIME.reset()
