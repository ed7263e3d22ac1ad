"""Operator "Render canonical view": the image (and a suggested prompt) the artist gives to an
image-to-video model, rendered from the camera the fit will use, which is stored on the object."""
from __future__ import annotations

import bpy

from . import state, writeback
from .runner import JobOperator, Plan


def _canonical_job(ctx, mesh, cam, res, out_dir, name, action):
    """Worker: render the canonical view (auto-framed when ``cam`` is None) on a flat background far
    from the object's colours (easy to key in the video), and write its files. No bpy."""
    from ..animamimic_addon.perceive import canonical

    ctx.progress("canonical", 0, 1, message="rendering the canonical view", fraction=0.1)
    img, cam = canonical.canonical_view(mesh, cam, res, background="auto")
    prompt = canonical.motion_prompt(name, action=action, background=img[0, 0])
    ctx.check_cancel()
    paths = canonical.save_canonical(out_dir, img, cam, prompt)
    ctx.progress("canonical", 1, 1, message="written", fraction=1.0)
    return cam, paths


class AMM_OT_render_canonical(JobOperator, bpy.types.Operator):
    """Render the canonical view of the selected mesh (image + camera + suggested prompt for an image-to-video model)"""

    bl_idname = "animamimic.render_canonical"
    bl_label = "Render canonical view"

    @classmethod
    def build_plan(cls, context) -> Plan:
        from . import bridge

        scene, props, mesh_obj = state.selection(context)
        mesh = state.rest_mesh(mesh_obj)
        cam_obj = props.camera or scene.camera
        size = int(props.canonical_size)
        cam = bridge.camera_from_blender(cam_obj, scene).scaled(size) if cam_obj is not None else None
        out_dir = state.output_dir(context, mesh_obj)
        action = props.prompt_motion.strip() or "moves naturally"
        mesh_name = mesh_obj.name
        cam_name = cam_obj.name if cam_obj is not None else None

        def apply(context, result):
            cam_rec, paths = result
            obj = bpy.data.objects[mesh_name]
            if cam_name is not None:
                cam_o = bpy.data.objects[cam_name]
                writeback.use_camera(cam_o, obj, context.scene)
            else:
                cam_o = writeback.write_camera(cam_rec, obj, context.scene)
            obj.animamimic.canonical_dir = out_dir
            return (f"canonical.png ({cam_rec.width}x{cam_rec.height}), camera.json, prompt.txt in {out_dir}; "
                    f"camera {cam_o.name!r}")

        return Plan("Render canonical view", _canonical_job, (mesh, cam, size, out_dir, mesh_name, action), apply,
                    targets=(mesh_obj.name,), info={"out_dir": out_dir})


class AMM_OT_import_camera(bpy.types.Operator):
    """Import a camera.json (written by Render canonical view or batch) as the camera the fit uses"""

    bl_idname = "animamimic.import_camera"
    bl_label = "Import camera.json"
    bl_options = {'REGISTER', 'UNDO'}

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', default="")
    filter_glob: bpy.props.StringProperty(default="*.json", options={'HIDDEN'})

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def execute(self, context):
        import json

        from ..animamimic_addon.records import Camera

        path = bpy.path.abspath(self.filepath)
        try:
            with open(path, encoding="utf-8") as fh:
                cam = Camera.from_dict(json.load(fh))
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.report({'ERROR'}, f"{path}: not a camera.json ({type(e).__name__}: {e})")
            return {'CANCELLED'}
        mesh_obj = state.active_mesh(context)
        name = f"{mesh_obj.name}_camera" if mesh_obj is not None else "AnimaMimic_camera"
        try:
            cam_o = writeback.write_camera(cam, mesh_obj, context.scene, name=name)
        except Exception as e:  # noqa: BLE001 - bad intrinsics etc.: one line
            self.report({'ERROR'}, f"{path}: {e}")
            return {'CANCELLED'}
        msg = f"Import camera: {cam_o.name!r} ({cam.width}x{cam.height}) from {path}"
        state.settings(context).last_result = msg
        self.report({'INFO'}, msg)
        return {'FINISHED'}


CLASSES = (AMM_OT_render_canonical, AMM_OT_import_camera)
