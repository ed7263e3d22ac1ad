import dataclasses
import math

import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.errors import Cancelled, InputError
from animamimic_addon.job import Job
from animamimic_addon.physics import stage2
from animamimic_addon.physics.config import Stage2Config
from animamimic_addon.physics.solver import SolverOptions
from animamimic_addon.records import Motion, VertexMotion

from .conftest import bar_scene


def _target(mesh, rig, motion, tet, cfg, youngs_per_joint):
    sc = stage2.Scene(mesh, rig, motion, cfg, tet_mesh=tet)
    logE = torch.log(torch.tensor(youngs_per_joint, dtype=torch.float64))[torch.as_tensor(sc.tet_joint)]
    with torch.no_grad():
        return sc.surface(sc.simulate(logE, SolverOptions.from_config(cfg))).float()


def test_material_fit_recovers_a_known_stiffness_ratio():
    mesh, rig, motion, tet = bar_scene(n_frames=8)
    cfg = Stage2Config(levels=1, fit_iterations=16, fit_lr=0.3, youngs=1e4, reference_size=0.0, global_search=0,
                       fit_patience=0)
    Y = _target(mesh, rig, motion, tet, cfg, [5e3, 2e4])

    def loss(verts, fi):
        return 1e4 * ((verts - Y[fi]) ** 2).sum(-1).mean()

    vm, rep = stage2.refine(mesh, rig, motion, loss, cfg, tet_mesh=tet)
    E = rep["youngs_per_cluster"]
    assert rep["cluster_joint"] == ["a", "b"]
    ratio = E[1] / E[0]
    assert 3.0 < ratio < 5.5, E  # truth 4, start 1
    assert 3.5e3 < E[0] < 7e3, E
    assert rep["loss_final"] < 0.05 * rep["loss_initial"]
    assert rep["improved"] and not rep["worse_than_skinning"]
    assert isinstance(vm, VertexMotion) and vm.positions.shape == (motion.n_frames, mesh.n_vertices, 3)
    assert rep["unconverged_steps"] == 0 and rep["rejected_steps"] == 0
    assert len(rep["loss_per_iteration"]) == 17


def test_bracket_min_finds_the_minimum_of_a_parabola_in_few_evaluations():
    calls = []

    def f(x):
        calls.append(x)
        return (x - 2.3) ** 2

    x, fx, n = stage2.bracket_min(f, 0.0, f(0.0), 1.0, -10.0, 10.0, 8)
    assert abs(x - 2.3) < 1e-9 and n == len(calls) - 1 <= 8  # steps 1, 2, 3 (rises), then the parabola's vertex
    x, fx, n = stage2.bracket_min(lambda x: -x, 0.0, 0.0, 1.0, -10.0, 2.5, 8)  # descends into the upper bound
    assert x == 2.5 and n <= 4
    x, fx, n = stage2.bracket_min(lambda x: (x + 5) ** 2, 0.0, 25.0, 1.0, -10.0, 10.0, 2)  # evaluation cap
    assert n == 2 and x == -1.0  # tried +1 (worse), then -1; no budget left for -2


def test_common_stiffness_search_recovers_a_uniform_modulus():
    mesh, rig, motion, tet = bar_scene(n_frames=8)
    base = Stage2Config(levels=1, fit_iterations=0, youngs=8e4, reference_size=0.0, global_search=6)
    Y = _target(mesh, rig, motion, tet, base, [6e3, 6e3])

    def loss(verts, fi):
        return 1e4 * ((verts - Y[fi]) ** 2).sum(-1).mean()

    vm, rep = stage2.refine(mesh, rig, motion, loss, base, tet_mesh=tet)
    assert rep["search_evaluations"] == 6 and rep["iterations"] == 0
    assert rep["loss_per_iteration"] == []  # no Adam step ran: the search's best is not simulated again
    assert 4e3 < rep["search_youngs"] < 9e3, rep["search_youngs"]  # from 8e4 in steps of 4x, then a parabola
    assert rep["loss_final"] == rep["search_loss"] < 0.05 * rep["loss_skinning"]
    off = stage2.refine(mesh, rig, motion, loss, Stage2Config(levels=1, fit_iterations=0, youngs=8e4,
                                                               reference_size=0.0, global_search=0), tet_mesh=tet)[1]
    assert off["search_evaluations"] == 0 and off["loss_final"] > 10 * rep["loss_final"]


