"""TEASAR curve skeleton (Sato et al. 2000) on a voxel volume, returned as one tree.

Per connected component: root = the voxel geodesically farthest from the thickest voxel;
one Dijkstra from the root on the 26-neighbour graph with a centring penalty
(PDRF: ``1 + scale * (1 - dbf / max dbf) ** exponent``) gives every voxel a centred path
back to the root.  Repeatedly the farthest (unpenalised geodesic) voxel not yet covered is
taken, its path is followed until it meets the skeleton, and a ball of radius
``ball_scale * dbf + ball_const`` around each new path voxel is marked covered.
Components are then bridged at their closest node pairs (an MST over components).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from .voxels import VoxelGrid


@dataclass
class CurveSkeleton:
    """Tree of skeleton nodes in world space."""

    points: np.ndarray  # (N, 3) float64 world positions
    radius: np.ndarray  # (N,) float64 distance to the boundary (world units)
    edges: np.ndarray  # (E, 2) int64, a tree (E = N - 1) after bridging
    n_components: int = 1  # components of the volume before bridging


def _offsets13() -> np.ndarray:
    """The 13 'forward' 26-neighbour offsets (each undirected edge once)."""
    o = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)])
    return o[[tuple(x) > (0, 0, 0) for x in o]]


def voxel_graph(mask: np.ndarray, node_weight: np.ndarray) -> tuple[sparse.csr_matrix, sparse.csr_matrix,
                                                                      np.ndarray]:
    """26-neighbour graphs over mask voxels: (penalised, geometric) CSR matrices and voxel coords."""
    coords = np.argwhere(mask)
    n = len(coords)
    lin = -np.ones(mask.shape, np.int64)
    lin[tuple(coords.T)] = np.arange(n)
    rows, cols, lens = [], [], []
    for off in _offsets13():
        nb = coords + off
        ok = np.all((nb >= 0) & (nb < mask.shape), axis=1)
        a = np.nonzero(ok)[0]
        b = lin[tuple(nb[a].T)]
        keep = b >= 0
        rows.append(a[keep])
        cols.append(b[keep])
        lens.append(np.full(int(keep.sum()), np.linalg.norm(off)))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    L = np.concatenate(lens)
    pen = L * 0.5 * (node_weight[r] + node_weight[c])
    P = sparse.coo_matrix((pen, (r, c)), shape=(n, n)).tocsr()
    G = sparse.coo_matrix((L, (r, c)), shape=(n, n)).tocsr()
    return P, G, coords


def teasar_component(coords: np.ndarray, dbf: np.ndarray, P: sparse.csr_matrix, G: sparse.csr_matrix,
                     ball_scale: float = 2.5, ball_const: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """TEASAR on one connected voxel component: (node voxel ids, (E, 2) edges in those ids)."""
    n = len(coords)
    if n == 1:
        return np.array([0]), np.zeros((0, 2), np.int64)
    seed = int(np.argmax(dbf))
    d0 = csgraph.dijkstra(G, directed=False, indices=seed)
    root = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    daf = csgraph.dijkstra(G, directed=False, indices=root)
    _, pred = csgraph.dijkstra(P, directed=False, indices=root, return_predecessors=True)
    daf = np.where(np.isfinite(daf), daf, -1)
    join_limit = 3.0 * (ball_scale * float(dbf.max()) + ball_const)
    covered = np.zeros(n, bool)
    in_skel = np.zeros(n, bool)
    in_skel[root] = True
    edges = []
    order = np.argsort(-daf)  # farthest first
    ptr = 0
    _cover(coords, covered, coords[root][None], np.array([ball_scale * dbf[root] + ball_const]))
    while True:
        while ptr < n and covered[order[ptr]]:
            ptr += 1
        if ptr >= n or daf[order[ptr]] < 0:
            break
        v = int(order[ptr])
        path = [v]
        # follow the centred path until it enters the covered region, then join the nearest
        # skeleton voxel (a single-root predecessor tree alone gives parallel paths in thick parts)
        while not in_skel[path[-1]] and not covered[path[-1]]:
            p = int(pred[path[-1]])
            if p < 0:
                break
            path.append(p)
        if not in_skel[path[-1]]:
            hit = _join(P, G, in_skel, path[-1], join_limit)
            if hit is None:  # nothing near: follow the centred path to the skeleton
                while not in_skel[path[-1]] and pred[path[-1]] >= 0:
                    path.append(int(pred[path[-1]]))
            else:
                path += hit
        path = np.array(path)
        for a, b in zip(path[:-1], path[1:]):
            edges.append((a, b))
        in_skel[path] = True
        _cover(coords, covered, coords[path], ball_scale * dbf[path] + ball_const)
        covered[v] = True
    nodes = np.nonzero(in_skel)[0]
    remap = -np.ones(n, np.int64)
    remap[nodes] = np.arange(len(nodes))
    E = remap[np.array(edges, np.int64).reshape(-1, 2)]
    return nodes, E


def _cover(coords: np.ndarray, covered: np.ndarray, centres: np.ndarray, radii: np.ndarray,
           chunk: int = 4_000_000) -> None:
    """Mark (in place) voxels within radius r_l of any centre l as covered (only uncovered ones are tested)."""
    lo = centres.min(0) - radii.max()
    hi = centres.max(0) + radii.max()
    cand = np.nonzero(~covered & np.all((coords >= lo) & (coords <= hi), axis=1))[0]
    if len(cand) == 0:
        return
    step = max(1, chunk // max(len(centres), 1))
    c = centres.astype(np.float64)
    r2 = radii.astype(np.float64) ** 2
    for s in range(0, len(cand), step):
        ids = cand[s:s + step]
        X = coords[ids].astype(np.float64)
        d2 = ((X[:, None, :] - c[None]) ** 2).sum(-1)
        covered[ids[(d2 <= r2[None]).any(1)]] = True


def _nearest_skeleton_path(M: sparse.csr_matrix, in_skel: np.ndarray, v: int, limit: float):
    """(cost, path excluding v) to the cheapest skeleton voxel under graph M within ``limit``, or None."""
    d, pred = csgraph.dijkstra(M, directed=False, indices=v, return_predecessors=True, limit=limit)
    cand = np.nonzero(in_skel & np.isfinite(d))[0]
    if len(cand) == 0:
        return None
    t = int(cand[np.argmin(d[cand])])
    path = [t]
    while path[-1] != v:
        path.append(int(pred[path[-1]]))
    return float(d[t]), path[::-1][1:]


def _join(P: sparse.csr_matrix, G: sparse.csr_matrix, in_skel: np.ndarray, v: int, limit: float) -> list | None:
    """Centred voxel path from v to the skeleton: a geodesic search bounds a penalised one."""
    g = _nearest_skeleton_path(G, in_skel, v, limit)
    if g is None:
        return None
    seq = [v] + g[1]
    cost = float(sum(P[a, b] for a, b in zip(seq[:-1], seq[1:])))
    p = _nearest_skeleton_path(P, in_skel, v, cost * (1 + 1e-9) + 1e-9)
    return g[1] if p is None else p[1]


def bridge_components(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Add edges joining the graph's components at closest node pairs (MST over components)."""
    n = len(points)
    g = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    k, lab = csgraph.connected_components(g, directed=False)
    if k <= 1:
        return edges
    # Component-to-component closest pairs, then an MST on those distances.
    best = {}
    for a in range(k):
        ia = np.nonzero(lab == a)[0]
        ib = np.nonzero(lab > a)[0]
        if len(ib) == 0:
            continue
        d, j = cKDTree(points[ia]).query(points[ib])
        for b in np.unique(lab[ib]):
            sel = lab[ib] == b
            m = int(np.argmin(d[sel]))
            best[(a, int(b))] = (float(d[sel][m]), int(ia[j[sel][m]]), int(ib[sel][m]))
    pairs = list(best)
    W = sparse.coo_matrix(([best[p][0] + 1e-12 for p in pairs], ([p[0] for p in pairs], [p[1] for p in pairs])),
                          shape=(k, k)).tocsr()
    T = csgraph.minimum_spanning_tree(W).tocoo()
    extra = [(best[(min(a, b), max(a, b))][1], best[(min(a, b), max(a, b))][2]) for a, b in zip(T.row, T.col)]
    return np.concatenate([edges, np.array(extra, np.int64).reshape(-1, 2)])


