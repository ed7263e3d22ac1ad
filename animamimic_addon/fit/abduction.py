"""Paired limbs abduct alike (``stage1.abduction``): a limb the mask cannot place follows its twin's sideways lift.

From one view a limb's outline fixes its direction up to a slide along the viewing ray.  Seen from the front
quarter (the benchmark's 60 degrees), that slide mostly moves the limb sideways, out of the body's sagittal plane:
an arm that hangs at the side and swings back projects about where the same arm held out toward the camera does.
Where the limb is seen against the background its silhouette pins it; where it is seen against the body (the near
arm in front of the torso) the mask says nothing about it, and the fit keeps the side nearer its T- or A-shaped rest
pose (benchmarks/limb_diag.py: CesiumMan's near arm 50 degrees out of the sagittal plane against 16 true, its far
twin, outlined against the background, within 4 of the truth).  Walking, running, jumping, galloping and flapping
bodies swing their paired limbs forward and back in phase or in antiphase, but lift them out to the side alike.

* **Pairs** (fit/gait.py :func:`chain_pairs`): the limb chains of the articulation model (fit/flip.py ``limb_chains``:
  legs and lateral limbs) whose rest joints mirror onto each other across the mesh's mirror plane.
* **Abduction** of a chain (:meth:`AbductionPrior.abduction`): the angle between its axis (its root joint to the
  skin-weighted centroid of its joints) and the body's sagittal plane, measured in the frame of the joint it hangs
  from (its trunk segment: a leaning or turning body does not change it), positive away from the body's side.
* **Blindness** (:func:`mask_blindness`): per chain and frame, the share of its visible track points (a track's face
  belongs to the joint with the most skin weight over its corners) that lie deeper inside the reference mask than
  ``interior`` x the mask's bounding-box diagonal: seen against the body, not along an outline; 1 where none of its
  points is seen (hidden behind the body).
* **Term**: mean over pairs, both ways, and frames of ``blind_a(t) (1 - blind_b(t)) (d_a(t) - d_b(t))^2`` with
  ``d = s(t) - s(rest)`` each chain's change of abduction from the rest pose (the rest offsets differ where the
  rig's two sides do) and the twin's side ``d_b`` a target without gradient: a blind limb is pulled toward its seen
  twin's lift, a seen limb is left to its data.  A clip prior, evaluated once per iteration on every frame's skinning
  matrices.  Off by itself without a mirror plane, mirror pairs of limbs, legs (a body without legs: its side
  chains are coils of a bending body), tracks or masks.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .gait import chain_pairs


@dataclass
class AbductionPrior:
    """The twins' abduction term (module docstring) for the pairs ``pairs`` (P, 2) of chain slots."""

    weight: float
    roots: torch.Tensor  # (C,) each chain's root joint
    trunks: torch.Tensor  # (C,) the joint each chain hangs from (its root's parent)
    rest_heads: torch.Tensor  # (C, 3) the root joints' rest positions
    members: torch.Tensor  # (C, J) each chain's joints' share of its skin weight (0 off the chain), rows summing to 1
    outward: torch.Tensor  # (C, 3) the lateral axis signed toward each chain's side
    rest: torch.Tensor  # (C,) each chain's abduction at the rest pose
    pairs: torch.Tensor  # (P, 2) twin chain slots, each pair in both orders: (pulled, target)
    pull: torch.Tensor  # (T, P) blind(pulled) x (1 - blind(target)) per frame

    name = "abduction"

    def abduction(self, model, mats: torch.Tensor) -> torch.Tensor:
        """(T, C) each chain's abduction (its axis' angle out of the sagittal plane in its trunk's frame, radians) for
        skinning matrices (T, J, 4, 4)."""
        parts, _ = model.part_centroids(mats)  # (T, J, 3)
        centre = torch.einsum("cj,tjk->tck", self.members, parts)
        M = mats[:, self.roots]
        head = (M[..., :3, :3] @ self.rest_heads[..., None])[..., 0] + M[..., :3, 3]
        trunk = mats[:, self.trunks, :3, :3]  # the trunk segment's rotation from the rest pose
        v = torch.einsum("tcba,tcb->tca", trunk, centre - head)  # the axis back in the trunk's rest frame
        side = (v * self.outward).sum(-1)
        sagittal = (v - side[..., None] * self.outward).norm(dim=-1)
        return torch.atan2(side, sagittal.clamp_min(1e-9))

    def __call__(self, model, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        d = self.abduction(model, mats) - self.rest
        gap = d[:, self.pairs[:, 0]] - d[:, self.pairs[:, 1]].detach()
        return (self.pull * gap ** 2).mean()


def mask_blindness(rig, mesh, reference, chains: list, interior: float) -> np.ndarray | None:
    """(T, C) per frame the share of each chain's visible track points deeper inside the reference mask than
    ``interior`` x the mask's bounding-box diagonal (1 where none is seen); None without tracks or masks."""
    from scipy import ndimage

    from .gait import track_joints

    masks, tracks, vis = reference.masks, reference.tracks, reference.track_vis
    if masks is None or tracks is None or vis is None or np.asarray(tracks).shape[1] == 0:
        return None
    owner = track_joints(rig, mesh.faces, mesh.n_vertices, reference.track_face)
    T, H, W = masks.shape
    out = np.ones((T, len(chains)))
    for t in range(T):
        m = masks[t] > 0.5
        if not m.any():
            continue
        ys, xs = np.nonzero(m)
        depth = ndimage.distance_transform_edt(m)
        lim = interior * float(np.hypot(np.ptp(xs) + 1, np.ptp(ys) + 1))
        xy = np.round(np.asarray(tracks[t], np.float64)).astype(np.int64)
        inside = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
        deep = np.zeros(len(xy), bool)
        deep[inside] = depth[xy[inside, 1], xy[inside, 0]] > lim
        seen = np.asarray(vis[t]) > 0.5
        for c, ch in enumerate(chains):
            pts = seen & np.isin(owner, ch.joints)
            if pts.any():
                out[t, c] = float(deep[pts].mean())
    return out


def chain_members(rig, chains: list, n_vertices: int) -> np.ndarray:
    """(C, J) each chain's joints weighted by their share of the skin weight (its last joint alone where its joints
    carry none), rows summing to 1."""
    mass = rig.dense_weights(n_vertices).sum(0)
    out = np.zeros((len(chains), rig.n_joints))
    for c, ch in enumerate(chains):
        w = mass[ch.joints]
        if float(w.sum()) > 1e-12:
            out[c, ch.joints] = w / w.sum()
        else:
            out[c, int(ch.joints[-1])] = 1.0
    return out


def abduction_prior(rig, mesh, reference, model, chains: list, axis, acfg, diag: float, device) -> tuple:
    """(AbductionPrior or None, report note {enabled, note, pairs, blind}) over the limb ``chains`` (fit/flip.py) of
    the rig ``model`` (fit/params.py RigModel), ``axis`` the mirror plane's normal (None: none)."""
    note = {"enabled": False, "note": "", "pairs": []}
    if not acfg.enabled or acfg.weight <= 0:
        note["note"] = "off (stage1.abduction.enabled = false)" if not acfg.enabled else "off: its weight is 0"
        return None, note
    if axis is None:
        note["note"] = "off: the mesh has no single mirror plane"
        return None, note
    if not any(ch.kind == "leg" for ch in chains):
        note["note"] = "off: the rig has no legs" + (" (its side chains bend with the body)" if chains else "")
        return None, note
    V = np.asarray(mesh.vertices, np.float64)
    centre = V.mean(0)
    pairs = chain_pairs(chains, rig.heads, axis, centre, diag, float(acfg.pair_tol))
    names = list(rig.names)
    note["pairs"] = [[names[chains[p.a].root], names[chains[p.b].root]] for p in pairs]
    if not pairs:
        note["note"] = "off: no mirror pairs of limb chains" + ("" if chains else " (the rig has no limbs)")
        return None, note
    used = sorted({c for p in pairs for c in (p.a, p.b)})
    slot = {c: k for k, c in enumerate(used)}
    sub = [chains[c] for c in used]
    blind = mask_blindness(rig, mesh, reference, sub, float(acfg.interior))
    if blind is None:
        note["note"] = "off: no tracks or masks to tell a limb seen against the body"
        return None, note
    order = [(slot[p.a], slot[p.b]) for p in pairs] + [(slot[p.b], slot[p.a]) for p in pairs]
    pull = np.stack([blind[:, a] * (1.0 - blind[:, b]) for a, b in order], 1)
    n = np.asarray(axis, np.float64) / max(float(np.linalg.norm(axis)), 1e-12)
    heads = np.asarray(rig.heads, np.float64)
    side = np.array([np.sign(float(np.mean((heads[ch.joints] - centre) @ n))) or 1.0 for ch in sub])
    t = lambda a, dt=torch.float32: torch.as_tensor(np.asarray(a), dtype=dt, device=device)  # noqa: E731
    roots = [int(ch.root) for ch in sub]
    trunks = [int(rig.parents[r]) for r in roots]
    prior = AbductionPrior(float(acfg.weight), t(roots, torch.long), t(trunks, torch.long), t(heads[roots]),
                           t(chain_members(rig, sub, len(V))), t(side[:, None] * n[None]), t(np.zeros(len(sub))),
                           t(order, torch.long), t(pull))
    eye = torch.eye(4, dtype=torch.float32, device=device).expand(1, rig.n_joints, 4, 4)
    with torch.no_grad():
        prior.rest = prior.abduction(model, eye)[0]
    note.update(enabled=True, note=f"{len(pairs)} limb pairs", blind={names[c.root]: round(float(blind[:, k].mean()), 3)
                                                                      for k, c in enumerate(sub)})
    return prior, note
