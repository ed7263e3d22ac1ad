"""Gait prior: paired limbs move as mirror twins half a gait period apart (``stage1.gait``).

From one view the limbs on the far side are hidden or poorly tracked, so their motion is not observed.  A walking or
running animal's left and right limbs of a pair move as mirror images of each other, shifted by half the gait period.

* **Pairs** (:func:`chain_pairs`): the limb chains of the articulation model (fit/flip.py ``limb_chains``); a chain's
  twin is the chain whose joints' rest positions, in the same order down the chain, lie nearest its own reflected
  across the mesh's mirror plane (same joint count, mean mismatch within ``pair_tol`` x the diagonal); chains of
  different counts (a generated rig whose sides differ by a joint) match each joint to its nearest mirrored one.
* **Period** (:func:`gait_period`): the lag of the highest clear peak of the autocorrelation of the visible tracks'
  per-frame velocities (each frame's mean velocity removed: the body's travel), refined to a fraction of a frame; none
  where the peak is below ``min_correlation`` or the clip holds fewer than ``min_periods`` periods (a jump, an idle).
* **Hiddenness** (:func:`chain_hiddenness`): per chain and frame, 1 - the fraction of its track points (a track's face
  belongs to the joint with the most skin weight over its corners) that the tracker sees, relative to the best-seen
  chain's typical fraction (about half a limb's surface faces the camera), clipped to [0, 1]; 1 without points.
* **Term** (:class:`GaitPrior`): for each pair (a, b), both ways, each frame t and shift s = +P/2, -P/2 (the same
  phase of a periodic gait) with t + s inside the clip, ``hidden(a, t) |R_a(t) - M R_b(t + s) M^T|_F^2`` per joint,
  R the joint's local rest-relative rotation, R_b linearly interpolated between frames and M = Q_a^T N Q_b the
  reflection N across the mirror plane taken from b's rest frame Q_b to a's (the twin's rotation mirrored); the mean
  over all of them, times ``weight``.  A clip prior: evaluated once per iteration on every frame's rotations.  With
  ``hold_twin`` (default) the twin's side is a target without gradient, so only the hidden limb of each term moves:
  a seen limb is not pulled toward its hidden twin's estimate (which cost the near legs accuracy on the Fox).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .. import kinematics as kin
from .flip import reflection


@dataclass
class LimbPair:
    """Two mirror-twin limb chains (indices into the chain list), their mean mismatch (x the diagonal) and each joint's
    twin: ``twin_a[k]`` the joint of chain b matching chain a's k-th joint, ``twin_b`` the other way round."""

    a: int
    b: int
    mismatch: float
    twin_a: np.ndarray
    twin_b: np.ndarray
    ordered: bool  # joints matched in order down the chains (same count), else each to its nearest mirrored joint


def _match(pa: np.ndarray, pb: np.ndarray, ordered: bool) -> tuple:
    """(mean distance, (K_a,) index into pb of each mirrored point of pa): in order, or each to its nearest."""
    if ordered:
        return float(np.linalg.norm(pa - pb, axis=1).mean()), np.arange(len(pa))
    d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
    k = d.argmin(1)
    return float(d[np.arange(len(pa)), k].mean()), k


def chain_pairs(chains: list, heads: np.ndarray, axis, centre, diag: float, tol: float) -> list:
    """:class:`LimbPair` of mirror twins among ``chains`` (fit/flip.py LimbChain): chain b's joints lie nearest chain
    a's rest ``heads`` reflected across the plane through ``centre`` normal to ``axis``, and the other way round, a
    mean distance within ``tol`` x ``diag``.  Joints match in order down the chains where they have the same count
    and that fits within ``tol``; else (a rig whose sides differ by a joint) each joint matches its nearest mirrored
    one."""
    if axis is None:
        return []
    n = np.asarray(axis, np.float64) / max(float(np.linalg.norm(axis)), 1e-12)
    H = np.asarray(heads, np.float64)
    c = np.asarray(centre, np.float64)
    lim = tol * diag

    def mirror(p):
        return p - 2 * ((p - c) @ n)[:, None] * n

    def cost(a, b):
        pa, pb = H[chains[a].joints], H[chains[b].joints]
        if len(pa) == len(pb):
            e, k = _match(mirror(pa), pb, True)
            if e <= lim:
                return e, k, np.arange(len(pb)), True
        e_ab, k_ab = _match(mirror(pa), pb, False)
        e_ba, k_ba = _match(mirror(pb), pa, False)
        return max(e_ab, e_ba), k_ab, k_ba, False

    best = {}
    for a in range(len(chains)):
        cands = [(cost(a, b), b) for b in range(len(chains)) if b != a]
        if cands:
            best[a] = min(cands, key=lambda x: x[0][0])
    out = []
    for a, ((err, k_ab, k_ba, ordered), b) in best.items():
        if a < b and b in best and best[b][1] == a and err <= lim:
            out.append(LimbPair(a, b, err / max(diag, 1e-12), np.asarray(chains[b].joints)[k_ab],
                                np.asarray(chains[a].joints)[k_ba], ordered))
    return out


