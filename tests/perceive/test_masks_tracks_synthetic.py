"""Keying/GrabCut masks and OpenCV trackers on a synthetic textured disc with known motion."""
import numpy as np
import pytest

from animamimic_addon.perceive import masks as M
from animamimic_addon.perceive import tracks as TR
from animamimic_addon.perceive.align import iou
from animamimic_addon.perceive.config import PerceiveConfig

from .synth import move_points, textured_disc


@pytest.fixture(scope="module")
def disc():
    return textured_disc(T=12, size=128, spin_deg=1.0)


def test_key_masks_match_truth(disc):
    ims, gt, _, _ = disc
    m = M.KeyMasker(PerceiveConfig())(ims, background=(1, 1, 1))
    assert m.shape == gt.shape and m.dtype == np.float32
    assert m.min() >= 0 and m.max() <= 1
    assert min(iou(m[t], gt[t]) for t in range(len(gt))) > 0.98


def test_key_masks_with_unknown_tinted_background(disc):
    ims, gt, _, _ = disc
    tinted = np.where(gt[..., None], ims, np.array([0.55, 0.75, 0.6], np.float32))
    tinted = np.clip(tinted + np.random.default_rng(1).normal(0, 0.01, tinted.shape), 0, 1).astype(np.float32)
    m = M.KeyMasker(PerceiveConfig())(tinted, background=(1, 1, 1))  # wrong hint: estimated from the border
    assert min(iou(m[t], gt[t]) for t in range(len(gt))) > 0.95


def test_grabcut_repairs_holes_in_key(disc):
    ims, gt, _, _ = disc
    img = ims[0].copy()
    # Paint a background-coloured blob inside the object: keying alone loses it.
    yy, xx = np.nonzero(gt[0])
    cy, cx = int(yy.mean()), int(xx.mean())
    img[cy - 2:cy + 3, cx - 2:cx + 3] = 1.0
    key = M.cleanup_mask(M.key_alpha(img, (1, 1, 1)) > 0.5)
    assert iou(M.grabcut_refine(img, key), gt[0]) >= iou(M.key_alpha(img, (1, 1, 1)) > 0.5, gt[0])
    assert iou(key, gt[0]) > 0.98  # pinhole filled by cleanup


def test_cleanup_drops_specks():
    b = np.zeros((64, 64), bool)
    b[10:40, 10:40] = True
    b[55, 55] = b[5, 60] = True
    out = M.cleanup_mask(b)
    assert out[20, 20] and not out[55, 55] and not out[5, 60]


def test_temporal_flow_removes_a_one_frame_dropout(disc):
    ims, gt, _, _ = disc
    m = np.stack([M.soften(g) for g in gt]).astype(np.float32)
    bad = m.copy()
    bad[5, :, :64] = 0  # half the object missing in one frame
    fixed = M.temporal_consistency(ims, bad, "flow", 1)
    assert iou(fixed[5], gt[5]) > iou(bad[5], gt[5]) + 0.2


@pytest.mark.parametrize("method", ["lk", "flow"])
def test_tracks_follow_rigid_motion(disc, method):
    ims, gt, motion, c0 = disc
    cfg = PerceiveConfig()
    px = TR.sample_query_pixels(gt[0], 80, ims[0])
    assert len(px) >= 60
    p0 = px[:, ::-1] + 0.5
    truth = move_points(p0, motion, c0)
    tr, vis = TR.track_points(ims, p0, gt.astype(np.float32), cfg, method)
    assert tr.shape == truth.shape and vis.shape == truth.shape[:2]
    assert np.isfinite(tr).all() and ((vis >= 0) & (vis <= 1)).all()
    err = np.linalg.norm(tr - truth, axis=-1)
    v = vis > 0
    assert v[-1].mean() > 0.8
    assert np.median(err[v]) < 0.6
    assert np.median(err[-1][v[-1]]) < 1.0


def test_points_outside_mask_are_lost():
    ims, gt, motion, c0 = textured_disc(T=6, size=96, radius=22, shift=(3.0, 0.0), spin_deg=0.0)
    p0 = TR.sample_query_pixels(gt[0], 40, ims[0])[:, ::-1] + 0.5
    masks = gt.astype(np.float32)
    masks[3:, :, :] = 0  # the object "disappears" from frame 3 on
    tr, vis = TR.track_points(ims, p0, masks, PerceiveConfig(), "lk")
    assert (vis[3:] == 0).all() and (vis[1:3] > 0).mean() > 0.9
    assert np.isfinite(tr).all()


