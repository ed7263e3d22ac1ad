"""Depth-flip search (fit/flip.py): mirror rotations, the per-chain two-label path, limb chains, and stage 1 turning a
limb swung to the wrong side of the image plane back to the right one."""
import itertools
import math

import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.fit import flip as F
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.records import Motion


def _unit(x):
    return torch.nn.functional.normalize(torch.as_tensor(x, dtype=torch.float64), dim=-1)


def test_mirror_rotation_takes_v_to_its_mirror_image():
    rng = np.random.default_rng(0)
    v = torch.as_tensor(rng.normal(size=(50, 3)))
    d = _unit(rng.normal(size=(50, 3)))
    Sm = F.mirror_rotations(v, d)
    N = torch.eye(3, dtype=v.dtype) - 2 * d[:, :, None] * d[:, None, :]
    assert torch.allclose((Sm @ v[:, :, None])[..., 0], (N @ v[:, :, None])[..., 0], atol=1e-9)
    assert torch.allclose(Sm @ Sm.transpose(-1, -2), torch.eye(3, dtype=v.dtype).expand(50, 3, 3), atol=1e-9)
    assert torch.allclose(torch.linalg.det(Sm), torch.ones(50, dtype=v.dtype), atol=1e-9)
    # a vector in the image plane is its own mirror image: the identity
    inplane = torch.cross(v, d, dim=-1)
    assert torch.allclose(F.mirror_rotations(inplane, d), torch.eye(3, dtype=v.dtype).expand(50, 3, 3), atol=1e-9)


def test_mirror_rotation_of_v_along_the_ray_is_a_half_turn_across_it():
    for d in ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.3, -0.8, 0.52]):
        d = _unit(d)
        for v in (2.0 * d, -0.5 * d):
            Sm = F.mirror_rotations(v, d)
            assert torch.isfinite(Sm).all()
            assert torch.allclose(Sm @ v, -v, atol=1e-9)  # N v = -v
            assert torch.allclose(Sm @ Sm.T, torch.eye(3, dtype=v.dtype), atol=1e-9)
            assert abs(float(torch.linalg.det(Sm)) - 1.0) < 1e-9
            assert abs(float(torch.trace(Sm)) + 1.0) < 1e-9  # a half turn


def test_out_of_plane_angle_sign():
    d = _unit([1.0, 0.0, 0.0])  # the viewing ray: +X away from the camera
    v = torch.tensor([[1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, 3.0], [2.0, 0.0, 0.0]], dtype=torch.float64)
    a = F.out_of_plane_angle(v, d).numpy()
    assert np.allclose(a, [math.pi / 4, -math.pi / 4, 0.0, math.pi / 2], atol=1e-9)


def test_two_label_path_matches_brute_force():
    rng = np.random.default_rng(3)
    for T in (1, 2, 6):
        unary = rng.uniform(0, 1, (T, 2))
        pair = rng.uniform(0, 1, (max(0, T - 1), 2, 2))
        labels, e = F.two_label_path(unary, pair)

        def energy(lab):
            return sum(unary[t, lab[t]] for t in range(T)) + sum(pair[t - 1, lab[t - 1], lab[t]] for t in range(1, T))

        best = min(itertools.product((0, 1), repeat=T), key=energy)
        assert labels.dtype == bool and labels.shape == (T,)
        assert abs(e - energy(best)) < 1e-12 and abs(energy(labels.astype(int)) - e) < 1e-12


def test_best_labels_flips_only_above_the_margin():
    T = 5
    keep = np.full(T, 1.0)
    flip_far = keep.copy()
    flip_far[2:] = 0.2  # flipping frames 2.. gains 2.4
    flip_near = keep - 1e-4  # a tiny gain in every frame
    energy = np.stack([keep, flip_far, flip_near])
    pair = np.zeros((2, T - 1, 2, 2))
    labels, gains = F.best_labels(energy, pair, margin=1e-3)
    assert labels[0].tolist() == [False, False, True, True, True] and abs(gains[0] - 2.4) < 1e-9
    assert not labels[1].any() and gains[1] == 0.0  # 5e-4 gain < 1e-3 x 5: every frame kept
    # a switch costs: flipping frames 1.. at once beats switching back and forth (frame 2 alone prefers keep)
    e2 = np.stack([keep, np.array([2.0, 0.2, 1.1, 0.2, 0.2])])
    free = np.zeros((1, T - 1, 2, 2))
    assert F.best_labels(e2, free, margin=1e-3)[0][0].tolist() == [False, True, False, True, True]
    pair2 = free.copy()
    pair2[0, :, 0, 1] = pair2[0, :, 1, 0] = 0.5
    labels2, gains2 = F.best_labels(e2, pair2, margin=1e-3)
    assert labels2[0].tolist() == [False, True, True, True, True] and abs(gains2[0] - 1.8) < 1e-9


