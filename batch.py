"""AnimaMimic headless batch: mesh + reference frames -> rigged, animated .blend / .glb / .fbx.

Runs both ways:
    blender -b [SCENE.blend] --python batch.py -- ARGS
    python batch.py ARGS                      (with the bpy module installed)

ARGS (see --help): --mesh FILE | --object NAME, --frames DIR|VIDEO, --out DIR, plus rig source,
stages and settings.  --demo runs the bundled CC0 demo.  Writes OUT/result.blend, OUT/result.glb,
OUT/result.fbx, OUT/report.json and OUT/preview/ (reference | result); exit code 0 on success, 2 on
bad input (or a full disk, a locked OUT) with a one-line message, 1 on an internal error, 3 when cancelled
(SIGINT / SIGTERM); nothing partial is left in OUT (life cycle: animamimic_addon/outdir.py).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent
DEMO = ROOT / "demo"


def load_extension_package(name: str = "animamimic"):
    """Import this folder (the Blender extension) as package ``name`` so relative imports work."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="batch.py", description=__doc__.split("\n\n")[0])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--mesh", help="mesh file to import (GLB/glTF/OBJ/PLY)")
    src.add_argument("--object", help="name of a mesh object in the opened scene")
    p.add_argument("--scene", default=None, help="a .blend file to open first (with --object; scripts in it never run)")
    p.add_argument("--frames", help="folder of reference frames (PNG/JPG/EXR) or a video file")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--demo", action="store_true", help="run the bundled demo (CC0 horse, walk clip)")
    p.add_argument("--rig", default=None, type=lambda s: "armature" if s == "existing" else s,
                   metavar="{heuristic,existing,file,unirig,rignet}",
                   help="rig source: heuristic | existing (the Armature the mesh has; 'armature' is the same) | file | "
                        "unirig | rignet")
    p.add_argument("--rig-file", default=None,
                   help="rig file or learned-rigger checkpoint (with --rig file/unirig/rignet)")
    p.add_argument("--camera", default=None, help="camera.json written by 'Render canonical view'")
    p.add_argument("--camera-object", default=None, help="camera object in the scene (default: the scene camera)")
    p.add_argument("--config", default=None, help="TOML config file")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="config settings on top of the preset/config (TOML values), e.g. stage2.levels=2")
    p.add_argument("--preset", default=None, choices=["quick", "default", "high"])
    p.add_argument("--stage2", default="auto", choices=["auto", "on", "off"],
                   help="auto: keep stage 2 when it lowers the loss, or reduces skinning artifacts at an equal fit "
                        "(default); on: always; off: skip")
    p.add_argument("--shape-keys", default="add", choices=["add", "replace"],
                   help="shape-key cache plays on top of the Armature (add) or instead of it (replace)")
    p.add_argument("--device", default=None, help="auto | cpu | cuda")
    p.add_argument("--fps", type=float, default=None, help="resample the frames to this fps")
    p.add_argument("--iterations", type=int, default=None, help="stage 1 iterations")
    p.add_argument("--action-name", default="AnimaMimic")
    p.add_argument("--no-export", action="store_true", help="skip the FBX/glTF exports")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    m = p.add_argument_group("many jobs", "a manifest of jobs (animamimic_addon/manifest.py), a folder each in OUT")
    m.add_argument("--manifest", default=None, help="JSONL file, one job per line: batch options without dashes + name")
    m.add_argument("--shard", default=None, metavar="I/N", help="run only shard I of N of the manifest's jobs")
    m.add_argument("--ray", default=None, metavar="auto|ADDRESS",
                   help="run the jobs as Ray tasks: auto = a local Ray instance sized to this machine")
    m.add_argument("--workers", type=int, default=None, help="jobs at once with --ray auto (default: GPUs, else cores)")
    m.add_argument("--job-threads", type=int, default=None,
                   help="threads per job in its own process (default: 1 on CPU, the cores / GPUs with GPUs)")
    m.add_argument("--job-timeout", type=float, default=None, metavar="SECONDS",
                   help="per-job time limit; each job then runs in its own process (always so with --ray)")
    return p


