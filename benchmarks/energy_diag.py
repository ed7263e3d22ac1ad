"""Which term of stage 1's objective prefers the fitted limb over the true one?  Per-term, per-frame energies.

    python benchmarks/energy_diag.py --assets ../shared/assets --out /tmp/ed/cesium.json --quick \
        --only khronos_CesiumMan [--clip Jump] [--azimuth 60] [--set threads=1 ...]

For each asset the benchmark harness builds the case (render, rig, perceive as a user would), stage 1 fits it as
the default does (variant ``stage1``) and as variant ``oracle_3d`` does (the same rig and articulation fitted to the
true 3D vertices: "the truth" in this rig's parameters).  The default fit's objective (its loss with the track
visibility the fit ended with, its regulariser and priors, captured from ``fit_motion``) is then evaluated,
term by term and frame by frame, on

* ``fitted``: the default fit's parameters;
* ``true:<chain>``: the same, but one limb chain's local rotations (every joint of the chain, every frame)
  replaced by the oracle's (as benchmarks/limb_diag.py's diagnosis did);
* ``oracle``: the oracle's parameters entire.

Each term is reported weighted, as it enters the total (the per-frame terms divided by the clip's length as
``fit/objective.py`` sums them), per frame where the term is per frame and as the clip's total otherwise (the
clip priors: hinge, lateral, gait, abduction, ground).  ``track_selfvis`` is the track term with each pose's
own z-buffer visibility (as the depth-flip search scores hypotheses) instead of the fit's.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench import harness as H  # noqa: E402
from animamimic_addon.bench.cases import add_case_arguments, case_setup  # noqa: E402
from animamimic_addon.config import Config  # noqa: E402


class FixedParams:
    """A JointParams stand-in over fixed rotations (T, J, 3, 3) and translations (T, J, 3)."""

    bounded = None

    def __init__(self, R, t):
        self.R, self.t = R, t

    def rotations(self, frames=None):
        return self.R if frames is None else self.R[frames]

    def translations(self, frames=None):
        return self.t if frames is None else self.t[frames]


def fit_capture(mesh, rig, reference, cfg, device, loss_fn=None):
    """(motion, report, the Objective fit_motion built, the loss_fn in its final state)."""
    from animamimic_addon.fit import losses as L
    from animamimic_addon.fit import stage1 as S

    got = {}
    orig = S.Objective

    class Capture(orig):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            got["obj"] = self

    if loss_fn is None:
        loss_fn = L.VertexLoss(mesh, reference, reference.camera, cfg, device=device)
    S.Objective = Capture
    try:
        m, rep = S.fit_motion(mesh, rig, reference, cfg, loss_fn=loss_fn)
    finally:
        S.Objective = orig
    return m, rep, got["obj"], loss_fn


def rot_trans(motion, rig, device):
    R = torch.as_tensor(np.asarray(motion.rotations, np.float32), device=device)
    t = torch.as_tensor(np.asarray(motion.translations, np.float32), device=device)
    names = list(motion.names) if motion.names is not None else list(rig.names)
    idx = [names.index(n) for n in rig.names]
    return R[:, idx].contiguous(), t[:, idx].contiguous()


def terms_per_frame(obj, R, t, occlusion_tol: float) -> dict:
    """{term: (T,) weighted per-frame share or a float clip total}; the per-frame ones sum to their clip total."""
    from animamimic_addon.fit.losses import reg_from_rotations, smooth_loss, track_loss

    lf, T = obj.loss_fn, obj.n_frames
    w = lf.weights
    out = {}
    with torch.no_grad():
        M = obj.model.skinning(R, t)
        V = obj.model.vertices(R, t, M)
        idx = torch.arange(T, device=V.device)
        if lf.use_track:
            pts = lf.track_points(V)
            xy, _ = lf.project(pts)
            rob = float(lf.cfg.stage1.track_robust)
            out["track"] = w.track * track_loss(xy, lf.tracks, lf.track_vis, lf.image_size, reduction="none",
                                                robust=rob) / T
            from animamimic_addon.fit.losses import occluded_points

            hidden = occluded_points(V, lf.faces, pts, lf.render_cam, occlusion_tol * lf.diag, lf.cfg.render)
            vis = torch.where(hidden, torch.zeros_like(lf.track_vis_ref), lf.track_vis_ref)
            out["track_selfvis"] = w.track * track_loss(xy, lf.tracks, vis, lf.image_size, reduction="none",
                                                        robust=rob) / T
            out["track_visible_n"] = (lf.track_vis > 0).float().sum(1)
            out["track_selfvis_n"] = (vis > 0).float().sum(1)
        if lf.needs_render:
            per = torch.cat([lf.image_terms(V[a:a + 4], idx[a:a + 4]) for a in range(0, T, 4)], 1)
            for r, name in enumerate(lf.image_term_names()):
                out[name] = getattr(w, name) * per[r] / T
        for k, wk, name in ((1, w.smooth1, "smooth1"), (2, w.smooth2, "smooth2")):
            if wk > 0:
                s = smooth_loss(V, k, lf.diag, reduction="none") * wk / (T - k)
                out[name] = torch.cat([s.new_zeros(k), s])  # each difference on the frame it ends at
        if obj.w_reg > 0:
            out["reg"] = obj.w_reg * reg_from_rotations(R, obj.theta_hat, obj.parents, reduction="none") / T
        for p in obj.priors:
            if hasattr(p, "frames"):
                out[p.name] = p.weight * p.frames(V, M) / T
            elif getattr(p, "indexed", False):
                out[p.name] = float(p.weight * p(V, M, 0, idx, True) / T)
            else:
                out[p.name] = float(p.weight * p(V, M, 0) / T)
        for p in obj.clip_priors:
            out[p.name] = float(p.weight * p(obj.model, R, M))
    return {k: (v.cpu().numpy().astype(np.float64) if torch.is_tensor(v) else float(v)) for k, v in out.items()}


def trunk_anchor(rig, mesh, limbs, obj):
    """(T,) weighted anchor on the mean camera depth of the vertices no limb chain carries (a diagnostic)."""
    from animamimic_addon.fit.losses import depth_anchor_loss, mean_camera_depth

    anchor = next(p for p in obj.priors if p.name == "anchor")
    joints = np.concatenate([np.asarray(c.joints) for c in limbs]) if limbs else np.zeros(0, int)
    share = (rig.skin_weight * np.isin(rig.skin_index, joints)).sum(1)
    keep = torch.as_tensor(np.nonzero(share <= 0.5)[0], device=anchor.world_to_cam.device)
    rest = torch.as_tensor(mesh.vertices, device=keep.device, dtype=torch.float32)[keep]
    rest_z = mean_camera_depth(rest, anchor.world_to_cam)
    return lambda V: anchor.weight * depth_anchor_loss(V[:, keep], anchor.world_to_cam, rest_z, anchor.scale,
                                                       "none") / obj.n_frames


def signed_depths(V, bc, limbs, obj) -> dict:
    """{x_dz_<part>: (T,) signed mean camera depth of a part less its rest value, % of the diagonal (+ = farther)}
    for the whole mesh, the trunk (vertices no limb chain carries) and each limb chain."""
    from animamimic_addon.fit.losses import mean_camera_depth

    w2c = next(p for p in obj.priors if p.name == "anchor").world_to_cam
    rest = torch.as_tensor(bc.mesh.vertices, device=V.device, dtype=V.dtype)
    rig, scale = bc.rig, 100.0 / bc.mesh.diagonal()
    parts = {"mesh": np.arange(len(rest))}
    joints = np.concatenate([np.asarray(c.joints) for c in limbs]) if limbs else np.zeros(0, int)
    parts["trunk"] = np.nonzero((rig.skin_weight * np.isin(rig.skin_index, joints)).sum(1) <= 0.5)[0]
    for c in limbs:
        parts[rig.names[c.root]] = np.nonzero((rig.skin_weight * np.isin(rig.skin_index, c.joints)).sum(1) > 0.5)[0]
    out = {}
    for k, idx in parts.items():
        i = torch.as_tensor(idx, device=V.device)
        out[f"x_dz_{k}"] = ((mean_camera_depth(V[:, i], w2c) - mean_camera_depth(rest[i], w2c)) * scale
                            ).cpu().numpy().astype(np.float64)
        out[f"x_share_{k}"] = float(len(idx) / len(rest))
    return out


def total_of(terms: dict) -> float:
    """The objective's total: every term but the diagnostics (the self-visibility track term, counts, x_*)."""
    skip = ("track_selfvis", "track_visible_n", "track_selfvis_n")
    return float(sum(np.sum(v) for k, v in terms.items() if not k.startswith("x_") and k not in skip))


