"""Depth-flip search: per limb chain, the mirror image of its swing across the image plane, kept where it is lower.

From one view a limb's 2D outline fixes how far it swings out of the image plane, not to which side: the swing
toward the camera and the same swing away project (under weak perspective) onto the same pixels.  Starting from the
rest pose, the gradient of the image terms with respect to the side is about zero (foreshortening is second order at
the image plane), so a limb can settle on the wrong side, with the rest of the fit compensating.  LASR keeps several
hypotheses and the one of lowest energy; here they are per limb chain and per frame:

* **Chains** (:func:`limb_chains`): a limb's root joint (the first joint of a leg or lateral limb of the rig's
  articulation model, rig/articulation.py) and all its descendants.
* **Mirrored hypothesis** (:func:`mirror_rotations`, :func:`flipped_root`): with ``v`` the limb's axis (its root joint
  to the skin-weighted centroid of its joints, posed) and ``N = I - 2 d d^T`` the reflection across the plane through
  the root joint perpendicular to its viewing ray ``d``, the chain turns rigidly about the joint by the rotation ``S``
  taking ``v`` to ``N v``, about the axis ``v x d`` (in the image plane, across the projected limb), by twice the axis'
  out-of-image-plane angle.  ``S`` is the proper rotation nearest the reflection for the limb's axis (a reflection
  itself would mirror the limb's shape, its knees bending the wrong way): a swing toward the camera becomes the same
  swing away, a swing in the image plane is unchanged, and the limb's axis projects (weak perspective) exactly where
  it did.  Only the root joint's rotation changes, ``R' = R Q^-1 S Q`` with ``Q`` the joint's posed world rotation;
  a bounded root joint (fit/params.py) takes the nearest angles its limits allow.
* **Selection** (:func:`best_labels`): every hypothesis (the current fit, then each chain flipped in every frame) is
  evaluated in one batched forward, frame by frame (data terms, joint-angle regulariser and per-frame priors: the
  objective's per-frame part, the caller's ``energy``).  Per chain, the frames to flip minimise that energy plus the
  first-difference smoothness term between consecutive frames (exact for the chain's vertices: the others cancel),
  by dynamic programming over the two labels; a chain flips where that lowers the energy by more than ``margin`` x
  the current per-frame energy.  Where the mirrored axis passes through the image plane the flip is the identity, so
  a chain switches there for free.  The caller (fit/stage1.py) applies all kept flips at once and keeps them only
  where the full objective, clip priors and second differences included, is lower.
* **When**: at fractions ``stage1.flip.at`` of the rendered phase and, where they hold 0, at the start of the
  tracks-only pre-fit too (its energies are the tracks').  The pre-fit adapts the rest of a limb and the body to
  the side the limb starts on; a rigid flip of the root joint of that settled pose (3D nearer the truth, 2D no
  longer as well fitted) rarely beats it, so a limb that starts on the wrong side is turned before then.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import kinematics as kin
from .params import blend_vertices


@dataclass
class LimbChain:
    """A limb's root joint, it and its descendants (sorted), and its kind (``leg`` | ``lateral``)."""

    root: int
    joints: np.ndarray
    kind: str


def descendants(parents, joint: int) -> list:
    """``joint`` and every joint below it (parents[j] < j), sorted."""
    out = {int(joint)}
    for j, p in enumerate(np.asarray(parents)):
        if int(p) in out:
            out.add(j)
    return sorted(out)


def limb_chains(articulation, parents) -> list:
    """:class:`LimbChain` of every limb of an articulation model: each leg or lateral chain whose parent joint is not
    in a limb chain (toes and the rest below belong to it)."""
    if articulation is None:
        return []
    limb_joints = {j for ch, kind in articulation.chains if kind in ("leg", "lateral") for j in ch}
    out = []
    for ch, kind in articulation.chains:
        if kind in ("leg", "lateral") and int(parents[ch[0]]) not in limb_joints:
            out.append(LimbChain(int(ch[0]), np.asarray(descendants(parents, ch[0])), kind))
    return out


