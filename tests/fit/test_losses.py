import dataclasses
import math

import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.errors import InputError
from animamimic_addon.fit import losses as L
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.fit.params import RigModel, blend_vertices, init_params, motion_from_params, params_from_motion


def test_params_roundtrip_and_rest():
    mesh = syn.cylinder_mesh()
    rig = syn.chain_rig(mesh, 4)
    motion = syn.bend_motion(5, 4)
    p = params_from_motion(motion)
    m2 = motion_from_params(p, motion.fps, rig.names)
    assert np.allclose(m2.rotations, motion.rotations, atol=1e-5)
    assert np.allclose(m2.translations, motion.translations)
    assert m2.names == rig.names and m2.fps == motion.fps
    rest = init_params(3, 4)
    model = RigModel(rig, mesh.vertices)
    v = model.vertices(rest.rotations(), rest.translations())
    assert torch.allclose(v, torch.as_tensor(mesh.vertices).expand(3, -1, -1), atol=1e-5)
    # dense-weight LBS agrees with the shared top-k kinematics
    ref = kin.pose_vertices(rig, p.rotations().detach(), p.trans.detach(), torch.as_tensor(mesh.vertices))
    assert torch.allclose(model.vertices(p.rotations(), p.trans).detach(), ref, atol=1e-5)


def test_params_map_joints_by_name():
    mesh = syn.cylinder_mesh()
    rig = syn.chain_rig(mesh, 3)
    motion = syn.bend_motion(4, 3)
    shuffled = type(motion)(motion.fps, motion.rotations[:, ::-1], motion.translations[:, ::-1],
                            names=motion.names[::-1])
    p = params_from_motion(shuffled, rig=rig, n_frames=6)
    assert p.n_frames == 6
    assert np.allclose(p.rotations()[:4].detach().numpy(), motion.rotations, atol=1e-5)
    assert np.allclose(p.rotations()[5].detach().numpy(), motion.rotations[3], atol=1e-5)  # padded


def test_rig_centroids_are_the_posed_vertices_mean():
    mesh = syn.cylinder_mesh()
    rig = syn.chain_rig(mesh, 4)
    model = RigModel(rig, mesh.vertices)
    motion = syn.bend_motion(5, 4)
    R, t = torch.as_tensor(motion.rotations), torch.as_tensor(motion.translations)
    M = model.skinning(R, t)
    assert torch.allclose(model.centroids(M), model.vertices(R, t).mean(-2), atol=1e-5)
    parts, share = model.part_centroids(M)  # each joint's skin-weighted mean posed vertex
    v, w = model.vertices(R, t), model.weights
    assert torch.allclose(parts, torch.einsum("vj,tvr->tjr", w, v) / w.sum(0)[:, None], atol=1e-5)
    assert torch.allclose((parts * share[:, None]).sum(-2), v.mean(-2), atol=1e-5)


def test_part_centroids_of_a_mesh_bigger_than_one_moment_chunk():
    from animamimic_addon.records import Rig

    rng = np.random.default_rng(0)
    V, J = 70_000, 3  # over two chunks of 32,768 vertices
    verts = rng.normal(size=(V, 3)).astype(np.float32)
    rest = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    w = rng.random((V, J)).astype(np.float32)
    w /= w.sum(1, keepdims=True)
    rig = Rig(["a", "b", "c"], np.array([-1, 0, 1]), rest, np.tile(np.arange(J), (V, 1)), w)
    model = RigModel(rig, verts)
    motion = syn.bend_motion(2, J)
    R, t = torch.as_tensor(motion.rotations), torch.as_tensor(motion.translations)
    parts, _ = model.part_centroids(model.skinning(R, t))
    W = model.weights.double()
    direct = torch.einsum("vj,tvr->tjr", W, model.vertices(R, t).double()) / W.sum(0)[:, None]
    assert torch.allclose(parts.double(), direct, atol=1e-4)


