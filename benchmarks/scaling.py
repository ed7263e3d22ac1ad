"""Stage-1 cost against frames, resolution and faces, on the CPU or a GPU (JSON out).

    python benchmarks/scaling.py --device cuda --out scaling.json [--frames 25,49,97] [--res 256,512]
        [--levels 0,1,2] [--fit] [--profile] [--tree DIR]

The mesh is CesiumMan (4,672 faces, textured, 19 joints) split by midpoint subdivision
``--levels`` times (each level x4 faces: 4.7k, 18.7k, 74.8k; skin weights and per-corner
UVs and colours interpolated), its walk clip sampled at ``--frames`` frames, the reference at
``--res`` px.  One stage-1 iteration = ``fit.stage1.evaluate`` forward + backward over every
batch at default settings (``--batches``: frames per batch, 0 = auto; every loss term), timed as the median of
``--repeats`` after a warm-up, plus the visibility refresh (every 10th iteration) amortised.
The reference images are blank (their content does not change the cost: the fitted mesh's
render does).  ``--fit`` also runs a whole default stage 1 (100 + 300 iterations) at the
first grid point; ``--profile`` counts the CUDA kernels of one iteration (torch.profiler).
``--tree DIR`` imports the engine from another checkout (e.g. main's, for before/after on
the same machine in the same call).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
ASSETS = HERE.parent / "shared" / "assets"


def subdivide(mesh, rig, levels: int):
    """Midpoint subdivision (each face -> 4) of a records.Mesh and its Rig's top-k skin weights."""
    import dataclasses

    import numpy as np

    V0, F0 = mesh.vertices, mesh.faces
    K = rig.skin_index.shape[1]
    W = rig.dense_weights(len(V0))
    uv, col = mesh.uv, mesh.color
    for _ in range(levels):
        e = np.concatenate([F0[:, [0, 1]], F0[:, [1, 2]], F0[:, [2, 0]]])  # (3F, 2): edges ab, bc, ca
        key = np.sort(e, 1)
        uniq, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = len(V0) + inv.reshape(3, -1).T  # (F, 3): new vertex of ab, bc, ca
        V0 = np.concatenate([V0, 0.5 * (V0[uniq[:, 0]] + V0[uniq[:, 1]])]).astype(np.float32)
        W = np.concatenate([W, 0.5 * (W[uniq[:, 0]] + W[uniq[:, 1]])])
        a, b, c = F0[:, 0], F0[:, 1], F0[:, 2]
        ab, bc, ca = mid[:, 0], mid[:, 1], mid[:, 2]
        F0 = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1),
                             np.stack([ab, bc, ca], 1)])

        def corners(x):  # per-corner (F, 3, C) attribute of the four children
            if x is None:
                return None
            m01, m12, m20 = 0.5 * (x[:, 0] + x[:, 1]), 0.5 * (x[:, 1] + x[:, 2]), 0.5 * (x[:, 2] + x[:, 0])
            return np.concatenate([np.stack([x[:, 0], m01, m20], 1), np.stack([m01, x[:, 1], m12], 1),
                                   np.stack([m20, m12, x[:, 2]], 1), np.stack([m01, m12, m20], 1)]).astype(np.float32)

        uv, col = corners(uv), corners(col)
    idx = np.argsort(-W, 1)[:, :K]
    wt = np.take_along_axis(W, idx, 1)
    wt = wt / np.maximum(wt.sum(1, keepdims=True), 1e-12)
    mesh = dataclasses.replace(mesh, vertices=V0, faces=F0, uv=uv, color=col, normals=None, part_ids=None)
    rig = dataclasses.replace(rig, skin_index=idx, skin_weight=wt.astype(np.float32))
    return mesh, rig


def scene(asset, n_frames: int, res: int, levels: int, device: str):
    import numpy as np

    from animamimic_addon import kinematics as kin
    from animamimic_addon.config import Config
    from animamimic_addon.fit import synthetic as syn
    from animamimic_addon.io.gltf import load_asset, sample_clip

    a = load_asset(str(asset))
    motion = sample_clip(a, 0, 12.0, n_frames)
    mesh, rig = subdivide(a.mesh, a.rig, levels)
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), res, res, 0.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 300, 12.0, render=False)
    cfg = Config(device=device)
    cfg.render.resolution = res
    return mesh, rig, ref, cfg


