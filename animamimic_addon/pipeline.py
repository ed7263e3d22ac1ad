"""The whole pipeline on engine records: rig -> perceive -> stage 1 -> stage 2.

Used synchronously by batch.py and the benchmark, and inside a background Job by the
Blender operators.  No bpy here: inputs are records, outputs are records + reports.
"""
from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from . import checkpoint
from .config import Config
from .device import resolve_device
from .errors import InputError
from .records import Camera, Frames, Mesh, Motion, Reference, Rig, VertexMotion

STAGES = ("rig", "perceive", "stage1", "stage2")
# rough shares of a run's time (for the progress fraction and the ETA)
STAGE_WEIGHTS = {"rig": 0.05, "perceive": 0.05, "stage1": 0.5, "stage2": 0.4}


@dataclass
class PipelineResult:
    rig: Rig
    reference: Reference
    motion: Motion
    vertex_motion: Optional[VertexMotion]
    camera: Camera
    reports: dict = field(default_factory=dict)
    seconds: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


def setup_torch(cfg: Config) -> str:
    """Apply seed and CPU threads (animamimic_addon/threads.py: ``cfg.threads``, 0 = from the cores and the load)
    from the config and return the resolved device."""
    import torch

    from . import threads

    threads.apply(cfg.threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % (2 ** 32))
    warm_optimizer_import()
    return resolve_device(cfg.device)


_WARM: list = []  # the one import thread of this process


def warm_optimizer_import():
    """The thread importing what torch.optim's first call imports (``torch._dynamo``, 1-6 s: torch.optim's methods
    are wrapped by ``torch._disable_dynamo``, which imports it lazily), started once per process so the import runs
    beside the rig and perception stages instead of inside stage 1's first optimiser; None when already imported.
    A later import of the module waits for this one (Python's per-module import lock)."""
    import sys
    import threading

    if not _WARM and "torch._dynamo" not in sys.modules:
        import importlib

        t = threading.Thread(target=importlib.import_module, args=("torch._dynamo",), daemon=True,
                             name="animamimic-warm-import")
        t.start()
        _WARM.append(t)
    return _WARM[0] if _WARM else None


def default_camera(mesh: Mesh, cfg: Config, frames: Frames | None = None) -> Camera:
    """The canonical camera used when none is given: auto-framed, image size from the frames."""
    from .camera import frame_object

    if frames is not None:
        h, w = frames.images.shape[1:3]
    else:
        w = h = cfg.render.resolution
    return frame_object(mesh.vertices, int(w), int(h))


def working_frames(frames: Frames, cam: Camera, resolution: int) -> tuple[Frames, Camera]:
    """Scale the camera (and frames) so the longest side is at most ``resolution``.

    Frames whose aspect differs from the camera's keep their own aspect here; perception
    fits them to the camera (crop / letterbox / stretch, see perceive.align).
    """
    import cv2

    cam = cam.at_most(resolution)
    h, w = frames.images.shape[1:3]
    if abs(w / h - cam.width / cam.height) <= 0.01 * (cam.width / cam.height):
        size = (cam.width, cam.height)
    else:
        f = min(1.0, resolution / max(w, h))
        size = (max(8, int(round(w * f))), max(8, int(round(h * f))))
    if size == (w, h):
        return frames, cam
    interp = cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR
    imgs = np.stack([cv2.resize(im, size, interpolation=interp) for im in frames.images])
    return dataclasses.replace(frames, images=imgs.astype(np.float32)), cam


def fit_proxy(mesh: Mesh, rig: Rig, max_faces: int) -> tuple[Mesh, Rig]:
    """A decimated copy of mesh + rig for perception and stage 1 (the Motion is rig-level, so it
    drives the full mesh unchanged); vertex colour and weights come from the closest full-mesh point."""
    from .rig.skin import closest_barycentric, decimate, top_k, transfer

    Vd, Fd = decimate(mesh.vertices.astype(np.float64), mesh.faces, max_faces)
    Vs, Fs = mesh.vertices.astype(np.float64), mesh.faces
    hit = closest_barycentric(Vs, Fs, Vd)
    W = transfer(Vs, Fs, rig.dense_weights(mesh.n_vertices), Vd, hit)
    idx, w = top_k(W, rig.skin_index.shape[1])
    I, bc = hit
    col = np.full((len(Vd), 3), 0.8, np.float32)
    if mesh.color is not None:
        col = (bc[:, :, None] * mesh.color[I]).sum(1)
    if mesh.uv is not None and mesh.texture is not None:
        uv = (bc[:, :, None] * mesh.uv[I]).sum(1)
        H, Wt = mesh.texture.shape[:2]
        px = np.clip((uv[:, 0] % 1.0) * Wt, 0, Wt - 1).astype(int)
        py = np.clip((1 - uv[:, 1] % 1.0) * H, 0, H - 1).astype(int)
        col = col * mesh.texture[py, px]
    pm = Mesh(Vd, Fd, color=col[Fd], name=f"{mesh.name}_proxy")
    pr = dataclasses.replace(rig, skin_index=idx, skin_weight=w, meta=dict(rig.meta, fit_proxy=len(Vd)))
    return pm, pr