def test_blend_vertices_identity():
    v = torch.randn(7, 3)
    w = torch.softmax(torch.randn(7, 2), -1)
    M = torch.eye(4).expand(3, 2, 4, 4)
    assert torch.allclose(blend_vertices(v, w, M), v.expand(3, -1, -1), atol=1e-6)


def test_pure_terms_zero_at_truth_positive_elsewhere():
    g = torch.Generator().manual_seed(0)
    mask = (torch.rand(2, 8, 8, generator=g) > 0.5).float()
    rgb = torch.rand(2, 8, 8, 3, generator=g)
    depth = torch.rand(2, 8, 8, generator=g) + 2
    xy = torch.rand(2, 5, 2, generator=g) * 64
    vis = torch.ones(2, 5)
    assert L.rgb_loss(rgb, rgb, mask) < 1e-9 and L.rgb_loss(rgb + 0.1, rgb, mask) > 1e-3
    assert L.mask_loss(mask, mask) < 1e-6 and L.mask_loss(mask.roll(2, -1), mask) > 0.1
    assert L.track_loss(xy, xy, vis, 64) < 1e-5 and L.track_loss(xy + 1, xy, vis, 64) > 1e-2
    assert math.isclose(float(L.track_loss(xy + torch.tensor([3.0, 4.0]), xy, vis, 100)), 0.05, rel_tol=1e-3)
    # invisible tracks do not count
    assert L.track_loss(xy + 5, xy, torch.zeros(2, 5), 64) < 1e-6
    assert L.depth_loss(depth, depth, mask) < 1e-9 and L.depth_loss(depth ** 3, depth, mask) > 1e-4
    # depth is compared after per-frame normalisation: positive affine maps of the reference are free
    assert L.depth_loss(depth, 3 * depth + 1, mask) < 1e-8
    assert L.depth_loss(depth, -depth, mask) > 1.0


def test_smooth_and_reg():
    v = torch.randn(1, 10, 3).expand(5, -1, -1)
    assert L.smooth_loss(v, 1) == 0 and L.smooth_loss(v, 2) == 0
    lin = v + torch.arange(5.0)[:, None, None] * torch.tensor([0.1, 0, 0])
    assert L.smooth_loss(lin, 1) > 0 and L.smooth_loss(lin, 2) < 1e-10
    assert math.isclose(float(L.smooth_loss(lin, 1, scale=0.1)), 1.0, rel_tol=1e-5)
    parents = np.array([-1, 0, 1])
    aa = torch.zeros(4, 3, 3)
    aa[:, 0, 2] = 3.0  # root beyond the clip: not regularised
    aa[:, 1, 0] = 1.2  # within 90 degrees
    R = kin.axis_angle_to_matrix(aa)
    R.requires_grad_(True)
    reg = L.reg_from_rotations(R, math.radians(90), parents)
    assert reg < 1e-5
    reg.backward()
    assert torch.isfinite(R.grad).all()
    aa[:, 2, 1] = 2.0
    reg2 = L.reg_from_rotations(kin.axis_angle_to_matrix(aa), math.radians(90), parents)
    assert math.isclose(float(reg2), 2.0 - math.pi / 2, rel_tol=1e-3)
    ang = kin.rotation_angle(kin.axis_angle_to_matrix(torch.tensor([[0.3, 0, 0], [0, 2.5, 0]])))
    assert torch.allclose(ang, torch.tensor([0.3, 2.5]), atol=1e-5)