def parse_args(argv):
    p = build_parser()
    args = p.parse_args(argv)
    if args.manifest:
        given = [o for o in ("mesh", "object", "scene", "frames", "camera", "demo") if getattr(args, o)]
        if given:
            p.error(f"--manifest takes its jobs from the file; set --{given[0]} there (a key of each job)")
        return args
    if args.shard or args.ray or args.workers or args.job_timeout:
        p.error("--shard, --ray, --workers and --job-timeout need --manifest")
    if args.demo:
        args.mesh = args.mesh or str(DEMO / "horse.glb")
        args.frames = args.frames or str(DEMO / "frames")
        args.camera = args.camera or str(DEMO / "camera.json")
        args.preset = args.preset or "quick"
    if not args.frames:
        p.error("--frames is required (or --demo)")
    if not args.mesh and not args.object:
        p.error("give --mesh FILE or --object NAME (or --demo)")
    if args.scene and not args.object:
        p.error("--scene goes with --object NAME (the mesh object in it)")
    return args


def build_config(am, args):
    from animamimic.animamimic_addon import config as cfgmod
    if args.config:
        cfg = cfgmod.load_toml(args.config)
    else:
        cfg = cfgmod.preset(args.preset or "default")
    if args.preset and args.config:
        base = cfgmod.preset(args.preset)
        cfg.stage1.iterations = base.stage1.iterations
    if args.device:
        cfg.device = args.device
    if args.rig:
        cfg.rig.source = args.rig
    if args.rig_file:
        cfg.rig.path = args.rig_file
    if args.iterations is not None:
        cfg.stage1.iterations = args.iterations
    if args.stage2 == "off":
        cfg.stage2.enabled = False
    return cfgmod.with_settings(cfg, args.set)  # re-read through from_dict: every key's range checked


def import_mesh(bpy, path: str, keep_armature: bool, InputError):
    """Import a mesh file into an empty scene and return (mesh object, armature object or None)."""
    from animamimic.animamimic_addon.io import confine

    p = Path(path)
    if not p.is_file():
        raise InputError(path, "mesh file not found")
    ext = p.suffix.lower()
    confine.check_mesh_file(p)  # no file outside the mesh's folder reaches Blender's importer
    bpy.ops.wm.read_factory_settings(use_empty=True)
    try:
        if ext in (".glb", ".gltf"):
            # validate with the engine's reader first: one-line errors instead of importer tracebacks
            from animamimic.animamimic_addon.io import gltf as gltf_io

            gltf_io.load_asset(str(p))
            res = bpy.ops.import_scene.gltf(filepath=str(p))
        elif ext in (".obj", ".ply"):
            # same: the engine's reader names NaN/Inf vertices, bad indices and degenerate meshes first
            from animamimic.animamimic_addon.io import meshfile

            meshfile.load_mesh(str(p))
            res = (bpy.ops.wm.obj_import if ext == ".obj" else bpy.ops.wm.ply_import)(filepath=str(p))
        else:
            raise InputError(path, f"unsupported mesh format {ext!r}; use .glb, .gltf, .obj or .ply")
    except RuntimeError as e:
        raise InputError(path, f"Blender could not import it ({str(e).strip().splitlines()[-1]})") from None
    if "FINISHED" not in res:
        raise InputError(path, "Blender could not import it")
    return prepare_imported(bpy, keep_armature=keep_armature)


def open_scene(bpy, path: str, InputError):
    """Open a .blend (for --object), never running the scripts it holds."""
    p = Path(path)
    if not p.is_file():
        raise InputError(path, "scene file not found")
    if p.suffix.lower() != ".blend":
        raise InputError(path, "not a .blend file")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(p), load_ui=False, use_scripts=False)
    except RuntimeError as e:
        raise InputError(path, f"Blender could not open it ({str(e).strip().splitlines()[-1]})") from None


