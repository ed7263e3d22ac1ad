"""The "AnimaMimic" tab of the 3D viewport sidebar: one section per pipeline step, in order.

Each button is drawn through :func:`op_button`, which greys it out (``row.enabled``) and
prints the operator's own poll reason under it, so the artist always sees why a step is
not available yet.
"""
from __future__ import annotations

import bpy

from ..ops import state
from ..ops.properties import WEIGHT_NAMES
from ..ops.runner import current_run, missing_dependencies

CATEGORY = "AnimaMimic"
ADDON = __package__.rsplit(".", 1)[0]  # the extension's module name (for its preferences page)
# a warning, not an error: the triangle icon where Blender has it (4.3+), else ERROR's
WARNING_ICON = 'WARNING_LARGE' if 'WARNING_LARGE' in {
    i.identifier for i in bpy.types.UILayout.bl_rna.functions["label"].parameters["icon"].enum_items} else 'ERROR'


_OPS: dict = {}


def op_reason(idname: str, context):
    """Why operator ``idname`` cannot run now (None when it can)."""
    cls = _OPS.get(idname)
    if cls is None:
        return "operator not registered"
    fn = getattr(cls, "disabled_reason", None)
    return fn(context) if fn is not None else None


def op_button(layout, context, idname: str, text: str = "", icon: str = 'NONE', **props):
    """Draw an operator button, disabled with its reason underneath when its poll would fail."""
    why = op_reason(idname, context)
    row = layout.row()
    row.enabled = why is None
    op = row.operator(idname, text=text, icon=icon)
    for k, v in props.items():
        setattr(op, k, v)
    if why:
        sub = layout.row()
        sub.label(text=why, icon='INFO')
    return op


class _Base:
    bl_space_type = 'VIEW_3D'
    bl_region_type = 'UI'
    bl_category = CATEGORY


class VIEW3D_PT_animamimic(_Base, bpy.types.Panel):
    bl_label = "AnimaMimic"
    bl_idname = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        mesh = state.active_mesh(context)
        missing = missing_dependencies()
        if missing:
            box = layout.box()
            box.alert = True
            box.label(text=f"Missing Python packages: {', '.join(missing)}", icon='ERROR')
            box.label(text="Install them (or set the Dependencies folder) in the preferences")
            op = box.operator("preferences.addon_show", text="Open AnimaMimic preferences", icon='PREFERENCES')
            op.module = ADDON
        col = layout.column(align=True)
        col.label(text=f"Mesh: {mesh.name}" if mesh else "Select a mesh object", icon='MESH_DATA')
        st = context.window_manager.animamimic_status
        run = current_run()
        if run is not None or st.running:
            box = layout.box()
            box.label(text=f"{st.operator or (run.plan.label if run else '')}: {st.stage or 'starting'}",
                      icon='TIME')
            line = f"iteration {st.iteration}/{st.total}" if st.total else (st.message or "working...")
            if st.has_loss:
                line += f"  loss {st.loss:.4g}"
            box.label(text=line)
            if st.terms:
                box.label(text=st.terms)
            if st.timing:
                box.label(text=st.timing, icon='TIME')
            box.prop(st, "fraction", text="Progress", slider=True)
            op_cancel = box.row()
            op_cancel.enabled = run is not None
            op_cancel.operator("animamimic.cancel", text="Cancel", icon='CANCEL')
        if props.last_result:
            box = layout.box()
            res = props.last_result
            box.label(text=res, icon='ERROR' if "failed" in res else ('CANCEL' if "cancelled" in res else 'CHECKMARK'))
            if props.last_warnings:
                for w in props.last_warnings.split("; ")[:3]:
                    box.label(text=w, icon=WARNING_ICON)
        row = layout.row()
        row.prop(props, "preset")
        row.prop(props, "device", text="")


class VIEW3D_PT_animamimic_canonical(_Base, bpy.types.Panel):
    bl_label = "1. Canonical view"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        mesh = state.active_mesh(context)
        row = layout.row(align=True)
        row.prop(props, "camera")
        row.operator("animamimic.import_camera", text="", icon='IMPORT')
        layout.prop(props, "canonical_size")
        layout.prop(props, "prompt_motion")
        op_button(layout, context, "animamimic.render_canonical", text="Render canonical view", icon='RENDER_STILL')
        if mesh is not None and mesh.animamimic.camera is not None:
            layout.label(text=f"Camera: {mesh.animamimic.camera.name}", icon='CAMERA_DATA')
        if mesh is not None and mesh.animamimic.canonical_dir:
            layout.label(text=mesh.animamimic.canonical_dir, icon='FILE_FOLDER')


