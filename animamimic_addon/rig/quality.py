"""Rig quality measures shared by tests and benchmarks/rig.py."""
from __future__ import annotations

import numpy as np

from ..records import Rig


def related_joints(parents: np.ndarray) -> np.ndarray:
    """(J, J) bool: j and k lie on one root path (ancestor/descendant) or are siblings (same parent)."""
    par = np.asarray(parents)
    J = len(par)
    anc = np.eye(J, dtype=bool)  # anc[j, a]: a is j or an ancestor of j
    for j in range(J):
        if par[j] >= 0:
            anc[j] |= anc[par[j]]
    rel = anc | anc.T
    sib = (par[:, None] == par[None, :]) & (par[:, None] >= 0)
    return rel | sib


def crosstalk(rig: Rig, threshold: float = 0.05) -> float:
    """Share of vertices with more than ``threshold`` total weight on joints unrelated to their main joint."""
    rel = related_joints(rig.parents)
    idx, w = rig.skin_index, rig.skin_weight
    main = idx[np.arange(len(idx)), np.argmax(w, 1)]
    unrelated = ~rel[main[:, None], idx] & (w > 0)
    return float(((w * unrelated).sum(1) > threshold).mean()) if len(idx) else 0.0


def weights_ok(rig: Rig, n_vertices: int) -> dict:
    """Every vertex weighted, finite, non-negative, rows summing to 1."""
    w = rig.skin_weight
    return {"n_vertices": int(n_vertices), "rows": int(w.shape[0]), "finite": bool(np.isfinite(w).all()),
            "non_negative": bool((w >= 0).all()), "max_sum_error": float(np.abs(w.sum(1) - 1).max()) if len(w) else 0.0,
            "unweighted": int((w.sum(1) <= 0).sum())}
