"""Benchmark against ground truth: render an artist clip, strip the rig, recover, compare.

For each skinned, animated glTF: pick a clip, sample it (the first frames ease in from
the rest pose, as an image-to-video model starts from the canonical image), render it
from a fixed auto-framed camera to a frames folder, run the pipeline exactly as a user
would (heuristic rig, default perception, stage 1, stage 2), then compare.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import time
import traceback
from pathlib import Path

import numpy as np

from ..config import Config, preset
from ..records import Camera, Mesh, Motion
from ..render.clips import ClipNotFound, ease_in_from_rest, pick_clip, render_depth, render_frames  # noqa: F401 (used by tests)
from . import metrics as M

VARIANTS = ("rest", "full", "no_track", "no_mask", "no_rgb", "no_depth", "stage1", "stage1+2", "oracle_depth",
            "oracle_perception", "oracle_3d", "no_articulation", "no_ground", "no_body_init", "no_flip", "plain",
            "ground", "no_gait", "no_medial", "medial", "no_abduction", "abduction",
            "anchor_trunk", "anchor_mean_trunk")
# stage-1 ablations of the anatomy priors, the whole-body initialisation, the depth-flip search and the paired-limb
# (gait) prior (stage 2 off):
# plain = all of them off; ground = the ground and contact priors on (off by default); no_medial / medial = the
# medial-axis limb term (fit/medial.py) off / on; no_abduction / abduction = the twins' abduction term
# (fit/abduction.py) off / on; anchor_trunk = the depth anchor on the mean depth of the vertices no limb chain
# carries (stage1.depth_anchor_mode = "trunk") instead of the auto mode's; anchor_mean_trunk = both at half weight
ABLATIONS = {"no_articulation": ("articulation",), "no_ground": ("ground",), "no_body_init": ("body_init",),
             "no_flip": ("flip",), "no_gait": ("gait",), "no_medial": ("medial",), "no_abduction": ("abduction",),
             "plain": ("articulation", "ground", "body_init", "flip", "gait")}


class TrueVertexLoss:
    """Stage-1 loss replaced by the mean 3D distance to the true vertices (% of the diagonal).

    Variant ``oracle_3d``: the best this rig and parameterisation can do with perfect 3D
    information, i.e. the floor under any image-based fit.
    """

    warnings: tuple = ()
    use_track = False
    needs_render = False

    def __init__(self, true_vertices: np.ndarray, diag: float, device: str = "cpu"):
        import torch

        self.truth = torch.as_tensor(true_vertices, dtype=torch.float32, device=device)
        self.scale = 100.0 / max(float(diag), 1e-9)

    def __call__(self, verts, frame_index, context: int = 0, n_total: int = 1, render_terms: bool = True):
        d = (verts[context:] - self.truth[frame_index[context:].to(self.truth.device)]).norm(dim=-1).mean(-1)
        loss = d.sum() * self.scale / n_total
        return loss, {"vertex_3d": loss.detach()}


def perfect_perception(reference, true_T: np.ndarray, mesh: Mesh, device: str = "cpu"):
    """The reference as perfect perception would give it: every track point at its true place in every frame
    (tracked through occlusion) and the true depth maps (variant ``oracle_perception``)."""
    from ..perceive.tracks import surface_points

    cam = reference.camera
    xy = np.stack([cam.project(surface_points(v, mesh.faces, reference.track_face, reference.track_bary))[0]
                   for v in true_T])
    return dataclasses.replace(reference, tracks=xy.astype(np.float32), track_vis=np.ones(xy.shape[:2], np.float32),
                               depth=render_depth(true_T, mesh, cam, device))


def novel_cameras(cam: Camera, center: np.ndarray, degrees: float) -> list:
    return [cam.orbit(-degrees, center), cam.orbit(degrees, center)]


def contact_sheet(path: str, ref: np.ndarray, ours: np.ndarray, left: np.ndarray, right: np.ndarray,
                  n_rows: int = 4) -> None:
    """PNG: rows = a few frames; columns = reference | ours (input view) | ours -45 | ours +45."""
    import cv2

    from ..io.atomic import atomic_path

    T = ref.shape[0]
    idx = np.unique(np.linspace(0, T - 1, min(n_rows, T)).round().astype(int))
    rows = [np.concatenate([ref[i], ours[i], left[i], right[i]], axis=1) for i in idx]
    img = (np.clip(np.concatenate(rows, axis=0), 0, 1) * 255).astype(np.uint8)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(tmp + ".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {path}")
        os.replace(tmp + ".png", tmp)


def physics_truth(mesh: Mesh, rig, motion: Motion, cfg: Config, youngs: float, device: str = "cpu"):
    """(T, V, 3) ground truth that is not skinning: the artist rig's true motion driving stage 2's
    simulation at a uniform Young's modulus ``youngs``, and a small report (deviation from LBS)."""
    import math

    import torch

    from ..physics import stage2 as S2

    c2 = dataclasses.replace(cfg.stage2, youngs=float(youngs))
    scene = S2.Scene(mesh, rig, motion, c2, device)
    logE = torch.full((scene.system.n_tets,), math.log(float(youngs)), dtype=torch.float64, device=scene.device)
    with torch.no_grad():
        Y = scene.surface(scene.simulate(logE, S2.SolverOptions.from_config(c2), c2.substeps)).cpu().numpy()
    lbs = scene.y_skin.cpu().numpy()
    dev = np.linalg.norm(Y - lbs, axis=-1) / max(mesh.diagonal(), 1e-9) * 100
    return Y.astype(np.float32), {"youngs": float(youngs), "n_tets": int(scene.system.n_tets),
                                  "mean_dev_from_lbs_pct": float(dev.mean()), "max_dev_from_lbs_pct": float(dev.max())}


