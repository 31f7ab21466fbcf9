"""The Waxwork panel in the Properties editor's Material tab: settings,
operators and the figures of the last solve."""

import bpy

from ..solver import compiled
from . import names
from .runtime import RUNTIME


class WaxworkPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "material"
    COMPAT_ENGINES = names.COMPAT_ENGINES

    @classmethod
    def poll(cls, context):
        ob = context.object
        return ob is not None and ob.type == "MESH" and context.engine in cls.COMPAT_ENGINES


class MATERIAL_PT_waxwork(WaxworkPanel, bpy.types.Panel):
    bl_label = "Waxwork"

    def draw_header(self, context):
        self.layout.prop(context.object.waxwork, "enabled", text="")

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        ob = context.object
        settings = ob.waxwork
        row = layout.row(align=True)
        row.operator(names.OT_MAKE_TRANSLUCENT)
        row.operator(names.OT_UPDATE)
        row.operator(names.OT_REMOVE)
        col = layout.column()
        col.active = settings.enabled
        col.prop(settings, "preset")
        col.prop(settings, "use_custom_coefficients")
        sub = col.column()
        sub.active = settings.use_custom_coefficients
        sub.prop(settings, "sigma_s_prime")
        sub.prop(settings, "sigma_a")
        col.prop(settings, "eta")
        state = RUNTIME.find(ob.session_uid)
        if state is not None and state.job is not None:
            layout.label(text="Solving in the background...", icon="TIME")
        message = (state.message if state else "") or RUNTIME.message
        if message:
            box = layout.box()
            box.alert = True
            for line in message.split("; "):
                box.label(text=line, icon="ERROR")


class MATERIAL_PT_waxwork_scale(WaxworkPanel, bpy.types.Panel):
    bl_label = "Scale"
    bl_parent_id = "MATERIAL_PT_waxwork"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        settings = context.object.waxwork
        layout.active = settings.enabled
        layout.prop(settings, "scale_mode")
        if settings.scale_mode == "OBJECT_SIZE":
            layout.prop(settings, "object_size")
        else:
            layout.prop(settings, "unit_multiplier")


class MATERIAL_PT_waxwork_solver(WaxworkPanel, bpy.types.Panel):
    bl_label = "Solver"
    bl_parent_id = "MATERIAL_PT_waxwork"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        settings = context.object.waxwork
        layout.active = settings.enabled
        col = layout.column(align=True)
        col.prop(settings, "viewport_tolerance", text="Viewport Tolerance")
        col.prop(settings, "tolerance", text="Render Tolerance")
        layout.prop(settings, "mode")
        if settings.mode == "INCREMENTAL":
            layout.prop(settings, "viewport_budget")
        layout.prop(settings, "hierarchy")


class MATERIAL_PT_waxwork_lighting(WaxworkPanel, bpy.types.Panel):
    bl_label = "Lighting"
    bl_parent_id = "MATERIAL_PT_waxwork"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        settings = context.object.waxwork
        layout.active = settings.enabled
        layout.prop(settings, "use_world_light")
        layout.prop(settings, "use_self_shadowing")
        sub = layout.column()
        sub.active = settings.use_self_shadowing
        sub.prop(settings, "shadow_resolution")


class MATERIAL_PT_waxwork_stats(WaxworkPanel, bpy.types.Panel):
    bl_label = "Last Solve"
    bl_parent_id = "MATERIAL_PT_waxwork"

    def draw(self, context):
        layout = self.layout
        state = RUNTIME.find(context.object.session_uid)
        if state is None or not state.stats:
            layout.label(text="Not solved yet")
            return
        stats = state.stats
        col = layout.column(align=True)
        col.label(text=f"Triangles: {stats['triangles']:,}")
        if "links" in stats:
            col.label(text=f"Links: {stats['links']:,}")
        col.label(text=f"Solve: {stats['ms_solve']:.1f} ms ({stats['mode']})")
        col.label(text=f"Lights and shadows: {stats['ms_irradiance']:.1f} ms")
        col.label(text=f"Read and write: {stats['ms_overhead']:.1f} ms")
        col.label(text=f"Solves: {state.solves}")
        if state.deferred:
            col.label(text=f"Settling: {state.deferred:,} links left")
        # The per-link loops run compiled only where numba is installed in Blender's Python.
        if compiled.ENABLED:
            col.label(text="Kernels: compiled (numba)")
        else:
            col.label(text="Kernels: numpy" + (f" (numba failed: {compiled.FAILURE})" if compiled.FAILURE else ""))


classes = (
    MATERIAL_PT_waxwork,
    MATERIAL_PT_waxwork_scale,
    MATERIAL_PT_waxwork_solver,
    MATERIAL_PT_waxwork_lighting,
    MATERIAL_PT_waxwork_stats,
)