def test_hinge_term_is_zero_for_one_axis_per_joint_and_grows_off_it():
    parents = np.array([-1, 0, 1])
    angles = torch.linspace(-1.0, 2.0, 6)
    aa = torch.zeros(6, 3, 3)
    aa[:, 0] = torch.randn(6, 3)  # the root may turn any way: not a hinge, not counted
    aa[:, 1] = angles[:, None] * torch.tensor([0.6, 0.0, 0.8])
    aa[:, 2] = angles.flip(0)[:, None] * torch.tensor([0.0, 1.0, 0.0])
    assert float(L.hinge_from_rotations(kin.axis_angle_to_matrix(aa), parents)) < 1e-10
    wobble = aa.clone()
    wobble[::2, 1, 1] += 0.3  # every other frame tilts joint 1 off its axis
    R = kin.axis_angle_to_matrix(wobble).requires_grad_(True)
    h = L.hinge_from_rotations(R, parents)
    assert 1e-3 < float(h) < 0.3 ** 2
    h.backward()
    assert torch.isfinite(R.grad).all() and float(R.grad[:, 1].abs().sum()) > 0
    assert float(R.grad[:, 0].abs().sum()) == 0 and float(R.grad[:, 2].abs().sum()) < 1e-6
    rest = torch.eye(3).expand(4, 3, 3, 3).clone().requires_grad_(True)  # all at rest: no axis yet, finite gradient
    L.hinge_from_rotations(rest, parents).backward()
    assert torch.isfinite(rest.grad).all()
    sv = kin.rotation_sine_vector(kin.axis_angle_to_matrix(torch.tensor([[0.0, 0.0, 0.5]])))
    assert torch.allclose(sv, torch.tensor([[0.0, 0.0, math.sin(0.5)]]), atol=1e-6)


def test_sideways_drift_counts_only_steps_across_the_turning_mirror_plane():
    T = 8
    start = torch.zeros(3)
    fwd = torch.stack([torch.zeros(T), torch.linspace(0.1, 0.8, T), torch.zeros(T)], 1)  # along +Y, n = +X
    X = torch.tensor([1.0, 0.0, 0.0]).expand(T, 3)
    assert float(L.sideways_drift_loss(fwd, X, start, 1.0)) < 1e-5
    side = fwd + torch.tensor([0.05, 0.0, 0.0])  # stepped 0.05 sideways at frame 0 and stayed there
    assert abs(float(L.sideways_drift_loss(side, X, start, 2.0)) - 0.025) < 1e-5
    # walk +Y, turn 90 degrees (the lateral axis turns with the root), walk -X: never a sideways step
    path = torch.cat([fwd[:4], fwd[3:4] + torch.linspace(-0.1, -0.4, 4)[:, None] * torch.tensor([1.0, 0, 0])])
    axes = torch.cat([X[:4], torch.tensor([0.0, 1.0, 0.0]).expand(4, 3)])
    assert float(L.sideways_drift_loss(path, axes, start, 1.0)) < 1e-5
    assert float(L.sideways_drift_loss(path, X, start, 1.0)) > 0.1  # a lateral axis that did not turn


def _track_cfg():
    cfg = Config(device="cpu")
    cfg.stage1.depth_anchor = 0.0
    cfg.stage1.weights.rgb = 0.0
    cfg.stage1.weights.mask = 0.0
    return cfg


def test_vertex_loss_batches_sum_to_one_batch():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(9, 4, 48, n_tracks=60, render=False)
    loss = L.VertexLoss(mesh, ref, None, _track_cfg(), device="cpu")
    v = torch.as_tensor(verts) + 0.01 * torch.randn(verts.shape, generator=torch.Generator().manual_seed(1))
    v.requires_grad_(True)
    full, terms = loss(v, torch.arange(9), n_total=9)
    assert terms["track"] > 0 and terms["smooth1"] > 0 and terms["smooth2"] > 0
    (gfull,) = torch.autograd.grad(full, v)
    parts, grad = 0.0, torch.zeros_like(v)
    for s, e in ((0, 4), (4, 8), (8, 9)):
        c = min(2, s)
        part, _ = loss(v[s - c:e], torch.arange(s - c, e), context=c, n_total=9)
        (g,) = torch.autograd.grad(part, v)
        parts, grad = parts + part, grad + g
    assert torch.allclose(parts, full, rtol=1e-5)
    assert torch.allclose(grad, gfull, atol=1e-7, rtol=1e-4)
    # the track term is zero at the true vertices
    _, t0 = loss(torch.as_tensor(verts), torch.arange(9))
    assert t0["track"] < 1e-5


