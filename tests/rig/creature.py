"""Procedural test creatures (Z up, metres): a quadruped made of capsules, as a soup or a union."""
from __future__ import annotations

import numpy as np
import trimesh

# (start, end, radius): body, 4 legs, neck, head, tail.  Leaves: 4 feet, head, tail.
PARTS = [
    ((-0.40, 0.0, 0.60), (0.40, 0.0, 0.60), 0.15),
    ((0.30, 0.12, 0.55), (0.30, 0.12, 0.05), 0.06),
    ((0.30, -0.12, 0.55), (0.30, -0.12, 0.05), 0.06),
    ((-0.30, 0.12, 0.55), (-0.30, 0.12, 0.05), 0.06),
    ((-0.30, -0.12, 0.55), (-0.30, -0.12, 0.05), 0.06),
    ((0.40, 0.0, 0.65), (0.60, 0.0, 0.90), 0.07),
    ((0.62, 0.0, 0.93), (0.78, 0.0, 0.97), 0.10),
    ((-0.45, 0.0, 0.62), (-0.95, 0.0, 0.72), 0.045),
]
N_ENDS = 6


def capsule(a, b, r, count=(12, 16)) -> trimesh.Trimesh:
    a, b = np.asarray(a, float), np.asarray(b, float)
    h = float(np.linalg.norm(b - a))
    m = trimesh.creation.capsule(height=h, radius=r, count=list(count))
    z = (b - a) / h
    T = trimesh.geometry.align_vectors([0, 0, 1], z)
    m.apply_transform(T)
    m.apply_translation((a + b) / 2)
    return m


def soup(parts=PARTS, drop=0.002, seed=0) -> trimesh.Trimesh:
    """Overlapping capsules as one triangle soup (self-intersecting, a few faces deleted)."""
    ms = [capsule(*p) for p in parts]
    m = trimesh.util.concatenate(ms)
    rng = np.random.default_rng(seed)
    keep = rng.random(len(m.faces)) > drop
    return trimesh.Trimesh(m.vertices, m.faces[keep], process=False)


def _seg_dist(P, a, b):
    a, b = np.asarray(a), np.asarray(b)
    ab = b - a
    t = np.clip(((P - a) @ ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(P - (a + t[:, None] * ab), axis=1)


def union(parts=PARTS, pitch=0.02, smooth=10) -> trimesh.Trimesh:
    """Watertight single-component union: boundary faces of the voxelised SDF union, smoothed."""
    lo = np.min([np.minimum(a, b) - r for a, b, r in parts], 0) - 2 * pitch
    hi = np.max([np.maximum(a, b) + r for a, b, r in parts], 0) + 2 * pitch
    ax = [np.arange(l, h, pitch) for l, h in zip(lo, hi)]
    G = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
    P = G.reshape(-1, 3)
    sdf = np.min([_seg_dist(P, a, b) - r for a, b, r in parts], 0).reshape(G.shape[:3])
    m = _boundary_mesh(sdf < 0, lo, pitch)
    trimesh.smoothing.filter_taubin(m, iterations=smooth)
    return m


def _boundary_mesh(occ, lo, pitch) -> trimesh.Trimesh:
    """Quads between occupied and empty voxels, split into triangles, vertices merged."""
    occ = np.pad(occ, 1)
    faces, verts = [], []
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]])
    quads = {  # axis, sign -> corner ids (outward CCW)
        (0, 1): [1, 2, 6, 5], (0, -1): [0, 4, 7, 3], (1, 1): [3, 7, 6, 2], (1, -1): [0, 1, 5, 4],
        (2, 1): [4, 5, 6, 7], (2, -1): [0, 3, 2, 1]}
    for (axis, sign), cid in quads.items():
        sh = np.roll(occ, -sign, axis=axis)
        ijk = np.argwhere(occ & ~sh)
        q = ijk[:, None, :] + corners[cid][None]
        verts.append(q.reshape(-1, 3))
        base = sum(len(v) for v in verts[:-1])
        idx = base + np.arange(len(ijk) * 4).reshape(-1, 4)
        faces.append(np.concatenate([idx[:, [0, 1, 2]], idx[:, [0, 2, 3]]]))
    V = (np.concatenate(verts) - 1.5) * pitch + lo + 0.5 * pitch
    m = trimesh.Trimesh(V, np.concatenate(faces), process=True)
    return m


def plates(n=300, seed=0, size=0.03) -> trimesh.Trimesh:
    """n small boxes sunk halfway into the body surface ('scales'), each a loose piece."""
    rng = np.random.default_rng(seed)
    a, b, r = PARTS[0]
    ms = []
    for _ in range(n):
        x = rng.uniform(a[0] + 0.05, b[0] - 0.05)
        th = rng.uniform(0.2, np.pi - 0.2)  # upper half of the body
        c = np.array([x, r * np.cos(th), a[2] + r * np.sin(th)])
        box = trimesh.creation.box([size, size, size * 0.5])
        box.apply_transform(trimesh.geometry.align_vectors([0, 0, 1], [0, np.cos(th), np.sin(th)]))
        box.apply_translation(c)
        ms.append(box)
    return trimesh.util.concatenate(ms)


def plated(n=300) -> trimesh.Trimesh:
    s = soup()
    return trimesh.util.concatenate([s, plates(n)])