def _resumed(reports: dict, what: str) -> None:
    reports["resumed"] = reports.get("resumed", []) + [what]


def _rig_stage(mesh: Mesh, rig: Rig | None, cfg: Config, stages, ck: Path | None, mesh_key: str,
               reports: dict, step) -> Rig:
    """The given rig, a checkpointed one, or a new one from the rigger; validated against the mesh."""
    if rig is None:
        if "rig" not in stages:
            raise InputError("rig", "no rig given and the rig stage is off")
        from .rig import make_rig

        path = ck / f"rig-{checkpoint.content_key(mesh_key, cfg.rig, cfg.seed)}.npz" if ck else None
        if path is not None and path.is_file():
            rig = checkpoint.load_rig(path)
            _resumed(reports, "rig")
        else:
            rig = make_rig(mesh, cfg.rig, step("rig"))
            if path is not None:
                checkpoint.save_rig(path, rig)
    try:
        rig.validate(mesh.n_vertices)
    except ValueError as e:
        raise InputError("rig", str(e)) from None
    return rig


def _fit_mesh(mesh: Mesh, rig: Rig, cfg: Config, warnings: list) -> tuple[Mesh, Rig]:
    """The mesh and rig perception and stage 1 run on: the full ones, or a decimated proxy of a mesh over
    ``max_fit_faces``; a warning for each proxy in play."""
    proxy = rig.meta.get("proxy_vertices") if isinstance(rig.meta, dict) else None
    if proxy and int(proxy) < mesh.n_vertices and mesh.n_faces > cfg.rig.max_faces:
        warnings.append(f"mesh has {len(mesh.faces)} faces (over rig.max_faces = {cfg.rig.max_faces}): skin "
                        f"weights were solved on a decimated proxy of {int(proxy)} vertices and transferred")
    if mesh.n_faces <= cfg.max_fit_faces:
        return mesh, rig
    fit_mesh, fit_rig = fit_proxy(mesh, rig, cfg.max_fit_faces)
    warnings.append(f"mesh has {mesh.n_faces} faces (over max_fit_faces = {cfg.max_fit_faces}): "
                    f"perception and stage 1 ran on a decimated proxy of {fit_mesh.n_faces} faces; "
                    f"stage 2 is skipped for such meshes")
    return fit_mesh, fit_rig


def _perceive_stage(frames: Frames, mesh: Mesh, camera: Camera, cfg: Config, cache_dir: str | None,
                    reports: dict, step) -> Reference:
    """Masks, tracks and depth of the frames (from the perception cache where it holds them)."""
    from .perceive import reference as reference_mod

    cached = cache_dir and (Path(cache_dir) / "perceive-{}.npz".format(
        reference_mod.cache_key(frames, mesh, camera, cfg.perceive, {"background": None}))).is_file()
    reference = reference_mod.process(frames, mesh, camera, cfg.perceive, cache_dir, step("perceive"))
    if cached:
        _resumed(reports, "perceive")
    return reference


def _stage1_stage(mesh: Mesh, rig: Rig, reference: Reference, camera: Camera, cfg: Config, device: str,
                  ck: Path | None, mesh_key: str, reports: dict, step) -> tuple[Motion, dict]:
    """Stage 1's Motion and report: a finished checkpoint, or a fit resumed from its progress file."""
    from .fit import stage1 as stage1_mod

    s1_key = checkpoint.content_key(mesh_key, rig.rest, rig.skin_weight, rig.skin_index, reference.tracks,
                                    reference.masks, camera.K, camera.world_to_cam, cfg.stage1, cfg.render,
                                    cfg.seed, device)
    path = ck / f"stage1-{s1_key}.npz" if ck else None
    if path is not None and path.is_file():
        motion, rep1 = checkpoint.load_motion(path)
        _resumed(reports, "stage1")
        return motion, rep1
    progress = (checkpoint.Stage1Progress(ck / f"stage1-{s1_key}.progress.npz", cfg.stage1.checkpoint_every)
                if ck and cfg.stage1.checkpoint_every > 0 else None)
    motion, rep1 = stage1_mod.fit_motion(mesh, rig, reference, cfg, step("stage1"), resume=progress)
    if "resumed_from" in rep1:
        _resumed(reports, f"stage1 (from iteration {rep1['resumed_from']})")
    if path is not None:
        checkpoint.save_motion(path, motion, rep1)
    if progress is not None:
        progress.clear()
    return motion, rep1