def sync(device):
    import torch

    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def time_iteration(mesh, rig, ref, cfg, device, repeats: int, profile: bool) -> dict:
    import numpy as np
    import torch

    from animamimic_addon.fit import stage1 as S
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.params import RigModel, init_params

    s1 = cfg.stage1
    T = int(ref.masks.shape[0])
    loss = VertexLoss(mesh, ref, None, cfg, device=device)
    model = RigModel(rig, mesh.vertices, device)
    params = init_params(T, rig.n_joints, device)
    per = s1.batch_frames
    if hasattr(S, "frames_per_batch"):  # auto (0): all frames on a GPU, 16 on the CPU
        per = S.frames_per_batch(per, T, device, ref.camera.width * ref.camera.height)
    batches = S.frame_batches(T, per)
    args = (model, params, loss, rig.parents, math.radians(s1.theta_hat_deg), float(s1.weights.reg), batches, T, True)

    def step():
        for p in params.parameters():
            p.grad = None
        S.evaluate(*args)

    def refresh():
        with torch.no_grad():
            for s, e, _ in batches:
                v = model.vertices(params.rotations(slice(s, e)), params.translations(slice(s, e)))
                loss.update_track_visibility(v, float(s1.track_occlusion_tol), start=s)

    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    step()
    refresh()
    times, rtimes = [], []
    for _ in range(repeats):
        sync(device)
        t0 = time.perf_counter()
        step()
        sync(device)
        times.append(time.perf_counter() - t0)
    for _ in range(max(1, repeats // 3)):
        sync(device)
        t0 = time.perf_counter()
        refresh()
        sync(device)
        rtimes.append(time.perf_counter() - t0)
    every = max(1, int(s1.track_occlusion_every))
    out = {"n_batches": len(batches), "frames": T,
           "resolution": int(cfg.render.resolution), "faces": mesh.n_faces, "vertices": mesh.n_vertices,
           "joints": rig.n_joints, "iteration_s": float(np.median(times)), "refresh_s": float(np.median(rtimes))}
    out["per_iteration_s"] = out["iteration_s"] + out["refresh_s"] / every
    if device.startswith("cuda"):
        out["peak_gpu_mib"] = torch.cuda.max_memory_allocated() / 2 ** 20
    if profile and device.startswith("cuda"):
        from torch.profiler import ProfilerActivity
        from torch.profiler import profile as prof

        with prof(activities=[ProfilerActivity.CUDA]) as p:
            step()
            sync(device)
        out["cuda_kernels"] = int(sum(e.count for e in p.key_averages() if e.device_type.name == "CUDA"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--frames", default="25,49,97")
    ap.add_argument("--res", default="256,512")
    ap.add_argument("--levels", default="0,1,2", help="midpoint subdivisions of the mesh (faces x4 each)")
    ap.add_argument("--grid", default="", help="explicit FRAMES:RES:LEVEL,... points instead of the full product")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--assets", default=str(ASSETS), help="folder with khronos_CesiumMan.glb and khronos_Fox.glb")
    ap.add_argument("--tree", default="", help="import the engine from this checkout")
    ap.add_argument("--fit", action="store_true", help="also a whole default stage 1 at the first grid point")
    ap.add_argument("--profile", action="store_true", help="count CUDA kernels per iteration")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--batches", default="", help="stage1.batch_frames values to compare at each point (0: auto)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    sys.path.insert(0, str(Path(a.tree).resolve() if a.tree else HERE))
    import torch

    if a.threads > 0:
        torch.set_num_threads(a.threads)
    if a.grid:
        grid = [tuple(int(x) for x in g.split(":")) for g in a.grid.split(",")]
    else:
        grid = [(f, r, lv) for lv in map(int, a.levels.split(",")) for r in map(int, a.res.split(","))
                for f in map(int, a.frames.split(","))]
    res = {"tree": a.tree or str(HERE), "device": a.device, "torch": torch.__version__,
           "torch_threads": torch.get_num_threads(), "points": []}
    if a.device.startswith("cuda"):
        res["gpu"] = torch.cuda.get_device_name()
    for f, r, lv in grid:
        torch.manual_seed(0)
        mesh, rig, ref, cfg = scene(Path(a.assets) / "khronos_CesiumMan.glb", f, r, lv, a.device)
        for b in ([int(x) for x in a.batches.split(",")] if a.batches else [cfg.stage1.batch_frames]):
            cfg.stage1.batch_frames = b
            pt = time_iteration(mesh, rig, ref, cfg, a.device, a.repeats, a.profile)
            pt["level"], pt["batch_frames"] = lv, b
            res["points"].append(pt)
            print(json.dumps(pt), flush=True)
    if a.fit:
        from animamimic_addon.fit import stage1 as S
        from animamimic_addon.fit import synthetic as syn

        f, r, _ = grid[0]
        mesh, rig, motion, verts, ref = syn.asset_scene(Path(a.assets) / "khronos_Fox.glb",
                                                        n_frames=f, size=r, n_tracks=300, render=True)
        cfg = __import__("animamimic_addon.config", fromlist=["Config"]).Config(device=a.device)
        cfg.render.resolution = r
        sync(a.device)
        t0 = time.perf_counter()
        _, rep = S.fit_motion(mesh, rig, ref, cfg)
        sync(a.device)
        res["fit"] = {"asset": "khronos_Fox.glb", "frames": f, "resolution": r, "seconds": time.perf_counter() - t0,
                      "iterations": rep["iterations"], "seconds_per_iteration": rep["seconds_per_iteration"],
                      "batches": rep.get("batches"), "loss": rep["loss"]}
        print(json.dumps(res["fit"]), flush=True)
    text = json.dumps(res, indent=2)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
