"""Whole-body motion initialisation (fit/body_init.py): 2D similarity, mask moments, root motion, stage-1 init."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.fit import body_init as B
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.records import Mesh, Rig

DEMO = Path(__file__).resolve().parents[2] / "demo"


def test_similarity_from_tracks_recovers_rotation_scale_and_shift():
    rng = np.random.default_rng(0)
    src = torch.as_tensor(rng.uniform(-20, 20, (60, 2)) + 40)
    angle = torch.tensor([0.0, 0.6, -2.5, 3.0])
    scale = torch.tensor([1.0, 1.3, 0.7, 1.1])
    shift = torch.tensor([[0.0, 0.0], [5.0, -3.0], [-10.0, 2.0], [1.0, 1.0]])
    dst = B.apply_similarity(angle, scale, shift, src)
    w = torch.ones(4, 60, dtype=src.dtype)
    a, s, t = B.similarity_2d(src, dst, w)
    assert torch.allclose(a, angle.double(), atol=1e-6) and torch.allclose(s, scale.double(), atol=1e-6)
    assert torch.allclose(t, shift.double(), atol=1e-5)
    # a quarter of the points swing away (limbs): the reweighted fit still finds the body's similarity
    bad = dst.clone()
    bad[:, :15] += torch.as_tensor(rng.normal(0, 15, (4, 15, 2)))
    a2, s2, _ = B.robust_similarity(src, bad, w)
    assert (a2 - angle.double()).abs().max() < math.radians(2.0) and (s2 - scale.double()).abs().max() < 0.03
    a3, _, _ = B.similarity_2d(src, bad, w)
    assert (a3 - angle.double()).abs().max() > (a2 - angle.double()).abs().max()
    # invisible points do not count; a frame with none is the identity
    w0 = w.clone()
    w0[1, :50] = 0
    w0[2] = 0
    a4, s4, t4 = B.similarity_2d(src, dst, w0)
    assert abs(float(a4[1]) - 0.6) < 1e-6 and float(a4[2]) == 0.0 and float(s4[2]) == 1.0


def ellipse(size, cx, cy, a, b, deg):
    ys, xs = np.mgrid[0:size, 0:size] + 0.5
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    u, v = (xs - cx) * c + (ys - cy) * s, -(xs - cx) * s + (ys - cy) * c
    return ((u / a) ** 2 + (v / b) ** 2 <= 1).astype(np.float32)


def test_mask_moments_of_a_rotated_ellipse():
    m = np.stack([ellipse(128, 60, 70, 40, 14, d) for d in (0, 30, -50, 80)])
    mom = B.mask_moments(torch.as_tensor(m))
    assert np.allclose(np.degrees(mom.angle.numpy()), [0, 30, -50, 80], atol=1.0)
    assert np.allclose(mom.centroid.numpy(), [60, 70], atol=0.2)
    assert np.allclose(mom.ratio.numpy(), 40 / 14, rtol=0.03)
    assert np.allclose(mom.area.numpy(), math.pi * 40 * 14, rtol=0.02)


def test_empty_frames_keep_their_neighbour_and_round_masks_give_no_rotation():
    T = 5
    mom = {"area": np.full(T, 100.0), "centroid": np.tile([[50.0, 50.0]], (T, 1)),
           "angle": np.radians([10.0, 20.0, 0.0, 85.0, -85.0]), "ratio": np.full(T, 2.0)}
    rest = {"area": 100.0, "centroid": np.array([50.0, 50.0]), "angle": 0.0, "ratio": 2.0}
    valid = np.array([True, True, False, True, True])
    axis_ok = valid & np.array([True, True, True, True, True])
    no = np.zeros(T, bool)
    angle, scale, shift, src = B.frame_similarities(np.zeros(T), np.ones(T), np.zeros((T, 2)), no, mom, rest,
                                                    valid, axis_ok)
    assert src[2] == "filled" and angle[2] == angle[1]  # the empty frame keeps its neighbour's estimate
    # 85 then -85 degrees: the axis is unwrapped over time (pi-periodic), not flipped by 170 degrees
    assert np.allclose(np.degrees(angle), [10, 20, 20, 85, 95], atol=1e-6)
    round_ok = np.zeros(T, bool)
    angle2, _, _, src2 = B.frame_similarities(np.zeros(T), np.ones(T), np.zeros((T, 2)), no, mom, rest, valid,
                                              round_ok)
    assert np.allclose(angle2, 0.0) and src2[0] == "mask-round"
    # tracks where there are enough, the 2 pi unwrap across +-pi
    use = np.array([True, True, False, False, False])
    angle3, *_ = B.frame_similarities(np.array([3.1, -3.1, 0, 0, 0]), np.ones(T), np.zeros((T, 2)), use, mom,
                                      rest, valid, round_ok)
    assert abs(angle3[1] - (2 * math.pi - 3.1)) < 1e-9


def test_root_transform_turns_and_moves_the_image_as_the_similarity_says():
    cam = syn.look_at((0.3, -3.2, 0.9), (0, 0, 0.45), 96, 96, fov_deg=35.0)
    c = np.array([0.0, 0.0, 0.45])
    angle, scale, shift = np.array([0.0, 0.7]), np.array([1.0, 1.25]), np.array([[0.0, 0.0], [4.0, -6.0]])
    S = B.root_transforms(angle, scale, shift, c, cam)
    assert np.allclose(S[0], np.eye(4), atol=1e-9)
    assert np.allclose(S[1, :3, :3] @ S[1, :3, :3].T, np.eye(3), atol=1e-9)
    p0 = cam.project(c)[0]
    z0 = cam.project(c)[1]
    c1 = S[1, :3, :3] @ c + S[1, :3, 3]
    p1, z1 = cam.project(c1)
    cos, sin = math.cos(0.7), math.sin(0.7)
    want = 1.25 * np.array([cos * p0[0] - sin * p0[1], sin * p0[0] + cos * p0[1]]) + shift[1]
    assert np.allclose(p1, want, atol=1e-6) and abs(z1 - z0 / 1.25) < 1e-9
    # a small offset from the centroid turns by the angle in the image (about the viewing ray)
    w2c = np.asarray(cam.world_to_cam)
    d = w2c[0, :3] * 0.05  # along the camera's x axis
    q = S[1, :3, :3] @ (c + d) + S[1, :3, 3]
    v = cam.project(q)[0] - p1
    assert abs(math.atan2(v[1], v[0]) - 0.7) < math.radians(3)
    # on a rig: the root motion moves every vertex by S
    mesh = syn.cylinder_mesh()
    rig = syn.chain_rig(mesh, 3)
    rig.rest[0, :3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()  # a turned root frame
    m = B.root_motion(S, rig, 24.0)
    rig2 = dataclasses.replace(rig, rest=rig.rest)
    v = kin.motion_vertices(rig2, m, mesh.vertices)
    rest_pose = np.broadcast_to(np.eye(3, dtype=np.float32), (2, 3, 3, 3))
    assert np.allclose(m.rotations[:, 1:], rest_pose[:, 1:], atol=1e-6)
    want_v = mesh.vertices @ S[1, :3, :3].T + S[1, :3, 3]
    assert np.allclose(v[1], want_v, atol=1e-4)


def lying_scene(n_frames=8, size=64, pitch_deg=50.0, seed=0):
    """A body lying along +X (a cylinder on a 4-joint chain) that rears: it pitches up ``pitch_deg`` about its
    left-right axis (the camera's viewing axis) through its centroid, bending a little."""
    base = syn.cylinder_mesh()
    rig0 = syn.chain_rig(base, 4)
    lie = np.eye(4)
    lie[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # +Z -> +X
    lie[:3, 3] = [-0.5, 0.0, 0.15]
    V = (base.vertices @ lie[:3, :3].T + lie[:3, 3]).astype(np.float32)
    mesh = Mesh(V, base.faces, color=base.color, name="lying")
    rig = Rig(rig0.names, rig0.parents, (lie @ rig0.rest).astype(np.float32), rig0.skin_index, rig0.skin_weight,
              tails=(rig0.tails @ lie[:3, :3].T + lie[:3, 3]).astype(np.float32), meta=rig0.meta)
    t = np.linspace(0, 1, n_frames)
    pitch = np.radians(pitch_deg) * np.sin(0.5 * np.pi * t) ** 2  # eased in from rest
    c = V.mean(0).astype(np.float64)
    S = np.tile(np.eye(4), (n_frames, 1, 1))
    S[:, :3, :3] = Rotation.from_rotvec(np.outer(-pitch, [0.0, 1.0, 0.0])).as_matrix()  # head (+X) goes up
    S[:, :3, 3] = c - S[:, :3, :3] @ c + np.outer(t, [0.0, 0.0, 0.1])
    motion = B.root_motion(S, rig, 24.0)
    bend = kin.axis_angle_to_matrix(torch.as_tensor(
        np.outer(np.sin(np.pi * t), [0.0, -0.25, 0.0]), dtype=torch.float32)).numpy()
    motion.rotations[:, 2] = bend
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.frame_camera(np.concatenate([verts.reshape(-1, 3), V]), size, size, azimuth_deg=0.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 200, 24.0, True, seed=seed)
    return mesh, rig, motion, verts, ref


def small_config(body: bool, iterations=20, pre=10):
    cfg = Config()
    s1 = cfg.stage1
    s1.iterations, s1.pre_iterations, s1.warmup = iterations, pre, 2
    s1.body_init = dataclasses.replace(s1.body_init, enabled=body)
    return cfg


def input_iou(mesh, ref, cfg, verts):
    from animamimic_addon.fit.losses import VertexLoss

    return VertexLoss(mesh, ref, ref.camera, cfg).silhouette_iou(torch.as_tensor(verts))


def test_rearing_clip_is_followed_with_the_body_init_and_not_without():
    from animamimic_addon.fit.stage1 import fit_motion

    mesh, rig, truth, verts, ref = lying_scene()
    out = {}
    for body in (False, True):
        cfg = small_config(body)
        m, rep = fit_motion(mesh, rig, ref, cfg)
        pred = kin.motion_vertices(rig, m, mesh.vertices)
        out[body] = (input_iou(mesh, ref, cfg, pred), rep)
    iou_plain, iou_body = out[False][0], out[True][0]
    rep = out[True][1]["body_init"]
    assert rep["kept"] and rep["energy_init"] < rep["energy_rest"]
    assert rep["turn_deg"] >= Config().stage1.body_init.min_turn_deg  # a rear turns the body: the init runs
    assert 25.0 < rep["root_rotation_deg"] < 50.0  # the truth's mean pitch is 25 degrees of a 50-degree rear
    assert out[False][1]["body_init"]["kept"] is False
    assert iou_body > iou_plain + 0.1, (iou_plain, iou_body)
    assert iou_body > 0.85


def test_body_init_estimate_from_masks_alone_follows_the_rear():
    from animamimic_addon.fit.body_init import estimate

    mesh, rig, truth, verts, ref = lying_scene()
    no_tracks = dataclasses.replace(ref, tracks=ref.tracks[:, :0], track_vis=ref.track_vis[:, :0],
                                    track_face=ref.track_face[:0], track_bary=ref.track_bary[:0])
    cfg = Config()
    for r, source in ((ref, "tracks"), (no_tracks, "mask")):
        m, rep = estimate(mesh, rig, r, cfg.stage1.body_init, cfg.render, "cpu", 24.0)
        assert rep["sources"][source] >= len(verts) - 1
        ang = np.degrees(kin.rotation_angle(torch.as_tensor(m.rotations[:, 0])).numpy())
        true = np.degrees(kin.rotation_angle(torch.as_tensor(truth.rotations[:, 0])).numpy())
        assert np.abs(ang - true).max() < 8.0, (source, ang, true)


@pytest.mark.skipif(not (DEMO / "horse.glb").is_file(), reason="no demo asset")
def test_walk_in_place_gets_a_near_zero_root_rotation():
    from animamimic_addon.fit.body_init import body_init
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.params import RigModel
    from animamimic_addon.fit.stage1 import frame_batches

    mesh, rig, truth, verts, ref = syn.asset_scene(DEMO / "horse.glb", "AnimalArmature|Walk", n_frames=6, size=64,
                                                  n_tracks=200, azimuth_deg=60.0)
    cfg = Config()
    S, rep = B.estimate_world(mesh, ref, cfg.stage1.body_init, cfg.render, "cpu")
    assert rep["estimate_rotation_deg"] < 3.0 and B.rotation_deg(S) < 3.0, rep
    loss = VertexLoss(mesh, ref, ref.camera, cfg)
    init, rep = body_init(RigModel(rig, mesh.vertices), rig, mesh, ref, loss, cfg, frame_batches(6, 0), "cpu")
    # a walk does not turn the body: the fit starts at rest, without the coarse fit
    assert init is None and not rep["kept"] and rep["turn_deg"] < cfg.stage1.body_init.min_turn_deg, rep
    assert "not needed" in rep["note"] and "energy_init" not in rep
    cfg.stage1.body_init.min_turn_deg = 0.0  # without the rule the coarse fit runs; its root stays near zero
    init, rep = body_init(RigModel(rig, mesh.vertices), rig, mesh, ref, loss, cfg, frame_batches(6, 0), "cpu")
    assert rep["root_rotation_deg"] < 3.0, rep
    if init is not None:  # kept only with an energy no higher than the rest pose's
        assert rep["energy_init"] < rep["energy_rest"]


def falling_scene(n_frames=10, size=64, roll_deg=90.0, seed=0):
    """The synthetic quadruped (body along +X) falling on its side: rolled ``roll_deg`` about its forward axis
    through its centroid, eased in from rest, seen from its front-right (a turn the image plane does not hold)."""
    mesh, rig = syn.quadruped_mesh_rig()
    t = np.linspace(0.0, 1.0, n_frames)
    roll = np.radians(roll_deg) * (0.5 - 0.5 * np.cos(np.pi * t))
    c = mesh.vertices.mean(0).astype(np.float64)
    S = np.tile(np.eye(4), (n_frames, 1, 1))
    S[:, :3, :3] = Rotation.from_rotvec(np.outer(roll, [1.0, 0.0, 0.0])).as_matrix()
    S[:, :3, 3] = c - S[:, :3, :3] @ c
    motion = B.root_motion(S, rig, 24.0)
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), size, size, azimuth_deg=50.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 200, 24.0, True, seed=seed)
    return mesh, rig, motion, verts, ref


