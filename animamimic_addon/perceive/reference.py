"""Reference processing: frames + rest mesh + camera -> masks, surface tracks, depth (cached).

``process`` validates its inputs (bad input -> one-line InputError), fits the frames to the
camera it is given (aspect policy in :mod:`.align`; the working size is the caller's choice, made once by
``pipeline.working_frames``, and ``Reference.camera`` is that camera), compares
frame 0 with the canonical render, computes masks (:mod:`.masks`), samples surface points
on the rest mesh's visible surface and tracks them (:mod:`.tracks`), optionally estimates
normalised depth (:mod:`.depth`), and collects warnings that name the frames concerned.

Cache: ``<cache_dir>/perceive-<key>.npz`` with key = BLAKE2b of the frames' pixels and fps,
the mesh's vertices and faces, the camera, every perception setting and a format version;
written atomically (temporary file + ``os.replace``, compressed) and reused when the key
matches.  The frames themselves are not stored: a hit re-fits the given frames to the camera
with the stored aspect policy, which gives identical pixels.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from .. import plugins
from ..errors import InputError, MissingWeights
from ..io.atomic import atomic_path
from ..records import Camera, Frames, Mesh, Reference
from . import align
from .depth import normalise_depth_np
from .tracks import queries_from_fragments, surface_points

CACHE_VERSION = 2


# -- validation ----------------------------------------------------------------------------------
def validate_inputs(frames, mesh, cam) -> None:
    """Raise a one-line InputError for unusable frames, mesh or camera."""
    if not isinstance(frames, Frames):
        raise InputError("reference frames", f"expected a Frames record, got {type(frames).__name__}")
    im = frames.images
    if not isinstance(im, np.ndarray) or im.ndim != 4 or im.shape[-1] != 3:
        shape = getattr(im, "shape", None)
        raise InputError("reference frames", f"expected images of shape (T, H, W, 3), got {shape}")
    if im.shape[0] < 1:
        raise InputError("reference frames", "no frames")
    if im.shape[1] < 8 or im.shape[2] < 8:
        raise InputError("reference frames", f"frames are too small ({im.shape[2]}x{im.shape[1]} px)")
    bad = np.nonzero(~np.isfinite(im).reshape(im.shape[0], -1).all(1))[0]
    if len(bad):
        raise InputError("reference frames", f"non-finite pixel values in frame(s) {_frame_list(bad, frames)}")
    if not isinstance(mesh, Mesh) or mesh.n_faces == 0 or mesh.n_vertices < 3:
        raise InputError("mesh", "expected a Mesh with at least one triangle")
    if not np.isfinite(mesh.vertices).all():
        raise InputError("mesh", "vertex positions are not finite")
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_vertices:
        raise InputError("mesh", "face indices out of range")
    if not isinstance(cam, Camera):
        raise InputError("camera", f"expected a Camera record, got {type(cam).__name__}")
    if cam.width < 8 or cam.height < 8 or not np.isfinite(cam.K).all() or not np.isfinite(cam.world_to_cam).all() \
            or cam.K[0, 0] <= 0 or cam.K[1, 1] <= 0:
        raise InputError("camera", "needs a positive image size (>= 8 px), finite matrices and positive focal lengths")


def _frame_list(idx, frames: Frames | None = None, limit: int = 8) -> str:
    """'3, 4, 9 (+2 more)' naming frames (by file name when known)."""
    idx = [int(i) for i in idx]
    names = []
    for i in idx[:limit]:
        p = frames.paths[i] if frames is not None and len(frames.paths) == frames.n_frames else None
        names.append(f"{i} ({Path(p).name})" if p else str(i))
    more = f" (+{len(idx) - limit} more)" if len(idx) > limit else ""
    return ", ".join(names) + more


# -- cache ---------------------------------------------------------------------------------------
def cache_key(frames: Frames, mesh: Mesh, cam: Camera, cfg, extra=None) -> str:
    """Content hash of everything the processed reference depends on."""
    h = hashlib.blake2b(digest_size=16)
    h.update(f"perceive-v{CACHE_VERSION}".encode())
    im = np.ascontiguousarray(frames.images, dtype=np.float32)
    h.update(repr(im.shape).encode())
    h.update(im.tobytes())
    h.update(repr(float(frames.fps)).encode())
    h.update(np.ascontiguousarray(mesh.vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    h.update(json.dumps(cam.to_dict(), sort_keys=True).encode())
    h.update(json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=str).encode())
    h.update(json.dumps(extra, sort_keys=True, default=str).encode())
    return h.hexdigest()


def save_reference(path, ref: Reference, policy: str = "same") -> None:
    """Write a Reference's derived arrays (not the frames: only how they were fitted) to a compressed npz,
    atomically."""
    arrays = dict(masks=ref.masks.astype(np.float32), track_face=ref.track_face.astype(np.int64),
                  track_bary=ref.track_bary.astype(np.float32), tracks=ref.tracks.astype(np.float32),
                  track_vis=ref.track_vis.astype(np.float32), policy=np.array(policy),
                  camera=np.array(json.dumps(ref.camera.to_dict())), warnings=np.array(json.dumps(ref.warnings)))
    if ref.depth is not None:
        arrays["depth"] = ref.depth.astype(np.float32)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)


def load_reference(path, frames: Frames, cfg, background=None) -> Reference:
    """Reference from an npz written by :func:`save_reference`; the frames are re-fitted to its camera."""
    with np.load(str(path), allow_pickle=False) as z:
        cam = Camera.from_dict(json.loads(str(z["camera"])))
        policy = str(z["policy"])
        images = prepare_images(frames, cam, cfg, None, background, policy)[0]
        if images.shape[:3] != z["masks"].shape:
            raise ValueError("cached masks do not match the frames")
        return Reference(frames=Frames(images, frames.fps, list(frames.paths)), camera=cam, masks=z["masks"],
                         track_face=z["track_face"], track_bary=z["track_bary"], tracks=z["tracks"],
                         track_vis=z["track_vis"], depth=z["depth"] if "depth" in z.files else None,
                         warnings=list(json.loads(str(z["warnings"]))))


def prepare_images(frames: Frames, cam: Camera, cfg, canon_alpha=None, background=None, policy: str | None = None):
    """(T, H, W, 3) float32 frames in [0, 1] at the camera's size, the fitting policy used, and a message or None."""
    im = frames.images
    if np.issubdtype(im.dtype, np.integer):  # 8/16-bit pixels: scale to [0, 1]
        im = im.astype(np.float32) / float(np.iinfo(im.dtype).max)
    mode = cfg.aspect if policy in (None, "same", "resize") else policy
    images, used, msg = align.conform_frames(im, cam, mode, canon_alpha, background, cfg.aspect_tol)
    return np.clip(images, 0.0, 1.0).astype(np.float32), used, msg


