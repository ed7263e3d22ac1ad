"""Stage-1/2 loss terms: pure tensor functions plus :class:`VertexLoss`, the full weighted loss.

Every data term is defined on per-frame surface vertex positions so stage 2 (FEM) reuses
exactly the same object as stage 1 (FK + LBS).  Conventions:

* Each pure function returns the mean over frames (``reduction="mean"``) or the per-frame
  values (``reduction="none"``, shape (T,)); stage 1 sums per-frame values over batches and
  divides by the clip length, so batched and one-batch losses are identical.
* Pixel quantities (tracks) are normalised by the longest image side, so a track loss of
  0.01 is one percent of the image size, independent of resolution.
* Depth: :func:`normalise_depth` maps depth inside a mask to zero median and unit mean
  absolute deviation, per frame.  Both the rendered camera-space depth and the reference
  depth go through it inside :func:`depth_loss`, so the reference may be any per-frame
  positive affine transform of depth (larger = farther).  A depth plug-in producing
  disparity must flip its sign (``-disparity`` is close to an affine map of depth over
  one object's depth range); ``Reference.depth`` should hold ``normalise_depth`` output.
* RGB: the render is composited over each frame's background colour (median of the
  pixels outside its mask) and compared with the frame over the union of both
  silhouettes, so it is exactly zero at the truth on a plain background.
* Mask: ``1 - sum(min(a, m)) / sum(max(a, m))``, the IoU for binary masks, zero iff the
  soft silhouette equals the mask (the product form is not zero for soft masks).
* Depth anchor (stage 1 only, ``Stage1Config.depth_anchor``): :func:`depth_anchor_loss`
  of the posed vertices, ``|mean camera z - that of the rest mesh| / bbox diagonal`` per
  frame.  A single view barely fixes how far the mesh is from the camera, and masks a few %
  too large (real keying) otherwise pull the whole mesh toward the camera (Fox, side view,
  engine perception: 4-15 % of the diagonal, 9.8 % vertex error; 3.9 % with the anchor;
  anchoring only the root joint's depth left 5.8 %, the body pitched toward the camera).
  It costs a little where the clip's own mean depth changes (Fox walking toward the
  camera, perfect data: 2.9 % instead of 2.2 %).  Frame 0 is the rest pose in this
  pipeline; set it to 0 for clips that really move toward or away from the camera.
* No-sidestep prior (stage 1, ``Stage1Config.lateral_prior``, used by ``depth_prior = "auto"``
  instead of the anchor): :func:`sideways_drift_loss` of the posed vertices' centroid, the mean
  over frames of |the summed centroid steps across the mesh's mirror plane| / bbox diagonal,
  the plane's normal (``rig.joints.mirror_plane``) turning with the root and frame 0 stepping
  from the rest centroid.  Creatures walk, run, jump and strike in their plane of symmetry, so
  the centroid's sideways drift is near zero (true clips of the shared assets: 0.1-1.5 % of the
  diagonal, against a mean camera-depth swing of 0.4-5.9 % that the anchor forbids), and a
  camera that looks across that plane sees the in-plane motion: where it moves across the
  image, how far it moves in depth follows.  It applies only to a mesh with exactly one upright
  mirror plane, seen from at least about 20 degrees off its front or back (``lateral_min_view``);
  ``auto`` also leaves it off for a mesh that stands upright (height over front-to-back length
  above ``lateral_max_upright``, 1.5): a walking biped shifts its weight over each foot, so its
  hips and arms leave the plane (CesiumMan, RobotExpressive; RESULTS.md).
* Coverage (``LossWeights.cover``, off): :func:`coverage_loss`, for each mask pixel that the render
  leaves empty (alpha < 0.5), its distance to the nearest projected vertex beyond
  ``Stage1Config.cover_margin_px`` (1 px), summed and divided by the mask's area and the image
  size.  The soft silhouette's gradient reaches only a pixel or two past the rendered edge, so a
  limb whose tracks drifted onto its neighbour (legs crossing) or a tail with no tracks stays
  wherever the tracks left it; this term pulls the nearest part of the mesh, hidden or not,
  toward the empty piece of the mask.  It is zero where the render covers the mask, and off
  when the mask term is (weight 0).
* Hinge prior (``LossWeights.hinge``, off): :func:`off_axis_energy` of the non-root joints'
  rotations, the part of each joint's axis-times-sine vector off its main axis over the clip.
  The true clips' joints turn about one axis each (0-12 % of the rotation off it), but on the
  benchmark (weight 1, 5 assets) it moved the vertex error by -0.19 to +0.08 points, so it stays off.
* Mask calibration (``Stage1Config.mask_calibration``, off by default: no gain measured with
  the depth anchor on, benchmarks/RESULTS.md; :func:`calibrate_masks`): frame 0 is
  the canonical view, i.e. the rest mesh in the reference camera, so a keyer's or
  segmenter's edge bias can be measured there.  The inward edge shift that gives frame 0's
  mask the rest render's area (both as binary masks re-drawn in the renderer's edge profile)
  is applied to every frame; below 0.25 px the masks are left as they are, and when frame 0
  does not overlap the rest render (IoU < 0.8) calibration is skipped with a warning.
  Keyed masks on the benchmark are 2-10 % too large in area; uncorrected, that bias pulls the
  mesh toward the camera whenever the depth anchor is weak or off.
* ``depth_anchor_mode = "rigid"`` anchors the depth of the rest centroid moved by the root
  joint alone, so bending a limb toward the camera costs nothing; ``"mean"`` anchors the
  posed vertices' mean depth; ``"auto"`` (default) is "mean" for a mesh with one mirror plane,
  whose paired limbs swing in opposite phases about a steady mean, and "rigid" for one without
  (a round column or a lone tail bends its whole mass toward or away from the camera).
* ``reg_loss`` works on the per-joint rotation angle theta = |log R| in [0, pi]:
  ``|| theta - clip(theta, -theta_hat, theta_hat) ||_2`` over the non-root joints of a
  frame, averaged over frames.  It is exactly zero while every joint stays within theta_hat.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from .. import camera
from ..device import frames_per_batch
from ..errors import InputError
from ..kinematics import rotation_angle, rotation_sine_vector

# --------------------------------------------------------------------------------------------
# pure terms


def _reduce(per_frame: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return per_frame
    if reduction == "sum":
        return per_frame.sum()
    return per_frame.mean()


def rgb_loss(pred_rgb, ref_rgb, mask, reduction="mean"):
    """Masked mean squared colour error per frame: (T,H,W,3), (T,H,W,3), (T,H,W) weights."""
    w = mask.to(pred_rgb.dtype)
    err = ((pred_rgb - ref_rgb) ** 2).mean(-1)
    per = (w * err).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1e-6)
    return _reduce(per, reduction)


def mask_loss(pred_alpha, ref_mask, reduction="mean"):
    """Soft-IoU silhouette loss per frame, 1 - sum(min(a, m)) / sum(max(a, m)): zero iff a == m."""
    a, m = pred_alpha.flatten(1), ref_mask.to(pred_alpha.dtype).flatten(1)
    inter = torch.minimum(a, m).sum(1)
    union = torch.maximum(a, m).sum(1)
    per = 1.0 - (inter + 1e-6) / (union + 1e-6)
    return _reduce(per, reduction)


def track_loss(pred_xy, ref_xy, vis, image_size: float = 1.0, reduction="mean", robust: float = 0.0):
    """Visibility-weighted mean track error per frame, in units of ``image_size`` pixels.

    pred_xy, ref_xy: (T, N, 2) pixels; vis: (T, N) weights in [0, 1].  ``robust`` = 0: the
    Euclidean distance d; ``robust`` = s > 0: the Cauchy-type ``s * log(1 + (d / s)^2)``
    (quadratic below s, influence falling as 1/d above it: drifting or occluded tracks of a
    real tracker barely pull).  Frames with no visible track contribute zero.
    """
    d2 = ((pred_xy - ref_xy) ** 2).sum(-1) / float(image_size) ** 2
    if robust > 0:
        dist = robust * torch.log1p(d2 / robust ** 2)
    else:
        dist = torch.sqrt(d2 + 1e-12) - 1e-6  # zero (to 1e-6) at the truth, smooth gradient
    w = vis.to(pred_xy.dtype)
    per = (w * dist).sum(1) / w.sum(1).clamp_min(1e-6)
    return _reduce(per, reduction)


def normalise_depth(depth, mask, eps: float = 1e-6):
    """Per-frame depth with zero median and unit mean absolute deviation inside ``mask`` (>0.5)."""
    m = mask > 0.5
    d = torch.where(m, depth, torch.full_like(depth, float("nan"))).flatten(1)
    med = torch.nanmedian(d, dim=1).values
    med = torch.nan_to_num(med, nan=0.0)
    shape = (-1,) + (1,) * (depth.dim() - 1)
    dev = (depth - med.view(shape)).abs() * m
    scale = dev.flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1)
    return (depth - med.view(shape)) / (scale.view(shape) + eps)


COVER_VERTICES = 2048  # projected vertices the coverage term searches (a strided subset of larger meshes)


def coverage_loss(xy, uncovered, n_mask, image_size: float, margin_px: float = 1.0, max_pixels: int = 256,
                  reduction="mean"):
    """Per frame: summed (distance from each mask pixel the render leaves uncovered to the nearest projected vertex
    - margin)+ over the mask's pixel count, in image sizes.

    xy: (T, V, 2) projected vertices (pixels); uncovered: (T, H, W) bool; n_mask: (T,) mask pixel counts.  Unlike
    the soft silhouette, whose gradient lives within a pixel or two of the rendered edge, this pulls the nearest
    part of the mesh (hidden or not) toward a piece of the mask left empty far from it, e.g. a limb whose tracks
    were lost.  At most ``max_pixels`` uncovered pixels per frame are used, evenly spaced (each stands for its share).
    """
    per = []
    for k in range(int(xy.shape[0])):
        ys, xs = torch.nonzero(uncovered[k], as_tuple=True)
        n = int(ys.numel())
        if n == 0:
            per.append(xy.new_zeros(()))
            continue
        pick = torch.linspace(0, n - 1, min(n, int(max_pixels)), device=ys.device).round().long()
        pts = torch.stack([xs[pick], ys[pick]], 1).to(xy.dtype) + 0.5
        with torch.no_grad():  # the nearest vertex of each pixel; only those beyond the margin carry a gradient
            near, j = torch.cdist(pts, xy[k]).min(1)
            far = near > margin_px
        d = (pts[far] - xy[k, j[far]]).norm(dim=1)
        per.append((d - margin_px).sum() * (n / pick.numel()) / (n_mask[k].clamp_min(1) * image_size))
    return _reduce(torch.stack(per), reduction)


def depth_loss(pred_depth, ref_depth, mask, reduction="mean", beta: float = 0.1):
    """Huber (``beta``) error of :func:`normalise_depth`-ed rendered vs reference depth within ``mask``.

    Robust, because depth jumps at occlusion boundaries inside the silhouette give large
    errors that carry no useful gradient.
    """
    m = (mask > 0.5)
    p = normalise_depth(pred_depth, m.to(pred_depth.dtype))
    r = normalise_depth(ref_depth.to(pred_depth.dtype), m.to(pred_depth.dtype))
    w = m.to(pred_depth.dtype)
    diff = torch.where(m, p - r, torch.zeros_like(p))
    ad = diff.abs()
    hub = torch.where(ad < beta, 0.5 * diff ** 2 / beta, ad - 0.5 * beta)
    per = (w * hub).flatten(1).sum(1) / w.flatten(1).sum(1).clamp_min(1)
    return _reduce(per, reduction)


def smooth_loss(vertices, order: int = 1, scale: float = 1.0, reduction="mean"):
    """Mean squared ``order``-th finite difference across frames of (T, V, 3) vertices / scale^2.

    ``reduction="none"`` gives one value per difference (T - order values).
    """
    d = vertices
    for _ in range(order):
        d = d[1:] - d[:-1]
    if d.shape[0] == 0:
        return vertices.sum() * 0.0 if reduction != "none" else vertices.new_zeros(0)
    per = (d ** 2).sum(-1).mean(-1) / float(scale) ** 2
    return _reduce(per, reduction)


def mean_camera_depth(vertices, world_to_cam):
    """(...) mean camera-space z of points (..., V, 3) under a (4, 4) world-to-camera matrix."""
    z = (vertices @ world_to_cam[:3, :3].T.to(vertices.dtype) + world_to_cam[:3, 3].to(vertices.dtype))[..., 2]
    return z.mean(-1)


def depth_anchor_loss(vertices, world_to_cam, rest_z, scale: float, reduction="mean", free: float = 0.0):
    """Per frame max(|mean camera z of (T, V, 3) points - rest_z| / scale - free, 0) (monocular scale prior)."""
    dz = (mean_camera_depth(vertices, world_to_cam) - rest_z) / float(scale)
    d = torch.sqrt(dz ** 2 + 1e-12) - 1e-6
    return _reduce(torch.relu(d - float(free)) if free > 0 else d, reduction)


def sideways_drift_loss(centroids, axes, start, scale: float):
    """Mean over frames of |summed steps (c_t - c_{t-1}) . n_t| / scale, c_{-1} = ``start``: centroids (T, ..., 3),
    axes broadcastable to them, start (..., 3) -> (...)."""
    prev = torch.cat([start[None], centroids[:-1]])
    drift = torch.cumsum(((centroids - prev) * axes).sum(-1), 0) / scale
    return (torch.sqrt(drift ** 2 + 1e-12) - 1e-6).mean(0)


def floor_loss(feet: torch.Tensor, ground: float, scale: float) -> torch.Tensor:
    """Mean over frames and feet of how far (T, F, 3) foot points are below the plane z = ``ground``, / scale."""
    return torch.relu(ground - feet[..., 2]).mean() / float(scale)


def stance_mask(feet: torch.Tensor, rest_feet: torch.Tensor, ground: float, height: float, speed: float):
    """(T, F) bool, no grad: a foot is in stance where it is within ``height`` of the plane and moved less than
    ``speed`` since the frame before (frame 0: since the rest pose)."""
    with torch.no_grad():
        prev = torch.cat([rest_feet[None], feet[:-1]])
        return ((feet[..., 2] - ground) < height) & ((feet - prev).norm(dim=-1) < speed)


def ray_plane_points(points: torch.Tensor, eye: torch.Tensor, ground: float, min_sin: float):
    """(where each point's camera ray meets the plane z = ``ground``, (...) bool: the ray meets it at least
    asin(``min_sin``) steep and in front of the camera), no grad: the depth a foot on the plane must have."""
    with torch.no_grad():
        d = points - eye
        n = d.norm(dim=-1).clamp_min(1e-12)
        s = (ground - eye[2]) / torch.where(d[..., 2].abs() > 1e-12, d[..., 2], torch.full_like(d[..., 2], 1e-12))
        ok = (-d[..., 2] / n >= min_sin) & (s > 0)
        return eye + s[..., None] * d, ok


def stance_loss(feet: torch.Tensor, stance: torch.Tensor, targets: torch.Tensor, ok: torch.Tensor,
                scale: float) -> torch.Tensor:
    """Stance feet (T, F, 3): their horizontal slide between consecutive stance frames plus their distance to their
    ray's point on the plane (``targets``, where ``ok``), mean over frames and feet, / scale."""
    T = max(1, int(feet.shape[0]) * int(feet.shape[1]))
    both = (stance[1:] & stance[:-1]).to(feet.dtype)
    slide = ((feet[1:, :, :2] - feet[:-1, :, :2]).norm(dim=-1) * both).sum()
    on = (stance & ok).to(feet.dtype)
    ray = (torch.sqrt(((feet - targets) ** 2).sum(-1) + 1e-12) * on).sum()
    return (slide + ray) / (T * float(scale))