def worker_command() -> list:
    """How to start batch.py in a fresh process: the bpy module's Python, or Blender itself."""
    import bpy

    binary = bpy.app.binary_path
    if binary and Path(binary).name.lower().startswith("blender"):
        return [binary, "-b", "--factory-startup", "--python", str(ROOT / "batch.py"), "--"]
    return [sys.executable, str(ROOT / "batch.py")]


def prepare_imported(bpy, keep_armature: bool):
    """One mesh object (imported pieces joined) and, if kept, its Armature; else rig and actions removed."""
    arms = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"]
    # the glTF importer adds bone-display shapes (an Icosphere in 'glTF_not_exported'): not part of the mesh
    shapes = {pb.custom_shape for a in arms for pb in a.pose.bones if pb.custom_shape is not None}
    for o in list(bpy.context.scene.objects):
        if o.type == "MESH" and (o in shapes
                                 or any(c.name.startswith("glTF_not_exported") for c in o.users_collection)):
            bpy.data.objects.remove(o, do_unlink=True)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    if not meshes:
        from animamimic.animamimic_addon.errors import InputError

        raise InputError("mesh file", "no mesh object in the imported file")
    if not keep_armature:
        for o in meshes:
            mw = o.matrix_world.copy()
            for m in [m for m in o.modifiers if m.type == "ARMATURE"]:
                o.modifiers.remove(m)
            o.parent = None
            o.matrix_world = mw
            o.vertex_groups.clear()
            if o.data.shape_keys is not None:
                o.shape_key_clear()
        for a in arms:
            bpy.data.objects.remove(a, do_unlink=True)
        for act in list(bpy.data.actions):
            bpy.data.actions.remove(act)
        arms = []
        # the stripped rig's bone-tip and root empties: nothing is left for them to hold
        for o in [o for o in bpy.context.scene.objects if o.type == "EMPTY"]:
            bpy.data.objects.remove(o, do_unlink=True)
    if len(meshes) > 1:
        with bpy.context.temp_override(active_object=meshes[0], selected_editable_objects=meshes,
                                       selected_objects=meshes, object=meshes[0]):
            bpy.ops.object.join()
    mesh_obj = [o for o in bpy.context.scene.objects if o.type == "MESH"][0]
    bpy.context.view_layer.objects.active = mesh_obj
    return mesh_obj, (arms[0] if arms else None)


def remove_armature(bpy, mesh_obj, arm_obj):
    """Detach and delete an Armature (keeping the mesh where it is)."""
    mw = mesh_obj.matrix_world.copy()
    for m in [m for m in mesh_obj.modifiers if m.type == "ARMATURE"]:
        mesh_obj.modifiers.remove(m)
    mesh_obj.parent = None
    mesh_obj.matrix_world = mw
    bpy.data.objects.remove(arm_obj, do_unlink=True)


def load_inputs(bpy, args, cfg, od, InputError):
    """The mesh object (imported or from the scene), its Armature if any, the mesh record and the frames;
    the run's size estimate printed and checked against the disk."""
    from animamimic.animamimic_addon import estimate
    from animamimic.animamimic_addon.io import frames as frames_io
    from animamimic.ops import bridge

    if args.mesh:
        mesh_obj, arm_obj = import_mesh(bpy, args.mesh, cfg.rig.source == "armature", InputError)
    else:
        if args.scene:
            open_scene(bpy, args.scene, InputError)
        mesh_obj = bpy.data.objects.get(args.object)
        if mesh_obj is None:
            raise InputError(f"object {args.object!r}", "not found in the scene")
        arm_obj = mesh_obj.find_armature() if mesh_obj.type == "MESH" else None
    mesh = bridge.mesh_from_object(mesh_obj)
    frames = frames_io.load_frames(args.frames, fps=args.fps, max_pixels=cfg.perceive.max_frame_pixels,
                                   frame_cap=cfg.perceive.max_frames)
    est = estimate.estimate_run(mesh.n_vertices, mesh.n_faces, frames.n_frames, frames.images.shape[2:0:-1], cfg,
                                gpu=cfg.device.startswith("cuda"))
    print(f"[animamimic] {est.line()}", flush=True)
    estimate.check(est, od.parent, what=str(args.frames))
    return mesh_obj, arm_obj, mesh, frames


