"""io.frames: image folders (natural order, errors, warnings), videos, EXR, resampling, saving."""
import os

import cv2
import numpy as np
import pytest

from animamimic_addon.errors import InputError
from animamimic_addon.io import frames as F


def _write(folder, name, img_rgb):
    assert cv2.imwrite(str(folder / name), cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))


def _solid(v, h=16, w=20):
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = v
    return img


def test_natural_sort_and_values(tmp_path):
    for k in (10, 2, 1):
        _write(tmp_path, f"frame{k}.png", _solid([k * 10, 0, 255]))
    (tmp_path / ".hidden.png").write_bytes(b"junk")
    (tmp_path / "notes.txt").write_text("x")
    fr = F.load_frames(str(tmp_path), fps=12)
    assert [os.path.basename(p) for p in fr.paths] == ["frame1.png", "frame2.png", "frame10.png"]
    assert fr.images.shape == (3, 16, 20, 3) and fr.images.dtype == np.float32
    assert fr.fps == 12
    assert fr.images[2, 0, 0] == pytest.approx([100 / 255, 0, 1])  # RGB order
    assert sorted(["a10", "a2", "a1b", "a1"], key=F.natural_key) == ["a1", "a1b", "a2", "a10"]


def test_default_fps_max_frames_and_size(tmp_path):
    for k in range(5):
        _write(tmp_path, f"f_{k:03d}.jpg", _solid(128, 40, 80))
    fr = F.load_frames(str(tmp_path), max_frames=3, size=40)
    assert fr.n_frames == 3 and fr.fps == F.DEFAULT_FPS
    assert fr.images.shape[1:3] == (20, 40)
    fr = F.load_frames(str(tmp_path), size=(16, 8))
    assert fr.images.shape[1:3] == (8, 16)


def test_missing_empty_unreadable(tmp_path):
    with pytest.raises(InputError, match="not found"):
        F.load_frames(str(tmp_path / "nope"))
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("x")
    with pytest.raises(InputError, match="no image files"):
        F.load_frames(str(empty))
    bad = tmp_path / "bad"
    bad.mkdir()
    _write(bad, "a1.png", _solid(1))
    (bad / "a2.png").write_bytes(b"not a png")
    (bad / "a3.jpg").write_bytes(b"")
    with pytest.raises(InputError) as ei:
        F.load_frames(str(bad))
    msg = str(ei.value)
    assert "a2.png" in msg and "a3.jpg" in msg and "a1.png" not in msg and "\n" not in msg


def test_mixed_sizes_names_odd_ones(tmp_path):
    for k in range(4):
        _write(tmp_path, f"f{k}.png", _solid(50))
    _write(tmp_path, "f4.png", _solid(50, 10, 10))
    with pytest.raises(InputError) as ei:
        F.load_frames(str(tmp_path))
    msg = str(ei.value)
    assert "f4.png (10x10)" in msg and "20x16" in msg and "f0.png" not in msg


def test_single_frame_and_black_warnings(tmp_path):
    _write(tmp_path, "only.png", _solid(0))
    fr = F.load_frames(str(tmp_path))
    assert fr.n_frames == 1
    text = " ".join(fr.warnings)
    assert "only 1 frame" in text and "all-black" in text and "only.png" in text
    d = tmp_path / "seq"
    d.mkdir()
    for k in range(4):
        _write(d, f"s{k}.png", _solid(0 if k == 2 else 90))
    fr = F.load_frames(str(d))
    assert len(fr.warnings) == 1 and "s2.png" in fr.warnings[0] and "s1.png" not in fr.warnings[0]
    # a single image file path works too
    fr = F.load_frames(str(d / "s1.png"))
    assert fr.n_frames == 1


def test_sixteen_bit_and_grey(tmp_path):
    img16 = np.full((8, 8, 3), 65535, np.uint16)
    img16[..., 0] = 0
    assert cv2.imwrite(str(tmp_path / "a.png"), img16)
    assert cv2.imwrite(str(tmp_path / "b.png"), np.full((8, 8), 255, np.uint8))
    fr = F.load_frames(str(tmp_path))
    assert fr.images[0, 0, 0] == pytest.approx([1, 1, 0])  # BGR stored -> RGB
    assert fr.images[1, 0, 0] == pytest.approx([1, 1, 1])


def test_exr(tmp_path):
    img = np.zeros((6, 6, 3), np.float32)
    img[..., 2] = 0.5  # linear red in BGR order
    img[0, 0] = 4.0  # HDR -> clipped
    if not cv2.imwrite(str(tmp_path / "e1.exr"), img):
        pytest.skip("this OpenCV build cannot write EXR")
    cv2.imwrite(str(tmp_path / "e2.exr"), img)
    fr = F.load_frames(str(tmp_path))
    assert fr.images.shape == (2, 6, 6, 3)
    srgb_half = 1.055 * 0.5 ** (1 / 2.4) - 0.055
    assert fr.images[0, 3, 3] == pytest.approx([srgb_half, 0, 0], abs=1e-4)
    assert fr.images[0, 0, 0] == pytest.approx([1, 1, 1])


