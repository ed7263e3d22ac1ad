"""process() on frames rendered from a shared asset's clip, against the known truth."""
import time

import numpy as np
import pytest

from animamimic_addon.errors import InputError, MissingWeights
from animamimic_addon.perceive import evaluate as E
from animamimic_addon.perceive import reference as R
from animamimic_addon.perceive.config import PerceiveConfig
from animamimic_addon.records import Frames


@pytest.fixture(scope="module")
def processed(fox_gt, tmp_path_factory):
    cache = tmp_path_factory.mktemp("perceive-cache")
    t0 = time.perf_counter()
    ref = R.process(fox_gt.frames(), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=300), str(cache),
                    background=fox_gt.background)
    return ref, time.perf_counter() - t0, cache


def test_masks_match_true_silhouettes(fox_gt, processed):
    ref, _, _ = processed
    assert ref.masks.shape == fox_gt.alpha.shape and ref.masks.dtype == np.float32
    assert 0.0 <= ref.masks.min() and ref.masks.max() <= 1.0
    ious = E.mask_ious(ref.masks, fox_gt.alpha)
    assert ious.min() > 0.9, ious


def test_tracks_follow_true_surface_points(fox_gt, processed):
    ref, _, _ = processed
    N = len(ref.track_face)
    assert N >= 250 and ref.track_bary.shape == (N, 3) and ref.tracks.shape == (20, N, 2)
    assert np.allclose(ref.track_bary.sum(1), 1, atol=1e-4) and (ref.track_bary >= -1e-5).all()
    assert np.isfinite(ref.tracks).all() and ((ref.track_vis >= 0) & (ref.track_vis <= 1)).all()
    xy, tv = E.true_tracks(fox_gt, ref.track_face, ref.track_bary)
    assert np.abs(ref.tracks[0] - xy[0]).max() < 1e-3  # frame 0: exact projections of the surface points
    assert tv[0].mean() > 0.97  # sampled on the visible surface
    m = E.track_metrics(ref.tracks, ref.track_vis, xy, tv)
    assert m["err_median_px"] < 1.5, m
    assert m["delta_avg"] > 0.7, m
    assert m["survival_mean"] > 0.9, m


def test_lucas_kanade_option(fox_gt, processed):
    ref, _, _ = processed
    from animamimic_addon.perceive.tracks import track_points

    tr, vis = track_points(ref.frames.images, ref.tracks[0].astype(np.float64), ref.masks,
                           PerceiveConfig(tracks="lk"), "lk")
    xy, tv = E.true_tracks(fox_gt, ref.track_face, ref.track_bary)
    m = E.track_metrics(tr, vis, xy, tv)
    assert m["err_median_px"] < 2.0 and m["survival_mean"] > 0.8, m


def test_cache_hit_is_identical_and_fast(fox_gt, processed):
    ref, first_s, cache = processed
    files = list(cache.glob("perceive-*.npz"))
    assert len(files) == 1 and not list(cache.glob("*.tmp"))
    t0 = time.perf_counter()
    again = R.process(fox_gt.frames(), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=300), str(cache),
                      background=fox_gt.background)
    hit_s = time.perf_counter() - t0
    for name in ("masks", "tracks", "track_vis", "track_face", "track_bary"):
        assert np.array_equal(getattr(ref, name), getattr(again, name)), name
    assert again.warnings == ref.warnings
    assert again.camera.to_dict() == ref.camera.to_dict()
    assert np.array_equal(again.frames.images, ref.frames.images)
    assert files[0].stat().st_size < 0.5 * ref.masks.nbytes  # compressed, frames not stored
    assert hit_s < 0.5 * first_s
    # Any setting change is a different entry.
    R.process(fox_gt.frames(), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=100), str(cache),
              background=fox_gt.background)
    assert len(list(cache.glob("perceive-*.npz"))) == 2


def test_degraded_frames_still_give_usable_masks(fox_gt):
    imgs = E.degrade(fox_gt.images[:6], fox_gt.alpha[:6])
    ref = R.process(Frames(imgs, 24.0), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=100), None)
    assert E.mask_ious(ref.masks, fox_gt.alpha[:6]).min() > 0.75
    # A contact shadow in the mask is not taken for a moved object: tracks start on the projections.
    assert not any("misaligned" in w for w in ref.warnings)
    xy, tv = E.true_tracks(fox_gt, ref.track_face, ref.track_bary)
    assert np.abs(ref.tracks[0] - xy[0]).max() < 1e-3
    assert E.track_metrics(ref.tracks, ref.track_vis, xy[:6], tv[:6])["err_median_px"] < 1.5