def reflection(d: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) reflection ``I - 2 d d^T`` across the plane perpendicular to unit vectors ``d`` (..., 3)."""
    eye = torch.eye(3, dtype=d.dtype, device=d.device)
    return eye - 2 * d[..., :, None] * d[..., None, :]


def out_of_plane_angle(v: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """(...) signed angle (radians) of vectors ``v`` (..., 3) out of the plane perpendicular to unit ``d``, positive
    along ``d`` (away from the camera for a viewing ray)."""
    u = torch.nn.functional.normalize(v, dim=-1, eps=1e-12)
    return torch.asin((u * d).sum(-1).clamp(-1.0, 1.0))


def mirror_rotations(v: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) the rotation taking vectors ``v`` (..., 3) to their mirror images across the plane perpendicular
    to unit ``d``, about the axis ``v x d``; a half turn about an axis perpendicular to ``d`` where ``v`` runs along
    ``d``."""
    u = torch.nn.functional.normalize(v, dim=-1, eps=1e-12)
    w = u - 2 * (u * d).sum(-1, keepdim=True) * d
    k = torch.cross(u, w, dim=-1)
    c = (u * w).sum(-1)[..., None, None]
    K = kin.skew(k)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand(K.shape)
    along = (1 + c) < 1e-6
    S = eye + K + (K @ K) / torch.where(along, torch.ones_like(c), 1 + c)
    # v along d: a half turn about an axis across d (the one nearest the world's horizontal, else X)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=v.dtype, device=v.device).expand(d.shape)
    a = torch.cross(d, up, dim=-1)
    a = torch.where(a.norm(dim=-1, keepdim=True) > 1e-6, a, torch.cross(d, torch.roll(up, 1, -1), dim=-1))
    a = torch.nn.functional.normalize(a, dim=-1, eps=1e-12)
    half = 2 * a[..., :, None] * a[..., None, :] - eye
    return torch.where(along, half, S)


def flipped_root(R: torch.Tensor, Q: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) a joint's rest-local rotation ``R`` after its posed world rotation ``Q`` = (parent frames) R is
    turned by the world rotation ``S`` about the joint: ``R Q^-1 S Q`` (re-orthonormalised)."""
    out = R @ torch.linalg.inv(Q) @ S @ Q
    return kin.rotation_6d_to_matrix(kin.matrix_to_rotation_6d(out))


def limb_axes(G: torch.Tensor, parts: torch.Tensor, share: torch.Tensor, chain: LimbChain) -> torch.Tensor:
    """(T, 3) the chain's axis: its root joint to its joints' skin-weighted centroid (to its last joint without
    skin), for posed joint frames ``G`` (T, J, 4, 4) and :meth:`RigModel.part_centroids` (T, J, 3), (J,)."""
    idx = torch.as_tensor(chain.joints, device=G.device)
    w = share[idx]
    head = G[:, chain.root, :3, 3]
    if float(w.sum()) <= 1e-12:
        return G[:, int(chain.joints[-1]), :3, 3] - head
    return (parts[:, idx] * (w / w.sum())[:, None]).sum(1) - head


@dataclass
class Hypotheses:
    """The current fit and, per tried chain, its root joint's flipped rotation in every frame."""

    chains: list  # the LimbChains tried
    slots: list  # per chain: (parameter, column) holding its root joint's rotation (JointParams.slot)
    values: list  # per chain: (T, 6 or 3) that parameter's flipped values
    alpha: torch.Tensor  # (C, T) each chain axis' out-of-image-plane angle, radians (positive: away from the camera)
    d6: torch.Tensor  # (1 + C, T, J, 6) the hypotheses' 6D parameters
    u: torch.Tensor | None  # (1 + C, T, Jb, 3) their bounded angles

    @property
    def n(self) -> int:
        return int(self.d6.shape[0])


def build_hypotheses(params, model, chains: list, eye: torch.Tensor, min_out: float) -> Hypotheses:
    """:class:`Hypotheses` for the chains whose axis leaves the image plane by at least ``min_out`` radians in some
    frame (the others' flips are about the identity); ``eye`` (3,) the camera centre."""
    with torch.no_grad():
        R, t = params.rotations(), params.translations()
        G = model.globals(R, t)
        parts, share = model.part_centroids(G @ model.rest_inv)
        d6 = params.rot6d.detach()
        u = None if params.bounded is None else params.bounded.u.detach()
        tried, slots, values, alphas, hyp_d6, hyp_u = [], [], [], [], [d6], [u]
        for ch in chains:
            v = limb_axes(G, parts, share, ch)
            d = torch.nn.functional.normalize(G[:, ch.root, :3, 3] - eye, dim=-1, eps=1e-12)
            alpha = out_of_plane_angle(v, d)
            if float(alpha.abs().max()) < min_out:
                continue
            Rj = flipped_root(R[:, ch.root], G[:, ch.root, :3, :3], mirror_rotations(v, d))
            p, col = params.slot(ch.root)
            val = kin.matrix_to_rotation_6d(Rj) if p is params.rot6d else params.bounded.angles_of(Rj, col)
            hd6, hu = d6.clone(), None if u is None else u.clone()
            (hd6 if p is params.rot6d else hu)[:, col] = val
            tried.append(ch), slots.append((p, col)), values.append(val), alphas.append(alpha)
            hyp_d6.append(hd6), hyp_u.append(hu)
        alpha = torch.stack(alphas) if alphas else d6.new_zeros((0, d6.shape[0]))
        return Hypotheses(tried, slots, values, alpha, torch.stack(hyp_d6),
                          None if u is None else torch.stack(hyp_u))


