"""Crossing guard: stage 2 adds no self-intersection that skinning does not have.

The simulation has no contact handling, so its displacement can push one part of the surface
through another (a soft belly into a thigh, a jaw through the teeth).  Per frame, every crossing
triangle pair that the skinned surface does not have is found (``metrics.crossing_pairs``); the
displacement from skinning is removed on those faces' vertices and faded back in over ``rings``
rings of neighbours and ``frames`` frames either side (so nothing pops), and the changed frames
are checked again, up to ``rounds`` times; a frame still crossing after that becomes skinning's,
with the same fade over the frames either side.
Vertices are welded by position first, so split seams (UV, flat shading) never open.

The silhouette hold (``silhouette_hold``) scales the same displacement, with the same fade, so
that no vertex crosses the input view's rendered silhouette contour: the reference frames pin
that outline down and stage 1 fitted it.  ``revert_where`` is the loop itself, over any fault
checks: new crossings (``new_crossings``), input-view pixels whose silhouette changed
(``changed_silhouette``) and frames whose colours moved away from the video (``worse_shading``).
"""
from __future__ import annotations

import numpy as np

from ..rig.skin import weld
from . import metrics as PM


def vertex_adjacency(faces: np.ndarray, n: int):
    """(n, n) sparse boolean adjacency of the vertices of triangles (F, 3)."""
    import scipy.sparse as sp

    f = np.asarray(faces, np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    return sp.csr_matrix((np.ones(len(i), bool), (i, j)), shape=(n, n))


def welded_adjacency(rest: np.ndarray, faces: np.ndarray):
    """(weld id (V,), welded vertex count n, (n, n) adjacency): weights live on vertices welded by rest position."""
    wid = weld(np.asarray(rest, np.float64))[1]
    n = int(wid.max()) + 1 if len(wid) else 0
    return wid, n, vertex_adjacency(wid[np.asarray(faces, np.int64)], n)


def fade(hit: np.ndarray, adjacency, rings: int, frames: int) -> np.ndarray:
    """(T, n) removal weight: ``hit`` (T, n; bool or in [0, 1]) spread with a linear fall-off over ``rings`` rings
    and ``frames`` frames."""
    out = hit.astype(np.float64)
    if rings > 0:
        i, j = adjacency.nonzero()
        reach = out.T.copy()  # (n, T): the largest weight within k rings
        for k in range(1, rings + 1):
            grown = reach.copy()
            np.maximum.at(grown, i, reach[j])
            reach = grown
            out = np.maximum(out, (1.0 - k / (rings + 1)) * reach.T)
    spread = out.copy()
    for s in range(1, frames + 1):
        w = 1.0 - s / (frames + 1)
        spread[s:] = np.maximum(spread[s:], w * out[:-s])
        spread[:-s] = np.maximum(spread[:-s], w * out[s:])
    return spread


def along_rays(disp: np.ndarray, points: np.ndarray, eye) -> np.ndarray:
    """(..., 3) the part of each displacement along the camera ray from ``eye`` through its point
    (invisible in that view)."""
    r = points - np.asarray(eye, np.float64)
    r /= np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-300)
    return (disp * r).sum(-1, keepdims=True) * r


def silhouette_hold(traj: np.ndarray, ref: np.ndarray, move_px: np.ndarray, contour_px: np.ndarray,
                    rest: np.ndarray, faces: np.ndarray, margin: float = 1.0, rings: int = 2, frames: int = 2,
                    eye=None):
    """((T, V, 3) trajectory, info): ``traj``'s displacement from ``ref`` scaled so no vertex crosses the input
    view's contour.

    ``move_px`` (T, V): how far the full displacement moves each vertex in the image; ``contour_px``
    (T, V): its distance from ``ref``'s rendered silhouette contour.  A vertex keeps the share of
    its displacement that stays ``margin`` px short of the contour (what the reference frames
    pin down stays as stage 1 fitted it), with the same fade as the crossing guard.  With the
    camera centre ``eye``, only the part across the camera rays is scaled: along its ray a
    vertex does not move in the image (the depth the frames do not show stays physics').
    """
    traj, ref = np.asarray(traj, np.float64), np.asarray(ref, np.float64)
    disp = traj - ref
    free = along_rays(disp, ref, eye) if eye is not None else np.zeros_like(disp)
    T = traj.shape[0]
    wid, n, A = welded_adjacency(rest, faces)
    allowed = np.clip((np.asarray(contour_px, np.float64) - margin) / np.maximum(move_px, 1e-9), 0.0, 1.0)
    keep_w = np.ones((n, T))
    np.minimum.at(keep_w, wid, allowed.T)  # welded copies move together
    removal = fade(1.0 - keep_w.T, A, rings, frames)
    kept = (1.0 - removal)[:, wid]
    out = ref + free + kept[..., None] * (disp - free)
    return out, {"displacement_kept": float(kept.mean()) if kept.size else 1.0,
                 "vertices_held": float((allowed < 1.0).mean()) if allowed.size else 0.0}


