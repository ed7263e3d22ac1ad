"""Twins' abduction term (fit/abduction.py): the abduction angle of a limb, the term's indifference to the phase of
the twins' forward and back swing and to the trunk's pose, the one-way pull of a blind limb toward its seen twin, the
blindness from tracks and masks, its switching off, and stage 1 recovering a hidden limb's sideways lift from its
seen twin."""
import numpy as np
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.fit import abduction as A
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.fit.params import RigModel

NEAR_FRONT, FAR_FRONT = 2, 4  # hips of the quadruped's front legs: y < 0 (near the camera at -Y) and y > 0


def _prior(mesh, rig, axis, chains, ref=None, **kw):
    cfg = Config().stage1.abduction
    cfg.enabled = True
    for k, v in kw.items():
        setattr(cfg, k, v)
    ref = ref if ref is not None else _lift_scene()[4]
    return A.abduction_prior(rig, mesh, ref, RigModel(rig, mesh.vertices), chains, axis, cfg, mesh.diagonal(), "cpu")


def _pose(rig, T, hips: dict, root=None):
    """(T, J, 3, 3) rotations: hip joint -> (lift, swing) (T,) radians each, the leg lifted about the forward axis X
    by ``lift`` then swung about the left-right axis Y by ``swing``; ``root`` (3,) the root's axis-angle."""
    R = torch.eye(3, dtype=torch.float64).expand(T, rig.n_joints, 3, 3).clone()
    for j, (lift, swing) in hips.items():
        z = np.zeros(T)
        Rx = kin.axis_angle_to_matrix(torch.as_tensor(np.stack([lift, z, z], 1)))
        Ry = kin.axis_angle_to_matrix(torch.as_tensor(np.stack([z, swing, z], 1)))
        R[:, j] = Ry @ Rx
    if root is not None:
        R[:, 0] = kin.axis_angle_to_matrix(torch.as_tensor(root, dtype=torch.float64)).expand(T, 3, 3)
    return R


def _energy(prior, rig, mesh, R, pull=None):
    """(the prior in float64 with ``pull`` (T, 2P) in place of its own, 1 everywhere by default; its energy for
    rotations R; the chains' abduction)."""
    model = RigModel(rig, mesh.vertices, dtype=torch.float64)
    mats = model.skinning(R, torch.zeros(R.shape[0], rig.n_joints, 3, dtype=torch.float64))
    f = lambda x: x.to(torch.float64)  # noqa: E731
    pull = torch.ones(R.shape[0], len(prior.pairs), dtype=torch.float64) if pull is None else pull
    p = A.AbductionPrior(prior.weight, prior.roots, prior.trunks, f(prior.rest_heads), f(prior.members),
                         f(prior.outward), f(prior.rest), prior.pairs, pull)
    return p, float(p(model, R, mats).detach()), p.abduction(model, mats).detach()


