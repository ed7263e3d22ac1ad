"""Rig-driven boundary conditions, clusters and skinned targets for the tet mesh.

* Bones are segments from a joint's head to its tail (``Rig.tails``, else the mean of its
  children's heads, else a point at the head).
* Clusters: each tet belongs to the bone nearest its centroid.
* Boundary: within each bone's cluster, the ``frac`` share of its tet vertices nearest the
  bone follow that joint's skinning transform ``global_posed[j] @ inv(rest[j])`` rigidly
  (a vertex claimed by several bones goes to the nearest one); a driven vertex its bone does
  not dominate (own skin weight below ``min_weight``, e.g. the root's segment inside a body
  skinned to the spine) follows its skinned position instead (``follow_targets``).
* Tet-vertex skin weights: hull vertices blend the k nearest surface vertices' weights,
  interior vertices get the harmonic interpolant over the tet edges (top 4 kept), giving the
  LBS target x_skin(t) of every tet vertex: the initial state (relaxed to equilibrium) and a
  Newton initial guess.
"""
from __future__ import annotations

import numpy as np
import torch

from .. import kinematics as kin


def bone_segments(rig) -> tuple[np.ndarray, np.ndarray]:
    """(heads (J, 3), tails (J, 3)) float64 of a records.Rig."""
    heads = rig.heads.astype(np.float64)
    if rig.tails is not None and np.all(np.isfinite(rig.tails)):
        return heads, rig.tails.astype(np.float64)
    tails = heads.copy()
    for j in range(rig.n_joints):
        kids = np.nonzero(rig.parents == j)[0]
        if len(kids):
            tails[j] = heads[kids].mean(0)
    return heads, tails


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, J) distances from points (N, 3) to segments a -> b (J, 3)."""
    ab = b - a
    L2 = np.maximum((ab * ab).sum(-1), 1e-30)
    t = np.clip(((p[:, None] - a[None]) * ab[None]).sum(-1) / L2[None], 0.0, 1.0)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None] - q, axis=-1)


def _chunked_distance(p, a, b, chunk=8192):
    return np.concatenate([segment_distance(p[s:s + chunk], a, b) for s in range(0, len(p), chunk)], 0)


def tet_clusters(tet_verts: np.ndarray, tets: np.ndarray, rig) -> np.ndarray:
    """(M,) index of the bone nearest each tet centroid."""
    a, b = bone_segments(rig)
    cent = tet_verts[tets].mean(1)
    return _chunked_distance(cent, a, b).argmin(1).astype(np.int64)


def boundary_vertices(tet_verts: np.ndarray, tets: np.ndarray, rig, tet_joint: np.ndarray,
                      frac: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertex indices (Nb,), driving joint (Nb,)): per bone, the ``frac`` share of its cluster's
    vertices nearest the bone (at least one vertex per non-empty cluster when frac > 0)."""
    if frac <= 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    a, b = bone_segments(rig)
    N = len(tet_verts)
    D = _chunked_distance(tet_verts, a, b)  # (N, J)
    owner = -np.ones(N, np.int64)
    best = np.full(N, np.inf)
    for j in np.unique(tet_joint):
        verts = np.unique(tets[tet_joint == j])
        n = int(np.ceil(min(frac, 1.0) * len(verts)))
        pick = verts[np.argsort(D[verts, j], kind="stable")[:n]]
        closer = D[pick, j] < best[pick]
        owner[pick[closer]] = j
        best[pick[closer]] = D[pick[closer], j]
    idx = np.nonzero(owner >= 0)[0]
    return idx, owner[idx]