def test_limb_chains_of_a_quadruped_are_its_four_legs():
    mesh, rig = syn.quadruped_mesh_rig()
    s1 = Config().stage1
    diag = mesh.diagonal()
    axis, note = S.single_mirror_plane(mesh.vertices, s1, diag)
    assert axis is not None, note
    art = S.articulation_of(rig, mesh, s1, axis)
    chains = F.limb_chains(art, rig.parents)
    assert sorted(c.root for c in chains) == [2, 4, 6, 8]  # the hips
    for c in chains:
        assert c.kind == "leg" and c.joints.tolist() == [c.root, c.root + 1]  # hip and knee
    assert F.limb_chains(None, rig.parents) == []


def _align(a, b):
    """The smallest rotation taking direction a to direction b (numpy)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    k = np.cross(a, b)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + K + K @ K / (1 + float(a @ b))


@pytest.fixture(scope="module")
def toward_camera():
    """The leg-toward-the-camera scene and its depth mirror: the hip turned so the leg points along the truth's
    direction reflected across the plane through the hip perpendicular to its viewing ray (the same swing away
    from the camera, the same 2D outline under weak perspective)."""
    T = 8
    mesh, rig, motion, verts, ref = syn.limb_toward_camera_scene(n_frames=T, size=64)
    w2c = np.asarray(ref.camera.world_to_cam, np.float64)
    eye = -w2c[:3, :3].T @ w2c[:3, 3]
    hip = np.asarray(rig.rest[2, :3, 3], np.float64)
    d = (hip - eye) / np.linalg.norm(hip - eye)
    N = np.eye(3) - 2 * np.outer(d, d)
    down = np.array([0.0, 0.0, -1.0])  # the leg at rest
    R = motion.rotations.copy()
    for t in range(T):
        R[t, 2] = _align(down, N @ (motion.rotations[t, 2].astype(np.float64) @ down))
    mirrored = Motion(motion.fps, R, motion.translations.copy(), names=list(rig.names), name="mirrored")
    return mesh, rig, motion, verts, ref, mirrored


def _err(mesh, rig, motion, verts):
    v = kin.motion_vertices(rig, motion, mesh.vertices)
    return float(np.linalg.norm(v - verts, axis=-1).mean() / mesh.diagonal())


def _flip_cfg(enabled: bool):
    cfg = Config(device="cpu", seed=0)
    cfg.stage1.iterations = 40
    cfg.stage1.flip.enabled = enabled
    # the body does not move in depth: the rigid anchor; the mean-depth anchor (auto for a mirror-symmetric mesh)
    # would hold the mean depth that one leg swinging toward the camera really changes
    cfg.stage1.depth_anchor_mode = "rigid"
    return cfg


def test_mirrored_scene_has_the_truths_outline_but_not_its_depth(toward_camera):
    mesh, rig, motion, verts, ref, mirrored = toward_camera
    v_true = kin.motion_vertices(rig, motion, mesh.vertices)
    v_mir = kin.motion_vertices(rig, mirrored, mesh.vertices)
    foot = int(np.argmin(mesh.vertices[:, 2] + 10 * np.abs(mesh.vertices[:, :2] - [0.3, -0.12]).sum(1)))
    w2c = np.asarray(ref.camera.world_to_cam, np.float64)
    z_true = (v_true[-1, foot] @ w2c[:3, :3].T + w2c[:3, 3])[2]
    z_mir = (v_mir[-1, foot] @ w2c[:3, :3].T + w2c[:3, 3])[2]
    assert abs(abs(z_true) - abs(z_mir)) > 0.3  # the foot ~0.4 nearer the camera in the truth
    assert _err(mesh, rig, mirrored, verts) > 0.015


def test_stage1_flips_a_leg_swung_to_the_wrong_side(toward_camera):
    mesh, rig, motion, verts, ref, mirrored = toward_camera
    m_on, rep_on = S.fit_motion(mesh, rig, ref, _flip_cfg(True), init=mirrored)
    m_off, rep_off = S.fit_motion(mesh, rig, ref, _flip_cfg(False), init=mirrored)
    err_on, err_off = _err(mesh, rig, m_on, verts), _err(mesh, rig, m_off, verts)
    assert rep_on["flip"]["flips_kept"] > 0 and rep_on["flip"]["chains"] == ["j2", "j4", "j6", "j8"]
    assert any(r["kept"] and "j2" in r["flipped"] for r in rep_on["flip"]["runs"])
    assert rep_off["flip"]["flips_kept"] == 0 and rep_off["flip"]["runs"] == []
    assert err_on < 0.003 and err_off > 3 * err_on, (err_on, err_off)
    # the swinging foot ends where it is with the search, far from there (toward the far side) without it
    foot = int(np.argmin(mesh.vertices[:, 2] + 10 * np.abs(mesh.vertices[:, :2] - [0.3, -0.12]).sum(1)))
    off_on = np.linalg.norm(kin.motion_vertices(rig, m_on, mesh.vertices)[-1, foot] - verts[-1, foot])
    off_off = np.linalg.norm(kin.motion_vertices(rig, m_off, mesh.vertices)[-1, foot] - verts[-1, foot])
    assert off_on < 0.05 and off_off > 0.2, (off_on, off_off)


def _anchor_only_cfg() -> Config:
    """A stage 1 that only evaluates (1 step at lr 1e-9, no flips, no body init), with the depth anchor held exactly
    (no band), so the anchor modes' charges compare."""
    cfg = Config(device="cpu", seed=0)
    cfg.stage1.iterations, cfg.stage1.pre_iterations, cfg.stage1.lr = 1, 0, 1e-9
    cfg.stage1.flip.enabled = cfg.stage1.body_init.enabled = False
    cfg.stage1.depth_anchor, cfg.stage1.depth_prior = 1.0, "anchor"
    cfg.stage1.depth_anchor_free = 0.0
    return cfg


