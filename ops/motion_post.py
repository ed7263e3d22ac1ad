"""Artist-facing motion edits applied after the fit: loop blending and in-place root motion.

Pure numpy on :class:`~animamimic_addon.records.Motion` (no bpy), so they are the same
in the operator, in batch and in tests.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np


def loop_weights(n_frames: int, blend: int) -> np.ndarray:
    """(T,) weight towards the first frame: 0 before the last ``blend`` frames, smoothstep up to 1 at the end."""
    w = np.zeros(n_frames)
    blend = int(min(max(blend, 0), n_frames - 1))
    if blend <= 0:
        return w
    u = np.arange(1, blend + 1) / blend
    w[n_frames - blend:] = u * u * (3 - 2 * u)
    return w


def make_loop(motion, blend: int):
    """Motion whose last ``blend`` frames ease into the first frame's pose, so it plays as a loop."""
    T = motion.n_frames
    w = loop_weights(T, blend)
    if T < 2 or not (w > 0).any():
        return motion
    from ..animamimic_addon.kinematics import matrix_to_quaternion, quaternion_to_matrix, slerp

    q = matrix_to_quaternion(motion.rotations)  # (T, J, 4)
    q_first = np.broadcast_to(q[:1], q.shape)
    wj = np.broadcast_to(w[:, None], q.shape[:2])
    R = quaternion_to_matrix(slerp(q, q_first, wj)).astype(np.float32)
    t = motion.translations.astype(np.float64)
    t = (1 - w[:, None, None]) * t + w[:, None, None] * t[:1]
    return replace(motion, rotations=R, translations=t.astype(np.float32))


def root_in_place(motion, rig, up_axis: int = 2):
    """Motion with the roots' horizontal travel removed (each root stays at its first frame's ground position).

    A root's translation ``t`` is in its rest frame; its world displacement is ``rest[:3,:3] @ t``.
    The horizontal components (world X and Y, Z up) are pinned to frame 0; height is kept.
    """
    t = motion.translations.astype(np.float64).copy()
    roots = [j for j, p in enumerate(rig.parents) if p < 0]
    for j in roots:
        A = rig.rest[j, :3, :3].astype(np.float64)
        d = t[:, j] @ A.T  # world displacement per frame
        keep = [a for a in range(3) if a != up_axis]
        d[:, keep] = d[:1, keep]
        t[:, j] = np.linalg.solve(A, d.T).T
    return replace(motion, translations=t.astype(np.float32))


def root_travel(motion, rig, up_axis: int = 2) -> float:
    """Largest horizontal distance any root travels from its first-frame position (metres)."""
    best = 0.0
    for j, p in enumerate(rig.parents):
        if p >= 0:
            continue
        d = motion.translations[:, j].astype(np.float64) @ rig.rest[j, :3, :3].astype(np.float64).T
        h = np.delete(d - d[:1], up_axis, axis=1)
        best = max(best, float(np.linalg.norm(h, axis=1).max()))
    return best


def edit_motion(motion, rig, name: str, in_place: bool = False, loop: bool = False, loop_frames: int = 6,
                diagonal: float = 0.0):
    """The artist's edits of a fitted motion, in order (in place, then loop); returns (motion, warnings)."""
    warnings = []
    if in_place:
        travel = root_travel(motion, rig)
        motion = root_in_place(motion, rig)
        if travel > 0.05 * diagonal:
            warnings.append(f"{name}: root motion removed (in place; it travelled {travel:.3g} m)")
    if loop:
        motion = make_loop(motion, loop_frames)
    motion.name = name
    return motion, warnings
