"""Stage checkpoints: records saved as .npz under a content key, so a killed run resumes.

A checkpoint's key hashes everything its stage depends on (inputs and settings), so a
changed input or setting never reuses a stale result.  Files are written atomically;
only numpy arrays and JSON are stored (no pickle): loading never executes code.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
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


class Stage1Progress:
    """Stage 1's state inside the stage (parameters, Adam moments, best-so-far, loss curve), saved every
    ``every`` iterations of the rendered phase so that a killed run continues instead of restarting.

    Saved only at iterations where the track-visibility update is due (it is recomputed from the saved
    parameters, so a resumed run takes the same steps as an uninterrupted one).  Arrays in .npz, the
    rest as JSON: nothing is unpickled.  ``clear()`` once the stage's final checkpoint is written.
    """

    def __init__(self, path, every: int = 25):
        self.path, self.every = Path(path), int(every)

    def due(self, i: int, start: int, occ_every: int) -> bool:
        return self.every > 0 and i > start and i % self.every == 0 and (occ_every <= 0 or i % occ_every == 0)

    def save(self, i, params, adam, best, curve, state, warnings) -> None:
        arrays = {"rot6d": _np(params[0]), "trans": _np(params[1]), "best_rot6d": _np(best[1][0]),
                  "best_trans": _np(best[1][1])}
        moments = {}
        for k, st in adam["state"].items():
            for name, v in st.items():
                arrays[f"adam_{k}_{name}"] = _np(v)
                moments.setdefault(str(k), []).append(name)
        meta = {"kind": "stage1_progress", "i": int(i), "adam_groups": jsonable(adam["param_groups"]),
                "adam_moments": moments, "best": [_finite_or_none(best[0]), int(best[2]), jsonable(best[3])],
                "curve": jsonable(curve), "state": jsonable(state), "warnings": jsonable(warnings)}
        _save_npz(self.path, arrays, meta)

    def load(self) -> Optional[dict]:
        """The saved state (torch tensors on the CPU), or None when there is none or it is unreadable."""
        import math

        import torch

        if not self.path.is_file():
            return None
        try:
            a, meta = _load_npz(self.path)
            if meta.get("kind") != "stage1_progress":
                return None
            state = {int(k): {n: torch.from_numpy(a[f"adam_{k}_{n}"]) for n in names}
                     for k, names in meta["adam_moments"].items()}
            adam = {"state": state, "param_groups": meta["adam_groups"]}
            b = meta["best"]
            best = (math.inf if b[0] is None else float(b[0]),
                    (torch.from_numpy(a["best_rot6d"]), torch.from_numpy(a["best_trans"])), int(b[1]), b[2])
            return {"i": int(meta["i"]), "params": (torch.from_numpy(a["rot6d"]), torch.from_numpy(a["trans"])),
                    "adam": adam, "best": best, "curve": list(meta["curve"]), "state": dict(meta["state"]),
                    "warnings": list(meta["warnings"])}
        except (OSError, ValueError, KeyError, TypeError, IndexError):
            return None

    def clear(self) -> None:
        try:
            self.path.unlink()
        except OSError:
            pass


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)


def _finite_or_none(x):
    x = float(x)
    return x if np.isfinite(x) else None
