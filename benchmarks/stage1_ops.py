"""Stage-1 launch and sync count: aten ops and host synchronisations of one iteration, counted on the CPU.

    python benchmarks/stage1_ops.py --out stage1_ops.json [--asset FILE.glb] [--frames 49] [--res 256]

Each aten op is at least one kernel launch on CUDA; a host synchronisation is an op whose
result the host must wait for there: a scalar read (``aten::_local_scalar_dense``: ``.item()``,
``float(t)``, ``bool(t)``), a data-dependent shape (``nonzero``, ``masked_select``, ``unique``,
``repeat_interleave`` without ``output_size``), a boolean-mask index (``t[mask]``, which
calls ``nonzero``) or a ``Tensor.tolist()`` read (several values in one copy).  A ``TorchDispatchMode`` counts them for one full stage-1 iteration
(``fit.stage1.evaluate`` with backward, every batch, default settings: 49 frames, 256 px,
all loss terms) and for one visibility refresh (``update_track_visibility``, every 10th
iteration), split into forward / backward and by the engine module that issued the op.
No GPU needed; plain Python (no bpy, no warp).
"""
from __future__ import annotations

import argparse
import collections
import sys
import threading
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench.report import emit, machine  # noqa: E402

DEFAULT_ASSET = ROOT.parent / "shared" / "assets" / "khronos_Fox.glb"
SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "_unique2", "unique_dim", "unique_consecutive",
            "_unique", "nonzero_static_fallback"}


def _is_bool_index(func, args) -> bool:
    if func.__name__ not in ("index.Tensor", "index_put_.default", "index_put.default"):
        return False
    idx = args[1] if len(args) > 1 else ()
    return any(torch.is_tensor(i) and i.dtype == torch.bool for i in (idx or ()) if i is not None)


class OpCounter(TorchDispatchMode):
    """Counts aten ops, host syncs, and the engine module (file) each forward op came from."""

    def __init__(self, attribute: bool = True):
        super().__init__()
        self.ops = collections.Counter()
        self.syncs = collections.Counter()
        self.where = collections.Counter()
        self.sync_where = collections.Counter()
        self.attribute = attribute
        self.main = threading.get_ident()

    def __enter__(self):
        real, counter = torch.Tensor.tolist, self

        def tolist(t):  # a device-to-host read that dispatches no aten op on the CPU
            counter.syncs["tolist"] += 1
            if counter.attribute:
                origin, line = counter._origin()
                counter.sync_where[f"{origin}:{line} tolist"] += 1
            return real(t)

        self._real_tolist = real
        torch.Tensor.tolist = tolist
        return super().__enter__()

    def __exit__(self, *exc):
        torch.Tensor.tolist = self._real_tolist
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        self.ops[name] += 1
        sync = name if name in SYNC_OPS else None
        if name == "repeat_interleave" and kwargs.get("output_size") is None:
            sync = "repeat_interleave"
        elif _is_bool_index(func, args):
            sync = "bool_index"
        if sync:
            self.syncs[sync] += 1
        if self.attribute:
            origin, line = self._origin()
            self.where[origin] += 1
            if sync:
                self.sync_where[f"{origin}:{line} {sync}"] += 1
        return func(*args, **kwargs)

    @staticmethod
    def _origin() -> str:
        f = sys._getframe(2)
        while f is not None:
            fn = f.f_code.co_filename
            if "animamimic_addon" in fn and "torch" not in fn:
                return f"{Path(fn).parent.name}/{Path(fn).name}:{f.f_code.co_name}", f.f_lineno
            f = f.f_back
        return "backward", 0  # the autograd engine: no engine frame on the stack

    def summary(self) -> dict:
        return {"ops": int(sum(self.ops.values())), "syncs": int(sum(self.syncs.values())),
                "syncs_by_kind": dict(self.syncs.most_common()),
                "top_ops": dict(self.ops.most_common(15)),
                "by_origin": dict(self.where.most_common(20)), "syncs_by_origin": dict(self.sync_where.most_common())}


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
    batches = S.frame_batches(n_frames, s1.batch_frames)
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
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    res = count(a.asset, a.frames, a.res)
    res["machine"] = machine("cpu")
    emit(res, a.out)


if __name__ == "__main__":
    main()