def chain_pair_costs(model, mats: torch.Tensor, chains: list, weight: float, n_frames: int,
                     diag: float) -> torch.Tensor:
    """(C, T-1, 2, 2) the first-difference smoothness term between frames t-1 (label a) and t (label b), keep = 0 /
    flip = 1, on the vertices each chain moves; ``mats`` (1 + C, T, J, 4, 4) the hypotheses' skinning matrices.

    The term of fit/losses.py ``smooth_loss`` (order 1, mean over all vertices, / ``diag``^2, / (T - 1)); vertices
    with no weight on the chain are the same in both labels, so their part (the same in all four) is left out."""
    T = int(mats.shape[1])
    out = mats.new_zeros((len(chains), max(0, T - 1), 2, 2))
    if T < 2 or weight <= 0:
        return out
    scale = weight / (float(model.verts.shape[0]) * float(diag) ** 2 * (n_frames - 1))
    for c, ch in enumerate(chains):
        idx = torch.as_tensor(ch.joints, device=mats.device)
        sub = torch.nonzero(model.weights[:, idx].sum(1) > 0).flatten()
        x = blend_vertices(model.verts[sub], model.weights[sub], torch.stack([mats[0], mats[c + 1]]))  # (2, T, V', 3)
        for a in range(2):
            for b in range(2):
                out[c, :, a, b] = ((x[b, 1:] - x[a, :-1]) ** 2).sum((-1, -2)) * scale
    return out


def label_path(unary: np.ndarray, pair: np.ndarray) -> tuple[np.ndarray, float]:
    """(labels (T,) int, energy) minimising sum_t unary[t, l_t] + sum_t pair[t-1, l_(t-1), l_t] (Viterbi);
    unary (T, K), pair (T-1, K, K) or one (K, K) for every step."""
    T, K = unary.shape
    pair = np.broadcast_to(pair, (max(0, T - 1), K, K))
    cost = unary[0].astype(np.float64).copy()
    back = np.zeros((T, K), np.int64)
    for t in range(1, T):
        step = cost[:, None] + pair[t - 1]  # (from, to)
        back[t] = np.argmin(step, 0)
        cost = step[back[t], np.arange(K)] + unary[t]
    labels = np.zeros(T, np.int64)
    labels[-1] = int(np.argmin(cost))
    for t in range(T - 1, 0, -1):
        labels[t - 1] = back[t, labels[t]]
    return labels, float(cost.min())


def two_label_path(unary: np.ndarray, pair: np.ndarray) -> tuple[np.ndarray, float]:
    """:func:`label_path` of keep (0) / flip (1): (labels (T,) bool, energy); unary (T, 2), pair (T-1, 2, 2)."""
    labels, e = label_path(unary, pair)
    return labels.astype(bool), e


def best_labels(energy: np.ndarray, pair: np.ndarray, margin: float) -> tuple[list, list]:
    """Per chain (labels (T,) bool: the frames to flip, energy gain) from per-frame energies (1 + C, T) of the
    current fit and each chain flipped, and :func:`chain_pair_costs` (C, T-1, 2, 2).  A chain whose best labelling
    gains no more than ``margin`` x the current summed energy keeps every frame."""
    keep_total = float(energy[0].sum())
    labels, gains = [], []
    for c in range(energy.shape[0] - 1):
        unary = np.stack([energy[0], energy[c + 1]], 1)
        lab, e = two_label_path(unary, pair[c])
        gain = float(unary[:, 0].sum() + pair[c][:, 0, 0].sum()) - e
        if not lab.any() or gain <= margin * abs(keep_total):
            lab, gain = np.zeros_like(lab), 0.0
        labels.append(lab)
        gains.append(gain)
    return labels, gains