def velocity_autocorrelation(tracks: np.ndarray, vis: np.ndarray, max_lag: int) -> np.ndarray:
    """(max_lag + 1,) normalised autocorrelation of the visible tracks' per-frame velocities (each frame's mean
    visible velocity removed) at lags 0..max_lag (nan where no pair of velocities overlaps)."""
    x = np.asarray(tracks, np.float64)
    seen = np.asarray(vis, np.float64) > 0.5
    v = x[1:] - x[:-1]  # (T-1, N, 2)
    ok = seen[1:] & seen[:-1]
    cnt = ok.sum(1, keepdims=True)
    mean = (v * ok[..., None]).sum(1, keepdims=True) / np.maximum(cnt, 1)[..., None]
    v = np.where(ok[..., None], v - mean, 0.0)
    L = v.shape[0]
    out = np.full(max_lag + 1, np.nan)
    for k in range(min(max_lag, L - 1) + 1):
        a, b = v[:L - k], v[k:]
        both = (ok[:L - k] & ok[k:])[..., None]
        num = float((a * b * both).sum())
        den = math.sqrt(float((a * a * both).sum()) * float((b * b * both).sum()))
        if den > 1e-12:
            out[k] = num / den
    return out


def gait_period(tracks, vis, min_correlation: float, min_periods: float, min_lag: int = 2) -> tuple:
    """(period in frames or None, the autocorrelation at it, a note): the highest local maximum of
    :func:`velocity_autocorrelation` at lags ``min_lag``..T / ``min_periods`` (the shortest lag within 0.9 of it:
    a multiple of the period correlates as well), refined by a parabola through its neighbours."""
    if tracks is None or vis is None or np.asarray(tracks).ndim != 3 or np.asarray(tracks).shape[1] == 0:
        return None, None, "no tracks"
    T = int(np.asarray(tracks).shape[0])
    max_lag = int(math.floor(T / max(min_periods, 1e-9)))
    if max_lag < min_lag + 1 or T < 4:
        return None, None, f"the clip is too short for {min_periods:g} periods of at least {min_lag} frames"
    c = velocity_autocorrelation(tracks, vis, max_lag + 1)
    peaks = [k for k in range(max(1, min_lag), len(c) - 1)
             if np.isfinite(c[k - 1:k + 2]).all() and c[k] > c[k - 1] and c[k] >= c[k + 1] and k <= max_lag]
    if not peaks:
        return None, None, "the tracks' velocities show no periodic peak"
    top = max(float(c[k]) for k in peaks)
    k = min(k for k in peaks if c[k] >= top - 0.1 * abs(top))
    den = c[k - 1] - 2 * c[k] + c[k + 1]
    P = float(k + (0.5 * (c[k - 1] - c[k + 1]) / den if abs(den) > 1e-12 else 0.0))
    corr = float(c[k])
    if corr < min_correlation:
        return None, corr, (f"no clear gait period: the velocity autocorrelation peaks at {corr:.2f} < "
                            f"{min_correlation:g} (lag {P:.1f} frames)")
    if T < min_periods * P:
        return None, corr, f"the clip holds {T / P:.1f} < {min_periods:g} periods of {P:.1f} frames"
    return P, corr, f"period {P:.2f} frames (autocorrelation {corr:.2f}, {T / P:.1f} periods)"


def track_joints(rig, faces: np.ndarray, n_vertices: int, track_face: np.ndarray) -> np.ndarray:
    """(N,) the joint owning each track: the joint with the most skin weight over its face's corners."""
    return rig.face_joints(faces, n_vertices)[np.asarray(track_face, np.int64)]


