"""Rotations, forward kinematics and linear blend skinning: pure batched torch functions, and the numpy
quaternion conversions, interpolation and nearest-rotation projection (the one home of rotation helpers).

Conventions match :mod:`animamimic_addon.records`: a pose is, per joint, a rotation R and
translation t in the joint's rest-local frame, ``local = rest_local @ [R | t]``.
"""
from __future__ import annotations

import numpy as np
import torch


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on two columns (Zhou et al. 2019)."""
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=1e-8)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis * angle -> (..., 3, 3) by Rodrigues' formula."""
    theta = aa.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    k = aa / theta
    K = skew(k)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(K.shape)
    return eye + s * K + (1 - c) * (K @ K)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) axis * angle, angle in [0, pi], through the unit quaternion (Shepperd's
    branch choice: stable near the identity and near a half turn, unlike the sine vector)."""
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    q_abs = torch.sqrt(torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                                    1 - m00 - m11 + m22], -1).clamp_min(0))  # 2 |q_w|, 2 |q_x|, 2 |q_y|, 2 |q_z|
    a, b, c = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    d, e, f = m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] + m[..., 1, 2]
    cand = torch.stack([torch.stack([q_abs[..., 0] ** 2, a, b, c], -1), torch.stack([a, q_abs[..., 1] ** 2, d, e], -1),
                        torch.stack([b, d, q_abs[..., 2] ** 2, f], -1), torch.stack([c, e, f, q_abs[..., 3] ** 2], -1)],
                       -2) / (2 * q_abs.clamp_min(0.1))[..., None]  # (..., 4 branches, 4): each branch's quaternion
    pick = q_abs.argmax(-1)[..., None, None].expand(q_abs.shape[:-1] + (1, 4))
    q = torch.gather(cand, -2, pick)[..., 0, :]
    q = q * torch.where(q[..., :1] < 0, -1.0, 1.0)  # w >= 0: the angle is at most a half turn
    q = q / q.norm(dim=-1, keepdim=True)
    s = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(s, q[..., :1])
    return q[..., 1:] * torch.where(s > 1e-7, angle / s.clamp_min(1e-12), 2.0 / q[..., :1].clamp_min(1e-12))


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    z = torch.zeros_like(v[..., 0])
    return torch.stack((z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z),
                       dim=-1).reshape(v.shape[:-1] + (3, 3))


def rotation_sine_vector(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 3) axis x sin(angle) (the skew part; smooth at the identity)."""
    return 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
                             -1)


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (...) angle in [0, pi] by atan2 (finite gradient away from the identity)."""
    s = torch.sqrt((rotation_sine_vector(R) ** 2).sum(-1) + 0.25e-12)
    c = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.atan2(s, c)


# numpy quaternions (Blender's (w, x, y, z) order; glTF's xyzw is reordered by its reader)

def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (w, x, y, z), w >= 0 (Shepperd's method, numpy)."""
    R = np.asarray(R, np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([
        np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                  R[..., 0, 2] + R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                  R[..., 1, 2] + R[..., 2, 1]], -1),
        np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                  1 - m00 - m11 + m22], -1),
    ], -2)  # (..., 4, 4): row i is 4 q_i q
    best = np.argmax(np.stack([tr, m00, m11, m22], -1), -1)
    q = np.take_along_axis(cand, best[..., None, None], -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here (zero: the identity) -> (..., 3, 3) rotations (numpy)."""
    q = np.asarray(q, np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(n > 1e-12, q / np.maximum(n, 1e-12), np.array([1.0, 0.0, 0.0, 0.0]))  # zero -> identity
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def slerp(q0: np.ndarray, q1: np.ndarray, u) -> np.ndarray:
    """(..., 4) x2, (...) -> (..., 4) shortest-arc spherical interpolation of quaternions (either order), normalised."""
    q0 = q0 / np.maximum(np.linalg.norm(q0, axis=-1, keepdims=True), 1e-12)
    q1 = q1 / np.maximum(np.linalg.norm(q1, axis=-1, keepdims=True), 1e-12)
    u = np.asarray(u, np.float64)
    d = (q0 * q1).sum(-1)
    q1 = np.where(d[..., None] < 0, -q1, q1)
    theta = np.arccos(np.abs(d).clip(0, 1))
    s = np.sin(theta)
    small = s < 1e-6
    s_safe = np.where(small, 1.0, s)
    a = np.where(small, 1 - u, np.sin((1 - u) * theta) / s_safe)
    b = np.where(small, u, np.sin(u * theta) / s_safe)
    q = a[..., None] * q0 + b[..., None] * q1
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-12)


def quaternion_continuity(q: np.ndarray) -> np.ndarray:
    """(T, ..., 4) -> the same rotations with signs flipped so consecutive frames stay in one hemisphere."""
    q = np.array(q, np.float64)
    for t in range(1, q.shape[0]):  # loop over frames
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t][flip] *= -1
    return q


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """(..., 3, 3) (or the 3x3 block of a 4x4) -> the nearest rotation (polar decomposition by SVD, det +1): scale,
    shear and a mirroring removed (a mirrored frame flips its least significant axis)."""
    U, _, Vt = np.linalg.svd(np.asarray(M, np.float64)[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= np.where(d == 0, 1.0, d)[..., None]
    return U @ Vt


def compose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3), (..., 3) -> (..., 4, 4) rigid transform."""
    top = torch.cat((R, t[..., None]), dim=-1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)


def depth_levels(parents) -> list:
    """Joints grouped by tree depth: [(joints (n,) long, their parents (n,) long)], roots first (parents -1)."""
    parents = [int(p) for p in parents]
    depth = []
    for j, p in enumerate(parents):
        if p >= j:
            raise ValueError(f"parents[{j}] = {p}: a parent must come before its child")
        depth.append(0 if p < 0 else depth[p] + 1)
    levels = []
    for d in range(max(depth, default=-1) + 1):
        js = [j for j in range(len(parents)) if depth[j] == d]
        levels.append((torch.tensor(js, dtype=torch.long), torch.tensor([parents[j] for j in js], dtype=torch.long)))
    return levels


_LEVELS: dict = {}


def _levels_on(parents, device) -> list:
    """:func:`depth_levels` on ``device``, memoised per parent list."""
    key = (tuple(int(p) for p in parents), str(device))
    hit = _LEVELS.get(key)
    if hit is None:
        if len(_LEVELS) > 64:
            _LEVELS.clear()
        hit = _LEVELS[key] = [(j.to(device), p.to(device)) for j, p in depth_levels(parents)]
    return hit


def forward_kinematics(parents, rest_local: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
                       root: torch.Tensor | None = None) -> torch.Tensor:
    """Global joint transforms (..., J, 4, 4) from rest-local frames and per-joint [R | t].

    ``parents`` is a sequence with parents[j] < j; ``root`` optionally pre-multiplies roots.
    All joints of one tree depth go through one batched matmul (a few launches per level,
    not per joint); the products are the same as joint by joint.
    """
    local = rest_local @ compose(R, t)
    levels = _levels_on(parents, local.device)
    if not levels:
        return local
    G = local
    if root is not None:
        js, _ = levels[0]
        G = G.index_copy(-3, js, root[..., None, :, :] @ local.index_select(-3, js))
    for js, ps in levels[1:]:
        G = G.index_copy(-3, js, G.index_select(-3, ps) @ local.index_select(-3, js))
    return G


def skinning_matrices(global_posed: torch.Tensor, rest_global: torch.Tensor) -> torch.Tensor:
    """(..., J, 4, 4): global_posed @ inverse(rest_global)."""
    return global_posed @ torch.linalg.inv(rest_global)


def linear_blend_skinning(vertices: torch.Tensor, skin_index: torch.Tensor, skin_weight: torch.Tensor,
                          mats: torch.Tensor) -> torch.Tensor:
    """Posed vertices (..., V, 3) from rest vertices (V, 3), top-k weights (V, K) and (..., J, 4, 4)."""
    A = mats[..., :3, :3][..., skin_index, :, :]  # (..., V, K, 3, 3)
    b = mats[..., :3, 3][..., skin_index, :]  # (..., V, K, 3)
    w = skin_weight[..., None]
    Ab = (w[..., None] * A).sum(-3)  # (..., V, 3, 3)
    bb = (w * b).sum(-2)  # (..., V, 3)
    return (Ab @ vertices[..., None])[..., 0] + bb


def pose_vertices(rig, R: torch.Tensor, t: torch.Tensor, vertices: torch.Tensor | None = None) -> torch.Tensor:
    """Posed vertices (..., V, 3) of a records.Rig for per-joint R (..., J, 3, 3) and t (..., J, 3)."""
    dev, dt = R.device, R.dtype
    rest = torch.as_tensor(rig.rest, device=dev, dtype=dt)
    rest_local = torch.as_tensor(rig.rest_local(), device=dev, dtype=dt)
    G = forward_kinematics(rig.parents, rest_local, R, t)
    M = skinning_matrices(G, rest)
    if vertices is None:
        raise ValueError("pose_vertices needs the rest vertices")
    idx = torch.as_tensor(rig.skin_index, device=dev)
    w = torch.as_tensor(rig.skin_weight, device=dev, dtype=dt)
    return linear_blend_skinning(vertices.to(dev, dt), idx, w, M)


def motion_vertices(rig, motion, vertices: np.ndarray, device="cpu") -> np.ndarray:
    """(T, V, 3) numpy posed vertices for a records.Motion on a records.Rig."""
    R = torch.as_tensor(motion.rotations, device=device)
    t = torch.as_tensor(motion.translations, device=device)
    with torch.no_grad():
        v = pose_vertices(rig, R, t, torch.as_tensor(vertices, device=device))
    return v.cpu().numpy()