def revert_where(traj: np.ndarray, ref: np.ndarray, rest: np.ndarray, faces: np.ndarray, faults: dict,
                 rings: int = 2, frames: int = 2, rounds: int = 4, check=None, batch: int = 8):
    """((T, V, 3) trajectory, info): ``traj``'s displacement from ``ref`` removed on the faces ``faults`` blame, faded.

    ``faults``: {name: f(frames (K,) int array, poses (K, V, 3)) -> K arrays, the face indices at fault in each of
    those frames}, called with at most ``batch`` frames at a time (a check that renders renders them together); a
    frame where ``ref`` itself is at fault must name nothing there (compare with ``ref``, as the checks below do).
    ``check`` (optional) is called before each batch (e.g. a job's cancel check)."""
    traj, ref = np.asarray(traj, np.float64), np.asarray(ref, np.float64)
    faces = np.asarray(faces, np.int64)
    T = traj.shape[0]
    wid, n, A = welded_adjacency(rest, faces)
    disp = traj - ref
    keep = np.ones((T, n))

    def blamed(ts, count=None) -> list:
        """The blamed faces of each frame in ``ts`` at the current ``keep``."""
        out = []
        for s in range(0, len(ts), max(1, batch)):
            if check is not None:
                check()
            tb = np.asarray(ts[s:s + max(1, batch)], np.int64)
            poses = ref[tb] + keep[tb][:, wid][..., None] * disp[tb]
            per = [[] for _ in tb]
            for name, f in faults.items():
                for k, fi in enumerate(f(tb, poses)):
                    fi = np.asarray(fi, np.int64).reshape(-1)
                    if count is not None:
                        count[name] += len(fi)
                    per[k].append(fi)
            out += [np.concatenate(x) if x else np.zeros(0, np.int64) for x in per]
        return out

    todo = [t for t in range(T) if np.abs(disp[t]).max() > 0]
    found, rounds_run, hit, futile = [], 0, np.zeros((T, n), bool), set()
    for _ in range(max(1, rounds)):
        hit[:] = False
        found.append(dict.fromkeys(faults, 0))
        for t, fi in zip(todo, blamed(todo, found[-1])):
            hit[t, wid[faces[fi]].reshape(-1)] = True
        if not hit.any():
            todo = []
            break
        rounds_run += 1
        new_keep = np.minimum(keep, 1.0 - fade(hit, A, rings, frames))
        changed = (new_keep < keep).any(1)
        futile.update(np.nonzero(hit.any(1) & ~changed)[0].tolist())  # at fault where nothing is left to remove
        todo = np.nonzero(changed)[0].tolist()
        keep = new_keep
    # a frame still at fault (rounds used up, or its blamed faces already at skinning) becomes skinning's,
    # faded in over its neighbours too; a neighbour at fault after that fade is reverted outright
    left = sorted(futile.union(todo))
    stuck = [t for t, fi in zip(left, blamed(left)) if len(fi)]
    if stuck:
        hit[:] = False
        hit[stuck] = True
        new_keep = np.minimum(keep, 1.0 - fade(hit, A, 0, frames))
        changed = [int(t) for t in np.nonzero((new_keep < keep).any(1))[0] if t not in stuck]
        keep = new_keep
        stuck += [t for t, fi in zip(changed, blamed(changed)) if len(fi)]
        keep[stuck] = 0.0
    kept = keep[:, wid]  # (T, V)
    out = ref + kept[..., None] * disp
    info = {"found": found[0], "rounds": rounds_run, "frames_reverted": len(stuck),
            "displacement_kept": float(kept.mean()) if kept.size else 1.0}
    return out, info


def new_crossings(ref: np.ndarray, faces: np.ndarray):
    """Fault check for ``revert_where``: the faces of crossing pairs that ``ref`` (T, V, 3) does not have in frame t.

    One broad phase per frame serves skinning's check and every later one: ``ref``'s bounding spheres grown by
    their faces' displacement in the first pose checked (the guard only ever shrinks it; a pose that moves farther
    gets a new broad phase).  A frame checked again keeps the verdict on the pairs of faces that have not moved
    since (the same pairs as a full check: a pair's test reads only its two faces, and the contact depth is
    compared), so the later rounds test only around what the guard changed."""
    faces = np.asarray(faces, np.int64)
    base, last, near = {}, {}, {}

    def frame(t, pose):
        pose = np.asarray(pose, np.float64)
        moved = np.linalg.norm(pose - ref[t], axis=1)
        if t not in near or (moved > near[t][0]).any():
            pad = moved[faces].max(1) * (1.0 + 1e-9) + 1e-300  # rounding: a sphere a hair larger
            near[t] = (moved, PM.candidate_pairs(np.asarray(ref[t], np.float64), faces, pad=pad))
        cand = near[t][1]
        if t not in base:  # skinning's own crossings
            base[t] = PM.pair_keys(PM.crossing_pairs(np.asarray(ref[t], np.float64), faces, candidates=cand),
                                   len(faces))
        p = crossing_pairs_since(pose, faces, last.get(t), cand)
        last[t] = (pose, p)
        return p[~np.isin(PM.pair_keys(p, len(faces)), base[t])].reshape(-1)

    def faults(ts, poses):
        return [frame(int(t), pose) for t, pose in zip(ts, poses)]

    return faults


