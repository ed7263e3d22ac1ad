"""Gait prior (fit/gait.py): the period of periodic tracks, mirror pairs of limb chains, the mirrored half-period term,
its switching off, and stage 1 recovering a quadruped's unseen far legs from their near twins."""
import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.config import Config
from animamimic_addon.fit import flip as F
from animamimic_addon.fit import gait as G
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn

FAR = [4, 5, 8, 9]  # the far (y > 0) legs' hip and knee, seen from -Y


def _periodic_tracks(T=40, N=30, period=9.5, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None]
    phase, amp = rng.uniform(0, 2 * np.pi, N), rng.uniform(2, 6, N)
    x = amp * np.sin(2 * np.pi * t / period + phase) + 1.5 * t  # the body travels too
    y = 0.5 * amp * np.cos(2 * np.pi * t / period + phase)
    tracks = np.stack([x, y], -1) + 100 + rng.normal(0, 0.05, (T, N, 2))
    vis = (rng.uniform(size=(T, N)) > 0.2).astype(np.float32)
    return tracks.astype(np.float32), vis


def test_period_of_periodic_tracks():
    for period in (6.0, 9.5, 14.0):
        tracks, vis = _periodic_tracks(period=period)
        P, corr, note = G.gait_period(tracks, vis, 0.3, 1.5)
        assert P is not None and abs(P - period) < 0.35 and corr > 0.5, (period, P, note)
    # fewer than min_periods periods in the clip: off
    tracks, vis = _periodic_tracks(T=40, period=30.0)
    P, _, note = G.gait_period(tracks, vis, 0.3, 1.5)
    assert P is None and note


def test_no_period_for_a_jump_or_noise():
    rng = np.random.default_rng(1)
    T, N = 30, 40
    jump = np.zeros((T, N, 2), np.float32)
    jump[..., 1] = -40 * np.exp(-((np.arange(T) - 15) / 4.0) ** 2)[:, None] * rng.uniform(0.5, 1.5, N)
    noise = np.cumsum(rng.normal(0, 1, (T, N, 2)), 0).astype(np.float32)
    for tracks in (jump, noise):
        P, _, note = G.gait_period(tracks, np.ones((T, N), np.float32), 0.3, 1.5)
        assert P is None and note, note
    assert G.gait_period(None, None, 0.3, 1.5)[0] is None


def test_pairs_of_the_quadruped_are_left_and_right_legs(quadruped):
    mesh, rig, axis, chains = quadruped
    centre, diag = mesh.vertices.mean(0), mesh.diagonal()
    pairs = G.chain_pairs(chains, rig.heads, axis, centre, diag, 0.05)
    assert sorted((chains[p.a].root, chains[p.b].root) for p in pairs) == [(2, 4), (6, 8)]
    assert all(p.mismatch < 1e-6 and p.ordered for p in pairs)
    assert [p.twin_a.tolist() for p in pairs] == [[4, 5], [8, 9]]
    assert [p.twin_b.tolist() for p in pairs] == [[2, 3], [6, 7]]
    # a far front leg moved out of mirror position (0.2 x the diagonal back) pairs with nothing
    heads = rig.heads.copy()
    heads[[4, 5], 0] -= 0.2 * diag
    pairs = G.chain_pairs(chains, heads, axis, centre, diag, 0.05)
    assert sorted((chains[p.a].root, chains[p.b].root) for p in pairs) == [(6, 8)]
    # a chain one joint longer (its knee doubled) still pairs, each joint with its nearest mirrored one
    longer = [F.LimbChain(c.root, np.append(c.joints, c.joints[-1]) if c.root == 4 else c.joints, c.kind)
              for c in chains]
    pairs = G.chain_pairs(longer, rig.heads, axis, centre, diag, 0.05)
    front = [p for p in pairs if longer[p.a].root == 2][0]
    assert not front.ordered and front.twin_a.tolist() == [4, 5] and front.twin_b.tolist() == [2, 3, 3]
    assert G.chain_pairs(chains, rig.heads, None, centre, diag, 0.05) == []