# -- geometry helpers ------------------------------------------------------------------------------
def rasterize_rest(mesh: Mesh, cam: Camera, device: str = "cpu"):
    """(face_id (H, W) int, bary (H, W, 3), alpha (H, W)) of the rest mesh seen by ``cam`` (no grad)."""
    import torch  # noqa: PLC0415

    from ..render import rasterize  # noqa: PLC0415

    v = torch.as_tensor(mesh.vertices, dtype=torch.float32, device=device)[None]
    f = torch.as_tensor(mesh.faces, dtype=torch.int64, device=device)
    with torch.no_grad():
        fr = rasterize(v, f, cam)
    face_id = fr.face_id[0].cpu().numpy().astype(np.int64)
    bary = fr.bary[0].cpu().numpy().astype(np.float32)
    return face_id, bary, (face_id >= 0).astype(np.float32)


def _touches_border(mask: np.ndarray, min_px: int = 3) -> bool:
    m = mask > 0.5
    ring = np.concatenate([m[0], m[-1], m[:, 0], m[:, -1]])
    return int(ring.sum()) >= min_px


def load_plugins(cfg, device: str):
    """(masker, tracker, depth estimator or None) named by the config; fails before any work when one cannot run."""
    chosen = tuple(plugins.get(kind, name, cfg, device) for kind, name in
                   (("mask", cfg.mask), ("tracks", cfg.tracks), ("depth", cfg.depth)))
    for plug in chosen:
        if plug is not None:
            ok, why = plug.available()
            if not ok:
                what = f"perception plug-in {plug.name!r}"
                ck = getattr(plug, "checkpoint", None)
                raise (MissingWeights(what, why) if ck is not None and not ck.is_file() else InputError(what, why))
    return chosen