def reg_loss(theta, theta_hat, joint_mask=None, reduction="mean"):
    """Per frame || theta - clip(theta, -theta_hat, theta_hat) ||_2 over joints: theta (T, J) radians.

    ``joint_mask`` (J,) selects the regularised joints (stage 1: every non-root joint);
    ``theta_hat`` is a scalar or (J,) limit in radians.
    """
    th = torch.as_tensor(theta_hat, dtype=theta.dtype, device=theta.device)
    excess = theta - torch.maximum(torch.minimum(theta, th), -th)
    if joint_mask is not None:
        excess = excess * joint_mask.to(theta.dtype)
    per = torch.sqrt((excess ** 2).sum(-1) + 1e-12) - 1e-6
    return _reduce(per.clamp_min(0), reduction)


def reg_from_rotations(R, theta_hat, parents, reduction="mean"):
    """:func:`reg_loss` of (T, J, 3, 3) joint rotations, non-root joints only."""
    mask = torch.as_tensor(np.asarray(parents) >= 0, device=R.device)
    return reg_loss(rotation_angle(R), theta_hat, mask, reduction)


def off_axis_energy(R: torch.Tensor, joint_mask=None) -> torch.Tensor:
    """Mean over joints and frames of the part of each joint's rotation (T, J, 3, 3) off its main axis over the clip."""
    v = rotation_sine_vector(R)  # (T, J, 3)
    with torch.no_grad():
        S = torch.einsum("tji,tjk->jik", v, v).double()
        axis = torch.linalg.eigh(S)[1][..., -1].to(v.dtype)  # (J, 3) each joint's main axis (a detached minimiser)
    off = v - (v * axis).sum(-1, keepdim=True) * axis
    e = (off ** 2).sum(-1)  # (T, J)
    if joint_mask is not None:
        e = e[:, joint_mask]
    return e.mean() if e.numel() else e.sum()