def test_mirror_map_gives_the_mirrored_pose_in_rotated_rest_frames(quadruped):
    """With every joint's rest frame turned at random, a far leg posed by M R M^T of its near twin's rotations lies
    on the near leg's posed vertices reflected across the mirror plane."""
    mesh, rig, axis, chains = quadruped
    pairs = G.chain_pairs(chains, rig.heads, axis, mesh.vertices.mean(0), mesh.diagonal(), 0.05)
    rng = np.random.default_rng(0)
    Q = kin.axis_angle_to_matrix(torch.as_tensor(rng.normal(0, 1.0, (rig.n_joints, 3)))).numpy()
    rig.rest[:, :3, :3] = Q
    ja, jb, M, H = G.build_links(rig, chains, pairs, np.ones((len(chains), 1)), axis, "cpu", torch.float64)
    assert ja.tolist() == [2, 3, 4, 5, 6, 7, 8, 9] and jb.tolist() == [4, 5, 2, 3, 8, 9, 6, 7] and H.shape == (1, 8)
    link = (ja[2:4], jb[2:4], M[2:4], H[:, 2:4])  # the far front leg (a) from the near one (b)
    R = np.broadcast_to(np.eye(3), (1, rig.n_joints, 3, 3)).copy()
    R[0, [2, 3]] = kin.axis_angle_to_matrix(torch.as_tensor(rng.normal(0, 0.6, (2, 3)))).numpy()
    R[0, [4, 5]] = (link[2] @ torch.as_tensor(R[0, [2, 3]]) @ link[2].transpose(-1, -2)).numpy()
    motion = syn.Motion(24.0, R.astype(np.float32), np.zeros((1, rig.n_joints, 3), np.float32),
                        names=list(rig.names))
    v = kin.motion_vertices(rig, motion, mesh.vertices)[0].astype(np.float64)
    owner = rig.dense_weights(mesh.n_vertices).argmax(1)
    near, far = v[np.isin(owner, [2, 3])], v[np.isin(owner, [4, 5])]
    c = mesh.vertices.mean(0)
    mirrored = near - 2 * ((near - c) @ axis)[:, None] * axis
    gap = np.linalg.norm(mirrored[:, None] - far[None], axis=-1).min(1).max()
    assert gap < 1e-4 * mesh.diagonal(), gap
    assert float(G.gait_energy(torch.as_tensor(R), link, 0.0)) < 1e-10


@pytest.fixture(scope="module")
def walk():
    return syn.quadruped_walk_scene(n_frames=24, period=12.0, size=48)


def test_term_is_zero_for_a_mirrored_half_period_shifted_walk(walk, quadruped):
    mesh, rig, motion, verts, ref = walk
    _, _, axis, chains = quadruped
    cfg = Config().stage1.gait
    prior, note = G.gait_prior(rig, mesh, ref, chains, axis, cfg, mesh.diagonal(), "cpu")
    assert prior is not None and note["enabled"], note
    assert note["pairs"] == [["j2", "j4"], ["j6", "j8"]] and abs(note["period"] - 12.0) < 0.2
    R = torch.as_tensor(motion.rotations)
    assert float(prior(None, R, None)) < 1e-6
    # a leg out of step: positive, and its gradient reaches the rotations
    for j, shift in ((4, 3), (8, 6)):
        R2 = R.clone().requires_grad_(True)
        bad = R2.detach().clone()
        bad[:, j] = R[(np.arange(24) + shift) % 24, j]
        e = prior(None, R2 + (bad - R2.detach()), None)
        e.backward()
        assert float(e.detach()) > 1e-3 and float(R2.grad.abs().sum()) > 0


def test_a_seen_twin_is_held_and_only_the_hidden_limb_is_pulled(walk, quadruped):
    mesh, rig, motion, verts, ref = walk
    _, _, axis, chains = quadruped
    pairs = G.chain_pairs(chains, rig.heads, axis, mesh.vertices.mean(0), mesh.diagonal(), 0.05)
    hidden = np.array([[0.0] * 24 if c.root in (2, 6) else [1.0] * 24 for c in chains])  # the far legs unseen
    links = G.build_links(rig, chains, pairs, hidden, axis, "cpu")
    R = torch.as_tensor(motion.rotations).clone()
    R[:, 4] = R[:, 2]  # the far front leg in step with its twin: wrong
    for hold, near_moves in ((True, False), (False, True)):
        Rg = R.clone().requires_grad_(True)
        e = G.gait_energy(Rg, links, 6.0, hold)
        e.backward()
        g = Rg.grad.abs().sum((-1, -2))
        assert float(e.detach()) > 1e-3 and float(g[:, 4].sum()) > 0
        assert (float(g[:, 2].sum()) > 0) == near_moves


