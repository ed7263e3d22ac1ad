"""Small typed records passed between pipeline stages.

All arrays are numpy, float32 for geometry, in the *world* frame (metres, +Z up as in
Blender unless a loader says otherwise; glTF's +Y up is converted on load).  Stages
convert to torch tensors on their device themselves.  Conventions:

* Rig: ``parents[j] < j`` (topological order, root first, ``-1`` for roots);
  ``rest[j]`` is joint j's rest frame in world space (4x4).
* Motion: per frame t and joint j a rotation ``R[t, j]`` and translation ``T[t, j]``
  expressed in the joint's *rest local* frame, exactly like a Blender pose bone's
  ``matrix_basis``: ``local_posed = rest_local @ [R | T]``, ``rest_local =
  inv(rest[parent]) @ rest[j]`` (``rest[j]`` for roots).  Skinning matrix of joint j
  is ``global_posed[j] @ inv(rest[j])``.
* Camera: :class:`animamimic_addon.camera.Camera` (re-exported here), OpenCV convention (x right,
  y down, z forward), pixel centres at integer + 0.5, images indexed ``[row, col]`` = ``[y, x]``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from .camera import Camera  # noqa: F401  (the camera record, re-exported)


def _f32(a):
    return None if a is None else np.ascontiguousarray(a, dtype=np.float32)


@dataclass
class Mesh:
    """A triangle mesh in world space, with optional appearance."""

    vertices: np.ndarray  # (V, 3) float32, world space
    faces: np.ndarray  # (F, 3) int64
    normals: Optional[np.ndarray] = None  # (V, 3) float32 vertex normals
    uv: Optional[np.ndarray] = None  # (F, 3, 2) float32 per-corner UV (v up, glTF/Blender style: 0 = bottom)
    texture: Optional[np.ndarray] = None  # (H, W, 3) float32 in [0, 1], row 0 = top of image
    color: Optional[np.ndarray] = None  # (F, 3, 3) float32 per-corner base colour in [0, 1]
    part_ids: Optional[np.ndarray] = None  # (V,) int32 loose-part (connected component) id
    name: str = "mesh"

    def __post_init__(self):
        self.vertices = _f32(self.vertices).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.normals = _f32(self.normals)
        self.uv = _f32(self.uv)
        self.texture = _f32(self.texture)
        self.color = _f32(self.color)
        if self.part_ids is not None:
            self.part_ids = np.ascontiguousarray(self.part_ids, dtype=np.int32)

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)

    def diagonal(self) -> float:
        lo, hi = self.bbox()
        return float(np.linalg.norm(hi - lo))

    def with_vertices(self, vertices: np.ndarray) -> "Mesh":
        return replace(self, vertices=vertices, normals=None)


@dataclass
class Rig:
    """Skeleton (rest frames, hierarchy) plus top-k linear-blend skin weights."""

    names: list  # J unique joint names
    parents: np.ndarray  # (J,) int64, -1 for roots, parents[j] < j
    rest: np.ndarray  # (J, 4, 4) float32 world rest frame of each joint
    skin_index: np.ndarray  # (V, K) int64 joint indices (0 where weight is 0)
    skin_weight: np.ndarray  # (V, K) float32, rows sum to 1
    tails: Optional[np.ndarray] = None  # (J, 3) float32 bone tails (for Blender bones), optional
    meta: dict = field(default_factory=dict)  # e.g. {"source": "heuristic"}

    def __post_init__(self):
        self.names = [str(n) for n in self.names]
        self.parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        self.rest = _f32(self.rest).reshape(-1, 4, 4)
        self.skin_index = np.ascontiguousarray(self.skin_index, dtype=np.int64)
        self.skin_weight = _f32(self.skin_weight)
        self.tails = _f32(self.tails)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def heads(self) -> np.ndarray:
        return self.rest[:, :3, 3].copy()

    def rest_local(self) -> np.ndarray:
        """(J, 4, 4) rest frame of each joint relative to its parent's rest frame."""
        out = self.rest.copy()
        for j, p in enumerate(self.parents):
            if p >= 0:
                out[j] = np.linalg.inv(self.rest[p]) @ self.rest[j]
        return out.astype(np.float32)

    def dense_weights(self, n_vertices: Optional[int] = None) -> np.ndarray:
        """(V, J) dense weight matrix."""
        V = self.skin_index.shape[0] if n_vertices is None else n_vertices
        W = np.zeros((V, self.n_joints), np.float32)
        np.add.at(W, (np.arange(V)[:, None].repeat(self.skin_index.shape[1], 1), self.skin_index), self.skin_weight)
        return W

    def face_joints(self, faces: np.ndarray, n_vertices: Optional[int] = None) -> np.ndarray:
        """(F,) per triangle the joint with the most skin weight summed over its corners (the joint that carries it)."""
        return self.dense_weights(n_vertices)[np.asarray(faces)].sum(1).argmax(1)

    def validate(self, n_vertices: Optional[int] = None) -> None:
        """Raise ValueError when the rig breaks an invariant."""
        J = self.n_joints
        if J < 1:
            raise ValueError("rig has no joints")
        if len(set(self.names)) != J:
            raise ValueError("rig joint names are not unique")
        if self.parents.shape != (J,) or self.rest.shape != (J, 4, 4):
            raise ValueError("rig parents/rest shapes do not match the joint count")
        for j, p in enumerate(self.parents):
            if p >= j:
                raise ValueError(f"joint {self.names[j]!r}: parent index {p} is not before it")
        if n_vertices is not None and self.skin_index.shape[0] != n_vertices:
            raise ValueError(f"rig weights cover {self.skin_index.shape[0]} vertices, mesh has {n_vertices}")
        w = self.skin_weight
        if not np.all(np.isfinite(w)) or (w < -1e-6).any():
            raise ValueError("rig skin weights are not finite and non-negative")
        if np.abs(w.sum(1) - 1).max() > 1e-3:
            raise ValueError("rig skin weights do not sum to 1")
        if (self.skin_index < 0).any() or (self.skin_index >= J).any():
            raise ValueError("rig skin indices out of range")


