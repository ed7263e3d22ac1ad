"""Articulation model of a rig: which joints are limbs, hinges, body segments, feet, from geometry alone.

Works for any rig (heuristic, file, learned): only the joint tree, the rest frames, the skin weights and the mesh's
mirror plane are read, never joint names.  Up is +Z (the engine's world).

* **Chains**: the tree cut at the root and at every joint with two or more children; a chain runs from a child of
  such a joint through single-child joints to a leaf or to the next branching joint.
* **Limbs**: a chain off the mesh's mirror plane (its joints' mean offset across it more than ``off_plane`` x the
  diagonal) whose parent chain is on the plane starts a limb; off-plane chains below it on the same side (toes)
  belong to it.  A limb whose lowest point lies below its start by more than half their distance is a **leg**; any
  other limb (an arm held out, a wing, a fin) is **lateral** and stays free.
* **Body** chains are the rest: on the plane (spine, neck, head, tail) or between branchings.  Without a mirror plane
  (a coiled snake, a round mesh) every non-root chain is body.
* Joint kinds: ``root`` (free), ``limb_upper`` (the first ``upper_joints`` of a leg: flexion about the hinge axis,
  bounded abduction and twist), ``limb_hinge`` (the rest of a leg: one angle about the hinge axis), ``body``
  (bounded bend about both axes across the bone, bounded twist), ``free`` (lateral limbs).
* Hinge axis of a leg joint: the body's left-right axis (the mirror plane's normal) made perpendicular to the bone.
* **Feet**: the lowest skinned vertex of each leg (among the vertices whose strongest weight is one of its joints),
  when it lies within ``foot_tol`` x the diagonal of the rest ground (the lowest rest vertex); attached to that
  vertex's strongest joint.
* **Mirror twins**: leg chains whose ends mirror onto each other across the plane.

The rotation basis of each joint (columns: hinge/flexion axis, bone (twist) axis, the third axis) is expressed in the
joint's rest frame, the frame its stage-1 rotation acts in (records.py: ``local = rest_local @ [R | t]``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..kinematics import nearest_rotation

KINDS = ("root", "limb_upper", "limb_hinge", "body", "free")


@dataclass
class Articulation:
    """Per joint kind, rotation basis (J, 3, 3) and limits (J, 3) radians (inf = free), plus legs, feet and twins."""

    kinds: list
    basis: np.ndarray  # (J, 3, 3) columns: hinge/flexion axis, bone axis (twist), third axis, in the rest frame
    limits: np.ndarray  # (J, 3) per-axis bound in radians; 0 = locked; inf = unbounded (joint keeps its 6D rotation)
    chains: list = field(default_factory=list)  # (joint ids proximal -> distal, "leg" | "lateral" | "body")
    feet: list = field(default_factory=list)  # (leg chain index, attached joint, rest point (3,))
    twins: dict = field(default_factory=dict)  # leg chain index -> its mirror twin's chain index
    lateral: np.ndarray | None = None  # (3,) the mirror plane's normal, None without one
    ground: float = 0.0  # rest ground height (lowest rest vertex z)
    note: str = ""

    @property
    def bounded(self) -> np.ndarray:
        """(J,) bool: the joints whose rotation is reparametrised by bounded angles."""
        return np.isfinite(self.limits).all(1)

    def counts(self) -> dict:
        return {k: int(sum(1 for x in self.kinds if x == k)) for k in KINDS}


def children(parents) -> list:
    """Per joint, the list of its child joints (``parents[j]`` < 0 for roots)."""
    kids = [[] for _ in range(len(parents))]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


def chains_of(parents: np.ndarray) -> list:
    """Joint chains of a tree (parents[j] < j): lists of joints from a child of the root or of a branching joint
    through single-child joints to a leaf or to the next branching joint."""
    parents = np.asarray(parents)
    J = len(parents)
    kids = children(parents)
    starts = [j for j in range(J) if parents[j] >= 0 and (parents[parents[j]] < 0 or len(kids[parents[j]]) != 1)]
    out = []
    for s in starts:
        chain = [s]
        while len(kids[chain[-1]]) == 1:
            chain.append(kids[chain[-1]][0])
        out.append(chain)
    return out


def _unit(v: np.ndarray, fallback=None) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return np.asarray(fallback if fallback is not None else v, np.float64)
    return v / n


def bone_directions(heads: np.ndarray, parents: np.ndarray, tails: np.ndarray | None) -> np.ndarray:
    """(J, 3) unit direction of each joint's bone: toward its tail, else its only child, else away from its parent."""
    J = len(heads)
    out = np.zeros((J, 3))
    kids = children(parents)
    for j in range(J):
        d = np.zeros(3)
        if tails is not None:
            d = np.asarray(tails[j], np.float64) - heads[j]
        if np.linalg.norm(d) < 1e-9 and len(kids[j]) == 1:
            d = heads[kids[j][0]] - heads[j]
        if np.linalg.norm(d) < 1e-9 and parents[j] >= 0:
            d = heads[j] - heads[parents[j]]
        out[j] = _unit(d, [0.0, 0.0, 1.0])
    return out


