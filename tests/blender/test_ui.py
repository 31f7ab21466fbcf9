"""The panel: where it appears, and that every drawn property and operator
exists and the figures of the last solve and any problem are shown (drawn
into a recording layout: there is no window in background mode)."""

import types

import bpy

from addon.blender import names, sync, ui

from . import scenes

ENGINE_EEVEE = "BLENDER_EEVEE" if bpy.app.version >= (5, 0, 0) else "BLENDER_EEVEE_NEXT"


class RecordingLayout:
    """Enough of ``bpy.types.UILayout`` for the panels; checks names."""

    def __init__(self, log):
        self.log = log

    def row(self, **kwargs):
        return self

    column = row

    def box(self):
        return self

    def prop(self, data, name, **kwargs):
        assert name in data.bl_rna.properties, f"{type(data).__name__} has no property {name!r}"
        self.log.append(("prop", name))

    def operator(self, idname, **kwargs):
        group, op = idname.split(".")
        assert hasattr(getattr(bpy.ops, group), op) and getattr(getattr(bpy.ops, group), op).idname(), idname
        self.log.append(("operator", idname))

    def label(self, text="", icon="NONE"):
        self.log.append(("label", text))


def _draw(panel):
    log = []
    panel.draw(types.SimpleNamespace(layout=RecordingLayout(log)), bpy.context)
    return log


def test_panel_shows_for_meshes_in_compatible_engines():
    ob = scenes.sphere("Ball")
    bpy.context.view_layer.objects.active = ob
    scene = bpy.context.scene
    for engine, shown in ((ENGINE_EEVEE, True), ("CYCLES", True), ("BLENDER_WORKBENCH", False)):
        scene.render.engine = engine
        assert ui.MATERIAL_PT_waxwork.poll(bpy.context) is shown, engine
    scene.render.engine = ENGINE_EEVEE
    lamp = scenes.light("POINT", (0, 0, 1), 10.0)
    bpy.context.view_layer.objects.active = lamp
    assert not ui.MATERIAL_PT_waxwork.poll(bpy.context)


def test_panels_draw_settings_operators_and_figures():
    ob = scenes.sphere("Ball")
    scenes.light("POINT", (0, 0, 0.3), 10.0)
    bpy.context.view_layer.objects.active = ob
    assert ("label", "Not solved yet") in _draw(ui.MATERIAL_PT_waxwork_stats)
    scenes.make_translucent(ob)
    scenes.update()
    drawn = []
    for panel in ui.classes:
        drawn += _draw(panel)
    for op in (names.OT_MAKE_TRANSLUCENT, names.OT_UPDATE, names.OT_REMOVE):
        assert ("operator", op) in drawn
    for prop in "preset sigma_s_prime sigma_a eta scale_mode tolerance viewport_tolerance mode hierarchy".split():
        assert ("prop", prop) in drawn
    labels = [text for kind, text in drawn if kind == "label"]
    assert "Triangles: 80" in labels
    assert any(text.startswith("Links: ") for text in labels)
    assert any(text.startswith("Solve: ") and "(incremental)" in text for text in labels)


def test_panel_shows_the_problem():
    ob = scenes.sphere("Ball")
    scenes.make_translucent(ob)
    bpy.context.view_layer.objects.active = ob
    bpy.ops.object.mode_set(mode="EDIT")
    scenes.update()
    labels = [text for kind, text in _draw(ui.MATERIAL_PT_waxwork) if kind == "label"]
    bpy.ops.object.mode_set(mode="OBJECT")
    assert sync.EDIT_MODE_MESSAGE in labels