def input_camera(bpy, args, InputError):
    """The camera of --camera (a camera.json), of --camera-object, the scene's, or None (auto-framed)."""
    from animamimic.animamimic_addon.records import Camera
    from animamimic.ops import bridge

    scene = bpy.context.scene
    if args.camera:
        try:
            return Camera.from_dict(json.loads(Path(args.camera).read_text()))
        except (OSError, ValueError, KeyError) as e:
            raise InputError(args.camera, f"not a camera.json ({e})") from None
    cam_obj = bpy.data.objects.get(args.camera_object) if args.camera_object else scene.camera
    return bridge.camera_from_blender(cam_obj, scene) if cam_obj is not None else None


def run_job(args, cfg, od, job_ref, mesh, frames, cam, rig):
    """The pipeline in a Job (cancelled by the signals through ``job_ref``), its progress printed."""
    from animamimic.animamimic_addon import job as job_mod
    from animamimic.animamimic_addon import pipeline

    policy = {"auto": "if_better", "on": "always", "off": "never"}[args.stage2]

    def work(ctx):
        return pipeline.run_pipeline(mesh, frames, cfg, camera=cam, rig=rig, cache_dir=str(od.cache),
                                     ctx=ctx, stage2_policy=policy)

    job = job_mod.Job(work, name="batch")
    job_ref[0] = job
    last = [0.0, ""]

    def on_progress(p):
        now = time.time()
        if p.stage != last[1] or now - last[0] > 5:
            print(f"[animamimic] {p.line()}", flush=True)  # stage, iteration, loss, elapsed, ETA
            last[:] = [now, p.stage]

    job.on_progress = on_progress
    result = job.run()
    job_ref[0] = None
    return result


def write_back(am, bpy, args, cfg, tmp, mesh_obj, arm_obj, result):
    """Armature, Action and shape keys into the scene (the module the panel's operators use), result.blend,
    the exports and the preview; returns the export record and its seconds."""
    t0 = time.perf_counter()
    from animamimic.ops import writeback

    am.register()  # the add-on's properties, so result.blend carries what the panel reads
    if arm_obj is not None and cfg.rig.source != "armature":
        remove_armature(bpy, mesh_obj, arm_obj)
        arm_obj = None
    source = str(Path(args.frames).resolve())
    arm_obj, action, _cam, warnings = writeback.write_result(
        bpy.context, mesh_obj, result, args.action_name, source=source,
        arm_obj=arm_obj if cfg.rig.source == "armature" else None, shape_mode=args.shape_keys, frame_start=1,
        in_place=getattr(args, "in_place", False), loop=getattr(args, "loop", False))
    result.warnings.extend(warnings)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "result.blend"), check_existing=False)
    exports = {}
    if not args.no_export:
        from animamimic.ops import export_ops

        exports = export_ops.export_objects([mesh_obj, arm_obj], str(tmp / "result.glb"), str(tmp / "result.fbx"))
        if not exports.get("glb_valid", True):
            result.warnings.append(f"result.glb: {exports.get('glb_validation')}")
    t_export = time.perf_counter() - t0
    writeback.write_preview(bpy.context, mesh_obj, out_dir=str(tmp / "preview"), prefix="preview_")
    return exports, t_export


def write_report(args, cfg, tmp, result, exports, t_export, t_start):
    """report.json: what ran, its seconds, reports, warnings, exports and the whole config."""
    from animamimic.animamimic_addon import config as cfgmod
    from animamimic.animamimic_addon.io.atomic import jsonable

    report = {"version": 1, "status": "ok", "mesh": args.mesh or args.object, "frames": args.frames,
              "n_frames": int(result.motion.n_frames), "fps": float(result.motion.fps),
              "joints": result.rig.n_joints, "stage2_used": result.vertex_motion is not None,
              "seconds": dict(result.seconds, export=t_export, wall=time.time() - t_start),
              "reports": jsonable(result.reports), "warnings": result.warnings, "exports": exports,
              "config": cfgmod.to_dict(cfg)}
    (tmp / "report.json").write_text(json.dumps(report, indent=2))