def test_report_counts_the_work_and_warm_starts_save_newton_iterations():
    mesh, rig, motion, tet = bar_scene(shape=(2, 2, 8), n_frames=10, bend=1.0)
    cfg = Stage2Config(levels=2, fit_iterations=2, youngs=1e4, reference_size=0.0, global_search=3, fit_patience=0,
                      fit_lr=0.1)  # successive simulations close together: what a warm start is for
    Y = _target(mesh, rig, motion, tet, cfg, [5e3, 2e4])

    def loss(verts, fi):
        return 1e4 * ((verts - Y[fi]) ** 2).sum(-1).mean()

    reps = {w: stage2.refine(mesh, rig, motion, loss, dataclasses.replace(cfg, warm_start=w), tet_mesh=tet)[1]
            for w in (False, True)}
    rep = reps[True]
    assert rep["forward_simulations"] == rep["search_evaluations"] + rep["iterations"] + 1 == 3 + 4 + 1
    assert rep["adjoint_solves"] == rep["iterations"] == 4 and rep["level_starts"] == [0, 2]
    assert rep["cg_iters"] > 0 and rep["cg_per_newton"] == rep["cg_iters"] / rep["newton_iters"]
    assert rep["adjoint_cg_per_step"] > 0
    # every simulation after the first starts from the one before: fewer Newton iterations, the same fit
    assert rep["newton_iters"] < 0.9 * reps[False]["newton_iters"], (rep["newton_iters"], reps[False]["newton_iters"])
    assert rep["loss_final"] == pytest.approx(reps[False]["loss_final"], rel=1e-3)


def test_a_level_stops_at_once_when_its_gradient_cannot_buy_the_minimum_gain():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    cfg = Stage2Config(levels=2, fit_iterations=6, global_search=0, fit_patience=2, fit_min_gain=1e-3)

    def flat(verts, fi):  # a loss that stiffness barely moves
        return 1.0 + 1e-6 * (verts ** 2).mean()

    rep = stage2.refine(mesh, rig, motion, flat, cfg, tet_mesh=tet)[1]
    assert rep["gradient_stops"] == [1, 1] and rep["iterations"] == 2 and rep["plateau_stops"] == []
    assert all(g * 2 < 1e-3 for g in rep["first_order_gain_per_iteration"])
    off = stage2.refine(mesh, rig, motion, flat, dataclasses.replace(cfg, fit_gradient_stop=False), tet_mesh=tet)[1]
    assert off["gradient_stops"] == [] and off["plateau_stops"] == [3, 3] and off["iterations"] == 6


def test_report_flags_when_physics_is_worse_than_skinning():
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    cfg = Stage2Config(levels=1, fit_iterations=1)
    y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices))

    def loss(verts, fi):  # pure skinning is the optimum of this loss
        return ((verts - y_skin[fi]) ** 2).sum(-1).mean(), {}

    vm, rep = stage2.refine(mesh, rig, motion, loss, cfg, tet_mesh=tet)
    assert rep["loss_skinning"] < 1e-12
    assert not rep["improved"] and rep["worse_than_skinning"]
    assert any("skinning" in w for w in rep["warnings"])


def test_coarse_to_fine_splits_clusters():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    cfg = Stage2Config(levels=2, fit_iterations=1)
    vm, rep = stage2.refine(mesh, rig, motion, lambda v, f: (v ** 2).mean(), cfg, tet_mesh=tet)
    assert len(rep["youngs_per_cluster"]) == 4 and sorted(set(rep["cluster_joint"])) == ["a", "b"]
    assert sum(rep["cluster_tets"]) == rep["n_tets"]