@dataclass
class Motion:
    """Per-frame joint motion in each joint's rest-local frame (see module docstring)."""

    fps: float
    rotations: np.ndarray  # (T, J, 3, 3) float32
    translations: np.ndarray  # (T, J, 3) float32
    names: Optional[list] = None  # joint names, for mapping onto a Rig
    name: str = "AnimaMimic"

    def __post_init__(self):
        self.rotations = _f32(self.rotations)
        self.translations = _f32(self.translations)

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])

    @staticmethod
    def rest_pose(n_frames: int, n_joints: int, fps: float = 24.0, names=None) -> "Motion":
        R = np.broadcast_to(np.eye(3, dtype=np.float32), (n_frames, n_joints, 3, 3)).copy()
        return Motion(fps, R, np.zeros((n_frames, n_joints, 3), np.float32), names=names)


@dataclass
class VertexMotion:
    """Per-frame vertex positions (world space)."""

    fps: float
    positions: np.ndarray  # (T, V, 3) float32
    name: str = "AnimaMimicCache"

    def __post_init__(self):
        self.positions = _f32(self.positions)

    @property
    def n_frames(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class Frames:
    """Reference video frames as loaded from disk."""

    images: np.ndarray  # (T, H, W, 3) float32 in [0, 1]
    fps: float
    paths: list = field(default_factory=list)  # source file per frame (or the video path)
    warnings: list = field(default_factory=list)  # loader warnings (one line each)

    @property
    def n_frames(self) -> int:
        return int(self.images.shape[0])


@dataclass
class Reference:
    """Processed reference: frames plus everything perception extracted from them."""

    frames: Frames
    camera: Camera
    masks: np.ndarray  # (T, H, W) float32 in [0, 1]
    track_face: np.ndarray  # (N,) int64 face index of each tracked surface point
    track_bary: np.ndarray  # (N, 3) float32 barycentrics within that face (rest mesh)
    tracks: np.ndarray  # (T, N, 2) float32 pixel positions (x, y)
    track_vis: np.ndarray  # (T, N) float32 visibility / confidence in [0, 1]
    depth: Optional[np.ndarray] = None  # (T, H, W) float32 normalised depth (plug-in), optional
    warnings: list = field(default_factory=list)
