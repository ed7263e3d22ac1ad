"""The engine pipeline end to end on a real asset, as batch and the benchmark drive it."""
from pathlib import Path

import numpy as np

from animamimic_addon import camera as C
from animamimic_addon import config, kinematics
from animamimic_addon.io import gltf
from animamimic_addon.pipeline import run_pipeline
from animamimic_addon.records import Frames
from animamimic_addon.render.clips import ease_in_from_rest, render_frames


def _scene(assets_dir, n=6, res=64):
    a = gltf.load_asset(str(assets_dir / "khronos_CesiumMan.glb"))
    m = ease_in_from_rest(gltf.sample_clip(a, 0, 12.0, n), 2)
    true = kinematics.motion_vertices(a.rig, m, a.mesh.vertices)
    cam = C.frame_object(true.reshape(-1, 3), res, res, azimuth_deg=60)
    rgb, _ = render_frames(true, a.mesh, cam)
    return a, Frames(rgb, 12.0), cam


def _tiny():
    cfg = config.from_dict({"device": "cpu", "stage1": {"iterations": 4, "pre_iterations": 5},
                            "perceive": {"n_tracks": 60}, "stage2": {"enabled": False}})
    return cfg


def test_pipeline_resumes_from_checkpoints(assets_dir, tmp_path):
    a, frames, cam = _scene(assets_dir)
    cfg = _tiny()
    r1 = run_pipeline(a.mesh, frames, cfg, camera=cam, rig=a.rig, cache_dir=str(tmp_path))
    r2 = run_pipeline(a.mesh, frames, cfg, camera=cam, rig=a.rig, cache_dir=str(tmp_path))
    assert "stage1" in r2.reports.get("resumed", []) and "stage1" not in r1.reports.get("resumed", [])
    assert np.array_equal(r1.motion.rotations, r2.motion.rotations)
    cfg.stage1.iterations += 1  # a changed setting must not reuse the stale checkpoint
    r3 = run_pipeline(a.mesh, frames, cfg, camera=cam, rig=a.rig, cache_dir=str(tmp_path))
    assert "stage1" not in r3.reports.get("resumed", [])


def test_pipeline_fits_large_meshes_on_a_proxy(assets_dir, tmp_path):
    a, frames, cam = _scene(assets_dir)
    cfg = _tiny()
    cfg.max_fit_faces = a.mesh.n_faces // 4
    cfg.stage2.enabled = True
    r = run_pipeline(a.mesh, frames, cfg, camera=cam, rig=a.rig)
    assert any("proxy" in w for w in r.warnings)
    assert r.vertex_motion is None  # stage 2 is not run on the proxy
    assert r.rig.skin_index.shape[0] == a.mesh.n_vertices  # the full rig comes back
    v = kinematics.motion_vertices(r.rig, r.motion, a.mesh.vertices)
    assert v.shape == (frames.n_frames, a.mesh.n_vertices, 3) and np.isfinite(v).all()


def test_progress_fraction_moves_inside_each_stage_so_the_eta_shrinks(assets_dir):
    """The overall fraction (and the ETA computed from it) advances with stage 1's iterations, not only between
    stages: a run whose fraction stood still through stage 1 showed an ETA that grew the whole stage."""
    from animamimic_addon.job import Job, eta_seconds

    a, frames, cam = _scene(assets_dir)
    cfg = _tiny()
    seen = []
    job = Job(lambda ctx: run_pipeline(a.mesh, frames, cfg, camera=cam, rig=a.rig, ctx=ctx), name="eta")
    job.on_progress = lambda p: seen.append((p.stage, p.iteration, p.total, p.fraction))
    job.run()
    fr = [f for *_, f in seen]
    assert all(b >= a_ - 1e-9 for a_, b in zip(fr, fr[1:])), fr  # never goes back
    s1 = [(it, tot, f) for st, it, tot, f in seen if st == "stage1" and tot]
    assert len(s1) >= 3 and s1[-1][2] > s1[0][2] + 0.3, s1  # stage 1 carries most of a run without stage 2
    # at the same elapsed time, later iterations mean less time left
    assert eta_seconds(10.0, s1[-1][2]) < eta_seconds(10.0, s1[1][2])


def test_span_context_maps_a_part_into_its_span():
    from animamimic_addon.job import SpanContext, stage_spans

    got = []

    class Rec:
        cancelled = False

        def progress(self, stage, iteration=0, total=0, loss=None, message="", fraction=None, losses=None):
            got.append((stage, fraction))

    sub = SpanContext(Rec(), 0.2, 0.6, prefix="Walk: ")
    sub.progress("stage1", 5, 10)
    sub.progress("stage1", message="no fraction, no total")
    sub.progress("stage1", 2, 10)  # a sub-step counting its own iterations: held, not sent back
    sub.progress("rig", fraction=2.0)  # clamped to the span
    assert got == [("Walk: stage1", 0.4), ("Walk: stage1", None), ("Walk: stage1", 0.4), ("Walk: rig", 0.6)]
    spans = stage_spans(["rig", "stage1"], {"rig": 1.0, "stage1": 3.0, "stage2": 4.0})
    assert spans == {"rig": (0.0, 0.25), "stage1": (0.25, 1.0)}


def test_setup_starts_the_optimizer_import_on_a_thread_once():
    """torch.optim's first call imports torch._dynamo (seconds); setup_torch starts that import beside the rig and
    perception stages, once per process (a fresh interpreter, so the import is not already done)."""
    import subprocess
    import sys

    code = ("import sys, threading\n"
            "from animamimic_addon import pipeline\n"
            "from animamimic_addon.config import Config\n"
            "assert 'torch._dynamo' not in sys.modules\n"
            "pipeline.setup_torch(Config())\n"
            "t = pipeline.warm_optimizer_import()\n"
            "assert isinstance(t, threading.Thread) and t.name == 'animamimic-warm-import'\n"
            "pipeline.setup_torch(Config())\n"
            "assert pipeline.warm_optimizer_import() is t\n"
            "t.join(120)\n"
            "assert 'torch._dynamo' in sys.modules\n"
            "print('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=str(Path(__file__).resolve().parents[1]))
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
