"""Reference frames from disk: a folder of images or a video file, and writing frames back.

* Folder: PNG / JPEG / EXR / BMP / TIFF / WebP files, natural order (``frame2`` < ``frame10``),
  hidden files ignored.  8- and 16-bit images scale to [0, 1]; EXR (linear, HDR) is clipped to
  [0, 1] and converted to display sRGB like the other formats; alpha is dropped; grey becomes RGB.
* Video: anything OpenCV's VideoCapture opens (mp4, mov, avi, mkv, webm ...).  ``fps`` given ->
  nearest-frame resampling from the video's own rate while decoding; otherwise the video's rate.
* ``size``: an int (longest side in pixels) or (width, height); frames are resized with area
  averaging.  A memory cap (``max_bytes``) turns a huge load into an InputError that says how
  to shrink it instead of exhausting RAM.
* Errors (errors.InputError, one line naming the path): missing path, empty folder, unreadable
  files (named), mixed image sizes (the odd files named), unopenable/empty video, names that are
  not regular files (dangling symlinks, FIFOs, devices, folders: named, never skipped silently).
* Caps, from the headers before anything is decoded (decompression bombs): every image's size is
  read from its header (PNG, JPEG, EXR, BMP, TIFF, WebP: io/imagesize.py; a file whose size cannot
  be read is refused) and a video's from its container; ``max_pixels`` per frame and ``frame_cap``
  frames (after resampling) turn into InputErrors naming the config key that raises the cap
  (``perceive.max_frame_pixels``, ``perceive.max_frames``).
  Warnings (``Frames.warnings``): a single frame, all-black frames (named), unknown video fps.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

import re
from concurrent.futures import ThreadPoolExecutor
from typing import Optional, Sequence, Union

import numpy as np

from ..errors import InputError
from ..records import Frames
from .atomic import atomic_path

__all__ = ["load_frames", "resample_frames", "save_frames", "natural_key", "IMAGE_EXTS", "VIDEO_EXTS"]

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".gif", ".ogv")
DEFAULT_FPS = 24.0
DEFAULT_MAX_BYTES = 6 << 30  # float32 frames in RAM
DEFAULT_MAX_PIXELS = 40_000_000  # one decoded frame (perceive.max_frame_pixels)
DEFAULT_FRAME_CAP = 1000  # frames of one clip (perceive.max_frames)
_WORKERS = 4
_BLACK = 1.0 / 255.0


def _cv2():
    import cv2

    return cv2


def natural_key(name: str):
    """Sort key where digit runs compare as numbers: frame2 < frame10."""
    return [(0, int(t), t) if t.isdigit() else (1, 0, t.lower()) for t in re.split(r"(\d+)", name)]


def _list_folder(folder: str) -> list:
    names = [n for n in os.listdir(folder) if not n.startswith(".") and n.lower().endswith(IMAGE_EXTS)]
    odd = [n for n in names if not os.path.isfile(os.path.join(folder, n))]
    if odd:
        kinds = [f"{n} ({_kind(os.path.join(folder, n))})" for n in sorted(odd, key=natural_key)]
        raise InputError(folder, f"{len(odd)} frame name(s) are not regular files: {_name_list(kinds)}")
    return sorted(names, key=natural_key)


def _kind(p: str) -> str:
    import stat

    if os.path.islink(p) and not os.path.exists(p):
        return "dangling symlink"
    try:
        m = os.stat(p).st_mode
    except OSError as e:
        return e.strerror or "unreadable"
    return ("folder" if stat.S_ISDIR(m) else "FIFO" if stat.S_ISFIFO(m) else "device" if stat.S_ISCHR(m)
            or stat.S_ISBLK(m) else "socket" if stat.S_ISSOCK(m) else "special file")


def _to_float_rgb(img: np.ndarray, is_exr: bool) -> np.ndarray:
    cv2 = _cv2()
    if img.ndim == 2:
        img = img[..., None]
    c = img.shape[2]
    if img.dtype == np.uint8:
        f = img.astype(np.float32) / 255.0
    elif img.dtype == np.uint16:
        f = img.astype(np.float32) / 65535.0
    elif img.dtype.kind == "f":
        f = np.nan_to_num(img.astype(np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    else:
        f = img.astype(np.float32) / float(np.iinfo(img.dtype).max)
    if c == 1 or c == 2:
        f = np.repeat(f[..., :1], 3, axis=2)
    else:
        f = cv2.cvtColor(np.ascontiguousarray(f[..., :3]), cv2.COLOR_BGR2RGB)
    if is_exr:
        f = np.clip(f, 0, 1)
        f = np.where(f <= 0.0031308, 12.92 * f, 1.055 * np.power(f, 1 / 2.4) - 0.055)
    return np.clip(f, 0, 1).astype(np.float32)


def _target_size(w: int, h: int, size) -> Optional[tuple]:
    if size is None:
        return None
    if isinstance(size, (int, np.integer)) and not isinstance(size, bool):
        s = int(size)
        if s < 1:
            raise InputError("size", f"must be a positive number of pixels, got {size!r}")
        scale = s / max(w, h)
        return max(1, int(round(w * scale))), max(1, int(round(h * scale)))
    try:
        tw, th = (int(x) for x in size)
    except (TypeError, ValueError):
        raise InputError("size", f"expected an int (longest side) or (width, height), got {size!r}") from None
    if tw < 1 or th < 1:
        raise InputError("size", f"must be positive, got {size!r}")
    return tw, th


def _resize(f: np.ndarray, wh: Optional[tuple]) -> np.ndarray:
    if wh is None or (f.shape[1], f.shape[0]) == tuple(wh):
        return f
    cv2 = _cv2()
    interp = cv2.INTER_AREA if wh[0] < f.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(f, tuple(wh), interpolation=interp)


def frames_bytes(n: int, w: int, h: int, decoded_wh: Optional[tuple] = None) -> int:
    """Peak bytes of loading n frames as float32 RGB at (w, h): the array plus each decoder's transient copies."""
    dw, dh = decoded_wh or (w, h)
    return n * w * h * 12 + min(n, _WORKERS) * dw * dh * (8 + 3 * 12)


