"""The benchmark command end to end on the smallest shared asset, with tiny settings."""
import json

import numpy as np
import pytest

from animamimic_addon.bench import harness, metrics
from animamimic_addon.records import Motion

KEYS = {"vertex_err_pct_diag", "input_ssim", "input_psnr", "input_mask_iou", "novel_mask_iou", "novel_ssim",
        "jitter", "track_err_px"}


def test_metrics_basic():
    a = np.zeros((2, 8, 8), np.float32)
    a[:, 2:6, 2:6] = 1
    b = np.roll(a, 2, axis=2)
    assert metrics.mask_iou(a, a) == 1.0
    assert abs(metrics.mask_iou(a, b) - 8 / 24) < 1e-9
    img = np.random.default_rng(0).random((2, 32, 32, 3))
    assert metrics.ssim(img, img) == pytest.approx(1.0)
    assert metrics.ssim(img, 1 - img) < 0.5
    assert metrics.psnr(img, img + 0.1) == pytest.approx(20.0, abs=1e-6)
    x = np.zeros((5, 3, 3))
    assert metrics.vertex_error_pct(x + [1, 0, 0], x, 10.0) == pytest.approx(10.0)
    lin = np.arange(6, dtype=float)[:, None, None] * np.ones((6, 2, 3))
    assert metrics.jitter_pct(lin, 1.0, 24) == pytest.approx(0.0)


def test_ease_in_starts_at_rest():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(rng.normal(size=(10 * 3, 3))).as_matrix().reshape(10, 3, 3, 3)
    m = harness.ease_in_from_rest(Motion(24.0, R, rng.normal(size=(10, 3, 3))), 4)
    assert np.allclose(m.rotations[0], np.eye(3), atol=1e-6) and np.allclose(m.translations[0], 0)
    assert np.allclose(m.rotations[5], R[5], atol=1e-6)


def _rigged_simple_with_tiny_config(assets_dir, tmp_path):
    """(an assets folder holding the smallest shared asset, a TOML config of tiny CPU settings)."""
    assets = tmp_path / "assets"
    assets.mkdir()
    (assets / "khronos_RiggedSimple.glb").write_bytes((assets_dir / "khronos_RiggedSimple.glb").read_bytes())
    cfg = tmp_path / "tiny.toml"
    cfg.write_text("device = 'cpu'\n[stage1]\niterations = 8\npre_iterations = 10\n[stage2]\nenabled = false\n"
                   "[perceive]\nn_tracks = 80\n")
    return assets, cfg


