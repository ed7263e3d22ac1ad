"""Stage-1 parameters: per frame t and joint j a 6D rotation and a translation (rest-local frame).

The pose convention is the one of :mod:`animamimic_addon.records`: joint j's posed local
transform is ``rest_local[j] @ [R[t, j] | T[t, j]]`` (a Blender pose bone's matrix_basis),
so identity rotations and zero translations give the rest pose.  The root's translation is
expressed in the root's rest frame, which for a root is the world frame rotated by its rest
orientation: root motion is therefore part of the same parameter set.

Bounded joints (an articulation model, rig/articulation.py): a joint with finite limits L (3,) about
the columns of its basis B (3, 3, in its rest frame) is driven by free parameters u (3,) instead of
its 6D rotation: ``R = exp([B a(u)]x)`` with each angle ``a`` equal to u up to half its limit L, then
saturating onto L by a tanh (:func:`bounded_angles`), an axis with L = 0 removed (a hinge optimises one
angle).  u = 0 is the rest pose.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .. import kinematics as kin
from ..records import Motion, Rig

KNEE = 0.5  # bounded angles equal their parameters up to this fraction of the limit


def bounded_angles(u: torch.Tensor, limits: torch.Tensor, knee: float = KNEE) -> torch.Tensor:
    """Per axis: ``u`` up to ``knee`` x the limit, then a tanh onto the rest of it (never past the limit; 0 where the
    limit is 0): (..., 3), limits broadcastable.  Linear near the rest pose, so the bound does not slow small moves."""
    lim = limits.clamp_min(1e-12)
    k = knee * lim
    inner = torch.maximum(torch.minimum(u, k), -k)  # gradient 1 inside (also at u = 0, unlike abs/sign)
    a = inner + (lim - k) * torch.tanh((u - inner) / (lim - k).clamp_min(1e-12))
    return torch.where(limits > 0, a, torch.zeros_like(u))


def unbounded_angles(a: torch.Tensor, limits: torch.Tensor, knee: float = KNEE) -> torch.Tensor:
    """The inverse of :func:`bounded_angles`: the free parameters giving bounded angles ``a`` (angles clipped just
    inside their limits)."""
    lim = limits.clamp_min(1e-12)
    k = knee * lim
    m = torch.minimum(a.abs(), 0.999 * lim)
    r = ((m - k) / (lim - k).clamp_min(1e-12)).clamp(0, 0.999)
    over = torch.where(m > k, (lim - k) * torch.atanh(r), torch.zeros_like(m))
    return torch.where(limits > 0, torch.sign(a) * (torch.minimum(m, k) + over), torch.zeros_like(a))


@dataclass
class BoundedJoints:
    """The bounded joints' free angles ``u`` (T, Jb, 3), their indices (Jb,), bases (Jb, 3, 3), limits (Jb, 3)."""

    u: torch.nn.Parameter
    joints: torch.Tensor
    basis: torch.Tensor
    limits: torch.Tensor

    def rotations(self, frames=None, u=None) -> torch.Tensor:
        """(T', Jb, 3, 3) rotations of the bounded joints (of angles ``u`` in place of the parameters when given)."""
        u = (self.u if frames is None else self.u[frames]) if u is None else u
        return kin.axis_angle_to_matrix(torch.einsum("jab,tjb->tja", self.basis, bounded_angles(u, self.limits)))

    def angles_of(self, R: torch.Tensor, slot: int) -> torch.Tensor:
        """(T, 3) free parameters of bounded joint ``slot`` nearest rotations (T, 3, 3): the rotation's axis-angle in
        the joint's basis, its locked axes dropped and its angles clipped just inside their limits."""
        a = torch.einsum("ba,tb->ta", self.basis[slot], kin.matrix_to_axis_angle(R))
        return unbounded_angles(a, self.limits[slot])


def bounded_joints(articulation, n_frames: int, device="cpu", dtype=torch.float32, R=None) -> BoundedJoints | None:
    """:class:`BoundedJoints` for an articulation's bounded joints (None if none), at the rest pose or, with
    rotations ``R`` (T, J, 3, 3) numpy, at their nearest bounded angles."""
    if articulation is None or not articulation.bounded.any():
        return None
    idx = np.nonzero(articulation.bounded)[0]
    B = np.asarray(articulation.basis, np.float64)[idx]
    L = np.asarray(articulation.limits, np.float64)[idx]
    u = np.zeros((n_frames, len(idx), 3))
    if R is not None:
        from scipy.spatial.transform import Rotation

        rv = Rotation.from_matrix(np.asarray(R, np.float64)[:, idx].reshape(-1, 3, 3)).as_rotvec()
        a = np.einsum("jba,tjb->tja", B, rv.reshape(n_frames, len(idx), 3))  # angles about the basis axes
        u = unbounded_angles(torch.as_tensor(a), torch.as_tensor(L)).numpy()
    t = lambda a: torch.as_tensor(a, dtype=dtype, device=device)  # noqa: E731
    return BoundedJoints(torch.nn.Parameter(t(u)), torch.as_tensor(idx, device=device), t(B), t(L))