def variant_config(base: Config, variant: str) -> Config:
    cfg = dataclasses.replace(base)
    cfg.stage1 = dataclasses.replace(base.stage1, weights=dataclasses.replace(base.stage1.weights))
    cfg.stage2 = dataclasses.replace(base.stage2)
    w = cfg.stage1.weights
    if variant == "no_track":
        w.track = 0.0
    elif variant == "no_mask":
        w.mask = 0.0
    elif variant == "no_rgb":
        w.rgb = 0.0
    elif variant == "no_depth":
        w.depth = 0.0
    for part in ABLATIONS.get(variant, ()):
        setattr(cfg.stage1, part, dataclasses.replace(getattr(cfg.stage1, part), enabled=False))
    if variant == "ground":
        cfg.stage1.ground = dataclasses.replace(cfg.stage1.ground, enabled=True)
    if variant == "medial":  # the medial-axis limb term on (fit/medial.py)
        cfg.stage1.medial = dataclasses.replace(cfg.stage1.medial, enabled=True)
    if variant == "abduction":  # the twins' abduction term on (fit/abduction.py)
        cfg.stage1.abduction = dataclasses.replace(cfg.stage1.abduction, enabled=True)
    if variant == "anchor_trunk":  # the depth anchor leaves the limbs' depth alone (fit/stage1.py trunk_vertices)
        cfg.stage1.depth_anchor_mode = "trunk"
    if variant == "anchor_mean_trunk":
        cfg.stage1.depth_anchor_mode = "mean+trunk"
    if variant not in ("full", "stage1+2"):  # stage 2 runs in these two only
        cfg.stage2.enabled = False
    if variant == "oracle_perception":  # every point is seen: no visibility from the fitted mesh's z-buffer
        cfg.stage1.track_occlusion_every = 0
    if variant == "oracle_3d":  # no image terms: no anchor, no clip penalty, a faster lr, more (cheap) steps
        cfg.stage1.depth_anchor, cfg.stage1.lateral_prior, cfg.stage1.weights.reg = 0.0, 0.0, 0.0
        cfg.stage1.lr, cfg.stage1.iterations = 3e-2, 400
    return cfg


def _peak_mem_mb(device: str) -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if device.startswith("cuda"):
        import torch

        rss = max(rss, torch.cuda.max_memory_allocated() / 2 ** 20)
    return int(rss)


def artifact_metrics(pred_T: np.ndarray, mesh: Mesh, blend_mask, every: int = 4) -> dict:
    """Skinning artifacts of a trajectory: blend-zone triangle-area distortion, self-intersections per frame."""
    from ..physics import metrics as PM

    return {"blend_area_distortion": PM.area_distortion(pred_T, mesh.vertices, mesh.faces, blend_mask),
            "self_intersections": PM.mean_self_intersections(pred_T, mesh.faces, every)}