def test_nan_loss_rejects_the_step_and_halves_lr():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    cfg = Stage2Config(levels=1, fit_iterations=3, fit_lr=0.2, global_search=0)
    calls = {"n": 0}

    def loss(verts, fi):
        calls["n"] += 1
        out = (verts ** 2).mean()
        return out * float("nan") if calls["n"] == 2 else out  # call 1 = skinning baseline

    vm, rep = stage2.refine(mesh, rig, motion, loss, cfg, tet_mesh=tet)
    assert rep["rejected_steps"] == 1 and math.isclose(rep["lr_final"], 0.1)
    assert rep["loss_per_iteration"][0] is None
    assert np.isfinite(vm.positions).all()


def test_cancel_propagates_from_progress():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    cfg = Stage2Config(levels=1, fit_iterations=50)
    job = Job(stage2.refine, mesh, rig, motion, lambda v, f: (v ** 2).mean(), cfg, tet_mesh=tet)
    job.kwargs = {"tet_mesh": tet}
    job.fn = lambda ctx, *a, **k: stage2.refine(*a, ctx=ctx, **k)

    def on_progress(p):
        if p.iteration >= 2:
            job.cancel()

    job.on_progress = on_progress
    job.start()
    assert job.join(60)
    assert job.cancelled and isinstance(job.error, Cancelled)


def test_bad_inputs_raise_input_error():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    one = Motion(24.0, motion.rotations[:1], motion.translations[:1])
    with pytest.raises(InputError, match="at least 2 frames"):
        stage2.refine(mesh, rig, one, lambda v, f: v.sum(), Stage2Config(), tet_mesh=tet)
    with pytest.raises(InputError, match="poisson"):
        stage2.refine(mesh, rig, motion, lambda v, f: v.sum(), Stage2Config(poisson=0.5), tet_mesh=tet)


def test_refine_tetrahedralises_a_skinned_cylinder():
    from animamimic_addon.fit.synthetic import bend_motion, chain_rig, cylinder_mesh

    mesh = cylinder_mesh(length=0.6, radius=0.08, rings=9, segments=10)
    rig = chain_rig(mesh, 2, length=0.6)
    motion = bend_motion(5, 2, amplitude_deg=30.0)
    y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices))
    cfg = Stage2Config(edge_length_fac=0.2, levels=1, fit_iterations=2)
    vm, rep = stage2.refine(mesh, rig, motion, lambda v, f: ((v - y_skin[f]) ** 2).mean(), cfg)
    assert vm.positions.shape == (5, mesh.n_vertices, 3) and np.isfinite(vm.positions).all()
    # frame 0 starts from the skinned pose; the embedding reproduces it
    assert np.abs(vm.positions[0] - y_skin[0].numpy()).max() < 1e-4
    # fTetWild is non-deterministic (tet counts differ run to run): on a coarse random tet mesh some steps
    # may end at the Newton iteration cap; most must converge, and none may blow up (checked below)
    n_steps = vm.positions.shape[0] - 1
    assert rep["n_tets"] > 20 and rep["n_boundary"] > 0 and rep["unconverged_steps"] < n_steps
    # the simulated surface stays near the skinned one (no blow-up), yet is not identical
    err = np.abs(vm.positions - y_skin.numpy()).max()
    assert 1e-6 < err < 0.5 * mesh.diagonal()


def test_time_budget_stops_fitting_but_returns_a_result():
    mesh, rig, motion, tet = bar_scene(n_frames=4)
    cfg = Stage2Config(levels=2, fit_iterations=5, time_budget_s=1e-3)
    vm, rep = stage2.refine(mesh, rig, motion, lambda v, f: (v ** 2).mean(), cfg, tet_mesh=tet)
    assert rep["iterations"] == 0 and any("time budget" in w for w in rep["warnings"])
    assert np.isfinite(vm.positions).all() and len(rep["loss_per_iteration"]) == 1


def test_time_budget_is_not_overrun_by_a_long_evaluation():
    import time

    mesh, rig, motion, tet = bar_scene(n_frames=4)
    budget = 2.0
    # the budget bounds the simulations; the crossing guard's one loss evaluation comes after it, like the metrics
    cfg = Stage2Config(levels=1, fit_iterations=20, global_search=3, time_budget_s=budget, crossing_guard=False)

    def slow(v, f):  # every evaluation takes > 0.6 s: stopping only once past the budget would overrun it
        time.sleep(0.6)
        return (v ** 2).mean()

    vm, rep = stage2.refine(mesh, rig, motion, slow, cfg, tet_mesh=tet)
    assert rep["seconds"] <= budget + 0.3, rep["seconds"]
    assert rep["search_evaluations"] >= 1 and any("time budget" in w for w in rep["warnings"])
    assert np.isfinite(vm.positions).all()


