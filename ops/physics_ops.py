"""Operator "Refine physics": stage 2 (Warp FEM soft tissue) on the active Action -> shape-key cache."""
from __future__ import annotations

import os

import bpy

from . import state, writeback
from .properties import config_from_props
from .runner import JobOperator, Plan


def _physics_job(ctx, mesh, rig, motion, cam, frames_path, cfg, cache_dir, fps):
    """Worker: reference (cached by perceive), VertexLoss, stage 2 refine. No bpy."""
    from ..animamimic_addon import pipeline
    from ..animamimic_addon.errors import InputError
    from ..animamimic_addon.fit.losses import VertexLoss
    from ..animamimic_addon.io.frames import load_frames
    from ..animamimic_addon.perceive import reference as reference_mod
    from ..animamimic_addon.physics import stage2

    device = pipeline.setup_torch(cfg)
    ctx.progress("frames", 0, 0, message=f"loading {frames_path}", fraction=0.0)
    frames = load_frames(frames_path, fps=fps)
    frames, cam = pipeline.working_frames(frames, cam, cfg.render.resolution)
    if frames.n_frames != motion.n_frames:
        raise InputError("Action", f"has {motion.n_frames} frames but its reference {frames_path} has "
                         f"{frames.n_frames}; animate again before refining")
    ctx.progress("perceive", 0, 0, message="reference (cached)", fraction=0.05)
    reference = reference_mod.process(frames, mesh, cam, cfg.perceive, cache_dir, ctx)
    loss_fn = VertexLoss(mesh, reference, reference.camera, cfg)
    vm, report = stage2.refine(mesh, rig, motion, loss_fn, cfg.stage2, ctx, device)
    return vm, report, list(reference.warnings)


def action_clip_path(context, action) -> str:
    """The frames folder an Action was fitted to (stored on it), else the clip of the same name."""
    src = getattr(action, "animamimic_source", "")
    if src:
        return bpy.path.abspath(src)
    props = state.settings(context)
    for i, c in enumerate(props.clips):
        if state.clip_action_name(props, c, i) == action.name and c.path:
            return bpy.path.abspath(c.path)
    return ""


def _save_physics_report(out_dir: str, action_name: str, report: dict) -> None:
    """Add the stage 2 report to the Action's report file (the preview plots its loss curve)."""
    import json

    from ..animamimic_addon.io.atomic import atomic_write_text, jsonable
    from .animate_ops import report_path

    path = report_path(out_dir, action_name)
    data = {}
    if os.path.isfile(path):
        try:
            with open(path, encoding="utf-8") as f:
                data = json.load(f)
        except (OSError, ValueError):
            data = {}
    data.setdefault("reports", {})["stage2"] = jsonable(report, finite=True)
    atomic_write_text(path, json.dumps(data, indent=1))


class AMM_OT_refine_physics(JobOperator, bpy.types.Operator):
    """Refine the active Action with soft-tissue physics (stage 2) and write it as a shape-key cache"""

    bl_idname = "animamimic.refine_physics"
    bl_label = "Refine physics"
    needs_camera = True

    @classmethod
    def reason_for(cls, context, mesh_obj):
        props = state.settings(context)
        if not props.stage2_enabled:
            return "physics refinement is switched off"
        arm = state.find_armature(mesh_obj)
        if arm is None:
            return "no rig yet: press Rig first"
        action = state.active_action(arm)
        if action is None:
            return "not animated yet: press Animate first"
        path = action_clip_path(context, action)
        if not path:
            return f"Action {action.name!r} has no reference frames: animate it from a clip"
        if not os.path.exists(path):
            return f"frames not found: {path}"
        return None

    @classmethod
    def build_plan(cls, context) -> Plan:
        from . import bridge

        scene, props, mesh_obj = state.selection(context)
        arm = state.find_armature(mesh_obj)
        action = state.active_action(arm)
        cfg = config_from_props(props)
        fps = scene.render.fps / scene.render.fps_base
        f0, f1 = (int(round(v)) for v in action.frame_range)
        mesh = state.rest_mesh(mesh_obj)
        rig = bridge.armature_to_rig(arm, mesh_obj)
        motion = bridge.action_to_motion(arm, action, fps, (f0, f1))
        cam = bridge.camera_from_blender(state.camera_for(context, mesh_obj), scene)
        path = action_clip_path(context, action)
        cache = state.cache_dir(context, mesh_obj)
        mesh_name, act_name, mode = mesh_obj.name, action.name, props.shape_mode
        out_dir = state.output_dir(context, mesh_obj)

        def apply(context, result):
            vm, report, warnings = result
            _save_physics_report(out_dir, act_name, report)
            writeback.write_shape_cache(bpy.data.objects[mesh_name], vm, bpy.data.actions[act_name], f0, mode)
            plan.info.setdefault("warnings", []).extend(list(warnings) + list(report.get("warnings", [])))
            loss, skin = report.get("loss_final"), report.get("loss_skinning")
            tail = f", loss {loss:.4g}" if isinstance(loss, (int, float)) else ""
            if isinstance(skin, (int, float)) and tail:
                tail += f" (skinning alone {skin:.4g})"
            hold = report.get("silhouette_hold") or {}
            if hold.get("displacement_kept", 1.0) < 1.0:
                tail += (f"; {100 * (1 - hold['displacement_kept']):.0f} % of the offsets held back "
                         "at the video's outline")
            found = (report.get("crossing_guard") or {}).get("found") or {}
            for check, why in (("crossings", "made new self-intersections"),
                               ("shading", "moved away from the video's colours"),
                               ("silhouette", "changed the video's outline")):
                if found.get(check):
                    tail += f"; displacement undone on {found[check]} faces (summed over frames) that {why}"
            if report.get("improved") is False:
                plan.info["warnings"].append("stage 2 neither reduced skinning artifacts at an equal fit nor clearly "
                                             "lowered the loss with the video's outline held (the shape keys were "
                                             "written as asked)")
            return f"{vm.n_frames} frames of shape keys ({mode}) on {mesh_name!r}{tail}"

        plan = Plan("Refine physics", _physics_job, (mesh, rig, motion, cam, path, cfg, cache, fps), apply,
                    targets=(mesh_name,))
        return plan


CLASSES = (AMM_OT_refine_physics,)
