"""Per limb joint and frame, the fitted against the true rotation split into flexion, abduction and twist.

Reads the fitted and true vertices (T, V, 3) that ``benchmarks/novel_diag.py --save`` writes beside its JSON
(``<asset>_<tag>.npz``), rebuilds the heuristic rig and the input camera as the benchmark does (no rendering, no
perception), and for every joint of stage 1's limb chains (the articulation model's legs and lateral limbs,
rig/articulation.py) measures, in vertex space (the artist's and the heuristic rig differ):

* each segment's world rotation from the rest pose: the best rotation (Kabsch) of the vertices that joint owns (its
  strongest skin weight), in the fit and in the truth;
* the joint's local rotation: its segment's world rotation relative to its parent segment's (the nearest ancestor
  that owns vertices), a rotation in the rest world frame;
* that rotation's axis-angle split over the joint's basis (rig/articulation.py ``joint_basis``): **flexion** about
  the body's left-right axis made perpendicular to the bone, **twist** about the bone, **abduction** about the third
  axis (out of the sagittal plane);
* the chain's axis (its root joint to its vertices' centroid) angle out of the image plane, positive away from the
  camera, as stage 1's depth-flip search measures it (fit/flip.py).

Prints, per chain, the articulation model's kind of the chain and of each joint, the rest bone direction, and per
joint the clip's mean fitted and true components with their RMS error; writes the per-frame figures as JSON
(``--out``).

    python benchmarks/novel_diag.py --assets ../shared/assets --out /tmp/nd/nd.json --quick --only khronos_CesiumMan \
        --save --set threads=1
    python benchmarks/limb_diag.py --assets ../shared/assets --npz-dir /tmp/nd --quick --only khronos_CesiumMan \
        --out /tmp/nd/limbs.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench.cases import add_case_arguments, case_assets, case_config  # noqa: E402
from animamimic_addon.config import Config  # noqa: E402

COMPONENTS = ("flex", "twist", "abd")  # the columns of the joint basis: hinge (left-right) axis, bone, third axis


def kabsch_rot(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The rotation R minimising |R (A - mean A) - (B - mean B)| over points (N, 3)."""
    a, b = A - A.mean(0), B - B.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def segment_rotations(rest: np.ndarray, X: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(T, 3, 3) world rotation of the vertices ``idx`` from the rest mesh (V, 3) to each frame of X (T, V, 3)."""
    return np.stack([kabsch_rot(rest[idx], x[idx]) for x in X])


def owners(rig, n_vertices: int) -> np.ndarray:
    """(V,) each vertex's strongest joint."""
    return rig.dense_weights(n_vertices).argmax(1)


def owning_ancestor(parents, j: int, owned: dict, min_vertices: int) -> int:
    """The nearest ancestor of ``j`` owning at least ``min_vertices`` vertices (-1: none)."""
    p = int(parents[j])
    while p >= 0 and len(owned.get(p, ())) < min_vertices:
        p = int(parents[p])
    return p


def local_components(Rj: np.ndarray, Rp: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(T, 3) degrees: the local rotation Rp^T Rj (world frame) as axis-angle components over ``basis`` columns."""
    rel = np.einsum("tba,tbc->tac", Rp, Rj)
    rv = Rotation.from_matrix(rel).as_rotvec()
    return np.degrees(rv @ basis)


def bone_angles(R: np.ndarray, bone: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """(T, 2) degrees: the rest bone direction turned by local rotations R (T, 3, 3, world frame) as (swing in the
    sagittal plane from straight down, toward the forward axis; angle out of the sagittal plane toward ``lat``)."""
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.cross(up, lat)
    d = R @ bone
    return np.degrees(np.stack([np.arctan2(d @ fwd, -(d @ up)), np.arcsin(np.clip(d @ lat, -1, 1))], -1))


def limb_axis_angles(v: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """(T, 2) degrees: unit directions v (T, 3) as (swing in the sagittal plane from straight down toward forward,
    angle out of the sagittal plane toward ``lat``)."""
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.cross(up, lat)
    return np.degrees(np.stack([np.arctan2(v @ fwd, -(v @ up)), np.arcsin(np.clip(v @ lat, -1, 1))], -1))


def out_of_plane(X: np.ndarray, head: np.ndarray, idx: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """(T,) degrees: the angle of the axis from the posed joint ``head`` (T, 3) to the centroid of vertices ``idx``
    out of the plane perpendicular to the viewing ray through ``head``, positive away from the camera."""
    v = X[:, idx].mean(1) - head
    d = head - eye
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return np.degrees(np.arcsin(np.clip((v * d).sum(-1), -1, 1)))


def posed_head(rest_head: np.ndarray, Rp: np.ndarray, rest: np.ndarray, X: np.ndarray, idx: np.ndarray):
    """(T, 3) a joint's head carried rigidly by its parent segment (vertices ``idx``, rotations Rp)."""
    c0 = rest[idx].mean(0)
    return np.einsum("tab,b->ta", Rp, rest_head - c0) + X[:, idx].mean(1)


def case_inputs(path: Path, cfg: Config, args):
    """(mesh, heuristic rig, input camera, clip name) as the benchmark builds them (no rendering or perception)."""
    from animamimic_addon import kinematics
    from animamimic_addon.camera import frame_object
    from animamimic_addon.io import gltf
    from animamimic_addon.render.clips import ease_in_from_rest, pick_clip
    from animamimic_addon.rig import make_rig

    asset = gltf.load_asset(str(path))
    clip = pick_clip(asset, args.fps, args.clip)
    motion = gltf.sample_clip(asset, clip, args.fps, args.frames, loop=False)
    motion = ease_in_from_rest(motion, max(2, min(8, motion.n_frames // 4)))
    true_T = kinematics.motion_vertices(asset.rig, motion, asset.mesh.vertices)
    cam = frame_object(true_T.reshape(-1, 3), args.res, args.res, azimuth_deg=float(args.azimuth))
    return asset.mesh, make_rig(asset.mesh, cfg.rig), cam, clip


def diagnose(path: Path, cfg: Config, args) -> dict:
    """Per limb chain of the heuristic rig: its kinds and, per joint, fitted and true flexion/twist/abduction."""
    from animamimic_addon.fit import stage1 as S
    from animamimic_addon.rig.articulation import bone_directions, joint_basis

    mesh, rig, cam, clip = case_inputs(path, cfg, args)
    data = np.load(Path(args.npz_dir) / f"{path.stem}_{args.tag}.npz")
    P, Q = data["pred"].astype(np.float64), data["true"].astype(np.float64)
    rest = np.asarray(mesh.vertices, np.float64)
    s1 = cfg.stage1
    axis, _ = S.single_mirror_plane(mesh.vertices, s1, mesh.diagonal())
    art = S.articulation_of(rig, mesh, s1, axis)
    limbs = S._limbs(rig, mesh, s1, art, axis)
    heads = np.asarray(rig.rest, np.float64)[:, :3, 3]
    bones = bone_directions(heads, np.asarray(rig.parents), rig.tails)
    own = owners(rig, len(rest))
    owned = {j: np.nonzero(own == j)[0] for j in range(rig.n_joints)}
    eye = np.asarray(cam.position if hasattr(cam, "position") else np.linalg.inv(cam.world_to_cam)[:3, 3])
    lat = None if axis is None else np.asarray(axis, np.float64)
    out = {"asset": path.stem, "clip": clip, "azimuth": float(args.azimuth), "lateral": None if lat is None else
           lat.tolist(), "note": art.note if art is not None else "", "chains": []}
    for ch in limbs:
        kind = next((k for c, k in art.chains if c[0] == ch.root), "?")
        idx_all = np.nonzero(np.isin(own, ch.joints))[0]
        row = {"root": rig.names[ch.root], "kind": kind, "joints": []}
        p0 = owning_ancestor(rig.parents, ch.root, owned, 4)
        if len(idx_all) >= 3 and p0 >= 0:
            hp = posed_head(heads[ch.root], segment_rotations(rest, P, owned[p0]), rest, P, owned[p0])
            hq = posed_head(heads[ch.root], segment_rotations(rest, Q, owned[p0]), rest, Q, owned[p0])
            row["out_of_plane_fit"] = out_of_plane(P, hp, idx_all, eye).round(1).tolist()
            row["out_of_plane_true"] = out_of_plane(Q, hq, idx_all, eye).round(1).tolist()
        if len(idx_all) >= 3 and p0 >= 0 and lat is not None:  # the whole limb's axis in its trunk segment's frame
            for X, key in ((P, "fit"), (Q, "true")):
                Rp = segment_rotations(rest, X, owned[p0])
                h = posed_head(heads[ch.root], Rp, rest, X, owned[p0])
                v = np.einsum("tba,tb->ta", Rp, X[:, idx_all].mean(1) - h)  # back in the trunk's rest frame
                v /= np.linalg.norm(v, axis=-1, keepdims=True)
                row[f"axis_{key}"] = limb_axis_angles(v, lat).round(1).tolist()
        for j in ch.joints:
            p = owning_ancestor(rig.parents, int(j), owned, 4)
            if len(owned[int(j)]) < 4 or p < 0:
                continue
            B = joint_basis(bones[j], lat)
            RjP, RpP = segment_rotations(rest, P, owned[int(j)]), segment_rotations(rest, P, owned[p])
            RjQ, RpQ = segment_rotations(rest, Q, owned[int(j)]), segment_rotations(rest, Q, owned[p])
            cf, ct = local_components(RjP, RpP, B), local_components(RjQ, RpQ, B)
            relP, relQ = np.einsum("tba,tbc->tac", RpP, RjP), np.einsum("tba,tbc->tac", RpQ, RjQ)
            af = bone_angles(relP, bones[j], lat) if lat is not None else np.zeros((len(P), 2))
            at = bone_angles(relQ, bones[j], lat) if lat is not None else np.zeros((len(P), 2))
            row["joints"].append({"joint": rig.names[j], "kind": art.kinds[j], "bone": bones[j].round(2).tolist(),
                                  "parent": rig.names[p], "fit": cf.round(1).tolist(), "true": ct.round(1).tolist(),
                                  "rms_err": dict(zip(COMPONENTS, np.sqrt(((cf - ct) ** 2).mean(0)).round(1).tolist())),
                                  "mean_fit": dict(zip(COMPONENTS, cf.mean(0).round(1).tolist())),
                                  "mean_true": dict(zip(COMPONENTS, ct.mean(0).round(1).tolist())),
                                  "range_true": dict(zip(COMPONENTS, np.ptp(ct, 0).round(1).tolist())),
                                  "bone_fit": af.round(1).tolist(), "bone_true": at.round(1).tolist()})
        out["chains"].append(row)
    return out


def report(res: dict) -> str:
    lines = [f"== {res['asset']} ({res['clip']}, azimuth {res['azimuth']:g}); lateral {res['lateral']}; {res['note']}"]
    for ch in res["chains"]:
        oop = ""
        if "out_of_plane_fit" in ch:
            f, t = np.array(ch["out_of_plane_fit"]), np.array(ch["out_of_plane_true"])
            oop = (f" out-of-plane fit {f.mean():+.1f} [{f.min():+.0f},{f.max():+.0f}] true {t.mean():+.1f} "
                   f"[{t.min():+.0f},{t.max():+.0f}] rms {np.sqrt(((f - t) ** 2).mean()):.1f}")
        lines.append(f"  chain {ch['root']} ({ch['kind']}){oop}")
        if "axis_fit" in ch:
            f, t = np.array(ch["axis_fit"]), np.array(ch["axis_true"])
            for k, name in enumerate(("sagittal", "lateral")):
                lines.append(f"    limb axis {name:<8} fit " + " ".join(f"{x:+4.0f}" for x in f[:, k]))
                lines.append(f"    limb axis {name:<8} true" + " ".join(f"{x:+4.0f}" for x in t[:, k]))
            lines.append("    out-of-plane     fit " + " ".join(f"{x:+4.0f}" for x in ch["out_of_plane_fit"]))
            lines.append("    out-of-plane     true" + " ".join(f"{x:+4.0f}" for x in ch["out_of_plane_true"]))
        for jr in ch["joints"]:
            comp = "  ".join(f"{c} fit {jr['mean_fit'][c]:+6.1f} true {jr['mean_true'][c]:+6.1f} "
                             f"(range {jr['range_true'][c]:5.1f}) rms {jr['rms_err'][c]:5.1f}" for c in COMPONENTS)
            lines.append(f"    {jr['joint']:>12} {jr['kind']:<10} bone {jr['bone']}: {comp}")
            bf, bt = np.array(jr["bone_fit"]), np.array(jr["bone_true"])
            lines.append(f"{'':>18}bone direction: sagittal fit {bf[:, 0].mean():+6.1f} true {bt[:, 0].mean():+6.1f} "
                         f"(range {np.ptp(bt[:, 0]):5.1f}) rms {np.sqrt(((bf[:, 0] - bt[:, 0]) ** 2).mean()):5.1f}; "
                         f"lateral fit {bf[:, 1].mean():+6.1f} true {bt[:, 1].mean():+6.1f} "
                         f"(range {np.ptp(bt[:, 1]):5.1f}) rms {np.sqrt(((bf[:, 1] - bt[:, 1]) ** 2).mean()):5.1f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_case_arguments(p)
    p.add_argument("--npz-dir", required=True, help="folder of novel_diag.py --save's npz files")
    p.add_argument("--out", default=None, help="JSON file")
    p.add_argument("--tag", default="stage1")
    args = p.parse_args(argv)
    cfg = case_config(args)
    assets = case_assets(args)
    rows = []
    for a in assets:
        if not (Path(args.npz_dir) / f"{a.stem}_{args.tag}.npz").exists():
            continue
        rows.append(diagnose(a, cfg, args))
        print(report(rows[-1]), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"command": " ".join(sys.argv), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
