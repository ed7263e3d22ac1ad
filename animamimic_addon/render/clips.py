"""Rendering a motion clip without gradients, for evaluation and previews: pick an asset's clip, ease it in
from the rest pose (as an image-to-video model starts from the canonical image), render its frames and depth.

Used by the benchmark (bench/), perception's evaluation (perceive/evaluate.py), the demo and batch.py's preview.
"""
from __future__ import annotations

import numpy as np

from ..records import Camera, Mesh, Motion

__all__ = ["pick_clip", "ease_in_from_rest", "render_frames", "render_depth", "mesh_look"]

LOCOMOTION_WORDS = ("walk", "run", "gallop", "trot", "fly", "attack", "jump", "dance", "wave", "swim", "punch")
IDLE_WORDS = ("idle", "tpose", "t-pose", "pose", "death", "sit", "survey")


def ease_in_from_rest(motion: Motion, n_ease: int) -> Motion:
    """Blend the first ``n_ease`` frames from the rest pose into the clip (frame 0 = rest)."""
    from scipy.spatial.transform import Rotation

    R, t = motion.rotations.copy(), motion.translations.copy()
    T, J = R.shape[:2]
    n = min(n_ease, T)
    for f in range(n):
        s = (f / max(n, 1)) ** 2 * (3 - 2 * f / max(n, 1))  # smoothstep, 0 at frame 0
        rv = Rotation.from_matrix(R[f].reshape(-1, 3, 3).astype(np.float64)).as_rotvec()
        R[f] = Rotation.from_rotvec(rv * s).as_matrix().reshape(J, 3, 3)
        t[f] = t[f] * s
    return Motion(motion.fps, R, t, names=motion.names, name=motion.name)


class ClipNotFound(ValueError):
    """The asset has no clip that a requested name or word picks."""


CLIP_WORDS = {"run": ("run", "gallop"), "jump": ("jump",), "attack": ("attack", "punch", "kick"),
              "idle": ("idle",)}  # clip words: a clip whose name holds one of these (the first word found wins)


def clip_matches(names: list, word: str) -> list:
    """The clip names that a requested entry picks: the exact name, else those holding one of its words
    (:data:`CLIP_WORDS`, tried in order; any other entry is its own word), case-insensitive."""
    if word in names:
        return [word]
    for w in CLIP_WORDS.get(word.lower(), (word.lower(),)):
        hits = [n for n in names if w in n.lower()]
        if hits:
            return hits
    return []


def pick_clip(asset, fps: float, requested: str = "auto") -> str:
    """The clip that moves most, preferring locomotion/action clips over idles; with ``requested`` (a clip name or
    a word, :func:`clip_matches`) the one of its matches that moves most."""
    from ..io import gltf

    names = [c.name for c in asset.clips]
    if not names:
        raise ValueError("asset has no animation clips")
    if requested not in ("", "auto"):
        names = clip_matches(names, requested)
        if not names:
            raise ClipNotFound(f"no clip matches {requested!r}; clips: {', '.join(c.name for c in asset.clips)}")
        if len(names) == 1:
            return names[0]
        return max((gltf.clip_motion_amount(asset, n, fps), n) for n in names)[1]
    scored = []
    for n in names:
        amt = gltf.clip_motion_amount(asset, n, fps)
        low = n.lower()
        bonus = 2.0 if any(w in low for w in LOCOMOTION_WORDS) else (0.3 if any(w in low for w in IDLE_WORDS) else 1.0)
        scored.append((amt * bonus, n))
    return max(scored)[1]


def mesh_look(mesh: Mesh, device) -> dict:
    """The render keywords (``color``; ``uv`` and ``texture``) of a mesh's own look, as tensors on ``device``."""
    import torch

    kw = {}
    if mesh.color is not None:
        kw["color"] = torch.as_tensor(mesh.color, device=device)
    if mesh.uv is not None and mesh.texture is not None:
        kw["uv"] = torch.as_tensor(mesh.uv, device=device)
        kw["texture"] = torch.as_tensor(mesh.texture, device=device)
    return kw


def _render_batched(vertices_T: np.ndarray, mesh: Mesh, cam: Camera, device: str, outputs: tuple,
                    background=1.0, batch: int = 8) -> dict:
    """{output: (T, ...) array} of a vertex trajectory rendered in batches with the mesh's look, no grad."""
    import torch

    from .raster import render

    faces = torch.as_tensor(mesh.faces, device=device)
    kw = mesh_look(mesh, device)
    parts: dict = {k: [] for k in outputs}
    with torch.no_grad():
        for s in range(0, vertices_T.shape[0], batch):
            v = torch.as_tensor(vertices_T[s:s + batch], device=device)
            bgt = torch.as_tensor(background, dtype=v.dtype, device=device)
            out = render(v, faces, cam, outputs=outputs, background=bgt, **kw)
            for k in outputs:
                parts[k].append(out[k].cpu().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}


def render_frames(vertices_T: np.ndarray, mesh: Mesh, cam: Camera, device: str = "cpu",
                  background=1.0, batch: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(T,H,W,3) RGB and (T,H,W) alpha of a vertex trajectory, no grad, in batches."""
    out = _render_batched(vertices_T, mesh, cam, device, ("alpha", "rgb"), background, batch)
    return np.clip(out["rgb"], 0, 1), np.clip(out["alpha"], 0, 1)


def render_depth(vertices_T: np.ndarray, mesh: Mesh, cam: Camera, device: str = "cpu", batch: int = 8) -> np.ndarray:
    """(T,H,W) camera-space depth of a vertex trajectory (0 off the object), no grad."""
    return _render_batched(vertices_T, mesh, cam, device, ("alpha", "depth"), batch=batch)["depth"].astype(np.float32)
