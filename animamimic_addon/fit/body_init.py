"""Whole-body motion initialisation: the root follows the frames' 2D motion before stage 1 starts.

A fit that starts at the rest pose does not find a large whole-body rotation (a rearing jump pitching the body up,
a turn): the per-joint gradients bend the limbs instead.  So, coarse to fine, the root is set first:

1. Per frame a 2D similarity (rotation ``angle``, ``scale``, ``shift``: ``x' = scale R(angle) x + shift`` in pixels)
   from the rest pose to the frame: from the tracks where at least ``min_tracks`` are visible (weighted
   Umeyama / Procrustes of the rest pose's projected track points onto the frame's, :func:`similarity_2d`,
   reweighted so that swinging limbs count less), else from the mask's moments against the rendered rest
   mesh's (:func:`mask_moments`: centroid, principal axis, area; the axis only where the silhouette is not near
   round).  The video starts from the canonical view, but frame 0 need not be the rest pose, so everything is
   relative to the rest pose in the reference camera, not to frame 0.  A frame with a tiny or empty mask and too
   few tracks keeps its neighbour's estimate; angles are unwrapped over time (2 pi for tracks, pi for mask axes).
2. :func:`root_transforms` turns each similarity into a rigid world motion: the rotation about the viewing ray
   through the rest centroid, the centroid moved to the pixel the similarity sends it to, at the depth its scale
   change gives under the pinhole camera (depth / scale).  :func:`root_motion` writes it on the root joint(s).
2b. Turns out of the image plane (:func:`orientation_search`, ``orientations``): a fall on the side, a rear seen
   from the front or a turn toward the camera shows in a silhouette as a narrower shape, not as a rotation.  Per
   frame the whole body is also tried rolled, pitched or yawed (:func:`orientation_hypotheses`, about the rest
   pose's forward, lateral and up axes, :func:`body_axes`), each scored by the data terms; a path over frames with
   a cost for switching keeps them where it lowers the clip's energy by more than ``min_orientation_gain``.
3. A coarse fit (:func:`coarse_fit`): ``iterations`` steps of the stage-1 data + smoothness loss (mask, tracks,
   rgb) on the body's rigid motion alone (:class:`RigidBody`: one per frame, shared by every root joint), every
   other joint at rest.

It runs only where the body turns in the image (:func:`turn_deg` of the 2D estimate, its most-turned quarter of
frames, at least ``min_turn_deg``) or out of it (step 2b).  A walk or a slither turns the 2D similarity a few
degrees through its limbs and its bending, not through the body, and there a root set from it starts the fit
somewhere worse than the rest pose (the ablation in benchmarks/RESULTS.md); the per-joint fit from rest finds a
small root motion by itself.  The result starts the fit only where its energy (the same loss) is lower than the rest
pose's (:func:`body_init`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .. import kinematics as kin
from ..records import Motion
from .params import restore, snapshot


@dataclass
class MaskMoments:
    """Per frame: mask area (pixels), centroid (x, y), principal-axis angle (radians, image x toward y, in
    (-pi/2, pi/2]) and the square roots of the second-moment eigenvalues (major, minor)."""

    area: torch.Tensor  # (T,)
    centroid: torch.Tensor  # (T, 2)
    angle: torch.Tensor  # (T,)
    axes: torch.Tensor  # (T, 2)

    @property
    def ratio(self) -> torch.Tensor:
        """Major over minor axis (1 for a round silhouette)."""
        return self.axes[:, 0] / self.axes[:, 1].clamp_min(1e-9)


def mask_moments(masks: torch.Tensor) -> MaskMoments:
    """Moments of soft masks (T, H, W) in [0, 1]; pixel centres at integer + 0.5 (the camera convention)."""
    m = masks.to(torch.float64) if masks.device.type == "cpu" else masks.float()
    T, H, W = m.shape
    ys = torch.arange(H, device=m.device, dtype=m.dtype) + 0.5
    xs = torch.arange(W, device=m.device, dtype=m.dtype) + 0.5
    area = m.sum((1, 2))
    a = area.clamp_min(1e-9)
    row, col = m.sum(2), m.sum(1)  # (T, H), (T, W)
    cx, cy = (col * xs).sum(1) / a, (row * ys).sum(1) / a
    dx, dy = xs[None] - cx[:, None], ys[None] - cy[:, None]
    mxx = (col * dx ** 2).sum(1) / a
    myy = (row * dy ** 2).sum(1) / a
    mxy = torch.einsum("thw,th,tw->t", m, dy, dx) / a
    angle = 0.5 * torch.atan2(2 * mxy, mxx - myy)
    half = 0.5 * (mxx + myy)
    root = torch.sqrt(((mxx - myy) * 0.5) ** 2 + mxy ** 2)
    axes = torch.stack([(half + root).clamp_min(0).sqrt(), (half - root).clamp_min(0).sqrt()], 1)
    f = masks.dtype if masks.is_floating_point() else torch.float32
    return MaskMoments(area.to(f), torch.stack([cx, cy], 1).to(f), angle.to(f), axes.to(f))


def clip_moments(masks: np.ndarray, cam, device, chunk: int = 64) -> MaskMoments:
    """:func:`mask_moments` of a clip's masks (T, H, W) in ``cam``'s pixels (resized to its size if they differ, as
    the tracks are in its pixels), ``chunk`` frames at a time on ``device`` (bounded memory on long clips)."""
    parts = []
    for a in range(0, len(masks), chunk):
        m = torch.as_tensor(np.nan_to_num(np.asarray(masks[a:a + chunk], np.float32)), device=device).clamp(0, 1)
        if tuple(m.shape[1:]) != (cam.height, cam.width):
            m = torch.nn.functional.interpolate(m[:, None], size=(cam.height, cam.width), mode="bilinear",
                                                align_corners=False)[:, 0]
        parts.append(mask_moments(m))
    return MaskMoments(*(torch.cat([getattr(p, k) for p in parts]) for k in ("area", "centroid", "angle", "axes")))


def similarity_2d(src: torch.Tensor, dst: torch.Tensor, w: torch.Tensor, eps: float = 1e-12):
    """Weighted least-squares 2D similarity per frame (Umeyama): ``dst[t] ~ scale[t] R(angle[t]) src + shift[t]``.

    src (N, 2) or (T, N, 2), dst (T, N, 2), weights w (T, N) >= 0.  Returns angle (T,) in (-pi, pi], scale (T,),
    shift (T, 2).  A frame with no weight gets the identity.
    """
    src = src.expand_as(dst) if src.dim() == 2 else src
    ws = w.sum(1, keepdim=True)  # (T, 1)
    wn = w / ws.clamp_min(eps)
    ms, md = (wn[..., None] * src).sum(1), (wn[..., None] * dst).sum(1)  # (T, 2)
    a, b = src - ms[:, None], dst - md[:, None]
    # sum w (a . b) and sum w (a x b): the rotation angle's cosine and sine parts
    c = (wn * (a * b).sum(-1)).sum(1)
    s = (wn * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0])).sum(1)
    var = (wn * (a ** 2).sum(-1)).sum(1)
    angle = torch.atan2(s, c)
    scale = torch.sqrt(c ** 2 + s ** 2) / var.clamp_min(eps)
    ok = (ws[:, 0] > eps) & (var > eps)
    angle = torch.where(ok, angle, torch.zeros_like(angle))
    scale = torch.where(ok, scale, torch.ones_like(scale))
    cos, sin = torch.cos(angle), torch.sin(angle)
    rot_ms = torch.stack([cos * ms[:, 0] - sin * ms[:, 1], sin * ms[:, 0] + cos * ms[:, 1]], 1)
    shift = torch.where(ok[:, None], md - scale[:, None] * rot_ms, md - ms)
    return angle, scale, shift


def apply_similarity(angle, scale, shift, pts):
    """``scale R(angle) pts + shift`` for per-frame parameters (T,) and points (T, N, 2) or (N, 2)."""
    cos, sin = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    x, y = pts[..., 0], pts[..., 1]
    out = torch.stack([cos * x - sin * y, sin * x + cos * y], -1)
    return scale[:, None, None] * out + shift[:, None]


def robust_similarity(src, dst, w, passes: int = 3):
    """:func:`similarity_2d` reweighted ``passes`` times (Cauchy weights at the median residual), so that the points
    moving with the body dominate the ones on swinging limbs."""
    angle, scale, shift = similarity_2d(src, dst, w)
    for _ in range(passes):
        r = (apply_similarity(angle, scale, shift, src) - dst).norm(dim=-1)  # (T, N)
        big = torch.where(w > 0, r, torch.full_like(r, float("nan")))
        med = torch.nanmedian(big, dim=1).values.nan_to_num(1.0).clamp_min(1e-3)
        angle, scale, shift = similarity_2d(src, dst, w / (1 + (r / med[:, None]) ** 2))
    return angle, scale, shift


def wrap(a, period: float):
    """``a`` wrapped into (-period / 2, period / 2]."""
    return a - period * np.ceil(a / period - 0.5)


def frame_similarities(angle_t, scale_t, shift_t, use_tracks, mom, rest_mom, valid_mask, axis_ok):
    """(angle, scale, shift, source) per frame, numpy, from the tracks' similarities where ``use_tracks`` and the
    mask moments elsewhere; angles unwrapped over time, invalid frames filled from the nearest valid one.

    ``source``: "tracks", "mask" (axis rotation), "mask-round" (no rotation: a near-round silhouette) or "filled".
    """
    T = len(use_tracks)
    angle, scale, shift = np.zeros(T), np.ones(T), np.zeros((T, 2))
    source = ["filled"] * T
    prev = 0.0
    c0 = rest_mom["centroid"]
    for t in range(T):
        if use_tracks[t]:
            a = prev + wrap(angle_t[t] - prev, 2 * math.pi)
            angle[t], scale[t], shift[t], source[t] = a, scale_t[t], shift_t[t], "tracks"
        elif valid_mask[t]:
            if axis_ok[t]:
                a = prev + wrap(wrap(mom["angle"][t] - rest_mom["angle"], math.pi) - prev, math.pi)
                source[t] = "mask"
            else:
                a, source[t] = prev, "mask-round"
            s = math.sqrt(mom["area"][t] / max(rest_mom["area"], 1e-9))
            cos, sin = math.cos(a), math.sin(a)
            angle[t], scale[t] = a, s
            shift[t] = mom["centroid"][t] - s * np.array([cos * c0[0] - sin * c0[1], sin * c0[0] + cos * c0[1]])
        else:
            continue
        prev = angle[t]
    good = np.array([s != "filled" for s in source])
    if not good.any():
        return None
    idx = np.arange(T)
    near = np.array([idx[good][np.argmin(np.abs(idx[good] - t))] for t in range(T)])
    return angle[near], scale[near], shift[near], source


def viewing_ray(cam, point) -> np.ndarray:
    """(3,) unit world direction from the camera centre to ``point``."""
    d = np.asarray(point, np.float64) - cam.position
    return d / max(np.linalg.norm(d), 1e-12)


def root_transforms(angle, scale, shift, centroid, cam) -> np.ndarray:
    """(T, 4, 4) rigid world motions of the body for per-frame 2D similarities of its image (pinhole ``cam``).

    The rotation is about the viewing ray through ``centroid`` (3,) (a camera-axis rotation by ``angle`` turns the
    image by ``angle``); the centroid moves to the pixel the similarity sends its rest projection to, at its rest
    depth / ``scale``.
    """
    M = np.asarray(cam.world_to_cam, np.float64)
    K = np.asarray(cam.K, np.float64)
    Rc, tc = M[:3, :3], M[:3, 3]
    c = np.asarray(centroid, np.float64)
    xc = Rc @ c + tc
    z0 = xc[2]
    p0 = (K @ (xc / z0))[:2]
    cos, sin = np.cos(angle), np.sin(angle)
    p = scale[:, None] * np.stack([cos * p0[0] - sin * p0[1], sin * p0[0] + cos * p0[1]], 1) + shift  # (T, 2)
    z = z0 / np.asarray(scale, np.float64)
    ray = np.linalg.solve(K, np.concatenate([p, np.ones((len(p), 1))], 1).T).T  # (T, 3), z = 1
    x_new = (ray * z[:, None] - tc) @ Rc  # world
    turn = kin.axis_angle_to_matrix(torch.as_tensor(np.outer(angle, xc / np.linalg.norm(xc)))).numpy()
    Rw = Rc.T @ turn @ Rc
    S = np.tile(np.eye(4), (len(angle), 1, 1))
    S[:, :3, :3] = Rw
    S[:, :3, 3] = x_new - Rw @ c
    return S


def root_motion(S: np.ndarray, rig, fps: float) -> Motion:
    """The Motion that moves the whole rig by the world transforms S (T, 4, 4) through its root joint(s); every
    other joint at rest (records.py: a root's skinning matrix is ``rest @ [R | T] @ inv(rest)``)."""
    T = len(S)
    m = Motion.rest_pose(T, rig.n_joints, fps, names=list(rig.names))
    m.name = "body_init"
    for j in np.nonzero(np.asarray(rig.parents) < 0)[0]:
        rest = np.asarray(rig.rest[j], np.float64)
        B = np.linalg.inv(rest) @ S @ rest
        m.rotations[:, j], m.translations[:, j] = B[:, :3, :3], B[:, :3, 3]
    return m


def rest_silhouette(mesh, cam, render_cfg, device) -> torch.Tensor:
    """(H, W) the rest mesh's rendered alpha in ``cam``."""
    from ..render import render

    v = torch.as_tensor(mesh.vertices, device=device, dtype=torch.float32)[None]
    f = torch.as_tensor(mesh.faces, device=device)
    with torch.no_grad():
        return render(v, f, cam, outputs=("alpha",), cfg=render_cfg)["alpha"][0]


def rest_track_pixels(mesh, reference) -> np.ndarray:
    """(N, 2) the tracked surface points of the rest mesh projected into the reference camera."""
    tri = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)[np.asarray(reference.track_face)]]
    pts = (np.asarray(reference.track_bary, np.float64)[..., None] * tri).sum(1)
    return reference.camera.project(pts)[0]


