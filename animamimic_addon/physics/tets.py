"""Tetrahedral meshes: pytetwild tetrahedralisation, regular box grids, surface embedding.

pytetwild quirks handled here (see shared/research/stack.md §3): ``import pytetwild``
needs pyvista only for an accessor, so a stub module is registered first; fTetWild's tets
have the opposite orientation, so ``vtk_ordering=True``; it writes
``__tracked_surface.stl`` into the CWD, so it runs inside a temporary directory; and it is
non-deterministic (tet counts vary run to run, even single-threaded and without optimisation).

Repeatability: ``tetrahedralize`` caches its result under a content hash of the input surface and
every setting (``tet_cache_dir()``: ``$ANIMAMIMIC_TET_CACHE``, else ``$XDG_CACHE_HOME/animamimic/tets``
or ``~/.cache/animamimic/tets``; ``ANIMAMIMIC_TET_CACHE=off`` disables it), so identical input gives
the identical tet mesh, and stage 2 the identical result and keep decision.  The same asset loaded on
another machine can differ in the last bit of a few coordinates (node transforms multiplied by another
CPU's SIMD kernels), so an entry is named by the faces and settings (exact) and a coarse rounding of the
vertices, and holds the vertices it was made from: a surface within ``CACHE_TOLERANCE`` x its bounding
box diagonal of an entry's uses that entry (a cache filled on one machine serves another).
"""
from __future__ import annotations

import os
import sys
import tempfile
import threading
import types

import numpy as np

from ..errors import InputError

MAX_FACES = 20000  # surfaces above this are decimated before tetrahedralisation
_CWD_LOCK = threading.Lock()
TET_CACHE_VERSION = 2
CACHE_TOLERANCE = 1e-6  # x bbox diagonal: surfaces this close share a cache entry


def tet_cache_dir() -> str:
    """Folder of the content-hashed tet cache ('' = off)."""
    env = os.environ.get("ANIMAMIMIC_TET_CACHE")
    if env is not None:
        return "" if env.strip().lower() in ("", "off", "0", "none") else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "animamimic", "tets")


def _cache_paths(cache: str, V: np.ndarray, Fc: np.ndarray, settings: tuple, diag: float) -> tuple[str, str]:
    """(the entry's path, a glob of every entry with the same faces and settings) for surface ``V``, ``Fc`` of
    bounding-box diagonal ``diag``."""
    from ..checkpoint import content_key

    topo = content_key(f"tets-v{TET_CACHE_VERSION}", V.shape, Fc, *settings)
    coarse = content_key(np.round(V / (1e-3 * diag)).astype(np.int64))
    return os.path.join(cache, f"tets-{topo}-{coarse}.npz"), os.path.join(cache, f"tets-{topo}-*.npz")


def _cache_find(path: str, pattern: str, V: np.ndarray, diag: float):
    """The cached (tet_verts, tets) of the entry at ``path`` or else of any entry matching ``pattern``, made from
    vertices within ``CACHE_TOLERANCE`` x ``diag`` of ``V``; None if there is none."""
    import glob

    tol = CACHE_TOLERANCE * diag
    for p in [path] + sorted(set(glob.glob(pattern)) - {path}):
        if os.path.isfile(p):
            hit = _cache_load(p, V, tol)
            if hit is not None:
                return hit
    return None


def _cache_load(path: str, source: np.ndarray | None = None, tol: float = 0.0):
    try:
        with np.load(path, allow_pickle=False) as z:
            tv, tt = np.asarray(z["verts"], np.float64), np.asarray(z["tets"], np.int64)
            made_from = np.asarray(z["source"], np.float64) if source is not None else None
    except (OSError, KeyError, ValueError, EOFError):
        return None
    if made_from is not None and (made_from.shape != source.shape or np.abs(made_from - source).max() > tol):
        return None
    if tv.ndim != 2 or tv.shape[1] != 3 or tt.ndim != 2 or tt.shape[1] != 4 or not len(tt):
        return None
    if tt.min() < 0 or tt.max() >= len(tv) or not np.all(np.isfinite(tv)) or not np.all(tet_volumes(tv, tt) > 0):
        return None
    return tv, tt


def _cache_save(path: str, tv: np.ndarray, tt: np.ndarray, source: np.ndarray) -> None:
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
        with open(tmp, "wb") as fh:
            np.savez(fh, verts=tv, tets=tt, source=source)
        os.replace(tmp, path)
    except OSError:
        pass  # a cache that cannot be written only costs repeatability