def _check_bytes(path: str, n: int, w: int, h: int, max_bytes: int, decoded_wh: Optional[tuple] = None) -> None:
    need = frames_bytes(n, w, h, decoded_wh)
    if need > max_bytes:
        raise InputError(path, f"{n} frames of {w}x{h} need {need / 2**30:.1f} GiB in memory (limit "
                               f"{max_bytes / 2**30:.1f} GiB); pass a smaller size or max_frames")


def _name_list(names: Sequence[str], k: int = 5) -> str:
    names = list(names)
    more = f" and {len(names) - k} more" if len(names) > k else ""
    return ", ".join(names[:k]) + more


def _check_pixels(what: str, w: int, h: int, max_pixels: int) -> None:
    if w * h > max_pixels:
        raise InputError(what, f"a frame of {w}x{h} is {w * h / 1e6:.0f} M pixels, over the cap of "
                               f"{max_pixels / 1e6:g} M (perceive.max_frame_pixels; raise it with "
                               f"--set perceive.max_frame_pixels={w * h} if this is intended)")


def _check_count(what: str, n: int, frame_cap: Optional[int], note: str = "") -> None:
    if frame_cap is not None and n > int(frame_cap):
        raise InputError(what, f"{n} frames{note} exceed the cap of {int(frame_cap)} (perceive.max_frames; "
                               f"raise it with --set perceive.max_frames={n}, or pass fewer frames / a lower --fps)")