def evaluate(pred_T: np.ndarray, true_T: np.ndarray, mesh: Mesh, cam: Camera, ref_rgb: np.ndarray,
             ref_alpha: np.ndarray, reference, novel: list, device: str, fps: float, truth_novel: list,
             background=1.0, blend_mask=None):
    """All metrics of one prediction; returns (metrics dict, renders for the contact sheet).

    ``blend_mask`` (F,) bool: the faces near joints (the artist rig's blend zones) for the
    skinning-artifact measures (``artifact_metrics``); None skips them.
    """
    diag = mesh.diagonal()
    rgb, alpha = render_frames(pred_T, mesh, cam, device, background=background)
    out = {"vertex_err_pct_diag": M.vertex_error_pct(pred_T, true_T, diag),
           "input_ssim": M.ssim(rgb, ref_rgb), "input_psnr": M.psnr(rgb, ref_rgb),
           "input_mask_iou": M.mask_iou(alpha, ref_alpha)}
    ious, ssims, views = [], [], []
    for c, (t_rgb, t_alpha) in zip(novel, truth_novel):
        n_rgb, n_alpha = render_frames(pred_T, mesh, c, device, background=background)
        ious.append(M.mask_iou(n_alpha, t_alpha))
        ssims.append(M.ssim(n_rgb, t_rgb))
        views.append(n_rgb)
    out["novel_mask_iou"] = float(np.mean(ious))
    out["novel_ssim"] = float(np.mean(ssims))
    out["jitter"] = M.jitter_pct(pred_T, diag, fps)
    out["accel_err_pct_diag"] = M.acceleration_error_pct(pred_T, true_T, diag)
    if reference is not None and len(reference.track_face):
        import torch

        from .. import render as R

        pts_p = M.surface_points(pred_T, mesh.faces, reference.track_face, reference.track_bary)
        pts_t = M.surface_points(true_T, mesh.faces, reference.track_face, reference.track_bary)
        xp, _ = R.project(torch.as_tensor(pts_p, dtype=torch.float64), cam)
        xt, _ = R.project(torch.as_tensor(pts_t, dtype=torch.float64), cam)
        out["track_err_px"] = float((xp - xt).norm(dim=-1).mean())
    else:
        out["track_err_px"] = None
    if blend_mask is not None:
        out.update(artifact_metrics(pred_T, mesh, blend_mask))
    return out, (rgb, views)


@dataclasses.dataclass
class BenchCase:
    """One asset, clip and azimuth made ready to fit: the truth, its renders, and the user's inputs."""

    mesh: Mesh
    true_T: np.ndarray
    cam: Camera  # the metrics' camera (at --res)
    bg: tuple
    ref_rgb: np.ndarray
    ref_alpha: np.ndarray
    novel: list
    truth_novel: list
    rig: object  # the heuristic rig, as a user gets it
    reference: object
    blend_mask: np.ndarray
    t_rig: float
    t_perc: float
    label: str = ""  # asset and case, for log lines


_STAGE2_KEYS = ("improved", "loss_skinning", "loss_final", "n_tets", "artifact_skinning", "artifact_stage2",
                "self_intersections_skinning", "self_intersections_stage2", "silhouette_iou_skinning",
                "silhouette_iou_stage2", "search_youngs", "youngs_per_cluster", "silhouette_hold", "crossing_guard",
                "levels_run", "iterations", "plateau_stops", "gradient_stops", "search_evaluations", "newton_per_step",
                "adjoint_cg_iters", "forward_simulations", "adjoint_solves", "cg_per_newton", "adjoint_cg_per_step",
                "seconds_setup", "seconds_sim", "seconds")


