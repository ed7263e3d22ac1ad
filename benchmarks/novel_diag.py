"""Where does stage 1's novel-view error come from?  Ground-truth substitution in vertex space.

    python benchmarks/novel_diag.py --assets ../shared/assets --out out/diag/novel_diag.json --quick \
        --only khronos_CesiumMan khronos_Fox [--clip run] [--azimuth 60] [--set KEY=VALUE ...]

For each asset the benchmark harness (animamimic_addon/bench/harness.py) renders the clip, rigs and perceives as a
user would and fits stage 1 (variant ``stage1`` unless ``--variant``).  The fitted vertices (T, V, 3) share the
truth's mesh, so parts of the truth can be put into the fit per frame, in vertex space (the heuristic rig and the
artist's differ, so joint substitution is not possible), and the vertex error, input IoU and novel IoU (+-45
degrees about the vertical) re-measured after each correction:

- ``depth_ray``: the fit moved along the viewing ray through its centroid until the centroid has the truth's
  camera depth (the image barely changes: the pinhole's depth ambiguity of the whole body);
  ``depth_ray_mean``: one such offset for the whole clip (the mean depth error only), ``depth_ray_drift``: the
  per-frame offset less its clip mean (the depth trajectory only);
- ``depth_scale``: the fit scaled about the camera centre by the best factor per frame (image unchanged);
- ``translation``: the fit's centroid moved onto the truth's (the whole root translation);
- ``rotation``: the fit turned about its centroid by the best rotation onto the truth (Kabsch; global
  orientation), ``yaw``: the best turn about the vertical alone;
- ``rigid``: rotation and translation;
- ``limb:<joint>`` / ``all_limbs``: the vertices a limb chain of the heuristic rig carries (stage 1's limb chains,
  fit/flip.py) replaced by the truth's, carried into the fit's body frame by the rigid alignment of the other
  vertices (the limb's true articulation, the fit's body); ``body``: the other way round (the true body pose, the
  fit's limbs);
- ``rigid+all_limbs``: both (close to the truth: a check);
- ``torso_rigid`` / ``torso_rotation`` / ``torso_translation``: the fit carried by the best rigid motion of its
  non-limb vertices onto the truth's (the true root pose, the fit's articulation), its rotation about the torso's
  centroid alone, its translation alone;
- ``vertex_depth``: every vertex moved along its own viewing ray to its true depth (the image unchanged: the most
  any depth prior could recover), ``limb_depth`` / ``body_depth``: the same for the limb / the other vertices
  only; ``limb_image``: the limb vertices moved to their true image positions at the fit's depths (the image error
  of the limbs alone).

Writes one JSON (``--out``) with per-asset rows and per-correction means, and the fitted and true vertices as npz
beside it (``--save``) so that corrections can be re-run without fitting again (``--from-npz``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench import harness as H  # noqa: E402
from animamimic_addon.bench import metrics as M  # noqa: E402
from animamimic_addon.bench.cases import add_case_arguments, case_setup  # noqa: E402
from animamimic_addon.config import Config  # noqa: E402
from animamimic_addon.render.clips import render_frames  # noqa: E402


def to_cam(P: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    return P @ w2c[:3, :3].T + w2c[:3, 3]


def to_world(P: np.ndarray, w2c: np.ndarray) -> np.ndarray:
    return (P - w2c[:3, 3]) @ w2c[:3, :3]


def kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rotation R minimising |R (A - mean A) - (B - mean B)| over points (N, 3)."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def depth_offsets(Pc: np.ndarray, Qc: np.ndarray) -> np.ndarray:
    """(T,) factor f per frame: the centroid c moved to c * f has the truth's centroid depth."""
    return Qc.mean(1)[:, 2] / Pc.mean(1)[:, 2]


def along_ray(Pc: np.ndarray, f: np.ndarray) -> np.ndarray:
    c = Pc.mean(1, keepdims=True)
    return Pc + c * (f[:, None, None] - 1.0)