@dataclass
class JointParams:
    """Optimisable motion: ``rot6d`` (T, J, 6) and ``trans`` (T, J, 3) torch Parameters; ``bounded`` joints (if any)
    take their rotations from :class:`BoundedJoints` instead of ``rot6d``."""

    rot6d: torch.nn.Parameter
    trans: torch.nn.Parameter
    bounded: BoundedJoints | None = None

    @property
    def n_frames(self) -> int:
        return int(self.rot6d.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.rot6d.shape[1])

    def rotations(self, frames=None) -> torch.Tensor:
        """(T', J, 3, 3) rotation matrices, optionally for a slice/index of frames."""
        d6 = self.rot6d if frames is None else self.rot6d[frames]
        return self.rotations_of(d6, None if self.bounded is None else (
            self.bounded.u if frames is None else self.bounded.u[frames]))

    def rotations_of(self, d6: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        """(..., J, 3, 3) rotations of parameter values ``d6`` (..., J, 6) and bounded angles ``u`` (..., Jb, 3)."""
        R = kin.rotation_6d_to_matrix(d6)
        if self.bounded is None:
            return R
        return R.index_copy(-3, self.bounded.joints, self.bounded.rotations(u=u))

    def slot(self, joint: int) -> tuple[torch.nn.Parameter, int]:
        """(the parameter holding ``joint``'s rotation, its column): the bounded angles or the 6D rotations."""
        if self.bounded is not None:
            hit = torch.nonzero(self.bounded.joints == int(joint)).flatten().tolist()
            if hit:
                return self.bounded.u, int(hit[0])
        return self.rot6d, int(joint)

    def translations(self, frames=None) -> torch.Tensor:
        """(T', J, 3) translations, optionally for a slice/index of frames."""
        return self.trans if frames is None else self.trans[frames]

    def rotation_parameters(self) -> list:
        return [self.rot6d] + ([self.bounded.u] if self.bounded is not None else [])

    def parameters(self) -> list:
        return self.rotation_parameters() + [self.trans]

    def _state_tensors(self) -> list:
        return [self.rot6d, self.trans] + ([self.bounded.u] if self.bounded is not None else [])

    def state(self) -> tuple:
        """Detached copies (for best-so-far snapshots): (rot6d, trans) and, with bounded joints, their angles."""
        return snapshot(self._state_tensors())

    def load_state(self, state) -> None:
        restore(self._state_tensors(), state)


def snapshot(tensors) -> tuple:
    """Detached copies of parameter tensors (a best-so-far state)."""
    return tuple(p.detach().clone() for p in tensors)


def restore(tensors, state) -> None:
    """Copy a :func:`snapshot` back into the same tensors, in place."""
    with torch.no_grad():
        for p, s in zip(tensors, state):
            p.copy_(s)


def init_params(n_frames: int, n_joints: int, device="cpu", dtype=torch.float32, articulation=None) -> JointParams:
    """Rest pose for every frame: identity 6D rotations, zero translations (and zero bounded angles)."""
    if n_frames < 1 or n_joints < 1:
        raise ValueError(f"need at least one frame and one joint, got T={n_frames}, J={n_joints}")
    eye6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], dtype=dtype, device=device)
    rot6d = eye6.expand(n_frames, n_joints, 6).clone()
    trans = torch.zeros(n_frames, n_joints, 3, dtype=dtype, device=device)
    return JointParams(torch.nn.Parameter(rot6d), torch.nn.Parameter(trans),
                       bounded_joints(articulation, n_frames, device, dtype))