def test_abduction_is_the_angle_out_of_the_sagittal_plane_and_phase_free(quadruped):
    mesh, rig, axis, chains = quadruped
    prior, note = _prior(mesh, rig, axis, chains)
    assert prior is not None and note["enabled"] and note["pairs"] == [["j2", "j4"], ["j6", "j8"]], note
    T = 6
    lift = np.radians(np.linspace(0, 20, T))
    swing = np.radians(np.linspace(-30, 30, T))
    # both front legs lifted outward alike (about the forward axis X: the near leg by -, the far by +) while they
    # swing forward and back in antiphase (about the left-right axis Y), the body rolled and turned: no energy
    hips = {NEAR_FRONT: (-lift, swing), FAR_FRONT: (lift, -swing)}
    p, e, ab = _energy(prior, rig, mesh, _pose(rig, T, hips, root=[0.3, 0.0, 0.8]))
    assert e < 1e-10, e
    roots = p.roots.tolist()
    near = ab[:, roots.index(NEAR_FRONT)] - p.rest[roots.index(NEAR_FRONT)]
    assert np.allclose(near.numpy(), lift, atol=1e-3)  # the angle itself, outward positive
    # the far leg alone lifted: the mean squared gap over the two pairs both ways and the frames
    hips[NEAR_FRONT] = (0 * lift, swing)
    R = _pose(rig, T, hips)
    _, e, _ = _energy(prior, rig, mesh, R)
    assert abs(e - float(np.mean(lift ** 2)) / 2) < 1e-3 * float(np.mean(lift ** 2)), e
    # one way: only the pulled (blind) limb of each ordered pair gets a gradient
    order = prior.pairs.tolist()
    roots = prior.roots.tolist()
    far_pulled = [k for k, (a, b) in enumerate(order) if roots[a] == FAR_FRONT]
    pull = torch.zeros(T, len(order), dtype=torch.float64)
    pull[:, far_pulled] = 1.0
    Rg = R.clone().requires_grad_(True)
    p, _, _ = _energy(prior, rig, mesh, Rg, pull)
    model = RigModel(rig, mesh.vertices, dtype=torch.float64)
    p(model, Rg, model.skinning(Rg, torch.zeros(T, rig.n_joints, 3, dtype=torch.float64))).backward()
    g = Rg.grad.abs().sum((0, 2, 3))
    assert float(g[FAR_FRONT]) > 0 and float(g[NEAR_FRONT]) == 0.0


def test_blindness_from_tracks_deep_in_the_mask_or_unseen(quadruped):
    mesh, rig, motion, verts, ref, lift = _lift_scene()
    _, _, axis, chains = quadruped
    roots = [c.root for c in chains]
    b = A.mask_blindness(rig, mesh, ref, chains, 0.03)
    assert b.shape == (ref.masks.shape[0], len(chains)) and ((b >= 0) & (b <= 1)).all()
    assert np.allclose(b[:, roots.index(FAR_FRONT)], 1.0)  # its tracks unseen
    assert b[:, roots.index(NEAR_FRONT)].mean() < 0.75  # seen, its lower part along the outline
    # every point deep inside: a mask grown to cover the whole image
    full = syn.Reference(ref.frames, ref.camera, np.ones_like(ref.masks), ref.track_face, ref.track_bary, ref.tracks,
                         ref.track_vis)
    assert A.mask_blindness(rig, mesh, full, chains, 0.03)[:, roots.index(NEAR_FRONT)].min() > 0.9
    prior, note = _prior(mesh, rig, axis, chains, ref)
    k = [i for i, (a, c) in enumerate(prior.pairs.tolist()) if roots_of(prior, a) == FAR_FRONT]
    assert float(prior.pull[:, k].mean()) > 0.25 and note["blind"]["j4"] == 1.0, note


def roots_of(prior, slot):
    return prior.roots.tolist()[slot]


def test_off_with_a_note_where_it_does_not_apply(quadruped):
    mesh, rig, axis, chains = quadruped
    assert _prior(mesh, rig, None, chains)[1]["note"] == "off: the mesh has no single mirror plane"
    assert _prior(mesh, rig, axis, chains, weight=0.0)[0] is None
    lateral = [type(c)(c.root, c.joints, "lateral") for c in chains]  # side chains of a body without legs
    prior, note = _prior(mesh, rig, axis, lateral)
    assert prior is None and note["note"].startswith("off: the rig has no legs"), note
    cfg = Config().stage1.abduction
    cfg.enabled = False
    ref = _lift_scene()[4]
    prior, note = A.abduction_prior(rig, mesh, ref, RigModel(rig, mesh.vertices), chains, axis, cfg, 1.0, "cpu")
    assert prior is None and note["note"].startswith("off (")
    notracks = syn.Reference(ref.frames, ref.camera, ref.masks, ref.track_face[:0], ref.track_bary[:0],
                             ref.tracks[:, :0], ref.track_vis[:, :0])
    prior, note = _prior(mesh, rig, axis, chains, notracks)
    assert prior is None and note["note"].startswith("off: no tracks"), note
    # a mirror twin moved out of place: no pairs
    rig2 = syn.quadruped_mesh_rig()[1]
    rig2.rest[[4, 5, 8, 9], 0, 3] += 0.3
    prior, note = _prior(mesh, rig2, axis, chains)
    assert prior is None and note["note"].startswith("off: no mirror pairs"), note