def _small(fox_gt, T=4):
    return Frames(fox_gt.images[:T].copy(), 24.0, [f"/x/frame_{i:03d}.png" for i in range(T)])


def test_warnings_name_the_frames(fox_gt):
    cfg = PerceiveConfig(n_tracks=60)
    fr = _small(fox_gt)
    fr.images[2] = 0.0
    ref = R.process(fr, fox_gt.mesh, fox_gt.cam, cfg, None, background=fox_gt.background)
    msg = " | ".join(ref.warnings)
    assert "all-black" in msg and "2 (frame_002.png)" in msg and "frame_001" not in msg
    assert ref.masks[2].max() == 0 and (ref.track_vis[2] == 0).all()
    one = R.process(Frames(fox_gt.images[:1].copy(), 24.0), fox_gt.mesh, fox_gt.cam, cfg, None)
    assert any("only 1 frame" in w for w in one.warnings) and one.tracks.shape[0] == 1
    u8 = Frames((fox_gt.images[:1] * 255 + 0.5).astype(np.uint8), 24.0)  # 8-bit pixels are scaled, not clipped
    assert E.mask_ious(R.process(u8, fox_gt.mesh, fox_gt.cam, cfg, None).masks, fox_gt.alpha[:1])[0] > 0.9


def test_object_leaving_the_frame_is_reported(fox_gt):
    fr = _small(fox_gt)
    bg = np.asarray(fox_gt.background, np.float32)
    for t in (2, 3):  # shift the content left so the object crosses the border
        sh = 50 * (t - 1)
        fr.images[t] = np.concatenate([fr.images[t][:, sh:], np.broadcast_to(bg, (144, sh, 3))], 1)
    ref = R.process(fr, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=60), None, background=fox_gt.background)
    msg = " | ".join(ref.warnings)
    assert "touches the image border" in msg and "frame_002.png" in msg and "frame_003.png" in msg


def test_misaligned_first_frame_is_reported_and_compensated(fox_gt):
    fr = _small(fox_gt)
    bg = np.asarray(fox_gt.background, np.float32)
    for t in range(4):
        fr.images[t] = np.concatenate([np.broadcast_to(bg, (144, 8, 3)), fr.images[t][:, :-8]], 1)
    ref = R.process(fr, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=60), None, background=fox_gt.background)
    assert any("misaligned" in w for w in ref.warnings)
    xy, _ = E.true_tracks(fox_gt, ref.track_face, ref.track_bary)
    assert abs(np.median(ref.tracks[0, :, 0] - xy[0, :, 0]) - 8.0) < 1.0  # starts where the content is


def test_aspect_mismatch_letterboxed_frames(fox_gt, tmp_path):
    fr = _small(fox_gt)
    bg = np.asarray(fox_gt.background, np.float32)
    pad = np.broadcast_to(bg, (4, 144, 36, 3))
    wide = Frames(np.concatenate([pad, fr.images, pad], 2).astype(np.float32), 24.0)  # 216 x 144
    ref = R.process(wide, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=60), str(tmp_path),
                    background=fox_gt.background)
    assert any("aspect" in w and "fitted by crop" in w for w in ref.warnings), ref.warnings
    hit = R.process(wide, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=60), str(tmp_path),
                    background=fox_gt.background)
    assert np.array_equal(hit.frames.images, ref.frames.images) and np.array_equal(hit.masks, ref.masks)
    assert ref.masks.shape[1:] == (144, 144)
    assert E.mask_ious(ref.masks, fox_gt.alpha[:4]).min() > 0.85


