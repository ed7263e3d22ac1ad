"""Operator "Render canonical view": the image (and a suggested prompt) the artist gives to an
image-to-video model, rendered from the camera the fit will use, which is stored on the object."""
from __future__ import annotations

import json
import os

import bpy

from . import state
from .runner import JobOperator, Plan

PROMPT_TEMPLATE = ("A {name} {motion}, full body always in frame, seen from a fixed camera that does not move, "
                   "plain {background} background, even lighting, no cuts, no camera motion, the {name} keeps its "
                   "shape and colours.")


def motion_prompt(name: str, motion: str, background: str = "light grey") -> str:
    """The suggested image-to-video prompt for an object name and a motion phrase."""
    clean = " ".join(name.replace("_", " ").replace(".", " ").split()).lower() or "character"
    return PROMPT_TEMPLATE.format(name=clean, motion=motion.strip() or "moves naturally", background=background)


def _atomic_write_bytes(path: str, data: bytes) -> None:
    tmp = f"{path}.partial-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def scaled_camera(cam, longest: int):
    """The camera with its image resized so the longest side is ``longest`` pixels (same field of view)."""
    from ..animamimic_addon.pipeline import fit_camera

    s = longest / max(cam.width, cam.height)
    return fit_camera(cam, max(8, int(round(cam.width * s))), max(8, int(round(cam.height * s))))


def _canonical_job(ctx, mesh, cam, auto_size, out_dir, prompt):
    """Worker: auto-frame when no camera was given, render the canonical view, write the files. No bpy."""
    import cv2
    import numpy as np

    from ..animamimic_addon.perceive import canonical

    if cam is None:
        from ..animamimic_addon.render.camera import frame_object

        cam = frame_object(mesh.vertices, auto_size[0], auto_size[1])
    ctx.progress("canonical", 0, 1, message="rendering the canonical view", fraction=0.1)
    view = canonical.canonical_view(mesh, cam, max(cam.width, cam.height))
    rgb = view.image if hasattr(view, "image") else (view["image"] if isinstance(view, dict) else view[0])
    cam_out = getattr(view, "camera", None) or (view.get("camera") if isinstance(view, dict) else None) or cam
    os.makedirs(out_dir, exist_ok=True)
    img = (np.clip(np.asarray(rgb)[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError("could not encode canonical.png")
    _atomic_write_bytes(os.path.join(out_dir, "canonical.png"), buf.tobytes())
    _atomic_write_bytes(os.path.join(out_dir, "camera.json"), json.dumps(cam_out.to_dict(), indent=1).encode())
    _atomic_write_bytes(os.path.join(out_dir, "prompt.txt"), (prompt + "\n").encode())
    ctx.progress("canonical", 1, 1, message="written", fraction=1.0)
    return cam_out, img.shape[1], img.shape[0]


class AMM_OT_render_canonical(JobOperator, bpy.types.Operator):
    """Render the canonical view of the selected mesh (image + camera + suggested prompt for an image-to-video model)"""

    bl_idname = "animamimic.render_canonical"
    bl_label = "Render canonical view"

    @classmethod
    def reason(cls, context):
        if state.active_mesh(context) is None:
            return "select a mesh object"
        return None

    @classmethod
    def build_plan(cls, context) -> Plan:
        from . import bridge

        scene = context.scene
        props = state.settings(context)
        mesh_obj = state.active_mesh(context)
        mesh = bridge.mesh_from_object(mesh_obj)
        cam_obj = props.camera or scene.camera
        size = int(props.canonical_size)
        if cam_obj is not None:
            cam = scaled_camera(bridge.camera_from_blender(cam_obj, scene), size)
            auto = None
        else:
            rx, ry = scene.render.resolution_x, scene.render.resolution_y
            s = size / max(rx, ry)
            cam, auto = None, (max(8, int(round(rx * s))), max(8, int(round(ry * s))))
        out_dir = state.output_dir(context, mesh_obj)
        prompt = motion_prompt(mesh_obj.name, props.prompt_motion)
        mesh_name = mesh_obj.name
        cam_name = cam_obj.name if cam_obj is not None else None

        def apply(context, result):
            cam_rec, w, h = result
            obj = bpy.data.objects[mesh_name]
            if cam_name is not None:
                cam_o = bpy.data.objects[cam_name]
            else:
                cam_o = bridge.camera_to_blender(cam_rec, f"{mesh_name}_canonical")
                if cam_o.name not in context.scene.collection.all_objects:
                    context.scene.collection.objects.link(cam_o)
                if context.scene.camera is None:
                    context.scene.camera = cam_o
            obj.animamimic.camera = cam_o
            obj.animamimic.canonical_dir = out_dir
            return f"canonical.png ({w}x{h}), camera.json, prompt.txt in {out_dir}; camera {cam_o.name!r}"

        return Plan("Render canonical view", _canonical_job, (mesh, cam, auto, out_dir, prompt), apply,
                    targets=(mesh_obj.name,), info={"out_dir": out_dir})


CLASSES = (AMM_OT_render_canonical,)