def test_reference_size_makes_the_result_scale_invariant():
    from animamimic_addon.records import Mesh, Rig

    mesh, rig, motion, (v, t) = bar_scene(n_frames=4)
    v = v + 0.002 * np.random.default_rng(0).standard_normal(v.shape)  # no distance ties in the boundary pick
    mesh = Mesh(v, mesh.faces)
    cfg = Stage2Config(levels=1, fit_iterations=0, reference_size=1.5)
    s = 100.0
    mesh100 = Mesh(v * s, mesh.faces)
    rest = rig.rest.copy()
    rest[:, :3, 3] *= s
    rig100 = Rig(rig.names, rig.parents, rest, rig.skin_index, rig.skin_weight, tails=rig.tails * s)
    motion100 = Motion(motion.fps, motion.rotations, motion.translations * s)
    loss = lambda v_, f: (v_ ** 2).mean()  # noqa: E731
    vm1, rep1 = stage2.refine(mesh, rig, motion, loss, cfg, tet_mesh=(v, t))
    vm2, rep2 = stage2.refine(mesh100, rig100, motion100, loss, cfg, tet_mesh=(v * s, t))
    assert math.isclose(rep1["sim_scale"] / rep2["sim_scale"], s, rel_tol=1e-9)
    assert np.abs(vm2.positions / s - vm1.positions).max() < 1e-4 * mesh.diagonal()


def test_refine_takes_the_stage1_vertex_loss():
    from animamimic_addon.config import Config
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.synthetic import cylinder_scene

    mesh, rig, motion, verts, ref = cylinder_scene(n_frames=4, size=32, n_tracks=50, render=True)
    cfg = Config()
    cfg.device = "cpu"
    cfg.stage2.edge_length_fac, cfg.stage2.fit_iterations, cfg.stage2.levels = 0.2, 1, 1
    vm, rep = stage2.refine(mesh, rig, motion, VertexLoss(mesh, ref, ref.camera, cfg), cfg.stage2, None, "cpu")
    assert np.isfinite(vm.positions).all() and vm.positions.shape == verts.shape
    assert all(np.isfinite(h) for h in rep["loss_per_iteration"]) and len(rep["loss_per_iteration"]) == 2
    # the reference is pure LBS of the true motion, so physics at default E need not beat it; the flag says
    # whether it did: fewer artifacts within the loss tolerance or a clearly lower loss, and the silhouette held
    tol = cfg.stage2.keep_loss_tolerance
    beat = ((rep["artifact_stage2"] < rep["artifact_skinning"]
             and rep["self_intersections_stage2"] <= rep["self_intersections_skinning"]
             and rep["loss_final"] <= rep["loss_skinning"] * (1 + tol))
            or rep["loss_final"] <= rep["loss_skinning"] * (1 - cfg.stage2.keep_loss_gain))
    held = rep["silhouette_iou_stage2"] is None or (
        rep["silhouette_iou_stage2"] >= rep["silhouette_iou_skinning"] - cfg.stage2.keep_iou_drop)
    assert rep["improved"] == (beat and held)
    assert rep["silhouette_hold"] is not None and 0.0 <= rep["silhouette_hold"]["displacement_kept"] <= 1.0


def test_delta_surface_is_the_skinned_surface_when_the_tets_follow_skinning():
    mesh, rig, motion, tet = bar_scene(n_frames=5)
    cfg = Stage2Config()
    sc = stage2.Scene(mesh, rig, motion, cfg, tet_mesh=tet)
    y = sc.surface(sc.x_skin)
    assert torch.allclose(y, sc.y_skin, atol=1e-9)
    X = sc.x_skin + 0.01 * torch.randn_like(sc.x_skin)
    assert (sc.surface(X) - sc.y_skin).abs().max() > 1e-4  # the simulated displacement does reach the surface
    emb = stage2.Scene(mesh, rig, motion, Stage2Config(surface="embedded"), tet_mesh=tet)
    assert torch.allclose(emb.surface(X) - emb.surface(emb.x_skin), sc.surface(X) - sc.y_skin, atol=1e-9)