def _masks(masker, images, black, background, cfg, ctx) -> np.ndarray:
    """(T, H, W) float32 masks in [0, 1] from the masker, started from frame 0's keyed silhouette; black frames 0."""
    init = align.silhouette(images[0], background, cfg.key_threshold, cfg.key_softness)
    masks = masker(images, background=background, init_mask=init.astype(np.float32), ctx=ctx)
    masks = np.clip(np.nan_to_num(masks), 0, 1).astype(np.float32)
    masks[black] = 0.0
    return masks


def _visibility_warnings(masks, canon_alpha, black, frames: Frames) -> list:
    """Frames where the object cannot be found, or touches the border while the canonical view does not."""
    T, out = len(masks), []
    empty = [t for t in range(T) if (masks[t] > 0.5).sum() == 0 and t not in set(black.tolist())]
    if empty:
        out.append(f"no object found in frame(s) {_frame_list(empty, frames)}: it may have left the view")
    if not _touches_border(canon_alpha):
        border = [t for t in range(T) if _touches_border(masks[t])]
        if border:
            out.append(f"the object touches the image border in frame(s) {_frame_list(border, frames)}: "
                       "it may be leaving the view")
    return out


def _track_start(mesh: Mesh, cam: Camera, image0, al: dict, pts0, background, cfg, device: str, warnings: list):
    """Where the tracks start in frame 0: the projected query points, moved to where the content is when
    frame 0's appearance says it is misaligned with the canonical render (a warning names what was seen)."""
    shift_A = None
    if al["message"] and np.isfinite(al["misalign_px"]):
        from .canonical import canonical_view  # noqa: PLC0415

        bg0 = align.estimate_background(image0, fallback=background)
        canon_img, _ = canonical_view(mesh, cam, background=tuple(float(c) for c in bg0), device=device)
        app = align.appearance_alignment(canon_img, image0, pts0, cfg.lk_window)
        if app["A"] is not None and app["inliers"] > 0.4:
            if app["misalign_px"] > cfg.misalign_warn_px:
                shift_A = app["A"]
                warnings.append(f"frame 0 is misaligned with the canonical render by about {app['misalign_px']:.1f} px "
                                f"(silhouette IoU {al['iou']:.2f}); tracks start where the content is, the video "
                                "model may have moved or cropped the first frame")
            else:
                warnings.append(f"frame-0 mask differs from the canonical silhouette (IoU {al['iou']:.2f}) although "
                                "the content is aligned: shadows or background clutter in the masks?")
        else:
            warnings.append(al["message"])
    elif al["message"]:  # no object in frame 0 (or an empty canonical render)
        warnings.append(al["message"])
    if shift_A is not None:  # start where the content really is in frame 0
        pts0 = pts0 @ shift_A[:, :2].T + shift_A[:, 2]
    return pts0


def _tracks(tracker, images, pts0, masks, ctx, warnings: list):
    """(tracks, visibility) of the points from frame 0 on, finite and clipped; a warning when few survive."""
    tracks, vis = tracker(images, pts0, masks, ctx)
    tracks = np.nan_to_num(tracks.astype(np.float32))
    vis = np.clip(np.nan_to_num(vis.astype(np.float32)), 0, 1)
    if len(images) > 1 and len(pts0):
        surv = float((vis[-1] > 0).mean())
        if surv < 0.3:
            warnings.append(f"only {100 * surv:.0f}% of the tracked points survive to the last frame")
    return tracks, vis