def test_hypotheses_are_rolls_pitches_and_yaws_of_the_body():
    axes = B.body_axes(np.array([[-1.0, 0, 0], [1.0, 0, 0], [0, 0.2, 0], [0, -0.2, 0]]))  # long along X
    np.testing.assert_allclose(np.abs(axes), np.eye(3), atol=1e-9)  # forward X, lateral Y, up Z
    H = B.orientation_hypotheses(axes)
    assert H.shape == (14, 3, 3) and np.allclose(H[0], np.eye(3))
    ang = np.degrees(kin.rotation_angle(torch.as_tensor(H)).numpy())
    assert sorted(np.round(ang).astype(int).tolist()) == [0] + [45] * 6 + [90] * 6 + [180]
    np.testing.assert_allclose(np.linalg.det(H), 1.0, atol=1e-9)


def test_a_fall_on_the_side_starts_turned_with_the_orientation_search_and_not_without():
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.fit.params import RigModel
    from animamimic_addon.fit.stage1 import frame_batches

    mesh, rig, truth, verts, ref = falling_scene()
    out = {}
    for search in (False, True):
        cfg = small_config(True)
        cfg.stage1.body_init.orientations, cfg.stage1.body_init.iterations = search, 0
        loss = VertexLoss(mesh, ref, ref.camera, cfg)
        init, rep = B.body_init(RigModel(rig, mesh.vertices), rig, mesh, ref, loss, cfg, frame_batches(10, 0), "cpu")
        pred = kin.motion_vertices(rig, init, mesh.vertices)
        out[search] = (float(np.linalg.norm(pred - verts, axis=-1).mean() / mesh.diagonal()), rep)
    assert out[True][1]["out_of_image_frames"] > 0 and out[False][1]["out_of_image_frames"] == 0
    # the 2D estimate reads the roll as an in-plane turn and a step away; the search turns the body instead
    assert out[True][0] < 0.5 * out[False][0], (out[True][0], out[False][0])


def test_a_kept_body_init_is_one_start_and_the_lower_final_loss_wins():
    from animamimic_addon.fit.stage1 import fit_motion

    # the rear ends lower from the init, the fall (its roll read as an in-plane turn) from the rest pose
    for scene, from_init in ((lying_scene, True), (falling_scene, False)):
        mesh, rig, truth, verts, ref = scene()
        m, rep = fit_motion(mesh, rig, ref, small_config(True))
        b = rep["body_init"]
        assert rep["loss"] == pytest.approx(min(b["start_losses"].values())), b
        assert b["kept"] is from_init and (b["start_losses"]["body_init"] < b["start_losses"]["rest"]) is from_init
        assert ("ends lower than from the rest pose" if from_init else "the rest pose ends lower") in b["note"]
