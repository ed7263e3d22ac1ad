"""Frame 0 versus the canonical render: misalignment and aspect ratio.

Misalignment is measured on silhouettes (robust to the video model re-lighting or
re-texturing the object): the centroid shift plus the scale change (square root of the area
ratio) times the canonical silhouette's radius of gyration, i.e. roughly how far the
silhouette boundary moved, in pixels.  Phase correlation of the grey images is reported as a
second opinion.

Aspect-ratio policy (``cfg.aspect``) when the frames' aspect differs from the camera's by
more than ``cfg.aspect_tol``:

* ``stretch``: resize the frames to the camera size (undoes a video model that squeezed the image);
* ``letterbox``: fit the frames inside the camera image keeping their aspect, centred, padded
  with the background colour (undoes a model that cropped the canonical image);
* ``crop``: make the frames cover the camera image keeping their aspect, centred crop (undoes a
  model that padded the canonical image, e.g. to its native 16:9);
* ``auto`` (default): try all three and keep the one whose frame-0 silhouette best overlaps
  the canonical silhouette (IoU); letterbox when no canonical silhouette is known.

The choice is reported in a warning.  Equal aspects are simply resized.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import InputError
from .masks import cleanup_mask, estimate_background, key_alpha, to_gray_u8  # noqa: F401 (re-exported)


def silhouette(image: np.ndarray, background=None, threshold: float = 14.0, softness: float = 6.0) -> np.ndarray:
    """(H, W) bool keyed silhouette of one frame (background from the border when None)."""
    bg = estimate_background(image, fallback=background)
    return cleanup_mask(key_alpha(image, bg, threshold, softness) > 0.5)


def mask_moments(mask: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centroid (x, y) in records pixel coordinates, area, radius of gyration of a binary mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return np.array([np.nan, np.nan]), 0.0, 0.0
    c = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
    r = float(np.sqrt(((xs + 0.5 - c[0]) ** 2 + (ys + 0.5 - c[1]) ** 2).mean()))
    return c, float(len(xs)), r


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two binary masks (1 when both are empty)."""
    a, b = a > 0.5, b > 0.5
    u = (a | b).sum()
    return float((a & b).sum() / u) if u else 1.0


def compare_to_canonical(frame0: np.ndarray, canonical_mask: np.ndarray, canonical_image: np.ndarray | None = None,
                         frame0_mask: np.ndarray | None = None, background=None, warn_px: float = 4.0) -> dict:
    """Misalignment of frame 0 against the canonical render (see module doc); 'message' set above warn_px."""
    m0 = frame0_mask > 0.5 if frame0_mask is not None else silhouette(frame0, background)
    mc = canonical_mask > 0.5
    cf, af, _ = mask_moments(m0)
    cc, ac, rc = mask_moments(mc)
    out = {"iou": iou(m0, mc), "shift_px": [0.0, 0.0], "scale": 1.0, "misalign_px": 0.0, "phase_px": None,
           "message": None}
    if af == 0 or ac == 0:
        out["misalign_px"] = float("inf")
        out["message"] = ("frame 0: no object found to compare with the canonical render" if af == 0 else
                          "canonical render is empty: the object is outside the camera view")
        return out
    shift = cf - cc
    scale = float(np.sqrt(af / ac))
    out["shift_px"] = [float(shift[0]), float(shift[1])]
    out["scale"] = scale
    out["misalign_px"] = float(np.linalg.norm(shift) + abs(scale - 1.0) * rc)
    if canonical_image is not None and canonical_image.shape == frame0.shape:
        a = to_gray_u8(canonical_image).astype(np.float32)
        b = to_gray_u8(frame0).astype(np.float32)
        win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
        (dx, dy), _resp = cv2.phaseCorrelate(a, b, win)
        out["phase_px"] = [float(dx), float(dy)]
    if out["misalign_px"] > warn_px:
        out["message"] = (f"frame 0 is misaligned with the canonical render by about {out['misalign_px']:.1f} px "
                          f"(shift {shift[0]:+.1f}, {shift[1]:+.1f} px, scale {scale:.3f}, IoU {out['iou']:.2f}); "
                          "the video model may have moved or cropped the first frame")
    return out