def load_frames(path, fps: Optional[float] = None, max_frames: Optional[int] = None,
                size: Union[int, tuple, None] = None, max_bytes: int = DEFAULT_MAX_BYTES,
                max_pixels: int = DEFAULT_MAX_PIXELS, frame_cap: Optional[int] = DEFAULT_FRAME_CAP) -> Frames:
    """Frames (T, H, W, 3) float32 in [0, 1] from an image folder or a video file.

    ``max_frames`` keeps only the first frames; ``frame_cap`` refuses a clip with more (InputError).
    """
    path = os.fspath(path)
    if fps is not None and (not np.isfinite(fps) or fps <= 0):
        raise InputError("fps", f"must be a positive number, got {fps!r}")
    if max_frames is not None and int(max_frames) < 1:
        raise InputError("max_frames", f"must be at least 1, got {max_frames!r}")
    if not os.path.exists(path):
        raise InputError(path, "not found (expected a folder of frames or a video file)")
    caps = (int(max_pixels), frame_cap)
    if os.path.isdir(path):
        frames = _load_folder(path, fps, max_frames, size, max_bytes, caps)
    elif not os.path.isfile(path):
        raise InputError(path, f"not a regular file ({_kind(path)}); expected a folder of frames or a video file")
    elif path.lower().endswith(IMAGE_EXTS):
        frames = _load_files(path, [path], fps, size, max_bytes, caps)
    else:
        frames = _load_video(path, fps, max_frames, size, max_bytes, caps)
    if frames.n_frames == 1:
        frames.warnings.append(f"{path}: only 1 frame; motion cannot be recovered from a single image")
    return frames


def _load_folder(folder, fps, max_frames, size, max_bytes, caps) -> Frames:
    names = _list_folder(folder)
    if not names:
        others = [n for n in os.listdir(folder) if not n.startswith(".")]
        hint = f" (found {len(others)} other file(s), e.g. {others[0]})" if others else ""
        raise InputError(folder, f"no image files ({', '.join(IMAGE_EXTS)}){hint}")
    if max_frames is not None:
        names = names[: int(max_frames)]
    _check_count(folder, len(names), caps[1])
    return _load_files(folder, [os.path.join(folder, n) for n in names], fps, size, max_bytes, caps)


def _header_size(p: str) -> Optional[tuple]:
    """(w, h) from the image header, without decoding; None when unreadable or of unknown format."""
    from .imagesize import file_image_size

    try:
        return file_image_size(p)
    except OSError:
        return None


def _check_sizes(what: str, files: list, sizes: list) -> None:
    uniq, counts = np.unique(np.array(sizes), axis=0, return_counts=True)
    if len(uniq) > 1:
        common = tuple(int(x) for x in uniq[np.argmax(counts)])
        odd = [f"{os.path.basename(p)} ({s[0]}x{s[1]})" for p, s in zip(files, sizes) if tuple(s) != common]
        raise InputError(what, f"frames have different sizes; most are {common[0]}x{common[1]}, "
                               f"but: {_name_list(odd)}")


def _load_files(what, files, fps, size, max_bytes, caps=(DEFAULT_MAX_PIXELS, None)) -> Frames:
    cv2 = _cv2()
    # 1) sizes from headers so a mixed, huge or bomb folder fails before anything is decoded
    heads = [_header_size(p) for p in files]
    unknown = [os.path.basename(p) for p, s in zip(files, heads) if s is None or min(s) < 1]
    if unknown:
        raise InputError(what, f"cannot read the image size from the header of {len(unknown)} file(s) "
                               f"(damaged or not the format its name says): {_name_list(unknown)}")
    _check_sizes(what, files, heads)
    w, h = heads[0]
    _check_pixels(what, w, h, caps[0])
    wh = _target_size(w, h, size)
    _check_bytes(what, len(files), *(wh or (w, h)), max_bytes, (w, h))

    # 2) decode in a few threads (OpenCV releases the GIL), each straight into float
    def read(p):
        try:
            img = cv2.imread(p, cv2.IMREAD_UNCHANGED)
        except cv2.error:
            img = None
        if img is None or img.size == 0:
            return None
        return img

    shapes: list = [None] * len(files)
    images = None
    first = None
    for i, p in enumerate(files):  # the first readable frame fixes the size; allocate once
        img = read(p)
        if img is not None:
            first = i
            shapes[i] = (img.shape[1], img.shape[0])
            wh = _target_size(shapes[i][0], shapes[i][1], size)
            ow, oh = wh or shapes[i]
            _check_pixels(what, shapes[i][0], shapes[i][1], caps[0])
            _check_bytes(what, len(files), ow, oh, max_bytes, shapes[i])
            images = np.empty((len(files), oh, ow, 3), np.float32)
            images[i] = _resize(_to_float_rgb(img, p.lower().endswith(".exr")), wh)
            break
    if first is not None:
        ref = shapes[first]

        def work(i):
            img = read(files[i])
            if img is None:
                return
            shapes[i] = (img.shape[1], img.shape[0])
            if shapes[i] == ref:
                images[i] = _resize(_to_float_rgb(img, files[i].lower().endswith(".exr")), wh)

        with ThreadPoolExecutor(max_workers=min(_WORKERS, os.cpu_count() or 1)) as ex:
            list(ex.map(work, range(first + 1, len(files))))
    bad = [os.path.basename(p) for p, sh in zip(files, shapes) if sh is None]
    if bad:
        raise InputError(what, f"cannot read {len(bad)} image file(s): {_name_list(bad)}")
    _check_sizes(what, files, shapes)
    frames = Frames(images, float(fps) if fps else DEFAULT_FPS, list(files))
    _warn_black(frames, [os.path.basename(p) for p in files], what)
    return frames