def _video(path, n, fps, w=64, h=48):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    if not vw.isOpened():
        pytest.skip("no MJPG writer in this OpenCV build")
    for k in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        img[:, : (k * 3) % w + 1] = 255  # a bar whose width encodes the frame index
        vw.write(img)
    vw.release()


def _bar(img):
    return int((img[img.shape[0] // 2, :, 0] > 0.5).sum())


def test_video_native_and_resampled(tmp_path):
    p = tmp_path / "clip.avi"
    _video(p, 20, 20.0)
    fr = F.load_frames(str(p))
    assert fr.n_frames == 20 and fr.fps == pytest.approx(20.0) and fr.images.shape[1:] == (48, 64, 3)
    assert [_bar(fr.images[k]) for k in range(3)] == [1, 4, 7]
    assert len(fr.paths) == 20 and fr.paths[0] == str(p)
    half = F.load_frames(str(p), fps=10.0)
    assert half.n_frames == 10 and half.fps == 10.0
    assert [_bar(half.images[k]) for k in range(3)] == [1, 7, 13]  # source frames 0, 2, 4
    capped = F.load_frames(str(p), max_frames=4, size=32)
    assert capped.n_frames == 4 and capped.images.shape[1:3] == (24, 32)
    up = F.load_frames(str(p), fps=40.0, max_frames=6)
    assert [_bar(up.images[k]) for k in range(6)] == [1, 4, 4, 7, 7, 10]  # round half up


def test_video_errors(tmp_path):
    p = tmp_path / "junk.mp4"
    p.write_bytes(b"\0" * 1000)
    with pytest.raises(InputError, match="cannot open|no readable"):
        F.load_frames(str(p))
    with pytest.raises(InputError, match="fps"):
        F.load_frames(str(p), fps=-1)


def test_memory_cap(tmp_path):
    for k in range(3):
        _write(tmp_path, f"m{k}.png", _solid(90, 100, 100))
    with pytest.raises(InputError, match="GiB"):
        F.load_frames(str(tmp_path), max_bytes=100 * 100 * 3 * 4 * 2)
    # the estimate counts the decoders' transient full-size copies too
    assert F.frames_bytes(3, 10, 10, (100, 100)) > 3 * 10 * 10 * 12
    assert F.load_frames(str(tmp_path), size=10, max_bytes=F.frames_bytes(3, 10, 10, (100, 100))).n_frames == 3


def test_resample_frames():
    imgs = np.arange(10, dtype=np.float32)[:, None, None, None] * np.ones((1, 2, 2, 3), np.float32)
    fr = F.Frames(imgs, 10.0, [f"p{k}" for k in range(10)])
    half = F.resample_frames(fr, 5.0)
    assert half.n_frames == 5 and list(half.images[:, 0, 0, 0]) == [0, 2, 4, 6, 8]
    assert half.paths == ["p0", "p2", "p4", "p6", "p8"]
    dbl = F.resample_frames(fr, 20.0, n_frames=6)
    assert list(dbl.images[:, 0, 0, 0]) == [0, 1, 1, 2, 2, 3]
    late = F.resample_frames(fr, 10.0, n_frames=4, start_s=0.8)
    assert list(late.images[:, 0, 0, 0]) == [8, 9, 9, 9]  # clamped at the end
    with pytest.raises(InputError):
        F.resample_frames(fr, 0)


def test_save_frames_roundtrip_and_stale_cleanup(tmp_path):
    rng = np.random.default_rng(0)
    imgs = rng.random((5, 12, 10, 3)).astype(np.float32)
    out = tmp_path / "out"
    paths = F.save_frames(imgs, str(out))
    assert [os.path.basename(p) for p in paths] == [f"frame_{k:04d}.png" for k in range(5)]
    back = F.load_frames(str(out))
    assert np.abs(back.images - imgs).max() <= 0.5 / 255 + 1e-6
    (out / "keep.txt").write_text("mine")
    F.save_frames(imgs[:2], str(out))
    names = sorted(os.listdir(out))
    assert names == ["frame_0000.png", "frame_0001.png", "keep.txt"]  # stale frames gone, no temps
    F.save_frames((imgs[:1] * 255).astype(np.uint8), str(out), prefix="x_")
    assert (out / "x_0000.png").exists()
    with pytest.raises(InputError):
        F.save_frames(imgs, str(out), prefix="../evil")
    with pytest.raises(InputError):
        F.save_frames(np.zeros((2, 3)), str(out))
