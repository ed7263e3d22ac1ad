"""Skinning-artifact measures for the benchmark: triangle-area distortion and self-intersections.

* Area distortion: mean over frames and selected faces of ``|log(A_t / A_rest)|`` (0 for
  an area-preserving motion; log so shrinking and stretching count alike).  Linear blend
  skinning loses area/volume where weights blend (candy wrapper, collapsing elbows), so
  ``blend_faces`` selects faces whose vertices are all shared between bones (max weight
  below a threshold) as the region "near joints".
* Self-intersections: the number of pairs of triangles, sharing no vertex, that cross.
  Broad phase: bounding spheres (centroid, farthest corner) via a KD-tree; narrow phase:
  every edge of one triangle against the other triangle (Moller-Trumbore, both ways,
  vectorised).  Approximate: coplanar overlaps and touching contacts are not counted.
"""
from __future__ import annotations

import numpy as np


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(..., F) triangle areas of vertices (..., V, 3)."""
    t = vertices[..., faces, :]
    return 0.5 * np.linalg.norm(np.cross(t[..., 1, :] - t[..., 0, :], t[..., 2, :] - t[..., 0, :]), axis=-1)


def blend_faces(rig, faces: np.ndarray, threshold: float = 0.9) -> np.ndarray:
    """(F,) bool: faces whose three vertices all have max skin weight below ``threshold``."""
    W = rig.dense_weights()
    blended = np.nan_to_num(W).max(1) < threshold
    return blended[faces].all(1)


def area_distortion(vertices: np.ndarray, rest: np.ndarray, faces: np.ndarray, face_mask=None) -> float:
    """Mean |log(A_t / A_rest)| over frames (T, V, 3) and the faces in ``face_mask`` (all if None)."""
    a0 = triangle_areas(np.asarray(rest, np.float64), faces)
    at = triangle_areas(np.asarray(vertices, np.float64), faces)
    ok = a0 > 1e-12 * max(a0.max(), 1e-30)
    if face_mask is not None:
        ok &= np.asarray(face_mask, bool)
    if not ok.any():
        return 0.0
    r = np.maximum(at[..., ok], 1e-30) / a0[ok]
    return float(np.abs(np.log(r)).mean())


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...) dot products over the last axis of length 3 (component arithmetic: numpy's reductions over an axis of
    three are several times slower, in the same order of summation)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _norm(a: np.ndarray) -> np.ndarray:
    """(...) Euclidean norms over the last axis of length 3."""
    return np.sqrt(_dot(a, a))


def _corner_bounds(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((K, 3) min, (K, 3) max) of triangles' (K, 3, 3) corners."""
    return (np.minimum(np.minimum(tri[:, 0], tri[:, 1]), tri[:, 2]),
            np.maximum(np.maximum(tri[:, 0], tri[:, 1]), tri[:, 2]))


def _segment_hits(p0, p1, tri, depth: float = 0.0, eps=1e-12):
    """(K,) bool: segments p0 -> p1 (K, 3) cross triangles tri (K, 3, 3), both ends beyond ``depth`` of its plane."""
    d = p1 - p0
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pv = np.cross(d, e2)
    det = _dot(e1, pv)
    good = np.abs(det) > eps * _norm(e1) * _norm(e2) * _norm(d)
    inv = 1.0 / np.where(good, det, 1.0)
    tv = p0 - tri[:, 0]
    u = _dot(tv, pv) * inv
    q = np.cross(tv, e1)
    v = _dot(d, q) * inv
    t = _dot(e2, q) * inv
    tol = 1e-9  # strict: touching at a vertex / along an edge is not a crossing
    hit = good & (u > tol) & (v > tol) & (u + v < 1 - tol) & (t > tol) & (t < 1 - tol)
    if depth > 0:  # (near-)coplanar overlaps flip with rounding: a crossing must go deeper than that
        n = np.cross(e1, e2)
        n /= np.maximum(_norm(n)[:, None], 1e-300)
        h0, h1 = _dot(tv, n), _dot(p1 - tri[:, 0], n)
        hit &= np.minimum(np.abs(h0), np.abs(h1)) > depth
    return hit


def pair_keys(pairs: np.ndarray, n_faces: int) -> np.ndarray:
    """(P,) one integer per face pair (i, j) of a mesh with ``n_faces`` faces."""
    return pairs[:, 0] * n_faces + pairs[:, 1]


def one_side(P: np.ndarray, Q: np.ndarray, rel: float = 1e-9) -> np.ndarray:
    """(K,) bool: all three corners of triangles Q (K, 3, 3) lie strictly on one side of P's plane (beyond a margin)."""
    n = np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0])
    dq = Q - P[:, None, 0]
    d = _dot(dq, n[:, None])  # (K, 3)
    ld = _norm(dq)
    m = rel * _norm(n) * np.maximum(np.maximum(ld[:, 0], ld[:, 1]), ld[:, 2])
    above = (d[:, 0] > m) & (d[:, 1] > m) & (d[:, 2] > m)
    below = (d[:, 0] < -m) & (d[:, 1] < -m) & (d[:, 2] < -m)
    return above | below


