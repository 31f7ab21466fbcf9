"""Waxwork: translucent materials on deforming meshes (Mertens et al. 2003)."""


def register():
    from .blender import register as _register

    _register()


def unregister():
    from .blender import unregister as _unregister

    _unregister()
