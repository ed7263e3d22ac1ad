"""Synthetic reference frames for perception tests: a textured disc moving on a plain background."""
from __future__ import annotations

import cv2
import numpy as np


def textured_disc(T: int = 12, size: int = 128, radius: float = 30.0, bg=(1.0, 1.0, 1.0), seed: int = 0,
                  shift=(2.0, 1.0), spin_deg: float = 2.0):
    """Frames (T, H, W, 3), true masks (T, H, W) bool and the rigid motion (angle, centre) per frame."""
    rng = np.random.default_rng(seed)
    tex = rng.random((size // 4, size // 4, 3)).astype(np.float32)
    tex = cv2.resize(tex, (size * 2, size * 2), interpolation=cv2.INTER_CUBIC)
    tex = np.clip(0.15 + 0.6 * tex, 0, 1)  # darker than the white background, textured
    c0 = np.array([size * 0.4, size * 0.45])
    images = np.empty((T, size, size, 3), np.float32)
    masks = np.empty((T, size, size), bool)
    motion = []
    gx, gy = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5)
    for t in range(T):
        ang = np.deg2rad(spin_deg * t)
        c = c0 + np.array(shift) * t
        # Inverse map: pixel -> disc-local coordinate -> texture coordinate (texture centred at size).
        dx, dy = gx - c[0], gy - c[1]
        ca, sa = np.cos(-ang), np.sin(-ang)
        lx, ly = ca * dx - sa * dy, sa * dx + ca * dy
        mx = (lx + size - 0.5).astype(np.float32)
        my = (ly + size - 0.5).astype(np.float32)
        col = cv2.remap(tex, mx, my, cv2.INTER_LINEAR)
        inside = dx ** 2 + dy ** 2 <= radius ** 2
        img = np.empty((size, size, 3), np.float32)
        img[:] = np.asarray(bg, np.float32)
        img[inside] = col[inside]
        images[t], masks[t] = img, inside
        motion.append((ang, c.copy()))
    return images, masks, motion, c0


def move_points(p0: np.ndarray, motion, c0) -> np.ndarray:
    """(T, N, 2) true positions of frame-0 points under the disc's rigid motion."""
    out = []
    for ang, c in motion:
        d = p0 - c0
        ca, sa = np.cos(ang), np.sin(ang)
        out.append(np.stack([ca * d[:, 0] - sa * d[:, 1], sa * d[:, 0] + ca * d[:, 1]], 1) + c)
    return np.stack(out)
