"""Canonical view: the image the user gives an image-to-video model, and its camera.

The fit must use the very camera that rendered this image, so the camera is saved next to
it (``camera.json``, :meth:`records.Camera.to_dict`).  The background is a flat colour
(white by default) that the video model is asked to keep; the keying masks rely on it.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..io.atomic import atomic_write_bytes
from ..records import Camera, Mesh
from .masks import BACKGROUND_CANDIDATES, suggest_background

# The auto camera's 3/4 view: stage 1's depth priors (no sidestep across the mirror plane) need a view at
# least ~20 degrees off the front; a dead-front view leaves the depth of every motion unobserved.
AUTO_AZIMUTH_DEG = 35.0
AUTO_ELEVATION_DEG = 15.0

DEFAULT_TEMPLATE = ("A {name} {action}. Static camera, the camera does not move, no cuts, no zoom. "
                    "Plain flat {background} background, even soft lighting, the whole {name} stays in frame.")



def canonical_view(mesh: Mesh, cam: Camera | None = None, res: int = 512, background=(1.0, 1.0, 1.0),
                   device: str = "cpu", margin: float = 1.15) -> tuple[np.ndarray, Camera]:
    """(image (H, W, 3) float in [0, 1], camera): the rest mesh rendered (no grad) on a flat background.

    ``cam``: the scene camera when set; otherwise the object is framed automatically at
    ``res`` x ``res`` from a 3/4 view (:data:`AUTO_AZIMUTH_DEG` from the front (-Y),
    :data:`AUTO_ELEVATION_DEG` up), which stage 1's depth priors need.  ``background="auto"``
    picks the flat colour farthest from the object's colours (:func:`masks.suggest_background`),
    which makes keying reliable (white objects on white are not).
    """
    import torch  # noqa: PLC0415

    from ..camera import frame_object  # noqa: PLC0415
    from ..render import render_preview  # noqa: PLC0415

    if not isinstance(mesh, Mesh) or mesh.n_faces == 0:
        raise InputError("mesh", "expected a Mesh with at least one triangle")
    if not np.isfinite(mesh.vertices).all():
        raise InputError("mesh", "vertex positions are not finite")
    if isinstance(background, str):
        if background != "auto":
            raise InputError("background", f"expected an RGB colour or 'auto', got {background!r}")
        img, cam = canonical_view(mesh, cam, res, (1.0, 1.0, 1.0), device, margin)
        alpha = _alpha(mesh, cam, device)
        background = suggest_background(img, alpha)[1]
    bg = np.asarray(background, np.float32).reshape(-1)
    if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
        raise InputError("background", f"expected an RGB colour in [0, 1], got {background!r}")
    if cam is None:
        if int(res) < 16:
            raise InputError("canonical resolution", f"must be at least 16 px, got {res}")
        cam = frame_object(mesh.vertices, int(res), int(res), azimuth_deg=AUTO_AZIMUTH_DEG,
                           elevation_deg=AUTO_ELEVATION_DEG, margin=margin)
    from ..render.clips import mesh_look  # noqa: PLC0415

    dev = torch.device(device)
    kw = mesh_look(mesh, dev)
    v = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=dev)[None]
    f = torch.as_tensor(mesh.faces, dtype=torch.int64, device=dev)
    out = render_preview(v, f, cam, outputs=("alpha", "rgb"), background=torch.as_tensor(bg, device=dev), **kw)
    img = out["rgb"][0].clamp(0, 1).cpu().numpy().astype(np.float32)
    if float(out["alpha"][0].max()) <= 0:
        raise InputError("camera", "the object is not visible from this camera (empty canonical render)")
    return img, cam


def _alpha(mesh: Mesh, cam: Camera, device: str = "cpu") -> np.ndarray:
    """(H, W) coverage of the rest mesh (hard z-buffer mask)."""
    import torch  # noqa: PLC0415

    from ..render import rasterize  # noqa: PLC0415

    fr = rasterize(torch.as_tensor(mesh.vertices, dtype=torch.float32, device=device)[None],
                   torch.as_tensor(mesh.faces, dtype=torch.int64, device=device), cam)
    return fr.mask[0].float().cpu().numpy()


def _colour_name(background) -> str:
    key = tuple(round(float(c), 2) for c in np.asarray(background, np.float64).reshape(3))
    names = {tuple(round(c, 2) for c in v): k for k, v in BACKGROUND_CANDIDATES.items()}
    return names.get(key, "uniform")


def motion_prompt(mesh_name: str, template: str = DEFAULT_TEMPLATE, action: str = "moves naturally",
                  background=(1.0, 1.0, 1.0)) -> str:
    """A suggested motion prompt: ``template`` with {name}, {action}, {background} filled in.

    ``background`` is an RGB colour; with ``canonical_view(..., background="auto")`` pass the
    image's corner pixel (always background, the object is framed with a margin).
    """
    name = re.sub(r"[_\-.]+", " ", str(mesh_name or "object"))
    name = re.sub(r"\s+", " ", re.sub(r"\b(mesh|geo|obj|lod\d*|\d+)\b", " ", name, flags=re.I)).strip().lower()
    try:
        return template.format(name=name or "object", action=action, background=_colour_name(background))
    except (KeyError, IndexError, ValueError) as e:
        raise InputError("prompt template",
                         f"bad placeholder ({e}); use {{name}}, {{action}}, {{background}}") from None


def save_canonical(folder, image: np.ndarray, cam: Camera, prompt: str) -> dict:
    """Write canonical.png (8-bit sRGB), camera.json and prompt.txt atomically; returns their paths."""
    d = Path(folder)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(str(d), f"cannot create the folder ({e.strerror or e})") from None
    img = np.asarray(image, np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or not np.isfinite(img).all():
        raise InputError("canonical image", f"expected a finite (H, W, 3) image, got {img.shape}")
    if (img.shape[0], img.shape[1]) != (cam.height, cam.width):
        raise InputError("canonical image",
                         f"is {img.shape[1]}x{img.shape[0]} but the camera is {cam.width}x{cam.height}")
    bgr = (np.clip(img[..., ::-1], 0, 1) * 255 + 0.5).astype(np.uint8)
    ok, png = cv2.imencode(".png", bgr)
    if not ok:
        raise InputError("canonical image", "PNG encoding failed")
    paths = {"image": d / "canonical.png", "camera": d / "camera.json", "prompt": d / "prompt.txt"}
    atomic_write_bytes(paths["image"], png.tobytes())
    atomic_write_bytes(paths["camera"], json.dumps(cam.to_dict(), indent=1).encode())
    atomic_write_bytes(paths["prompt"], (str(prompt).strip() + "\n").encode())
    return {k: str(v) for k, v in paths.items()}


def load_canonical(folder) -> tuple[np.ndarray, Camera, str]:
    """(image, camera, prompt) written by :func:`save_canonical`."""
    d = Path(folder)
    for n in ("canonical.png", "camera.json"):
        if not (d / n).is_file():
            raise InputError(str(d), f"no {n} here; render the canonical view first")
    bgr = cv2.imread(str(d / "canonical.png"), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(str(d / "canonical.png"), "unreadable image")
    try:
        cam = Camera.from_dict(json.loads((d / "camera.json").read_text()))
    except (ValueError, KeyError, TypeError) as e:
        raise InputError(str(d / "camera.json"), f"not a camera record ({e})") from None
    p = d / "prompt.txt"
    return bgr[..., ::-1].astype(np.float32) / 255.0, cam, p.read_text().strip() if p.is_file() else ""
