"""Atomic file and folder writes: readers never see a half-written output.

Files are written to a temporary sibling (same folder, so ``os.replace`` is an atomic rename
on one filesystem), flushed and fsync'ed, then renamed over the target.  On any exception the
temporary is deleted and the target is left as it was.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import uuid

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_dir", "jsonable"]


def _tmp_name(path: str, suffix: str = "") -> str:
    folder, base = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{base}.{uuid.uuid4().hex[:12]}.tmp{suffix}")


def _remove(p: str) -> None:
    try:
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        elif os.path.lexists(p):
            os.remove(p)
    except OSError:
        pass


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temp path (str) next to ``path``; on success it is renamed onto ``path``, else deleted.

    The caller writes the temp file itself (any library).  Parent folders are created.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = _tmp_name(path)
    try:
        yield tmp
        if not os.path.exists(tmp):
            raise FileNotFoundError(f"atomic write of {path}: nothing was written to the temporary file")
        _fsync_file(tmp)
        os.replace(tmp, path)
        _fsync_dir(folder)
    except BaseException:
        _remove(tmp)
        raise


def _fsync_file(p: str) -> None:
    """Best-effort fsync of a file or folder (errors ignored)."""
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_dir(folder: str) -> None:
    if os.name == "posix":  # folders cannot be opened for fsync elsewhere
        _fsync_file(folder)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write bytes to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> None:
    """Write text to ``path`` atomically (UTF-8, newlines as given)."""
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path, obj, indent: int = 2) -> None:
    """Write ``obj`` as JSON atomically; numpy scalars/arrays become numbers/lists; NaN refused."""
    text = json.dumps(obj, indent=indent, default=_json_default, allow_nan=False, sort_keys=False)
    atomic_write_text(path, text + "\n")


def jsonable(obj, finite: bool = False):
    """``obj`` in plain JSON types: dict keys as str, tuples as lists, numpy arrays and scalars as lists and
    numbers, anything else as its str; ``finite``: NaN and infinities become None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v, finite) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, finite) for v in obj]
    if hasattr(obj, "tolist") and type(obj).__module__ == "numpy":  # arrays and numpy scalars
        return jsonable(obj.tolist(), finite)
    if isinstance(obj, float):
        return None if finite and not math.isfinite(obj) else obj
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    return str(obj)


def _json_default(o):
    try:
        import numpy as np
    except ImportError:  # pragma: no cover
        np = None
    if np is not None:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    if hasattr(o, "__fspath__"):
        return os.fspath(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


@contextlib.contextmanager
def atomic_dir(path, overwrite: bool = True):
    """Yield a temp folder (str) next to ``path``; on success it replaces ``path`` as a whole.

    An existing ``path`` is moved aside first and deleted only after the new folder is in
    place (when ``overwrite``; otherwise FileExistsError).  On failure the temp folder is
    deleted and ``path`` is untouched.
    """
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(path)
    tmp = _tmp_name(path)
    os.mkdir(tmp)  # default permissions (umask), unlike tempfile.mkdtemp's 0o700
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    old = None
    try:
        if os.path.lexists(path):
            if not os.path.isdir(path) or os.path.islink(path):
                raise FileExistsError(f"{path} exists and is not a folder")
            old = _tmp_name(path, ".old")
            os.replace(path, old)
        os.replace(tmp, path)
    except BaseException:
        if old is not None and not os.path.exists(path):
            os.replace(old, path)
            old = None
        _remove(tmp)
        raise
    finally:
        if old is not None:
            _remove(old)
    _fsync_dir(parent)
