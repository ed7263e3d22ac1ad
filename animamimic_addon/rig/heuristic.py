"""The built-in rigger: winding-number voxels -> TEASAR skeleton -> joint tree -> bone heat.

No learned weights, no network.  Everything is relative to the bounding-box diagonal, so a
mesh at 1e-4 m and the same mesh at 1e4 m give the same rig topology.
"""
from __future__ import annotations

import time

import numpy as np

from ..errors import InputError
from ..records import Mesh, Rig
from .config import RigConfig
from .joints import JointTree, build_joint_tree
from .skeleton import curve_skeleton
from .skin import skin_mesh
from .voxels import voxelize


class Deadline:
    """Callable check that raises a one-line InputError once the time budget is spent."""

    def __init__(self, budget_s: float, what: str, ctx=None, total_steps: int = 4):
        self.t0, self.budget, self.what, self.ctx, self.total = (time.monotonic(), float(budget_s), what, ctx,
                                                                 total_steps)

    def __call__(self, step: str) -> None:
        dt = time.monotonic() - self.t0
        if dt > self.budget:
            raise InputError(self.what, f"rigging passed its time budget of {self.budget:.0f} s during {step} "
                                        f"({dt:.0f} s); raise rig.time_budget_s or lower rig.max_faces")

    def step(self, i: int, stage: str) -> None:
        self(stage)
        if self.ctx is not None:
            self.ctx.progress("rig", i, self.total, message=stage, fraction=i / self.total)


def check_mesh(mesh: Mesh) -> float:
    """Raise InputError for meshes the rigger cannot use; return the bbox diagonal."""
    V, F = mesh.vertices, mesh.faces
    if mesh.n_vertices == 0 or mesh.n_faces == 0:
        raise InputError(f"mesh {mesh.name!r}", "has no faces to rig")
    if not np.all(np.isfinite(V)):
        raise InputError(f"mesh {mesh.name!r}", "has NaN or infinite vertex coordinates")
    if F.min() < 0 or F.max() >= mesh.n_vertices:
        raise InputError(f"mesh {mesh.name!r}", "has face indices outside its vertex list")
    used = np.unique(F)
    ext = np.ptp(V[used].astype(np.float64), axis=0)
    diag = float(np.linalg.norm(ext))
    if not diag > 0 or diag < 1e-30:
        raise InputError(f"mesh {mesh.name!r}", "has zero size (all vertices at one point)")
    return diag


def diag_of(V: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(np.asarray(V, np.float64), axis=0)))


def single_bone(mesh: Mesh, reason: str) -> Rig:
    """Fallback rig: one root bone along the principal axis, every vertex fully weighted to it."""
    V = mesh.vertices.astype(np.float64)
    c = 0.5 * (V.min(0) + V.max(0))
    _, s, vt = np.linalg.svd(V - V.mean(0), full_matrices=False)
    axis = vt[0] if s[0] > 0 else np.array([0.0, 0.0, 1.0])
    if axis[2] < 0 or (axis[2] == 0 and axis.sum() < 0):
        axis = -axis
    half = 0.5 * float(np.ptp((V - c) @ axis)) or 0.5 * float(np.linalg.norm(np.ptp(V, 0)))
    rest = np.eye(4)[None].copy()
    rest[0, :3, 3] = c - axis * half
    N = mesh.n_vertices
    return Rig(names=["root"], parents=[-1], rest=rest, skin_index=np.zeros((N, 4), np.int64),
               skin_weight=np.concatenate([np.ones((N, 1)), np.zeros((N, 3))], 1),
               tails=(c + axis * half)[None], meta={"source": "heuristic", "fallback": reason})


def skeleton_tree(mesh: Mesh, cfg: RigConfig, deadline: Deadline) -> tuple[JointTree | None, str]:
    """Voxels -> curve skeleton -> joint tree; (None, reason) when the volume is too small."""
    V = mesh.vertices.astype(np.float64)
    grid = voxelize(V, mesh.faces, cfg.voxel_pitch_frac, cfg.max_voxels)
    n_in = int(grid.inside.sum())
    if n_in > cfg.max_inside_voxels:  # compact solids: a coarser pitch resolves them just as well
        frac = cfg.voxel_pitch_frac * (n_in / cfg.max_inside_voxels) ** (1 / 3)
        grid = voxelize(V, mesh.faces, frac, cfg.max_voxels)
        n_in = int(grid.inside.sum())
    deadline.step(1, "skeleton")
    if n_in < 8:
        return None, f"volume has only {n_in} voxels"
    thin = grid.n_shell > 0.5 * n_in  # mostly open sheets: no medial curve, keep a coarse skeleton
    const = max(cfg.ball_const, 0.25 / cfg.voxel_pitch_frac * (cfg.voxel_pitch_frac * diag_of(V) / grid.pitch)) \
        if thin else cfg.ball_const
    sk = curve_skeleton(grid, ball_scale=cfg.ball_scale, ball_const=const, deadline=deadline)
    if len(sk.points) < 2:
        return None, "the curve skeleton has a single node"
    deadline.step(2, "joints")
    for coarsen in (1.0, 1.5, 2.0, 3.0, 4.0):  # longer bones and fewer bends until under max_joints
        jt = build_joint_tree(sk, grid, V, prune_factor=cfg.prune_factor, min_chain_frac=cfg.min_chain_frac,
                              rdp_factor=cfg.rdp_factor * coarsen, split_factor=cfg.split_factor * coarsen,
                              socket_factor=cfg.socket_factor, min_bone_frac=cfg.min_bone_frac * coarsen,
                              merge_factor=cfg.merge_factor)
        if len(jt.names) <= cfg.max_joints:
            break
    jt.meta = {"voxels": n_in, "shell_voxels": grid.n_shell, "volume_components": sk.n_components,
               "pitch": grid.pitch}
    if thin:
        jt.meta["warning"] = "mostly open surface (no enclosed volume): coarse skeleton along the sheet"
    return jt, ""