# -- main entry ----------------------------------------------------------------------------------
def process(frames: Frames, mesh: Mesh, cam: Camera, cfg, cache_dir: str | None = None, ctx=None,
            device: str | None = None, background=None) -> Reference:
    """Masks, surface-point tracks and (optional) depth of the reference frames; cached on disk.

    ``background``: the canonical render's background colour when known (else estimated
    from each frame's border).  ``device``: torch device of the rasteriser and the learned
    plug-ins; None = the rasteriser on the CPU (one small render) and plug-ins on CUDA when present.
    """
    validate_inputs(frames, mesh, cam)
    key = cache_key(frames, mesh, cam, cfg, {"background": background})
    path = Path(cache_dir) / f"perceive-{key}.npz" if cache_dir else None
    if path is not None and path.is_file():
        try:
            return load_reference(path, frames, cfg, background)
        except (OSError, ValueError, KeyError, EOFError):
            pass  # unreadable cache entry: recompute and overwrite
    t_start = time.perf_counter()
    warnings: list = []
    masker, tracker, depth_est = load_plugins(cfg, device or "auto")
    device = device or "cpu"

    def progress(msg, frac):
        if ctx is not None:
            ctx.progress("perceive", 0, 0, message=msg, fraction=frac)

    T = frames.n_frames
    if T == 1:
        warnings.append("reference has only 1 frame: there is no motion to fit")
    wcam = cam  # the working size is the caller's (pipeline.working_frames); frames are fitted to it

    # Frames fitted to the (working) camera.
    progress("rasterising the rest mesh", 0.0)
    face_id, bary, canon_alpha = rasterize_rest(mesh, wcam, device)
    if canon_alpha.sum() == 0:
        raise InputError("camera", "the mesh is not visible from the camera (empty canonical render)")
    images, policy, msg = prepare_images(frames, wcam, cfg, canon_alpha, background)
    if msg:
        warnings.append(msg)
    ref_frames = Frames(images, frames.fps, list(frames.paths))

    black = np.nonzero(images.reshape(T, -1).max(1) < 0.02)[0]
    if len(black):
        warnings.append(f"all-black frame(s) {_frame_list(black, frames)}: no object can be seen there")

    progress("masks", 0.05)
    masks = _masks(masker, images, black, background, cfg, ctx)
    # Frame 0 against the canonical render: silhouettes first; when they disagree, appearance decides
    # (a contact shadow or clutter in the mask must not pass for a moved object).
    al = align.compare_to_canonical(images[0], canon_alpha, frame0_mask=masks[0], background=background,
                                    warn_px=cfg.misalign_warn_px)
    warnings += _visibility_warnings(masks, canon_alpha, black, frames)

    # Query points on the rest mesh's visible surface, then tracks.
    progress("tracks", 0.4)
    qmask = masks[0] if al["iou"] > 0.5 else None
    track_face, track_bary = queries_from_fragments(face_id, bary, qmask, cfg.n_tracks, images[0], cfg.seed)
    p3 = surface_points(mesh.vertices, mesh.faces, track_face, track_bary)
    pts0, _z = wcam.project(p3)
    pts0 = _track_start(mesh, wcam, images[0], al, pts0, background, cfg, device, warnings)
    tracks, vis = _tracks(tracker, images, pts0, masks, ctx, warnings)

    # Depth (plug-in, off by default).
    progress("depth", 0.8)
    depth = None if depth_est is None else normalise_depth_np(depth_est(images, ctx), masks)

    ref = Reference(frames=ref_frames, camera=wcam, masks=masks, track_face=track_face, track_bary=track_bary,
                    tracks=tracks, track_vis=vis, depth=depth, warnings=warnings)
    if path is not None:
        save_reference(path, ref, policy)
    progress(f"perceive done in {time.perf_counter() - t_start:.1f} s", 1.0)
    return ref