def appearance_alignment(canonical_image: np.ndarray, frame0: np.ndarray, pts: np.ndarray, window: int = 15,
                         levels: int = 4, fb_px: float = 1.0) -> dict:
    """Similarity canonical -> frame 0 from Lucas-Kanade matches of ``pts`` (robust to shadows in the masks).

    Returns {"A": (2, 3) or None, "inliers": fraction, "misalign_px": median point displacement}.
    """
    out = {"A": None, "inliers": 0.0, "misalign_px": float("nan")}
    if len(pts) < 6:
        return out
    a, b = to_gray_u8(canonical_image), to_gray_u8(frame0)
    p = (pts - 0.5).astype(np.float32).reshape(-1, 1, 2)
    kw = dict(winSize=(int(window), int(window)), maxLevel=int(levels),
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, **kw)
    r, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, q, p.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **kw)
    ok = (st.reshape(-1) > 0) & (st2.reshape(-1) > 0) & (np.linalg.norm((r - p).reshape(-1, 2), axis=1) < fb_px)
    if ok.sum() < 6:
        return out
    A, inl = cv2.estimateAffinePartial2D(p.reshape(-1, 2)[ok], q.reshape(-1, 2)[ok], method=cv2.RANSAC,
                                         ransacReprojThreshold=1.5)
    if A is None:
        return out
    # Back to records pixel coordinates (centres at +0.5): x' = A x + (A t - t) with t = -0.5 offsets.
    A = A.astype(np.float64)
    A[:, 2] = A[:, 2] + 0.5 - A[:, :2] @ np.array([0.5, 0.5])
    moved = pts @ A[:, :2].T + A[:, 2]
    out.update(A=A, inliers=float(inl.sum() / len(pts)),
               misalign_px=float(np.median(np.linalg.norm(moved - pts, axis=1))))
    return out


def aspect_message(height: int, width: int, cam, tol: float = 0.01) -> str | None:
    """A message when the frames' aspect ratio differs from the camera's, else None."""
    a, b = width / height, cam.width / cam.height
    if abs(a / b - 1.0) <= tol:
        return None
    return (f"reference frames are {width}x{height} (aspect {a:.3f}) but the camera is {cam.width}x{cam.height} "
            f"(aspect {b:.3f})")


def _resize(im, w, h):
    interp = cv2.INTER_AREA if w < im.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(im, (w, h), interpolation=interp)


def fit_image(image: np.ndarray, width: int, height: int, mode: str, fill=None) -> np.ndarray:
    """One image to (height, width, 3) by 'stretch', 'letterbox' (pad with ``fill``) or 'crop'."""
    H, W = image.shape[:2]
    if mode == "stretch" or (H, W) == (height, width):
        return _resize(image, width, height) if (H, W) != (height, width) else image.copy()
    if mode == "letterbox":
        s = min(width / W, height / H)
    elif mode == "crop":
        s = max(width / W, height / H)
    else:
        raise InputError("perceive.aspect", f"unknown aspect policy {mode!r}; use auto, letterbox, crop or stretch")
    nw, nh = max(1, int(round(W * s))), max(1, int(round(H * s)))
    r = _resize(image, nw, nh)
    if mode == "crop":
        x0, y0 = (nw - width) // 2, (nh - height) // 2
        return np.ascontiguousarray(r[y0:y0 + height, x0:x0 + width])
    fill = estimate_background(image) if fill is None else np.asarray(fill, np.float32)
    out = np.empty((height, width, 3), np.float32)
    out[:] = fill
    x0, y0 = (width - nw) // 2, (height - nh) // 2
    out[y0:y0 + nh, x0:x0 + nw] = r
    return out


def conform_frames(images: np.ndarray, cam, mode: str = "auto", canonical_mask: np.ndarray | None = None,
                   background=None, tol: float = 0.01) -> tuple[np.ndarray, str, str | None]:
    """Frames at the camera's size: (images, policy used, warning message or None)."""
    T, H, W = images.shape[:3]
    w, h = cam.width, cam.height
    msg = aspect_message(H, W, cam, tol)
    if msg is None:
        if (H, W) == (h, w):
            return images, "same", None
        return np.stack([_resize(im, w, h) for im in images]).astype(np.float32), "resize", None
    if mode == "auto":
        if canonical_mask is None:
            mode = "letterbox"
        else:
            scores = {m: iou(silhouette(fit_image(images[0], w, h, m, background), background), canonical_mask)
                      for m in ("letterbox", "crop", "stretch")}
            mode = max(scores, key=scores.get)
    out = np.stack([fit_image(im, w, h, mode, background if mode == "letterbox" else None) for im in images])
    return out.astype(np.float32), mode, f"{msg}; fitted by {mode}"
