"""Bone-heat skin weights (Baran & Popovic 2007) with the fallbacks generated meshes need.

Solve ``(L + M H) w_j = M H p_j`` on the surface with the robust (non-manifold) Laplacian.
``H_i = 1 / d_i^2`` where ``d_i`` is Blender's normal-aware distance
``|v - q| / (0.5 (cos(n, v - q) + 1.001))`` to the nearest *visible* bone (ties within 1e-4
split ``p`` evenly).  Fallbacks: a vertex that sees no bone is weakly pulled to its nearest
bone (so no component is singular); vertices in no face take the nearest bone; every small
loose piece gets one (area-weighted mean) weight vector so it moves rigidly; weights below
``min_weight`` are dropped, the top ``k`` kept and renormalised.  Big meshes are solved on a
decimated proxy and the weights moved back by barycentric interpolation at the closest point.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.sparse.linalg import splu


def bone_segments(heads: np.ndarray, parents: np.ndarray, tails: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                      np.ndarray]:
    """Skinning segments (owner joint, start, end): joint -> each child, and leaf joint -> its tail."""
    J = len(heads)
    owner, A, B = [], [], []
    has_child = np.zeros(J, bool)
    for j in range(J):
        p = int(parents[j])
        if p >= 0:
            owner.append(p)
            A.append(heads[p])
            B.append(heads[j])
            has_child[p] = True
    for j in range(J):
        if not has_child[j]:
            owner.append(j)
            A.append(heads[j])
            B.append(tails[j] if tails is not None else heads[j])
    return np.array(owner, np.int64), np.array(A, np.float64).reshape(-1, 3), np.array(B, np.float64).reshape(-1, 3)


def vertex_normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (zero for isolated vertices)."""
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    N = np.zeros_like(V)
    for k in range(3):
        np.add.at(N, F[:, k], fn)
    n = np.linalg.norm(N, axis=1, keepdims=True)
    return np.where(n > 0, N / np.maximum(n, 1e-300), 0.0)


def point_segment_distance(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (N, S) and offset vectors P - closest point (N, S, 3) from points to segments."""
    AB = B - A  # (S, 3)
    L2 = np.maximum((AB * AB).sum(1), 1e-300)
    t = np.clip(((P[:, None, :] - A[None]) * AB[None]).sum(-1) / L2, 0, 1)
    D = P[:, None, :] - (A[None] + t[..., None] * AB[None])
    return np.linalg.norm(D, axis=-1), D


def visibility(V: np.ndarray, F: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(N, S) bool: the segment from each vertex's projection on bone s to the vertex misses the mesh."""
    import igl.embree

    Vc = np.ascontiguousarray(V, np.float64)
    Fc = np.ascontiguousarray(F, np.int64)
    out = np.zeros((len(V), len(A)), bool)
    for s in range(len(A)):
        out[:, s] = igl.embree.bone_visible(Vc, Fc, np.ascontiguousarray(A[s]), np.ascontiguousarray(B[s]))
    return out


def heat_weights(V: np.ndarray, F: np.ndarray, owner: np.ndarray, A: np.ndarray, B: np.ndarray, n_joints: int,
                 use_visibility: bool = True, fallback: float = 0.05, deadline=None) -> np.ndarray:
    """Dense (N, J) bone-heat weights (not yet truncated) for segments A->B owned by joints ``owner``."""
    import robust_laplacian

    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    N = len(V)
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) or 1.0
    s = 1.0 / diag  # work in unit-diagonal coordinates: scale-free thresholds
    Vn, An, Bn = V * s, A * s, B * s
    dist, off = point_segment_distance(Vn, An, Bn)
    nrm = vertex_normals(Vn, F)
    cos = (off * nrm[:, None, :]).sum(-1) / np.maximum(dist, 1e-12)
    dn = np.maximum(dist, 1e-4) / (0.5 * (cos + 1.001))
    # per-joint distance = min over that joint's segments
    dj = np.full((N, n_joints), np.inf)
    vis = visibility(Vn, F, An, Bn) if use_visibility else np.ones_like(dist, bool)
    if deadline is not None:
        deadline("skin weights (visibility)")
    dvis = np.where(vis, dn, np.inf)
    for j in np.unique(owner):
        sel = owner == j
        dj[:, j] = dvis[:, sel].min(1)
    dmin = dj.min(1)
    seen = np.isfinite(dmin)
    # plain nearest joint for vertices that see none
    dplain = np.full((N, n_joints), np.inf)
    for j in np.unique(owner):
        dplain[:, j] = dist[:, owner == j].min(1)
    near = np.argmin(dplain, 1)
    Pm = np.zeros((N, n_joints))
    ties = np.isfinite(dj) & (dj <= dmin[:, None] * (1 + 1e-4))
    Pm[seen] = ties[seen] / ties[seen].sum(1, keepdims=True)
    Pm[~seen, near[~seen]] = 1.0
    H = np.where(seen, 1.0 / np.maximum(dmin, 1e-4) ** 2,
                 fallback / np.maximum(dplain[np.arange(N), near], 1e-4) ** 2)
    in_face = np.zeros(N, bool)
    in_face[F.ravel()] = True
    W = Pm.copy()
    if F.size and in_face.sum() > 1:
        L, M = robust_laplacian.mesh_laplacian(np.ascontiguousarray(Vn), np.ascontiguousarray(F))
        m = np.asarray(M.diagonal()).copy()
        idx = np.nonzero(in_face)[0]
        L = L.tocsr()[idx][:, idx]
        m = np.maximum(m[idx], 1e-12 * max(m[idx].max(), 1e-30))
        h = H[idx]
        Amat = (L + sparse.diags(m * h + 1e-9 * m)).tocsc()
        rhs = (m * h)[:, None] * Pm[idx]
        if deadline is not None:
            deadline("skin weights (solve)")
        W[idx] = splu(Amat).solve(rhs)
    W = np.clip(np.nan_to_num(W, nan=0.0), 0.0, 1.0)
    bad = W.sum(1) <= 1e-8
    W[bad] = 0
    W[bad, near[bad]] = 1.0
    return W / W.sum(1, keepdims=True)


