"""Stage-1 benchmark: seconds per iteration vs frames / resolution / device, and fit quality.

    python benchmarks/stage1.py --device cpu --out stage1.json [--quick] [--asset FILE.glb]

Timing: one full stage-1 iteration (FK + LBS + render + all loss terms, forward and
backward, every batch) on the asset's mesh, for several frame counts and render sizes.
Quality: frames rendered with the engine renderer from one of the asset's clips (truth
known), perfect tracks (projected surface points, visibility from the rasteriser's face
ids), fitted with the asset's own rig (isolates stage 1 from rigging); reports vertex
error (% of the bbox diagonal) and silhouette IoU in the input view and at +-45 degrees.
Runs in plain Python (no bpy, no warp).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon import kinematics as kin  # noqa: E402
from animamimic_addon.bench.report import emit, machine, sync  # noqa: E402
from animamimic_addon.config import Config  # noqa: E402
from animamimic_addon.fit import stage1 as S  # noqa: E402
from animamimic_addon.fit import synthetic as syn  # noqa: E402
from animamimic_addon.fit.losses import VertexLoss  # noqa: E402
from animamimic_addon.fit.params import RigModel, init_params  # noqa: E402

DEFAULT_ASSET = ROOT.parent / "shared" / "assets" / "khronos_Fox.glb"


def have_render() -> bool:
    try:
        from animamimic_addon.render import render  # noqa: F401
    except ImportError:
        return False
    return True


def time_iteration(asset, n_frames, res, device, repeats=3, batch=16, render=True):
    """Median seconds of one forward+backward stage-1 iteration over all frames."""
    mesh, rig, motion, verts, ref = syn.asset_scene(asset, n_frames=n_frames, size=res, n_tracks=300,
                                                    render=False)
    cfg = Config(device=device)
    cfg.render.resolution = res
    cfg.stage1.batch_frames = batch
    if not render:
        cfg.stage1.weights.rgb = cfg.stage1.weights.mask = 0.0
    else:  # reference images only need the right shape for timing
        ref.masks[:] = 0.0
    loss = VertexLoss(mesh, ref, None, cfg, device=device)
    model = RigModel(rig, mesh.vertices, device)
    params = init_params(n_frames, rig.n_joints, device)
    batches = S.frame_batches(n_frames, batch)
    times = []
    for i in range(repeats + 1):
        sync(device)
        t0 = time.perf_counter()
        for p in params.parameters():
            p.grad = None
        S.evaluate(model, params, loss, rig.parents, 1.5, 0.1, batches, n_frames, True)
        sync(device)
        if i:
            times.append(time.perf_counter() - t0)
    return float(np.median(times)), mesh.n_faces, mesh.n_vertices, rig.n_joints


def silhouette_iou(verts_a, verts_b, faces, cam, device="cpu") -> float:
    """Mean hard (alpha > 0.5) IoU of two vertex animations' silhouettes in ``cam``."""
    from animamimic_addon.render import render

    f = torch.as_tensor(faces, device=device)
    ious = []
    with torch.no_grad():
        for t in range(verts_a.shape[0]):
            a = render(torch.as_tensor(verts_a[t:t + 1], device=device), f, cam, outputs=("alpha",))["alpha"] > 0.5
            b = render(torch.as_tensor(verts_b[t:t + 1], device=device), f, cam, outputs=("alpha",))["alpha"] > 0.5
            ious.append(float((a & b).sum()) / max(1.0, float((a | b).sum())))
    return float(np.mean(ious))