def test_bench_command_on_rigged_simple(assets_dir, tmp_path):
    assets, cfg = _rigged_simple_with_tiny_config(assets_dir, tmp_path)
    (assets / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00garbage")
    out = tmp_path / "out"
    rc = harness.main(["--assets", str(assets), "--out", str(out), "--frames", "8", "--res", "64",
                       "--config", str(cfg),
                       "--variants", "rest", "full", "oracle_depth", "oracle_perception", "oracle_3d"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert res["version"] == 1
    by = {(r["asset"], r["variant"]): r for r in res["runs"]}
    assert by[("broken", "full")]["status"] == "error" and by[("broken", "full")]["error"]
    ok = by[("khronos_RiggedSimple", "full")]
    assert ok["status"] == "ok", ok["error"]
    assert KEYS <= set(ok["metrics"]) and ok["frames"] == 8 and ok["res"] == 64
    assert set(ok["seconds"]) == {"rig", "perceive", "stage1", "stage2", "export", "total"}
    rest = by[("khronos_RiggedSimple", "rest")]["metrics"]
    # with these tiny settings the fit must beat standing still in the input view; the 3D bar
    # (vertex error, novel views) is the benchmark's job at real settings
    assert ok["metrics"]["input_mask_iou"] > rest["input_mask_iou"]
    assert ok["metrics"]["input_ssim"] > rest["input_ssim"]
    assert 0 <= ok["metrics"]["vertex_err_pct_diag"] < 10
    assert (out / "khronos_RiggedSimple_contact.png").stat().st_size > 1000
    assert "| khronos_RiggedSimple |" in (out / "results.md").read_text()
    assert {"blend_area_distortion", "self_intersections"} <= set(ok["metrics"]) and "truth" in ok
    oracle = by[("khronos_RiggedSimple", "oracle_depth")]
    assert oracle["status"] == "ok", oracle["error"]
    assert oracle["metrics"]["vertex_err_pct_diag"] != ok["metrics"]["vertex_err_pct_diag"]  # the depth term ran
    perfect = by[("khronos_RiggedSimple", "oracle_perception")]
    assert perfect["status"] == "ok", perfect["error"]
    assert perfect["metrics"]["vertex_err_pct_diag"] not in (ok["metrics"]["vertex_err_pct_diag"],
                                                             oracle["metrics"]["vertex_err_pct_diag"])
    # fitted to the true 3D vertices, the engine rig gets far closer than any image fit here
    o3 = by[("khronos_RiggedSimple", "oracle_3d")]
    assert o3["status"] == "ok", o3["error"]
    assert o3["metrics"]["vertex_err_pct_diag"] < 0.5 * ok["metrics"]["vertex_err_pct_diag"]


def test_perfect_perception_puts_every_point_where_the_truth_has_it_in_every_frame(assets_dir):
    import dataclasses

    from animamimic_addon.config import preset
    from animamimic_addon.perceive import reference as reference_mod
    from animamimic_addon.perceive.evaluate import render_clip

    gt = render_clip(str(assets_dir / "khronos_RiggedSimple.glb"), n_frames=6, res=64)
    cfg = preset("quick").perceive
    cfg.n_tracks = 60
    ref = reference_mod.process(gt.frames(), gt.mesh, gt.cam, cfg, None)
    # a lost point, and point 0 moved onto its face's first corner
    bary = ref.track_bary.copy()
    bary[0] = (1.0, 0.0, 0.0)
    vis = ref.track_vis.copy()
    vis[3:, 1] = 0.0
    ref = dataclasses.replace(ref, track_bary=bary, track_vis=vis)
    assert ref.depth is None
    perfect = harness.perfect_perception(ref, gt.vertices, gt.mesh)
    assert perfect.tracks.shape == ref.tracks.shape and (perfect.track_vis == 1).all()
    assert perfect.depth.shape == (6, 64, 64) and (perfect.depth > 0).any()
    corner = gt.mesh.faces[ref.track_face[0], 0]
    assert np.allclose(perfect.tracks[:, 0], gt.cam.project(gt.vertices[:, corner])[0], atol=1e-3)
    assert np.abs(perfect.tracks[-1] - perfect.tracks[0]).max() > 0.5  # the points move with the clip


def test_frames_at_their_own_resolution(assets_dir, tmp_path):
    from animamimic_addon.io.frames import load_frames

    assets, cfg = _rigged_simple_with_tiny_config(assets_dir, tmp_path)
    out = tmp_path / "out"
    rc = harness.main(["--assets", str(assets), "--out", str(out), "--frames", "6", "--res", "48",
                       "--frame-res", "96", "--config", str(cfg), "--variants", "rest", "full"])
    assert rc == 0
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert all(r["status"] == "ok" and r["res"] == 48 and r["frame_res"] == 96 for r in runs), runs
    assert load_frames(str(out / "khronos_RiggedSimple" / "frames")).images.shape[:3] == (6, 96, 96)
    cam = json.loads((out / "khronos_RiggedSimple" / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (96, 96)
    by = {r["variant"]: r["metrics"] for r in runs}
    # the 96 px frames, brought to the 48 px working size, drove the fit
    assert by["full"]["input_mask_iou"] > by["rest"]["input_mask_iou"]


def test_physics_truth_is_not_skinning(assets_dir):
    from animamimic_addon import kinematics
    from animamimic_addon.config import preset
    from animamimic_addon.io import gltf

    asset = gltf.load_asset(str(assets_dir / "khronos_RiggedSimple.glb"))
    motion = harness.ease_in_from_rest(gltf.sample_clip(asset, harness.pick_clip(asset, 24.0), 24.0, 6), 2)
    cfg = preset("quick")
    Y, rep = harness.physics_truth(asset.mesh, asset.rig, motion, cfg, 5e3)
    lbs = kinematics.motion_vertices(asset.rig, motion, asset.mesh.vertices)
    assert Y.shape == lbs.shape and np.isfinite(Y).all()
    # frame 0 is (nearly) the skinned rest pose; later frames carry the simulated soft-body lag
    d = np.linalg.norm(Y - lbs, axis=-1).mean(-1) / asset.mesh.diagonal()
    assert d[0] < 0.01 and d[1:].max() > 1e-3 and rep["max_dev_from_lbs_pct"] > 0.1
    # the material matters (a stiff body keeps its shape in the bend instead of lagging)
    Ys, _ = harness.physics_truth(asset.mesh, asset.rig, motion, cfg, 5e6)
    assert np.abs(Ys - Y).max() > 1e-3 * asset.mesh.diagonal()


def test_clip_words_ablation_variants_and_grouped_means():
    from animamimic_addon.config import Config
    from animamimic_addon.render.clips import clip_matches

    assert clip_matches(["Survey", "Walk", "Run"], "run") == ["Run"]
    assert clip_matches(["Idle", "Running", "Punch"], "attack") == ["Punch"]
    assert clip_matches(["A|Gallop", "A|Gallop_Jump", "A|Jump_toIdle"], "jump") == ["A|Gallop_Jump", "A|Jump_toIdle"]
    assert clip_matches(["A|Gallop", "A|Walk"], "run") == ["A|Gallop"] and clip_matches(["Walk"], "fly") == []
    base = Config()
    plain, no_ground, ground = (harness.variant_config(base, v) for v in ("plain", "no_ground", "ground"))
    assert not plain.stage1.articulation.enabled and not plain.stage1.ground.enabled
    assert no_ground.stage1.articulation.enabled and not no_ground.stage1.ground.enabled
    assert ground.stage1.ground.enabled and not base.stage1.ground.enabled and base.stage1.articulation.enabled
    no_body = harness.variant_config(base, "no_body_init")
    assert not no_body.stage1.body_init.enabled and not plain.stage1.body_init.enabled and base.stage1.body_init.enabled
    assert no_body.stage1.articulation.enabled and no_ground.stage1.body_init.enabled
    m = {"vertex_err_pct_diag": 1.0, "input_mask_iou": 0.9, "novel_mask_iou": 0.8, "input_ssim": 0.95}
    runs = [dict(asset=a, clip="Run", clip_request="run", azimuth=az, variant="stage1", status="ok", error=None,
                 metrics=dict(m, vertex_err_pct_diag=e), seconds={"stage1": 2.0, "total": 3.0})
            for a, az, e in (("A", 30.0, 1.0), ("B", 30.0, 3.0), ("A", 90.0, 5.0))]
    md = harness.results_markdown(runs, {"date": "d", "machine": "m"})
    assert "| run | 30.0 | stage1 | 2 | 2.00 |" in md and "| run | 90.0 | stage1 | 1 | 5.00 |" in md


def test_stage_log_prints_each_new_message_and_otherwise_at_most_every_interval(capsys):
    from animamimic_addon.bench.harness import StageLog

    log = StageLog("asset", every=3600.0)
    log.progress("stage2", 1, 10, 0.5, "level 1/2")
    log.progress("stage2", 2, 10, 0.4, "level 1/2")  # same message, within the interval: quiet
    log.progress("stage2", 3, 10, None, "level 2/2")
    log.check_cancel()
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and lines[0].startswith("[bench] asset stage2 1/10 loss 0.5 level 1/2")
    assert "3/10 level 2/2" in lines[1]