def run_one(path: Path, cfg: Config, args, device: str) -> dict:
    from animamimic_addon.fit import stage1 as S

    out_dir = Path(args.out).parent
    base = {"frame_res": args.res}
    t0 = time.perf_counter()
    bc = H.make_case(path, out_dir / path.stem, cfg, args, args.clip, float(args.azimuth), base, device)
    vcfg = H.variant_config(cfg, "stage1")
    m_fit, rep, obj, lf = fit_capture(bc.mesh, bc.rig, bc.reference, vcfg, device)
    print(f"[energy] {path.stem}: default fit {time.perf_counter() - t0:.0f} s, loss {rep['loss']:.5f}", flush=True)
    ocfg = H.variant_config(cfg, "oracle_3d")
    m_or, rep_o = S.fit_motion(bc.mesh, bc.rig, bc.reference, ocfg,
                               loss_fn=H.TrueVertexLoss(bc.true_T, bc.mesh.diagonal(), device))
    print(f"[energy] {path.stem}: oracle fit done {time.perf_counter() - t0:.0f} s", flush=True)
    Rf, tf = rot_trans(m_fit, bc.rig, device)
    Ro, to = rot_trans(m_or, bc.rig, device)
    check_raw, _ = obj(FixedParams(Rf, tf), False)
    s1 = vcfg.stage1
    tol = float(s1.track_occlusion_tol)
    with torch.no_grad():  # the track visibility of the returned pose (a second start may have left its own)
        lf.update_track_visibility(obj.model.vertices(Rf, tf), tol)
    check_total, _ = obj(FixedParams(Rf, tf), False)
    axis, _ = S.single_mirror_plane(bc.mesh.vertices, s1, bc.mesh.diagonal())
    art = S.articulation_of(bc.rig, bc.mesh, s1, axis)
    limbs = S._limbs(bc.rig, bc.mesh, s1, art, axis)
    poses = {"fitted": (Rf, tf), "oracle": (Ro, to)}
    w2c = np.asarray(bc.reference.camera.world_to_cam, np.float64)
    depth = {}
    for ch in limbs:
        R = Rf.clone()
        j = torch.as_tensor(np.asarray(ch.joints), device=R.device, dtype=torch.long)
        R[:, j] = Ro[:, j]
        name = f"true:{bc.rig.names[ch.root]}"
        poses[name] = (R, tf)
        # the chain's world rotations the oracle's: its root's local rotation turned by the parents' difference
        pj = int(bc.rig.parents[ch.root])
        if pj >= 0:
            Gf, Go = obj.model.globals(Rf, tf)[:, pj, :3, :3], obj.model.globals(Ro, to)[:, pj, :3, :3]
            L = obj.model.rest_local[ch.root, :3, :3]
            Rw = R.clone()
            Rw[:, ch.root] = L.T @ Gf.transpose(-1, -2) @ Go @ L @ Ro[:, ch.root]
            poses[f"trueworld:{bc.rig.names[ch.root]}"] = (Rw, tf)
        heads = np.asarray(bc.rig.rest)[:, :3, 3]  # the chain root's rest camera depth, to tell near from far
        depth[name] = float((heads[ch.root] @ w2c[:3, :3].T + w2c[:3, 3])[2])
    res = {}
    trunk = trunk_anchor(bc.rig, bc.mesh, limbs, obj)
    for name, (R, t) in poses.items():
        res[name] = terms_per_frame(obj, R, t, tol)
        res[name]["total"] = total_of(res[name])
        with torch.no_grad():
            V = obj.model.vertices(R, t)
            res[name]["x_anchor_trunk"] = trunk(V).cpu().numpy().astype(np.float64)
            res[name].update(signed_depths(V, bc, limbs, obj))
    row = {"asset": path.stem, "clip": base.get("clip"), "azimuth": float(args.azimuth), "loss_report": rep["loss"],
           "loss_recomputed_as_left": float(check_raw),
           "loss_recomputed": float(check_total), "body_init": rep.get("body_init"), "objective": rep.get("objective"),
           "chains": {n: {"rest_camera_depth": d, "joints": [bc.rig.names[k] for k in ch.joints]}
                      for (n, d), ch in zip(depth.items(), limbs)},
           "poses": {n: {k: (v.round(7).tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                     for n, r in res.items()},
           "seconds": time.perf_counter() - t0}
    return row


def table(row: dict, pose: str) -> str:
    f, g = row["poses"]["fitted"], row["poses"][pose]
    lines = [f"== {row['asset']} {row['clip']} az {row['azimuth']:g}: fitted vs {pose} (weighted, x1e3; "
             f"frames where {pose} is higher)",
             f"{'term':<16}{'fitted':>10}{pose[:12]:>14}{'diff':>10}  worse-frames"]
    for k in f:
        if k.endswith("_n") or k.startswith(("x_dz", "x_share")):
            continue
        a, b = np.asarray(f[k]), np.asarray(g[k])
        worse = f"{int((b > a + 1e-12).sum())}/{a.size}" if a.size > 1 else "clip"
        lines.append(f"{k:<16}{1e3 * a.sum():>10.3f}{1e3 * b.sum():>14.3f}{1e3 * (b.sum() - a.sum()):>+10.3f}  "
                     f"{worse}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_case_arguments(p)
    p.add_argument("--out", required=True, help="JSON file")
    args = p.parse_args(argv)
    cfg, device, assets = case_setup(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for a in assets:
        rows.append(run_one(a, cfg, args, device))
        r = rows[-1]
        print(f"[energy] loss reported {r['loss_report']:.6f} recomputed {r['loss_recomputed_as_left']:.6f}, "
              f"with the fitted pose's visibility {r['loss_recomputed']:.6f}")
        for pose in r["poses"]:
            if pose != "fitted":
                print(table(r, pose), flush=True)
        Path(args.out).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