def test_hiddenness_follows_the_tracks_seen(walk, quadruped):
    mesh, rig, motion, verts, ref = walk
    _, _, axis, chains = quadruped
    owner = G.track_joints(rig, mesh.faces, mesh.n_vertices, ref.track_face)
    vis = ref.track_vis.copy()
    vis[:, np.isin(owner, FAR)] = 0.0
    h = G.chain_hiddenness(chains, owner, vis)
    roots = [c.root for c in chains]
    assert np.allclose(h[roots.index(4)], 1.0) and np.allclose(h[roots.index(8)], 1.0)
    assert h[roots.index(2)].mean() < 0.3 and h[roots.index(6)].mean() < 0.3
    assert ((h >= 0) & (h <= 1)).all()


def test_off_with_a_note_where_it_does_not_apply(walk, quadruped):
    mesh, rig, motion, verts, ref = walk
    _, _, axis, chains = quadruped
    cfg = Config().stage1.gait
    # a single swing of one leg (no period)
    m2, r2, _, _, ref2 = syn.limb_toward_camera_scene(n_frames=24, size=32, render=False)
    prior, note = G.gait_prior(r2, m2, ref2, chains, axis, cfg, m2.diagonal(), "cpu")
    assert prior is None and not note["enabled"] and note["period"] is None and "off" in note["note"], note
    assert note["pairs"] == [["j2", "j4"], ["j6", "j8"]]
    # no limbs (a cylinder): off, and stage 1 reports why
    mesh_c, rig_c, _, _, ref_c = syn.cylinder_scene(8, 3, 32, n_tracks=50, render=False)
    cfg1 = Config(device="cpu", seed=0)
    cfg1.stage1.iterations = 2
    cfg1.stage1.weights.rgb = cfg1.stage1.weights.mask = 0.0
    _, rep = S.fit_motion(mesh_c, rig_c, ref_c, cfg1)
    assert not rep["gait"]["enabled"] and rep["gait"]["note"].startswith("off")
    assert "gait" not in [n for n, _ in rep["objective"]]
    cfg.enabled = False
    assert G.gait_prior(rig, mesh, ref, chains, axis, cfg, mesh.diagonal(), "cpu")[1]["note"].startswith("off (")


def _walk_cfg(on: bool):
    cfg = Config(device="cpu", seed=0)
    cfg.stage1.iterations = 100
    w = cfg.stage1.weights
    w.rgb, w.mask = 0.0, 0.0  # tracks only: no rendering in the fit
    cfg.stage1.gait.enabled = on
    return cfg


def test_stage1_recovers_the_far_legs_from_their_twins(walk):
    """Seen from the side, the far legs' tracks are lost (hidden behind the near legs and the body, or poorly
    tracked): without the term they stay near rest, with it they follow their near twins half a period later."""
    mesh, rig, motion, verts, ref = walk
    owner = G.track_joints(rig, mesh.faces, mesh.n_vertices, ref.track_face)
    ref = syn.Reference(ref.frames, ref.camera, ref.masks, ref.track_face, ref.track_bary, ref.tracks,
                        np.where(np.isin(owner, FAR)[None], 0.0, ref.track_vis).astype(np.float32))
    far = np.isin(rig.dense_weights(mesh.n_vertices).argmax(1), FAR)
    errs, reps = {}, {}
    for on in (True, False):
        m, reps[on] = S.fit_motion(mesh, rig, ref, _walk_cfg(on))
        v = kin.motion_vertices(rig, m, mesh.vertices)
        e = np.linalg.norm(v - verts, axis=-1) / mesh.diagonal()
        errs[on] = (float(e[:, far].mean()), float(e[:, ~far].mean()))
    w = Config().stage1.gait.weight
    assert reps[True]["gait"]["enabled"] and ("gait", w) in [tuple(x) for x in reps[True]["objective"]]
    assert not reps[False]["gait"]["enabled"]
    (far_on, near_on), (far_off, near_off) = errs[True], errs[False]
    assert far_on < 0.015 and far_on < 0.3 * far_off, errs
    assert near_on < 0.01 and near_off < 0.01, errs