def _moments_np(m: MaskMoments) -> dict:
    return {"area": m.area.double().cpu().numpy(), "centroid": m.centroid.double().cpu().numpy(),
            "angle": m.angle.double().cpu().numpy(), "ratio": m.ratio.double().cpu().numpy()}


def estimate(mesh, rig, reference, bcfg, render_cfg, device, fps: float):
    """(Motion or None, report) of the 2D estimate alone (steps 1 and 2 of the module docstring)."""
    S, rep = estimate_world(mesh, reference, bcfg, render_cfg, device)
    return (None if S is None else root_motion(S, rig, fps)), rep


def estimate_world(mesh, reference, bcfg, render_cfg, device):
    """(the body's world motions (T, 4, 4) from the frames' 2D similarities, or None; report)."""
    dev = torch.device(device)
    cam = reference.camera
    T = int(reference.masks.shape[0])
    rest_alpha = rest_silhouette(mesh, cam, render_cfg, dev)
    rest = {k: v[0] for k, v in _moments_np(mask_moments(rest_alpha[None])).items()}
    mom = _moments_np(clip_moments(reference.masks, cam, dev))
    valid_mask = mom["area"] >= bcfg.min_area * max(rest["area"], 1e-9)
    axis_ok = (np.minimum(mom["ratio"], rest["ratio"]) >= bcfg.min_axis_ratio) & valid_mask
    use_tracks = np.zeros(T, bool)
    ang_t, sc_t, sh_t = np.zeros(T), np.ones(T), np.zeros((T, 2))
    tracks = np.asarray(reference.tracks, np.float32)
    if tracks.size and tracks.shape[:1] == (T,):
        vis = np.nan_to_num(np.clip(np.asarray(reference.track_vis, np.float32), 0, 1))
        good = np.isfinite(tracks).all(-1)
        vis = np.where(good, vis, 0.0)
        src = torch.as_tensor(rest_track_pixels(mesh, reference), device=dev, dtype=torch.float32)
        dst = torch.as_tensor(np.where(good[..., None], tracks, 0.0), device=dev)
        w = torch.as_tensor(vis, device=dev)
        a, s, sh = (x.double().cpu().numpy() for x in robust_similarity(src, dst, w))
        use_tracks = (vis > 0.5).sum(1) >= bcfg.min_tracks
        ang_t, sc_t, sh_t = a, s, sh
    out = frame_similarities(ang_t, sc_t, sh_t, use_tracks, mom, rest, valid_mask, axis_ok)
    if out is None:
        return None, {"note": "no frame has enough tracks or a mask"}
    angle, scale, shift, source = out
    scale = np.clip(scale, 1.0 / bcfg.max_scale, bcfg.max_scale)
    S = root_transforms(angle, scale, shift, np.asarray(mesh.vertices, np.float64).mean(0), cam)
    counts = {k: int(sum(1 for s in source if s == k)) for k in ("tracks", "mask", "mask-round", "filled")}
    return S, {"sources": counts, "estimate_rotation_deg": float(np.degrees(np.abs(angle)).mean())}


