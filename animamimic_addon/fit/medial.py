"""Medial-axis prior (``stage1.medial``): each limb's bones lie on the medial axis (2D skeleton) of the mask.

A thin limb barely moves the mask IoU, and the soft silhouette's gradient reaches only a pixel or two past the
rendered contour, so a leg the tracks left a few pixels off its place in the image stays there.  This term is pure
geometry, no learned weights:

* **Skeleton maps** (:func:`skeleton_maps`): per frame, the reference mask (> 0.5) thinned to its one-pixel skeleton
  (OpenCV ``ximgproc.thinning``, Zhang-Suen); for every pixel the nearest skeleton pixel (a distance transform with
  labels) and the mask's half-width there (the mask's own distance transform at that skeleton pixel).
* **Bone samples** (:func:`bone_samples`): ``samples`` points along each bone of the rig's limb chains (legs and
  lateral limbs, rig/articulation.py; optionally the body chains that end in a leaf: a tail, a neck and head),
  carried rigidly by their joint, each with the limb's rest radius about the bone (the median distance of the
  vertices the joint owns to it).
* **Term** (:class:`MedialPrior`): per frame, each sample's projected pixel is pulled toward the nearest skeleton
  pixel (its distance / the image size, averaged over all samples), counted only where

  - the limb is visible there: the fit's own z-buffer shows one of the limb's faces at the sample's pixel (refreshed
    every ``refresh_every`` evaluations of a frame, no gradient),
  - the mask is thin there: its half-width at the skeleton pixel is at most ``thin`` x the limb's projected radius
    (radius x focal / depth), so the torso's medial line or two merged legs do not pull,
  - the skeleton pixel is near: within ``cap`` x the projected radius (at least ``min_cap_px``), a hard cap, so a far
    branch (the other leg, the tail) does not pull;

  and only beyond ``margin_px``: the one-pixel skeleton is a pixel or two off a thin limb's true axis (its grid,
  perspective, its curl at the bone ends), and within that the soft silhouette places the limb better.

Off by itself where the rig has no limb chains, the loss has no masks, or the masks have no thin parts (fewer than
``min_thin`` of the skeleton pixels are thin for the limbs' rest projected radius).  Not in the tracks-only phase
(``pre_phase``): from the rest pose a leg's nearest skeleton branch is often its twin's.  The maps hold 6 bytes per
pixel and frame.  Off by default: on the benchmark at --quick it moved the vertex error by -0.18 to +0.06 % of the
diagonal and the novel-view IoU by under 0.01 (fit/config.py MedialConfig).
"""
from __future__ import annotations

import numpy as np
import torch

from ..rig.articulation import children


