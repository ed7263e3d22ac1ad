"""Stage-1 launch and sync count: aten ops and host synchronisations of one iteration, counted on the CPU.

    python benchmarks/stage1_ops.py --out stage1_ops.json [--asset FILE.glb] [--frames 49] [--res 256] [--tree DIR]

Each aten op is at least one kernel launch on CUDA; host synchronisations are counted as
animamimic_addon/bench/opcount.py defines them (scalar reads, data-dependent shapes, boolean-mask
indexing, ``Tensor.tolist()`` reads), for one full stage-1 iteration (``fit.stage1.evaluate``
with backward, every batch, default settings: 49 frames, 256 px, all loss terms) and for one
visibility refresh (``update_track_visibility``, every 10th iteration), split into forward /
backward and by the engine function that issued them.  ``--tree DIR`` counts another
checkout's engine (e.g. main's) with the same counter.
No GPU needed; plain Python (no bpy, no warp).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench.opcount import OpCounter  # noqa: E402
from animamimic_addon.bench.report import emit, machine  # noqa: E402

if "--tree" in sys.argv:  # count another checkout's engine (e.g. main's) with this counter
    _tree = str(Path(sys.argv[sys.argv.index("--tree") + 1]).resolve())
    for _m in [m for m in sys.modules if m == "animamimic_addon" or m.startswith("animamimic_addon.")]:
        if _m != "animamimic_addon.bench.opcount":
            del sys.modules[_m]
    sys.path.insert(0, _tree)

DEFAULT_ASSET = ROOT.parent / "shared" / "assets" / "khronos_Fox.glb"
def scene(asset: str, n_frames: int, res: int, device: str = "cpu"):
    """The asset's first clip rendered as the reference (truth known), 300 perfect tracks, default config."""
    from animamimic_addon.config import Config
    from animamimic_addon.fit import synthetic as syn
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.params import RigModel, init_params

    mesh, rig, motion, verts, ref = syn.asset_scene(asset, n_frames=n_frames, size=res, n_tracks=300, render=True)
    cfg = Config(device=device)
    cfg.render.resolution = res
    loss = VertexLoss(mesh, ref, None, cfg, device=device)
    model = RigModel(rig, mesh.vertices, device)
    params = init_params(n_frames, rig.n_joints, device)
    return mesh, rig, cfg, loss, model, params


def count(asset: str, n_frames: int, res: int) -> dict:
    import math

    from animamimic_addon.fit import stage1 as S

    mesh, rig, cfg, loss, model, params = scene(asset, n_frames, res)
    s1 = cfg.stage1
    cam = loss.cam
    batches = S.frame_batches(n_frames, S.frames_per_batch(s1.batch_frames, n_frames, "cpu", cam.width * cam.height))
    args = (model, params, loss, rig.parents, math.radians(s1.theta_hat_deg), float(s1.weights.reg), batches,
            n_frames, True)
    S.evaluate(*args)  # warm caches (face adjacency, weld): built once per fit
    for p in params.parameters():
        p.grad = None
    out = {"asset": Path(asset).name, "frames": n_frames, "resolution": res, "faces": mesh.n_faces,
           "vertices": mesh.n_vertices, "joints": rig.n_joints, "batches": len(batches)}
    with OpCounter() as c:
        S.evaluate(*args)
    out["iteration"] = c.summary()
    with OpCounter(attribute=False) as cf, torch.no_grad():
        S.evaluate(*args[:-1], False)
    out["iteration"]["forward_ops"] = int(sum(cf.ops.values()))
    out["iteration"]["backward_ops"] = out["iteration"]["ops"] - out["iteration"]["forward_ops"]
    with OpCounter() as cv, torch.no_grad():
        for s, e, _ in batches:
            v = model.vertices(params.rotations(slice(s, e)), params.translations(slice(s, e)))
            loss.update_track_visibility(v, float(s1.track_occlusion_tol), start=s)
    out["visibility_refresh"] = cv.summary()
    every = max(1, int(s1.track_occlusion_every))
    out["per_iteration_mean"] = {
        "ops": out["iteration"]["ops"] + out["visibility_refresh"]["ops"] / every,
        "syncs": out["iteration"]["syncs"] + out["visibility_refresh"]["syncs"] / every}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--asset", default=str(DEFAULT_ASSET))
    ap.add_argument("--frames", type=int, default=49)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--out", default="")
    ap.add_argument("--tree", default="", help="count the engine of another checkout (e.g. main's)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    res = count(a.asset, a.frames, a.res)
    res["tree"] = a.tree or str(ROOT)
    res["machine"] = machine("cpu")
    emit(res, a.out)


if __name__ == "__main__":
    main()
