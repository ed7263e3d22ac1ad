"""Stage checkpoints: records saved as .npz under a content key, so a killed run resumes.

A checkpoint's key hashes everything its stage depends on (inputs and settings), so a
changed input or setting never reuses a stale result.  Files are written atomically;
only numpy arrays and JSON are stored (no pickle): loading never executes code.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Optional

import numpy as np

from .io.atomic import atomic_path, jsonable
from .records import Motion, Rig, VertexMotion


def content_key(*parts) -> str:
    """Short sha256 over arrays, dataclasses, dicts and scalars (order-sensitive)."""
    h = hashlib.sha256()

    def feed(x):
        if x is None:
            h.update(b"<none>")
        elif isinstance(x, np.ndarray):
            h.update(str((x.dtype.str, x.shape)).encode())
            h.update(np.ascontiguousarray(x).tobytes())
        elif dataclasses.is_dataclass(x) and not isinstance(x, type):
            h.update(type(x).__name__.encode())
            for f in dataclasses.fields(x):
                h.update(f.name.encode())
                feed(getattr(x, f.name))
        elif isinstance(x, dict):
            for k in sorted(x, key=str):
                h.update(str(k).encode())
                feed(x[k])
        elif isinstance(x, (list, tuple)):
            h.update(f"<seq{len(x)}>".encode())
            for v in x:
                feed(v)
        else:
            h.update(repr(x).encode())

    for p in parts:
        feed(p)
    return h.hexdigest()[:20]


def _save_npz(path: Path, arrays: dict, meta: dict) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)


def _load_npz(path: Path):
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(bytes(z["__meta__"]).decode())
        return {k: z[k] for k in z.files if k != "__meta__"}, meta


def save_rig(path, rig: Rig) -> None:
    arrays = {"parents": rig.parents, "rest": rig.rest, "skin_index": rig.skin_index, "skin_weight": rig.skin_weight}
    if rig.tails is not None:
        arrays["tails"] = rig.tails
    _save_npz(Path(path), arrays, {"kind": "rig", "names": rig.names, "meta": jsonable(rig.meta)})


def load_rig(path) -> Rig:
    a, meta = _load_npz(Path(path))
    return Rig(meta["names"], a["parents"], a["rest"], a["skin_index"], a["skin_weight"], a.get("tails"),
               meta.get("meta", {}))


def save_motion(path, motion: Motion, report: Optional[dict] = None) -> None:
    _save_npz(Path(path), {"rotations": motion.rotations, "translations": motion.translations},
              {"kind": "motion", "fps": motion.fps, "names": motion.names, "name": motion.name,
               "report": jsonable(report or {})})


def load_motion(path) -> tuple[Motion, dict]:
    a, meta = _load_npz(Path(path))
    return Motion(meta["fps"], a["rotations"], a["translations"], meta.get("names"), meta.get("name", "AnimaMimic")), \
        meta.get("report", {})


def save_vertex_motion(path, vm: VertexMotion, report: Optional[dict] = None) -> None:
    _save_npz(Path(path), {"positions": vm.positions}, {"kind": "vertex_motion", "fps": vm.fps, "name": vm.name,
                                                          "report": jsonable(report or {})})


def load_vertex_motion(path) -> tuple[VertexMotion, dict]:
    a, meta = _load_npz(Path(path))
    return VertexMotion(meta["fps"], a["positions"], meta.get("name", "AnimaMimicCache")), meta.get("report", {})