def _warn_black(frames: Frames, labels: list, what: str) -> None:
    if frames.n_frames == 0:
        return
    mx = frames.images.reshape(frames.n_frames, -1).max(1)
    black = [labels[i] for i in np.nonzero(mx < _BLACK)[0]]
    if black:
        frames.warnings.append(f"{what}: {len(black)} all-black frame(s): {_name_list(black)}")


def _nearest(x: float) -> int:
    """Round half up (Python's round() goes to even, which skips frames when upsampling)."""
    return int(np.floor(x + 0.5 + 1e-9))


def _gif_size(path: str) -> Optional[tuple]:
    from .imagesize import file_image_size

    try:
        return file_image_size(path)
    except OSError:
        return None


def _load_video(path, fps, max_frames, size, max_bytes, caps=(DEFAULT_MAX_PIXELS, None)) -> Frames:
    cv2 = _cv2()
    head = _gif_size(path)  # GIF (and any image format under a video name): the header's canvas
    if head is not None:
        _check_pixels(path, head[0], head[1], caps[0])
    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise InputError(path, "cannot open as a video (unknown format or codec) or image")
        src_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        warnings = []
        if not np.isfinite(src_fps) or src_fps <= 0 or src_fps > 1000:
            warnings.append(f"{path}: video has no usable frame rate; assuming {fps or DEFAULT_FPS:g} fps")
            src_fps = float(fps or DEFAULT_FPS)
        out_fps = float(fps) if fps else src_fps
        limit = int(max_frames) if max_frames is not None else None
        est = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        vw, vh = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        if vw < 1 or vh < 1:
            if head is None:
                raise InputError(path, "cannot read the frame size from the video's header")
            vw, vh = head
        _check_pixels(path, vw, vh, caps[0])
        if est > 0:
            n_est = max(1, int(est * out_fps / src_fps))
            _check_count(path, n_est if limit is None else min(limit, n_est), caps[1], f" (at {out_fps:g} fps)")
        frames, idx_out, wh, k, i = [], [], None, 0, 0
        while limit is None or len(frames) < limit:
            if not cap.grab():  # grab() skips decoding frames that resampling drops
                break
            target = _nearest(k * src_fps / out_fps)
            if target != i:
                i += 1
                continue
            ok, img = cap.retrieve()
            if not ok or img is None:
                break
            if wh is None:
                _check_pixels(path, img.shape[1], img.shape[0], caps[0])
                wh = _target_size(img.shape[1], img.shape[0], size) or (img.shape[1], img.shape[0])
                if est > 0:
                    n_est = max(1, int(est * out_fps / src_fps))
                    _check_bytes(path, n_est if limit is None else min(limit, n_est), wh[0], wh[1], max_bytes)
            f = _resize(_to_float_rgb(img, False), wh)
            while target == i and (limit is None or len(frames) < limit):  # upsampling repeats frames
                frames.append(f)
                idx_out.append(i)
                k += 1
                target = _nearest(k * src_fps / out_fps)
                if len(frames) * wh[0] * wh[1] * 12 > max_bytes:
                    _check_bytes(path, len(frames) + 1, wh[0], wh[1], max_bytes)
                _check_count(path, len(frames), caps[1], f" (at {out_fps:g} fps)")
            i += 1
    finally:
        cap.release()
    if not frames:
        raise InputError(path, "video has no readable frames")
    out = Frames(np.stack(frames).astype(np.float32), out_fps, [path] * len(frames), warnings)
    _warn_black(out, [f"frame {j}" for j in idx_out], path)
    return out