class RigidBody:
    """The whole rig moved rigidly per frame through its root joint(s), every other joint at rest: world motions
    ``S = [dR R0 | dR (t0 - c1) + c1 + d]`` (S0 = [R0 | t0] the starting estimate, c1 = S0's image of the rest
    centroid ``c``) with dR a turn by a free angle (T, 1) about ``axis`` (the viewing ray: what the image shows of a
    rotation; the out-of-image ones, which a silhouette barely constrains, are left to the fit) through the body's
    centroid, and free shifts d (T, 3).  Quacks like fit/params.py JointParams for stage 1's ``evaluate``."""

    def __init__(self, S0: np.ndarray, rig, centroid, axis, device, dtype=torch.float32):
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64), device=device, dtype=dtype)  # noqa: E731
        self.S0, self.c = t(S0), t(centroid)
        self.axis = t(np.asarray(axis, np.float64) / max(np.linalg.norm(axis), 1e-12))
        self.roots = np.nonzero(np.asarray(rig.parents) < 0)[0]
        self.root_idx = torch.as_tensor(self.roots, device=device)
        rest = np.asarray(rig.rest, np.float64)[self.roots]
        self.rest, self.rest_inv = t(rest), t(np.linalg.inv(rest))
        self.n_joints, T = rig.n_joints, len(S0)
        self.angle = torch.nn.Parameter(torch.zeros(T, 1, device=device, dtype=dtype))
        self.shift = torch.nn.Parameter(torch.zeros(T, 3, device=device, dtype=dtype))

    def world(self, frames=None) -> torch.Tensor:
        """(T', 4, 4) the body's world motions."""
        sl = slice(None) if frames is None else frames
        S0, a, d = self.S0[sl], self.angle[sl], self.shift[sl]
        dR = kin.axis_angle_to_matrix(a * self.axis)
        c1 = S0[:, :3, :3] @ self.c + S0[:, :3, 3]
        R = dR @ S0[:, :3, :3]
        tr = (dR @ (S0[:, :3, 3] - c1)[..., None])[..., 0] + c1 + d
        bottom = torch.zeros_like(S0[:, 3:]).index_fill(-1, torch.tensor([3], device=S0.device), 1.0)
        return torch.cat([torch.cat([R, tr[..., None]], -1), bottom], 1)

    def _local(self, frames=None) -> torch.Tensor:
        return self.rest_inv @ self.world(frames)[:, None] @ self.rest  # (T', roots, 4, 4)

    def rotations(self, frames=None) -> torch.Tensor:
        L = self._local(frames)
        R = torch.eye(3, device=L.device, dtype=L.dtype).expand(L.shape[0], self.n_joints, 3, 3)
        return R.index_copy(1, self.root_idx, L[..., :3, :3])

    def translations(self, frames=None) -> torch.Tensor:
        L = self._local(frames)
        t = L.new_zeros(L.shape[0], self.n_joints, 3)
        return t.index_copy(1, self.root_idx, L[..., :3, 3])

    def parameters(self) -> list:
        return [self.angle, self.shift]

    def state(self) -> tuple:
        return snapshot(self.parameters())

    def load_state(self, state) -> None:
        restore(self.parameters(), state)


