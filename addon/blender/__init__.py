"""Waxwork's Blender glue: settings, panel, operators, handlers, mesh and
light conversion, and the shader. Classes register in the order listed and
unregister in reverse; errors during registration propagate."""

import bpy

from . import handlers, material, operators, props, ui
from .runtime import RUNTIME

_MODULES = (props, material, operators, ui, handlers)


def register():
    for module in _MODULES:
        for cls in module.classes:
            bpy.utils.register_class(cls)
    props.register()
    handlers.register_handlers()


def unregister():
    handlers.unregister_handlers()
    props.unregister()
    for module in reversed(_MODULES):
        for cls in reversed(module.classes):
            bpy.utils.unregister_class(cls)
    RUNTIME.reset()
