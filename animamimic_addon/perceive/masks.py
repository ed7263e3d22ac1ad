"""Per-frame object masks from reference frames.

Offline default (``cfg.mask = "key"``): the canonical view is rendered on a known flat
background and the image-to-video model is asked to keep it, so each frame is keyed
against that background colour (CIE Lab distance), the key seeds ``cv2.grabCut``
(sure foreground = key eroded, sure background = key dilated complement, a "probable"
band in between), blobs are cleaned (small islands dropped, pinholes filled), and the
sequence is made temporally consistent: each frame's mask is averaged with its
neighbours' masks warped into it by DIS optical flow (``mask_temporal="flow"``) or with a
plain temporal median (``"median"``, static subjects).  Masks are soft, float in [0, 1]
(a sub-pixel anti-aliased edge; threshold at 0.5 for a binary mask).

Plug-in (``cfg.mask = "sam2"``): :class:`Sam2Masker` runs the SAM 2 video predictor from
a *local* checkpoint, prompted with the frame-0 key mask.  It never downloads anything;
without the file it raises :class:`~animamimic_addon.errors.MissingWeights`.
"""
from __future__ import annotations

import importlib.util
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np

from ..device import resolve_device
from ..errors import InputError, MissingWeights


# -- colour and keying -----------------------------------------------------------------------
def rgb_to_lab(image: np.ndarray) -> np.ndarray:
    """(..., 3) sRGB float in [0, 1] -> CIE Lab (L in 0..100)."""
    img = np.ascontiguousarray(np.clip(image, 0, 1), dtype=np.float32)
    return cv2.cvtColor(img.reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(img.shape)


def border_pixels(image: np.ndarray, width: int = 3) -> np.ndarray:
    """(M, C) pixels of the image's outer ring of the given width."""
    w = max(1, min(width, min(image.shape[:2]) // 4))
    return np.concatenate([image[:w].reshape(-1, image.shape[-1]), image[-w:].reshape(-1, image.shape[-1]),
                           image[w:-w, :w].reshape(-1, image.shape[-1]), image[w:-w, -w:].reshape(-1, image.shape[-1])])


def estimate_background(image: np.ndarray, fallback=None, width: int = 3) -> np.ndarray:
    """(3,) background colour: the median of the border ring (robust to the object touching it)."""
    ring = border_pixels(image, width)
    bg = np.median(ring, axis=0).astype(np.float32)
    if fallback is not None:
        # Prefer the known colour when most of the ring agrees with it (the object may cover a side).
        fb = np.asarray(fallback, np.float32)
        d = np.linalg.norm(rgb_to_lab(ring) - rgb_to_lab(fb[None]), axis=-1)
        if np.mean(d < 10.0) > 0.5:
            return fb
    return bg


def key_alpha(image: np.ndarray, background, threshold: float = 14.0, softness: float = 6.0,
              shadow_weight: float = 1.0) -> np.ndarray:
    """(H, W) soft foreground alpha from the Lab distance of each pixel to the background colour.

    ``shadow_weight`` < 1 scales the lightness difference of pixels *darker* than the background
    (cast shadows keep the background's chroma but lose lightness).
    """
    lab = rgb_to_lab(image)
    bg = rgb_to_lab(np.asarray(background, np.float32).reshape(1, 3))[0]
    diff = lab - bg
    if shadow_weight != 1.0:
        diff[..., 0] = np.where(diff[..., 0] < 0, diff[..., 0] * shadow_weight, diff[..., 0])
    d = np.linalg.norm(diff, axis=-1)
    s = max(float(softness), 1e-3)
    return np.clip((d - (threshold - s / 2)) / s, 0.0, 1.0).astype(np.float32)


BACKGROUND_CANDIDATES = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "grey": (0.5, 0.5, 0.5),
                         "green": (0.1, 0.6, 0.25), "blue": (0.15, 0.3, 0.85), "magenta": (0.85, 0.2, 0.7)}


def suggest_background(image: np.ndarray, alpha: np.ndarray, candidates=None) -> tuple[str, tuple]:
    """(name, colour) of the flat background farthest (5th percentile Lab distance) from the object's colours."""
    cands = candidates or BACKGROUND_CANDIDATES
    obj = image[alpha > 0.5]
    if len(obj) == 0:
        return "white", cands.get("white", (1.0, 1.0, 1.0))
    lab = rgb_to_lab(obj[:: max(1, len(obj) // 20000)])
    best = max(cands.items(), key=lambda kv: np.percentile(
        np.linalg.norm(lab - rgb_to_lab(np.asarray(kv[1], np.float32)[None])[0], axis=-1), 5))
    return best[0], tuple(float(c) for c in best[1])


# -- binary mask cleanup -----------------------------------------------------------------------
def keep_large_components(binary: np.ndarray, min_frac: float = 0.02) -> np.ndarray:
    """Drop 8-connected blobs smaller than ``min_frac`` of the largest blob."""
    b = binary.astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(b, connectivity=8)
    if n <= 2:
        return b.astype(bool)
    areas = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = areas >= max(1.0, min_frac * areas.max())
    return keep[lab]


def fill_small_holes(binary: np.ndarray, max_area: int) -> np.ndarray:
    """Fill background blobs not touching the border with area <= max_area (pinholes, not leg gaps)."""
    inv = (~binary.astype(bool)).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    if n <= 1:
        return binary.astype(bool)
    H, W = binary.shape
    x, y, w, h, a = (stats[:, i] for i in range(5))
    touches = (x == 0) | (y == 0) | (x + w == W) | (y + h == H)
    fill = (~touches) & (a <= max_area)
    fill[0] = False
    return binary.astype(bool) | fill[lab]


def cleanup_mask(binary: np.ndarray, min_frac: float = 0.02) -> np.ndarray:
    """Morphological open, keep large blobs, fill pinholes."""
    b = binary.astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    b = cv2.morphologyEx(b, cv2.MORPH_OPEN, k)
    b = keep_large_components(b, min_frac)
    return fill_small_holes(b, max_area=max(4, int(1e-3 * b.size)))


def soften(binary: np.ndarray, sigma: float = 0.6) -> np.ndarray:
    """Binary mask -> float mask with a sub-pixel soft edge (0.5 iso-line on the boundary)."""
    f = binary.astype(np.float32)
    return np.clip(cv2.GaussianBlur(f, (0, 0), sigma), 0, 1) if sigma > 0 else f


def matte_edges(image: np.ndarray, binary: np.ndarray, background, band_px: int = 1, window: int = 25,
                min_contrast: float = 0.08, uncertain: np.ndarray | None = None) -> np.ndarray:
    """Soft alpha on a thin band around a binary mask's edge from the compositing equation.

    A pixel c = a f + (1 - a) b mixes the background colour b with a foreground colour f,
    estimated as the mean of nearby sure-foreground pixels; a = <c - b, f - b> / |f - b|^2.
    Where f is too close to b (e.g. white fur on white) the binary value is kept.  The band
    is the edge ring of ``band_px`` plus the ``uncertain`` pixels (e.g. where GrabCut and the
    key disagree).
    """
    b = binary.astype(bool)
    r = max(1, int(band_px))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    sure_fg = cv2.erode(b.astype(np.uint8), k).astype(bool)
    sure_bg = ~cv2.dilate(b.astype(np.uint8), k).astype(bool)
    if uncertain is not None:
        u = cv2.dilate(uncertain.astype(np.uint8), k).astype(bool)
        sure_fg &= ~u
        sure_bg &= ~u
    out = b.astype(np.float32)
    band = ~sure_fg & ~sure_bg
    if not band.any() or not sure_fg.any():
        return soften(b)
    img = np.ascontiguousarray(image, np.float32)
    w = sure_fg.astype(np.float32)
    num = cv2.boxFilter(img * w[..., None], -1, (window, window), normalize=False)
    den = cv2.boxFilter(w, -1, (window, window), normalize=False)
    fg = num / np.maximum(den, 1e-6)[..., None]
    bg = np.asarray(background, np.float32).reshape(1, 1, 3)
    d = fg - bg
    n2 = (d * d).sum(-1)
    a = ((img - bg) * d).sum(-1) / np.maximum(n2, 1e-8)
    ok = band & (den > 0.5) & (n2 > min_contrast ** 2)
    out[ok] = np.clip(a[ok], 0.0, 1.0)
    out[sure_bg] = 0.0
    out[sure_fg] = 1.0
    return out


# -- GrabCut refinement ------------------------------------------------------------------------
def grabcut_refine(image: np.ndarray, key: np.ndarray, band_px: int = 6, iters: int = 3,
                   fg_erode_px: int = 1, bg_like: np.ndarray | None = None) -> np.ndarray:
    """Binary mask from cv2.grabCut seeded by a binary key mask.

    Trimap: sure foreground = the key eroded by ``fg_erode_px`` (a pixel far from a uniform
    background colour cannot be background), probable foreground = the rest of the key,
    probable background = a ``band_px`` ring outside the key, sure background beyond and
    wherever ``bg_like`` (pixels that look exactly like the background colour) is set.
    """
    key = key.astype(bool)
    if iters <= 0 or key.sum() < 16:
        return key
    H, W = key.shape
    r = max(1, int(band_px))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    k1 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * fg_erode_px + 1, 2 * fg_erode_px + 1))
    fg = cv2.erode(key.astype(np.uint8), k1).astype(bool) if fg_erode_px > 0 else key.copy()
    dil = cv2.dilate(key.astype(np.uint8), k).astype(bool)
    ys, xs = np.nonzero(dil)
    m = 3 * r
    y0, y1 = max(0, ys.min() - m), min(H, ys.max() + m + 1)
    x0, x1 = max(0, xs.min() - m), min(W, xs.max() + m + 1)
    gc = np.full((y1 - y0, x1 - x0), cv2.GC_BGD, np.uint8)
    sub = (slice(y0, y1), slice(x0, x1))
    gc[dil[sub] & (True if bg_like is None else ~bg_like[sub])] = cv2.GC_PR_BGD
    gc[key[sub]] = cv2.GC_PR_FGD
    gc[fg[sub]] = cv2.GC_FGD
    if not (gc == cv2.GC_BGD).any() or not ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)).any():
        return key  # object fills the frame: nothing to learn a background model from
    bgr = np.ascontiguousarray((np.clip(image[sub][..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8))
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(bgr, gc, None, bgd, fgd, int(iters), cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return key
    out = np.zeros_like(key)
    out[sub] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    return out


# -- temporal consistency ----------------------------------------------------------------------
def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float RGB -> (H, W) uint8 grey."""
    g = cv2.cvtColor(np.ascontiguousarray(np.clip(image, 0, 1), dtype=np.float32), cv2.COLOR_RGB2GRAY)
    return (g * 255 + 0.5).astype(np.uint8)


def dis_flow(a: np.ndarray, b: np.ndarray, preset: str = "medium") -> np.ndarray:
    """(H, W, 2) DIS optical flow from grey uint8 image a to b (x, y displacement)."""
    p = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
         "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}.get(preset)
    if p is None:
        raise InputError("perceive.flow_preset", f"unknown DIS preset {preset!r}; use ultrafast, fast or medium")
    dis = cv2.DISOpticalFlow_create(p)
    return dis.calc(a, b, None)


def warp_by_flow(values: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Sample ``values`` (image of frame b) at x + flow(x): brings frame b's data into frame a."""
    H, W = flow.shape[:2]
    gx, gy = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return cv2.remap(values.astype(np.float32), gx + flow[..., 0], gy + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def temporal_consistency(images: np.ndarray, masks: np.ndarray, mode: str = "flow", window: int = 1,
                         min_frac: float = 0.02, ctx=None) -> np.ndarray:
    """Majority vote of each mask with its neighbours' (flow-warped, or plain median) -> cleaned 0/1 masks."""
    T = masks.shape[0]
    if mode == "none" or T < 2 or window < 1:
        return masks
    out = np.empty_like(masks)
    if mode == "median":
        for t in range(T):
            lo, hi = max(0, t - window), min(T, t + window + 1)
            out[t] = cleanup_mask(np.median(masks[lo:hi], axis=0) > 0.5, min_frac)
        return out
    if mode != "flow":
        raise InputError("perceive.mask_temporal", f"unknown mode {mode!r}; use flow, median or none")
    gray = [to_gray_u8(im) for im in images]
    for t in range(T):
        acc, wsum = masks[t].astype(np.float32), 1.0  # motion-compensated majority vote
        for dt in range(1, window + 1):
            for s in (t - dt, t + dt):
                if 0 <= s < T:
                    acc = acc + warp_by_flow(masks[s], dis_flow(gray[t], gray[s]))
                    wsum += 1.0
        out[t] = cleanup_mask(acc / wsum > 0.5, min_frac)
        if ctx is not None:
            ctx.progress("perceive", t + 1, T, message="masks: temporal consistency")
    return out


# -- maskers -------------------------------------------------------------------------------------
class KeyMasker:
    """Background keying + GrabCut + cleanup + temporal consistency (no learned weights)."""

    name = "key"

    def __init__(self, cfg):
        self.cfg = cfg

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "KeyMasker":
        return cls(cfg)

    def available(self) -> tuple[bool, str]:
        return True, "built in (OpenCV)"

    def frame_binary(self, image: np.ndarray, background) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) bool mask of one frame (key, cleanup, GrabCut, cleanup) and where GrabCut changed the key."""
        c = self.cfg
        alpha = key_alpha(image, background, c.key_threshold, c.key_softness, c.shadow_weight)
        key = cleanup_mask(alpha > 0.5, c.min_component_frac)
        bg_like = key_alpha(image, background, 0.5 * c.key_threshold, 1e-3) <= 0
        ref = cleanup_mask(grabcut_refine(image, key, c.grabcut_band_px, c.grabcut_iters, 1, bg_like),
                           c.min_component_frac)
        return ref, key ^ ref

    def __call__(self, images: np.ndarray, background=None, init_mask=None, ctx=None) -> np.ndarray:
        """(T, H, W) soft masks; ``background`` is the known render background colour (or None)."""
        c = self.cfg
        T = images.shape[0]
        binary = np.zeros(images.shape[:3], np.float32)
        bgs, unc = [], []
        for t in range(T):
            bg = background if (c.background == "canonical" and background is not None) else \
                estimate_background(images[t], fallback=background)
            bgs.append(np.asarray(bg, np.float32))
            binary[t], u = self.frame_binary(images[t], bg)
            unc.append(u)
            if ctx is not None:
                ctx.progress("perceive", t + 1, T, message="masks: keying + GrabCut")
        voted = temporal_consistency(images, binary, c.mask_temporal, c.mask_window, c.min_component_frac, ctx)
        out = []
        for t in range(T):
            v = voted[t] > 0.5
            if c.matte:
                out.append(matte_edges(images[t], v, bgs[t], window=c.matte_window,
                                       uncertain=unc[t] | (v ^ (binary[t] > 0.5))))
            else:
                out.append(soften(v))
        return np.stack(out).astype(np.float32)


def resolve_weights(path: str, weights_dir: str = "") -> Path:
    """A checkpoint path, relative paths taken inside ``weights_dir``."""
    p = Path(os.path.expanduser(path))
    if not p.is_absolute() and weights_dir:
        p = Path(os.path.expanduser(weights_dir)) / p
    return p


class LocalWeightsPlugin:
    """Base of the learned plug-ins: a local checkpoint (``default_file`` inside ``weights_dir`` unless
    given), a device and a lazily loaded model. Nothing is ever downloaded."""

    default_file = ""

    def __init__(self, checkpoint: str = "", weights_dir: str = "", device: str = "cpu"):
        self.checkpoint = resolve_weights(checkpoint or self.default_file, weights_dir)
        self.device = device
        self._model = None


class Sam2Masker:
    """SAM 2 video predictor from a local checkpoint (Apache-2.0), prompted with the frame-0 mask."""

    name = "sam2"
    licence = "Apache-2.0 (SAM 2 code and checkpoints)"
    default_file = "sam2.1_hiera_tiny.pt"

    def __init__(self, checkpoint: str = "", config: str = "configs/sam2.1/sam2.1_hiera_t.yaml",
                 weights_dir: str = "", device: str = "cpu"):
        self.checkpoint = resolve_weights(checkpoint or self.default_file, weights_dir)
        self.config, self.device = config, device
        self._predictor = None

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "Sam2Masker":
        return cls(cfg.sam2_checkpoint, cfg.sam2_config, cfg.weights_dir, device)

    def available(self) -> tuple[bool, str]:
        if not self.checkpoint.is_file():
            return False, (f"SAM 2 checkpoint not found at {self.checkpoint}; download "
                           f"{self.checkpoint.name} (facebookresearch/sam2) and put it there")
        if importlib.util.find_spec("sam2") is None:
            return False, "the 'sam2' package is not installed (pip install --no-build-isolation sam2)"
        return True, f"SAM 2 from {self.checkpoint}"

    def _load(self):
        if self._predictor is not None:
            return self._predictor
        if not self.checkpoint.is_file():
            raise MissingWeights("SAM 2 mask plug-in", self.available()[1])
        ok, why = self.available()
        if not ok:
            raise InputError("SAM 2 mask plug-in", why)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        from sam2.build_sam import build_sam2_video_predictor  # noqa: PLC0415 - optional plug-in

        dev = resolve_device(self.device)
        self._predictor = build_sam2_video_predictor(self.config, str(self.checkpoint), device=dev)
        return self._predictor

    def __call__(self, images: np.ndarray, background=None, init_mask=None, ctx=None) -> np.ndarray:
        """(T, H, W) soft masks propagated from ``init_mask`` (frame 0)."""
        import torch  # noqa: PLC0415

        predictor = self._load()
        if init_mask is None or (init_mask > 0.5).sum() == 0:
            raise InputError("SAM 2 mask plug-in", "needs a non-empty frame-0 mask to prompt the video predictor")
        T, H, W = images.shape[:3]
        out = np.zeros((T, H, W), np.float32)
        with tempfile.TemporaryDirectory(prefix="animamimic-sam2-") as tmp:
            for t in range(T):
                bgr = (np.clip(images[t][..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
                cv2.imwrite(os.path.join(tmp, f"{t:05d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
            with torch.inference_mode():
                state = predictor.init_state(video_path=tmp)
                predictor.add_new_mask(state, frame_idx=0, obj_id=1, mask=torch.from_numpy(init_mask > 0.5))
                for idx, _obj_ids, logits in predictor.propagate_in_video(state):
                    m = torch.sigmoid(logits[0, 0].float()).cpu().numpy()
                    if m.shape != (H, W):
                        m = cv2.resize(m, (W, H), interpolation=cv2.INTER_LINEAR)
                    out[int(idx)] = m
                    if ctx is not None:
                        ctx.progress("perceive", int(idx) + 1, T, message="masks: SAM 2")
        return out