def test_vertex_loss_sanitises_nan_tracks():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(4, 3, 32, n_tracks=20, render=False)
    ref.tracks[1, 3] = np.nan
    loss = L.VertexLoss(mesh, ref, None, _track_cfg(), device="cpu")
    assert loss.warnings and "non-finite" in loss.warnings[0]
    total, _ = loss(torch.as_tensor(verts), torch.arange(4))
    assert torch.isfinite(total)


def test_depth_normalisation_matches_perception():
    from animamimic_addon.perceive.depth import normalise_depth as perceive_norm

    g = torch.Generator().manual_seed(3)
    d = torch.rand(3, 16, 16, generator=g) + 1
    m = (torch.rand(3, 16, 16, generator=g) > 0.4).float()
    assert torch.allclose(perceive_norm(d, m) * m, L.normalise_depth(d, m) * m, atol=1e-5)
    # the reference as delivered by perception (0 outside its mask) gives a zero loss at the truth
    assert L.depth_loss(d, perceive_norm(d, m), m) < 1e-8


def test_depth_anchor():
    mesh, rig, motion, verts, ref = syn.cylinder_scene(3, 3, 32, n_tracks=10, render=False)
    w2c = torch.as_tensor(ref.camera.world_to_cam, dtype=torch.float32)
    rest = torch.as_tensor(mesh.vertices).expand(3, -1, -1)
    rz = (rest[0] @ w2c[:3, :3].T + w2c[:3, 3])[:, 2].mean()
    assert L.depth_anchor_loss(rest, w2c, rz, 2.0) < 1e-5
    # a sideways shift keeps the depth (to first order); a shift along the view ray does not
    fwd = w2c[2, :3]
    assert math.isclose(float(L.depth_anchor_loss(rest + 0.2 * fwd, w2c, rz, 2.0)), 0.1, rel_tol=1e-3)
    assert L.depth_anchor_loss(rest + 0.2 * w2c[0, :3], w2c, rz, 2.0) < 1e-5
    # a free zone: nothing within +-free x scale, linear beyond it
    assert L.depth_anchor_loss(rest + 0.1 * fwd, w2c, rz, 2.0, free=0.06) < 1e-6
    assert math.isclose(float(L.depth_anchor_loss(rest + 0.2 * fwd, w2c, rz, 2.0, free=0.06)), 0.04, rel_tol=1e-2)


def test_mask_edge_shift_and_calibration():
    import cv2

    # a disc of radius 12 px: its edge distance is the radius minus the distance to the centre
    yy, xx = np.mgrid[0:48, 0:48] + 0.5
    r = np.hypot(xx - 24, yy - 24)
    disc = (r < 12).astype(np.float32)
    d = L.edge_distance(disc)
    assert abs(float(d[24, 29]) - (12 - float(r[24, 29]))) < 0.6 and float(d[24, 24 + 20]) < -7
    soft = L.shifted_mask(d, 0.0, 0.5)
    assert abs(float(soft.sum()) - float(disc.sum())) < 0.02 * float(disc.sum())
    # masks one pixel too wide (a keyer's bias) are calibrated back to the rest render's area
    rest = disc
    wide = cv2.dilate(disc, np.ones((3, 3), np.uint8))
    moved = np.roll(wide, 6, axis=1)  # a later frame: same bias, shifted object
    out, shift = L.calibrate_masks(np.stack([wide, moved]), rest, 0.5)
    assert 0.6 < shift < 1.4
    for m in out:
        assert abs(float(m.sum()) - float(rest.sum())) < 0.03 * float(rest.sum())
    # frame 0 far from the rest render (not the rest pose): left alone
    same, none = L.calibrate_masks(np.stack([np.roll(wide, 20, axis=1)]), rest, 0.5)
    assert none is None and same[0] is not None and float(same[0].sum()) == float(wide.sum())