def test_reacquire_after_occlusion():
    ims, gt, motion, c0 = textured_disc(T=10, size=96, radius=24, shift=(1.5, 0.5), spin_deg=0.0, seed=3)
    p0 = TR.sample_query_pixels(gt[0], 50, ims[0])[:, ::-1] + 0.5
    truth = move_points(p0, motion, c0)
    occ = ims.copy()
    occ[4, :, :] = ims[4].mean((0, 1))  # frame 4 is garbage: everything is lost there
    cfg = PerceiveConfig()
    tr, vis = TR.track_points(occ, p0, None, cfg, "lk")
    assert (vis[4] > 0).mean() < 0.2
    assert (vis[6:] > 0).mean() > 0.8  # re-acquired from frame-0 appearance
    err = np.linalg.norm(tr - truth, axis=-1)
    assert np.median(err[6:][vis[6:] > 0]) < 0.5
    cfg.track_reacquire = False
    _, vis2 = TR.track_points(occ, p0, None, cfg, "lk")
    assert (vis2[5:] > 0).mean() < 0.2  # lost points stay lost


def test_sampling_spreads_points():
    valid = np.zeros((100, 100), bool)
    valid[20:80, 10:90] = True
    px = TR.sample_query_pixels(valid, 100, None, seed=0)
    assert 80 <= len(px) <= 100
    assert valid[px[:, 0], px[:, 1]].all()
    # Spread: every quadrant of the region gets a fair share.
    q = (px[:, 0] >= 50).astype(int) * 2 + (px[:, 1] >= 50)
    assert np.bincount(q, minlength=4).min() >= 15


@pytest.mark.parametrize("textured", [False, True])
def test_thin_parts_keep_points_along_their_middle(textured):
    valid = np.zeros((120, 160), bool)
    valid[20:70, 20:140] = True  # body
    valid[70:115, 40:45] = True  # legs 5 px wide, thinner than twice the 4 px border margin
    valid[70:115, 110:114] = True
    image = np.random.default_rng(0).random((120, 160, 3)).astype(np.float32) if textured else None
    px = TR.sample_query_pixels(valid, 150, image, seed=0)
    body = px[:, 0] < 70
    d = TR.cv2.distanceTransform(valid.astype(np.uint8), TR.cv2.DIST_L2, 3)[px[:, 0], px[:, 1]]
    assert d[body].min() > 3  # the body keeps (about) the full margin
    for lo, hi in ((40, 45), (110, 114)):
        leg = ~body & (px[:, 1] >= lo) & (px[:, 1] < hi)
        assert leg.sum() >= 3 and (d[leg] > 1).all()  # off the leg's edges
    assert valid[px[:, 0], px[:, 1]].all()


def test_patch_error_finds_the_matching_patch(disc):
    ims, gt, motion, c0 = disc
    g0 = M.to_gray_u8(ims[0])
    px = TR.sample_query_pixels(gt[0], 40, ims[0])
    p0 = px[:, ::-1] + 0.5
    assert np.allclose(TR.patch_error(g0, p0, g0, p0, 15), 0)
    off = TR.patch_error(g0, p0, g0, p0 + np.array([3.0, 0.0]), 15)
    half = TR.patch_error(g0, p0, g0, p0 + np.array([1.0, 0.0]), 15)
    assert (off > 0).mean() > 0.9 and np.median(off) > np.median(half)


@pytest.mark.parametrize("check", [False, True])
def test_anchor_check_keeps_rigid_tracks(disc, check):
    ims, gt, motion, c0 = disc
    cfg = PerceiveConfig(track_anchor_check=check)
    p0 = TR.sample_query_pixels(gt[0], 80, ims[0])[:, ::-1] + 0.5
    tr, vis = TR.track_points(ims, p0, gt.astype(np.float32), cfg, "flow")
    err = np.linalg.norm(tr - move_points(p0, motion, c0), axis=-1)
    assert np.median(err[vis > 0]) < 0.6


def test_point_sampling_handles_more_rows_than_remap_allows():
    rng = np.random.default_rng(0)
    img = rng.random((32, 32)).astype(np.float32)
    pts = rng.random((40000, 2)) * 30 + 1
    flow = np.stack([img, 2 * img], -1)
    f = TR._sample_flow(flow, pts)
    assert f.shape == (40000, 2) and np.allclose(f[:, 1], 2 * f[:, 0], atol=1e-5)
    e = TR.patch_error(img, pts[:3000], img, pts[:3000], 15)
    assert e.shape == (3000,) and np.allclose(e, 0)