def components(n_vertices: int, F: np.ndarray) -> np.ndarray:
    """(N,) connected-component id of each vertex (isolated vertices get their own id)."""
    F = np.asarray(F, np.int64)
    if F.size == 0:
        return np.arange(n_vertices)
    r = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    c = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    g = sparse.coo_matrix((np.ones(len(r)), (r, c)), shape=(n_vertices, n_vertices))
    return csgraph.connected_components(g, directed=False)[1]


def rigid_pieces(W: np.ndarray, V: np.ndarray, F: np.ndarray, part_ids: np.ndarray | None,
                 max_piece_frac: float = 0.1) -> tuple[np.ndarray, int]:
    """Give each loose piece smaller than ``max_piece_frac`` x the mesh diagonal its mean weights."""
    V = np.asarray(V, np.float64)
    pid = components(len(V), F) if part_ids is None else np.asarray(part_ids)
    _, pid = np.unique(pid, return_inverse=True)
    k = int(pid.max()) + 1
    if k <= 1:
        return W, 0
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) or 1.0
    lo = np.full((k, 3), np.inf)
    hi = np.full((k, 3), -np.inf)
    np.minimum.at(lo, pid, V)
    np.maximum.at(hi, pid, V)
    small = np.linalg.norm(hi - lo, axis=1) < max_piece_frac * diag
    # vertex areas (one third of incident faces) as averaging weights
    area = np.zeros(len(V))
    if len(F):
        fa = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
        for c in range(3):
            np.add.at(area, F[:, c], fa / 3)
    area = area + 1e-12 * (area.max() + 1e-30)
    sums = np.zeros((k, W.shape[1]))
    np.add.at(sums, pid, W * area[:, None])
    mean = sums / np.bincount(pid, weights=area, minlength=k)[:, None]
    sel = small[pid]
    W = W.copy()
    W[sel] = mean[pid[sel]]
    return W, int(small.sum())