def rotation_deg(S) -> float:
    """Mean over frames of the angle (degrees) of the rotations of world motions S (T, 4, 4)."""
    return float(torch.rad2deg(kin.rotation_angle(torch.as_tensor(S)[:, :3, :3])).mean())


def turn_deg(S) -> float:
    """How far the body turns: the mean rotation angle (degrees) of world motions S (T, 4, 4) over their most-turned
    quarter of frames (a rear late in the clip counts as much as one throughout it)."""
    a = torch.rad2deg(kin.rotation_angle(torch.as_tensor(S)[:, :3, :3])).flatten()
    k = max(1, int(math.ceil(a.numel() / 4)))
    return float(a.topk(k).values.mean())


def coarse_fit(model, body: RigidBody, loss_fn, s1, batches, n_frames: int, iterations: int, ctx=None):
    """``iterations`` Adam steps of the stage-1 loss on the body's rigid motion only (fit/stage1.py ``evaluate``:
    data + smoothness, no priors).  Returns the best (total, terms) seen; ``body`` holds the best parameters."""
    from .objective import evaluate, lr_factor

    render = bool(getattr(loss_fn, "needs_render", False))
    diag = float(getattr(loss_fn, "diag", 1.0))
    groups = [{"params": [body.angle], "base": float(s1.lr)},
              {"params": [body.shift], "base": float(s1.lr) * s1.trans_lr_scale * diag}]
    opt = torch.optim.Adam(groups, lr=float(s1.lr), betas=(0.9, 0.99))
    best = (math.inf, body.state(), {})
    for i in range(iterations + 1):
        opt.zero_grad(set_to_none=True)
        last = i == iterations
        total, terms = evaluate(model, body, loss_fn, model.parents, 0.0, 0.0, batches, n_frames, not last, ctx,
                                render)
        if math.isfinite(total) and total < best[0]:
            best = (total, body.state(), terms)
        if last or not math.isfinite(total):
            break
        f = lr_factor(i, iterations, 0, s1.lr_decay)
        for g in opt.param_groups:
            g["lr"] = g["base"] * f
        opt.step()
        if ctx is not None:
            ctx.progress("stage1", i + 1, iterations, loss=total, message=f"body init {i + 1}/{iterations}",
                         fraction=0.0, losses={k: float(v) for k, v in terms.items()})
    body.load_state(best[1])
    return best[0], best[2]