def params_from_motion(motion: Motion, device="cpu", dtype=torch.float32, rig: Rig | None = None,
                       n_frames: int | None = None, articulation=None) -> JointParams:
    """Parameters that reproduce ``motion`` (warm start); joint order mapped onto ``rig`` by name.

    With ``n_frames`` the motion is resampled by nearest frame (or padded with its last frame).
    Joints of ``rig`` that the motion does not name start at the rest pose.
    """
    R = np.asarray(motion.rotations, np.float32)
    T = np.asarray(motion.translations, np.float32)
    if rig is not None and motion.names is not None and list(motion.names) != list(rig.names):
        idx = {n: i for i, n in enumerate(motion.names)}
        R2 = np.broadcast_to(np.eye(3, dtype=np.float32), (R.shape[0], rig.n_joints, 3, 3)).copy()
        T2 = np.zeros((R.shape[0], rig.n_joints, 3), np.float32)
        for j, n in enumerate(rig.names):
            if n in idx:
                R2[:, j], T2[:, j] = R[:, idx[n]], T[:, idx[n]]
        R, T = R2, T2
    elif rig is not None and R.shape[1] != rig.n_joints:
        raise ValueError(f"motion has {R.shape[1]} joints, rig has {rig.n_joints} and no names to map them")
    if n_frames is not None and n_frames != R.shape[0]:
        src = np.minimum(np.arange(n_frames), R.shape[0] - 1)
        R, T = R[src], T[src]
    Rt = torch.as_tensor(R, dtype=dtype, device=device)
    d6 = kin.matrix_to_rotation_6d(Rt)
    return JointParams(torch.nn.Parameter(d6.clone()),
                       torch.nn.Parameter(torch.as_tensor(T, dtype=dtype, device=device).clone()),
                       bounded_joints(articulation, R.shape[0], device, dtype, R))


def motion_from_params(params: JointParams, fps: float, names=None, name: str = "AnimaMimic") -> Motion:
    """records.Motion (numpy float32, orthonormal rotations) from the current parameters."""
    with torch.no_grad():
        R = params.rotations().detach().cpu().numpy()
        t = params.trans.detach().cpu().numpy()
    return Motion(float(fps), R, t, names=None if names is None else list(names), name=name)


class RigModel:
    """A rig's constant tensors on one device: ``vertices(R, t)`` = FK + LBS of the rest mesh."""

    def __init__(self, rig: Rig, rest_vertices: np.ndarray, device="cpu", dtype=torch.float32):
        self.parents = [int(p) for p in rig.parents]
        self.rest = torch.as_tensor(rig.rest, device=device, dtype=dtype)
        self.rest_local = torch.as_tensor(rig.rest_local(), device=device, dtype=dtype)
        self.rest_inv = torch.linalg.inv(self.rest)
        self.verts = torch.as_tensor(rest_vertices, device=device, dtype=dtype)
        self.weights = torch.as_tensor(rig.dense_weights(len(rest_vertices)), device=device, dtype=dtype)  # (V, J)
        self.n_joints = rig.n_joints

    def globals(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(..., J, 4, 4) posed global joint frames."""
        return kin.forward_kinematics(self.parents, self.rest_local, R, t)

    def skinning(self, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(..., J, 4, 4) skinning matrices (posed global frame x inverse rest frame)."""
        return self.globals(R, t) @ self.rest_inv

    def centroids(self, mats: torch.Tensor) -> torch.Tensor:
        """(..., 3) mean posed vertex for skinning matrices (..., J, 4, 4), without posing the vertices."""
        parts, share = self.part_centroids(mats)
        return (parts * share[:, None]).sum(-2)

    def part_centroids(self, mats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., J, 3) each joint's skin-weighted mean posed vertex and (J,) its share of the weights (sums to 1).

        LBS is linear in the vertices, so these come from the moments sum_v w_vj w_vk [v, 1] without posing them.
        """
        if not hasattr(self, "_part_moments"):
            hom = torch.cat([self.verts, torch.ones_like(self.verts[:, :1])], 1)  # (V, 4)
            J = self.n_joints
            m2 = torch.zeros(J, J * 4, dtype=hom.dtype, device=hom.device)
            for s in range(0, len(hom), 1 << 15):  # sum_v w_vj w_vk [v, 1], in chunks: bounded memory on big meshes
                w = self.weights[s:s + (1 << 15)]
                m2 += w.T @ (w[:, :, None] * hom[s:s + (1 << 15), None, :]).reshape(len(w), J * 4)
            mass = self.weights.sum(0)  # (J,)
            self._part_moments = (m2.reshape(J, J, 4) / mass.clamp_min(1e-12)[:, None, None], mass / mass.sum())
        m2, share = self._part_moments
        return torch.einsum("...kri,jki->...jr", mats[..., :3, :], m2), share

    def vertices(self, R: torch.Tensor, t: torch.Tensor, mats: torch.Tensor | None = None) -> torch.Tensor:
        """(..., V, 3) posed vertices for (..., J, 3, 3) rotations and (..., J, 3) translations (or ``mats``)."""
        return blend_vertices(self.verts, self.weights, self.skinning(R, t) if mats is None else mats)


def blend_vertices(verts: torch.Tensor, weights: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
    """LBS with dense weights: (V, 3), (V, J), (..., J, 4, 4) -> (..., V, 3) (one matmul)."""
    A = mats[..., :3, :].flatten(-2)  # (..., J, 12)
    blended = (weights @ A).unflatten(-1, (3, 4))  # (..., V, 3, 4)
    return (blended[..., :3] @ verts[..., None])[..., 0] + blended[..., 3]