def joint_basis(bone: np.ndarray, lateral: np.ndarray | None) -> np.ndarray:
    """(3, 3) world columns: hinge axis (``lateral`` made perpendicular to the bone), the bone, their cross."""
    b = _unit(bone, [0.0, 0.0, 1.0])
    ref = lateral if lateral is not None else np.array([1.0, 0.0, 0.0])
    h = ref - (ref @ b) * b
    if np.linalg.norm(h) < 0.2:  # the bone runs along the reference axis: any perpendicular
        alt = np.array([0.0, 0.0, 1.0]) if abs(b[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        h = alt - (alt @ b) * b
    h = _unit(h)
    return np.stack([h, b, np.cross(h, b)], 1)


def classify(rig, vertices: np.ndarray, lateral: np.ndarray | None, cfg) -> Articulation:
    """The :class:`Articulation` of ``rig`` over the rest mesh ``vertices`` (``cfg``: fit.config.ArticulationConfig)."""
    V = np.asarray(vertices, np.float64)
    parents = np.asarray(rig.parents)
    J = len(parents)
    heads = np.asarray(rig.rest, np.float64)[:, :3, 3]
    bones = bone_directions(heads, parents, rig.tails)
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    centre = V.mean(0)
    lat = None if lateral is None else _unit(np.asarray(lateral, np.float64))
    chain_list = chains_of(parents)
    owner_chain = {j: c for c, ch in enumerate(chain_list) for j in ch}
    side = []  # -1 / +1: the chain lies off the mirror plane on that side; 0: on it (or no plane)
    for ch in chain_list:
        off = float(np.mean((heads[ch] - centre) @ lat)) if lat is not None else 0.0
        side.append(int(np.sign(off)) if abs(off) > cfg.off_plane * diag else 0)
    limb_of = [-1] * len(chain_list)  # the first chain of the limb each chain belongs to (-1: body)
    for c, ch in enumerate(chain_list):
        pc = owner_chain.get(int(parents[ch[0]]))
        if side[c] != 0:
            limb_of[c] = limb_of[pc] if pc is not None and limb_of[pc] >= 0 and side[pc] == side[c] else c
    ends = heads if rig.tails is None else np.concatenate([heads, np.asarray(rig.tails, np.float64)])
    chains = []
    for c, ch in enumerate(chain_list):
        kind = "body"
        if limb_of[c] >= 0:
            members = [j for k, cc in enumerate(chain_list) if limb_of[k] == limb_of[c] for j in cc]
            pts = ends[np.concatenate([members, np.asarray(members) + (J if rig.tails is not None else 0)])]
            d = pts[np.argmin(pts[:, 2])] - heads[chain_list[limb_of[c]][0]]
            L = max(float(np.linalg.norm(d)), 1e-12)
            kind = "leg" if d[2] < -0.5 * L else "lateral"
        chains.append((ch, kind, limb_of[c]))
    # a body carried by legs bends little per spine segment; a limbless body (a snake, a worm, a column) moves by
    # bending its whole length, so without legs the body joints stay free
    n_legs = sum(1 for c, (_, k, limb) in enumerate(chains) if k == "leg" and limb == c)
    trunk = "body" if n_legs else "free"
    kinds = ["root" if p < 0 else trunk for p in parents]
    limits = np.full((J, 3), np.inf)
    basis = np.broadcast_to(np.eye(3), (J, 3, 3)).copy()
    rad = math.radians
    for c, (ch, kind, limb) in enumerate(chains):
        for i, j in enumerate(ch):
            if kind == "leg":  # the limb's first chain starts with its upper joints; toes and the rest are hinges
                kinds[j] = "limb_upper" if (i < cfg.upper_joints and limb == c) else "limb_hinge"
            elif kind == "lateral":
                kinds[j] = "free"
            else:
                kinds[j] = trunk
    for j in range(J):
        k = kinds[j]
        if k == "limb_upper":
            limits[j] = [rad(cfg.flex_deg), rad(cfg.upper_twist_deg), rad(cfg.upper_abduction_deg)]
        elif k == "limb_hinge":
            limits[j] = [rad(cfg.flex_deg), rad(cfg.hinge_off_axis_deg), rad(cfg.hinge_off_axis_deg)]
        elif k == "body":
            limits[j] = [rad(cfg.body_bend_deg), rad(cfg.body_twist_deg), rad(cfg.body_bend_deg)]
        if np.isfinite(limits[j]).all():
            basis[j] = nearest_rotation(rig.rest[j]).T @ joint_basis(bones[j], lat)
    art = Articulation(kinds, basis, limits, [(ch, k) for ch, k, _ in chains], lateral=lat, ground=float(V[:, 2].min()))
    art.feet = find_feet(rig, V, chains, cfg.foot_tol * diag)
    art.twins = mirror_twins(heads, chains, lat, centre, 0.1 * diag)
    c = art.counts()
    art.note = (f"{n_legs} legs, {len(art.feet)} feet on the rest ground, "
                f"{c['limb_hinge']} hinge, {c['limb_upper']} upper-limb, {c['body']} body, {c['free']} free joints"
                + ("" if lat is not None else " (no mirror plane: no limbs)")
                + ("" if n_legs else "; no legs: the body bends freely"))
    return art


def find_feet(rig, V: np.ndarray, chains: list, tol: float) -> list:
    """(limb's first chain, attached joint, rest point) of each leg's lowest skinned vertex within ``tol`` of the
    ground; ``chains``: (joints, kind, limb's first chain)."""
    W = rig.dense_weights(len(V))
    owner = W.argmax(1)
    ground = float(V[:, 2].min())
    feet = []
    for c, (_, kind, limb) in enumerate(chains):
        if kind != "leg" or limb != c:
            continue
        joints = [j for ch, _, lb in chains if lb == c for j in ch]
        mine = np.nonzero(np.isin(owner, joints))[0]
        if not len(mine):
            continue
        v = int(mine[np.argmin(V[mine, 2])])
        if V[v, 2] - ground <= tol:
            feet.append((c, int(owner[v]), V[v].copy()))
    return feet


def mirror_twins(heads: np.ndarray, chains: list, lat, centre: np.ndarray, tol: float) -> dict:
    """Leg (first chain index) -> the leg whose first chain's end is nearest the mirror image of its own (within
    ``tol``); ``chains``: (joints, kind, limb's first chain)."""
    if lat is None:
        return {}
    legs = [c for c, (_, k, limb) in enumerate(chains) if k == "leg" and limb == c]
    ends = {c: heads[chains[c][0][-1]] for c in legs}
    out = {}
    for c in legs:
        m = ends[c] - 2 * ((ends[c] - centre) @ lat) * lat
        best = min(((float(np.linalg.norm(ends[o] - m)), o) for o in legs if o != c), default=(np.inf, -1))
        if best[0] < tol:
            out[c] = best[1]
    return out