def run(args) -> int:
    am = load_extension_package()
    import bpy
    from animamimic.animamimic_addon import outdir
    from animamimic.animamimic_addon.errors import InputError
    from animamimic.ops import bridge

    t_start = time.time()
    # --- life cycle: config first (no side effects), then lock OUT, temp sibling, signals -> cancel
    cfg = build_config(am, args)
    od = outdir.OutDir(args.out, cfg.cache_dir)
    out, tmp = od.out, od.tmp
    job_ref = [None]
    signals = outdir.cancel_on_signals(job_ref)
    signals.__enter__()
    try:
        od.open()
        mesh_obj, arm_obj, mesh, frames = load_inputs(bpy, args, cfg, od, InputError)
        cam = input_camera(bpy, args, InputError)
        rig = None
        if cfg.rig.source == "armature":
            if arm_obj is None:
                raise InputError(mesh_obj.name, "rig source 'armature' but the mesh has no Armature")
            rig = bridge.armature_to_rig(arm_obj, mesh_obj)
        result = run_job(args, cfg, od, job_ref, mesh, frames, cam, rig)
        # --- write back on the main thread, then the report ----------------------------------------
        exports, t_export = write_back(am, bpy, args, cfg, tmp, mesh_obj, arm_obj, result)
        write_report(args, cfg, tmp, result, exports, t_export, t_start)
        od.finish()
        for w in result.warnings:
            print(f"warning: {w}")
        print(f"[animamimic] done in {time.time() - t_start:.1f} s -> {out}")
        return 0
    except (OSError, RuntimeError) as e:  # a full or read-only disk is the environment, not a bug: exit 2
        why = outdir.disk_error(e, od.parent)
        if why:
            raise InputError(str(out), f"cannot write the results ({why})") from None
        raise
    finally:
        od.close()
        signals.__exit__(None, None, None)


def prepare_threads() -> dict:
    """Thread environment (passive OpenMP wait, pool sizes from the load) before torch, numpy and cv2 load, and
    malloc's reuse of freed memory (threads.reuse_freed_memory).

    Loads animamimic_addon/threads.py on its own: importing the extension package would import bpy first."""
    spec = importlib.util.spec_from_file_location("animamimic_threads_env", ROOT / "animamimic_addon" / "threads.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.reuse_freed_memory()  # a headless run: freed temporaries stay in the heap for the next iteration
    return mod.prepare_env()


def main(argv=None) -> int:
    if argv is None:
        argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    args = parse_args(argv)
    prepare_threads()
    if args.manifest:
        load_extension_package()
        from animamimic.animamimic_addon import manifest

        return manifest.main(args, build_parser(), run_one=main, worker_command=worker_command,
                             parse_args=parse_args)
    try:
        rc = run(args)
    except KeyboardInterrupt:  # SIGINT before the handlers are installed (imports): same as a cancel
        print("cancelled", file=sys.stderr)
        rc = 3
    except Exception as e:  # noqa: BLE001
        from animamimic.animamimic_addon.errors import Cancelled, InputError

        if isinstance(e, InputError):
            print(f"error: {e}", file=sys.stderr)
            rc = 2
        elif isinstance(e, Cancelled):
            print("cancelled", file=sys.stderr)
            rc = 3
        else:
            if args.debug:
                traceback.print_exc()
            print(f"error: internal error: {type(e).__name__}: {e} (run with --debug for a traceback)", file=sys.stderr)
            rc = 1
    return rc


if __name__ == "__main__":
    code = main()
    try:
        from animamimic.animamimic_addon import job as _job

        _job.stop_all(timeout=30)
    except Exception:  # noqa: BLE001
        pass
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
