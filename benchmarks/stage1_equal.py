"""Same results before and after a performance change: renders, gradients and a short stage-1 fit of two trees.

    python benchmarks/stage1_equal.py --baseline /tmp/am_main --out stage1_equal.json

Each tree (this one and ``--baseline``, another checkout of the project, e.g. ``git worktree
add --detach /tmp/am_main main``) runs in its own process, with one thread: the soft render
(alpha, rgb, depth) of an asset's posed frames, the gradient of a fixed weighted sum of them
with respect to the vertices, one stage-1 evaluation (loss, terms, parameter gradients) and a
short fit (10 + 10 iterations).  Writes the largest differences; float32 summation order may
differ (scatter-adds in another order), so the bar is a tolerance, not bit equality.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ASSET = ROOT.parent / "shared" / "assets" / "khronos_Fox.glb"

PROBE = r'''
import sys, math, os
sys.path.insert(0, sys.argv[1])
import numpy as np, torch
torch.set_num_threads(1)
from animamimic_addon.config import Config
from animamimic_addon.fit import stage1 as S, synthetic as syn
from animamimic_addon.fit.losses import VertexLoss
from animamimic_addon.fit.params import RigModel, init_params
from animamimic_addon.render import render
mesh, rig, motion, verts, ref = syn.asset_scene(sys.argv[3], n_frames=12, size=96, n_tracks=200, render=True)
out = {}
v = torch.as_tensor(verts, dtype=torch.float32).requires_grad_(True)
look = {"color": torch.as_tensor(mesh.color)} if mesh.color is not None else {}
if mesh.uv is not None and mesh.texture is not None:
    look.update(uv=torch.as_tensor(mesh.uv), texture=torch.as_tensor(mesh.texture))
o = render(v, torch.as_tensor(mesh.faces), ref.camera, outputs=("alpha", "rgb", "depth"), background=0.3, **look)
g = torch.Generator().manual_seed(0)
loss = sum((o[k] * torch.rand(o[k].shape, generator=g)).sum() for k in ("alpha", "rgb", "depth"))
loss.backward()
for k in ("alpha", "rgb", "depth"):
    out["render_" + k] = o[k].detach().numpy()
out["render_grad"] = v.grad.numpy()
cfg = Config(device="cpu")
cfg.render.resolution = 96
cfg.stage1.batch_frames = 5
lf = VertexLoss(mesh, ref, None, cfg, device="cpu")
model = RigModel(rig, mesh.vertices, "cpu")
params = init_params(12, rig.n_joints, "cpu")
with torch.no_grad():
    params.rot6d.add_(0.05 * torch.randn(params.rot6d.shape, generator=g))
batches = S.frame_batches(12, 5)
total, terms = S.evaluate(model, params, lf, rig.parents, 1.5, 0.1, batches, 12, True)
out["eval_total"] = np.array(total)
out["eval_terms"] = np.array([terms[k] for k in sorted(terms)])
out["eval_grad_rot"] = params.rot6d.grad.numpy()
out["eval_grad_trans"] = params.trans.grad.numpy()
cfg.stage1.iterations, cfg.stage1.pre_iterations = 10, 10
m, rep = S.fit_motion(mesh, rig, ref, cfg)
out["fit_rotations"] = np.asarray(m.rotations)
out["fit_translations"] = np.asarray(m.translations)
out["fit_loss"] = np.array(rep["loss"])
np.savez(sys.argv[2], **out)
os._exit(0)
'''


def fingerprint(tree: Path, asset: str) -> dict:
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "fp.npz"
        subprocess.run([sys.executable, "-c", PROBE, str(tree), str(f), asset], check=True, cwd=str(tree))
        z = np.load(f)
        return {k: z[k] for k in z.files}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", required=True)
    ap.add_argument("--asset", default=str(ASSET))
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    this, base = fingerprint(ROOT, a.asset), fingerprint(Path(a.baseline).resolve(), a.asset)
    res = {"asset": Path(a.asset).name, "max_abs_diff": {}, "max_abs": {}}
    for k in base:
        res["max_abs_diff"][k] = float(np.max(np.abs(this[k] - base[k]))) if this[k].size else 0.0
        res["max_abs"][k] = float(np.max(np.abs(base[k]))) if base[k].size else 0.0
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