def perceived_scene(asset, clip, n_frames, res, azimuth, device):
    """The same clip eased in from the rest pose (frame 0 = rest, as the pipeline assumes), rendered
    over white, then masks and tracks from the engine's own perception front-end (perceive.process)."""
    from animamimic_addon.perceive.reference import process
    from animamimic_addon.records import Frames
    from animamimic_addon.render import render
    from animamimic_addon.render.clips import ease_in_from_rest

    mesh, rig, motion, verts, ref = syn.asset_scene(asset, clip, n_frames=n_frames, size=res, n_tracks=10,
                                                    render=False, azimuth_deg=azimuth)
    motion = ease_in_from_rest(motion, max(2, min(8, n_frames // 4)))
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    look = {"color": torch.as_tensor(mesh.color)} if mesh.color is not None else {}
    if mesh.uv is not None and mesh.texture is not None:
        look.update(uv=torch.as_tensor(mesh.uv), texture=torch.as_tensor(mesh.texture))
    with torch.no_grad():
        img = render(torch.as_tensor(verts), torch.as_tensor(mesh.faces), ref.camera, outputs=("rgb",),
                     background=1.0, **look)["rgb"].numpy()
    frames = Frames(img.astype(np.float32), motion.fps, [])
    ref = process(frames, mesh, ref.camera, Config().perceive, None, None, device, background=(1.0, 1.0, 1.0))
    return mesh, rig, motion, verts, ref


def fit_quality(asset, n_frames, res, iterations, device, weights: dict, clip=None, azimuth=0.0,
                perceived=False, stage1: dict | None = None) -> dict:
    if perceived:
        mesh, rig, motion, verts, ref = perceived_scene(asset, clip, n_frames, res, azimuth, device)
    else:
        mesh, rig, motion, verts, ref = syn.asset_scene(asset, clip, n_frames=n_frames, size=res, n_tracks=400,
                                                        render=have_render(), azimuth_deg=azimuth)
    cfg = Config(device=device)
    for k, v in (stage1 or {}).items():
        setattr(cfg.stage1, k, v)
    cfg.render.resolution = res
    cfg.stage1.iterations = iterations
    for k, v in weights.items():
        setattr(cfg.stage1.weights, k, v)
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    fit_v = kin.motion_vertices(rig, m, mesh.vertices)
    diag = mesh.diagonal()
    out = {"clip": motion.name, "azimuth_deg": azimuth, "perception": "engine" if perceived else "perfect",
           "stage1": stage1 or {}, "visible_tracks": float(ref.track_vis.mean()),
           "frames": n_frames, "resolution": res, "iterations": rep["iterations"],
           "weights": weights, "seconds": rep["seconds"], "seconds_per_iteration": rep["seconds_per_iteration"],
           "vertex_error_pct": 100 * float(np.linalg.norm(fit_v - verts, axis=-1).mean() / diag),
           "rest_error_pct": 100 * float(np.linalg.norm(mesh.vertices[None] - verts, axis=-1).mean() / diag),
           "final": rep["final"], "warnings": rep["warnings"][:5]}
    if have_render():
        rest_v = np.repeat(mesh.vertices[None], n_frames, 0)
        out["iou_input"] = silhouette_iou(fit_v, verts, mesh.faces, ref.camera, device)
        out["rest_iou_input"] = silhouette_iou(rest_v, verts, mesh.faces, ref.camera, device)
        for az in (-45, 45):
            cam = syn.frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), res, res, azimuth + az)
            out[f"iou_{az:+d}"] = silhouette_iou(fit_v, verts, mesh.faces, cam, device)
            out[f"rest_iou_{az:+d}"] = silhouette_iou(rest_v, verts, mesh.faces, cam, device)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--out", default="")
    ap.add_argument("--asset", default=str(DEFAULT_ASSET))
    ap.add_argument("--clip", default=None)
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="small sweep (CPU smoke run)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda: CUDA is not available")
    torch.manual_seed(0)
    rend = have_render()
    frames = [4, 16] if args.quick else [4, 16, 48]
    sizes = [64, 128] if args.quick else [64, 128, 256] + ([512] if args.device == "cuda" else [])
    result = {"benchmark": "stage1", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "machine": machine(args.device), "asset": Path(args.asset).name, "renderer": rend, "timing": [],
              "quality": []}
    for res in sizes:
        for T in frames:
            sec, nf, nv, nj = time_iteration(args.asset, T, res, args.device, render=rend)
            row = {"frames": T, "resolution": res, "seconds_per_iteration": sec, "faces": nf, "vertices": nv,
                   "joints": nj, "terms": "rgb+mask+track+smooth+reg" if rend else "track+smooth+reg"}
            result["timing"].append(row)
            print(json.dumps(row), file=sys.stderr)
    n_q = 12 if args.quick else 24
    it = min(args.iterations, 150) if args.quick else args.iterations  # main iterations (+ tracks pre-fit)
    variants = [("tracks", {"rgb": 0.0, "mask": 0.0}, 0.0, False, {})]
    if rend:
        variants += [("mask+rgb", {"track": 0.0}, 0.0, False, {}), ("full", {}, 0.0, False, {}),
                     ("full", {}, 90.0, False, {}), ("full", {}, 90.0, True, {}),
                     ("full, no depth anchor", {}, 90.0, True, {"depth_anchor": 0.0})]
    for name, w, az, perceived, s1 in variants:
        q = fit_quality(args.asset, n_q, 128 if args.quick else 256, it, args.device, w, args.clip, az, perceived,
                        s1)
        q["variant"] = name
        result["quality"].append(q)
        print(json.dumps({k: v for k, v in q.items() if k != "final"}), file=sys.stderr)
    return emit(result, args.out)


if __name__ == "__main__":
    main()