def tet_skin_weights(tet_verts: np.ndarray, surface_vertices: np.ndarray, rig, tets: np.ndarray | None = None,
                     k: int = 4, top: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(skin_index (N, top), skin_weight (N, top)) for tet vertices, from the surface weights.

    Vertices on the tet mesh's hull take an inverse-distance blend of the ``k`` nearest surface
    vertices' weights; with ``tets`` given, interior vertices are then filled by a harmonic
    (graph-Laplacian) interpolation over the tet edges, which avoids the weight jumps (and
    inverted skinned tets) of nearest-surface lookups deep inside the volume.
    """
    from scipy.spatial import cKDTree

    W = rig.dense_weights(len(surface_vertices)).astype(np.float64)
    W = np.where(np.isfinite(W), W, 0.0)
    k = int(min(k, len(surface_vertices)))
    dist, nn = cKDTree(np.asarray(surface_vertices, np.float64)).query(tet_verts, k=k)
    dist, nn = dist.reshape(len(tet_verts), k), nn.reshape(len(tet_verts), k)
    w = 1.0 / np.maximum(dist, 1e-9) ** 2
    w /= w.sum(1, keepdims=True)
    Wt = (w[..., None] * W[nn]).sum(1)  # (N, J)
    if tets is not None:
        Wt = harmonic_fill(Wt, np.asarray(tets, np.int64), len(tet_verts))
    top = int(min(top, Wt.shape[1]))
    idx = np.argsort(-Wt, 1)[:, :top]
    ww = np.clip(np.take_along_axis(Wt, idx, 1), 0.0, None)
    s = ww.sum(1, keepdims=True)
    ww = np.where(s > 0, ww / np.maximum(s, 1e-30), 1.0 / top)
    return idx.astype(np.int64), ww


def harmonic_fill(values: np.ndarray, tets: np.ndarray, n: int) -> np.ndarray:
    """Keep ``values`` (N, C) on hull vertices, replace interior ones by the graph-harmonic interpolant."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    from .tets import boundary_faces

    hull = np.zeros(n, bool)
    hull[np.unique(boundary_faces(tets))] = True
    inner = np.nonzero(~hull)[0]
    if len(inner) == 0 or hull.sum() == 0:
        return values
    e = np.concatenate([tets[:, [a, b]] for a in range(4) for b in range(a + 1, 4)], 0)
    e = np.unique(np.sort(e, 1), axis=0)
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    L = sp.diags(np.asarray(A.sum(1)).reshape(-1)) - A
    hb = np.nonzero(hull)[0]
    Lii = L[inner][:, inner].tocsc()
    rhs = -(L[inner][:, hb] @ values[hb])
    out = values.copy()
    out[inner] = spla.splu(Lii).solve(np.ascontiguousarray(rhs))
    return out


def skinning_mats(rig, motion, device="cpu") -> torch.Tensor:
    """(T, J, 4, 4) float64 skinning matrices global_posed @ inv(rest) of a Motion on a Rig."""
    dt = torch.float64
    R = torch.as_tensor(motion.rotations, dtype=dt, device=device)
    t = torch.as_tensor(motion.translations, dtype=dt, device=device)
    rest = torch.as_tensor(rig.rest, dtype=dt, device=device)
    rest_local = torch.as_tensor(rig.rest_local(), dtype=dt, device=device)
    G = kin.forward_kinematics(rig.parents, rest_local, R, t)
    return kin.skinning_matrices(G, rest)


def skinned(points: np.ndarray, skin_index, skin_weight, mats: torch.Tensor) -> torch.Tensor:
    """(T, N, 3) LBS of rest points (N, 3) with top-k weights under (T, J, 4, 4) matrices."""
    dev, dt = mats.device, mats.dtype
    return kin.linear_blend_skinning(torch.as_tensor(points, dtype=dt, device=dev),
                                     torch.as_tensor(skin_index, device=dev),
                                     torch.as_tensor(skin_weight, dtype=dt, device=dev), mats)


def rigid_follow(points: np.ndarray, joint: np.ndarray, mats: torch.Tensor) -> torch.Tensor:
    """(T, Nb, 3) points (Nb, 3) moved rigidly by their joint's (T, J, 4, 4) matrix."""
    dev, dt = mats.device, mats.dtype
    p = torch.as_tensor(points, dtype=dt, device=dev)
    M = mats[:, torch.as_tensor(joint, device=dev)]  # (T, Nb, 4, 4)
    return (M[..., :3, :3] @ p[None, :, :, None])[..., 0] + M[..., :3, 3]


def follow_targets(points: np.ndarray, joint: np.ndarray, skin_index: np.ndarray, skin_weight: np.ndarray,
                   mats: torch.Tensor, skinned_traj: torch.Tensor, min_weight: float):
    """((T, Nb, 3) boundary trajectory, (Nb,) bool rigid): rigid by ``joint`` where it holds ``min_weight``
    of the skin weight, else the skinned trajectory ``skinned_traj`` (T, Nb, 3)."""
    own = (np.asarray(skin_weight) * (np.asarray(skin_index) == np.asarray(joint)[:, None])).sum(1)
    rigid = torch.as_tensor(own >= float(min_weight), device=mats.device)
    traj = torch.where(rigid[None, :, None], rigid_follow(points, joint, mats), skinned_traj)
    return traj, rigid
