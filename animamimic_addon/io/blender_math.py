"""Pure-numpy conversion math between engine records and Blender's data model (no bpy).

Frames.  The engine gives each joint a world rest frame ``E`` of any orientation; a Blender
bone has its own rest frame ``W = A @ B`` (armature object matrix ``A`` times
``Bone.matrix_local`` ``B``, Y along the bone, roll about it).  With the constant offset
``D = inv(W) @ E`` the skinning matrices agree (``G @ inv(E) == A @ P @ inv(B) @ inv(A)``)
exactly when a pose bone's ``matrix_basis`` is ``X = D @ M @ inv(D)`` for the engine's
rest-local motion ``M = [R | t]``; the inverse is ``M = inv(D) @ X @ D``.  This holds for
roots and children alike, with Blender's default bone flags (inherit rotation, inherit
scale FULL, local location, not connected).
Camera conversion lives in ``animamimic_addon.render.camera`` (from_blender / to_blender).
"""
from __future__ import annotations

import numpy as np
import torch

from ..kinematics import axis_angle_to_matrix, matrix_to_quaternion, nearest_rotation, quaternion_to_matrix


def orthonormalize(M: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> the nearest rigid transform (polar rotation, same translation)."""
    M = np.asarray(M, np.float64)
    out = np.zeros(M.shape[:-2] + (4, 4))
    out[..., :3, :3] = nearest_rotation(M)
    out[..., :3, 3] = M[..., :3, 3]
    out[..., 3, 3] = 1.0
    return out


def transform_points(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) affine matrix to (..., 3) points."""
    M = np.asarray(M, np.float64)
    return np.asarray(p, np.float64) @ M[:3, :3].T + M[:3, 3]


def transform_normals(M: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Transform (..., 3) normals by the inverse transpose of M's linear part and renormalise."""
    N = np.linalg.inv(np.asarray(M, np.float64)[:3, :3]).T
    out = np.asarray(n, np.float64) @ N.T
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def rotation_y_to(direction: np.ndarray) -> np.ndarray:
    """(J, 3) unit directions -> (J, 3, 3) shortest-arc rotations taking +Y onto them (Blender's bone basis)."""
    d = np.asarray(direction, np.float64)
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    R = np.zeros((d.shape[0], 3, 3))
    theta = 1.0 + y
    ok = theta > 1e-6
    th = np.where(ok, theta, 1.0)
    R[:, 0, 0] = 1 - x * x / th
    R[:, 2, 2] = 1 - z * z / th
    R[:, 0, 2] = R[:, 2, 0] = -x * z / th
    R[:, 0, 1], R[:, 1, 0] = x, -x
    R[:, 1, 1] = y
    R[:, 1, 2], R[:, 2, 1] = -z, z
    # columns of R: images of X, Y, Z; R[:, :, 1] == d.  Pointing down -Y: rotate 180 deg about Z.
    R[~ok] = np.diag([-1.0, -1.0, 1.0])
    return R


def bone_matrix(head: np.ndarray, tail: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(J, 4, 4) bone rest matrices from heads, tails and rolls, as Blender builds Bone.matrix_local."""
    head, tail = np.asarray(head, np.float64), np.asarray(tail, np.float64)
    d = tail - head
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    roll = np.asarray(roll, np.float64)[:, None]
    R = axis_angle_to_matrix(torch.from_numpy(d * roll)).numpy() @ rotation_y_to(d)
    M = np.zeros((head.shape[0], 4, 4))
    M[:, :3, :3], M[:, :3, 3], M[:, 3, 3] = R, head, 1.0
    return M


def roll_for_z(head: np.ndarray, tail: np.ndarray, z_axis: np.ndarray) -> np.ndarray:
    """(J,) rolls that turn each bone's Z axis as close as possible to the given (J, 3) world axes."""
    head, tail = np.asarray(head, np.float64), np.asarray(tail, np.float64)
    d = tail - head
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    z0 = rotation_y_to(d)[:, :, 2]
    zt = np.asarray(z_axis, np.float64)
    zt = zt - (zt * d).sum(1, keepdims=True) * d
    return np.arctan2((np.cross(z0, zt) * d).sum(1), (z0 * zt).sum(1))


def pick_z_axis(rest: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """(J, 3): the rest frame's Z axis, or its X axis where Z is nearly parallel to the bone."""
    R = np.asarray(rest, np.float64)[:, :3, :3]
    R = R / np.maximum(np.linalg.norm(R, axis=1, keepdims=True), 1e-12)
    d = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    z, x = R[:, :, 2], R[:, :, 0]
    par = np.abs((z * d).sum(1)) > 0.95
    return np.where(par[:, None], x, z)


def default_tails(rest: np.ndarray, parents: np.ndarray, min_length: float) -> np.ndarray:
    """(J, 3) bone tails: the single child's head, the mean of several children's heads, else an extrusion."""
    rest = np.asarray(rest, np.float64)
    parents = np.asarray(parents).reshape(-1)
    heads = rest[:, :3, 3]
    J = heads.shape[0]
    counts = np.bincount(parents[parents >= 0], minlength=J).astype(np.float64)
    sums = np.zeros((J, 3))
    np.add.at(sums, parents[parents >= 0], heads[parents >= 0])
    tails = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], np.nan)
    length = np.linalg.norm(tails - heads, axis=1)
    # leaves (and joints whose children sit on their head): continue the parent bone, else the rest frame's Y
    for j in range(J):  # loop over joints, not vertices
        if np.isfinite(length[j]) and length[j] >= min_length:
            continue
        p = parents[j]
        direction, L = None, None
        if p >= 0:
            pd = heads[j] - heads[p]
            if np.linalg.norm(pd) >= min_length:
                direction, L = pd / np.linalg.norm(pd), 0.5 * np.linalg.norm(pd)
        if direction is None:
            y = rest[j, :3, 1]
            direction = y / max(np.linalg.norm(y), 1e-12) if np.linalg.norm(y) > 1e-12 else np.array([0.0, 0, 1])
            L = 0.0
        tails[j] = heads[j] + direction * max(L, min_length)
    return tails


def rest_offset(bone_world: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """(J, 4, 4) D = inv(W) @ E between Blender bone world rest W and engine rest E."""
    return np.linalg.inv(np.asarray(bone_world, np.float64)) @ np.asarray(rest, np.float64)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3), (..., 3) -> (..., 4, 4)."""
    R = np.asarray(R, np.float64)
    M = np.zeros(R.shape[:-2] + (4, 4))
    M[..., :3, :3], M[..., :3, 3], M[..., 3, 3] = R, t, 1.0
    return M


def basis_from_motion(R: np.ndarray, t: np.ndarray, D: np.ndarray) -> np.ndarray:
    """(T, J, 4, 4) pose-bone matrix_basis X = D @ [R | t] @ inv(D) from engine motion."""
    return D[None] @ rigid(R, t) @ np.linalg.inv(D)[None]


def motion_from_basis(X: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Engine (R, t) = inv(D) @ X @ D from (T, J, 4, 4) pose-bone matrix_basis."""
    M = np.linalg.inv(D)[None] @ np.asarray(X, np.float64) @ D[None]
    return M[..., :3, :3], M[..., :3, 3]


def decompose(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(..., 4, 4) -> location (..., 3), quaternion (..., 4) and scale (..., 3), as Blender's loc/rot/scale."""
    X = np.asarray(X, np.float64)
    L = X[..., :3, :3]
    scale = np.linalg.norm(L, axis=-2)
    det = np.linalg.det(L)
    scale[..., 0] *= np.where(det < 0, -1.0, 1.0)
    R = L / np.maximum(np.abs(scale), 1e-12)[..., None, :] * np.sign(scale + (scale == 0))[..., None, :]
    R = orthonormalize(rigid(R, np.zeros(R.shape[:-1])))[..., :3, :3]
    return X[..., :3, 3].copy(), matrix_to_quaternion(R), scale


def compose_loc_quat_scale(loc: np.ndarray, quat: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Inverse of :func:`decompose`: (..., 4, 4) = T(loc) @ R(quat) @ S(scale)."""
    R = quaternion_to_matrix(quat) * np.asarray(scale, np.float64)[..., None, :]
    return rigid(R, loc)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear RGB in [0, 1] -> sRGB-encoded display values (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def connected_components(n: int, edges: np.ndarray) -> np.ndarray:
    """(n,) int32 component label per vertex (0..C-1, ordered by lowest vertex) from (E, 2) edges."""
    parent = np.arange(n, dtype=np.int64)
    edges = np.asarray(edges, np.int64).reshape(-1, 2)
    while edges.size:
        a, b = parent[edges[:, 0]], parent[edges[:, 1]]
        live = a != b
        if not live.any():
            break
        lo, hi = np.minimum(a[live], b[live]), np.maximum(a[live], b[live])
        np.minimum.at(parent, hi, lo)  # hook roots onto smaller roots
        while True:  # pointer jumping until every vertex points at its root
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp
    return np.unique(parent, return_inverse=True)[1].astype(np.int32)


def blend_skinning(points: np.ndarray, mats: np.ndarray, skin_index: np.ndarray,
                   skin_weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex blended (V, 3, 3) linear part and deformed (V, 3) points for (J, 4, 4) skinning matrices."""
    w = np.asarray(skin_weight, np.float64)[..., None, None]
    Mv = (w * np.asarray(mats, np.float64)[np.asarray(skin_index)]).sum(1)  # (V, 4, 4)
    out = (Mv[:, :3, :3] @ np.asarray(points, np.float64)[..., None])[..., 0] + Mv[:, :3, 3]
    return Mv[:, :3, :3], out