def skeleton_maps(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, H, W) masks -> ((T, H, W, 2) int16 the nearest skeleton pixel (x, y) of every pixel, -1 where the frame
    has none; (T, H, W) float16 the mask's half-width (px, distance to the background) at that skeleton pixel;
    the half-widths of every frame's skeleton pixels, concatenated)."""
    import cv2

    T, H, W = masks.shape
    near = np.full((T, H, W, 2), -1, np.int16)
    half = np.zeros((T, H, W), np.float16)
    widths = []
    for k in range(T):
        m = (np.asarray(masks[k]) > 0.5).astype(np.uint8) * 255
        if not m.any():
            continue
        sk = cv2.ximgproc.thinning(m, thinningType=cv2.ximgproc.THINNING_ZHANGSUEN) > 0
        ys, xs = np.nonzero(sk)  # raster order: label i + 1 of DIST_LABEL_PIXEL
        if not len(ys):
            continue
        _, lab = cv2.distanceTransformWithLabels((~sk).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
        idx = np.clip(lab.astype(np.int64) - 1, 0, len(ys) - 1)
        width = cv2.distanceTransform((m > 0).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        near[k, ..., 0], near[k, ..., 1] = xs[idx], ys[idx]
        half[k] = width[ys, xs][idx]
        widths.append(width[ys, xs])
    return near, half, np.concatenate(widths) if widths else np.zeros(0, np.float32)


def _bone_end(j: int, heads: np.ndarray, kids: list, tails) -> np.ndarray | None:
    """The rest end of joint ``j``'s bone: its one child's head, else its tail, else its children's mean head."""
    if len(kids[j]) == 1:
        return heads[kids[j][0]]
    if tails is not None and np.linalg.norm(np.asarray(tails[j]) - heads[j]) > 1e-9:
        return np.asarray(tails[j], np.float64)
    if kids[j]:
        return heads[kids[j]].mean(0)
    return None


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) distance of points (N, 3) to the segment [a, b]."""
    ab = b - a
    s = np.clip((p - a) @ ab / max(float(ab @ ab), 1e-18), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * ab), axis=1)


def bone_samples(rig, vertices: np.ndarray, chains: list, per_bone: int) -> dict | None:
    """{joint (S,), rest (S, 3), radius (S,), chain (S,)}: ``per_bone`` points along each bone of ``chains`` (lists of
    joints), carried by their joint, with the limb's rest radius about the bone; None without any."""
    parents = np.asarray(rig.parents)
    heads = np.asarray(rig.rest, np.float64)[:, :3, 3]
    kids = children(parents)
    V = np.asarray(vertices, np.float64)
    owner = rig.dense_weights(len(V)).argmax(1)
    frac = (np.arange(per_bone) + 0.5) / per_bone
    out = {"joint": [], "rest": [], "radius": [], "chain": []}
    for c, joints in enumerate(chains):
        for j in joints:
            end = _bone_end(int(j), heads, kids, rig.tails)
            mine = V[owner == j]
            if end is None or len(mine) < 3 or np.linalg.norm(end - heads[j]) < 1e-9:
                continue
            r = float(np.median(_segment_distance(mine, heads[j], end)))
            for f in frac:
                out["joint"].append(int(j))
                out["rest"].append(heads[j] + f * (end - heads[j]))
                out["radius"].append(r)
                out["chain"].append(c)
    if not out["joint"]:
        return None
    return {k: np.asarray(v) for k, v in out.items()}


def medial_chains(art, limbs: list, parents, body_leaves: bool) -> list:
    """The joint lists the term pins: every limb chain (fit/flip.py LimbChain), and with ``body_leaves`` the body
    chains of the articulation model that end in a leaf joint (a tail, a neck and head)."""
    out = [list(map(int, c.joints)) for c in limbs]
    if body_leaves and art is not None:
        has_kid = set(int(p) for p in parents if p >= 0)
        taken = {j for ch in out for j in ch}
        for ch, kind in art.chains:
            if kind == "body" and int(ch[-1]) not in has_kid and not taken.intersection(ch):
                out.append([int(j) for j in ch])
    return out


class MedialPrior:
    """The medial-axis term over bone samples (see the module docstring): ``prior(verts, mats, context, frames,
    render_terms)`` is the sum over the data frames of :meth:`per_frame` (zero in the tracks-only phase unless
    ``pre_phase``); the visibility of each frame's samples is refreshed from the fit's z-buffer every
    ``refresh_every`` gradient evaluations of that frame."""

    name = "medial"
    indexed = True  # fit/objective.py passes the frame indices

    def __init__(self, weight: float, loss_fn, samples: dict, face_chain: np.ndarray, maps: tuple, mcfg, device):
        f32 = dict(device=device, dtype=torch.float32)
        self.weight, self.loss_fn = float(weight), loss_fn
        self.joint = torch.as_tensor(samples["joint"], device=device, dtype=torch.long)
        self.rest = torch.as_tensor(samples["rest"], **f32)
        self.radius = torch.as_tensor(samples["radius"], **f32)
        self.chain = torch.as_tensor(samples["chain"], device=device, dtype=torch.long)
        self.face_chain = np.asarray(face_chain, np.int64)
        self.near = torch.as_tensor(maps[0], device=device)
        self.half = torch.as_tensor(maps[1], device=device)
        self.thin, self.cap, self.min_cap = float(mcfg.thin), float(mcfg.cap), float(mcfg.min_cap_px)
        self.margin, self.pre_phase = float(mcfg.margin_px), bool(mcfg.pre_phase)
        self.every = int(mcfg.refresh_every)
        T, S = int(self.near.shape[0]), int(self.joint.numel())
        self.vis = torch.zeros(T, S, dtype=torch.bool, device=device)
        self.age = np.full(T, -1, np.int64)
        cam = loss_fn.render_cam
        self.focal = float(cam.K[0, 0])
        self.size = float(max(cam.width, cam.height))

    def points(self, mats: torch.Tensor) -> torch.Tensor:
        """(T', S, 3) posed samples for skinning matrices (T', J, 4, 4)."""
        M = mats[:, self.joint]
        return (M[..., :3, :3] @ self.rest[:, :, None])[..., 0] + M[..., :3, 3]

    def __call__(self, verts: torch.Tensor, mats: torch.Tensor, context: int, frames,
                 render_terms: bool = True) -> torch.Tensor:
        if not (render_terms or self.pre_phase):
            return mats.new_zeros(())
        f = torch.as_tensor(frames, device=self.near.device).reshape(-1)[context:]
        mats = mats[context:]
        vis = self.visibility(verts[context:], mats, f)
        return self.per_frame(mats, f, vis).sum()

    def lookup(self, xy: torch.Tensor, frames: torch.Tensor) -> tuple:
        """(T', S) pixel indices (ix, iy) clipped into the image and (T', S) bool: inside it."""
        H, W = int(self.near.shape[1]), int(self.near.shape[2])
        ix, iy = torch.floor(xy[..., 0]).long(), torch.floor(xy[..., 1]).long()
        inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        return ix.clamp(0, W - 1), iy.clamp(0, H - 1), inside

    def per_frame(self, mats: torch.Tensor, frames: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
        """(T',) each frame's mean over samples of (the distance to the nearest skeleton pixel where it counts) /
        the image size."""
        return self.distances(mats, frames, vis)[0]

    def counted_fraction(self, model, params) -> dict:
        """{visible, counted}: the share of all frames' bone samples the fit's z-buffer last showed, and of those the
        term counts (thin mask, skeleton within the cap) for ``params``' motion."""
        with torch.no_grad():
            mats = model.skinning(params.rotations(), params.translations())
            frames = torch.arange(int(mats.shape[0]), device=self.vis.device)
            ok = self.distances(mats, frames, self.vis)[1]
        return {"visible": round(float(self.vis.float().mean()), 4), "counted": round(float(ok.float().mean()), 4)}

    def distances(self, mats: torch.Tensor, frames: torch.Tensor, vis: torch.Tensor) -> tuple:
        """((T',) :meth:`per_frame`, (T', S) bool: the samples it counts)."""
        from ..render import project

        xy, z = project(self.points(mats), self.loss_fn.render_cam)
        with torch.no_grad():
            ix, iy, inside = self.lookup(xy, frames)
            fr = frames[:, None].expand_as(ix)
            q = self.near[fr, iy, ix].to(xy.dtype) + 0.5
            half = self.half[fr, iy, ix].to(xy.dtype)
            r_px = self.radius * self.focal / z.detach().clamp_min(1e-6)
            d0 = (xy.detach() - q).norm(dim=-1)
            cap = torch.clamp_min(self.cap * r_px, self.min_cap)
            ok = inside & (z > 0) & (q[..., 0] >= 0) & vis & (half <= self.thin * r_px) & (d0 <= cap)
        # no pull within ``margin_px`` (the skeleton's pixel grid, its wiggle at bone ends), then quadratic for half
        # a pixel and linear beyond
        d = torch.relu(torch.sqrt(((xy - q) ** 2).sum(-1) + 1e-12) - self.margin)
        d = torch.sqrt(d ** 2 + 0.25) - 0.5
        return (ok.to(d.dtype) * d).sum(1) / (max(1, int(d.shape[1])) * self.size), ok

    def visibility(self, verts: torch.Tensor, mats: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
        """(T', S) bool: the fit's z-buffer shows the sample's own limb at its pixel; frames never computed, and
        while a gradient is taken those computed ``refresh_every`` evaluations ago, are rendered again."""
        from ..render import project

        fi = frames.cpu().numpy()
        grad = torch.is_grad_enabled()
        stale = (self.age[fi] < 0) | ((self.age[fi] >= self.every) if grad else False)
        if stale.any():
            sel = torch.as_tensor(np.nonzero(stale)[0], device=frames.device)
            with torch.no_grad():
                _, fid = self.loss_fn.coverage(verts[sel].detach())
                xy, _ = project(self.points(mats[sel].detach()), self.loss_fn.render_cam)
                ix, iy, inside = self.lookup(xy, frames[sel])
                ix, iy, inside = ix.cpu().numpy(), iy.cpu().numpy(), inside.cpu().numpy()
                face = fid[np.arange(len(fid))[:, None], iy, ix]
                owner = np.where(face >= 0, self.face_chain[np.clip(face, 0, None)], -2)
                seen = inside & (owner == self.chain.cpu().numpy()[None])
                self.vis[frames[sel]] = torch.as_tensor(seen, device=self.vis.device)
            self.age[fi[stale]] = 0
        if grad:
            self.age[fi] += 1
        return self.vis[frames]


def _face_chains(rig, mesh, chains: list) -> np.ndarray:
    """(F,) the index into ``chains`` of the chain owning each face (the joint with the most skin weight over its
    corners), -1 for the rest of the body."""
    owner = rig.face_joints(mesh.faces, mesh.n_vertices)
    joint_chain = np.full(rig.n_joints, -1, np.int64)
    for c, joints in enumerate(chains):
        joint_chain[np.asarray(joints, np.int64)] = c
    return joint_chain[owner]


def medial_prior(rig, mesh, loss_fn, art, limbs: list, mcfg, device) -> tuple:
    """(MedialPrior or None, report note {enabled, note, chains, samples, thin_fraction}) (``stage1.medial``)."""
    note = {"enabled": False, "note": "", "chains": 0, "samples": 0, "thin_fraction": None}
    if not mcfg.enabled or mcfg.weight <= 0:
        note["note"] = "off (stage1.medial.enabled = false)" if not mcfg.enabled else "off: its weight is 0"
        return None, note
    if not hasattr(loss_fn, "masks") or not hasattr(loss_fn, "coverage"):
        note["note"] = "off: the loss has no reference masks"
        return None, note
    chains = medial_chains(art, limbs, rig.parents, bool(mcfg.body_leaves))
    smp = bone_samples(rig, mesh.vertices, chains, int(mcfg.samples)) if chains else None
    if smp is None:
        note["note"] = "off: the rig has no limb chains"
        return None, note
    from ..render import project

    maps = skeleton_maps(loss_fn.masks.detach().cpu().numpy())
    with torch.no_grad():
        _, z = project(torch.as_tensor(smp["rest"], dtype=torch.float32, device=device), loss_fn.render_cam)
    r_px = float(np.median(smp["radius"] * float(loss_fn.render_cam.K[0, 0]) / np.maximum(z.cpu().numpy(), 1e-6)))
    thin = float(np.mean(maps[2] <= mcfg.thin * r_px)) if len(maps[2]) else 0.0
    note.update(chains=len(chains), samples=int(len(smp["joint"])), thin_fraction=round(thin, 3),
                rest_radius_px=round(r_px, 2))
    if thin < mcfg.min_thin:
        note["note"] = (f"off: the masks have no thin parts ({thin:.1%} of the skeleton within {mcfg.thin:g} x the "
                        f"limbs' projected radius {r_px:.1f} px < {mcfg.min_thin:.0%})")
        return None, note
    note.update(enabled=True, note=f"{len(chains)} chains, {len(smp['joint'])} bone samples, {thin:.0%} of the "
                f"skeleton thin (limb radius {r_px:.1f} px)")
    return MedialPrior(mcfg.weight, loss_fn, smp, _face_chains(rig, mesh, chains), maps, mcfg, device), note