def test_boundary_core_follows_its_joint_only_where_that_joint_dominates_the_skin():
    mesh, rig, motion, tet = bar_scene(n_frames=5)
    cfg = Stage2Config(boundary_frac=0.5, boundary_min_weight=0.9)
    sc = stage2.Scene(mesh, rig, motion, cfg, tet_mesh=tet)
    from animamimic_addon.physics import boundary as bnd

    si, sw = sc.skin_index[sc.b_idx], sc.skin_weight[sc.b_idx]
    own = (sw * (si == sc.b_joint[:, None])).sum(1)
    rigid = bnd.rigid_follow(sc.tet_verts[sc.b_idx], sc.b_joint, sc.mats) * sc.scale
    skinned = sc.x_skin[:, sc.b_idx]
    dom, mixed = own >= 0.9, own < 0.9
    assert dom.any() and mixed.any()
    assert torch.allclose(sc.b_traj[:, dom], rigid[:, dom])
    assert torch.allclose(sc.b_traj[:, mixed], skinned[:, mixed])
    assert 0.0 < sc.b_rigid_fraction < 1.0


def test_stage2_is_kept_at_an_equal_fit_when_it_reduces_blend_zone_distortion():
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    cfg = Stage2Config(levels=1, fit_iterations=1, keep_loss_tolerance=0.05, youngs=1e6)

    def flat(verts, fi):  # no preference between fits: only the artifacts decide
        return verts.sum() * 0.0 + 1.0

    vm, rep = stage2.refine(mesh, rig, motion, flat, cfg, tet_mesh=tet)
    assert not rep["better_fit"]
    assert rep["artifact_stage2"] < rep["artifact_skinning"], rep
    assert rep["improved"]
    rep_strict = stage2.refine(mesh, rig, motion, flat, Stage2Config(levels=1, fit_iterations=1, youngs=1e6,
                                                                      keep_loss_tolerance=-0.01), tet_mesh=tet)[1]
    assert not rep_strict["improved"]


def test_stage2_is_not_kept_when_it_adds_self_intersections(monkeypatch):
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    from animamimic_addon.physics import metrics as PM

    calls = []

    def fake_counts(vertices, faces):  # skinning first, then stage 2 with more crossings
        calls.append(len(vertices))
        return [0] * len(vertices) if len(calls) == 1 else [3] * len(vertices)

    monkeypatch.setattr(PM, "self_intersections_per_frame", fake_counts)
    cfg = Stage2Config(levels=1, fit_iterations=1, keep_loss_tolerance=0.05, youngs=1e6, keep_check_every=2)

    def flat(verts, fi):
        return verts.sum() * 0.0 + 1.0

    rep = stage2.refine(mesh, rig, motion, flat, cfg, tet_mesh=tet)[1]
    assert rep["artifact_stage2"] < rep["artifact_skinning"]
    assert calls == [3, 3]  # every 2nd of 6 frames, both trajectories
    assert rep["self_intersections_stage2"] > rep["self_intersections_skinning"]
    assert not rep["improved"] and any("self-intersections" in w for w in rep["warnings"])



def test_stage2_is_not_kept_when_it_worsens_the_input_view_silhouette():
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices))

    class SilhouetteWorse:  # a lower loss away from skinning (a 'better fit'), but a worse silhouette there
        def __call__(self, verts, fi):
            return -((verts.double() - y_skin.to(verts.device)) ** 2).mean()

        def silhouette_iou(self, verts):
            return 1.0 - float(((verts.double() - y_skin.to(verts.device)) ** 2).mean())

    cfg = Stage2Config(levels=1, fit_iterations=1, youngs=1e6)
    rep = stage2.refine(mesh, rig, motion, SilhouetteWorse(), cfg, tet_mesh=tet)[1]
    assert rep["better_fit"] and rep["silhouette_iou_stage2"] < rep["silhouette_iou_skinning"] == 1.0
    assert not rep["improved"] and any("silhouette IoU" in w for w in rep["warnings"])
    off = Stage2Config(levels=1, fit_iterations=1, youngs=1e6, keep_iou_drop=-1.0)
    rep_off = stage2.refine(mesh, rig, motion, SilhouetteWorse(), off, tet_mesh=tet)[1]
    assert rep_off["silhouette_iou_stage2"] is None and not any("silhouette IoU" in w for w in rep_off["warnings"])


