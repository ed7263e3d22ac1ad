"""Image width and height from the file header, without decoding (decompression bombs are refused
before a decoder allocates anything).

``image_size(data)`` reads a byte prefix; ``file_image_size(path)`` reads what it needs from a file
(TIFF keeps its directory anywhere in the file, EXR's header can be long).  Formats: PNG (IHDR), JPEG
(SOFn), GIF (logical screen), BMP (DIB header), TIFF (IFD0, little/big endian, BigTIFF), WebP (VP8,
VP8L, VP8X), OpenEXR (``dataWindow``).  Anything else, or a damaged header: None.
"""
from __future__ import annotations

import struct
from typing import Optional

__all__ = ["image_size", "file_image_size"]

HEAD_BYTES = 1 << 16
EXR_HEAD_BYTES = 1 << 20


def _png(d: bytes):
    if d[:8] == b"\x89PNG\r\n\x1a\n" and len(d) >= 24 and d[12:16] == b"IHDR":
        return struct.unpack(">II", d[16:24])
    return None


def _jpeg(d: bytes):
    if d[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 9 < len(d):
        if d[i] != 0xFF:
            i += 1
            continue
        marker = d[i + 1]
        if marker in (0xD8, 0x01, 0xFF) or 0xD0 <= marker <= 0xD7:
            i += 1 if marker == 0xFF else 2
            continue
        seg = struct.unpack(">H", d[i + 2:i + 4])[0]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", d[i + 5:i + 9])
            return w, h
        i += 2 + seg
    return None


def _gif(d: bytes):
    if d[:6] in (b"GIF87a", b"GIF89a") and len(d) >= 10:
        return struct.unpack("<HH", d[6:10])
    return None


def _bmp(d: bytes):
    if d[:2] != b"BM" or len(d) < 26:
        return None
    n = struct.unpack_from("<I", d, 14)[0]
    if n == 12:
        return struct.unpack_from("<HH", d, 18)
    w, h = struct.unpack_from("<ii", d, 18)
    return abs(w), abs(h)


def _webp(d: bytes):
    if d[:4] != b"RIFF" or d[8:12] != b"WEBP" or len(d) < 30:
        return None
    kind = d[12:16]
    if kind == b"VP8X":
        w = 1 + int.from_bytes(d[24:27], "little")
        h = 1 + int.from_bytes(d[27:30], "little")
        return w, h
    if kind == b"VP8L" and d[20] == 0x2F:
        b = int.from_bytes(d[21:25], "little")
        return (b & 0x3FFF) + 1, ((b >> 14) & 0x3FFF) + 1
    if kind == b"VP8 " and d[23:26] == b"\x9d\x01\x2a":
        w, h = struct.unpack_from("<HH", d, 26)
        return w & 0x3FFF, h & 0x3FFF
    return None


def _exr(d: bytes):
    if d[:4] != b"\x76\x2f\x31\x01":
        return None
    i = 8
    while i < len(d):
        end = d.find(b"\0", i)
        if end < 0 or end == i:
            return None
        name = d[i:end]
        tend = d.find(b"\0", end + 1)
        if tend < 0 or tend + 5 > len(d):
            return None
        size = struct.unpack_from("<i", d, tend + 1)[0]
        val = tend + 5
        if name == b"dataWindow" and size == 16 and val + 16 <= len(d):
            x0, y0, x1, y1 = struct.unpack_from("<iiii", d, val)
            return max(0, x1 - x0 + 1), max(0, y1 - y0 + 1)
        if size < 0:
            return None
        i = val + size
    return None


def image_size(data: bytes) -> Optional[tuple]:
    """(width, height) from an image's first bytes, or None (unknown format, damaged or too short)."""
    for f in (_png, _jpeg, _gif, _bmp, _webp, _exr):
        try:
            wh = f(data)
        except (struct.error, IndexError, ValueError):
            wh = None
        if wh is not None:
            return int(wh[0]), int(wh[1])
    return None


def _tiff(fh) -> Optional[tuple]:
    fh.seek(0)
    head = fh.read(16)
    if head[:4] in (b"II*\0", b"MM\0*"):
        e = "<" if head[:2] == b"II" else ">"
        off = struct.unpack_from(e + "I", head, 4)[0]
        cnt_fmt, ent_size, big = "H", 12, False
    elif head[:4] in (b"II+\0", b"MM\0+"):
        e = "<" if head[:2] == b"II" else ">"
        off = struct.unpack_from(e + "Q", head, 8)[0]
        cnt_fmt, ent_size, big = "Q", 20, True
    else:
        return None
    fh.seek(off)
    raw = fh.read(struct.calcsize(cnt_fmt))
    n = struct.unpack(e + cnt_fmt, raw)[0]
    if n > 4096:
        return None
    ents = fh.read(n * ent_size)
    w = h = None
    for k in range(n):
        ent = ents[k * ent_size:(k + 1) * ent_size]
        tag, typ = struct.unpack_from(e + "HH", ent, 0)
        vo = 12 if big else 8
        if typ == 3:
            val = struct.unpack_from(e + "H", ent, vo)[0]
        elif typ == 4:
            val = struct.unpack_from(e + "I", ent, vo)[0]
        elif typ == 16 and big:
            val = struct.unpack_from(e + "Q", ent, vo)[0]
        else:
            continue
        if tag == 256:
            w = val
        elif tag == 257:
            h = val
    return (int(w), int(h)) if w is not None and h is not None else None


def file_image_size(path) -> Optional[tuple]:
    """(width, height) of an image file from its header, or None; OSError when it cannot be read."""
    with open(path, "rb") as fh:
        head = fh.read(HEAD_BYTES)
        if head[:4] in (b"II*\0", b"MM\0*", b"II+\0", b"MM\0+"):
            try:
                return _tiff(fh)
            except (struct.error, OverflowError, OSError, ValueError):
                return None
        if head[:4] == b"\x76\x2f\x31\x01":
            head += fh.read(EXR_HEAD_BYTES - len(head))
    return image_size(head)
