"""Perception benchmark: masks and 2D surface tracks against ground truth from rendered clips.

    python benchmarks/perceive.py --device cpu --out perceive.json [--quick] [--assets Fox,Horse]

For each shared asset a locomotion/action clip is eased in from the rest pose (frame 0 =
the canonical render), rendered with the engine renderer from a fixed 3/4 camera on a flat
background, optionally degraded as a video model might return it (background gradient,
contact shadow, noise, JPEG 80), and processed by ``perceive.reference.process`` exactly as
the pipeline does.  Truth: the renderer's alpha (mask IoU at 0.5) and the tracked (face,
barycentric) surface points moved with the clip's vertices and projected, visible where
the z-buffer agrees (track error where both say visible, survival, TAP-style delta_avg).
Backgrounds: ``auto`` (the colour farthest from the object's colours, as
``canonical_view(background="auto")`` picks) and ``white`` (the default canonical
background).  Trackers: DIS flow (default) and Lucas-Kanade, on the same masks/query points.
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
from animamimic_addon.bench.report import emit, machine  # noqa: E402
from animamimic_addon.perceive import evaluate as E  # noqa: E402
from animamimic_addon.perceive import reference as R  # noqa: E402
from animamimic_addon.perceive.config import PerceiveConfig  # noqa: E402
from animamimic_addon.perceive.tracks import track_points  # noqa: E402
from animamimic_addon.records import Frames  # noqa: E402

ASSETS = ROOT.parent / "shared" / "assets"
DEFAULT = "khronos_Fox,quaternius_Horse,khronos_CesiumMan,quaternius_Trex,threejs_RobotExpressive"


def _round(d):
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def run_case(gt, degraded: bool, trackers, n_tracks: int, device: str) -> list:
    images = E.degrade(gt.images, gt.alpha) if degraded else gt.images.copy()
    frames = Frames(images, gt.fps, [])
    cfg = PerceiveConfig(n_tracks=n_tracks, tracks=trackers[0])
    t0 = time.perf_counter()
    ref = R.process(frames, gt.mesh, gt.cam, cfg, None, device=device, background=gt.background)
    t_proc = time.perf_counter() - t0
    ious = E.mask_ious(ref.masks, gt.alpha)
    xy, tv = E.true_tracks(gt, ref.track_face, ref.track_bary, device=device)
    rows = []
    for name in trackers:
        if name == trackers[0]:
            tr, vis, t_tr = ref.tracks, ref.track_vis, None
        else:
            t1 = time.perf_counter()
            tr, vis = track_points(ref.frames.images, ref.tracks[0].astype(np.float64), ref.masks,
                                   PerceiveConfig(tracks=name), name)
            t_tr = time.perf_counter() - t1
        rows.append(dict(tracker=name, degraded=degraded, mask_iou_mean=float(ious.mean()),
                         mask_iou_min=float(ious.min()), process_s=round(t_proc, 3),
                         tracker_only_s=None if t_tr is None else round(t_tr, 3),
                         warnings=len(ref.warnings), **_round(E.track_metrics(tr, vis, xy, tv))))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--out", default="")
    ap.add_argument("--assets", default=DEFAULT)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--res", type=int, default=160)
    ap.add_argument("--n-tracks", type=int, default=300)
    ap.add_argument("--backgrounds", default="auto,white")
    ap.add_argument("--trackers", default="flow,lk")
    ap.add_argument("--quick", action="store_true", help="two assets, clean frames, auto background")
    a = ap.parse_args(argv)
    if a.device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: CUDA is not available to torch here")
    names = [n if n.endswith(".glb") else n + ".glb" for n in a.assets.split(",") if n]
    if a.quick:
        names, backgrounds, degr = names[:2], ["auto"], [False]
    else:
        backgrounds, degr = [b for b in a.backgrounds.split(",") if b], [False, True]
    trackers = [t for t in a.trackers.split(",") if t]
    results = []
    t_all = time.perf_counter()
    for n in names:
        for bg in backgrounds:
            t0 = time.perf_counter()
            gt = E.render_clip(str(ASSETS / n), n_frames=a.frames, res=a.res,
                               background="auto" if bg == "auto" else 1.0, device=a.device)
            t_render = time.perf_counter() - t0
            for d in degr:
                for row in run_case(gt, d, trackers, a.n_tracks, a.device):
                    row = dict(asset=Path(n).stem, clip=gt.clip, background=bg, bg_rgb=list(gt.background),
                               frames=int(gt.images.shape[0]), res=a.res, render_s=round(t_render, 3), **row)
                    results.append(row)
                    print(json.dumps(row), flush=True)
    summary = {}
    for r in results:
        k = f"{r['background']}/{'degraded' if r['degraded'] else 'clean'}/{r['tracker']}"
        summary.setdefault(k, []).append(r)
    summ = {}
    for k, rows in summary.items():
        def mean(f):
            v = [r[f] for r in rows if r.get(f) is not None]
            return round(float(np.mean(v)), 4) if v else None
        summ[k] = {f: mean(f) for f in ("mask_iou_mean", "mask_iou_min", "err_median_px", "err_mean_px",
                                         "err_p90_px", "survival_mean", "survival_last", "delta_avg",
                                         "occlusion_accuracy", "process_s", "tracker_only_s")}
        summ[k]["n_assets"] = len(rows)
    out = {"benchmark": "perceive", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(a.device, opencv=__import__("cv2").__version__), "args": vars(a), "summary": summ,
           "results": results,
           "total_s": round(time.perf_counter() - t_all, 1)}
    return emit(out, a.out, indent=1)


if __name__ == "__main__":
    main()