def test_silhouette_hold_leaves_skinning_where_every_vertex_is_on_the_contour():
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    y_skin = kin.motion_vertices(rig, motion, mesh.vertices)

    class AllOnTheOutline:  # every vertex on the input view's contour: nothing may move in the image
        def __call__(self, verts, fi):
            return (verts ** 2).mean()

        def pixels(self, verts):
            return 100.0 * np.asarray(verts.detach().cpu().numpy(), np.float64)[..., :2]

        def contour_distance(self, verts):
            return self.pixels(verts), np.zeros(verts.shape[:2])

    cfg = Stage2Config(levels=1, fit_iterations=0, youngs=2e4, keep_iou_drop=-1.0)
    vm, rep = stage2.refine(mesh, rig, motion, AllOnTheOutline(), cfg, tet_mesh=tet)
    assert rep["silhouette_hold"]["displacement_kept"] == 0.0
    assert np.abs(vm.positions - y_skin).max() < 1e-5 * mesh.diagonal()
    free = stage2.refine(mesh, rig, motion, AllOnTheOutline(), Stage2Config(levels=1, fit_iterations=0, youngs=2e4,
                                                                           silhouette_hold=False), tet_mesh=tet)
    assert free[1]["silhouette_hold"] is None and np.abs(free[0].positions - y_skin).max() > 1e-3 * mesh.diagonal()


def test_stage2_leaves_the_input_view_silhouette_exactly_as_skinning_rendered_it():
    from animamimic_addon.config import Config
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.synthetic import cylinder_scene

    mesh, rig, motion, verts, ref = cylinder_scene(n_frames=4, size=48, n_tracks=50, render=True)
    cfg = Config()
    cfg.device = "cpu"
    cfg.stage2.edge_length_fac, cfg.stage2.fit_iterations, cfg.stage2.levels = 0.2, 0, 1
    cfg.stage2.global_search, cfg.stage2.youngs = 0, 2e4  # soft: the physics visibly moves the surface
    loss = VertexLoss(mesh, ref, ref.camera, cfg)
    y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices)).float()
    outline = loss.coverage(y_skin)[0]
    vm, rep = stage2.refine(mesh, rig, motion, loss, cfg.stage2, None, "cpu")
    assert (loss.coverage(torch.as_tensor(vm.positions).float())[0] == outline).all()
    assert np.abs(vm.positions - y_skin.numpy()).max() > 1e-3 * mesh.diagonal()  # while the physics moved the rest
    assert rep["silhouette_iou_stage2"] in (None, rep["silhouette_iou_skinning"])
    cfg.stage2.silhouette_hold = cfg.stage2.shading_hold = False  # without the holds the same physics moves the outline
    free = stage2.refine(mesh, rig, motion, loss, cfg.stage2, None, "cpu")[0]
    assert (loss.coverage(torch.as_tensor(free.positions).float())[0] != outline).any()


def test_stage2_makes_no_frame_of_the_input_view_further_from_the_video():
    from animamimic_addon.config import Config
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.synthetic import cylinder_scene

    mesh, rig, motion, verts, ref = cylinder_scene(n_frames=4, size=48, n_tracks=50, render=True)
    cfg = Config()
    cfg.device = "cpu"
    cfg.stage2.edge_length_fac, cfg.stage2.fit_iterations, cfg.stage2.levels = 0.2, 0, 1
    cfg.stage2.global_search, cfg.stage2.youngs = 0, 2e4
    loss = VertexLoss(mesh, ref, ref.camera, cfg)
    assert loss.use_rgb
    fi = torch.arange(4)
    y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices)).float()
    e_skin = loss.shading_error(y_skin, fi)[0]
    vm, rep = stage2.refine(mesh, rig, motion, loss, cfg.stage2, None, "cpu")
    per_frame = e_skin.reshape(4, -1).sum(1)
    e_s2 = loss.shading_error(torch.as_tensor(vm.positions).float(), fi)[0]
    assert (e_s2.reshape(4, -1).sum(1) <= per_frame * (1 + cfg.stage2.shading_tolerance)).all()
    assert np.abs(vm.positions - y_skin.numpy()).max() > 1e-3 * mesh.diagonal()  # what the view does not show moved
    cfg.stage2.shading_hold = False
    free = stage2.refine(mesh, rig, motion, loss, cfg.stage2, None, "cpu")[0]
    e_free = loss.shading_error(torch.as_tensor(free.positions).float(), fi)[0]
    assert (e_free.reshape(4, -1).sum(1) > per_frame).any()