def resample_frames(frames: Frames, fps_out: float, n_frames: Optional[int] = None,
                    start_s: float = 0.0) -> Frames:
    """Nearest-frame resampling to fps_out: frame k shows time start_s + k / fps_out (clamped)."""
    if not fps_out or not np.isfinite(fps_out) or fps_out <= 0:
        raise InputError("fps", f"must be a positive number, got {fps_out!r}")
    T = frames.n_frames
    if T == 0:
        raise InputError("frames", "no frames to resample")
    if n_frames is None:
        dur = (T - 1) / float(frames.fps) - float(start_s)
        n_frames = int(np.floor(max(0.0, dur) * fps_out + 1e-6)) + 1
    if int(n_frames) < 1:
        raise InputError("n_frames", f"must be at least 1, got {n_frames!r}")
    t = float(start_s) + np.arange(int(n_frames)) / float(fps_out)
    idx = np.clip(np.floor(t * float(frames.fps) + 0.5 + 1e-9).astype(np.int64), 0, T - 1)
    paths = [frames.paths[i] for i in idx] if len(frames.paths) == T else list(frames.paths)
    return Frames(frames.images[idx], float(fps_out), paths, list(frames.warnings))


def save_frames(images, folder, prefix: str = "frame_") -> list:
    """Write (T, H, W, 3) [or (T, H, W)] float [0, 1] / uint8 frames as PNGs, each atomically.

    Files are ``{prefix}{index:04d}.png``; older ``{prefix}<digits>.png`` files in the folder
    that this call did not write are removed, so the folder holds exactly these frames.
    Returns the written paths.
    """
    cv2 = _cv2()
    images = np.asarray(images)
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[-1] not in (1, 3, 4)):
        raise InputError("images", f"expected (T, H, W, 3) frames, got shape {images.shape}")
    if not re.fullmatch(r"[A-Za-z0-9_.\-]*", prefix):
        raise InputError("prefix", f"{prefix!r} may only contain letters, digits, '_', '-', '.'")
    folder = os.fspath(folder)
    os.makedirs(folder, exist_ok=True)
    T = images.shape[0]
    digits = max(4, len(str(max(T - 1, 0))))
    written = []
    for i in range(T):
        im = images[i]
        if im.dtype != np.uint8:
            im = (np.clip(np.nan_to_num(im.astype(np.float32)), 0, 1) * 255 + 0.5).astype(np.uint8)
        if im.ndim == 3 and im.shape[2] == 3:
            im = cv2.cvtColor(im, cv2.COLOR_RGB2BGR)
        elif im.ndim == 3 and im.shape[2] == 4:
            im = cv2.cvtColor(im, cv2.COLOR_RGBA2BGRA)
        ok, buf = cv2.imencode(".png", im)
        if not ok:
            raise OSError(f"could not encode frame {i} as PNG")
        p = os.path.join(folder, f"{prefix}{i:0{digits}d}.png")
        with atomic_path(p) as tmp:
            with open(tmp, "wb") as fh:
                fh.write(buf.tobytes())
        written.append(p)
    mine = {os.path.basename(p) for p in written}
    pat = re.compile(re.escape(prefix) + r"\d+\.png")
    for n in os.listdir(folder):
        if pat.fullmatch(n) and n not in mine:
            try:
                os.remove(os.path.join(folder, n))
            except OSError:
                pass
    return written