def _stage2_policy(policy: str, motion: Motion, mesh: Mesh, on_proxy: bool, s2_on: bool, warnings: list) -> str:
    """The policy stage 2 runs under: 'never' for a proxy fit or a clip stage 2 cannot refine (with a warning)."""
    unfit = (f"needs at least 2 frames, got {motion.n_frames}" if motion.n_frames < 2 else
             "needs at least 4 vertices and 4 faces" if min(mesh.n_vertices, len(mesh.faces)) < 4 else "")
    if on_proxy:
        policy = "never"
    if unfit and policy == "if_better" and s2_on:
        warnings.append(f"stage 2 skipped: it {unfit}; keeping the stage 1 result")
        policy = "never"
    return policy


def _stage2_stage(mesh: Mesh, rig: Rig, motion: Motion, reference: Reference, cfg: Config, device: str,
                  policy: str, reports: dict, warnings: list, step) -> VertexMotion | None:
    """Stage 2's vertex motion, or None where the policy ('if_better') keeps the stage 1 result."""
    from .fit.losses import VertexLoss
    from .physics import stage2 as stage2_mod

    loss_fn = VertexLoss(mesh, reference, reference.camera, cfg)
    vm, rep2 = stage2_mod.refine(mesh, rig, motion, loss_fn, cfg.stage2, step("stage2"), device)
    reports["stage2"] = rep2
    warnings += list(rep2.get("warnings", []))
    if policy == "always" or rep2.get("improved", True):
        return vm
    warnings.append("stage 2 neither reduced skinning artifacts at an equal fit nor clearly lowered the loss "
                    "with the video's outline held; keeping the stage 1 result")
    return None


def run_pipeline(mesh: Mesh, frames: Frames, cfg: Config, *, camera: Camera | None = None,
                 rig: Rig | None = None, reference: Reference | None = None,
                 cache_dir: str | None = None, ctx=None,
                 stages=STAGES, stage2_policy: str = "if_better") -> PipelineResult:
    """Run the stages in order; a given ``rig``/``reference`` skips that stage.

    stage2_policy: 'if_better' keeps stage 2 only when its report says ``improved`` (fewer skinning
    artifacts at a loss at most ``stage2.keep_loss_tolerance`` higher, or a loss ``keep_loss_gain``
    lower, with the input view's silhouette held: physics/stage2.py), 'always', or 'never'.
    """
    device = setup_torch(cfg)
    seconds: dict = {}
    from .threads import CHOSEN

    reports: dict = {"device": device, "threads": dict(CHOSEN)}
    warnings: list = []

    from .job import SpanContext, stage_spans

    s2_on = "stage2" in stages and cfg.stage2.enabled
    spans = stage_spans([s for s in STAGES if s in stages and (s != "stage2" or (s2_on and stage2_policy != "never"))],
                        STAGE_WEIGHTS)

    def step(name):
        """The stage's context: its progress runs over the stage's span of the whole run."""
        if ctx is None:
            return None
        sub = SpanContext(ctx, *spans.get(name, (0.0, 1.0)))
        sub.progress(name, 0, 0, message=f"{name}...", fraction=0.0)
        return sub

    if camera is None:
        camera = default_camera(mesh, cfg, frames)
    frames, camera = working_frames(frames, camera, cfg.render.resolution)

    ck = Path(cache_dir) / "checkpoints" if cache_dir else None
    mesh_key = checkpoint.content_key(mesh.vertices, mesh.faces)

    t0 = time.perf_counter()
    full_rig = rig = _rig_stage(mesh, rig, cfg, stages, ck, mesh_key, reports, step)
    fit_mesh, rig = _fit_mesh(mesh, rig, cfg, warnings)
    if fit_mesh is not mesh:
        mesh_key = checkpoint.content_key(fit_mesh.vertices, fit_mesh.faces)
    seconds["rig"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if reference is None:
        reference = _perceive_stage(frames, fit_mesh, camera, cfg, cache_dir, reports, step)
    warnings += list(reference.warnings)
    seconds["perceive"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    motion, rep1 = _stage1_stage(fit_mesh, rig, reference, camera, cfg, device, ck, mesh_key, reports, step)
    reports["stage1"] = rep1
    warnings += list(rep1.get("warnings", []))
    seconds["stage1"] = time.perf_counter() - t0

    vmotion = None
    seconds["stage2"] = 0.0
    stage2_policy = _stage2_policy(stage2_policy, motion, fit_mesh, fit_mesh is not mesh, s2_on, warnings)
    if s2_on and stage2_policy != "never":
        t0 = time.perf_counter()
        vmotion = _stage2_stage(fit_mesh, rig, motion, reference, cfg, device, stage2_policy, reports, warnings,
                                step)
        seconds["stage2"] = time.perf_counter() - t0
    seconds["total"] = sum(seconds.values())
    warm = warm_optimizer_import()
    if warm is not None:
        warm.join()  # done long before, unless no stage optimised anything
    return PipelineResult(full_rig, reference, motion, vmotion, reference.camera, reports, seconds, warnings)


def default_cache_dir(out_dir: str) -> str:
    return os.path.join(out_dir, ".animamimic-cache")