def tet_volumes(verts: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M,) signed volumes (v1 - v0) . ((v2 - v0) x (v3 - v0)) / 6."""
    p = np.asarray(verts, np.float64)[tets]
    return np.einsum("ij,ij->i", p[:, 1] - p[:, 0], np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6.0


def _import_pytetwild():
    sys.modules.setdefault("pyvista", types.ModuleType("pyvista"))
    import pytetwild

    return pytetwild


def compact(verts: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no tet references and renumber."""
    used = np.unique(tets)
    remap = -np.ones(len(verts), np.int64)
    remap[used] = np.arange(len(used))
    return np.ascontiguousarray(verts[used]), remap[tets]


def tetrahedralize(mesh, edge_length_fac: float = 0.08, *, max_faces: int = MAX_FACES, threads: int = 0,
                   optimize: bool = True, envelope: float = 2e-3) -> tuple[np.ndarray, np.ndarray]:
    """(tet_verts (N, 3) float64, tets (M, 4) int64, all positive volumes) of a records.Mesh.

    Surfaces with more than ``max_faces`` faces are decimated first (fast_simplification).
    ``envelope`` is fTetWild's epsilon: how far (fraction of the bbox diagonal) the tet mesh's
    boundary may stray from the surface; detailed or many-piece surfaces need many small tets
    to stay within a tight one.
    Raises InputError when the mesh is empty or fTetWild fails / returns nothing usable.
    """
    V = np.asarray(mesh.vertices, np.float64)
    Fc = np.asarray(mesh.faces, np.int64)
    name = f"mesh {getattr(mesh, 'name', 'mesh')!r}"
    if V.shape[0] < 4 or Fc.shape[0] < 4:
        raise InputError(name, "needs at least 4 vertices and 4 faces to tetrahedralise")
    if not np.all(np.isfinite(V)):
        raise InputError(name, "has non-finite vertex coordinates")
    if not (0.0 < edge_length_fac < 1.0):
        raise InputError("stage2.edge_length_fac", f"must be in (0, 1), got {edge_length_fac}")
    if not (0.0 < envelope < 0.1):
        raise InputError("stage2.envelope", f"must be in (0, 0.1), got {envelope}")
    cache = tet_cache_dir()
    settings = (float(edge_length_fac), float(envelope), bool(optimize), int(max_faces), _pytetwild_version())
    diag = float(np.linalg.norm(V.max(0) - V.min(0))) or 1.0
    path, pattern = _cache_paths(cache, V, Fc, settings, diag) if cache else ("", "")
    hit = _cache_find(path, pattern, V, diag) if path else None
    if hit is not None:
        return hit
    tv, tt = _tetrahedralize(V, Fc, name, edge_length_fac, max_faces, threads, optimize, envelope)
    if path:
        _cache_save(path, tv, tt, V)
    return tv, tt


def _pytetwild_version() -> str:
    try:
        from importlib.metadata import version

        return version("pytetwild")
    except Exception:  # noqa: BLE001 - unknown version: still a stable key
        return "?"


def _tetrahedralize(V, Fc, name, edge_length_fac, max_faces, threads, optimize, envelope):
    if Fc.shape[0] > max_faces:
        import fast_simplification

        V, Fc = fast_simplification.simplify(V.astype(np.float32), Fc.astype(np.int32),
                                             target_reduction=1.0 - max_faces / Fc.shape[0])
        V, Fc = np.asarray(V, np.float64), np.asarray(Fc, np.int64)
    ptw = _import_pytetwild()
    with _CWD_LOCK, tempfile.TemporaryDirectory(prefix="animamimic-tetwild-") as tmp:
        old = os.getcwd()
        os.chdir(tmp)
        try:
            tv, tt = ptw.tetrahedralize(V, Fc.astype(np.int32), edge_length_fac=float(edge_length_fac),
                                        optimize=optimize, epsilon=float(envelope), num_threads=int(threads),
                                        quiet=True, vtk_ordering=True)
        except Exception as e:  # noqa: BLE001 - any fTetWild failure becomes one user-facing line
            raise InputError(name, f"tetrahedralisation failed ({type(e).__name__}: {e})") from None
        finally:
            os.chdir(old)
    tv, tt = np.asarray(tv, np.float64), np.asarray(tt, np.int64)
    if tt.ndim != 2 or tt.shape[0] == 0:
        raise InputError(name, "tetrahedralisation produced no tets (is the mesh a closed volume?)")
    tv, tt = compact(tv, tt)
    vol = tet_volumes(tv, tt)
    if (vol < 0).all():
        tt = tt[:, [0, 2, 1, 3]]
        vol = -vol
    scale = float(np.linalg.norm(tv.max(0) - tv.min(0))) ** 3
    keep = vol > 1e-14 * scale
    if keep.sum() < tt.shape[0]:
        tv, tt = compact(tv, tt[keep])
    if tt.shape[0] == 0 or not np.all(tet_volumes(tv, tt) > 0):
        raise InputError(name, "tetrahedralisation produced inverted or degenerate tets")
    return tv, tt


