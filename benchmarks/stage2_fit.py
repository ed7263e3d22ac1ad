"""Stage-2 material fit: how much sequential work it does and what it buys, per setting.

Runs the pipeline (rig, perception and stage 1 come from the cache after the first run) and then stage 2's
material fit once per ``--variant``, all in one process, and writes the machine-independent counts of each:
forward simulations, adjoint solves, Newton iterations per step, PCG iterations per Newton step and per adjoint
step, the loss per Adam iteration and per level, and the report's result (loss, blend-zone distortion,
self-intersections, silhouette IoU, keep decision).

    python benchmarks/stage2_fit.py --demo --out stage2_demo.json
    python benchmarks/stage2_fit.py --asset ../shared/assets/khronos_Fox.glb --out stage2_fox.json
    python benchmarks/stage2_fit.py --demo --variant base: --variant nows:stage2.newton_warm_start=false

``--asset`` renders the clip the bench harness would (its ``--frames``/``--fps``/``--res``, auto clip, azimuth 60)
from the artist rig into ``--work`` once, then runs the user's pipeline on those frames (heuristic rig, default
config unless ``--preset``/``--set``).  A variant is ``NAME:KEY=VALUE,KEY=VALUE`` on top of the run's config.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from animamimic_addon.bench.report import emit, machine  # noqa: E402
from animamimic_addon.io.atomic import atomic_write_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COUNTS = ("forward_simulations", "adjoint_solves", "search_evaluations", "iterations", "levels_run", "level_starts",
          "plateau_stops", "steps", "newton_iters", "newton_per_step", "cg_iters", "cg_per_newton",
          "adjoint_cg_iters", "adjoint_cg_per_step", "unconverged_steps", "rejected_steps", "n_tets")
RESULT = ("loss_skinning", "loss_initial", "search_loss", "search_youngs", "loss_final", "loss_per_iteration",
          "improved", "better_fit", "artifact_skinning", "artifact_stage2", "self_intersections_skinning",
          "self_intersections_stage2", "silhouette_iou_skinning", "silhouette_iou_stage2", "youngs_per_cluster",
          "seconds_sim", "seconds")


def asset_inputs(path: str, work: Path, frames: int, fps: float, res: int):
    """(mesh, frames folder, camera) of a glTF clip rendered as the bench harness renders its input (cached)."""
    from animamimic_addon import kinematics
    from animamimic_addon.camera import frame_object
    from animamimic_addon.io import frames as frames_io
    from animamimic_addon.io import gltf
    from animamimic_addon.perceive.canonical import canonical_view
    from animamimic_addon.records import Camera
    from animamimic_addon.render.clips import ease_in_from_rest, pick_clip, render_frames

    asset = gltf.load_asset(path)
    fdir, cpath = work / "frames", work / "camera.json"
    if not cpath.is_file():
        motion = gltf.sample_clip(asset, pick_clip(asset, fps, "auto"), fps, frames)
        motion = ease_in_from_rest(motion, max(2, min(8, motion.n_frames // 4)))
        true_T = kinematics.motion_vertices(asset.rig, motion, asset.mesh.vertices)
        cam = frame_object(true_T.reshape(-1, 3), res, res, azimuth_deg=60.0)
        bg = tuple(float(c) for c in canonical_view(asset.mesh, cam, background="auto", device="cpu")[0][0, 0])
        rgb, _ = render_frames(true_T, asset.mesh, cam, "cpu", background=bg)
        frames_io.save_frames(rgb, str(fdir))
        cpath.write_text(json.dumps(cam.to_dict()))
    return asset.mesh, str(fdir), Camera.from_dict(json.loads(cpath.read_text()))


def run_variant(mesh, frames, cam, cfg, cache: Path) -> dict:
    """One pipeline run (stage 2 always); the stage-2 report's counts and results."""
    from animamimic_addon import pipeline

    t0 = time.perf_counter()
    res = pipeline.run_pipeline(mesh, frames, cfg, camera=cam, cache_dir=str(cache), stage2_policy="always")
    rep = res.reports["stage2"]
    out = {k: rep.get(k) for k in COUNTS + RESULT}
    out["steps"] = out["steps"] or round(rep["newton_iters"] / max(rep["newton_per_step"], 1e-12))
    hist, starts = rep["loss_per_iteration"], rep.get("level_starts") or []
    ends = starts[1:] + [len(hist)]
    out["loss_per_level"] = [min([x for x in hist[a:b] if x is not None], default=None) for a, b in zip(starts, ends)]
    out["seconds_guard"] = (rep.get("crossing_guard") or {}).get("seconds")
    out["seconds_pipeline"] = time.perf_counter() - t0
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--demo", action="store_true", help="the bundled demo (quick preset unless --preset)")
    src.add_argument("--asset", help="a skinned, animated glTF")
    ap.add_argument("--work", default="", help="folder for the rendered frames and the pipeline cache")
    ap.add_argument("--preset", default=None, choices=["quick", "default", "high"])
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...")
    ap.add_argument("--frames", type=int, default=49)
    ap.add_argument("--fps", type=float, default=24.0)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--device", default="cpu", help="cpu, cuda (the whole pipeline runs there)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    from animamimic_addon.config import preset, with_settings
    from animamimic_addon.io import frames as frames_io
    from animamimic_addon.io import gltf
    from animamimic_addon.records import Camera

    work = Path(a.work or f"/tmp/animamimic_stage2_fit_{'demo' if a.demo else Path(a.asset).stem}")
    work.mkdir(parents=True, exist_ok=True)
    if a.demo:
        mesh, fdir = gltf.load_asset(str(ROOT / "demo" / "horse.glb")).mesh, str(ROOT / "demo" / "frames")
        cam = Camera.from_dict(json.loads((ROOT / "demo" / "camera.json").read_text()))
        base = preset(a.preset or "quick")
    else:
        mesh, fdir, cam = asset_inputs(a.asset, work, a.frames, a.fps, a.res)
        base = preset(a.preset or "default")
        base.render.resolution = a.res
    base.device = a.device
    base = with_settings(base, a.set)
    frames = frames_io.load_frames(fdir, fps=None if a.demo else a.fps)
    res = {"benchmark": "stage2_fit", "machine": machine(a.device), "config": vars(a), "variants": {}}
    for spec in a.variant or ["default:"]:
        name, _, kv = spec.partition(":")
        cfg = with_settings(base, [s for s in kv.split(",") if s.strip()])
        r = run_variant(mesh, frames, cam, cfg, work / "cache")
        res["variants"][name] = r
        print(f"# {name}: {r['forward_simulations']} forward sims, {r['adjoint_solves']} adjoints, "
              f"{r['newton_per_step']:.2f} Newton/step, {r['cg_per_newton']:.1f} PCG/Newton, "
              f"{r['adjoint_cg_per_step']:.1f} PCG/adjoint step, loss {r['loss_initial']} -> {r['loss_final']}, "
              f"sim {r['seconds_sim']:.1f} s", file=sys.stderr, flush=True)
        if a.out:  # each finished variant is on disk (a run stopped by a time limit keeps them)
            atomic_write_text(a.out, json.dumps(res, indent=2) + "\n")
    return emit(res, a.out)


if __name__ == "__main__":
    main()
