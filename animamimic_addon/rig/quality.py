"""Rig quality measures shared by tests and benchmarks/rig.py."""
from __future__ import annotations

import numpy as np

from ..records import Rig


def related_joints(parents: np.ndarray, max_hops: int = 3) -> np.ndarray:
    """(J, J) bool: j, k on one root path (ancestor/descendant) or at most ``max_hops`` tree edges apart.

    Three hops reach a neighbouring limb's socket and first bone across a shared junction
    (e.g. thigh <-> hip socket of the other leg, body <-> upper leg) but not the other limb
    proper (left thigh <-> right thigh is 4 hops: unrelated).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    par = np.asarray(parents)
    J = len(par)
    anc = np.eye(J, dtype=bool)  # anc[j, a]: a is j or an ancestor of j
    for j in range(J):
        if par[j] >= 0:
            anc[j] |= anc[par[j]]
    c = np.nonzero(par >= 0)[0]
    hops = shortest_path(coo_matrix((np.ones(len(c)), (c, par[c])), shape=(J, J)).tocsr(), directed=False,
                         unweighted=True)
    return anc | anc.T | (hops <= max_hops)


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
