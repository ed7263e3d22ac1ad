"""Rigging benchmark: the heuristic rig of every shared asset's bind pose, against the artist rig.

Per asset (JSON out):
1. expressiveness: with no video, fit our rig's per-frame joint rotations/translations to the
   artist clip's posed vertices (ground truth = sample_clip + kinematics.motion_vertices on the
   asset's own rig).  Fit: affine least squares per joint (one factorisation for all frames),
   projection to rotations, then Adam on 6D rotations + translations of the skinning
   transforms; the result is converted to a records.Motion of *our* rig and re-posed with
   kinematics.motion_vertices, so the figure is what the rig itself can express.  Mean vertex
   error as % of the bbox diagonal (target <= 1.5 averaged over assets).  The same fit on the
   artist rig (should be ~0) checks the fitter.
2. crosstalk: share of vertices with > 5 % weight on joints unrelated to their main joint
   (rig.quality.related_joints: not on one root path and more than 3 tree edges apart).
3. joint count; 4. seconds.  Also: every vertex weighted, no NaN, weights sum to 1.

    python benchmarks/rig.py [--device cpu|cuda] [--out FILE.json] [--frames 24] [--steps 300]
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon import kinematics  # noqa: E402
from animamimic_addon.bench.report import emit, machine  # noqa: E402
from animamimic_addon.io import gltf  # noqa: E402
from animamimic_addon.records import Motion, Rig  # noqa: E402
from animamimic_addon.rig import RigConfig  # noqa: E402
from animamimic_addon.rig.heuristic import heuristic_rig  # noqa: E402
from animamimic_addon.rig.quality import crosstalk, weights_ok  # noqa: E402

ASSETS = ROOT.parent / "shared" / "assets"


def pick_clip(asset, fps: float = 24.0) -> int:
    """The clip that moves the mesh most (idle clips barely move)."""
    amounts = [gltf.clip_motion_amount(asset, i, fps) for i in range(len(asset.clips))]
    return int(np.argmax(amounts))


def polar(A: np.ndarray) -> np.ndarray:
    """Nearest rotation(s) to (..., 3, 3) matrices."""
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, -1] *= d[..., None]
    return U @ Vt


def affine_init(V: np.ndarray, idx: np.ndarray, w: np.ndarray, J: int, Y: np.ndarray) -> tuple:
    """Per-frame per-joint rigid (R, b) from ridge-regularised affine LBS least squares. Y: (T, V, 3)."""
    N = len(V)
    T = Y.shape[0]
    Wd = np.zeros((N, J))
    np.add.at(Wd, (np.arange(N)[:, None].repeat(idx.shape[1], 1), idx), w)
    Vh = np.concatenate([V, np.ones((N, 1))], 1)
    D = (Wd[:, :, None] * Vh[:, None, :]).reshape(N, 4 * J)
    # prior: one global rigid motion per frame (Procrustes of all vertices)
    c0 = V.mean(0)
    prior = np.zeros((T, 4 * J, 3))
    for t in range(T):
        c1 = Y[t].mean(0)
        U, _, Vt = np.linalg.svd((V - c0).T @ (Y[t] - c1))
        R = polar(U @ Vt).T  # maps rest to posed
        b = c1 - R @ c0
        prior[t] = np.tile(np.concatenate([R.T, b[None]], 0), (J, 1))
    DtD = D.T @ D
    lam = 1e-4 * np.trace(DtD) / (4 * J)
    A = DtD + lam * np.eye(4 * J)
    rhs = (D.T @ Y.transpose(1, 0, 2).reshape(N, T * 3)).reshape(4 * J, T, 3).transpose(1, 0, 2) + lam * prior
    theta = np.linalg.solve(A[None], rhs)  # (T, 4J, 3)
    M = theta.reshape(T, J, 4, 3).transpose(0, 1, 3, 2)  # (T, J, 3, 4): posed = M @ [v; 1]
    R = polar(M[..., :3])
    # re-solve translations with rotations fixed
    resid = Y - np.einsum("nk,tnkab,nb->tna", w, R[:, idx], V)  # (T, N, 3)
    Wt = Wd.T @ Wd + 1e-9 * np.eye(J)
    b = np.linalg.solve(Wt[None], Wd.T[None] @ resid)  # (T, J, 3)
    return R, b


def fit_skinning(rig: Rig, V: np.ndarray, Y: np.ndarray, steps: int, device: str) -> np.ndarray:
    """(T, J, 4, 4) rigid skinning transforms of ``rig`` that best reproduce posed vertices Y."""
    diag = float(np.linalg.norm(np.ptp(V, 0))) or 1.0
    c = V.mean(0)
    Vn, Yn = (V - c) / diag, (Y - c) / diag
    R0, b0 = affine_init(Vn, rig.skin_index, rig.skin_weight.astype(np.float64), rig.n_joints, Yn)
    dev = torch.device(device)
    d6 = torch.tensor(kinematics.matrix_to_rotation_6d(torch.as_tensor(R0)).numpy(), device=dev,
                      dtype=torch.float32, requires_grad=True)
    b = torch.tensor(b0, device=dev, dtype=torch.float32, requires_grad=True)
    Vt = torch.as_tensor(Vn, device=dev, dtype=torch.float32)
    Yt = torch.as_tensor(Yn, device=dev, dtype=torch.float32)
    # LBS as a dense (V, J) weight matrix times per-joint 3x4 matrices: same result as
    # kinematics.linear_blend_skinning, but matmul gradients instead of slow gather/scatter ones
    Wd = torch.as_tensor(rig.dense_weights(len(V)), device=dev, dtype=torch.float32)
    Vh = torch.cat([Vt, torch.ones_like(Vt[:, :1])], 1)  # (V, 4)
    T, J = b0.shape[:2]
    opt = torch.optim.Adam([d6, b], lr=2e-3)
    for _ in range(steps):
        M = torch.cat([kinematics.rotation_6d_to_matrix(d6), b[..., None]], -1)  # (T, J, 3, 4)
        blend = (Wd @ M.reshape(T, J, 12)).reshape(T, -1, 3, 4)  # (T, V, 3, 4)
        P = (blend @ Vh[None, :, :, None])[..., 0]
        loss = (P - Yt).norm(dim=-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        R = kinematics.rotation_6d_to_matrix(d6).cpu().double().numpy()
        bb = b.cpu().double().numpy()
    # undo the normalisation: x_n = (x - c) / diag  =>  x' = R x + (diag * b + c - R c)
    M = np.tile(np.eye(4), R.shape[:2] + (1, 1))
    M[..., :3, :3] = R
    M[..., :3, 3] = diag * bb + c - np.einsum("tjab,b->tja", R, c)
    return M


def skinning_to_motion(rig: Rig, M: np.ndarray, fps: float) -> Motion:
    """records.Motion (rest-local [R|t]) whose FK gives global skinning transforms M (T, J, 4, 4)."""
    rest = rig.rest.astype(np.float64)
    rl = rig.rest_local().astype(np.float64)
    G = M @ rest  # global posed joint frames
    T, J = M.shape[:2]
    R = np.zeros((T, J, 3, 3))
    t = np.zeros((T, J, 3))
    for j in range(J):
        p = int(rig.parents[j])
        local = G[:, j] if p < 0 else np.linalg.inv(G[:, p]) @ G[:, j]
        basis = np.linalg.inv(rl[j]) @ local
        R[:, j], t[:, j] = polar(basis[:, :3, :3]), basis[:, :3, 3]
    return Motion(fps, R, t, names=list(rig.names))


def expressiveness(rig: Rig, V: np.ndarray, Y: np.ndarray, fps: float, steps: int, device: str) -> float:
    """Mean vertex error (% of diagonal) of our rig's best per-frame pose, through kinematics."""
    M = fit_skinning(rig, V, Y, steps, device)
    motion = skinning_to_motion(rig, M, fps)
    P = kinematics.motion_vertices(rig, motion, V.astype(np.float32), device=device)
    diag = float(np.linalg.norm(np.ptp(V, 0)))
    return float(np.linalg.norm(P - Y, axis=-1).mean() / diag * 100)