def top_k(W: np.ndarray, k: int = 4, min_weight: float = 0.025) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) indices and renormalised weights of the k largest weights, those below min_weight dropped."""
    N, J = W.shape
    k = min(k, J)
    idx = np.argsort(-W, axis=1)[:, :k]
    w = np.take_along_axis(W, idx, 1)
    w = np.where(w >= min_weight, w, 0.0)
    w[:, 0] = np.maximum(w[:, 0], 1e-12)  # the largest always survives
    w = w / w.sum(1, keepdims=True)
    idx = np.where(w > 0, idx, 0)
    if k < 4:  # keep a fixed width for exporters
        pad = 4 - k
        idx = np.concatenate([idx, np.zeros((N, pad), np.int64)], 1)
        w = np.concatenate([w, np.zeros((N, pad))], 1)
    return idx.astype(np.int64), w.astype(np.float32)


def decimate(V: np.ndarray, F: np.ndarray, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """A proxy with at most about ``max_faces`` faces (fast_simplification), or the input."""
    if len(F) <= max_faces:
        return V, F
    import fast_simplification

    Vd, Fd = fast_simplification.simplify(np.asarray(V, np.float32), np.asarray(F, np.int64),
                                          target_reduction=1.0 - max_faces / len(F))
    return np.asarray(Vd, np.float64), np.asarray(Fd, np.int64)


def closest_barycentric(Vsrc: np.ndarray, Fsrc: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(face index (N,), clipped barycentrics (N, 3) summing to 1) of each point's closest point on the mesh."""
    import igl

    Vs = np.ascontiguousarray(Vsrc, np.float64)
    Fs = np.ascontiguousarray(Fsrc, np.int64)
    _, I, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64), Vs, Fs)
    T = Fs[I]
    bc = igl.barycentric_coordinates(C, Vs[T[:, 0]], Vs[T[:, 1]], Vs[T[:, 2]])
    bc = np.clip(np.nan_to_num(bc, nan=1 / 3), 0, 1)
    return I, bc / np.maximum(bc.sum(1, keepdims=True), 1e-12)


def transfer(Vsrc: np.ndarray, Fsrc: np.ndarray, Wsrc: np.ndarray, P: np.ndarray, hit=None) -> np.ndarray:
    """Weights at points P by barycentric interpolation at their closest point on the source mesh.

    ``hit``: a precomputed ``closest_barycentric(Vsrc, Fsrc, P)``.
    """
    Fs = np.asarray(Fsrc, np.int64)
    if len(Fs) == 0:
        from scipy.spatial import cKDTree

        return Wsrc[cKDTree(np.asarray(Vsrc, np.float64)).query(P)[1]]
    I, bc = hit if hit is not None else closest_barycentric(Vsrc, Fs, P)
    W = (bc[:, :, None] * Wsrc[Fs[I]]).sum(1)
    return W / np.maximum(W.sum(1, keepdims=True), 1e-12)


def weld(V: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """(unique vertices, inverse map) merging vertices closer than ``tol`` x the bbox diagonal (grid snap)."""
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) or 1.0
    key = np.round((V - V.min(0)) / (tol * diag)).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return V[first], inv.reshape(-1)


def clean_faces(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces with three distinct vertices and non-zero area (relative to the bbox)."""
    F = np.asarray(F, np.int64)
    if F.size == 0:
        return F.reshape(0, 3)
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    diag = float(np.linalg.norm(np.ptp(V, axis=0))) or 1.0
    a = np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return F[ok & (a > 1e-14 * diag * diag)]


def skin_mesh(V: np.ndarray, F: np.ndarray, heads: np.ndarray, parents: np.ndarray, tails: np.ndarray,
              part_ids: np.ndarray | None = None, max_faces: int = 30000, k: int = 4, min_weight: float = 0.025,
              rigid_piece_frac: float = 0.1, use_visibility: bool = True, deadline=None
              ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Top-k (indices, weights) of bone heat on the full mesh (proxy-solved when it is big) and stats."""
    V_in = np.asarray(V, np.float64)
    # weld coincident vertices (UV seams, flat shading split glTF vertices): heat must diffuse across
    V, inv = weld(V_in)
    Fc = clean_faces(V, inv[np.asarray(F, np.int64)])
    if part_ids is not None:
        pid = np.zeros(len(V), np.int64)
        pid[inv] = np.asarray(part_ids)
        part_ids = pid
    owner, A, B = bone_segments(np.asarray(heads, np.float64), np.asarray(parents), np.asarray(tails, np.float64))
    J = len(heads)
    Vp, Fp = decimate(V, Fc, max_faces)
    proxy = Vp is not V
    if proxy:
        # decimation keeps vertex ids only for kept vertices: drop unreferenced ones
        used = np.unique(Fp)
        remap = -np.ones(len(Vp), np.int64)
        remap[used] = np.arange(len(used))
        Vp, Fp = Vp[used], remap[Fp]
    W = heat_weights(Vp, Fp, owner, A, B, J, use_visibility=use_visibility, deadline=deadline)
    if proxy:
        W = transfer(Vp, Fp, W, V)
    W, n_rigid = rigid_pieces(W, V, Fc, part_ids, rigid_piece_frac)
    idx, w = top_k(W[inv], k, min_weight)
    return idx, w, {"proxy_vertices": int(len(Vp)), "rigid_pieces": n_rigid, "welded_vertices": int(len(V))}