def test_keep_rule_is_fewer_artifacts_at_an_equal_fit_or_a_clearly_lower_loss_with_the_silhouette_held():
    rule = stage2.keep_rule
    base = dict(loss_tolerance=0.05, loss_gain=0.05, iou_drop=1e-4)
    # fewer artifacts, no more crossings, loss up by 4 % (< 5 %): kept
    r = rule(1.04, 1.0, 0.9, 1.0, 2.0, 2.0, **base)
    assert r["improved"] and r["fewer_artifacts"] and not r["clearly_better"] and not r["better_fit"]
    assert not rule(1.06, 1.0, 0.9, 1.0, **base)["improved"]  # the loss rose too much
    assert not rule(1.0, 1.0, 0.9, 1.0, 3.0, 2.0, **base)["improved"]  # more crossings
    assert not rule(1.0, 1.0, 1.0, 1.0, **base)["improved"]  # artifacts not lower
    r = rule(0.94, 1.0, 1.2, 1.0, **base)  # worse artifacts but the loss fell by 6 %: kept
    assert r["improved"] and r["clearly_better"] and r["better_fit"]
    assert not rule(0.96, 1.0, 1.2, 1.0, **base)["improved"]  # a barely lower loss alone is not enough
    # either way the input view's silhouette IoU must hold
    assert not rule(0.9, 1.0, 0.9, 1.0, iou_s2=0.80, iou_skin=0.81, **base)["improved"]
    assert rule(0.9, 1.0, 0.9, 1.0, iou_s2=0.80995, iou_skin=0.81, **base)["improved"]


def test_a_level_stops_when_its_loss_no_longer_falls():
    falling = [1.0, 0.9, 0.8, 0.7, 0.6]
    assert not stage2.plateaued(falling, 3, 1e-3)
    flat = [1.0, 0.9, 0.8999, 0.8998, 0.8997]  # the last three gain 0.03 % on the best before them
    assert stage2.plateaued(flat, 3, 1e-3)
    assert not stage2.plateaued(flat, 3, 0.0) and not stage2.plateaued(flat, 0, 1e-3)  # off
    assert not stage2.plateaued([1.0, 1.0, 1.0], 3, 1e-3)  # too few to judge
    assert stage2.plateaued([1.0, None, 1.2, 1.1, 1.05], 3, 1e-3)  # rejected steps and rises count as no gain


def test_the_material_fit_stops_early_on_a_plateau_and_runs_every_iteration_without_the_rule():
    mesh, rig, motion, tet = bar_scene(n_frames=6)
    Y = _target(mesh, rig, motion, tet, Stage2Config(reference_size=0.0), [2e4, 2e4])

    def loss(verts, fi):
        return 1e4 * ((verts - Y[fi]) ** 2).sum(-1).mean()

    common = dict(levels=1, fit_iterations=12, fit_lr=0.05, youngs=2e4, reference_size=0.0, global_search=0)
    _, on = stage2.refine(mesh, rig, motion, loss, Stage2Config(**common), tet_mesh=tet)  # starts at the truth
    _, off = stage2.refine(mesh, rig, motion, loss, Stage2Config(fit_patience=0, **common), tet_mesh=tet)
    assert on["plateau_stops"] and on["iterations"] < off["iterations"] == 12 and not off["plateau_stops"]
    assert on["loss_final"] <= off["loss_final"] * 1.01 + 1e-9
