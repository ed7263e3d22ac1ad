"""Benchmark metrics: pure numpy functions on images, masks and vertex trajectories."""
from __future__ import annotations

import numpy as np


def vertex_error_pct(pred: np.ndarray, true: np.ndarray, diagonal: float) -> float:
    """Mean per-vertex distance over frames (T,V,3), as % of the rest bbox diagonal."""
    return float(np.linalg.norm(pred - true, axis=-1).mean() / max(diagonal, 1e-12) * 100.0)


def mask_iou(a: np.ndarray, b: np.ndarray, thresh: float = 0.5) -> float:
    """Mean per-frame IoU of two (T,H,W) soft masks thresholded at ``thresh``."""
    a, b = np.asarray(a) > thresh, np.asarray(b) > thresh
    inter = (a & b).reshape(a.shape[0], -1).sum(1)
    union = (a | b).reshape(a.shape[0], -1).sum(1)
    iou = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    return float(iou.mean())


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Mean per-frame PSNR (dB) of (T,H,W,3) images in [0, 1]."""
    mse = ((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2).reshape(a.shape[0], -1).mean(1)
    return float(np.mean(10 * np.log10(1.0 / np.maximum(mse, 1e-10))))


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (Gaussian window 11, sigma 1.5, on luminance) of (T,H,W,3) images in [0, 1]."""
    import cv2

    w = np.array([0.299, 0.587, 0.114])
    out = []
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    for x, y in zip(np.asarray(a, np.float64) @ w, np.asarray(b, np.float64) @ w):
        blur = lambda z: cv2.GaussianBlur(z, (11, 11), 1.5)  # noqa: E731
        mx, my = blur(x), blur(y)
        sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
        m = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
        out.append(m.mean())
    return float(np.mean(out))


def jitter_pct(pred: np.ndarray, diagonal: float, fps: float) -> float:
    """Mean vertex jerk magnitude (3rd difference, per frame^3) as % of the diagonal."""
    if pred.shape[0] < 4:
        return 0.0
    d3 = pred[3:] - 3 * pred[2:-1] + 3 * pred[1:-2] - pred[:-3]
    return float(np.linalg.norm(d3, axis=-1).mean() / max(diagonal, 1e-12) * 100.0)


def acceleration_error_pct(pred: np.ndarray, true: np.ndarray, diagonal: float) -> float:
    """Mean |second difference of pred - that of true| as % of the diagonal."""
    if pred.shape[0] < 3:
        return 0.0
    acc = lambda x: x[2:] - 2 * x[1:-1] + x[:-2]  # noqa: E731
    return float(np.linalg.norm(acc(pred) - acc(true), axis=-1).mean() / max(diagonal, 1e-12) * 100.0)


def surface_points(vertices: np.ndarray, faces: np.ndarray, face_idx: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(T,N,3) points at (face, barycentric) on each frame's mesh (T,V,3)."""
    tri = vertices[:, faces[face_idx]]  # (T,N,3,3)
    return (tri * bary[None, :, :, None]).sum(-2)