def candidate_pairs(vertices: np.ndarray, faces: np.ndarray, only: np.ndarray | None = None,
                    pad: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) face pairs i < j with overlapping bounding spheres and no shared vertex (with ``only`` (F,) bool: just
    the pairs with at least one of those faces; with ``pad`` (F,): each sphere's radius grown by that much, so the
    pairs cover every pose whose vertices lie within their faces' pad of these).

    Pairs of ordinary faces (sphere radius up to the 99th percentile r99) come from one
    KD-tree self-join within 2 r99; pairs with one of the few larger faces from a ball query
    around each of those, so one huge face does not widen the search for all the others.
    With ``only``, ball queries around those faces find the same pairs.
    """
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    c = (tri[:, 0] + tri[:, 1] + tri[:, 2]) / 3.0
    rc = _norm(tri - c[:, None])
    r = np.maximum(np.maximum(rc[:, 0], rc[:, 1]), rc[:, 2])
    if pad is not None:
        r = r + pad
    if len(faces) < 2:
        return np.zeros((0, 2), np.int64)
    tree = cKDTree(c)
    r99 = float(np.percentile(r, 99))
    if only is not None:
        parts, big = [], np.nonzero(np.asarray(only, bool))[0]  # every pair of a chosen face: around each
    else:
        parts, big = [tree.query_pairs(2.0 * r99, output_type="ndarray").astype(np.int64).reshape(-1, 2)], \
            np.nonzero(r > r99)[0]
    if len(big):
        lists = tree.query_ball_point(c[big], r[big] + r.max())
        counts = np.fromiter((len(x) for x in lists), np.int64, len(lists))
        parts.append(np.stack([np.repeat(big, counts), np.concatenate([np.asarray(x, np.int64) for x in lists])], 1))
    if not parts:
        return np.zeros((0, 2), np.int64)
    ij = np.concatenate(parts, 0)
    i, j = np.minimum(ij[:, 0], ij[:, 1]), np.maximum(ij[:, 0], ij[:, 1])
    keep = (i < j) & (_norm(c[i] - c[j]) <= r[i] + r[j])
    key = np.unique(i[keep] * len(faces) + j[keep])
    i, j = np.divmod(key, len(faces))
    fi, fj = faces[i], faces[j]
    shared = np.zeros(len(i), bool)
    for a in range(3):
        for b in range(3):
            shared |= fi[:, a] == fj[:, b]
    return np.stack([i[~shared], j[~shared]], 1)


CONTACT_DEPTH = 1e-5  # of the bounding-box diagonal: shallower "crossings" are contact (and rounding)


def crossing_pairs(vertices: np.ndarray, faces: np.ndarray, chunk: int = 200000,
                   contact: float = CONTACT_DEPTH, only: np.ndarray | None = None,
                   candidates: np.ndarray | None = None) -> np.ndarray:
    """(P, 2) face pairs i < j (sharing no vertex) that cross deeper than ``contact`` x the diagonal, of one mesh
    (V, 3); with ``only`` (F,) bool, just the pairs with at least one of those faces.  ``candidates`` (sorted by
    :func:`pair_keys`, e.g. ``candidate_pairs`` of a nearby pose with a ``pad``) replaces the broad phase; any
    superset of the crossing pairs gives the same result.

    An edge counts as crossing a triangle when it passes through it with both ends farther than
    that from its plane: coplanar overlapping pieces (common in generated and low-poly meshes)
    otherwise flip between crossing and not with float rounding (Horse: 28 -> 1272 pairs a
    frame under 1e-7 relative noise).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    depth = contact * float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0
    if candidates is None:
        pairs = candidate_pairs(v, f, only)
    else:
        pairs = np.asarray(candidates, np.int64).reshape(-1, 2)
        if only is not None:
            only = np.asarray(only, bool)
            pairs = pairs[only[pairs[:, 0]] | only[pairs[:, 1]]]
    out = []
    for s in range(0, len(pairs), chunk):
        pc = pairs[s:s + chunk]
        A, B = v[f[pc[:, 0]]], v[f[pc[:, 1]]]
        (amin, amax), (bmin, bmax) = _corner_bounds(A), _corner_bounds(B)
        box = (amin <= bmax) & (bmin <= amax)
        near = box[:, 0] & box[:, 1] & box[:, 2]  # bounding boxes overlap
        near[near] = ~(one_side(A[near], B[near]) | one_side(B[near], A[near]))  # the rest cannot cross
        pc, A, B = pc[near], A[near], B[near]
        hit = np.zeros(len(pc), bool)
        for a, b in ((0, 1), (1, 2), (2, 0)):
            hit |= _segment_hits(A[:, a], A[:, b], B, depth)
            hit |= _segment_hits(B[:, a], B[:, b], A, depth)
        out.append(pc[hit])
    return np.concatenate(out, 0) if out else np.zeros((0, 2), np.int64)


def self_intersections(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of crossing triangle pairs (sharing no vertex) of one mesh (V, 3)."""
    return len(crossing_pairs(vertices, faces))


def self_intersections_per_frame(vertices: np.ndarray, faces: np.ndarray) -> list:
    """Self-intersection count of every frame of (T, V, 3)."""
    return [self_intersections(x, faces) for x in np.asarray(vertices)]


def mean_self_intersections(vertices: np.ndarray, faces: np.ndarray, every: int = 1) -> float:
    """Mean self-intersection count over every ``every``-th frame of (T, V, 3) (0 for no frames)."""
    counts = self_intersections_per_frame(np.asarray(vertices)[::max(1, int(every))], faces)
    return float(np.mean(counts)) if len(counts) else 0.0