def rigid_onto(A: np.ndarray, B: np.ndarray, idx=None) -> tuple:
    """(R, t) per frame with R A + t ~ B over the vertices ``idx`` (all when None); A, B (T, V, 3)."""
    Rs, ts = [], []
    for a, b in zip(A, B):
        sa, sb = (a, b) if idx is None else (a[idx], b[idx])
        R = kabsch(sa, sb)
        Rs.append(R)
        ts.append(sb.mean(0) - sa.mean(0) @ R.T)
    return np.stack(Rs), np.stack(ts)


def apply(Rs, ts, A):
    return np.einsum("tij,tvj->tvi", Rs, A) + ts[:, None]


def yaw_about_centroid(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """P (world, T, V, 3) turned per frame about the vertical through its centroid by the best angle onto Q."""
    out = P.copy()
    for t in range(P.shape[0]):
        a, b = P[t, :, :2] - P[t, :, :2].mean(0), Q[t, :, :2] - Q[t, :, :2].mean(0)
        ang = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())
        c, s = np.cos(ang), np.sin(ang)
        out[t, :, :2] = a @ np.array([[c, s], [-s, c]]) + P[t, :, :2].mean(0)
    return out


def limb_parts(rig, mesh, cfg: Config) -> dict:
    """{chain root joint name: vertex indices} of stage 1's limb chains (vertices whose skin weight is mostly
    the chain's)."""
    from animamimic_addon.fit import stage1 as S

    s1 = cfg.stage1
    axis, _ = S.single_mirror_plane(mesh.vertices, s1, mesh.diagonal())
    art = S.articulation_of(rig, mesh, s1, axis)
    out = {}
    for ch in S._limbs(rig, mesh, s1, art, axis):
        own = np.isin(rig.skin_index, ch.joints)
        share = (rig.skin_weight * own).sum(1)
        idx = np.nonzero(share > 0.5)[0]
        if len(idx) >= 3:
            out[rig.names[ch.root]] = idx
    return out