def box_tets(shape=(2, 2, 2), lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Regular grid of (nx, ny, nz) cubes over [lo, hi], 6 positive tets per cube (Kuhn split)."""
    nx, ny, nz = (int(s) for s in shape)
    g = np.stack(np.meshgrid(*[np.linspace(lo[d], hi[d], n + 1) for d, n in enumerate((nx, ny, nz))],
                             indexing="ij"), -1).reshape(-1, 3)

    def vid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = (a.reshape(-1) for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"))
    c = np.stack([vid(i + a, j + b, k + d) for a in (0, 1) for b in (0, 1) for d in (0, 1)], -1)  # (C, 8)
    # corner code = 4a + 2b + d; Kuhn: every monotone path 0 -> 7 through one axis at a time
    paths = [(0, 4, 6, 7), (0, 4, 5, 7), (0, 2, 6, 7), (0, 2, 3, 7), (0, 1, 5, 7), (0, 1, 3, 7)]
    tets = np.concatenate([c[:, list(p)] for p in paths], 0)
    vol = tet_volumes(g, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    return g.astype(np.float64), tets.astype(np.int64)


def barycentric(points: np.ndarray, tet_corners: np.ndarray) -> np.ndarray:
    """(..., 4) barycentrics of points (..., 3) in tets (..., 4, 3) (extrapolated outside)."""
    D = np.stack([tet_corners[..., 1, :] - tet_corners[..., 0, :], tet_corners[..., 2, :] - tet_corners[..., 0, :],
                  tet_corners[..., 3, :] - tet_corners[..., 0, :]], -1)
    l123 = np.linalg.solve(D, (points - tet_corners[..., 0, :])[..., None])[..., 0]
    return np.concatenate([1.0 - l123.sum(-1, keepdims=True), l123], -1)


def embed(surface_vertices: np.ndarray, tet_verts: np.ndarray, tets: np.ndarray, k: int = 16,
          chunk: int = 65536) -> tuple[np.ndarray, np.ndarray]:
    """(tet_index (V,) int64, bary (V, 4) float64) so that point = sum bary * tet corners.

    Candidates are the ``k`` tets with the nearest centroids; the one whose smallest
    barycentric is largest wins (the containing tet when there is one).  A point outside
    every candidate keeps that tet with *extrapolated* barycentrics (some negative, summing
    to 1): the rest position is still reproduced exactly and the point follows the tet's
    affine map.  Barycentrics are not clamped, because clamping would move surface points
    that fTetWild's envelope left slightly outside the tet mesh.
    """
    from scipy.spatial import cKDTree

    P = np.asarray(surface_vertices, np.float64)
    X = np.asarray(tet_verts, np.float64)
    T = np.asarray(tets, np.int64)
    cent = X[T].mean(1)
    k = int(min(k, T.shape[0]))
    tree = cKDTree(cent)
    idx_out = np.empty(len(P), np.int64)
    bary_out = np.empty((len(P), 4), np.float64)
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk]
        _, cand = tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        b = barycentric(np.repeat(p[:, None], k, 1), X[T[cand]])  # (n, k, 4)
        score = b.min(-1)
        best = score.argmax(1)
        r = np.arange(len(p))
        idx_out[s:s + chunk] = cand[r, best]
        bary_out[s:s + chunk] = b[r, best]
    return idx_out, bary_out


def embedded_positions(x, tets, tet_index, bary):
    """Surface points (..., V, 3) from tet vertex positions (..., N, 3): sum_c bary_c x[tets[tet_index, c]]."""
    corners = tets[tet_index]  # (V, 4)
    return (x[..., corners, :] * bary[..., None]).sum(-2)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(F, 3) outward-oriented boundary triangles of a positively oriented tet mesh."""
    t = np.asarray(tets, np.int64)
    # faces opposite each corner, ordered so the normal points away from that corner
    f = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]], 0)
    key = np.sort(f, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return f[cnt[inv.reshape(-1)] == 1]