def curve_skeleton(grid: VoxelGrid, min_component_voxels: int = 8, ball_scale: float = 2.5,
                   ball_const: float = 2.0, pdrf_scale: float = 5000.0, pdrf_exponent: float = 16.0,
                   deadline=None) -> CurveSkeleton:
    """TEASAR skeleton of every component of ``grid.inside``, bridged into one tree."""
    lab, k = ndimage.label(grid.inside, structure=np.ones((3, 3, 3), bool))
    sizes = np.bincount(lab.ravel())[1:]
    if k == 0:
        raise ValueError("the volume is empty")
    keep = [i + 1 for i in range(k) if sizes[i] >= min_component_voxels] or [int(np.argmax(sizes)) + 1]
    pts, rad, edges = [], [], []
    base = 0
    for comp in keep:
        if deadline is not None:
            deadline("skeleton")
        mask = lab == comp
        coords = np.argwhere(mask)
        dbf = grid.dist[tuple(coords.T)].astype(np.float64)
        wn = 1.0 + pdrf_scale * (1.0 - dbf / dbf.max()) ** pdrf_exponent
        P, G, c2 = voxel_graph(mask, wn)
        nodes, E = teasar_component(c2, dbf, P, G, ball_scale, ball_const)
        pts.append(grid.to_world(c2[nodes]))
        rad.append(dbf[nodes] * grid.pitch)
        edges.append(E + base)
        base += len(nodes)
    points = np.concatenate(pts)
    radius = np.concatenate(rad)
    E = np.concatenate(edges) if edges else np.zeros((0, 2), np.int64)
    E = bridge_components(points, E)
    return CurveSkeleton(points=points, radius=radius, edges=E, n_components=len(keep))