def body_axes(vertices: np.ndarray, lateral=None) -> np.ndarray:
    """(3, 3) rows forward, lateral, up of a body at rest (up = +Z; lateral = the mirror plane's normal, else the
    horizontal direction across which the rest vertices spread least)."""
    up = np.array([0.0, 0.0, 1.0])
    if lateral is None:
        xy = np.asarray(vertices, np.float64)[:, :2] - np.mean(vertices, 0)[:2]
        w, v = np.linalg.eigh(xy.T @ xy)
        lateral = np.array([v[0, 0], v[1, 0], 0.0])
    lat = np.asarray(lateral, np.float64) - np.dot(lateral, up) * up
    lat /= max(np.linalg.norm(lat), 1e-12)
    return np.stack([np.cross(lat, up), lat, up])


def orientation_hypotheses(axes: np.ndarray, degrees=(45.0, 90.0)) -> np.ndarray:
    """(K, 3, 3) whole-body turns to try: none, then a roll (about forward: falling on the side), a pitch (about
    lateral: rearing, diving) by +-``degrees``, and a yaw (about up: turning) by +-``degrees`` and 180."""
    out = [np.eye(3)]
    for axis, extra in ((axes[0], ()), (axes[1], ()), (axes[2], (180.0,))):
        for a in [s * d for d in degrees for s in (1, -1)] + list(extra):
            out.append(kin.axis_angle_to_matrix(torch.as_tensor(axis * math.radians(a))).numpy())
    return np.stack(out)


