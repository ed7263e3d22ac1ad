"""Decompression bombs and oversize clips are refused from the headers, before anything is decoded, with
a message naming the config key that raises the cap; frame names that are not regular files are refused."""
from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np
import pytest
from robustness_kit import one_line, write_png

from animamimic_addon import config as cfgmod
from animamimic_addon.errors import InputError
from animamimic_addon.io import frames as frames_io


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bomb(path, w, h):
    """A valid 1-bit PNG of w x h zeros: a few hundred kB on disk, w*h bytes once decoded."""
    z = zlib.compressobj(9)
    row = b"\0" * (1 + (w + 7) // 8)
    body = b"".join(z.compress(row) for _ in range(h)) + z.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 0, 0, 0, 0))
                     + _chunk(b"IDAT", body) + _chunk(b"IEND", b""))
    return path


def refused(fn, *a, needle="", **kw):
    with pytest.raises(InputError) as ei:
        fn(*a, **kw)
    msg = one_line(str(ei.value))
    assert needle in msg, msg
    return msg


# --------------------------------------------------------------------------------------------- header sizes

@pytest.mark.parametrize("ext", [".png", ".jpg", ".bmp", ".tif", ".webp", ".exr"])
def test_header_size_of_every_frame_format(tmp_path, ext):
    from animamimic_addon.io.imagesize import file_image_size

    img = np.zeros((37, 53, 3), np.float32 if ext == ".exr" else np.uint8)
    p = tmp_path / f"a{ext}"
    assert cv2.imwrite(str(p), img)
    assert file_image_size(p) == (53, 37)


def test_header_size_of_gif_and_junk():
    from animamimic_addon.io.imagesize import image_size

    assert image_size(b"GIF89a" + struct.pack("<HH", 640, 480) + b"\0" * 8) == (640, 480)
    assert image_size(b"\x89PNG but not really") is None and image_size(b"") is None


def test_png_bomb_refused_before_decoding(tmp_path):
    d = tmp_path / "f"
    d.mkdir()
    png_bomb(d / "f_0001.png", 12000, 12000)
    assert (d / "f_0001.png").stat().st_size < 2 << 20
    refused(frames_io.load_frames, d, needle="perceive.max_frame_pixels")


@pytest.mark.parametrize("kind", ["jpeg", "tiff"])
def test_forged_header_bombs_refused(tmp_path, kind):
    d = tmp_path / "f"
    d.mkdir()
    if kind == "jpeg":
        ok, buf = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
        data = bytearray(buf.tobytes())
        i = data.index(b"\xff\xc0")
        data[i + 5:i + 9] = struct.pack(">HH", 60000, 60000)
        (d / "a.jpg").write_bytes(bytes(data))
    else:  # a TIFF directory claiming 100000 x 100000
        ents = [(256, 4, 1, 100000), (257, 4, 1, 100000), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1),
                (273, 4, 1, 8), (277, 3, 1, 1), (278, 4, 1, 100000), (279, 4, 1, 10 ** 10 % (1 << 32))]
        ifd = struct.pack("<H", len(ents)) + b"".join(struct.pack("<HHII", *e) for e in ents) + b"\0\0\0\0"
        (d / "a.tif").write_bytes(b"II*\0" + struct.pack("<I", 8) + ifd)
    refused(frames_io.load_frames, d, needle="perceive.max_frame_pixels")


def test_gif_bomb_video_refused(tmp_path):
    p = tmp_path / "bomb.gif"
    screen = struct.pack("<HHBBB", 65535, 65535, 0, 0, 0)
    p.write_bytes(b"GIF89a" + screen + b"\x2c" + struct.pack("<HHHHB", 0, 0, 65535, 65535, 0) + b";")
    refused(frames_io.load_frames, p, needle="perceive.max_frame_pixels")


def test_too_many_frames_refused_with_the_key(tmp_path):
    d = tmp_path / "many"
    d.mkdir()
    for i in range(12):
        write_png(d / f"f_{i:05d}.png", np.zeros((4, 4, 3)))
    msg = refused(frames_io.load_frames, d, frame_cap=10, needle="perceive.max_frames")
    assert "12 frames" in msg
    assert frames_io.load_frames(d, frame_cap=12).n_frames == 12
    assert cfgmod.Config().perceive.max_frames == frames_io.DEFAULT_FRAME_CAP  # batch passes the config's cap


def test_ten_thousand_tiny_frames_refused_by_default(tmp_path):
    d = tmp_path / "tiny"
    d.mkdir()
    ok, buf = cv2.imencode(".png", np.zeros((2, 2, 3), np.uint8))
    for i in range(10000):
        (d / f"f_{i:05d}.png").write_bytes(buf.tobytes())
    refused(frames_io.load_frames, d, needle="perceive.max_frames")


def test_video_frame_cap(tmp_path):
    p = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 24.0, (16, 16))
    assert w.isOpened()
    for i in range(12):
        w.write(np.full((16, 16, 3), i * 20, np.uint8))
    w.release()
    refused(frames_io.load_frames, p, frame_cap=5, needle="perceive.max_frames")
    refused(frames_io.load_frames, p, max_pixels=100, needle="perceive.max_frame_pixels")
    assert frames_io.load_frames(p, frame_cap=12).n_frames == 12


# --------------------------------------------------------------------------------------------- special files

@pytest.mark.parametrize("kind", ["dangling", "fifo", "folder"])
def test_frame_names_that_are_not_files_refused(tmp_path, kind):
    d = tmp_path / "f"
    d.mkdir()
    for i in range(3):
        write_png(d / f"f_{i}.png", np.zeros((4, 4, 3)))
    bad = d / "f_3.png"
    if kind == "dangling":
        os.symlink(tmp_path / "gone.png", bad)
    elif kind == "fifo":
        os.mkfifo(bad)
    else:
        bad.mkdir()
    msg = refused(frames_io.load_frames, d, needle="f_3.png")
    assert {"dangling": "dangling symlink", "fifo": "FIFO", "folder": "folder"}[kind] in msg


def test_symlinked_frames_to_files_load(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    d = tmp_path / "f"
    d.mkdir()
    for i in range(3):
        write_png(src / f"s{i}.png", np.full((4, 4, 3), i / 3))
        os.symlink(src / f"s{i}.png", d / f"f_{i}.png")
    assert frames_io.load_frames(d).n_frames == 3


def test_frames_path_that_is_a_fifo_refused(tmp_path):
    p = tmp_path / "clip.mp4"
    os.mkfifo(p)
    refused(frames_io.load_frames, p, needle="FIFO")