@pytest.mark.parametrize("bad, what", [
    (lambda g: Frames(np.zeros((3, 144, 144)), 24.0), "shape"),
    (lambda g: Frames(np.full((2, 144, 144, 3), np.nan, np.float32), 24.0), "non-finite"),
    (lambda g: Frames(np.zeros((0, 144, 144, 3), np.float32), 24.0), "no frames"),
    (lambda g: "frames", "Frames record"),
])
def test_bad_frames_raise_one_line_input_errors(fox_gt, bad, what):
    with pytest.raises(InputError) as e:
        R.process(bad(fox_gt), fox_gt.mesh, fox_gt.cam, PerceiveConfig(), None)
    assert what in str(e.value) and "\n" not in str(e.value)


def test_camera_looking_away_is_an_input_error(fox_gt):
    from animamimic_addon.records import Camera

    away = fox_gt.cam.world_to_cam.copy()
    away[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ away[:3, :3]  # turned around
    away[:3, 3] = np.diag([1.0, -1.0, -1.0]) @ away[:3, 3]
    cam = Camera(fox_gt.cam.K, away, 144, 144)
    with pytest.raises(InputError, match="not visible"):
        R.process(_small(fox_gt), fox_gt.mesh, cam, PerceiveConfig(), None)


def test_missing_plugin_weights_raise_before_any_work(fox_gt, tmp_path):
    for kw, name in [(dict(mask="sam2"), "sam2.1_hiera_tiny.pt"), (dict(tracks="cotracker3"), "scaled_offline.pth"),
                     (dict(tracks="alltracker"), "alltracker.pth"),
                     (dict(depth="depth_anything_v2"), "depth_anything_v2_vits.pth"), (dict(depth="vggt"), "model.pt")]:
        cfg = PerceiveConfig(n_tracks=30, weights_dir=str(tmp_path), **kw)
        with pytest.raises(MissingWeights) as e:
            R.process(_small(fox_gt, 2), fox_gt.mesh, fox_gt.cam, cfg, None)
        assert name in str(e.value) and str(tmp_path) in str(e.value) and "\n" not in str(e.value)


def test_progress_and_cancel_through_a_job(fox_gt):
    from animamimic_addon.job import Job

    seen = []
    job = Job(lambda ctx: R.process(_small(fox_gt, 3), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=40), None,
                                    ctx=ctx, background=fox_gt.background))
    job.on_progress = lambda p: seen.append(p.stage)
    ref = job.run()
    assert ref.tracks.shape[0] == 3 and seen and set(seen) == {"perceive"}
    from animamimic_addon.errors import Cancelled

    job2 = Job(lambda ctx: R.process(_small(fox_gt, 3), fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=40), None,
                                     ctx=ctx))
    job2.cancel()
    with pytest.raises(Cancelled):
        job2.run()


def test_frames_and_camera_are_brought_to_one_working_size(fox_gt):
    import cv2

    big = Frames(np.stack([cv2.resize(im, (288, 288), interpolation=cv2.INTER_LINEAR) for im in fox_gt.images[:3]]),
                 24.0)
    ref = R.process(big, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=60), None, background=fox_gt.background)
    assert ref.masks.shape == (3, 144, 144) and ref.camera.width == 144 and not ref.warnings
    assert E.mask_ious(ref.masks, fox_gt.alpha[:3]).min() > 0.88
    from animamimic_addon.pipeline import working_frames

    frames100, cam100 = working_frames(_small(fox_gt, 3), fox_gt.cam, 100)  # the one working size
    small = R.process(frames100, fox_gt.mesh, cam100, PerceiveConfig(n_tracks=60), None, background=fox_gt.background)
    assert small.masks.shape == (3, 100, 100) and (small.camera.width, small.camera.height) == (100, 100)
    assert np.isclose(small.camera.K[0, 0], fox_gt.cam.K[0, 0] * 100 / 144)
    xy, _ = E.true_tracks(fox_gt, small.track_face, small.track_bary, cam=small.camera)
    assert np.abs(small.tracks[0] - xy[0]).max() < 1e-3


def test_black_first_frame_is_reported(fox_gt):
    fr = _small(fox_gt, 3)
    fr.images[0] = 0.0
    ref = R.process(fr, fox_gt.mesh, fox_gt.cam, PerceiveConfig(n_tracks=40), None, background=fox_gt.background)
    msg = " | ".join(ref.warnings)
    assert "all-black frame(s) 0 (frame_000.png)" in msg and "frame 0: no object found" in msg
    assert np.isfinite(ref.tracks).all() and (ref.track_vis[0] == 0).all()
