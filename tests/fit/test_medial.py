"""The medial-axis limb term (fit/medial.py, ``stage1.medial``)."""
import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.fit import medial as MD
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.fit.gait import track_joints
from animamimic_addon.fit.losses import VertexLoss

FRONT = [2, 3, 4, 5]  # the near (y < 0) and far front legs' hip and knee
NEAR = [2, 3]


def test_skeleton_of_a_bar_is_its_middle_line_with_its_half_width():
    m = np.zeros((1, 20, 40), np.float32)
    m[0, 6:13, 5:35] = 1.0  # 7 px tall: its middle row is y = 9
    near, half, widths = MD.skeleton_maps(m)
    assert near[0, 0, 20].tolist() == [20, 9] and near[0, 19, 20].tolist() == [20, 9]
    assert abs(float(half[0, 0, 20]) - 4.0) < 0.6 and len(widths) > 10
    assert (MD.skeleton_maps(np.zeros((1, 8, 8), np.float32))[0] == -1).all()


@pytest.fixture(scope="module")
def swing():
    """The quadruped seen from its side, both front legs swinging forward together (the far one behind the near one)
    to 35 degrees at the hip, the rest still; the front legs' tracks are lost (a real tracker on thin fast legs)."""
    mesh, rig = syn.quadruped_mesh_rig()
    T = 8
    ease = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0.0, 1.0, T))
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (T, rig.n_joints, 3, 3)).copy()
    aa = np.zeros((T, 3), np.float32)
    aa[:, 1] = np.radians(35.0) * ease
    R[:, 2] = R[:, 4] = kin.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    motion = syn.Motion(24.0, R, np.zeros((T, rig.n_joints, 3), np.float32), names=list(rig.names))
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), 80, 80, 0.0, 5.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 300, 24.0, True, None, 0)
    owner = track_joints(rig, mesh.faces, mesh.n_vertices, ref.track_face)
    lost = np.isin(owner, FRONT)  # the tracker lost the fast front legs: their points stuck where they started
    tracks = np.where(lost[None, :, None], ref.tracks[:1], ref.tracks).astype(np.float32)
    vis = np.where(lost[None], ref.track_vis[:1], ref.track_vis).astype(np.float32)
    ref = syn.Reference(ref.frames, ref.camera, ref.masks, ref.track_face, ref.track_bary, tracks, vis)
    return mesh, rig, motion, verts, ref


def _cfg(on: bool):
    cfg = Config(device="cpu", seed=0)
    cfg.stage1.iterations = 60
    cfg.stage1.gait.enabled = False
    cfg.stage1.medial.enabled = on
    return cfg


def test_stage1_puts_an_untracked_leg_back_on_the_mask(swing):
    """Without tracks the near front leg stays near rest, its foot several pixels (beyond the soft silhouette's
    reach) off the mask's leg; the medial term pulls the leg's bones onto the mask's skeleton."""
    mesh, rig, motion, verts, ref = swing
    near = np.isin(rig.dense_weights(mesh.n_vertices).argmax(1), NEAR)
    errs, reps = {}, {}
    for on in (True, False):
        m, reps[on] = S.fit_motion(mesh, rig, ref, _cfg(on))
        v = kin.motion_vertices(rig, m, mesh.vertices)
        errs[on] = float((np.linalg.norm(v - verts, axis=-1)[-3:, near] / mesh.diagonal()).mean())
    assert reps[True]["medial"]["enabled"] and ("medial", 1.0) in [tuple(x) for x in reps[True]["objective"]]
    assert 0 < reps[True]["medial"]["final"]["counted"] <= reps[True]["medial"]["final"]["visible"] <= 1
    assert not reps[False]["medial"]["enabled"]
    assert errs[True] < 0.5 * errs[False], errs


def test_off_with_a_note_where_it_does_not_apply(swing):
    mesh, rig, motion, verts, ref = swing
    cfg = _cfg(True)
    loss_fn = VertexLoss(mesh, ref, ref.camera, cfg, device="cpu")
    axis, _ = S.single_mirror_plane(mesh.vertices, cfg.stage1, mesh.diagonal())
    art = S.articulation_of(rig, mesh, cfg.stage1, axis)
    limbs = S._limbs(rig, mesh, cfg.stage1, art, axis)
    prior, note = MD.medial_prior(rig, mesh, loss_fn, art, limbs, cfg.stage1.medial, "cpu")
    assert prior is not None and note["chains"] == 4, note
    assert MD.medial_prior(rig, mesh, loss_fn, art, [], cfg.stage1.medial, "cpu")[1]["note"].startswith("off: the rig")
    fat = Config().stage1.medial
    fat.enabled, fat.thin = True, 0.1  # no mask part is that thin
    assert "no thin parts" in MD.medial_prior(rig, mesh, loss_fn, art, limbs, fat, "cpu")[1]["note"]
    fat.enabled = False
    assert MD.medial_prior(rig, mesh, loss_fn, art, limbs, fat, "cpu")[1]["note"].startswith("off (")