def about_centroid(R: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(K, 4, 4) world motions turning by rotations R (K, 3, 3) about the point c."""
    M = np.tile(np.eye(4), (len(R), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = R, c - R @ c
    return M


def orientation_search(mesh, loss_fn, S0: np.ndarray, turns: np.ndarray, ray: np.ndarray, switch: float, device,
                       chunk: int = 16):
    """(the body's world motions (T, 4, 4), frames turned out of the image, energy gain as a fraction).

    Hypotheses per frame: the 2D estimate ``S0[t]`` itself, and each turn of ``turns`` (K, 4, 4; the first the
    identity) about the rest centroid followed by S0's move of the centroid across the viewing ray ``ray`` (3,),
    without S0's rotation and depth change: a roll or a pitch shows in the image as an in-plane turn and a smaller
    silhouette too, which the 2D estimate reads as a turn and a step away.  Each is scored by
    the loss's per-frame data energy (tracks, mask, colour); a path over frames minimises that energy plus
    ``switch`` x the median frame energy x the angle (radians) between consecutive frames' rotations (fit/flip.py
    ``label_path``).  The gain is that path's energy below the best path over the first two hypotheses (no turn)."""
    from .flip import label_path

    c = np.asarray(mesh.vertices, np.float64).mean(0)
    shift = np.tile(np.eye(4), (len(S0), 1, 1))
    move = S0[:, :3, :3] @ c + S0[:, :3, 3] - c
    shift[:, :3, 3] = move - np.outer(move @ ray, ray)
    H = np.concatenate([S0[None], shift[None] @ turns[:, None]])  # (1 + K, T, 4, 4)
    V = torch.as_tensor(np.asarray(mesh.vertices, np.float64), device=device)
    E = np.zeros(H.shape[:2])
    with torch.no_grad():
        for k, Sk in enumerate(torch.as_tensor(H, device=device)):
            for a in range(0, Sk.shape[0], chunk):
                M = Sk[a:a + chunk]
                verts = (V @ M[:, :3, :3].transpose(1, 2) + M[:, None, :3, 3]).to(torch.float32)
                E[k, a:a + len(M)] = loss_fn.frame_energy(verts, torch.arange(a, a + len(M))).cpu().numpy()
    R = torch.as_tensor(H[:, :, :3, :3])  # per frame the rotations differ between S0 and the turns
    angle = kin.rotation_angle(R[:, None, 1:].transpose(-1, -2) @ R[None, :, 1:]).numpy()  # (1+K, 1+K, T-1)
    pair = switch * float(np.median(E[:2].min(0))) * np.moveaxis(angle, -1, 0)
    labels, e = label_path(E.T, pair)
    _, e_flat = label_path(E[:2].T, pair[:, :2, :2])
    turned = labels > 1
    return H[labels, np.arange(len(S0))], int(turned.sum()), float(e_flat - e) / max(float(E[:2].min(0).sum()), 1e-12)


def body_init(model, rig, mesh, reference, loss_fn, cfg, batches, device, ctx=None, lateral=None):
    """(Motion to start stage 1 from, or None to start at rest; report ``body_init``).

    Report keys: kept (the init starts the fit), note, sources (frames per estimate source), estimate_rotation_deg
    (mean |2D rotation|), turn_deg, out_of_image_frames and out_of_image_gain (step 2b), root_rotation_deg (mean
    |rotation| of the body's motion in the init), energy_rest, energy_init (the stage-1 data + smoothness loss of
    the rest pose and of the init), iterations, seconds.  ``lateral``: the mirror plane's normal, if known.
    """
    from .objective import evaluate
    from .params import init_params

    s1, bcfg = cfg.stage1, cfg.stage1.body_init
    t0 = time.perf_counter()
    fps = reference.frames.fps or cfg.fps or 24.0
    if not (getattr(loss_fn, "use_track", False) or getattr(loss_fn, "use_mask", False)):
        return None, {"kept": False, "note": "off: the loss has no mask or track term"}
    S0, rep = estimate_world(mesh, reference, bcfg, cfg.render, device)
    if S0 is None:
        return None, dict(rep, kept=False)
    c = np.asarray(mesh.vertices, np.float64).mean(0)
    rep["turn_deg"] = turn_deg(S0)
    rep["out_of_image_frames"], rep["out_of_image_gain"] = 0, 0.0
    if bcfg.orientations:  # the turns a silhouette's 2D similarity cannot show: rolls, pitches, yaws
        turns = about_centroid(orientation_hypotheses(body_axes(mesh.vertices, lateral)), c)
        S, n_turned, gain = orientation_search(mesh, loss_fn, S0, turns, viewing_ray(reference.camera, c),
                                               bcfg.orientation_switch, device)
        if n_turned and gain > bcfg.min_orientation_gain:
            S0 = S
            rep["out_of_image_frames"], rep["out_of_image_gain"] = n_turned, gain
    if rep["turn_deg"] < bcfg.min_turn_deg and not rep["out_of_image_frames"]:  # a walk: the fit finds the root
        return None, dict(rep, kept=False, seconds=time.perf_counter() - t0,
                          note=f"not needed: the body turns {rep['turn_deg']:.1f} deg in the image "
                               f"(< stage1.body_init.min_turn_deg) and no turn out of it lowers the energy")
    T = len(S0)
    render = bool(getattr(loss_fn, "needs_render", False))
    e_rest = evaluate(model, init_params(T, rig.n_joints, device), loss_fn, model.parents, 0.0, 0.0, batches, T,
                      False, ctx, render)[0]
    body = RigidBody(S0, rig, c, viewing_ray(reference.camera, c), device)
    n_it = max(0, int(bcfg.iterations))
    e_init = coarse_fit(model, body, loss_fn, s1, batches, T, n_it, ctx)[0]
    with torch.no_grad():
        S = body.world().double().cpu().numpy()
    kept = bool(math.isfinite(e_init) and e_init < e_rest)
    rep.update(kept=kept, energy_rest=float(e_rest), energy_init=float(e_init), root_rotation_deg=rotation_deg(S),
               iterations=n_it, seconds=time.perf_counter() - t0,
               note="kept: lower energy than the rest pose" if kept else "not kept: no lower energy than the rest pose")
    return (root_motion(S, rig, fps) if kept else None), rep