def run_asset(path: str, frames: int, steps: int, device: str) -> dict:
    asset = gltf.load_asset(path)
    mesh = asset.mesh
    out = {"asset": Path(path).name, "vertices": mesh.n_vertices, "faces": mesh.n_faces}
    t0 = time.perf_counter()
    rig = heuristic_rig(mesh, RigConfig())
    out["seconds"] = round(time.perf_counter() - t0, 3)
    out["joints"] = rig.n_joints
    out["joints_artist"] = asset.rig.n_joints if asset.rig is not None else None
    out["weights"] = weights_ok(rig, mesh.n_vertices)
    out["crosstalk"] = round(crosstalk(rig), 4)
    if asset.rig is None or not asset.clips:
        out["note"] = "no artist clip"
        return out
    out["crosstalk_artist"] = round(crosstalk(asset.rig), 4)
    ci = pick_clip(asset)
    clip = asset.clips[ci]
    fps = max(1.0, (frames - 1) / max(clip.duration_s, 1e-6))
    motion = gltf.sample_clip(asset, ci, fps, n_frames=frames)
    V = mesh.vertices.astype(np.float64)
    Y = kinematics.motion_vertices(asset.rig, motion, mesh.vertices).astype(np.float64)
    diag = float(np.linalg.norm(np.ptp(V, 0)))
    out["clip"] = clip.name
    out["clip_motion_pct"] = round(float(np.linalg.norm(Y - V[None], axis=-1).mean() / diag * 100), 3)
    t1 = time.perf_counter()
    out["expressiveness_pct"] = round(expressiveness(rig, V, Y, fps, steps, device), 4)
    out["fit_seconds"] = round(time.perf_counter() - t1, 3)
    out["expressiveness_artist_rig_pct"] = round(expressiveness(asset.rig, V, Y, fps, steps, device), 4)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--out", default="")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--assets", default=str(ASSETS))
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    rows = []
    for p in sorted(glob.glob(os.path.join(args.assets, "*.glb"))):
        try:
            rows.append(run_asset(p, args.frames, args.steps, args.device))
        except Exception as e:  # report and keep going: one bad asset must not hide the others
            rows.append({"asset": Path(p).name, "error": f"{type(e).__name__}: {e}"})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    ok = [r for r in rows if "expressiveness_pct" in r]
    summary = {
        "mean_expressiveness_pct": round(float(np.mean([r["expressiveness_pct"] for r in ok])), 4) if ok else None,
        "target_expressiveness_pct": 1.5,
        "mean_crosstalk": round(float(np.mean([r["crosstalk"] for r in rows if "crosstalk" in r])), 4),
        "mean_joints": round(float(np.mean([r["joints"] for r in rows if "joints" in r])), 1),
        "total_rig_seconds": round(float(sum(r.get("seconds", 0) for r in rows)), 2),
        "all_weights_valid": all(r["weights"]["finite"] and r["weights"]["unweighted"] == 0
                                 and r["weights"]["max_sum_error"] < 1e-3 for r in rows if "weights" in r),
        "errors": [r["asset"] for r in rows if "error" in r],
    }
    result = {"benchmark": "rig", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "machine": machine(args.device), "frames": args.frames, "adam_steps": args.steps,
              "summary": summary, "assets": rows}
    return emit(result, args.out)


if __name__ == "__main__":
    main()