def hinge_from_rotations(R, parents):
    """:func:`off_axis_energy` of (T, J, 3, 3) joint rotations, non-root joints only."""
    return off_axis_energy(R, torch.as_tensor(np.asarray(parents) >= 0, device=R.device))


# --------------------------------------------------------------------------------------------
# images


def background_colours(images: np.ndarray, masks: np.ndarray, thresh: float = 0.05) -> np.ndarray:
    """(T, 3) per-frame median colour of the pixels outside the mask (black when there are none)."""
    out = np.zeros((images.shape[0], 3), np.float32)
    for t in range(images.shape[0]):
        bg = images[t][masks[t] < thresh]
        if bg.shape[0]:
            out[t] = np.median(bg, axis=0)
    return out


def _at_size(a: np.ndarray, w: int, h: int, what: str) -> np.ndarray:
    """``a`` (T, h, w, ...) as float32; the working size is the pipeline's choice, so another size is an error."""
    if a.shape[1:3] != (h, w):
        raise InputError(what, f"are {a.shape[2]}x{a.shape[1]} px but the camera is {w}x{h} px "
                         "(bring frames and camera to one working size first, as pipeline.working_frames does)")
    return np.ascontiguousarray(a, np.float32)


def edge_distance(binary: np.ndarray) -> np.ndarray:
    """(H, W) signed distance in pixels from each pixel centre to a binary mask's edge (inside > 0)."""
    import cv2

    b = (np.asarray(binary) > 0.5).astype(np.uint8)
    inside = cv2.distanceTransform(b, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform(1 - b, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(b > 0, inside - 0.5, 0.5 - outside).astype(np.float32)


def shifted_mask(dist: np.ndarray, shift: float, sigma: float) -> np.ndarray:
    """Soft mask with the renderer's edge profile ``sigmoid(+-d^2/sigma)``, edge moved ``shift`` px inward."""
    d = dist - float(shift)
    return (0.5 + 0.5 * np.tanh(0.5 * np.sign(d) * d * d / max(float(sigma), 1e-6))).astype(np.float32)


def mask_edge_shift(dist0: np.ndarray, target_area: float, sigma: float, limit: float = 2.0) -> float:
    """Inward edge shift (px, within +-``limit``) giving a frame's mask the ``target_area`` (bisection)."""
    lo, hi = -float(limit), float(limit)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if shifted_mask(dist0, mid, sigma).sum() > target_area:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def calibrate_masks(masks: np.ndarray, rest_alpha: np.ndarray, sigma: float, min_iou: float = 0.8,
                    limit: float = 2.0, min_shift: float = 0.25):
    """Masks (T,H,W) with their edges moved so frame 0 has the area of ``rest_alpha`` (the rendered rest mesh).

    Both are compared as binary masks re-drawn in the renderer's edge profile, so thin parts
    (whose soft area exceeds their binary area) do not bias the shift.

    Frame 0 is the canonical view (rest pose, reference camera): the keyer's or segmenter's
    edge bias measured there is removed from every frame (re-drawn from their binary edges in
    the renderer's profile).  Returns (masks, shift px); the masks are returned unchanged when
    the shift is below ``min_shift`` px, and with shift None when frame 0 and the rest render
    overlap less than ``min_iou`` (frame 0 is not the rest pose).
    """
    m0, r0 = np.asarray(masks[0]) > 0.5, np.asarray(rest_alpha) > 0.5
    union = float((m0 | r0).sum())
    if union == 0 or float((m0 & r0).sum()) / union < min_iou:
        return masks, None
    target = float(shifted_mask(edge_distance(r0), 0.0, sigma).sum())  # the rest render in the same profile
    shift = mask_edge_shift(edge_distance(m0), target, sigma, limit)
    if abs(shift) < min_shift:  # unbiased already: keep the masks' own (sub-pixel) edges
        return masks, shift
    out = np.stack([shifted_mask(edge_distance(m), shift, sigma) for m in np.asarray(masks)])
    return out, shift


def occluded_points(vertices, faces, points, cam, tol: float, render_cfg=None) -> torch.Tensor:
    """(T, N) bool: surface ``points`` (T, N, 3) of the mesh ``vertices`` (T, V, 3) hidden by it in ``cam``.

    A point is occluded when every pixel of the 3x3 block around its projection is covered
    by a surface nearer the camera than the point by more than ``tol`` (world units).  The
    block's farthest depth is used, so points on a grazing or silhouette surface (whose own
    pixel may hold a neighbouring face a little nearer) stay visible; points projecting
    outside the image or onto background are visible.  No grad.
    """
    from ..render import project, rasterize
    from ..render.config import RenderConfig

    with torch.no_grad():
        fr = rasterize(vertices.detach(), faces, cam, render_cfg if render_cfg is not None else RenderConfig())
        T, H, W = fr.depth.shape
        far = torch.where(fr.mask, fr.depth, torch.full_like(fr.depth, float("inf")))
        far = block_max3(far)  # (T, H, W) farthest depth of the 3x3 block (inf: background in it)
        xy, z = project(points.detach().reshape(T, -1, 3), [cam] * T if T > 1 else cam)
        xy, z = xy.reshape(T, -1, 2), z.reshape(T, -1)
        ix, iy = torch.floor(xy[..., 0]).long(), torch.floor(xy[..., 1]).long()
        inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & torch.isfinite(z)
        b = torch.arange(T, device=z.device)[:, None].expand_as(ix)
        zb = far[b, iy.clamp(0, H - 1), ix.clamp(0, W - 1)]
        return inside & (z > zb + float(tol))


def block_max3(x: torch.Tensor) -> torch.Tensor:
    """Maximum over each pixel's 3x3 block of (T, H, W) ``x`` (edges replicated)."""
    xp = F.pad(x[:, None], (1, 1, 1, 1), mode="replicate")
    return F.max_pool2d(xp, 3, stride=1)[:, 0]


# --------------------------------------------------------------------------------------------
# the full loss


class VertexLoss:
    """Full weighted data + smoothness loss on per-frame surface vertices, for stages 1 and 2.

    ``loss(vertices (T', V, 3), frame_index (T',)) -> (total, terms)``: ``frame_index`` are
    consecutive reference frame indices; ``terms`` holds the unweighted, detached terms
    (rgb, mask, track, depth, smooth1, smooth2: those with a non-zero weight) and
    ``total = sum(weight * term)``.  ``context`` leading frames only feed the smoothness
    terms (batch overlap); ``n_total`` turns the per-call means into this batch's share of
    the whole-clip mean (data terms / n_total, first differences / (n_total - 1), ...), so
    summing over batches gives exactly the one-batch loss.
    """

    def __init__(self, mesh, reference, cam=None, cfg=None, device=None, dtype=torch.float32):
        from ..config import Config

        self.cfg = cfg if cfg is not None else Config()
        s1 = self.cfg.stage1
        self.weights = s1.weights
        if device is None:
            from ..device import resolve_device

            device = resolve_device(self.cfg.device)
        self.device, self.dtype = torch.device(device), dtype
        self.cam = cam if cam is not None else reference.camera
        self.diag = max(float(mesh.diagonal()), 1e-9)
        self.warnings: list = []
        T = int(reference.masks.shape[0])
        self.n_frames = T
        dev, dt = self.device, dtype

        def tt(a, dtype_=dt):
            return torch.as_tensor(np.asarray(a), device=dev, dtype=dtype_)

        self.faces = tt(mesh.faces, torch.long)
        self.cam_K, self.cam_w2c = tt(self.cam.K), tt(self.cam.world_to_cam)
        self.image_size = float(max(self.cam.width, self.cam.height))

        # tracks: sanitise non-finite entries (invisible), reject malformed indices
        tracks = np.asarray(reference.tracks, np.float32)
        vis = np.asarray(reference.track_vis, np.float32)
        self.use_track = self.weights.track > 0 and tracks.size > 0
        if self.use_track:
            if tracks.shape[0] != T or vis.shape != tracks.shape[:2]:
                raise InputError("reference tracks", f"shape {tracks.shape} / visibility {vis.shape} "
                                 f"does not match {T} frames")
            face = np.asarray(reference.track_face, np.int64)
            if face.size and (face.min() < 0 or face.max() >= mesh.n_faces):
                raise InputError("reference tracks", "track face index out of range of the mesh")
            bad = ~np.isfinite(tracks).all(-1) | ~np.isfinite(vis)
            if bad.any():
                self.warnings.append(f"{int(bad.sum())} non-finite track samples ignored")
                tracks = np.where(bad[..., None], 0.0, tracks)
                vis = np.where(bad, 0.0, vis)
            self.track_face = tt(face, torch.long)
            self.track_bary = tt(reference.track_bary)
            self.tracks, self.track_vis = tt(tracks), tt(np.clip(vis, 0, 1))
            self.track_vis_ref = self.track_vis  # perception's visibility; track_vis = this * occlusion
            self.track_occluded_fraction = 0.0

        # rendered terms at the render resolution
        self.use_mask = self.weights.mask > 0
        self.use_cover = self.weights.cover > 0 and self.use_mask  # the mask's long reach: off with the mask term
        if self.use_cover:  # every k-th vertex, about COVER_VERTICES of them, is enough to find the nearest part
            V = len(mesh.vertices)
            self.cover_vertices = torch.arange(0, V, max(1, -(-V // COVER_VERTICES)), device=self.device)
        self.use_depth = self.weights.depth > 0 and reference.depth is not None
        appearance = mesh.color is not None or (mesh.uv is not None and mesh.texture is not None)
        self.use_rgb = self.weights.rgb > 0 and appearance
        if self.weights.rgb > 0 and not appearance:
            self.warnings.append("the mesh has no colours or texture: the rgb loss is off")
        self.render_cam = self.cam  # the working size is decided once, by the pipeline
        self.render_size = float(max(self.render_cam.width, self.render_cam.height))
        if self.use_mask or self.use_rgb or self.use_depth:
            masks = np.asarray(reference.masks, np.float32)
            if not np.isfinite(masks).all():
                raise InputError("reference masks", "contain NaN or infinite values")
            rw, rh = self.render_cam.width, self.render_cam.height
            masks = np.clip(_at_size(masks, rw, rh, "reference masks"), 0, 1)
            self.mask_shift = None
            if self.use_mask and s1.mask_calibration:
                masks, self.mask_shift = self._calibrated(mesh, masks)
            self.masks = tt(masks)
            if self.use_rgb:
                imgs = np.asarray(reference.frames.images, np.float32)
                if imgs.shape[0] != T:
                    raise InputError("reference frames", f"{imgs.shape[0]} images for {T} masks")
                imgs = np.clip(np.nan_to_num(_at_size(imgs, rw, rh, "reference frames")), 0, 1)
                self.images = tt(imgs)
                self.background = tt(background_colours(imgs, masks=self.masks.cpu().numpy()))  # (T, 3)
            if self.use_depth:
                depth = np.nan_to_num(np.asarray(reference.depth, np.float32))
                self.ref_depth = tt(_at_size(depth, rw, rh, "reference depth maps"))
            self.color = tt(mesh.color) if mesh.color is not None else None
            self.uv = tt(mesh.uv) if mesh.uv is not None and mesh.texture is not None else None
            self.texture = tt(mesh.texture) if self.uv is not None else None

    def _calibrated(self, mesh, masks: np.ndarray):
        """Masks with frame 0's edge bias against the rendered rest mesh removed (see :func:`calibrate_masks`)."""
        from ..render import render

        with torch.no_grad():
            v = torch.as_tensor(mesh.vertices, device=self.device, dtype=self.dtype)[None]
            rest = render(v, self.faces, self.render_cam, outputs=["alpha"], cfg=self.cfg.render)["alpha"][0]
        out, shift = calibrate_masks(masks, rest.cpu().numpy(), self.cfg.render.sigma)
        if shift is None:
            self.warnings.append("frame 0 does not match the rest mesh in the reference camera: "
                                 "masks used uncalibrated")
        return out, shift

    # ---------------------------------------------------------------------------------------
    @property
    def needs_render(self) -> bool:
        return self.use_mask or self.use_rgb or self.use_depth

    def track_points(self, vertices: torch.Tensor) -> torch.Tensor:
        """(T, N, 3) tracked surface points: barycentric combinations on the posed mesh."""
        tri = vertices[:, self.faces[self.track_face]]  # (T, N, 3, 3)
        return (self.track_bary[None, :, :, None] * tri).sum(-2)

    def update_track_visibility(self, vertices: torch.Tensor, tol: float = 0.01, start: int = 0) -> float:
        """Drop the track samples of frames ``start..`` hidden by the posed mesh ``vertices`` (T', V, 3) (no grad).

        Sets those rows of ``track_vis`` to ``track_vis_ref * visible`` (``tol`` x the bbox
        diagonal, see :func:`occluded_points`) and returns the fraction of all
        perception-visible samples currently dropped (``track_occluded_fraction``).
        """
        if not self.use_track:
            return 0.0
        with torch.no_grad():
            v = vertices.detach()
            sl = slice(int(start), int(start) + int(v.shape[0]))
            hidden = occluded_points(v, self.faces, self.track_points(v), self.render_cam, tol * self.diag,
                                     self.cfg.render)
            if self.track_vis is self.track_vis_ref:
                self.track_vis = self.track_vis_ref.clone()
            self.track_vis[sl] = torch.where(hidden, torch.zeros_like(self.track_vis_ref[sl]), self.track_vis_ref[sl])
            seen = self.track_vis_ref > 0
            dropped, n_seen = torch.stack([(seen & (self.track_vis == 0)).sum(), seen.sum()]).tolist()  # one read
        self.track_occluded_fraction = float(dropped) / max(1.0, float(n_seen))
        return self.track_occluded_fraction

    def project(self, points: torch.Tensor):
        """World points -> (pixel xy, camera depth) in the reference camera."""
        try:
            from ..render import project as render_project
        except ImportError:
            render_project = None
        if render_project is not None:
            return render_project(points, self.cam)
        return camera.project(points, self.cam_K, self.cam_w2c, eps=1e-6)

    def render(self, vertices: torch.Tensor, frame_index=None) -> dict:
        """alpha / rgb / depth of posed vertices at the render resolution (only what is needed).

        RGB is composited over each reference frame's background colour, so it compares
        directly with the frame (exactly, at soft edges too, on a plain background).
        """
        from ..render import render

        outputs = ["alpha"]
        if self.use_rgb:
            outputs.append("rgb")
        if self.use_depth:
            outputs.append("depth")
        kw = self._look(frame_index) if self.use_rgb else {}
        return render(vertices, self.faces, self.render_cam, outputs=tuple(outputs), cfg=self.cfg.render, **kw)

    def _look(self, frame_index) -> dict:
        """The renderer's colour arguments: base colour (multiplies the texture when there is one), texture, and
        each reference frame's background colour (frames ``frame_index``; none when it is None)."""
        kw = {"color": self.color}
        if self.uv is not None:
            kw.update(uv=self.uv, texture=self.texture)
        if frame_index is not None:
            kw["background"] = self.background[frame_index][:, None, None, :]
        return kw

    def silhouettes(self, vertices: torch.Tensor, chunk: int = 8):
        """Yields (first frame, vertices, rendered silhouette (t, H, W) bool) for chunks of frames 0..T'-1,
        without gradients."""
        from ..render import render

        with torch.no_grad():
            for a in range(0, int(vertices.shape[0]), chunk):
                v = vertices[a:a + chunk].to(self.device, self.dtype)
                yield a, v, render(v, self.faces, self.render_cam, outputs=("alpha",),
                                   cfg=self.cfg.render)["alpha"] > 0.5

    def silhouette_iou(self, vertices: torch.Tensor, chunk: int = 8) -> float:
        """Mean over frames of the IoU of the rendered and the reference silhouettes (both > 0.5),
        for frames 0..T'-1."""
        if not hasattr(self, "masks"):
            raise ValueError("no reference masks at the render resolution (every rendered term is off)")
        per = []
        for a, v, al in self.silhouettes(vertices, chunk):
            m = self.masks[a:a + v.shape[0]] > 0.5
            inter, union = (al & m).flatten(1).sum(1), (al | m).flatten(1).sum(1)
            per.append(torch.where(union > 0, inter / union.clamp_min(1), torch.ones_like(union, dtype=self.dtype)))
        return float(torch.cat(per).mean())

    def coverage(self, vertices: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """((t, H, W) bool rendered silhouette (alpha > 0.5), (t, H, W) face id, -1 where none) of t frames, no grad."""
        from ..render import render

        with torch.no_grad():
            out = render(vertices.to(self.device, self.dtype), self.faces, self.render_cam,
                         outputs=("alpha", "face_id"), cfg=self.cfg.render)
        return (out["alpha"] > 0.5).cpu().numpy(), out["face_id"].cpu().numpy()

    def shading_error(self, vertices: torch.Tensor, frame_index: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """((t, H, W) squared colour error (channel mean) against frames ``frame_index``,
        (t, H, W) face id, -1 where none), no grad."""
        if not self.use_rgb:
            raise ValueError("the rgb term is off (weight 0, or the mesh has no colours or texture)")
        from ..render import render

        with torch.no_grad():
            out = render(vertices.to(self.device, self.dtype), self.faces, self.render_cam, outputs=("rgb", "face_id"),
                         cfg=self.cfg.render, **self._look(frame_index))
            err = ((out["rgb"] - self.images[frame_index]) ** 2).mean(-1)
        return err.cpu().numpy(), out["face_id"].cpu().numpy()

    def pixels(self, vertices: torch.Tensor) -> np.ndarray:
        """(..., 2) numpy pixel positions of world points at the render resolution."""
        from ..render import project

        with torch.no_grad():
            return project(vertices.to(self.device, self.dtype), self.render_cam)[0].cpu().numpy()

    def contour_distance(self, vertices: torch.Tensor, chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """((T', V, 2) pixel positions at the render resolution,
        (T', V) their distance in px to each frame's rendered silhouette contour)."""
        pix, dist = [], []
        for _, v, al in self.silhouettes(vertices, chunk):
            xy = self.pixels(v)
            for k, m in enumerate(al.cpu().numpy()):
                d = np.abs(edge_distance(m))
                ix = np.clip(np.floor(xy[k, :, 0]).astype(np.int64), 0, d.shape[1] - 1)  # pixel centres at i + 0.5
                iy = np.clip(np.floor(xy[k, :, 1]).astype(np.int64), 0, d.shape[0] - 1)
                dist.append(d[iy, ix])
            pix.append(xy)
        return np.concatenate(pix, 0), np.stack(dist, 0)

    def image_term_names(self) -> list:
        return [n for n, on in (("mask", self.use_mask), ("rgb", self.use_rgb), ("depth", self.use_depth),
                                ("cover", self.use_cover)) if on]

    def image_terms(self, vertices: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
        """(n_terms, T') per-frame rendered terms (order of :meth:`image_term_names`)."""
        out = self.render(vertices, frame_index)
        m = self.masks[frame_index]
        rows = []
        if self.use_mask:
            rows.append(mask_loss(out["alpha"], m, reduction="none"))
        if self.use_rgb:
            union = torch.maximum(m, out["alpha"].detach())
            rows.append(rgb_loss(out["rgb"], self.images[frame_index], union, reduction="none"))
        if self.use_depth:
            both = m * (out["alpha"].detach() > 0.5)
            rows.append(depth_loss(out["depth"], self.ref_depth[frame_index], both, reduction="none"))
        if self.use_cover:
            from ..render import project

            xy = project(vertices[:, self.cover_vertices], self.render_cam)[0]
            inside = m > 0.5
            rows.append(coverage_loss(xy, inside & (out["alpha"].detach() < 0.5), inside.flatten(1).sum(1),
                                      self.render_size, float(self.cfg.stage1.cover_margin_px), reduction="none"))
        return torch.stack(rows, 0)

    def frame_energy(self, vertices: torch.Tensor, frame_index, occlusion_tol: float | None = None,
                     render_terms: bool = True) -> torch.Tensor:
        """(T',) each frame's weighted data terms (tracks and the rendered terms; no smoothness) for vertices
        (T', V, 3) of any frames ``frame_index`` (T',), e.g. several hypotheses of one frame; summed over the clip
        and divided by its length they are the data part of :meth:`__call__`.

        ``occlusion_tol`` (x the bbox diagonal): the tracks hidden by these vertices' own z-buffer are dropped (as
        :meth:`update_track_visibility` does for the fit), else the current ``track_vis`` is used."""
        w = self.weights
        idx = torch.as_tensor(frame_index, device=self.device, dtype=torch.long).reshape(-1)
        out = vertices.new_zeros(int(idx.numel()))
        if self.use_track:
            pts = self.track_points(vertices)
            vis = self.track_vis[idx]
            if occlusion_tol is not None:
                hidden = occluded_points(vertices, self.faces, pts, self.render_cam, occlusion_tol * self.diag,
                                         self.cfg.render)
                vis = torch.where(hidden, torch.zeros_like(vis), self.track_vis_ref[idx])
            xy, _ = self.project(pts)
            out = out + w.track * track_loss(xy, self.tracks[idx], vis, self.image_size, reduction="none",
                                             robust=float(self.cfg.stage1.track_robust))
        if self.needs_render and render_terms:
            per = self.image_terms(vertices, idx)
            for r, name in enumerate(self.image_term_names()):
                out = out + getattr(w, name) * per[r]
        return out

    def __call__(self, vertices: torch.Tensor, frame_index, context: int = 0, n_total: int | None = None,
                 render_terms: bool = True):
        """(total, terms) for vertices (T', V, 3) of consecutive frames ``frame_index`` (T',)."""
        w = self.weights
        idx = torch.as_tensor(frame_index, device=self.device, dtype=torch.long).reshape(-1)
        Tb = int(vertices.shape[0])
        if idx.numel() != Tb:
            raise ValueError(f"{Tb} vertex frames but {idx.numel()} frame indices")
        context = int(context)
        data_v, data_i = vertices[context:], idx[context:]
        nd = int(data_i.numel())
        total = vertices.new_zeros(())
        terms: dict = {}

        def add(name, weight, per_frame, k=0):
            nonlocal total
            n = (int(n_total) - k) if n_total is not None else int(per_frame.numel())
            value = per_frame.sum() / float(max(1, n))
            terms[name] = value.detach()
            total = total + weight * value

        if nd > 0 and self.use_track:
            xy, _ = self.project(self.track_points(data_v))
            add("track", w.track, track_loss(xy, self.tracks[data_i], self.track_vis[data_i], self.image_size,
                                             reduction="none", robust=float(self.cfg.stage1.track_robust)))
        if nd > 0 and self.needs_render and render_terms:
            chunk = frames_per_batch(self.cfg.stage1.batch_frames, nd, data_v.device, self.cam.width * self.cam.height)
            if nd <= chunk or not torch.is_grad_enabled() or not vertices.requires_grad:
                per = self.image_terms(data_v, data_i)
            else:  # long clips (stage 2): render in chunks, recomputed in backward -> bounded memory
                from torch.utils.checkpoint import checkpoint

                parts = [checkpoint(self.image_terms, data_v[a:a + chunk], data_i[a:a + chunk], use_reentrant=False)
                         for a in range(0, nd, chunk)]
                per = torch.cat(parts, 1)
            names = self.image_term_names()
            for r, name in enumerate(names):
                add(name, getattr(w, name), per[r])
        # smoothness: differences whose last frame is a data frame (each counted once over batches)
        for k, wk, name in ((1, w.smooth1, "smooth1"), (2, w.smooth2, "smooth2")):
            if wk <= 0:
                continue
            per = smooth_loss(vertices, k, self.diag, reduction="none")  # per difference ending at frame j+k
            start = max(0, context - k)
            add(name, wk, per[start:], k)
        if not terms:
            total = vertices.sum() * 0.0
        return total, terms