def test_vertex_loss_calibrates_masks_against_rest_render():
    cfg = Config()
    cfg.render.resolution = 96
    mesh, rig, motion, verts, ref = syn.cylinder_scene(3, 3, 96, n_tracks=10, render=True)
    import cv2
    ref.masks[:] = np.stack([cv2.dilate((m > 0.5).astype(np.float32), np.ones((3, 3), np.uint8)) for m in ref.masks])
    cfg.stage1.mask_calibration = True
    on = L.VertexLoss(mesh, ref, None, cfg, device="cpu")
    cfg.stage1.mask_calibration = False
    off = L.VertexLoss(mesh, ref, None, cfg, device="cpu")
    assert on.mask_shift is not None and on.mask_shift > 0.5 and off.mask_shift is None
    truth = torch.as_tensor(verts)
    _, t_on = on(truth, torch.arange(3))
    _, t_off = off(truth, torch.arange(3))
    assert t_on["mask"] < 0.5 * t_off["mask"]  # the truth fits the calibrated masks much better


def _rendered_cylinder_loss():
    """(config, mesh, reference, VertexLoss, true vertices) of a 3-frame rendered cylinder clip at 96 px."""
    cfg = Config()
    cfg.render.resolution = 96
    mesh, rig, motion, verts, ref = syn.cylinder_scene(3, 3, 96, n_tracks=10, render=True)
    return cfg, mesh, ref, L.VertexLoss(mesh, ref, None, cfg, device="cpu"), torch.as_tensor(verts)


def test_silhouette_iou_is_one_at_the_truth_and_falls_with_a_shift():
    cfg, mesh, ref, loss, truth = _rendered_cylinder_loss()
    assert loss.silhouette_iou(truth, chunk=2) > 0.97
    right = torch.as_tensor(ref.camera.world_to_cam[0, :3], dtype=truth.dtype)  # the image's x axis in the world
    shifted = truth + 0.1 * float(mesh.diagonal()) * right
    iou = loss.silhouette_iou(shifted)
    assert 0.2 < iou < loss.silhouette_iou(truth) - 0.1


def test_contour_distance_is_small_on_the_outline_and_read_at_each_vertex_pixel():
    cfg, mesh, ref, loss, truth = _rendered_cylinder_loss()
    pix, dist = loss.contour_distance(truth, chunk=2)
    assert pix.shape == (3, mesh.n_vertices, 2) and dist.shape == (3, mesh.n_vertices)
    assert np.allclose(pix, loss.pixels(truth))
    for t in range(3):
        x = pix[t, :, 0]
        outline = [int(np.argmin(x)), int(np.argmax(x))]  # the leftmost and rightmost vertices draw the outline
        assert dist[t, outline].max() <= 1.5
    # each vertex reads the distance map of its own frame's render at its own pixel (column x, row y)
    from animamimic_addon.render import render

    alpha = render(truth, loss.faces, loss.render_cam, outputs=("alpha",), cfg=cfg.render)["alpha"].numpy()
    for t in range(3):
        d = np.abs(L.edge_distance(alpha[t] > 0.5))
        col, row = np.floor(pix[t, :, 0]).astype(int), np.floor(pix[t, :, 1]).astype(int)
        assert np.allclose(dist[t], d[row, col])
        assert dist[t].max() >= 3.0  # not all on the outline


