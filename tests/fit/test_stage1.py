import threading
import time

import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.errors import Cancelled, InputError
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.fit.losses import VertexLoss
from animamimic_addon.job import Job


def _have_render():
    try:
        from animamimic_addon.render import render  # noqa: F401
    except ImportError:
        return False
    return True


def _cfg(iterations=150, **weights):
    cfg = Config(device="cpu", seed=0)
    cfg.stage1.iterations = iterations
    cfg.stage1.depth_anchor = 0.0  # the synthetic cylinder's root moves in depth on purpose
    w = cfg.stage1.weights
    w.rgb, w.mask, w.track = 0.0, 0.0, 1.0
    for k, v in weights.items():
        setattr(w, k, v)
    return cfg


def _err(mesh, rig, motion, verts):
    v = kin.motion_vertices(rig, motion, mesh.vertices)
    return float(np.linalg.norm(v - verts, axis=-1).mean() / mesh.diagonal())


@pytest.fixture(scope="module")
def scene():
    return syn.cylinder_scene(10, 4, 64, n_tracks=150, render=False)


def test_lr_schedule_and_batches():
    assert S.lr_factor(0, 100, 10, 0.1) < 0.2
    assert abs(S.lr_factor(10, 100, 10, 0.1) - 1.0) < 1e-9
    assert abs(S.lr_factor(99, 100, 10, 0.1) - 0.1) < 1e-9
    assert S.frame_batches(10, 4) == [(0, 4, 0), (4, 8, 2), (8, 10, 2)]
    assert S.frame_batches(3, 16) == [(0, 3, 0)]


def test_tracks_only_recovers_motion(scene):
    mesh, rig, motion, verts, ref = scene
    cfg = _cfg(200)
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    rest_err = _err(mesh, rig, type(motion).rest_pose(10, 4), verts)
    err = _err(mesh, rig, m, verts)
    assert err < 0.03 and err < 0.25 * rest_err, (err, rest_err)
    assert rep["final"]["track"] < 0.01
    assert rep["iterations"] == 200 and len(rep["loss_curve"]) == 200 and rep["device"] == "cpu"
    assert rep["loss"] < rep["loss_curve"][0]
    assert m.names == rig.names and m.rotations.shape == (10, 4, 3, 3)
    assert np.allclose(m.rotations @ np.swapaxes(m.rotations, -1, -2), np.eye(3), atol=1e-5)


def test_batching_matches_one_batch(scene):
    mesh, rig, motion, verts, ref = scene
    a_cfg, b_cfg = _cfg(40), _cfg(40)
    a_cfg.stage1.batch_frames = 16
    b_cfg.stage1.batch_frames = 3
    a, ra = S.fit_motion(mesh, rig, ref, a_cfg)
    b, rb = S.fit_motion(mesh, rig, ref, b_cfg)
    assert rb["batches"] == 4 and ra["batches"] == 1
    assert np.allclose(a.rotations, b.rotations, atol=1e-4)
    assert np.allclose(a.translations, b.translations, atol=1e-5)
    assert abs(ra["loss"] - rb["loss"]) < 1e-4 * max(1.0, ra["loss"])


def test_cpu_determinism(scene):
    mesh, rig, motion, verts, ref = scene
    a, _ = S.fit_motion(mesh, rig, ref, _cfg(15))
    b, _ = S.fit_motion(mesh, rig, ref, _cfg(15))
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.translations, b.translations)


def test_warm_start_from_truth_stays(scene):
    mesh, rig, motion, verts, ref = scene
    cfg = _cfg(5, smooth1=0.0, smooth2=0.0)
    m, rep = S.fit_motion(mesh, rig, ref, cfg, init=motion)
    assert _err(mesh, rig, m, verts) < 2e-3
    assert rep["loss_curve"][0] < 1e-4


def test_nan_guard_rejects_step(scene, monkeypatch):
    mesh, rig, motion, verts, ref = scene
    calls = {"n": 0}
    orig = VertexLoss.__call__

    def poisoned(self, vertices, frame_index, **kw):
        calls["n"] += 1
        total, terms = orig(self, vertices, frame_index, **kw)
        if calls["n"] in (3, 4):
            total = total + vertices.sum() * float("nan")
        return total, terms

    monkeypatch.setattr(VertexLoss, "__call__", poisoned)
    cfg = _cfg(8)
    cfg.stage1.body_init.enabled = False  # its root-only fit would take the poisoned calls
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert rep["rejected_steps"] == 2
    assert any("non-finite" in w for w in rep["warnings"])
    assert np.isfinite(m.rotations).all() and np.isfinite(m.translations).all()
    assert rep["loss_curve"][2] is None and rep["loss_curve"][4] is not None


