"""Operator "Write preview": reference | result | result -45 deg | result +45 deg, side by side,
as a PNG image sequence next to the .blend, plus a loss-curve plot image.

The result is what Blender shows (the evaluated mesh: Armature and shape keys), drawn with a
small flat-shaded painter's rasteriser in OpenCV, so no GPU or render engine is needed.
"""
from __future__ import annotations

import json
import os

import bpy
import numpy as np

from . import state
from .animate_ops import report_path
from .physics_ops import action_clip_path
from .runner import JobOperator, Plan

BG = (0.93, 0.93, 0.93)
LIGHT = np.array([0.35, -0.45, 0.82])


def face_shade(vertices: np.ndarray, faces: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """(F,) Lambert shade in [0.25, 1] of each face for a light fixed to the camera (two-sided)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    nc = n @ world_to_cam[:3, :3].T
    light = LIGHT / np.linalg.norm(LIGHT)
    light_cam = np.array([light[0], light[1], -light[2]])  # towards the camera, up-left
    return 0.25 + 0.75 * np.abs(nc @ light_cam)


def render_mesh(vertices, faces, K, world_to_cam, width: int, height: int, color=(0.55, 0.62, 0.78),
                background=BG) -> np.ndarray:
    """(H, W, 3) float image of a flat-shaded mesh, faces drawn far to near (painter's algorithm)."""
    import cv2

    ss = 3  # 3x3 supersampling, then area-averaged: anti-aliased edges with exact coverage
    img = np.empty((height * ss, width * ss, 3), np.uint8)
    img[:] = (np.array(background) * 255).astype(np.uint8)
    from ..animamimic_addon.camera import project

    uv, z = project(vertices, K, world_to_cam)
    f = np.asarray(faces)
    zf = z[f]
    ok = (zf > 1e-6).all(1)
    f, depth = f[ok], zf[ok].mean(1)
    shade = face_shade(np.asarray(vertices, np.float64), f, np.asarray(world_to_cam, np.float64))
    order = np.argsort(-depth)
    # pixel centres sit at integer + 0.5 in the camera model and at integers in cv2 (4 bits of sub-pixel precision)
    pts = np.round((uv[f[order]] * ss - 0.5) * 16).astype(np.int32)
    col = (np.clip(shade[order, None] * np.array(color)[None], 0, 1) * 255).astype(np.uint8)
    for p, c in zip(pts, col):
        cv2.fillConvexPoly(img, p, (int(c[0]), int(c[1]), int(c[2])), lineType=cv2.LINE_8, shift=4)
    img = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return img.astype(np.float32) / 255.0


def fit_height(image: np.ndarray, height: int) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if h == height:
        return image
    return cv2.resize(image, (max(1, int(round(w * height / h))), height), interpolation=cv2.INTER_AREA)


def label(image: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = np.ascontiguousarray(image.copy())
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0.1, 0.1, 0.1), 1, cv2.LINE_AA)
    return out


def plot_curves(curves: dict, width: int = 640, height: int = 360, log: bool = True) -> np.ndarray:
    """(H, W, 3) float image of loss curves (one coloured line each, log-scaled y, axes and legend) drawn with cv2."""
    import cv2

    img = np.ones((height, width, 3), np.float32)
    left, right, top, bottom = 64, 16, 16, 40
    cv2.rectangle(img, (left, top), (width - right, height - bottom), (0.3, 0.3, 0.3), 1)
    series = {k: np.array([np.nan if v is None else v for v in vs], np.float64) for k, vs in curves.items() if len(vs)}
    vals = (np.concatenate([s[np.isfinite(s) & ((s > 0) | (not log))] for s in series.values()]) if series
            else np.array([]))
    if vals.size == 0:
        cv2.putText(img, "no loss values", (left + 10, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1,
                    cv2.LINE_AA)
        return img
    tf = (lambda a: np.log10(np.maximum(a, 1e-30))) if log else (lambda a: a)
    lo, hi = float(tf(vals).min()), float(tf(vals).max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    n_max = max(len(s) for s in series.values())
    palette = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
               (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]
    W, H = width - left - right, height - top - bottom
    for i, (name, s) in enumerate(series.items()):
        c = palette[i % len(palette)][::-1]  # BGR order in the float image, converted on write
        x = left + np.arange(len(s)) * W / max(1, n_max - 1)
        ok = np.isfinite(s) & ((s > 0) | (not log))
        y = top + H * (1 - (tf(np.where(ok, s, 1.0)) - lo) / (hi - lo))
        pts = np.stack([x, y], 1)
        run = []
        for k in range(len(s)):
            if ok[k]:
                run.append(pts[k])
            if (not ok[k] or k == len(s) - 1) and len(run) > 1:
                cv2.polylines(img, [np.round(np.array(run) * 16).astype(np.int32)], False, c, 1, cv2.LINE_AA, shift=4)
            if not ok[k]:
                run = []
        cv2.putText(img, name, (width - right - 150, top + 18 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, c, 1,
                    cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        v = lo + (hi - lo) * (1 - frac)
        text = f"{10 ** v:.3g}" if log else f"{v:.3g}"
        cv2.putText(img, text, (4, int(top + H * frac) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"iteration (0..{n_max - 1})", (left + W // 2 - 60, height - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1, cv2.LINE_AA)
    return img


def curves_from_report(report: dict) -> dict:
    """Loss curves {name: [values]} found in an Animate report file (stage 1 and, if present, stage 2)."""
    out = {}
    reps = report.get("reports", report)
    for stage in ("stage1", "stage2"):
        r = reps.get(stage) if isinstance(reps, dict) else None
        if not isinstance(r, dict):
            continue
        c = r.get("loss_curve") or r.get("loss_per_iteration")
        if isinstance(c, list) and c:
            out[f"{stage} loss"] = c
        for k, v in (r.get("loss_curves") or {}).items():
            if isinstance(v, list) and v:
                out[f"{stage} {k}"] = v
    return out


def write_png(path: str, rgb: np.ndarray) -> None:
    import cv2

    img = (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
    if not cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def _preview_job(ctx, verts_T, faces, K, w2c, size, frames_path, fps, report, out_dir, prefix, views_deg):
    """Worker: draw every frame's panels and write the PNG sequence and the loss plot. No bpy."""
    from ..animamimic_addon.io.frames import load_frames

    width, height = size
    ref = None
    if frames_path:
        ref = load_frames(frames_path, fps=fps).images
    os.makedirs(out_dir, exist_ok=True)
    center = 0.5 * (verts_T[0].min(0) + verts_T[0].max(0))
    from ..animamimic_addon.camera import orbit_matrix

    cams = [("result", w2c)] + [(f"{d:+g} deg", orbit_matrix(w2c, d, center)) for d in views_deg]
    paths = []
    T = len(verts_T)
    for t in range(T):
        panels = []
        if ref is not None:
            r = ref[min(t, len(ref) - 1)]
            panels.append(label(fit_height(r, height), "reference"))
        for name, m in cams:
            panels.append(label(render_mesh(verts_T[t], faces, K, m, width, height), name))
        p = os.path.join(out_dir, f"{prefix}{t + 1:04d}.png")
        write_png(p, np.concatenate(panels, axis=1))
        paths.append(p)
        ctx.progress("preview", t + 1, T, message=f"frame {t + 1}/{T}", fraction=(t + 1) / T)
    curve_path = ""
    curves = curves_from_report(report) if report else {}
    if curves:
        curve_path = os.path.join(out_dir, f"{prefix}loss.png")
        write_png(curve_path, plot_curves(curves))
    return paths, curve_path


def evaluated_vertices(context, obj, frames) -> tuple[np.ndarray, np.ndarray]:
    """(T, V, 3) world-space vertices of the evaluated object at each frame and (F, 3) triangles."""
    scene = context.scene
    keep = scene.frame_current
    out, faces = [], None
    try:
        for f in frames:
            scene.frame_set(int(f))
            dg = context.evaluated_depsgraph_get()
            ev = obj.evaluated_get(dg)
            me = ev.to_mesh()
            try:
                n = len(me.vertices)
                co = np.empty(n * 3, np.float32)
                me.vertices.foreach_get("co", co)
                co = co.reshape(n, 3).astype(np.float64)
                M = np.array(ev.matrix_world, np.float64)
                out.append(co @ M[:3, :3].T + M[:3, 3])
                if faces is None:
                    me.calc_loop_triangles()
                    tri = np.empty(len(me.loop_triangles) * 3, np.int32)
                    me.loop_triangles.foreach_get("vertices", tri)
                    faces = tri.reshape(-1, 3).astype(np.int64)
            finally:
                ev.to_mesh_clear()
    finally:
        scene.frame_set(keep)
    return np.stack(out).astype(np.float32), faces


class AMM_OT_write_preview(JobOperator, bpy.types.Operator):
    ("""Write reference | result | -45 deg | +45 deg side by side as an image sequence next to the .blend, """
     """and a loss plot""")

    bl_idname = "animamimic.write_preview"
    bl_label = "Write preview"
    needs_rig = needs_camera = True

    max_frames: bpy.props.IntProperty(name="Max frames", default=0, min=0,
                                      description="Stop after this many frames (0 = the whole Action)")
    height: bpy.props.IntProperty(name="Height", default=256, min=32, max=2048)

    @classmethod
    def reason_for(cls, context, mesh_obj):
        if state.active_action(state.find_armature(mesh_obj)) is None:
            return "not animated yet: press Animate first"
        return None

    @classmethod
    def build_plan(cls, context, max_frames: int = 0, height: int = 256, out_dir: str | None = None,
                   prefix: str | None = None) -> Plan:
        from . import bridge

        scene = context.scene
        mesh_obj = state.active_mesh(context)
        arm = state.find_armature(mesh_obj)
        action = state.active_action(arm)
        cam = bridge.camera_from_blender(state.camera_for(context, mesh_obj), scene)
        f0, f1 = (int(round(v)) for v in action.frame_range)
        frames = list(range(f0, f1 + 1))[: max_frames or None]
        verts_T, faces = evaluated_vertices(context, mesh_obj, frames)
        small = cam.scaled((max(8, int(round(cam.width * height / cam.height))), int(height)))
        K, size = small.K, (small.width, small.height)
        fps = scene.render.fps / scene.render.fps_base
        out_dir = out_dir or os.path.join(state.output_dir(context, mesh_obj), "preview")
        prefix = f"{bpy.path.clean_name(action.name)}_" if prefix is None else prefix
        rp = report_path(state.output_dir(context, mesh_obj), action.name)
        report = {}
        if os.path.isfile(rp):
            with open(rp, encoding="utf-8") as fh:
                report = json.load(fh)
        frames_path = action_clip_path(context, action)
        if frames_path and not os.path.exists(frames_path):
            frames_path = ""
        from .properties import config_from_props

        deg = float(config_from_props(state.settings(context)).render.novel_view_deg)
        views = (-deg, deg)

        def apply(context, result):
            paths, curve = result
            name = os.path.basename(paths[0])
            img = bpy.data.images.get(name)
            if img is not None:
                bpy.data.images.remove(img)
            img = bpy.data.images.load(paths[0], check_existing=False)
            img.source = 'SEQUENCE'
            img.name = name
            extra = f" and {os.path.basename(curve)}" if curve else ""
            if not frames_path:
                plan.info.setdefault("warnings", []).append("no reference frames found; preview shows the result only")
            return f"{len(paths)} frames in {out_dir}{extra}"

        plan = Plan("Write preview", _preview_job,
                    (verts_T, faces, K, cam.world_to_cam.copy(), size, frames_path, fps, report, out_dir, prefix,
                     views), apply, targets=(), info={"out_dir": out_dir})
        return plan

    def plan_for(self, context) -> Plan:
        return self.build_plan(context, self.max_frames, self.height)


CLASSES = (AMM_OT_write_preview,)