def test_trunk_depth_anchor_leaves_a_limbs_swing_out_of_the_image_plane_free(toward_camera):
    """stage1.depth_anchor_mode = "trunk": the anchor's mean depth is over the vertices no limb chain carries, so a
    leg swung toward the camera costs nothing (the mean anchor charges it), while the body moved along the viewing
    ray costs the same in both modes."""
    mesh, rig, motion, verts, ref, _ = toward_camera
    cfg = _anchor_only_cfg()
    w2c = np.asarray(ref.camera.world_to_cam, np.float64)
    moved = Motion(motion.fps, np.broadcast_to(np.eye(3, dtype=np.float32), motion.rotations.shape).copy(),
                   motion.translations.copy(), names=list(rig.names), name="moved")
    moved.translations[:, 0] += (0.2 * w2c[2, :3]).astype(np.float32)  # the rest pose moved 0.2 along the ray
    out = {}
    for mode in ("mean", "trunk"):
        cfg.stage1.depth_anchor_mode = mode
        out[mode] = []
        for m in (motion, moved):
            _, rep = S.fit_motion(mesh, rig, ref, cfg, init=m)
            out[mode].append(rep["final"]["anchor"])
        assert rep["depth_anchor_mode"] == mode
    assert out["mean"][0] > 3e-3 and out["trunk"][0] < 1e-4, out  # only the mean anchor charges the leg's swing
    assert abs(out["trunk"][1] - 0.2 / mesh.diagonal()) < 2e-3 and abs(out["mean"][1] - out["trunk"][1]) < 2e-3
    axis, _ = S.single_mirror_plane(mesh.vertices, cfg.stage1, mesh.diagonal())
    limbs = S._limbs(rig, mesh, cfg.stage1, S.articulation_of(rig, mesh, cfg.stage1, axis), axis)
    trunk = S.trunk_vertices(rig, limbs)
    assert trunk is not None and 3 <= len(trunk) < len(mesh.vertices) and S.trunk_vertices(rig, []) is None


def test_mean_and_trunk_depth_anchor_charges_a_limbs_swing_half_the_mean_anchors(toward_camera):
    """stage1.depth_anchor_mode = "mean+trunk": the mean anchor at half weight and the trunk's beside it (term
    anchor_trunk), so a leg's swing toward the camera costs half of what the mean anchor alone charges."""
    mesh, rig, motion, verts, ref, _ = toward_camera
    cfg = _anchor_only_cfg()
    finals = {}
    for mode in ("mean", "mean+trunk"):
        cfg.stage1.depth_anchor_mode = mode
        _, rep = S.fit_motion(mesh, rig, ref, cfg, init=motion)
        finals[mode] = rep["final"]
        assert ("anchor_trunk" in rep["final"]) == (mode == "mean+trunk")
    assert finals["mean+trunk"]["anchor_trunk"] < 1e-4
    assert abs(finals["mean+trunk"]["anchor"] - finals["mean"]["anchor"]) < 1e-5  # the unweighted terms
    cfg.stage1.depth_anchor_mode = "median"
    with pytest.raises(Exception, match="depth_anchor_mode"):
        S.fit_motion(mesh, rig, ref, cfg, init=motion)
