"""Operators: make the selected meshes translucent, update now, remove."""

import bpy
from bpy.props import EnumProperty

from . import material, mesh_io, names, props, sync
from .runtime import RUNTIME


def _selected_meshes(context):
    return [ob for ob in context.selected_objects if ob.type == "MESH"]


class OBJECT_OT_waxwork_make_translucent(bpy.types.Operator):
    """Make the selected meshes translucent: add the Waxwork material and the
    modifier that delivers the colour attribute, and solve as they deform"""

    bl_idname = names.OT_MAKE_TRANSLUCENT
    bl_label = "Make Translucent"
    bl_options = {"REGISTER", "UNDO"}

    preset: EnumProperty(
        name="Material",
        description="Measured material to start from",
        items=[("KEEP", "Keep", "Keep each object's current material setting")] + props.PRESET_ITEMS,
        default="KEEP",
    )

    @classmethod
    def poll(cls, context):
        if not _selected_meshes(context):
            cls.poll_message_set("Select one or more mesh objects")
            return False
        return True

    def execute(self, context):
        done = []
        for ob in _selected_meshes(context):
            if ob.mode == "EDIT":
                self.report({"WARNING"}, f"{ob.name} is in Edit Mode: leave Edit Mode first")
                continue
            settings = ob.waxwork
            if self.preset != "KEEP":
                settings.preset = self.preset
            mesh_io.ensure_transfer(ob)
            material.assign(ob)
            settings.enabled = True
            done.append(ob.name)
        if not done:
            return {"CANCELLED"}
        # Colours are written while an F12 render runs; Blender asks for a
        # locked interface when data changes during renders.
        context.scene.render.use_lock_interface = True
        self.report({"INFO"}, f"Translucent: {', '.join(done)}")
        return {"FINISHED"}


class OBJECT_OT_waxwork_update(bpy.types.Operator):
    """Solve the active translucent object again from scratch"""

    bl_idname = names.OT_UPDATE
    bl_label = "Update Now"
    bl_options = {"REGISTER"}

    @classmethod
    def poll(cls, context):
        ob = context.object
        if ob is None or ob.type != "MESH" or not ob.waxwork.enabled:
            cls.poll_message_set("The active object is not translucent")
            return False
        return True

    def execute(self, context):
        ob = context.object
        depsgraph = context.evaluated_depsgraph_get()
        sync.sync(context.scene, depsgraph, "update_now", force={ob.session_uid})
        state = RUNTIME.find(ob.session_uid)
        message = state.message if state is not None else "the object is not visible, so it was not solved"
        if message:
            self.report({"WARNING"}, message)
            return {"CANCELLED"}
        return {"FINISHED"}


class OBJECT_OT_waxwork_remove(bpy.types.Operator):
    """Stop shading the selected meshes with Waxwork: restore their materials
    and remove the transfer modifier and its carrier"""

    bl_idname = names.OT_REMOVE
    bl_label = "Remove"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not any(ob.waxwork.enabled or len(ob.waxwork.previous_materials) for ob in _selected_meshes(context)):
            cls.poll_message_set("No selected object is translucent")
            return False
        return True

    def execute(self, context):
        for ob in _selected_meshes(context):
            if ob.mode == "EDIT":
                self.report({"WARNING"}, f"{ob.name} is in Edit Mode: leave Edit Mode first")
                continue
            ob.waxwork.enabled = False
            material.restore(ob)
            mesh_io.remove_transfer(ob)
            RUNTIME.forget(ob.session_uid)
        return {"FINISHED"}


classes = (OBJECT_OT_waxwork_make_translucent, OBJECT_OT_waxwork_update, OBJECT_OT_waxwork_remove)