def crossing_pairs_since(pose: np.ndarray, faces: np.ndarray, before=None, candidates=None) -> np.ndarray:
    """``metrics.crossing_pairs(pose, faces)``, given ``before`` = (an earlier pose, its crossing pairs) or None:
    only pairs with a face that moved since are tested again (all of them if the contact depth changed);
    ``candidates``: the broad phase's pairs, if known (``metrics.crossing_pairs``)."""
    if before is None or before[0].shape != pose.shape:
        return PM.crossing_pairs(pose, faces, candidates=candidates)
    old, pairs = before
    if np.linalg.norm(pose.max(0) - pose.min(0)) != np.linalg.norm(old.max(0) - old.min(0)):
        return PM.crossing_pairs(pose, faces, candidates=candidates)  # the contact depth follows the bounding box
    moved = (pose != old).any(1)[faces].any(1)
    if not moved.any():
        return pairs
    still = pairs[~(moved[pairs[:, 0]] | moved[pairs[:, 1]])]
    return np.concatenate([still, PM.crossing_pairs(pose, faces, only=moved, candidates=candidates)], 0)


def _pixel_check(render, ref: np.ndarray, at_fault, reach: int = 0):
    """Fault check on per-pixel images: ``render(frames (K,), poses (K, V, 3))`` -> ((K, H, W) values, (K, H, W) face
    id, -1 where none); ``at_fault(values, ref's values)`` -> (H, W) bool for one frame; both renders' faces on (and
    within ``reach`` px of) a pixel at fault are blamed (the one there now and the one there in ``ref``)."""
    from scipy.ndimage import binary_dilation

    base = {}

    def faults(ts, poses):
        ts = [int(t) for t in ts]
        new = [t for t in ts if t not in base]
        if new:
            v0, f0 = render(np.asarray(new, np.int64), np.asarray(ref[new], np.float64))
            base.update({t: (v0[k], f0[k]) for k, t in enumerate(new)})
        vals, fids = render(np.asarray(ts, np.int64), poses)
        out = []
        for k, t in enumerate(ts):
            v0, f0 = base[t]
            d = at_fault(vals[k], v0)
            if not d.any():
                out.append(np.zeros(0, np.int64))
                continue
            if reach > 0:
                d = binary_dilation(d, iterations=reach)
            fi = np.concatenate([fids[k][d], f0[d]])
            out.append(np.unique(fi[fi >= 0]))
        return out

    return faults


def changed_silhouette(coverage, ref: np.ndarray, reach: int = 2):
    """Fault check for ``revert_where``: the faces on the pixels where a frame's silhouette differs from ``ref``'s.

    ``coverage(frames (K,), poses (K, V, 3))`` -> ((K, H, W) bool silhouettes, (K, H, W) face ids) in the input
    view; the faces within ``reach`` px are blamed too (their soft edges shade the pixel)."""
    return _pixel_check(coverage, ref, lambda m, m0: m != m0, reach)


def worse_shading(shading, ref: np.ndarray, tolerance: float = 0.0):
    """Fault check for ``revert_where``: a frame's colour error against its video frame may not grow (by more than
    ``tolerance``, relative); where it does, the faces at the pixels whose error grew most, enough to cover the
    excess, are blamed.

    ``shading(frames (K,), poses (K, V, 3))`` -> ((K, H, W) squared colour errors against those video frames,
    (K, H, W) face ids)."""

    def at_fault(e, e0):
        grown = e - e0
        excess = grown.sum() - tolerance * e0.sum()
        out = np.zeros(e.shape, bool)
        if excess > 0:
            order = np.argsort(-grown, axis=None)
            k = int(np.searchsorted(np.cumsum(grown.reshape(-1)[order]), excess)) + 1
            out.reshape(-1)[order[:k]] = True
        return out

    return _pixel_check(shading, ref, at_fault)


def without_new_crossings(traj: np.ndarray, ref: np.ndarray, rest: np.ndarray, faces: np.ndarray,
                          rings: int = 2, frames: int = 2, rounds: int = 4, check=None):
    """((T, V, 3) trajectory, info): ``traj`` with its displacement from ``ref`` removed where it makes new
    crossings."""
    out, info = revert_where(traj, ref, rest, faces, {"crossings": new_crossings(ref, faces)}, rings, frames, rounds,
                             check)
    info["new_crossings_found"] = info.pop("found")["crossings"] // 2  # pairs: the check blames both faces of each
    return out, info