def corrections(P: np.ndarray, Q: np.ndarray, w2c: np.ndarray, parts: dict) -> dict:
    """{name: corrected world vertices (T, V, 3)} of the fit P against the truth Q."""
    Pc, Qc = to_cam(P, w2c), to_cam(Q, w2c)
    f = depth_offsets(Pc, Qc)
    dz = Pc.mean(1)[:, 2] * (f - 1.0)  # the depth change per frame
    zc = Pc.mean(1)[:, 2]
    out = {"fitted": P,
           "depth_ray": to_world(along_ray(Pc, f), w2c),
           "depth_ray_mean": to_world(along_ray(Pc, 1.0 + dz.mean() / zc), w2c),
           "depth_ray_drift": to_world(along_ray(Pc, 1.0 + (dz - dz.mean()) / zc), w2c)}
    s = (Pc * Qc).sum((1, 2)) / (Pc * Pc).sum((1, 2))
    out["depth_scale"] = to_world(Pc * s[:, None, None], w2c)
    out["translation"] = P - P.mean(1, keepdims=True) + Q.mean(1, keepdims=True)
    Rs, ts = rigid_onto(P, Q)
    rigid = apply(Rs, ts, P)
    out["rotation"] = rigid - rigid.mean(1, keepdims=True) + P.mean(1, keepdims=True)
    out["yaw"] = yaw_about_centroid(P, Q)
    out["rigid"] = rigid
    ray = Pc * (Qc[..., 2] / Pc[..., 2])[..., None]  # every vertex along its own ray to its true depth
    out["vertex_depth"] = to_world(ray, w2c)
    limb_idx = np.unique(np.concatenate(list(parts.values()))) if parts else np.zeros(0, int)
    body_idx = np.setdiff1d(np.arange(P.shape[1]), limb_idx)
    if len(limb_idx) and len(body_idx) >= 3:
        Rb, tb = rigid_onto(Q, P, body_idx)  # the truth carried into the fit's body frame
        Qb = apply(Rb, tb, Q)
        for name, idx in parts.items():
            x = P.copy()
            x[:, idx] = Qb[:, idx]
            out[f"limb:{name}"] = x
        x = P.copy()
        x[:, limb_idx] = Qb[:, limb_idx]
        out["all_limbs"] = x
        for name, idx in [("limb_depth", limb_idx), ("body_depth", body_idx)] + \
                [(f"limb_depth:{n}", i) for n, i in parts.items()]:
            x = Pc.copy()
            x[:, idx] = ray[:, idx]
            out[name] = to_world(x, w2c)
        x = Qc.copy()  # the limbs' true image positions at the fit's depths
        x[:, limb_idx] = Qc[:, limb_idx] * (Pc[:, limb_idx, 2] / Qc[:, limb_idx, 2])[..., None]
        y = Pc.copy()
        y[:, limb_idx] = x[:, limb_idx]
        out["limb_image"] = to_world(y, w2c)
        Rt, tt = rigid_onto(P, Q, body_idx)  # the fit carried by its torso's best rigid motion onto the truth's
        out["torso_rigid"] = apply(Rt, tt, P)
        cb = P[:, body_idx].mean(1, keepdims=True)
        out["torso_rotation"] = np.einsum("tij,tvj->tvi", Rt, P - cb) + cb
        out["torso_translation"] = P - cb + Q[:, body_idx].mean(1, keepdims=True)
        Rl, tl = rigid_onto(P, Q, body_idx)  # the fit's limbs carried onto the true body
        x = Q.copy()
        x[:, limb_idx] = apply(Rl, tl, P)[:, limb_idx]
        out["body"] = x
        x = rigid.copy()
        Rr, tr = rigid_onto(Q, rigid, body_idx)
        x[:, limb_idx] = apply(Rr, tr, Q)[:, limb_idx]
        out["rigid+all_limbs"] = x
    return out