def chain_hiddenness(chains: list, owner: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """(C, T) how hidden each chain is per frame: 1 - its seen fraction of track points over the best-seen chain's
    median fraction, clipped to [0, 1] (1 for a chain without points)."""
    vis = np.asarray(vis, np.float64)
    T = vis.shape[0]
    frac = np.full((len(chains), T), np.nan)
    for c, ch in enumerate(chains):
        pts = np.isin(owner, ch.joints)
        if pts.any():
            frac[c] = (vis[:, pts] > 0.5).mean(1)
    meds = [float(np.median(f)) for f in frac if np.isfinite(f).all()]
    full = max(meds) if meds else 0.0
    if full <= 0:
        return np.ones((len(chains), T))
    return np.clip(1.0 - np.nan_to_num(frac, nan=0.0) / full, 0.0, 1.0)


@dataclass
class GaitPrior:
    """The paired-limb term (module docstring) over ``links`` (:func:`build_links`); ``half``: half the gait period in
    frames."""

    weight: float
    links: tuple
    half: float
    hold_twin: bool = True  # the twin's mirrored rotations are a target (no gradient): only the hidden limb moves

    name = "gait"

    def __call__(self, model, R: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        return gait_energy(R, self.links, self.half, self.hold_twin)


def _shift_index(T: int, s: float, device):
    """(frames t, floor frame, next frame, fraction) for t + s inside [0, T - 1]."""
    t = np.arange(T)
    ts = t + s
    keep = (ts >= 0) & (ts <= T - 1)
    t, ts = t[keep], ts[keep]
    i0 = np.floor(ts).astype(np.int64)
    f = ts - i0
    i1 = np.minimum(i0 + 1, T - 1)
    as_t = lambda a: torch.as_tensor(a, device=device)  # noqa: E731
    return as_t(t), as_t(i0), as_t(i1), as_t(f)


def gait_energy(R: torch.Tensor, links: tuple, half: float, hold_twin: bool = False) -> torch.Tensor:
    """Mean over joint links, shifts +-``half`` and frames of hidden(a, t) |R_a(t) - M R_b(t + s) M^T|_F^2 for
    rotations ``R`` (T, J, 3, 3); ``links``: (joints a (E,), their twins b (E,), mirror maps M (E, 3, 3), hiddenness
    of a's chain (T, E)); ``hold_twin``: no gradient through the twin's side (the same value)."""
    ja, jb, M, hidden = links
    T = int(R.shape[0])
    Rt = R.detach() if hold_twin else R
    total, count = R.new_zeros(()), 0
    for s in (half, -half):
        t, i0, i1, f = _shift_index(T, s, R.device)
        if not len(t):
            continue
        f = f.to(R.dtype)[:, None, None, None]
        Rb = (1 - f) * Rt[i0][:, jb] + f * Rt[i1][:, jb]  # (T', E, 3, 3)
        d = ((R[t][:, ja] - M @ Rb @ M.transpose(-1, -2)) ** 2).sum((-1, -2))  # (T', E)
        total = total + (hidden[t] * d).sum()
        count += int(d.numel())
    return total / max(count, 1)


def build_links(rig, chains: list, pairs: list, hidden: np.ndarray, axis, device, dtype=torch.float32) -> tuple:
    """The term's joint links, every pair both ways: (joints a (E,), twins b (E,), mirror maps M = Q_a^T N Q_b
    (E, 3, 3), hiddenness of a's chain (T, E)) from the chains' ``hidden`` (C, T)."""
    n = np.asarray(axis, np.float64)
    N = reflection(torch.as_tensor(n / max(float(np.linalg.norm(n)), 1e-12))).numpy()
    Q = kin.nearest_rotation(np.asarray(rig.rest))
    ja, jb, hid = [], [], []
    for p in pairs:
        for a, twins in ((p.a, p.twin_a), (p.b, p.twin_b)):
            ja += list(chains[a].joints)
            jb += list(twins)
            hid += [hidden[a]] * len(chains[a].joints)
    ja, jb = np.asarray(ja, np.int64), np.asarray(jb, np.int64)
    M = np.einsum("kba,bc,kcd->kad", Q[ja], N, Q[jb])
    T = int(np.asarray(hidden).shape[1])
    H = np.stack(hid, 1) if hid else np.zeros((T, 0))
    t = lambda a: torch.as_tensor(a, device=device, dtype=dtype)  # noqa: E731
    return torch.as_tensor(ja, device=device), torch.as_tensor(jb, device=device), t(M), t(H)


def gait_prior(rig, mesh, reference, chains: list, axis, gcfg, diag: float, device) -> tuple:
    """(GaitPrior or None, report note {enabled, note, pairs, period, correlation})."""
    note = {"enabled": False, "note": "", "pairs": [], "period": None, "correlation": None}
    if not gcfg.enabled or gcfg.weight <= 0:
        note["note"] = "off (stage1.gait.enabled = false)" if not gcfg.enabled else "off: its weight is 0"
        return None, note
    if axis is None:
        note["note"] = "off: the mesh has no single mirror plane"
        return None, note
    pairs = chain_pairs(chains, rig.heads, axis, np.asarray(mesh.vertices, np.float64).mean(0), diag,
                        float(gcfg.pair_tol))
    names = list(rig.names)
    note["pairs"] = [[names[chains[p.a].root], names[chains[p.b].root]] for p in pairs]
    if not pairs:
        note["note"] = "off: no mirror pairs of limb chains" + ("" if chains else " (the rig has no limbs)")
        return None, note
    P, corr, why = gait_period(reference.tracks, reference.track_vis, float(gcfg.min_correlation),
                               float(gcfg.min_periods), int(gcfg.min_lag))
    note["period"], note["correlation"] = P, corr
    if P is None:
        note["note"] = f"off: {why}"
        return None, note
    owner = track_joints(rig, mesh.faces, mesh.n_vertices, reference.track_face)
    hidden = chain_hiddenness(chains, owner, reference.track_vis)
    links = build_links(rig, chains, pairs, hidden, axis, device)
    note.update(enabled=True, note=f"{len(pairs)} limb pairs, {why}",
                hidden={names[c.root]: round(float(hidden[k].mean()), 3) for k, c in enumerate(chains)})
    return GaitPrior(float(gcfg.weight), links, 0.5 * P, bool(gcfg.hold_twin)), note