def test_cancel_is_prompt(scene):
    mesh, rig, motion, verts, ref = scene
    job = Job(S.fit_job, mesh, rig, ref, _cfg(100000), name="stage1")
    seen = threading.Event()
    job.on_progress = lambda p: p.total == 100000 and seen.set()  # the main phase (after the body init's)
    job.start()
    assert seen.wait(30)
    t0 = time.time()
    job.cancel()
    assert job.join(10)
    assert time.time() - t0 < 5 and job.cancelled
    with pytest.raises(Cancelled):
        job.result()
    p = job.progress
    assert p.stage == "stage1" and p.total == 100000 and "track" in p.losses and p.loss is not None


def test_time_budget_and_bad_input(scene):
    mesh, rig, motion, verts, ref = scene
    cfg = _cfg(100000)
    cfg.stage1.time_budget_s = 0.5
    t0 = time.time()
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert time.time() - t0 < 10 and any("time budget" in w for w in rep["warnings"])
    bad = mesh.with_vertices(np.where(np.arange(mesh.n_vertices)[:, None] == 3, np.nan, mesh.vertices))
    with pytest.raises(InputError, match="mesh"):
        S.fit_motion(bad, rig, ref, cfg)
    with pytest.raises(InputError, match="rig"):
        S.fit_motion(syn.cylinder_mesh(rings=5), rig, ref, cfg)


needs_render = pytest.mark.skipif(not _have_render(), reason="renderer not available")


def _mask_rgb_only_fit(n_frames: int, size: int, n_tracks: int, iterations: int):
    """Stage 1 with the mask and colour terms only, on a rendered cylinder: (report, error, the rest pose's error)."""
    mesh, rig, motion, verts, ref = syn.cylinder_scene(n_frames, 3, size, n_tracks=n_tracks, render=True,
                                                       amplitude_deg=25)
    cfg = _cfg(iterations, track=0.0, rgb=1.0, mask=1.0)
    cfg.render.resolution = size
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    return rep, _err(mesh, rig, m, verts), _err(mesh, rig, type(motion).rest_pose(n_frames, 3), verts)


@needs_render
def test_mask_rgb_only_improves_fast():
    rep, err, rest_err = _mask_rgb_only_fit(4, 40, 30, 40)
    assert rep["pre_iterations"] == 0 and "track" not in rep["final"]
    assert err < 0.6 * rest_err, (err, rest_err)
    assert rep["final"]["mask"] < 0.5 * rep["loss_curve"][0]


@needs_render
def test_rendered_terms_zero_at_truth():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(3, 3, 40, n_tracks=40, render=True, with_depth=True)
    cfg = _cfg(1, rgb=1.0, mask=1.0, depth=1.0)
    cfg.render.resolution = 40
    loss = VertexLoss(mesh, ref, None, cfg, device="cpu")
    _, t0 = loss(torch.as_tensor(verts), torch.arange(3))
    _, t1 = loss(torch.as_tensor(verts) + torch.tensor([0.05, 0.0, 0.02]), torch.arange(3))
    for k in ("mask", "rgb", "depth", "track"):
        assert t0[k] < 1e-4 and t1[k] > 10 * t0[k] + 1e-4, (k, t0[k], t1[k])


@needs_render
def test_mask_rgb_only_recovers_motion():
    rep, err, rest_err = _mask_rgb_only_fit(6, 48, 50, 150)
    assert err < 0.04 and err < 0.35 * rest_err, (err, rest_err)
    assert rep["final"]["mask"] < 0.05


@needs_render
def test_full_loss_recovers_motion():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(6, 3, 48, n_tracks=50, render=True, amplitude_deg=25)
    cfg = _cfg(60, rgb=1.0, mask=1.0)
    cfg.render.resolution = 48
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert rep["pre_iterations"] == 100 and rep["iterations"] == 160
    assert _err(mesh, rig, m, verts) < 0.025


@needs_render
def test_long_clip_chunked_render_matches():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(7, 3, 32, n_tracks=20, render=True)
    cfg = _cfg(1, rgb=1.0, mask=1.0)
    cfg.render.resolution = 32
    v = (torch.as_tensor(verts) + 0.02).requires_grad_(True)
    grads, totals = [], []
    for chunk in (16, 3):  # one render call vs checkpointed chunks of 3 frames
        cfg.stage1.batch_frames = chunk
        total, terms = VertexLoss(mesh, ref, None, cfg, device="cpu")(v, torch.arange(7))
        (g,) = torch.autograd.grad(total, v)
        grads.append(g)
        totals.append(total.detach())
    assert torch.allclose(totals[0], totals[1], rtol=1e-5) and terms["mask"] > 0
    assert torch.allclose(grads[0], grads[1], atol=1e-6, rtol=1e-4)