def depth_stats(P: np.ndarray, Q: np.ndarray, w2c: np.ndarray, diag: float) -> dict:
    """Centroid depth error (% of the diagonal): its mean, its spread over frames; the true and fitted depth ranges;
    the mean angle (degrees) of the best rotation onto the truth."""
    zp, zq = to_cam(P, w2c).mean(1)[:, 2], to_cam(Q, w2c).mean(1)[:, 2]
    e = (zp - zq) / diag * 100
    Rs, _ = rigid_onto(P, Q)
    ang = np.degrees(np.arccos(np.clip((np.trace(Rs, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"centroid_depth_err_mean_pct": float(e.mean()), "centroid_depth_err_abs_pct": float(np.abs(e).mean()),
            "centroid_depth_err_std_pct": float(e.std()), "true_depth_range_pct": float(np.ptp(zq) / diag * 100),
            "fit_depth_range_pct": float(np.ptp(zp) / diag * 100), "rotation_err_deg_mean": float(ang.mean()),
            "rotation_err_deg_max": float(ang.max())}


def score(X: np.ndarray, Q: np.ndarray, bc, device: str) -> dict:
    diag = bc.mesh.diagonal()
    _, alpha = render_frames(X, bc.mesh, bc.cam, device, background=bc.bg)
    ious = [M.mask_iou(render_frames(X, bc.mesh, c, device, background=bc.bg)[1], t[1])
            for c, t in zip(bc.novel, bc.truth_novel)]
    return {"vertex_err_pct_diag": M.vertex_error_pct(X, Q, diag), "input_mask_iou": M.mask_iou(alpha, bc.ref_alpha),
            "novel_mask_iou": float(np.mean(ious)), "novel_iou_left": ious[0], "novel_iou_right": ious[1]}


def run_one(path: Path, cfg: Config, args, device: str) -> dict:
    out_dir = Path(args.out).parent
    base = {"frame_res": args.res}
    t0 = time.perf_counter()
    bc = H.make_case(path, out_dir / path.stem, cfg, args, args.clip, float(args.azimuth), base, device)
    if bc is None:
        return {"asset": path.stem, "status": "no clip"}
    npz = out_dir / f"{path.stem}_{args.tag}.npz"
    if args.from_npz and npz.exists():
        P = np.load(npz)["pred"]
        row = {"stage1": "from npz"}
    else:
        row = {}
        vcfg = H.variant_config(cfg, args.variant)
        P = H.predict_variant(args.variant, vcfg, bc, device, {}, {}, {}, row)
        if args.save:
            np.savez_compressed(npz, pred=P.astype(np.float32), true=bc.true_T.astype(np.float32))
    t_fit = time.perf_counter() - t0
    Q = bc.true_T.astype(np.float64)
    w2c = bc.cam.world_to_cam
    parts = limb_parts(bc.rig, bc.mesh, cfg)
    res = {name: score(X.astype(np.float32), Q, bc, device)
           for name, X in corrections(P.astype(np.float64), Q, w2c, parts).items()}
    return {"asset": path.stem, "clip": base.get("clip"), "azimuth": float(args.azimuth), "status": "ok",
            "stage1": row.get("stage1"), "limbs": {k: int(len(v)) for k, v in parts.items()},
            "depth": depth_stats(P.astype(np.float64), Q, w2c, bc.mesh.diagonal()), "corrections": res,
            "seconds_fit": t_fit, "seconds_total": time.perf_counter() - t0}


def means(rows: list) -> dict:
    ok = [r for r in rows if r.get("status") == "ok"]
    names = [n for n in ok[0]["corrections"] if not n.startswith("limb:")] if ok else []
    out = {}
    for n in names:
        rs = [r["corrections"][n] for r in ok if n in r["corrections"]]
        out[n] = {k: float(np.mean([x[k] for x in rs])) for k in ("vertex_err_pct_diag", "input_mask_iou",
                                                                    "novel_mask_iou")} | {"assets": len(rs)}
    return out


TABLE = ("fitted", "depth_ray", "depth_ray_drift", "translation", "rotation", "torso_rigid", "vertex_depth",
         "limb_depth", "limb_image", "all_limbs", "body")


def table(rows: list, key: str = "novel_mask_iou") -> str:
    """Markdown: one row per asset, one column per correction of ``TABLE`` (``key`` of each; - where absent)."""
    ok = [r for r in rows if r.get("status") == "ok"]
    lines = ["| asset | clip | " + " | ".join(TABLE) + " |", "|---|---|" + "---|" * len(TABLE)]
    for r in ok:
        c = r["corrections"]
        lines.append(f"| {r['asset']} | {r['clip']} | " + " | ".join(
            f"{c[n][key]:.3f}" if n in c else "-" for n in TABLE) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_case_arguments(p)
    p.add_argument("--out", required=True, help="JSON file")
    p.add_argument("--variant", default="stage1", choices=H.VARIANTS)
    p.add_argument("--tag", default="stage1", help="name of the npz files of the fits")
    p.add_argument("--save", action="store_true", help="save fitted and true vertices as npz beside --out")
    p.add_argument("--from-npz", action="store_true", help="reuse saved fits instead of fitting")
    args = p.parse_args(argv)
    cfg, device, assets = case_setup(args)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    rows = []
    for a in assets:
        rows.append(run_one(a, cfg, args, device))
        r = rows[-1]
        for n, m in (r.get("corrections") or {}).items():
            print(f"[diag] {a.stem} {n}: {m['vertex_err_pct_diag']:.2f} / {m['input_mask_iou']:.3f} / "
                  f"{m['novel_mask_iou']:.3f}", flush=True)
        Path(args.out).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows, "means": means(rows)},
                                             indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
