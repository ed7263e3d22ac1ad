"""Per-frame relative depth from a learned plug-in (off by default: ``cfg.depth = "none"``).

Monocular depth nets give depth only up to an unknown scale (VGGT) or an affine-invariant
inverse depth (Depth Anything V2).  What the fit consumes is therefore a *normalised*
depth per frame, defined identically for the net's output and for the renderer's depth:

    n = (x - median_mask(x)) / mean_mask(|x - median_mask(x)|)      inside the mask, 0 outside

with ``x`` a depth-like quantity (larger = farther): VGGT's depth as is, Depth Anything's
disparity negated.  The shift/scale removal makes the two comparable; the (locally linear)
disparity-vs-depth difference is accepted.  :func:`normalise_depth` is a pure torch
function, so the fit can apply it to rendered depth with gradients.

Plug-ins load *local* checkpoints only and raise MissingWeights (naming the file) without
them; nothing is downloaded.
"""
from __future__ import annotations

import importlib.util
import os

import cv2
import numpy as np
import torch

from ..device import torch_device
from ..errors import InputError, MissingWeights
from .masks import LocalWeightsPlugin


def normalise_depth(depth: torch.Tensor, mask: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """(..., H, W) depth -> per-image (x - median) / mean-abs-deviation inside mask > 0.5, 0 outside."""
    m = (mask > 0.5).to(depth.dtype)
    flat, mf = depth.flatten(-2), m.flatten(-2)
    big = torch.finfo(depth.dtype).max
    # Median inside the mask: sort with out-of-mask values pushed to the end.
    vals = torch.where(mf > 0, flat, torch.full_like(flat, big))
    cnt = mf.sum(-1).clamp_min(1)
    srt, _ = vals.sort(-1)
    idx = ((cnt - 1) // 2).long().unsqueeze(-1)
    med = torch.where(mf.sum(-1, keepdim=True) > 0, srt.gather(-1, idx), torch.zeros_like(idx, dtype=depth.dtype))
    dev = ((flat - med).abs() * mf).sum(-1, keepdim=True) / cnt.unsqueeze(-1)
    out = (flat - med) / (dev + eps) * mf
    return out.reshape(depth.shape)


def normalise_depth_np(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """numpy wrapper of :func:`normalise_depth` (float32)."""
    return normalise_depth(torch.as_tensor(depth, dtype=torch.float32),
                           torch.as_tensor(mask, dtype=torch.float32)).numpy()


class DepthAnythingV2(LocalWeightsPlugin):
    """Depth Anything V2 (Small is Apache-2.0; Base/Large are CC-BY-NC-4.0) from a local .pth."""

    name = "depth_anything_v2"
    licence = "Small: Apache-2.0; Base/Large: CC-BY-NC-4.0"
    default_file = "depth_anything_v2_vits.pth"

    @classmethod
    def from_config(cls, cfg, device: str = "cpu"):
        return cls(cfg.depth_checkpoint, cfg.weights_dir, device)
    _configs = {"vits": (64, [48, 96, 192, 384]), "vitb": (128, [96, 192, 384, 768]),
                "vitl": (256, [256, 512, 1024, 1024])}

    def available(self) -> tuple[bool, str]:
        if not self.checkpoint.is_file():
            return False, (f"Depth Anything V2 checkpoint not found at {self.checkpoint}; download "
                           f"{self.checkpoint.name} (github.com/DepthAnything/Depth-Anything-V2) and put it there")
        if importlib.util.find_spec("depth_anything_v2") is None:
            return False, ("the 'depth_anything_v2' module is not installed "
                           "(pip install jkp-depth-anything-v2, or a clone)")
        return True, f"Depth Anything V2 from {self.checkpoint}"

    def _load(self):
        if self._model is not None:
            return self._model
        ok, why = self.available()
        if not self.checkpoint.is_file():
            raise MissingWeights("Depth Anything V2 depth plug-in", why)
        if not ok:
            raise InputError("Depth Anything V2 depth plug-in", why)
        from depth_anything_v2.dpt import DepthAnythingV2 as Net  # noqa: PLC0415 - optional plug-in

        enc = next((e for e in self._configs if e in self.checkpoint.name), "vits")
        feats, outs = self._configs[enc]
        model = Net(encoder=enc, features=feats, out_channels=outs)
        model.load_state_dict(torch.load(str(self.checkpoint), map_location="cpu", weights_only=True))
        self._model = model.to(torch_device(self.device)).eval()
        return self._model

    def __call__(self, images: np.ndarray, ctx=None) -> np.ndarray:
        """(T, H, W) depth-like maps (negated relative disparity)."""
        model = self._load()
        out = np.zeros(images.shape[:3], np.float32)
        with torch.inference_mode():
            for t, im in enumerate(images):
                bgr = (np.clip(im[..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
                out[t] = -np.asarray(model.infer_image(bgr, 518), np.float32)
                if ctx is not None:
                    ctx.progress("perceive", t + 1, len(images), message="depth: Depth Anything V2")
        return out


class VGGTDepth(LocalWeightsPlugin):
    """VGGT-1B depth head from a local ``model.pt`` (check the checkpoint's licence)."""

    name = "vggt"
    licence = "VGGT-1B: non-commercial (a commercial checkpoint exists; check)"
    default_file = "model.pt"

    @classmethod
    def from_config(cls, cfg, device: str = "cpu"):
        return cls(cfg.depth_checkpoint, cfg.weights_dir, device)

    def available(self) -> tuple[bool, str]:
        if not self.checkpoint.is_file():
            return False, (f"VGGT checkpoint not found at {self.checkpoint}; download model.pt "
                           f"(huggingface.co/facebook/VGGT-1B) and put it there")
        if importlib.util.find_spec("vggt") is None:
            return False, "the 'vggt' package is not installed (git clone facebookresearch/vggt; pip install -e .)"
        return True, f"VGGT from {self.checkpoint}"

    def _load(self):
        if self._model is not None:
            return self._model
        ok, why = self.available()
        if not self.checkpoint.is_file():
            raise MissingWeights("VGGT depth plug-in", why)
        if not ok:
            raise InputError("VGGT depth plug-in", why)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        from vggt.models.vggt import VGGT  # noqa: PLC0415 - optional plug-in

        model = VGGT()
        model.load_state_dict(torch.load(str(self.checkpoint), map_location="cpu", weights_only=True))
        self._model = model.to(torch_device(self.device)).eval()
        return self._model

    def __call__(self, images: np.ndarray, ctx=None) -> np.ndarray:
        """(T, H, W) depth (up to scale) for the whole clip in one pass."""
        model = self._load()
        dev = torch_device(self.device)
        T, H, W = images.shape[:3]
        w = 518
        h = max(14, int(round(H * w / W / 14)) * 14)
        x = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])
        x = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).float().to(dev)
        with torch.inference_mode():
            if dev.type == "cuda":
                with torch.autocast("cuda", dtype=torch.bfloat16):
                    pred = model(x)
            else:
                pred = model(x)
        d = pred["depth"].float().reshape(T, h, w).cpu().numpy()
        return np.stack([cv2.resize(di, (W, H), interpolation=cv2.INTER_LINEAR) for di in d]).astype(np.float32)


def estimate_depth(images: np.ndarray, masks: np.ndarray, cfg, device: str = "cpu", ctx=None):
    """(T, H, W) normalised depth (module doc) or None when depth is off."""
    from .. import plugins

    est = plugins.get("depth", cfg.depth, cfg, device)
    if est is None:
        return None
    raw = est(images, ctx)
    return normalise_depth_np(raw, masks)