@needs_render
def test_cpu_determinism_with_render():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(3, 3, 32, n_tracks=20, render=True)
    cfg = _cfg(4, rgb=1.0, mask=1.0)
    cfg.stage1.pre_iterations = 3
    cfg.render.resolution = 32
    a, ra = S.fit_motion(mesh, rig, ref, cfg)
    b, rb = S.fit_motion(mesh, rig, ref, cfg)
    assert ra["iterations"] == 7 and ra["loss_curve"] == rb["loss_curve"]
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.translations, b.translations)


def test_depth_anchor_on_root(scene):
    mesh, rig, motion, verts, ref = scene
    cfg = _cfg(3)
    cfg.stage1.depth_anchor = 1.0
    m, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert "anchor" in rep["final"] and rep["loss_curve"][0] is not None
    # zero at the rest pose, positive once the mesh moves along the viewing ray
    moved = type(motion).rest_pose(10, 4)
    fwd = ref.camera.world_to_cam[2, :3].astype(np.float32)
    moved.translations[:, 0] = 0.2 * fwd
    cfg.stage1.iterations, cfg.stage1.weights.track = 0, 0.0
    cfg.stage1.weights.smooth1 = cfg.stage1.weights.smooth2 = 0.0
    _, r0 = S.fit_motion(mesh, rig, ref, cfg, init=type(motion).rest_pose(10, 4))
    _, r1 = S.fit_motion(mesh, rig, ref, cfg, init=moved)
    # (beyond the band of depth_anchor_free x the diagonal that costs nothing)
    expect = 0.2 / mesh.diagonal() - cfg.stage1.depth_anchor_free
    assert r0["final"]["anchor"] < 1e-5 and abs(r1["final"]["anchor"] - expect) < 1e-3


def test_rigid_depth_anchor_ignores_articulation(scene):
    mesh, rig, motion, verts, ref = scene
    cfg = _cfg(0, track=0.0, smooth1=0.0, smooth2=0.0)
    cfg.stage1.depth_anchor, cfg.stage1.depth_anchor_free = 1.0, 0.0  # held exactly: the modes' charges compare
    fwd = ref.camera.world_to_cam[2, :3].astype(np.float32)
    bent = type(motion).rest_pose(10, 4)
    bent.rotations[:, 2] = kin.axis_angle_to_matrix(torch.tensor([0.9, 0.0, 0.0])).numpy()  # a child joint bends
    moved = type(motion).rest_pose(10, 4)
    moved.translations[:, 0] = 0.2 * fwd  # the whole mesh moves along the viewing ray
    out = {}
    for mode in ("mean", "rigid"):
        cfg.stage1.depth_anchor_mode = mode
        out[mode] = [S.fit_motion(mesh, rig, ref, cfg, init=m)[1]["final"]["anchor"] for m in (bent, moved)]
    assert out["mean"][0] > 1e-3 and out["rigid"][0] < 1e-5  # only the mean anchor penalises the bend
    assert abs(out["rigid"][1] - 0.2 / mesh.diagonal()) < 1e-3 and abs(out["mean"][1] - out["rigid"][1]) < 1e-4
    cfg.stage1.depth_anchor_mode = "nearest"
    with pytest.raises(InputError):
        S.fit_motion(mesh, rig, ref, cfg)


def _walker(n_frames=10):
    """A cylinder with a nose (mirror-symmetric across X only) walking 0.4 along +Y, seen at about 60 degrees."""
    from animamimic_addon.records import Motion

    mesh = syn.cylinder_mesh()
    v = mesh.vertices.copy()
    v[:, 1] = np.where(v[:, 1] > 0, 1.8 * v[:, 1], v[:, 1])
    mesh = type(mesh)(v, mesh.faces, color=mesh.color, name="walker")
    rig = syn.chain_rig(mesh, 3)
    motion = Motion.rest_pose(n_frames, 3)
    motion.translations[:, 0, 1] = np.linspace(0.0, 0.4, n_frames)
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.look_at((2.9, -1.7, 0.9), (0, 0.2, 0.45), 64, 64, fov_deg=40.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 150, motion.fps, render=False)
    return mesh, rig, verts, ref


