"""Stage 1: fit per-frame joint motion (6D rotation + translation per joint) to the reference.

Parameters (fit/params.py): per frame and joint (root included) a 6D rotation (identity
at start) and a translation (zero), in the joint's rest-local frame; the root's
translation and rotation carry the world motion, so the result drives the rig in the
reference camera's world directly.  Vertices come from FK + dense-weight LBS.

Depth from one view (``depth_prior``, fit/losses.py): "auto" uses the no-sidestep prior
(:class:`LateralPrior`: the centroid moves in the mesh's mirror plane) where the mesh has
exactly one upright mirror plane, does not stand upright (``lateral_max_upright``: a walking
human sways sideways) and the camera looks across the plane, else the depth anchor
(:class:`DepthAnchor`: the mean camera depth stays the rest pose's, or with no mirror plane
the depth of the rest centroid moved by the root alone, ``depth_anchor_mode = "auto"``).  The report's
``depth_prior`` and ``depth_prior_note`` say which ran and why.  Priors over the whole clip
(no-sidestep, hinge) are evaluated once per iteration on every frame's skinning matrices, not
per batch: the centroid comes from the rig's per-joint moments without posing the vertices.

Paired limbs (``stage1.gait``, fit/gait.py): where the rig has mirror pairs of limb chains and the tracks show a clear
gait period P, each limb's rotations are pulled toward its twin's mirrored half a period away, weighted by how hidden
the limb is per frame (the far legs a single view barely sees); the report's ``gait`` says whether it ran and why.

Twins' abduction (``stage1.abduction``, fit/abduction.py): a limb chain seen against the body (its visible tracks deep
inside the mask) or hidden is pulled toward its mirror twin's sideways lift out of the sagittal plane where the twin
is seen along an outline; the report's ``abduction`` says whether it ran and why.

Limb bones on the mask's medial axis (``stage1.medial``, fit/medial.py, off by default): sample points along each
limb bone are pulled toward the nearest pixel of the reference mask's skeleton where the fit shows that limb, the mask
is thin there and the skeleton is near (a capped pull); the report's ``medial`` says whether it ran and why.

Schedule (Stage1Config, tuned on the shared assets, see benchmarks/RESULTS.md):

0. Whole-body initialisation (``stage1.body_init``, fit/body_init.py) when no initial motion is given: the root
   follows each frame's 2D similarity from the rest pose (tracks, else mask moments), refined by
   ``body_init.iterations`` root-only iterations; where its loss is below the rest pose's, the fit runs from it
   and from the rest pose and keeps the lower final loss (multiple hypotheses; the report's ``body_init``).
1. ``pre_iterations`` (100) cheap iterations without rendering (track + smooth + reg),
   when the reference has tracks and the loss renders: a few ms each instead of a
   render per frame, and a better start for phase 2.
2. ``iterations`` (300) iterations of the full loss (rgb + mask + track + depth + smooth
   + reg), fresh Adam state.

Occlusion-aware tracks (``track_occlusion_every``, default every 10 iterations of both
phases, from iteration 0): the current fit of every frame is rasterised (no grad) and the
track samples its z-buffer hides (a surface nearer than ``track_occlusion_tol`` x the bbox
diagonal over the point's whole 3x3 pixel block, fit/losses.py ``occluded_points``) get
visibility 0 until the next update; the tracker's own visibility is kept in
``loss_fn.track_vis_ref``.  A tracker glues a hidden point to the surface in front of it and
its forward-backward check cannot tell, so such samples would pull the hidden part toward
the occluder.  The best-so-far loss restarts at each update (the track term changed).

Each phase: linear warm-up over ``warmup`` iterations, then cosine decay to
``lr * lr_decay``.  Rotations use ``lr`` (default 1e-2: the paper's 1e-3 moves a 6D
entry about 1e-3 per step and does not reach the pose in a few hundred steps);
translations ``lr * trans_lr_scale * d`` with d the rest mesh's bbox diagonal (unit-free),
non-root translations a further ``child_trans_scale`` (default 0 = fixed bone lengths:
free bone translations make the single-view fit more ambiguous, see RESULTS.md).

One Adam step per iteration covers every frame: frames are processed in batches of
``batch_frames`` whose gradients accumulate (bounded memory, any clip length).  Each
batch also evaluates the two frames before it ("context"), which feed only the
smoothness terms, so every first/second difference is counted exactly once and the
batched loss and gradient equal the one-batch ones (tests/fit).

A step whose loss or gradient is not finite is rejected (parameters restored to the best
so far), the learning rate halved and a warning reported; ``max_rejects`` such steps
stop the fit.  ``time_budget_s`` stops it early with a warning.  The best parameters seen
(lowest total loss of the last phase) are returned.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from ..device import frames_per_batch
from ..errors import InputError
from ..records import Mesh, Motion, Reference, Rig
from .losses import (
    VertexLoss,
    depth_anchor_loss,
    floor_loss,
    hinge_from_rotations,
    mean_camera_depth,
    ray_plane_points,
    reg_from_rotations,
    sideways_drift_loss,
    stance_loss,
    stance_mask,
)
from .objective import evaluate, lr_factor
from .params import RigModel, init_params, motion_from_params, params_from_motion


def frame_batches(n_frames: int, batch: int, overlap: int = 2) -> list:
    """[(start, end, context)]: data frames [start, end), ``context`` frames before start."""
    batch = max(1, int(batch)) if batch > 0 else n_frames
    return [(s, min(n_frames, s + batch), min(overlap, s)) for s in range(0, n_frames, batch)]


def _grads_finite(params) -> bool:
    """Every gradient finite (one host sync for all parameters)."""
    ok = [torch.isfinite(p.grad).all() for p in params if p.grad is not None]
    return bool(torch.stack(ok).all()) if ok else True


def _check_inputs(mesh: Mesh, rig: Rig, reference: Reference):
    try:
        rig.validate(mesh.n_vertices)
    except ValueError as e:
        raise InputError("rig", str(e)) from None
    if not np.isfinite(mesh.vertices).all():
        raise InputError("mesh", "vertex positions contain NaN or infinite values")
    T = int(reference.masks.shape[0])
    if T < 1:
        raise InputError("reference", "no frames")
    return T


@dataclass
class DepthAnchor:
    """The mesh-depth prior: on the posed vertices' mean depth (root None) or on the depth of the
    rest centroid moved by the root joint alone (``depth_anchor_mode = "rigid"``)."""

    weight: float
    world_to_cam: torch.Tensor  # (4, 4)
    rest_z: torch.Tensor  # the rest mesh's mean camera depth
    scale: float  # bbox diagonal
    root: int | None
    centroid: torch.Tensor  # (3,) rest centroid
    free: float = 0.0  # no penalty within this fraction of the diagonal
    subset: torch.Tensor | None = None  # mode "trunk": the vertices no limb chain carries (rest_z is theirs)

    name = "anchor"

    def __call__(self, verts: torch.Tensor, mats: torch.Tensor, context: int) -> torch.Tensor:
        """Summed anchor over the data frames of posed vertices (T', V, 3) and skinning matrices (T', J, 4, 4)."""
        return self.frames(verts[context:], mats[context:]).sum()

    def frames(self, verts: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        """(T',) the anchor of each frame."""
        if self.root is not None:
            pts = (mats[:, self.root, :3, :3] @ self.centroid + mats[:, self.root, :3, 3])[:, None]
        else:
            pts = verts if self.subset is None else verts[:, self.subset]
        return depth_anchor_loss(pts, self.world_to_cam, self.rest_z, self.scale, "none", self.free)


@dataclass
class LateralPrior:
    """The no-sidestep prior: the mesh's centroid, or each joint's part of it, moves in the mesh's mirror plane,
    the plane turning with the root."""

    weight: float
    axis: torch.Tensor  # (3,) rest lateral axis (rig.joints.mirror_plane)
    scale: float  # bbox diagonal
    root: int
    start: torch.Tensor  # the rest pose's centroids ((J, 3) parts or (3,)): frame 0 steps from there
    parts: bool = True  # each joint's skin-weighted centroid (weighted by its share), else the whole mesh's

    name = "lateral"

    def __call__(self, model: RigModel, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        """Mean over all frames of |sideways drift| / scale (whole clip: skinning matrices (T, J, 4, 4)).

        Frame 0 steps from the rest pose: the video starts from the canonical view.
        """
        n = (mats[:, self.root, :3, :3] @ self.axis).detach()
        if not self.parts:
            return sideways_drift_loss(model.centroids(mats), n, self.start, self.scale)
        c, share = model.part_centroids(mats)
        return (sideways_drift_loss(c, n[:, None], self.start, self.scale) * share).sum()


@dataclass
class HingePrior:
    """Each non-root joint turns about one axis over the clip (fit/losses.py off_axis_energy)."""

    weight: float
    parents: np.ndarray

    name = "hinge"

    def __call__(self, model: RigModel, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        return hinge_from_rotations(R, self.parents)


@dataclass
class FootPoints:
    """Each foot's rest point rigidly carried by its joint (rig/articulation.py ``feet``)."""

    joints: torch.Tensor  # (F,)
    rest: torch.Tensor  # (F, 3)

    def __call__(self, mats: torch.Tensor) -> torch.Tensor:
        """(T, F, 3) posed foot points for skinning matrices (T, J, 4, 4)."""
        M = mats[:, self.joints]
        return (M[..., :3, :3] @ self.rest[..., None])[..., 0] + M[..., :3, 3]


@dataclass
class FloorPrior:
    """Feet do not go below the ground plane (the rest pose's lowest point, along +Z)."""

    weight: float
    feet: FootPoints
    ground: float
    scale: float

    name = "floor"

    def __call__(self, model: RigModel, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        return floor_loss(self.feet(mats), self.ground, self.scale)


@dataclass
class StancePrior:
    """Feet in stance (low and slow in the current fit) stay put and lie where their pixel ray meets the ground."""

    weight: float
    feet: FootPoints
    ground: float
    scale: float
    eye: torch.Tensor  # (3,) camera centre
    height: float  # x scale
    speed: float  # x scale per frame
    min_sin: float

    name = "stance"

    def __call__(self, model: RigModel, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        f = self.feet(mats)
        stance = stance_mask(f, self.feet.rest, self.ground, self.height * self.scale, self.speed * self.scale)
        targets, ok = ray_plane_points(f, self.eye, self.ground, self.min_sin)
        return stance_loss(f, stance, targets, ok, self.scale)


def ground_priors(art, cam, gcfg, diag: float, device) -> tuple[list, str]:
    """([FloorPrior, StancePrior] or [], a note): the ground and contact priors where the rig has feet on the rest
    ground (``stage1.ground``)."""
    if not gcfg.enabled:
        return [], "off (stage1.ground.enabled = false)"
    if art is None or not art.feet:
        return [], "off: no leg of the rig ends on the rest ground" if art is not None else "off: no articulation"
    f32 = dict(device=device, dtype=torch.float32)
    feet = FootPoints(torch.as_tensor([j for _, j, _ in art.feet], device=device),
                      torch.as_tensor(np.stack([p for _, _, p in art.feet]), **f32))
    w2c = np.asarray(cam.world_to_cam, np.float64)
    eye = torch.as_tensor(-w2c[:3, :3].T @ w2c[:3, 3], **f32)
    out = []
    if gcfg.floor > 0:
        out.append(FloorPrior(float(gcfg.floor), feet, art.ground, diag))
    if gcfg.stance > 0:
        out.append(StancePrior(float(gcfg.stance), feet, art.ground, diag, eye, float(gcfg.contact_height),
                               float(gcfg.contact_speed), math.sin(math.radians(gcfg.min_grazing_deg))))
    return out, f"{len(art.feet)} feet on the ground z = {art.ground:.4g}"


def upright_ratio(vertices: np.ndarray, lateral: np.ndarray) -> float:
    """Height (along +Z) over front-to-back length (horizontal, in the mirror plane), 1st-99th percentile extents."""
    axes = np.stack([[0.0, 0.0, 1.0], np.cross([0.0, 0.0, 1.0], lateral)], 1)  # up, forward
    lo, hi = np.percentile((np.asarray(vertices, np.float64) - np.mean(vertices, 0)) @ axes, [1, 99], axis=0)
    height, length = hi - lo
    return float(height / max(length, 1e-12))


def single_mirror_plane(vertices: np.ndarray, s1, diag: float):
    """(the lateral axis of the mesh's one upright mirror plane, or None; a note saying why not)."""
    from ..rig.joints import mirror_plane

    axis, err, other = mirror_plane(vertices)
    if err > s1.lateral_mirror_tol * diag:
        return None, f"the mesh has no mirror plane (mirrored vertices {err / diag:.1%} of the diagonal off)"
    if other < s1.lateral_unique_tol * diag:
        return None, "the mesh is mirror-symmetric across more than one upright plane (round?), so sideways is unknown"
    return axis, ""


def _lateral_prior(mesh: Mesh, rig: Rig, model: RigModel, cam, s1, diag: float, axis, why: str):
    """(LateralPrior or None, a note saying why not or how well the camera sees across the mirror plane ``axis``)."""
    if s1.lateral_prior <= 0:
        return None, "its weight is 0"
    if s1.depth_prior == "anchor":
        return None, "depth_prior is anchor"
    if axis is None:
        return None, why
    across = abs(float(np.asarray(cam.world_to_cam)[2, :3] @ axis))
    if across < s1.lateral_min_view:
        return None, (f"the camera looks along the mirror plane (|view . lateral axis| = {across:.2f} < "
                      f"{s1.lateral_min_view:g}), where sideways steps say little about depth")
    upright = upright_ratio(mesh.vertices, axis)
    if s1.depth_prior == "auto" and upright > s1.lateral_max_upright:
        return None, (f"the mesh stands upright (height {upright:.1f}x its front-to-back length > "
                      f"{s1.lateral_max_upright:g}), and upright bipeds sway sideways as they walk")
    # skinning at rest
    rest = torch.eye(4, dtype=model.verts.dtype, device=model.verts.device).expand(rig.n_joints, 4, 4)
    start = model.part_centroids(rest)[0] if s1.lateral_parts else model.centroids(rest)
    prior = LateralPrior(float(s1.lateral_prior), torch.as_tensor(axis, device=start.device, dtype=start.dtype), diag,
                         int(np.nonzero(rig.parents < 0)[0][0]), start, bool(s1.lateral_parts))
    return prior, f"lateral axis {np.round(axis, 3).tolist()}, |view . axis| = {across:.2f}, upright {upright:.2f}"


def _anchor_mode(mode: str, paired: bool) -> str:
    """``stage1.depth_anchor_mode`` resolved: auto is "mean" for a mesh with one mirror plane (paired limbs swing in
    opposite phases about a steady mean depth) and "rigid" otherwise (one chain, e.g. a bending column, moves its
    mean); "trunk" is the mean over the vertices no limb chain carries (see :func:`trunk_vertices`), "mean+trunk"
    both at half the weight each."""
    if mode not in ("auto", "mean", "rigid", "trunk", "mean+trunk"):
        raise InputError("stage1.depth_anchor_mode",
                         f"unknown mode {mode!r}; use auto, mean, rigid, trunk or mean+trunk")
    return mode if mode != "auto" else ("mean" if paired else "rigid")


def trunk_vertices(rig: Rig, limbs: list, min_vertices: int = 3) -> np.ndarray | None:
    """Indices of the vertices whose skin weight is at most half the limb chains' (``limbs``, fit/flip.py), or None
    when there are no limbs or fewer than ``min_vertices`` such vertices.

    The anchor's mean depth over them does not move when a limb swings out of the image plane: the swing of a limb
    toward or away from the camera is what one view cannot see, and the whole mesh's mean depth would tie it to the
    rest pose's (a T-posed arm lowered at the side moves the mean as much as the body stepping back)."""
    if not limbs:
        return None
    joints = np.unique(np.concatenate([np.asarray(c.joints, np.int64) for c in limbs]))
    share = (np.asarray(rig.skin_weight) * np.isin(np.asarray(rig.skin_index), joints)).sum(1)
    idx = np.nonzero(share <= 0.5)[0]
    return idx if len(idx) >= min_vertices else None


def _depth_priors(mode: str, lateral_ok: bool, anchor_on: bool) -> set:
    """Which of {"anchor", "lateral"} stage 1 uses for ``stage1.depth_prior`` = auto | anchor | lateral | both."""
    if mode not in ("auto", "anchor", "lateral", "both"):
        raise InputError("stage1.depth_prior", f"unknown {mode!r}; use auto, anchor, lateral or both")
    lat = {"lateral"} if lateral_ok and mode != "anchor" else set()
    anc = {"anchor"} if anchor_on and (mode in ("anchor", "both") or not lat) else set()
    return lat | anc


def objective_terms(loss_fn, s1, priors, clip_priors, bounded: bool) -> list:
    """The stage-1 objective as it runs, one (term, weight) per line, data terms first, then the priors:

    E = w_track E_track + w_mask E_mask + w_rgb E_rgb + w_depth E_depth + w_cover E_cover  (data, fit/losses.py)
      + w_smooth1 E_smooth1 + w_smooth2 E_smooth2 + w_reg E_reg                            (motion regularity)
      + w_anchor E_anchor | w_lateral E_lateral                                             (depth from one view)
      + w_floor E_floor + w_stance E_stance                                                 (ground and contact)
      + w_hinge E_hinge + w_gait E_gait + w_abduction E_abduction       (paired limbs, fit/gait.py, fit/abduction.py)
      + w_medial E_medial                                           (limb bones on the masks' skeleton, fit/medial.py)
    subject to the articulation model (bounded joint angles, fit/params.py: a reparametrisation, weight "hard").
    """
    w = s1.weights
    out = [("track", w.track)] if getattr(loss_fn, "use_track", False) else []
    names = loss_fn.image_term_names() if hasattr(loss_fn, "image_term_names") else []
    out += [(n, getattr(w, n)) for n in names]
    out += [(n, getattr(w, n)) for n in ("smooth1", "smooth2", "reg") if getattr(w, n) > 0]
    out += [(p.name, p.weight) for p in list(priors) + list(clip_priors)]
    if bounded:
        out.append(("articulation", "hard"))
    return out


def articulation_of(rig: Rig, mesh: Mesh, s1, lateral):
    """The rig's articulation model (rig/articulation.py) over ``mesh`` with the mirror-plane normal ``lateral``
    (None: no mirror plane), or None when ``stage1.articulation`` is off."""
    if not s1.articulation.enabled and not s1.ground.enabled:
        return None
    from ..rig.articulation import classify

    art = classify(rig, mesh.vertices, lateral, s1.articulation)
    if not s1.articulation.enabled:  # the ground still needs the feet; every joint keeps its free rotation
        art.limits[:] = np.inf
        art.kinds = ["root" if p < 0 else "free" for p in rig.parents]
        art.note += " (joints free: stage1.articulation.enabled = false)"
    return art


@dataclass
class Objective:
    """The stage-1 objective's constants (rig model, loss, batches, regulariser, priors): ``obj(params, backward,
    render_terms)`` is :func:`evaluate`; :meth:`frame_energies` its per-frame part for any set of poses."""

    model: RigModel
    loss_fn: object
    parents: np.ndarray
    theta_hat: float
    w_reg: float
    batches: list
    n_frames: int
    priors: list
    clip_priors: list
    ctx: object = None

    def __call__(self, params, backward: bool, render_terms: bool = True):
        return evaluate(self.model, params, self.loss_fn, self.parents, self.theta_hat, self.w_reg, self.batches,
                        self.n_frames, backward, self.ctx, render_terms, self.priors, self.clip_priors)

    def frame_energies(self, R: torch.Tensor, t: torch.Tensor, frames: torch.Tensor, chunk: int,
                       render_terms: bool = True, occlusion_tol: float | None = None) -> torch.Tensor:
        """(N,) each pose's share of the objective's per-frame part (data terms, joint-angle regulariser, per-frame
        priors: summed over a clip's frames they are those terms' total) for rotations (N, J, 3, 3), translations
        (N, J, 3) of reference frames ``frames`` (N,), ``chunk`` poses per forward, no grad."""
        out = []
        with torch.no_grad():
            for a in range(0, int(R.shape[0]), max(1, int(chunk))):
                if self.ctx is not None and hasattr(self.ctx, "check_cancel"):
                    self.ctx.check_cancel()
                Rb, tb, fb = R[a:a + chunk], t[a:a + chunk], frames[a:a + chunk]
                M = self.model.skinning(Rb, tb)
                verts = self.model.vertices(Rb, tb, M)
                e = self.loss_fn.frame_energy(verts, fb, occlusion_tol, render_terms)
                if self.w_reg > 0:
                    e = e + self.w_reg * reg_from_rotations(Rb, self.theta_hat, self.parents, reduction="none")
                for prior in self.priors:
                    if hasattr(prior, "frames"):
                        e = e + prior.weight * prior.frames(verts, M)
                out.append(e)
        return torch.cat(out) / self.n_frames


def _prepare_priors(mesh: Mesh, rig: Rig, reference: Reference, s1, model: RigModel, diag: float, mirror,
                    art, limbs: list, device, warnings: list) -> tuple[list, list, dict]:
    """(per-batch priors, clip priors, notes for the report) of the objective: the depth prior (anchor and/or
    no-sidestep, ``stage1.depth_prior``), the hinge prior, the ground priors and the paired-limb (gait) prior over
    the rig's ``limbs``; ``mirror``: (axis or None, note)."""
    mirror_axis, mirror_note = mirror
    lateral, lateral_note = _lateral_prior(mesh, rig, model, reference.camera, s1, diag, mirror_axis, mirror_note)
    use = _depth_priors(s1.depth_prior, lateral is not None, float(s1.depth_anchor) > 0)
    if s1.depth_prior in ("lateral", "both") and lateral is None and s1.lateral_prior > 0:
        warnings.append(f"stage 1: {lateral_note}, so the no-sidestep prior is off"
                        + (" and the depth anchor holds the depth instead" if "anchor" in use else ""))
    priors, anchor_mode = [], None
    if "anchor" in use:
        w2c = torch.as_tensor(reference.camera.world_to_cam, device=device, dtype=torch.float32)
        rest_v = torch.as_tensor(mesh.vertices, device=device, dtype=torch.float32)
        rest_z = mean_camera_depth(rest_v, w2c)
        anchor_mode = _anchor_mode(s1.depth_anchor_mode, mirror_axis is not None)
        root_j = int(np.nonzero(rig.parents < 0)[0][0]) if anchor_mode == "rigid" else None
        subset, weight = None, float(s1.depth_anchor)
        if anchor_mode in ("trunk", "mean+trunk"):
            trunk = trunk_vertices(rig, limbs if limbs else _limbs(rig, mesh, s1, art, mirror_axis))
            sub = None if trunk is None else torch.as_tensor(trunk, device=device, dtype=torch.long)
            if sub is None:
                anchor_mode = "mean (trunk: no limbs)"
            elif anchor_mode == "trunk":
                subset, rest_z = sub, mean_camera_depth(rest_v[sub], w2c)
            else:  # the mean anchor at half the weight, and the trunk's beside it
                weight *= 0.5
                extra = DepthAnchor(weight, w2c, mean_camera_depth(rest_v[sub], w2c), diag, None, rest_v.mean(0),
                                    float(s1.depth_anchor_free), sub)
                extra.name = "anchor_trunk"
                priors.append(extra)
        priors.insert(0, DepthAnchor(weight, w2c, rest_z, diag, root_j, rest_v.mean(0), float(s1.depth_anchor_free),
                                     subset))
    clip_priors = [HingePrior(float(s1.weights.hinge), rig.parents)] if s1.weights.hinge > 0 else []
    if "lateral" in use:
        clip_priors.append(lateral)
    ground, ground_note = ground_priors(art, reference.camera, s1.ground, diag, device)
    clip_priors += ground
    from .gait import gait_prior  # paired limbs (fit/gait.py, ``stage1.gait``): off by itself without pairs or period

    gait, gait_note = gait_prior(rig, mesh, reference, limbs, mirror_axis, s1.gait, diag, device)
    if gait is not None:
        clip_priors.append(gait)
    from .abduction import abduction_prior  # a blind limb follows its twin's lift (fit/abduction.py)

    abduction, abduction_note = abduction_prior(rig, mesh, reference, model, limbs, mirror_axis, s1.abduction, diag,
                                                device)
    if abduction is not None:
        clip_priors.append(abduction)
    notes = {"depth_prior": sorted(use) if use else ["none"], "depth_prior_note": lateral_note,
             "depth_anchor_mode": anchor_mode, "ground_note": ground_note, "gait": gait_note,
             "abduction": abduction_note}
    return priors, clip_priors, notes


def _limbs(rig: Rig, mesh: Mesh, s1, art, mirror_axis) -> list:
    """The rig's limb chains (fit/flip.py), from the articulation model (its geometry where that is off)."""
    from .flip import limb_chains

    if art is None:
        from ..rig.articulation import classify

        art = classify(rig, mesh.vertices, mirror_axis, s1.articulation)
    return limb_chains(art, rig.parents)


def flip_chains(s1, limbs: list, mirror_axis, loss_fn) -> tuple[list, str]:
    """(the limb chains the depth-flip search tries, a note): none when ``stage1.flip`` is off, the loss has no
    per-frame energy (an oracle) or the rig has no limbs."""
    if not s1.flip.enabled:
        return [], "off (stage1.flip.enabled = false)"
    if not hasattr(loss_fn, "frame_energy"):
        return [], "off: the loss has no per-frame energy"
    if not limbs:
        return [], "off: the rig has no limbs" + ("" if mirror_axis is not None else " (no mirror plane)")
    return limbs, f"{len(limbs)} limb chains, at {', '.join(f'{a:g}' for a in s1.flip.at)} of the rendered phase"


class _Phases:
    """fit_motion's optimisation: Adam phases over every frame, the occlusion updates of the track term, periodic
    checkpoints, the non-finite step guard and the depth-flip searches (fit/flip.py)."""

    def __init__(self, obj: Objective, params, s1, diag: float, rig: Rig, device, t_start: float, n_pre: int,
                 resume=None, chains=(), eye=None, warnings=None):
        self.obj, self.params, self.s1, self.diag, self.names = obj, params, s1, diag, list(rig.names)
        self.resume, self.t_start, self.n_pre = resume, t_start, n_pre
        self.n_all = n_pre + max(0, int(s1.iterations))
        self.chains, self.eye = list(chains), eye
        self.warnings = warnings if warnings is not None else []
        self.curve: list = []
        self.state = {"rejects": 0, "lr_scale": 1.0, "stop": False}
        # wall seconds of each part of the phases (the report's phase_seconds; a part's host syncs bound it)
        self.seconds = {"pre": 0.0, "main": 0.0, "flip": 0.0, "visibility": 0.0}
        if self.chains:
            self.state["flip"] = []
        loss_fn = obj.loss_fn
        self.occ_every = (int(s1.track_occlusion_every)
                          if loss_fn.use_track and hasattr(loss_fn, "update_track_visibility") else 0)
        root = torch.as_tensor(rig.parents < 0, device=device)
        self.child_scale = torch.where(root, 1.0, float(s1.child_trans_scale)).to(params.trans.dtype)[None, :, None]

    def update_occlusion(self) -> float:
        frac, params, t0 = 0.0, self.params, time.perf_counter()
        with torch.no_grad():
            for s, e, _ in self.obj.batches:
                verts = self.obj.model.vertices(params.rotations(slice(s, e)), params.translations(slice(s, e)))
                frac = self.obj.loss_fn.update_track_visibility(verts, float(self.s1.track_occlusion_tol), start=s)
        self.seconds["visibility"] += time.perf_counter() - t0
        return frac

    def _optimizer(self):
        s1, params = self.s1, self.params
        lr = float(s1.lr)
        tlr = lr * s1.trans_lr_scale * self.diag
        groups = [{"params": [params.rot6d], "base": lr}, {"params": [params.trans], "base": tlr}]
        if params.bounded is not None:  # an Adam step turns a 6D rotation about twice as far as an angle
            groups.append({"params": [params.bounded.u], "base": lr * s1.articulation.lr_scale})
        return torch.optim.Adam(groups, lr=lr, betas=(0.9, 0.99))

    def flip_iterations(self, n_it: int) -> set:
        """The iterations of a rendered phase of ``n_it`` at which the depth-flip search runs."""
        if not self.chains or n_it <= 0:
            return set()
        return {min(n_it - 1, int(round(float(a) * n_it))) for a in self.s1.flip.at}

    def pre_flip_iterations(self, n_it: int) -> set:
        """The iterations of a tracks-only phase of ``n_it`` at which the search runs: its first where ``flip.at``
        holds 0 (the pre-fit settles each limb on one side, after which a rigid flip rarely beats it)."""
        if not self.chains or n_it <= 0 or not any(float(a) <= 0 for a in self.s1.flip.at):
            return set()
        return {0}

    def run(self, n_it: int, offset: int, render_terms: bool, start: int = 0, restored=None):
        """One phase of ``n_it`` iterations (from ``start``, with ``restored`` Adam state and best-so-far): the
        (total, terms, iteration) of the parameters it leaves, the best seen."""
        s1, params, state, resume = self.s1, self.params, self.state, self.resume
        opt = self._optimizer()
        best = (math.inf, params.state(), offset - 1, {})
        if restored is not None:
            opt.load_state_dict(restored["adam"])
            best = restored["best"]
        flips = self.flip_iterations(n_it) if render_terms else self.pre_flip_iterations(n_it)
        t_phase = time.perf_counter()
        for i in range(start, n_it):
            it = offset + i
            if resume is not None and render_terms and resume.due(i, start, self.occ_every):
                resume.save(i=i, params=params.state(), adam=opt.state_dict(), best=best, curve=self.curve,
                            state=state, warnings=self.warnings)
            if s1.time_budget_s > 0 and time.perf_counter() - self.t_start > s1.time_budget_s:
                self.warnings.append(f"stage 1 stopped at iteration {it}/{self.n_all}: time budget of "
                                     f"{s1.time_budget_s:g} s spent")
                state["stop"] = True
                break
            f = lr_factor(i, n_it, s1.warmup, s1.lr_decay) * state["lr_scale"]
            for g in opt.param_groups:
                g["lr"] = g["base"] * f
            if i in flips:
                t0 = time.perf_counter()
                if self.flip_search(it, opt, render_terms):
                    best = (math.inf,) + best[1:]  # the parameters jumped: compare only from here on
                self.seconds["flip"] += time.perf_counter() - t0
            if self.occ_every > 0 and i % self.occ_every == 0:
                self.update_occlusion()
                best = (math.inf,) + best[1:]  # the track loss changed: compare only from here on
            best, stopped = self._step(opt, best, it, render_terms)
            if stopped:
                break
        # the parameters after the last step have not been evaluated yet
        final = self.obj(params, False, render_terms)
        self.seconds["main" if render_terms else "pre"] += time.perf_counter() - t_phase
        if not (math.isfinite(final[0]) and final[0] <= best[0]) and math.isfinite(best[0]):
            params.load_state(best[1])
            return best[0], best[3], best[2]
        return final[0], final[1], offset + n_it

    def _step(self, opt, best: tuple, it: int, render_terms: bool) -> tuple:
        """One Adam step over every frame (or a rejected one): (the best-so-far after it, whether the fit stops)."""
        params, state, s1 = self.params, self.state, self.s1
        opt.zero_grad(set_to_none=True)
        total, terms = self.obj(params, True, render_terms)
        if params.trans.grad is not None:
            params.trans.grad.mul_(self.child_scale)
        if math.isfinite(total) and _grads_finite(params.parameters()):
            if total < best[0]:
                best = (total, params.state(), it, terms)
            opt.step()
        else:
            state["rejects"] += 1
            state["lr_scale"] *= 0.5
            self.warnings.append(f"stage 1 iteration {it}: non-finite loss or gradient, step rejected, lr halved")
            opt.zero_grad(set_to_none=True)
            params.load_state(best[1])  # back to the last good parameters
            if state["rejects"] >= s1.max_rejects:
                self.warnings.append(f"stage 1 stopped after {state['rejects']} rejected steps")
                state["stop"] = True
                return best, True
        self.curve.append(total if math.isfinite(total) else None)
        ctx = self.obj.ctx
        if ctx is not None:
            ctx.progress("stage1", it + 1, self.n_all, loss=total if math.isfinite(total) else None,
                         message="tracks pre-fit" if not render_terms and self.n_pre else "",
                         losses={k: float(v) for k, v in terms.items()})
        return best, False

    def flip_search(self, it: int, opt, render_terms: bool) -> bool:
        """The depth-flip search at iteration ``it`` (fit/flip.py): the proposed flips of every chain applied at
        once and kept if the full objective is lower (Adam's first moments of the flipped entries cleared); the run
        is recorded in ``state["flip"]``.  True when flips were kept."""
        from . import flip as F

        params, obj, fc = self.params, self.obj, self.s1.flip
        hyp = F.build_hypotheses(params, obj.model, self.chains, self.eye, math.radians(fc.min_out_deg))
        run = {"iteration": int(it), "tried": [self.names[c.root] for c in hyp.chains], "flipped": {},
               "energy_before": None, "energy_after": None, "kept": False}
        self.state["flip"].append(run)
        if not hyp.chains:
            return False
        T, tol = params.n_frames, float(self.s1.track_occlusion_tol) if self.occ_every > 0 else None
        d6, u = hyp.d6.flatten(0, 1), None if hyp.u is None else hyp.u.flatten(0, 1)
        with torch.no_grad():
            R = params.rotations_of(d6, u)
            t = params.translations().detach().repeat(hyp.n, 1, 1)
            cam = obj.loss_fn.cam
            chunk = frames_per_batch(self.s1.batch_frames, int(R.shape[0]), R.device, cam.width * cam.height)
            frames = torch.arange(T, device=R.device).repeat(hyp.n)
            energy = obj.frame_energies(R, t, frames, chunk, render_terms, tol).reshape(hyp.n, T)
            mats = obj.model.skinning(R, t).reshape((hyp.n, T) + R.shape[1:-2] + (4, 4))
            pair = F.chain_pair_costs(obj.model, mats, hyp.chains, float(self.s1.weights.smooth1), T, self.diag)
        labels, _ = F.best_labels(energy.double().cpu().numpy(), pair.double().cpu().numpy(), float(fc.margin))
        picked = [(c, lab) for c, lab in enumerate(labels) if lab.any()]
        run["flipped"] = {self.names[hyp.chains[c].root]: int(lab.sum()) for c, lab in picked}
        if not picked:
            return False
        return self._apply_flips(hyp, picked, opt, render_terms, run)

    def _apply_flips(self, hyp, picked: list, opt, render_terms: bool, run: dict) -> bool:
        """Apply the picked (chain, frame labels) flips; keep them only if the full objective (its track term with
        the visibility each pose's z-buffer gives) is lower."""
        params, loss_fn = self.params, self.obj.loss_fn
        vis = None
        if self.occ_every > 0:
            vis = (loss_fn.track_vis, loss_fn.track_vis.clone(), loss_fn.track_occluded_fraction)
            self.update_occlusion()
        before = self.obj(params, False, render_terms)[0]
        saved = params.state()
        masks = []
        with torch.no_grad():
            for c, lab in picked:
                p, col = hyp.slots[c]
                m = torch.as_tensor(lab, device=p.device)
                p[m, col] = hyp.values[c][m].to(p.dtype)
                masks.append((p, col, m))
        if self.occ_every > 0:
            self.update_occlusion()
        after = self.obj(params, False, render_terms)[0]
        run.update(energy_before=float(before), energy_after=float(after), kept=bool(after < before))
        if not run["kept"]:
            params.load_state(saved)
            if vis is not None:  # the visibility as it was (the same object where it was the tracker's own)
                loss_fn.track_vis = vis[0] if vis[0] is loss_fn.track_vis_ref else vis[1]
                loss_fn.track_occluded_fraction = vis[2]
            return False
        for p, col, m in masks:  # momentum of the old pose would pull the flipped joints back
            st = opt.state.get(p, {})
            if "exp_avg" in st:
                st["exp_avg"][m, col] = 0.0
        return True


def _finish_report(phases: _Phases, obj: Objective, params, art, notes: dict, flip_note: str, final: tuple,
                   device, seconds: float, saved, phase_seconds: dict | None = None) -> dict:
    """The stage-1 report (see :func:`fit_motion`)."""
    final_total, final_terms, best_it = final
    iterations = len(phases.curve)
    flip_runs = phases.state.get("flip", [])
    report = {
        "iterations": iterations,
        "seconds": seconds,
        "seconds_per_iteration": seconds / max(1, iterations + 1),
        "device": str(device),
        "n_frames": obj.n_frames,
        "batches": len(obj.batches),
        "loss": float(final_total),
        "final": {k: float(v) for k, v in final_terms.items()},
        "loss_curve": phases.curve,
        "best_iteration": int(best_it),
        "pre_iterations": phases.n_pre,
        "rejected_steps": phases.state["rejects"],
        # main and pre include their flip and visibility seconds; setup = before the phases (loss, priors, body
        # init); summed over the starts (two where a body init was kept)
        "phase_seconds": phase_seconds,
        "track_occluded_fraction": float(getattr(obj.loss_fn, "track_occluded_fraction", 0.0)),
        **notes,
        "articulation": art.counts() if art is not None else None,
        "articulation_note": art.note if art is not None else "off (stage1.articulation.enabled = false)",
        "flip": {"enabled": bool(phases.chains), "note": flip_note,
                 "chains": [phases.names[c.root] for c in phases.chains], "runs": flip_runs,
                 "flips_kept": sum(len(r["flipped"]) for r in flip_runs if r["kept"])},
        "objective": objective_terms(obj.loss_fn, phases.s1, obj.priors, obj.clip_priors, params.bounded is not None),
        "warnings": phases.warnings,
    }
    if saved is not None:
        report["resumed_from"] = int(saved["i"]) + phases.n_pre
    return report


def _run_phases(phases: _Phases, params, n_pre: int, n_main: int, saved) -> tuple:
    """Run the tracks-only and the rendered phase (or continue a saved run's rendered phase); the last phase's
    (total, terms, best iteration)."""
    final = (math.nan, {}, -1)
    if saved is not None:  # continue the rendered phase where a killed run last saved it
        params.load_state(saved["params"])
        phases.curve[:], phases.warnings[:] = saved["curve"], saved["warnings"]
        phases.state.update(saved["state"])
        return phases.run(n_main, n_pre, True, saved["i"], saved)
    if n_pre:
        final = phases.run(n_pre, 0, False)
    if not phases.state["stop"] or not n_pre:
        final = phases.run(n_main, n_pre, True)
    return final


def fit_motion(mesh: Mesh, rig: Rig, reference: Reference, cfg=None, ctx=None, init: Motion | None = None,
               loss_fn: VertexLoss | None = None, resume=None):
    """Fit a records.Motion driving ``rig`` so the skinned ``mesh`` matches ``reference`` in its camera.

    Returns (motion, report) with report keys: iterations, seconds, seconds_per_iteration,
    device, final (unweighted terms of the returned motion), loss (its total), loss_curve,
    best_iteration, batches, flip (the depth-flip search: chains, and per run the chains tried, the
    flips kept and the objective before and after), warnings (and resumed_from when ``resume`` restored a run).
    ``resume``: a checkpoint.Stage1Progress; the rendered phase saves its full state there every
    ``resume.every`` iterations and a later call with the same inputs continues from the last one.
    """
    from ..config import Config
    from ..device import resolve_device

    cfg = cfg if cfg is not None else Config()
    s1 = cfg.stage1
    T = _check_inputs(mesh, rig, reference)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    t_start = time.perf_counter()
    warnings: list = []
    if loss_fn is None:
        loss_fn = VertexLoss(mesh, reference, reference.camera, cfg, device=device)
    warnings += list(loss_fn.warnings)
    model = RigModel(rig, mesh.vertices, device)
    diag = max(mesh.diagonal(), 1e-9)
    mirror_axis, mirror_note = single_mirror_plane(mesh.vertices, s1, diag)
    art = articulation_of(rig, mesh, s1, mirror_axis)
    cam = reference.camera
    batches = frame_batches(T, frames_per_batch(s1.batch_frames, T, device, cam.width * cam.height))
    saved = resume.load() if resume is not None else None
    body = {"kept": False,
            "note": "off (stage1.body_init.enabled = false)" if init is None else "off: an initial motion given"}
    # the root follows the frames' 2D motion first (fit/body_init.py); a resumed fit continues from its checkpoint
    if init is None and s1.body_init.enabled and saved is None:
        from .body_init import body_init

        init, body = body_init(model, rig, mesh, reference, loss_fn, cfg, batches, device, ctx, mirror_axis)
    # the limb chains (the articulation model's, its geometry where it is off) serve the gait prior and the flips
    limbs = _limbs(rig, mesh, s1, art, mirror_axis) \
        if s1.flip.enabled or s1.gait.enabled or s1.medial.enabled or s1.abduction.enabled else []
    priors, clip_priors, notes = _prepare_priors(mesh, rig, reference, s1, model, diag, (mirror_axis, mirror_note),
                                                 art, limbs, device, warnings)
    from .medial import medial_prior  # limb bones on the masks' medial axis (fit/medial.py, ``stage1.medial``)

    medial, notes["medial"] = medial_prior(rig, mesh, loss_fn, art, limbs, s1.medial, device)
    priors += [medial] if medial is not None else []
    obj = Objective(model, loss_fn, rig.parents, math.radians(s1.theta_hat_deg), float(s1.weights.reg), batches, T,
                    priors, clip_priors, ctx)
    chains, flip_note = flip_chains(s1, limbs, mirror_axis, loss_fn)
    w2c = np.asarray(cam.world_to_cam, np.float64)
    eye = torch.as_tensor(-w2c[:3, :3].T @ w2c[:3, 3], device=device, dtype=torch.float32)
    # phase 1 (cheap, no rendering): tracks + smoothness + reg, only when the main loss renders
    n_pre = max(0, int(s1.pre_iterations)) if (loss_fn.use_track and loss_fn.needs_render) else 0
    n_main = max(0, int(s1.iterations))
    # a kept body init is one hypothesis: the fit also runs from the rest pose and the lower final loss wins
    starts = [init, None] if body["kept"] and s1.body_init.two_starts else [init]
    runs, setup_seconds = [], time.perf_counter() - t_start
    for start in starts:
        params = (params_from_motion(start, device, rig=rig, n_frames=T, articulation=art) if start is not None
                  else init_params(T, rig.n_joints, device, articulation=art))
        phases = _Phases(obj, params, s1, diag, rig, device, t_start, n_pre, resume, chains, eye, list(warnings))
        runs.append((params, phases, _run_phases(phases, params, n_pre, n_main, saved)))
    params, phases, final = min(runs, key=lambda r: r[2][0] if math.isfinite(r[2][0]) else math.inf)
    if len(runs) == 2:
        body.update(start_losses={"body_init": float(runs[0][2][0]), "rest": float(runs[1][2][0])},
                    kept=params is runs[0][0])
        body["note"] += "; the fit from it ends lower than from the rest pose" if body["kept"] else \
            "; the fit from the rest pose ends lower: kept that"
    motion = motion_from_params(params, reference.frames.fps or cfg.fps or 24.0, names=rig.names)
    report = _finish_report(phases, obj, params, art, dict(notes, body_init=body), flip_note, final, device,
                            time.perf_counter() - t_start, saved,
                            {k: sum(r[1].seconds[k] for r in runs) for k in phases.seconds} | {"setup": setup_seconds})
    if medial is not None:  # the share of bone samples the term counts in the returned motion (fit/medial.py)
        report["medial"]["final"] = medial.counted_fraction(obj.model, params)
    return motion, report


def fit_job(ctx, mesh, rig, reference, cfg=None, init=None):
    """Job-function form (``Job(fit_job, mesh, rig, reference, cfg).start()``)."""
    return fit_motion(mesh, rig, reference, cfg, ctx=ctx, init=init)