class VIEW3D_PT_animamimic_rig(_Base, bpy.types.Panel):
    bl_label = "2. Rig"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        mesh = state.active_mesh(context)
        from ..ops import writeback

        foreign = writeback.foreign_armatures(mesh) if mesh is not None else []
        if foreign and mesh.animamimic.armature != foreign[0]:
            # imported rig data: animating the rig the mesh already has comes first
            op_button(layout, context, "animamimic.rig", text=f"Use existing Armature {foreign[0].name!r}",
                      icon='ARMATURE_DATA', source="armature")
            layout.label(text="or build a new rig (the existing one is kept, switched off):")
        layout.prop(props, "rig_source")
        if props.rig_source in ("file", "unirig", "rignet"):
            layout.prop(props, "rig_path")
        op_button(layout, context, "animamimic.rig", text="Rig", icon='ARMATURE_DATA')
        arm = state.find_armature(state.active_mesh(context))
        if arm is not None:
            layout.label(text=f"Armature: {arm.name} ({len(arm.data.bones)} bones)", icon='BONE_DATA')


class VIEW3D_PT_animamimic_frames(_Base, bpy.types.Panel):
    bl_label = "3. Reference frames"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        if not len(props.clips):
            layout.label(text="Add a folder of frames (or a video) per motion", icon='INFO')
        for i, clip in enumerate(props.clips):
            box = layout.box()
            row = box.row(align=True)
            row.prop(clip, "enabled", text="")
            row.prop(clip, "name", text="")
            op = row.operator("animamimic.clip_remove", text="", icon='X')
            op.index = i
            box.prop(clip, "path", text="")
            why = state.clip_problem(clip) if clip.enabled else None
            if why:
                box.label(text=why, icon='ERROR')
        layout.operator("animamimic.clip_add", text="Add clip", icon='ADD')


class VIEW3D_PT_animamimic_animate(_Base, bpy.types.Panel):
    bl_label = "4. Animate"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        layout.prop(props, "iterations")
        row = layout.row()
        row.prop(props, "loop")
        sub = row.row()
        sub.enabled = props.loop
        sub.prop(props, "loop_frames")
        layout.prop(props, "root_motion", expand=True)
        layout.prop(props, "action_name")
        layout.prop(props, "show_advanced",
                    icon='DISCLOSURE_TRI_DOWN' if props.show_advanced else 'DISCLOSURE_TRI_RIGHT', emboss=False)
        if props.show_advanced:
            box = layout.box()
            box.label(text="Loss weights")
            for n in WEIGHT_NAMES:
                box.prop(props.weights, n)
            box.prop(props, "depth_prior")
            box.label(text="Perception plug-ins")
            for name in ("perceive_mask", "perceive_tracks", "perceive_depth", "weights_dir"):
                box.prop(props, name)
            box.prop(props, "track_iterations")
            box.prop(props, "time_limit")
            box.prop(props, "output_dir")
            box.prop(props, "cache_dir")
        op_button(layout, context, "animamimic.animate", text="Animate", icon='ACTION')
        arm = state.find_armature(state.active_mesh(context))
        act = state.active_action(arm)
        if act is not None:
            layout.label(text=f"Action: {act.name} ({int(act.frame_range[0])}-{int(act.frame_range[1])})",
                         icon='ACTION')
        op_button(layout, context, "animamimic.write_preview", text="Write preview", icon='IMAGE_DATA')


class VIEW3D_PT_animamimic_physics(_Base, bpy.types.Panel):
    bl_label = "5. Physics"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        props = state.settings(context)
        layout.prop(props, "stage2_enabled")
        col = layout.column()
        col.enabled = props.stage2_enabled
        col.prop(props, "shape_mode")
        col.prop(props, "stage2_iterations")
        col.prop(props, "stage2_silhouette_hold")
        col.prop(props, "stage2_crossing_guard")
        op_button(layout, context, "animamimic.refine_physics", text="Refine physics", icon='PHYSICS')


class VIEW3D_PT_animamimic_export(_Base, bpy.types.Panel):
    bl_label = "6. Export"
    bl_parent_id = "VIEW3D_PT_animamimic"

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        op_button(row, context, "animamimic.export_gltf", text="Export glTF", icon='EXPORT')
        op_button(row, context, "animamimic.export_fbx", text="Export FBX", icon='EXPORT')
        from ..ops.export_ops import validity_check

        layout.label(text=f"Check: {validity_check()}", icon='CHECKMARK')


CLASSES = (VIEW3D_PT_animamimic, VIEW3D_PT_animamimic_canonical, VIEW3D_PT_animamimic_rig,
           VIEW3D_PT_animamimic_frames, VIEW3D_PT_animamimic_animate, VIEW3D_PT_animamimic_physics,
           VIEW3D_PT_animamimic_export)


def register():
    from ..ops import animate_ops, canonical_ops, export_ops, physics_ops, preview, rig_ops

    _OPS.clear()
    for mod in (canonical_ops, rig_ops, animate_ops, physics_ops, export_ops, preview):
        for cls in mod.CLASSES:
            _OPS[cls.bl_idname] = cls


def unregister():
    _OPS.clear()