def tree_to_rig(jt: JointTree, n_vertices: int, meta: dict) -> Rig:
    """Unskinned Rig (identity-rotation rest frames at the joints; weights empty)."""
    J = len(jt.names)
    rest = np.tile(np.eye(4), (J, 1, 1))
    rest[:, :3, 3] = jt.positions
    return Rig(names=jt.names, parents=jt.parents, rest=rest, skin_index=np.zeros((0, 4), np.int64),
               skin_weight=np.zeros((0, 4)), tails=jt.tails, meta=dict(meta, skinned=False))


def heuristic_skeleton(mesh: Mesh, cfg: RigConfig = RigConfig(), ctx=None, deadline: Deadline | None = None) -> Rig:
    """Skeleton only (weights empty, meta['skinned'] False); falls back to a single bone."""
    check_mesh(mesh)
    deadline = deadline or Deadline(cfg.time_budget_s, f"mesh {mesh.name!r}", ctx)
    deadline.step(0, "voxels")
    jt, reason = skeleton_tree(mesh, cfg, deadline)
    if jt is None:
        r = single_bone(mesh, reason)
        r.skin_index, r.skin_weight = np.zeros((0, 4), np.int64), np.zeros((0, 4), np.float32)
        r.meta["skinned"] = False
        return r
    return tree_to_rig(jt, mesh.n_vertices, dict(source="heuristic", **jt.meta))


def heat_skin(mesh: Mesh, rig: Rig, cfg: RigConfig = RigConfig(), ctx=None, deadline: Deadline | None = None) -> Rig:
    """The rig with bone-heat weights on ``mesh`` (any skeleton: heuristic, learned or imported)."""
    deadline = deadline or Deadline(cfg.time_budget_s, f"mesh {mesh.name!r}", ctx)
    deadline.step(3, "skin weights")
    tails = rig.tails
    if tails is None:
        from .joints import _tails

        tails = _tails(rig.heads.astype(np.float64), rig.parents, np.full(rig.n_joints, 0.02 * mesh.diagonal()),
                       mesh.diagonal())
    if rig.n_joints == 1:
        N = mesh.n_vertices
        idx, w = np.zeros((N, 4), np.int64), np.concatenate([np.ones((N, 1)), np.zeros((N, 3))], 1)
        stats = {}
    else:
        idx, w, stats = skin_mesh(mesh.vertices, mesh.faces, rig.heads, rig.parents, tails, mesh.part_ids,
                                  max_faces=cfg.max_faces, k=cfg.max_influences, min_weight=cfg.min_weight,
                                  rigid_piece_frac=cfg.rigid_piece_frac, use_visibility=cfg.visibility,
                                  deadline=deadline)
    meta = dict(rig.meta, skinned=True, **stats)
    return Rig(names=rig.names, parents=rig.parents, rest=rig.rest, skin_index=idx, skin_weight=w,
               tails=tails, meta=meta)


def heuristic_rig(mesh: Mesh, cfg: RigConfig = RigConfig(), ctx=None) -> Rig:
    """Rig a static mesh with no learned weights; the result passes Rig.validate(mesh.n_vertices)."""
    t0 = time.monotonic()
    deadline = Deadline(cfg.time_budget_s, f"mesh {mesh.name!r}", ctx)
    rig = heuristic_skeleton(mesh, cfg, ctx, deadline)
    rig = heat_skin(mesh, rig, cfg, ctx, deadline)
    rig.meta["seconds"] = round(time.monotonic() - t0, 3)
    if ctx is not None:
        ctx.progress("rig", 4, 4, message="done", fraction=1.0)
    rig.validate(mesh.n_vertices)
    return rig