def test_no_sidestep_prior_recovers_a_walk_along_the_mirror_plane_that_the_depth_anchor_holds_back():
    import dataclasses

    mesh, rig, verts, ref = _walker()
    noise = np.random.default_rng(0).normal(0, 0.3, ref.tracks.shape).astype(np.float32)
    ref = dataclasses.replace(ref, tracks=ref.tracks + noise)  # a third of a pixel: depth from scale alone is weak
    errs = {}
    for name, anchor, lateral in (("anchor", 1.0, 0.0), ("lateral", 0.0, 1.0)):
        cfg = _cfg(300)
        cfg.stage1.depth_anchor, cfg.stage1.lateral_prior = anchor, lateral
        cfg.stage1.depth_prior = name  # the walker is a tall column, which "auto" treats as an upright figure
        m, rep = S.fit_motion(mesh, rig, ref, cfg)
        assert name in rep["final"]
        errs[name] = _err(mesh, rig, m, verts)
    assert errs["lateral"] < 0.4 * errs["anchor"] and errs["lateral"] < 0.01, errs


def test_no_sidestep_prior_is_off_with_a_warning_when_the_mesh_has_no_single_mirror_plane(scene):
    mesh, rig, motion, verts, ref = scene
    lumpy = type(mesh)(mesh.vertices + np.random.default_rng(1).normal(0, 0.05, mesh.vertices.shape).astype(np.float32),
                       mesh.faces, name="lumpy")
    cfg = _cfg(2)
    cfg.stage1.lateral_prior, cfg.stage1.depth_prior = 1.0, "lateral"  # asked for: a warning when it cannot apply
    for m, says in ((lumpy, "no mirror plane"), (mesh, "more than one upright plane")):  # the cylinder is round
        _, rep = S.fit_motion(m, rig, ref, cfg)
        assert "lateral" not in rep["final"] and any(says in w for w in rep["warnings"]), rep["warnings"]
        assert rep["depth_prior"] == ["none"]  # the anchor is off in these tests
    walker, walker_rig, _, walker_ref = _walker()
    _, rep = S.fit_motion(walker, walker_rig, walker_ref, cfg)
    assert "lateral" in rep["final"] and not any("no-sidestep" in w for w in rep["warnings"])


def test_depth_prior_modes_pick_the_anchor_only_where_the_no_sidestep_prior_cannot_apply():
    assert S._depth_priors("auto", True, True) == {"lateral"}
    assert S._depth_priors("auto", False, True) == {"anchor"}
    assert S._depth_priors("lateral", False, True) == {"anchor"}  # asked for, cannot apply: the anchor, with a warning
    assert S._depth_priors("anchor", True, True) == {"anchor"}
    assert S._depth_priors("both", True, True) == {"anchor", "lateral"}
    assert S._depth_priors("auto", False, False) == set()
    with pytest.raises(InputError):
        S._depth_priors("sideways", True, True)


def test_auto_depth_prior_holds_the_depth_of_an_upright_figure_and_not_of_a_low_one():
    mesh, rig, verts, ref = _walker(4)
    low = type(mesh)(mesh.vertices * np.array([1.0, 1.0, 0.25], np.float32), mesh.faces, name="low")
    assert (S.upright_ratio(mesh.vertices, np.array([1.0, 0, 0])) > 1.5
            > S.upright_ratio(low.vertices, np.array([1.0, 0, 0])))
    cfg = _cfg(2)
    cfg.stage1.lateral_prior, cfg.stage1.depth_anchor = 1.0, 1.0
    _, rep = S.fit_motion(mesh, rig, ref, cfg)  # auto
    assert rep["depth_prior"] == ["anchor"] and "upright" in rep["depth_prior_note"], rep["depth_prior_note"]
    assert rep["depth_anchor_mode"] == "mean"  # one mirror plane: paired limbs
    _, rep = S.fit_motion(low, rig, ref, cfg)
    assert rep["depth_prior"] == ["lateral"], rep["depth_prior_note"]
    cfg.stage1.depth_prior = "lateral"  # asked for: the upright figure gets it too, without a warning
    _, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert rep["depth_prior"] == ["lateral"] and not rep["warnings"]


def test_auto_anchor_mode_is_rigid_only_for_a_mesh_without_one_mirror_plane(scene):
    mesh, rig, motion, verts, ref = scene  # the round cylinder
    assert (S._anchor_mode("auto", True), S._anchor_mode("auto", False)) == ("mean", "rigid")
    assert (S._anchor_mode("mean", False), S._anchor_mode("rigid", True)) == ("mean", "rigid")
    cfg = _cfg(2)
    cfg.stage1.lateral_prior, cfg.stage1.depth_anchor = 1.0, 1.0
    _, rep = S.fit_motion(mesh, rig, ref, cfg)
    assert rep["depth_prior"] == ["anchor"] and rep["depth_anchor_mode"] == "rigid", rep
