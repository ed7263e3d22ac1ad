"""Operator "Animate": stage 1 on every enabled reference clip, one named Action per clip."""
from __future__ import annotations

import json
import os

import bpy

from . import state, writeback
from .motion_post import edit_motion
from .properties import config_from_props
from .runner import JobOperator, Plan, format_losses


def report_path(out_dir: str, action_name: str) -> str:
    return os.path.join(out_dir, f"{bpy.path.clean_name(action_name)}_report.json")


def _animate_job(ctx, mesh, rig, cam, clips, cfg, cache_dir, fps, post):
    """Worker: perceive + stage 1 per clip, then loop / in-place edits. No bpy."""
    from ..animamimic_addon import pipeline
    from ..animamimic_addon.io.frames import load_frames
    from ..animamimic_addon.job import SpanContext

    out = []
    n = len(clips)
    for i, (name, path) in enumerate(clips):
        sub = SpanContext(ctx, i / n, (i + 1) / n, prefix=f"{name}: " if n > 1 else "")
        sub.progress("frames", 0, 0, message=f"loading {path}", fraction=0.0)
        frames = load_frames(path, fps=fps)
        res = pipeline.run_pipeline(mesh, frames, cfg, camera=cam, rig=rig, cache_dir=cache_dir, ctx=sub,
                                    stages=("perceive", "stage1"), stage2_policy="never")
        motion, edits = edit_motion(res.motion, rig, name, in_place=post["in_place"], loop=post["loop"],
                                    loop_frames=post["loop_frames"], diagonal=mesh.diagonal())
        warnings = list(res.warnings) + edits
        out.append(dict(name=name, path=path, motion=motion, report=res.reports, seconds=res.seconds,
                        warnings=warnings))
    return out


class AMM_OT_animate(JobOperator, bpy.types.Operator):
    """Fit the rig's motion to each enabled reference clip (stage 1) and write one Action per clip"""

    bl_idname = "animamimic.animate"
    bl_label = "Animate"
    needs_rig = needs_camera = True

    @classmethod
    def reason_for(cls, context, mesh_obj):
        props = state.settings(context)
        clips = state.enabled_clips(props)
        if not clips:
            return "no frames folder: add a reference clip"
        for _, clip in clips:
            why = state.clip_problem(clip)
            if why:
                return why
        return None

    @classmethod
    def build_plan(cls, context) -> Plan:
        from . import bridge

        scene, props, mesh_obj = state.selection(context)
        arm = state.find_armature(mesh_obj)
        cam_obj = state.camera_for(context, mesh_obj)
        cfg = config_from_props(props)
        mesh = state.rest_mesh(mesh_obj)
        rig = bridge.armature_to_rig(arm, mesh_obj)
        rig.validate(mesh.n_vertices)
        cam = bridge.camera_from_blender(cam_obj, scene)
        clips = [(state.clip_action_name(props, c, i), os.path.abspath(bpy.path.abspath(c.path)))
                 for i, c in state.enabled_clips(props)]
        names = [n for n, _ in clips]
        if len(set(names)) != len(names):
            from ..animamimic_addon.errors import InputError

            raise InputError("reference clips", "two clips give the same Action name; rename one")
        fps = scene.render.fps / scene.render.fps_base
        post = dict(in_place=props.root_motion == "in_place", loop=bool(props.loop), loop_frames=int(props.loop_frames))
        out_dir = state.output_dir(context, mesh_obj)
        cache = state.cache_dir(context, mesh_obj)
        mesh_name, arm_name = mesh_obj.name, arm.name
        frame_start = int(scene.frame_start)

        def apply(context, results):
            arm_obj = bpy.data.objects[arm_name]
            clips_out = [writeback.ClipMotion(r["name"], r["motion"], r["path"]) for r in results]
            actions, warnings = writeback.write_actions(arm_obj, rig, clips_out, frame_start, context.scene)
            plan.info.setdefault("warnings", []).extend(warnings)
            from ..animamimic_addon.io.atomic import atomic_write_text, jsonable

            parts = []
            for r, act in zip(results, actions):
                rep = dict(action=act.name, frames=r["path"], reports=r["report"], seconds=r["seconds"],
                           warnings=r["warnings"])
                atomic_write_text(report_path(out_dir, act.name), json.dumps(jsonable(rep, finite=True), indent=1))
                s1 = r["report"].get("stage1", {})
                terms = format_losses(s1.get("final") or {})
                parts.append(f"{act.name} ({r['motion'].n_frames} frames, loss {s1.get('loss', float('nan')):.4g}"
                             + (f": {terms})" if terms else ")"))
                plan.info.setdefault("warnings", []).extend(r["warnings"])
            return "Actions " + ", ".join(parts)

        plan = Plan("Animate", _animate_job, (mesh, rig, cam, clips, cfg, cache, fps, post), apply,
                    targets=(mesh_name, arm_name), info={"out_dir": out_dir})
        return plan


class AMM_OT_clip_add(bpy.types.Operator):
    """Add a reference clip (a frames folder that becomes one named Action)"""

    bl_idname = "animamimic.clip_add"
    bl_label = "Add clip"
    bl_options = {'REGISTER', 'UNDO'}

    path: bpy.props.StringProperty(name="Frames", subtype='FILE_PATH', default="")
    name: bpy.props.StringProperty(name="Action name", default="")

    def execute(self, context):
        props = state.settings(context)
        clip = props.clips.add()
        clip.path = self.path
        clip.name = self.name or (props.action_name if len(props.clips) == 1
                                  else f"{props.action_name}.{len(props.clips) - 1:03d}")
        props.clip_index = len(props.clips) - 1
        return {'FINISHED'}


class AMM_OT_clip_remove(bpy.types.Operator):
    """Remove the reference clip"""

    bl_idname = "animamimic.clip_remove"
    bl_label = "Remove clip"
    bl_options = {'REGISTER', 'UNDO'}

    index: bpy.props.IntProperty(default=-1)

    @classmethod
    def poll(cls, context):
        if not len(state.settings(context).clips):
            cls.poll_message_set("no reference clip to remove")
            return False
        return True

    def execute(self, context):
        props = state.settings(context)
        i = self.index if self.index >= 0 else props.clip_index
        if not 0 <= i < len(props.clips):
            self.report({'ERROR'}, f"no reference clip number {i}")
            return {'CANCELLED'}
        props.clips.remove(i)
        props.clip_index = max(0, min(props.clip_index, len(props.clips) - 1))
        return {'FINISHED'}


CLASSES = (AMM_OT_animate, AMM_OT_clip_add, AMM_OT_clip_remove)
