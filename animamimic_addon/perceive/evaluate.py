"""Ground truth for perception: render an asset's clip, score masks and tracks against it.

Used by tests/perceive and benchmarks/perceive.py.  The clip is eased in from the rest pose
(frame 0 = rest, as when a video model starts from the canonical image), rendered with the
engine renderer on a flat background, and the processed reference is compared with

* masks: IoU of ``mask > 0.5`` with the true silhouette ``alpha > 0.5`` per frame;
* tracks: the tracked (face, barycentric) surface points moved with the clip's vertices and
  projected; a point is truly visible at t when the z-buffer at its pixel holds a surface at
  its depth (relative tolerance).  Error is measured where both the tracker and the truth
  say visible; survival is the fraction of truly visible points the tracker still reports
  visible.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..records import Camera, Frames, Mesh
from .tracks import surface_points


@dataclass
class GroundTruth:
    mesh: Mesh
    vertices: np.ndarray  # (T, V, 3) posed vertices
    cam: Camera
    images: np.ndarray  # (T, H, W, 3)
    alpha: np.ndarray  # (T, H, W)
    clip: str
    fps: float
    background: tuple = (1.0, 1.0, 1.0)

    def frames(self) -> Frames:
        return Frames(self.images.copy(), self.fps, [])


def render_clip(asset_path: str, n_frames: int = 20, res: int = 160, fps: float = 24.0, clip: str = "auto",
                azimuth_deg: float = 60.0, elevation_deg: float = 15.0, background="auto",
                device: str = "cpu") -> GroundTruth:
    """Render a shared asset's clip (eased in from rest) from a fixed camera framing all frames."""
    from ..camera import frame_object  # noqa: PLC0415
    from ..io import gltf  # noqa: PLC0415
    from ..kinematics import motion_vertices  # noqa: PLC0415
    from ..render.clips import ease_in_from_rest, pick_clip, render_frames  # noqa: PLC0415

    asset = gltf.load_asset(asset_path)
    name = pick_clip(asset, fps, clip)
    motion = gltf.sample_clip(asset, name, fps, n_frames)
    motion = ease_in_from_rest(motion, max(2, min(8, motion.n_frames // 4)))
    V = motion_vertices(asset.rig, motion, asset.mesh.vertices).astype(np.float32)
    cam = frame_object(V.reshape(-1, 3), res, res, azimuth_deg=azimuth_deg, elevation_deg=elevation_deg)
    if isinstance(background, str):  # "auto": the flat colour farthest from the object's colours
        from .masks import suggest_background  # noqa: PLC0415

        rgb0, a0 = render_frames(V[:1], asset.mesh, cam, device, background=1.0)
        background = suggest_background(rgb0[0], a0[0])[1]
    bg = tuple(float(c) for c in np.broadcast_to(np.asarray(background, np.float64), (3,)))
    rgb, alpha = render_frames(V, asset.mesh, cam, device, background=bg)
    return GroundTruth(asset.mesh, V, cam, rgb.astype(np.float32), alpha.astype(np.float32), name, fps, bg)


def degrade(images: np.ndarray, alpha: np.ndarray, seed: int = 0, noise: float = 0.015, jpeg: int = 80,
            shadow: float = 0.35) -> np.ndarray:
    """Frames as a video model might return them: background gradient, soft contact shadow, noise, JPEG."""
    import cv2  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    T, H, W, _ = images.shape
    yy, xx = np.mgrid[0:H, 0:W] / float(H)
    grad = (0.06 * (xx - 0.5) + 0.04 * (yy - 0.5))[..., None]
    out = []
    for t in range(T):
        a = alpha[t]
        im = images[t] + (1 - a[..., None]) * grad
        sh = cv2.GaussianBlur(np.roll(a, max(1, H // 40), axis=0), (0, 0), max(1.0, H / 50)) * shadow * (1 - a)
        im = np.clip(im * (1 - sh[..., None]) + rng.normal(0, noise, im.shape), 0, 1)
        ok, enc = cv2.imencode(".jpg", (im[..., ::-1] * 255 + 0.5).astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, jpeg])
        out.append(cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255.0)
    return np.stack(out)


def true_tracks(gt: GroundTruth, face: np.ndarray, bary: np.ndarray, cam: Camera | None = None,
                device: str = "cpu", rel_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 2) projected surface points and (T, N) bool true visibility (z-buffer test)."""
    import torch  # noqa: PLC0415

    from ..render import rasterize  # noqa: PLC0415

    cam = cam or gt.cam
    T = gt.vertices.shape[0]
    xy = np.zeros((T, len(face), 2))
    vis = np.zeros((T, len(face)), bool)
    f = torch.as_tensor(gt.mesh.faces, device=device)
    for t in range(T):
        p = surface_points(gt.vertices[t], gt.mesh.faces, face, bary)
        xy[t], z = cam.project(p)
        fr = rasterize(torch.as_tensor(gt.vertices[t:t + 1], device=device), f, cam)
        zb = fr.depth[0].cpu().numpy()
        xi, yi = np.floor(xy[t, :, 0]).astype(int), np.floor(xy[t, :, 1]).astype(int)
        inside = (xi >= 0) & (yi >= 0) & (xi < cam.width) & (yi < cam.height) & (z > 0)
        zz = np.full(len(face), np.inf)
        zz[inside] = zb[yi[inside], xi[inside]]
        vis[t] = inside & (zz > 0) & (np.abs(zz - z) <= rel_tol * z + 1e-6)
    return xy, vis


def mask_ious(masks: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(T,) IoU of mask > 0.5 against alpha > 0.5."""
    a, b = masks > 0.5, alpha > 0.5
    inter = (a & b).reshape(len(a), -1).sum(1)
    union = (a | b).reshape(len(a), -1).sum(1)
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)


def track_metrics(tracks: np.ndarray, vis: np.ndarray, truth: np.ndarray, truth_vis: np.ndarray) -> dict:
    """Error (px) where both visible, survival, TAP-style within-threshold fractions, occlusion accuracy."""
    pv = vis > 0
    both = pv & truth_vis
    err = np.linalg.norm(tracks - truth, axis=-1)
    e = err[both]
    out = {
        "n_points": int(tracks.shape[1]),
        "err_median_px": float(np.median(e)) if e.size else None,
        "err_mean_px": float(e.mean()) if e.size else None,
        "err_p90_px": float(np.percentile(e, 90)) if e.size else None,
        "survival_last": float(pv[-1][truth_vis[-1]].mean()) if truth_vis[-1].any() else None,
        "survival_mean": float(pv[truth_vis].mean()) if truth_vis.any() else None,
        "occlusion_accuracy": float((pv == truth_vis).mean()),
    }
    # TAP-Vid delta_avg over truly visible points, lost points count as misses.
    if truth_vis.any():
        ok = [(pv & truth_vis & (err < d)).sum() / truth_vis.sum() for d in (1, 2, 4, 8, 16)]
        out["delta_avg"] = float(np.mean(ok))
        out["within_1px"], out["within_2px"], out["within_4px"] = (float(x) for x in ok[:3])
    return out