def test_coverage_is_zero_on_covered_masks_and_pulls_only_the_nearest_vertex_toward_an_empty_piece():
    xy = torch.tensor([[[5.5, 5.5], [8.5, 5.5], [30.5, 30.5]]], requires_grad=True)
    empty = torch.zeros(1, 40, 40, dtype=torch.bool)
    n_mask = torch.tensor([100])
    assert float(L.coverage_loss(xy.detach(), empty, n_mask, 40.0)) == 0.0
    near = empty.clone()
    near[0, 5, 9] = True  # within the 1 px margin of the vertex at (8.5, 5.5)
    assert float(L.coverage_loss(xy.detach(), near, n_mask, 40.0)) == 0.0
    far = empty.clone()
    far[0, 5:7, 14:17] = True  # 6 pixels about 6-7 px right of the second vertex
    loss = L.coverage_loss(xy, far, n_mask, 40.0)
    d = np.hypot(np.array([14, 15, 16, 14, 15, 16]) + 0.5 - 8.5, np.array([5, 5, 5, 6, 6, 6]) + 0.5 - 5.5)
    assert float(loss) == pytest.approx(float((d - 1.0).sum()) / (100 * 40.0), rel=1e-5)
    loss.backward()
    g = xy.grad[0]
    assert float(g[0].abs().sum()) == 0.0 and float(g[2].abs().sum()) == 0.0  # only the nearest vertex is pulled
    assert float(g[1, 0]) < 0  # descending the loss moves it right, toward the empty pixels
    # a subsample of the empty pixels stands for all of them
    sub = L.coverage_loss(xy.detach(), far, n_mask, 40.0, max_pixels=3)
    assert float(sub) == pytest.approx(float(loss), rel=0.2)


def test_vertex_loss_coverage_is_small_at_the_truth_and_a_step_down_it_moves_a_shifted_mesh_back():
    cfg, mesh, ref, _, truth = _rendered_cylinder_loss()
    cfg.stage1.weights = dataclasses.replace(cfg.stage1.weights, rgb=0.0, mask=1.0, track=0.0, smooth1=0.0,
                                             smooth2=0.0, cover=1.0)
    loss = L.VertexLoss(mesh, ref, None, cfg, device="cpu")
    assert loss.image_term_names() == ["mask", "cover"]
    off = dataclasses.replace(cfg, stage1=dataclasses.replace(cfg.stage1, weights=dataclasses.replace(
        cfg.stage1.weights, mask=0.0)))
    assert L.VertexLoss(mesh, ref, None, off, device="cpu").image_term_names() == []  # no mask term, no coverage
    idx = torch.arange(3)
    at_truth = float(loss.image_terms(truth, idx)[1].max())
    right = torch.as_tensor(ref.camera.world_to_cam[0, :3], dtype=truth.dtype)  # the image's x axis in the world
    shifted = (truth + 0.15 * float(mesh.diagonal()) * right).requires_grad_(True)
    away = loss.image_terms(shifted, idx)[1]
    assert float(away.min()) > 20 * max(at_truth, 1e-6)
    away.sum().backward()
    step = shifted.detach() - 0.05 * float(mesh.diagonal()) * shifted.grad / shifted.grad.norm()
    assert float(loss.image_terms(step, idx)[1].sum()) < float(away.sum())
    assert float((shifted.grad @ right).sum()) > 0  # the pull is back toward the unshifted mask, against x


def test_loss_takes_the_working_size_it_is_given():
    """The pipeline decides the working size once: masks at another size than the camera are an error, not
    resized here, and render.resolution does not shrink the camera the loss renders with."""
    cfg = Config()
    cfg.render.resolution = 32
    mesh, rig, motion, verts, ref = syn.cylinder_scene(2, 3, 48, n_tracks=10, render=True)
    loss = L.VertexLoss(mesh, ref, None, cfg, device="cpu")
    assert (loss.render_cam.width, loss.render_cam.height) == (48, 48)
    bad = dataclasses.replace(ref, masks=ref.masks[:, :40, :40])
    with pytest.raises(InputError, match="40x40 px but the camera is 48x48"):
        L.VertexLoss(mesh, bad, None, cfg, device="cpu")