def make_case(path: Path, asset_dir: Path, cfg: Config, args, clip_request: str, azimuth: float, base: dict,
              device: str) -> BenchCase | None:
    """Sample the clip, render the truth and the input frames into ``asset_dir``, then rig and perceive as a
    user would (a static mesh + the frames folder + the canonical camera).  Fills ``base``'s clip, frames and
    truth fields; None when the asset has no matching clip."""
    from .. import kinematics
    from ..camera import frame_object
    from ..io import frames as frames_io
    from ..io import gltf
    from ..perceive import reference as reference_mod
    from ..perceive.canonical import canonical_view
    from ..physics import metrics as PM
    from ..pipeline import working_frames
    from ..rig import make_rig

    frame_res = base["frame_res"]
    asset = gltf.load_asset(str(path))
    if asset.rig is None or not asset.clips:
        raise ValueError("not a skinned, animated glTF")
    try:
        clip = pick_clip(asset, args.fps, clip_request)
    except ClipNotFound:
        return None
    base["clip"] = clip
    motion = gltf.sample_clip(asset, clip, args.fps, args.frames, loop=bool(getattr(args, "loop", False)))
    motion = ease_in_from_rest(motion, max(2, min(8, motion.n_frames // 4)))
    mesh = asset.mesh
    true_T = kinematics.motion_vertices(asset.rig, motion, mesh.vertices)
    if getattr(args, "truth", "lbs") == "physics":
        true_T, base["truth_physics"] = physics_truth(mesh, asset.rig, motion, cfg, args.truth_youngs, device)
    base["frames"] = true_T.shape[0]
    cam = frame_object(true_T.reshape(-1, 3), args.res, args.res, azimuth_deg=azimuth)
    center = true_T[0].mean(0)
    # the canonical view's background (a flat colour far from the object's): the video starts from it
    bg = tuple(float(c) for c in canonical_view(mesh, cam, background="auto", device=device)[0][0, 0])
    ref_rgb, ref_alpha = render_frames(true_T, mesh, cam, device, background=bg)  # the metrics' truth
    # the input: the same camera at the frames' own resolution (metrics stay at --res)
    frame_cam = cam if frame_res == args.res else cam.scaled((frame_res, frame_res))
    in_rgb = ref_rgb if frame_cam is cam else render_frames(true_T, mesh, frame_cam, device, background=bg)[0]
    frames_dir = asset_dir / "frames"
    frames_io.save_frames(in_rgb, str(frames_dir))
    (asset_dir / "camera.json").write_text(json.dumps(frame_cam.to_dict()))
    novel = novel_cameras(cam, center, cfg.render.novel_view_deg)
    truth_novel = [render_frames(true_T, mesh, c, device, background=bg) for c in novel]
    # --- as a user would: a static mesh + the frames folder + the canonical camera ------
    t0 = time.perf_counter()
    frames = frames_io.load_frames(str(frames_dir), fps=args.fps)
    rig = make_rig(mesh, cfg.rig)
    t_rig = time.perf_counter() - t0
    t0 = time.perf_counter()
    frames, work_cam = working_frames(frames, frame_cam, cfg.render.resolution)
    reference = reference_mod.process(frames, mesh, work_cam, cfg.perceive, str(asset_dir / "cache"))
    t_perc = time.perf_counter() - t0
    blend_mask = PM.blend_faces(asset.rig, mesh.faces)  # near the artist's joints
    base["truth"] = artifact_metrics(true_T, mesh, blend_mask)
    base["truth"]["rest_self_intersections"] = float(PM.self_intersections(mesh.vertices, mesh.faces))
    return BenchCase(mesh, true_T, cam, bg, ref_rgb, ref_alpha, novel, truth_novel, rig, reference, blend_mask,
                     t_rig, t_perc)


class StageLog:
    """A job context that prints a stage's progress at most every ``every`` seconds (and at each new message), so
    a run stopped by a time limit still shows how far it got."""

    def __init__(self, label: str, every: float = 30.0):
        self.label, self.every, self.t0, self.last = label, every, time.perf_counter(), ("", -1e9)

    def progress(self, stage, iteration=0, total=0, loss=None, message="", fraction=None, losses=None) -> None:
        now = time.perf_counter()
        if message != self.last[0] or now - self.last[1] >= self.every:
            self.last = (message, now)
            loss_s = f" loss {loss:.5g}" if loss is not None else ""
            print(f"[bench] {self.label} {stage} {iteration}/{total}{loss_s} {message} "
                  f"({now - self.t0:.0f} s)", flush=True)

    def check_cancel(self) -> None:
        pass


def predict_variant(variant: str, vcfg: Config, case: BenchCase, device: str, stage1_cache: dict,
                    stage2_cache: dict, secs: dict, row: dict) -> np.ndarray:
    """(T, V, 3) vertices the variant predicts; fits shared between variants with the same stage-1 inputs are
    cached (their seconds reported for each); stage 2's report goes into ``row``."""
    from .. import kinematics
    from ..fit import stage1 as stage1_mod

    mesh, true_T, reference = case.mesh, case.true_T, case.reference
    if variant == "rest":
        return np.broadcast_to(mesh.vertices, true_T.shape).copy()
    ref_v = reference
    if variant == "oracle_depth":  # what a perfect depth plug-in would give: the true depth maps
        ref_v = dataclasses.replace(reference, depth=render_depth(true_T, mesh, case.cam, device))
    elif variant == "oracle_perception":
        ref_v = perfect_perception(reference, true_T, mesh, device)
    key = (vcfg.stage1.weights.rgb, vcfg.stage1.weights.mask, vcfg.stage1.weights.track,
           vcfg.stage1.weights.depth, ref_v.depth is not None,
           variant if variant in ("oracle_perception", "oracle_3d", "ground", "medial", "abduction", "anchor_trunk",
                          "anchor_mean_trunk")
           or variant in ABLATIONS else "")
    if key not in stage1_cache:
        t0 = time.perf_counter()
        oracle = TrueVertexLoss(true_T, mesh.diagonal(), device) if variant == "oracle_3d" else None
        m, rep = stage1_mod.fit_motion(mesh, case.rig, ref_v, vcfg, loss_fn=oracle)
        stage1_cache[key] = (m, rep, time.perf_counter() - t0)
        print(f"[bench] {case.label} {variant}: stage 1 {stage1_cache[key][2]:.1f} s", flush=True)
    m, rep, secs["stage1"] = stage1_cache[key]
    bi, fl = rep.get("body_init") or {}, rep.get("flip") or {}
    row["stage1"] = {"body_init": {k: bi.get(k) for k in ("kept", "turn_deg", "out_of_image_frames",
                                                          "out_of_image_gain", "root_rotation_deg", "energy_rest",
                                                          "energy_init")},
                     "flips_kept": fl.get("flips_kept"), "loss": rep.get("loss"),
                     "iterations": rep.get("iterations"), "phase_seconds": rep.get("phase_seconds"),
                     "gait": {k: (rep.get("gait") or {}).get(k) for k in ("enabled", "note", "pairs", "period")},
                     "medial": {k: (rep.get("medial") or {}).get(k) for k in ("enabled", "note", "final")},
                     "abduction": {k: (rep.get("abduction") or {}).get(k)
                                   for k in ("enabled", "note", "pairs", "blind")}}
    pred = kinematics.motion_vertices(case.rig, m, mesh.vertices)
    if vcfg.stage2.enabled and variant in ("full", "stage1+2"):
        from ..fit.losses import VertexLoss
        from ..physics import stage2 as stage2_mod

        if key not in stage2_cache:
            t0 = time.perf_counter()
            loss_fn = VertexLoss(mesh, reference, reference.camera, vcfg)
            vm, rep2 = stage2_mod.refine(mesh, case.rig, m, loss_fn, vcfg.stage2, StageLog(case.label), device)
            stage2_cache[key] = (vm, rep2, time.perf_counter() - t0)
        vm, rep2, secs["stage2"] = stage2_cache[key]
        row["stage2"] = {k: rep2.get(k) for k in _STAGE2_KEYS}
        if variant == "stage1+2" or rep2.get("improved", True):
            pred = vm.positions
    return pred


def run_asset(path: Path, out_dir: Path, cfg: Config, args, clip_request: str | None = None,
              azimuth: float | None = None, case: str = "") -> list:
    """All requested variants for one asset, clip entry and input azimuth (default: ``args``' first); returns result
    rows (errors become status rows; an asset without a matching clip gives none).  ``case`` names its folder."""
    import torch

    from ..pipeline import setup_torch

    device = setup_torch(cfg)
    rows = []
    frame_res = args.frame_res or args.res
    clip_request = clip_request if clip_request is not None else _as_list(args.clip)[0]
    azimuth = float(azimuth if azimuth is not None else _as_list(args.azimuth)[0])
    base = {"asset": path.stem, "clip": None, "clip_request": clip_request, "azimuth": azimuth,
            "frames": args.frames, "res": args.res, "frame_res": frame_res, "device": device}
    t_all = time.perf_counter()
    try:
        bc = make_case(path, out_dir / (path.stem + case), cfg, args, clip_request, azimuth, base, device)
        if bc is None:
            return []
        bc.label = path.stem + case
    except Exception as e:  # noqa: BLE001 - a failing asset is a row, the run goes on
        msg = f"{type(e).__name__}: {e}"
        if args.debug:
            traceback.print_exc()
        return [dict(base, variant=v, metrics={}, seconds={}, peak_mem_mb=_peak_mem_mb(device), status="error",
                     error=msg) for v in args.variants]

    stage1_cache, stage2_cache = {}, {}
    for variant in args.variants:
        row = dict(base, variant=variant, status="ok", error=None)
        secs = {"rig": bc.t_rig, "perceive": bc.t_perc, "stage1": 0.0, "stage2": 0.0, "export": 0.0}
        try:
            vcfg = variant_config(cfg, variant)
            pred = predict_variant(variant, vcfg, bc, device, stage1_cache, stage2_cache, secs, row)
            metrics, (rgb, views) = evaluate(pred, bc.true_T, bc.mesh, bc.cam, bc.ref_rgb, bc.ref_alpha, bc.reference,
                                             bc.novel, device, args.fps, bc.truth_novel, bc.bg, bc.blend_mask)
            row["metrics"] = metrics
            if variant == "full" or (variant == args.variants[0] and "full" not in args.variants):
                contact_sheet(str(out_dir / f"{path.stem}{case}_contact.png"), bc.ref_rgb, rgb, views[0], views[1])
        except Exception as e:  # noqa: BLE001
            if args.debug:
                traceback.print_exc()
            row.update(status="error", error=f"{type(e).__name__}: {e}", metrics={})
        secs["total"] = sum(secs.values())
        row["seconds"] = secs
        row["peak_mem_mb"] = _peak_mem_mb(device)
        rows.append(row)
        m = row.get("metrics") or {}
        print(f"[bench] {path.stem}{case} {variant}: " + (", ".join(
            f"{k} {m[k]:.4f}" for k in ("vertex_err_pct_diag", "input_mask_iou", "novel_mask_iou") if k in m)
            or row["error"]) + f", stage 1 {secs['stage1']:.1f} s, stage 2 {secs['stage2']:.1f} s", flush=True)
        torch.cuda.empty_cache() if torch.cuda.is_available() else None
    print(f"[bench] {path.stem}{case}: {time.perf_counter() - t_all:.1f} s", flush=True)
    return rows


def results_markdown(runs: list, machine: dict) -> str:
    keys = ["vertex_err_pct_diag", "input_mask_iou", "novel_mask_iou", "input_ssim", "input_psnr",
            "novel_ssim", "jitter", "track_err_px", "blend_area_distortion", "self_intersections"]
    lines = [f"# AnimaMimic benchmark ({machine['date']}, {machine['machine']})", "",
             "| asset | clip | azimuth | variant | " + " | ".join(keys) + " | s stage 1 | s total | status |",
             "|" + "---|" * (len(keys) + 7)]
    for r in runs:
        m = r.get("metrics") or {}
        vals = [("" if m.get(k) is None else f"{m[k]:.3f}") for k in keys]
        sec = r.get("seconds", {})
        lines.append(f"| {r['asset']} | {r.get('clip') or ''} | {r.get('azimuth', '')} | {r['variant']} | "
                     + " | ".join(vals) + f" | {sec.get('stage1', 0):.1f} | {sec.get('total', 0):.1f} | {r['status']}"
                     + (f": {r['error']}" if r.get("error") else "") + " |")
    groups: dict = {}
    for r in runs:  # means per clip entry, azimuth and variant, reported separately
        if r["status"] == "ok" and r["variant"] != "rest":
            groups.setdefault((r.get("clip_request", ""), r.get("azimuth", ""), r["variant"]), []).append(r)
    if groups:
        lines += ["", "| clip | azimuth | variant | assets | vertex err % | input IoU | novel IoU | "
                      "input SSIM | s stage 1 |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for (clip, az, variant), rs in groups.items():
            mean = lambda k: np.mean([x["metrics"][k] for x in rs])  # noqa: E731
            lines.append(f"| {clip} | {az} | {variant} | {len(rs)} | {mean('vertex_err_pct_diag'):.2f} | "
                         f"{mean('input_mask_iou'):.3f} | {mean('novel_mask_iou'):.3f} | {mean('input_ssim'):.3f} | "
                         f"{np.mean([x['seconds']['stage1'] for x in rs]):.1f} |")
    return "\n".join(lines) + "\n"


def _as_list(v) -> list:
    return list(v) if isinstance(v, (list, tuple)) else [v]


def machine_info(device: str) -> dict:
    from .report import machine

    info = machine(device, date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))
    info["machine"] = info.get("gpu") or f"{os.cpu_count()}-core {platform.machine()} CPU"
    return info


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m animamimic_addon.bench",
                                description="Benchmark AnimaMimic against rigged, animated glTF ground truth.")
    p.add_argument("--assets", required=True, help="folder of skinned, animated .glb/.gltf files")
    p.add_argument("--out", required=True, help="output folder (results.json, results.md, contact sheets)")
    p.add_argument("--clip", nargs="+", default=["auto"],
                   help="clip names or words (run, jump, attack, idle: the matching clip that moves most), or auto "
                        "(the clip that moves most); each is run and reported separately, "
                        "assets without a match skip it")
    p.add_argument("--frames", type=int, default=49)
    p.add_argument("--fps", type=float, default=24.0)
    p.add_argument("--loop", action="store_true",
                   help="play the clip again from its start past its end (several cycles of a walk: the gait prior "
                        "needs 1.5 periods)")
    p.add_argument("--res", type=int, default=256, help="the fit's and the metrics' image size (px)")
    p.add_argument("--frame-res", type=int, default=None,
                   help="the input frames' size (px; default: --res); the camera is the same, scaled")
    p.add_argument("--azimuth", type=float, nargs="+", default=[60.0],
                   help="input-view azimuths about +Z in degrees (0 = front, 90 = side), each reported separately")
    p.add_argument("--quick", action="store_true", help="small settings that finish on CPU in minutes per asset")
    p.add_argument("--variants", nargs="+", default=["rest", "full"], choices=VARIANTS)
    p.add_argument("--truth", default="lbs", choices=["lbs", "physics"],
                   help="ground truth: the clip's skinned vertices, or those driving a soft-body "
                        "simulation (not skinning: stage 2's fair test)")
    p.add_argument("--truth-youngs", type=float, default=5e3, help="Young's modulus (Pa) of --truth physics")
    p.add_argument("--only", nargs="*", default=None, help="asset file stems to run (default: all)")
    p.add_argument("--config", default=None, help="TOML config to start from")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config settings on top (TOML values), e.g. stage2.levels=2 stage2.crossing_guard=false")
    p.add_argument("--device", default=None, help="auto | cpu | cuda (overrides the config)")
    p.add_argument("--debug", action="store_true")
    args = p.parse_args(argv)

    from ..config import load_toml, with_settings

    cfg = load_toml(args.config) if args.config else (preset("quick") if args.quick else Config())
    cfg = with_settings(cfg, args.set)
    if args.device:
        cfg.device = args.device
    if args.quick:
        args.frames = min(args.frames, 24)
        args.res = min(args.res, 160)
    cfg.render.resolution = args.res
    assets = sorted(Path(args.assets).glob("*.gl[bt]*"))
    if args.only:
        assets = [a for a in assets if a.stem in args.only]
    if not assets:
        print(f"error: no .glb/.gltf files in {args.assets}")
        return 2
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    from ..device import resolve_device

    device = resolve_device(cfg.device)
    cases = [(c, float(az)) for c in args.clip for az in args.azimuth]
    for clip, az in cases:
        case = "" if len(cases) == 1 else f"_{clip}_az{az:g}".replace("|", "_").replace(" ", "_")
        for a in assets:
            runs += run_asset(a, out_dir, cfg, args, clip, az, case)
            _write(out_dir, runs, machine_info(device))
    _write(out_dir, runs, machine_info(device))
    print((out_dir / "results.md").read_text())
    return 0


def _write(out_dir: Path, runs: list, machine: dict) -> None:
    from ..io.atomic import atomic_write_json, atomic_write_text

    atomic_write_json(str(out_dir / "results.json"), {"version": 1, "machine": machine, "runs": runs})
    atomic_write_text(str(out_dir / "results.md"), results_markdown(runs, machine))