def _lift_scene(T=12, size=96):
    """Both front legs lifted outward alike (up to 14 degrees) while swinging in antiphase, seen from the front
    quarter on the near side (masks rendered); the far front leg's tracks are lost (vis 0), as a limb hidden."""
    mesh, rig = syn.quadruped_mesh_rig()
    ease = 0.5 - 0.5 * np.cos(np.pi * np.linspace(0, 1, T))
    lift, swing = np.radians(14.0) * ease, np.radians(25.0) * ease
    hips = {NEAR_FRONT: (-lift, swing), FAR_FRONT: (lift, -swing)}
    R = _pose(rig, T, hips).numpy().astype(np.float32)
    motion = syn.Motion(24.0, R, np.zeros((T, rig.n_joints, 3), np.float32), names=list(rig.names))
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = syn.look_at((3.0, -1.0, 1.4), (0.0, 0.0, 0.45), size, size, fov_deg=35.0)
    ref = syn.reference_from_vertices(mesh, verts, cam, 300, motion.fps, True, None, 0)
    owner = rig.face_joints(mesh.faces, mesh.n_vertices)[ref.track_face]
    vis = np.where(np.isin(owner, [FAR_FRONT, FAR_FRONT + 1])[None], 0.0, ref.track_vis).astype(np.float32)
    ref = syn.Reference(ref.frames, ref.camera, ref.masks, ref.track_face, ref.track_bary, ref.tracks, vis)
    return mesh, rig, motion, verts, ref, lift


def test_stage1_lifts_a_hidden_limb_as_its_seen_twin(quadruped):
    """Without the term the far front leg, unseen, keeps its rest abduction; with it, it lifts outward as its twin
    does (its forward and back swing is not pulled toward the twin's: the near leg's swing stays fitted)."""
    mesh, rig, motion, verts, ref, lift = _lift_scene()
    _, _, axis, chains = quadruped
    prior, _ = _prior(mesh, rig, axis, chains)
    near = np.isin(rig.dense_weights(mesh.n_vertices).argmax(1), [NEAR_FRONT, NEAR_FRONT + 1])
    out, near_err = {}, {}
    for on in (False, True):
        cfg = Config(device="cpu", seed=0)
        cfg.stage1.iterations = 80
        cfg.stage1.weights.rgb = cfg.stage1.weights.mask = 0.0  # tracks only: no rendering in the fit
        cfg.stage1.abduction.enabled = on
        fit, rep = S.fit_motion(mesh, rig, ref, cfg)
        assert rep["abduction"]["enabled"] == on and ("abduction" in [n for n, _ in rep["objective"]]) == on
        p, _, ab = _energy(prior, rig, mesh, torch.as_tensor(fit.rotations, dtype=torch.float64))
        k = p.roots.tolist().index(FAR_FRONT)
        out[on] = float(np.abs((ab[:, k] - p.rest[k]).numpy() - lift).max())
        v = kin.motion_vertices(rig, fit, mesh.vertices)
        near_err[on] = float(np.linalg.norm(v[:, near] - verts[:, near], axis=-1).mean() / mesh.diagonal())
    print(np.degrees([out[False], out[True]]), near_err)
    assert out[False] > np.radians(9.0) and out[True] < np.radians(4.0), np.degrees([out[False], out[True]])
    assert near_err[True] < 1.5 * near_err[False] + 0.005, near_err
