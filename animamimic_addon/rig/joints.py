"""Joint tree from a curve skeleton: prune, root, chains, RDP bends, splits, sockets, names, tails.

Rules (rigging.md §1.3): prune leaf chains shorter than ``prune_factor`` x the radius at their
junction (and shorter than ``min_chain_frac`` of the body size); the root is the branch node
nearest the r^2-weighted centroid (the thickest part); joints at branch points, ends, RDP bends
(tolerance ``rdp_factor`` x median chain radius) and every ``split_factor`` local radii; a
*socket* joint one junction radius down every chain that leaves a branch node so each limb
rotates on its own; every joint inside the volume.  Names use +Z up (the engine's world).
"""
from __future__ import annotations

import math
from collections import defaultdict, deque
from dataclasses import dataclass, field

import numpy as np

from .skeleton import CurveSkeleton
from .voxels import VoxelGrid


@dataclass
class JointTree:
    """Joints in topological order (parents[j] < j)."""

    positions: np.ndarray  # (J, 3) world
    parents: np.ndarray  # (J,) int64, -1 root
    names: list
    radius: np.ndarray  # (J,) local radius (world units)
    tails: np.ndarray  # (J, 3)
    chain_of: list = field(default_factory=list)  # chain kind per joint ("root", "leg", ...)
    meta: dict = field(default_factory=dict)


def _adjacency(n: int, edges: np.ndarray) -> list:
    adj = [set() for _ in range(n)]
    for a, b in edges:
        if a != b:
            adj[int(a)].add(int(b))
            adj[int(b)].add(int(a))
    return adj


def _walk(adj: list, start: int, nxt: int) -> list:
    """Nodes from ``start`` through ``nxt`` until a node whose degree is not 2."""
    chain = [start, nxt]
    while len(adj[chain[-1]]) == 2:
        a, b = adj[chain[-1]]
        step = a if a != chain[-2] else b
        chain.append(step)
    return chain


def _length(P: np.ndarray, chain: list) -> float:
    return float(np.linalg.norm(np.diff(P[chain], axis=0), axis=1).sum()) if len(chain) > 1 else 0.0


def prune(points: np.ndarray, radius: np.ndarray, edges: np.ndarray, prune_factor: float = 2.0,
          min_length: float = 0.0) -> np.ndarray:
    """Keep-mask of nodes after repeatedly removing short leaf spurs (shortest per junction first)."""
    n = len(points)
    adj = _adjacency(n, edges)
    alive = np.ones(n, bool)
    changed = True
    while changed:
        changed = False
        spurs = defaultdict(list)  # junction -> [(length, chain)]
        for v in range(n):
            if alive[v] and len(adj[v]) == 1:
                chain = _walk(adj, v, next(iter(adj[v])))
                j = chain[-1]
                if len(adj[j]) >= 3:
                    L = _length(points, chain)
                    if L < max(prune_factor * radius[j], min_length):
                        spurs[j].append((L, chain))
        for j, lst in spurs.items():
            if len(adj[j]) < 3:
                continue
            L, chain = min(lst, key=lambda x: x[0])
            for a, b in zip(chain[:-1], chain[1:]):
                adj[a].discard(b)
                adj[b].discard(a)
            alive[chain[:-1]] = False
            changed = True
    return alive


def merge_junctions(points: np.ndarray, radius: np.ndarray, adj: list, alive: np.ndarray,
                    merge_factor: float = 1.5) -> None:
    """Contract chains joining two branch nodes closer than ``merge_factor`` x their larger radius (in place)."""
    changed = True
    while changed:
        changed = False
        for a in np.nonzero(alive)[0]:
            if len(adj[a]) < 3:
                continue
            for nb in list(adj[a]):
                chain = _walk(adj, a, nb)
                b = chain[-1]
                if b == a or len(adj[b]) < 3:
                    continue
                if _length(points, chain) >= merge_factor * max(radius[a], radius[b]):
                    continue
                keep, drop = (a, b) if radius[a] >= radius[b] else (b, a)
                for u, v in zip(chain[:-1], chain[1:]):
                    adj[u].discard(v)
                    adj[v].discard(u)
                for u in chain[1:-1]:
                    alive[u] = False
                for u in list(adj[drop]):
                    adj[u].discard(drop)
                    if u != keep:
                        adj[u].add(keep)
                        adj[keep].add(u)
                adj[drop] = set()
                alive[drop] = False
                changed = True
                break
            if changed:
                break


def rdp(P: np.ndarray, tol: float) -> list:
    """Ramer-Douglas-Peucker: indices of the polyline points kept at tolerance ``tol``."""
    keep = {0, len(P) - 1}
    stack = [(0, len(P) - 1)]
    while stack:
        i, k = stack.pop()
        if k - i < 2:
            continue
        a, b = P[i], P[k]
        ab = b - a
        L2 = float(ab @ ab)
        Q = P[i + 1:k] - a
        if L2 < 1e-30:
            d = np.linalg.norm(Q, axis=1)
        else:
            t = np.clip(Q @ ab / L2, 0, 1)
            d = np.linalg.norm(Q - t[:, None] * ab, axis=1)
        m = int(np.argmax(d))
        if d[m] > tol:
            keep.add(i + 1 + m)
            stack += [(i, i + 1 + m), (i + 1 + m, k)]
    return sorted(keep)


def _arc(P: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def chain_joints(P: np.ndarray, R: np.ndarray, socket: bool, rdp_factor: float = 0.6,
                 split_factor: float = 6.0, socket_factor: float = 1.0, min_bone_factor: float = 0.5,
                 min_tol: float = 0.0, min_split: float = 0.0) -> list:
    """Indices (into the chain, excluding 0) of the joints placed along one chain."""
    n = len(P)
    if n < 2:
        return []
    s = _arc(P)
    keep = set(rdp(P, max(rdp_factor * float(np.median(R)), min_tol)))
    if socket:
        d = socket_factor * R[0]
        if s[-1] > 1.5 * d:
            keep.add(int(np.searchsorted(s, d)))
    ks = sorted(keep)
    out = set(ks)
    for a, b in zip(ks[:-1], ks[1:]):
        r = max(float(np.mean(R[a:b + 1])), 1e-12)
        L = s[b] - s[a]
        m = int(np.ceil(L / max(split_factor * r, min_split)))
        for q in range(1, m):
            out.add(int(np.searchsorted(s, s[a] + L * q / m)))
    # drop joints closer than min_bone_factor x local radius to the previous one (ends are kept)
    res, last = [], 0
    for i in sorted(out - {0}):
        if i == n - 1 or s[i] - s[last] >= min_bone_factor * R[i]:
            res.append(i)
            last = i
    if socket and len(res) > 1 and res[-1] == n - 1 and s[-1] - s[res[-2]] < min_bone_factor * R[-1]:
        res.pop(-2)
    return res


def lateral_axis(vertices: np.ndarray, n_sample: int = 3000, seed: int = 0) -> np.ndarray:
    """Horizontal unit axis across which the mesh is most mirror-symmetric, signed toward +X (or +Y)."""
    return _best_mirror(*_mirror_sample(vertices, n_sample, seed))[0]


def mirror_plane(vertices: np.ndarray, n_sample: int = 3000, seed: int = 0, min_deg: float = 30.0,
                 step_deg: float = 15.0) -> tuple[np.ndarray, float, float]:
    """(:func:`lateral_axis`, its :func:`mirror_error` (0 = exact mirror), the least mirror error of the horizontal
    axes at least ``min_deg`` from it (small: no unique mirror plane, e.g. a round mesh))."""
    Q, tree, centre = _mirror_sample(vertices, n_sample, seed)
    axis, err = _best_mirror(Q, tree, centre)
    a0 = math.atan2(axis[1], axis[0])
    angles = np.radians(np.arange(min_deg, 180.0 - min_deg + 1e-9, step_deg))
    other = min(mirror_error(Q, np.array([math.cos(a0 + a), math.sin(a0 + a), 0.0]), tree, centre) for a in angles)
    return axis, err, other


def _mirror_sample(vertices: np.ndarray, n_sample: int, seed: int, n_tree: int = 200_000):
    """(query points: at most ``n_sample`` vertices, a k-d tree of up to ``n_tree`` of them, the vertices' mean)."""
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, np.float64)
    rng = np.random.default_rng(seed)
    Q = V[rng.choice(len(V), n_sample, replace=False)] if len(V) > n_sample else V
    T = V[rng.choice(len(V), n_tree, replace=False)] if len(V) > n_tree else V
    return Q, cKDTree(T), V.mean(0)


def mirror_error(Q: np.ndarray, axis: np.ndarray, tree, centre: np.ndarray) -> float:
    """Mean distance of the points ``Q`` mirrored across the plane through ``centre`` normal to ``axis`` to the mesh
    (``tree`` over its vertices; not over ``Q`` alone, whose own spacing would count as error)."""
    return float(tree.query(Q - 2 * ((Q - centre) @ axis)[:, None] * axis)[0].mean())


def _best_mirror(V: np.ndarray, tree, c: np.ndarray) -> tuple[np.ndarray, float]:
    """(signed horizontal axis, :func:`mirror_error`) of the best of X, Y and the horizontal principal axes."""
    H = (V - c)[:, :2]
    cands = [np.array([1.0, 0.0]), np.array([0.0, 1.0])]
    if len(V) >= 3:
        _, _, vt = np.linalg.svd(H - H.mean(0), full_matrices=False)
        cands += [vt[0], vt[-1]]
    best, err = cands[0], np.inf
    for a in cands:
        n3 = np.array([a[0], a[1], 0.0])
        e = mirror_error(V, n3, tree, c)
        if e < err - 1e-12:
            best, err = n3, e
    if abs(best[0]) > 0.3:
        best = best * np.sign(best[0])
    else:
        best = best * np.sign(best[1] or 1.0)
    return best / np.linalg.norm(best), err


def _snap_inside(p: np.ndarray, r: float, grid: VoxelGrid) -> np.ndarray:
    """Move a point outside the volume to the max-distance voxel within about one radius."""
    if grid.contains(p[None])[0]:
        return p
    c = grid.to_index(p)
    for k in (max(1, int(np.ceil(r / grid.pitch))), 4, 8, 16):
        lo = np.maximum(c - k, 0)
        hi = np.minimum(c + k + 1, grid.inside.shape)
        sub = grid.dist[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        if sub.max() > 0:
            ijk = np.array(np.unravel_index(int(np.argmax(sub)), sub.shape)) + lo
            return grid.to_world(ijk)
    return p


def build_joint_tree(sk: CurveSkeleton, grid: VoxelGrid, vertices: np.ndarray, prune_factor: float = 2.0,
                     min_chain_frac: float = 0.04, rdp_factor: float = 0.6, split_factor: float = 6.0,
                     socket_factor: float = 1.0, min_bone_frac: float = 0.05,
                     merge_factor: float = 1.5) -> JointTree:
    """Joint tree (topologically ordered, named, with tails) from a bridged curve skeleton."""
    P, R = sk.points, np.maximum(sk.radius, 0.5 * grid.pitch)
    diag = float(np.linalg.norm(np.ptp(np.asarray(vertices, np.float64), axis=0)))
    alive = prune(P, R, sk.edges, prune_factor, min_chain_frac * diag)
    E = sk.edges[alive[sk.edges[:, 0]] & alive[sk.edges[:, 1]]]
    adj = _adjacency(len(P), E)
    merge_junctions(P, R, adj, alive, merge_factor)
    deg = np.array([len(a) for a in adj])
    nodes = np.nonzero(alive)[0]
    w = R[nodes] ** 2
    c = (P[nodes] * w[:, None]).sum(0) / w.sum()
    branch = nodes[deg[nodes] >= 3]
    cand = branch if len(branch) else nodes
    root = int(cand[np.argmin(np.linalg.norm(P[cand] - c, axis=1))])

    pos, par, rad, kind_of, node_joint = [P[root]], [-1], [R[root]], ["root"], {root: 0}
    chains = []  # (start joint, node chain)
    queue = deque([(root, -1)])
    seen = {root}
    lat = lateral_axis(vertices)
    # BFS over chains (junction to junction / leaf), joints placed per chain
    while queue:
        j, _ = queue.popleft()
        nbrs = sorted(adj[j] - seen)
        for nb in nbrs:
            if nb in seen:
                continue
            chain = _walk(adj, j, nb) if len(adj[nb]) == 2 else [j, nb]
            seen.update(chain[1:])
            ci = np.array(chain)
            socket = len(adj[j]) >= 3 or (j == root and len(adj[j]) >= 2)
            idx = chain_joints(P[ci], R[ci], socket, rdp_factor, split_factor, socket_factor,
                               min_tol=1.5 * grid.pitch, min_split=min_bone_frac * diag)
            if not idx or idx[-1] != len(chain) - 1:
                idx = idx + [len(chain) - 1]
            parent = node_joint[j]
            members = []
            for i in idx:
                node = chain[i]
                pos.append(P[node])
                par.append(parent)
                rad.append(R[node])
                kind_of.append("")
                parent = len(pos) - 1
                members.append(parent)
                if i == len(chain) - 1:
                    node_joint[node] = parent
            chains.append((node_joint[j], members, ci))
            end = chain[-1]
            if len(adj[end]) >= 2:
                queue.append((end, j))
    pos = np.array(pos, np.float64)
    par = np.array(par, np.int64)
    rad = np.array(rad, np.float64)
    pos = np.array([_snap_inside(p, r, grid) for p, r in zip(pos, rad)])
    names = _name(pos, par, rad, chains, lat)
    tails = _tails(pos, par, rad, max(diag, 1e-30))
    kinds = [n.split("_")[0].rstrip("0123456789") for n in names]
    return JointTree(positions=pos, parents=par, names=names, radius=rad, tails=tails, chain_of=kinds)


def _subtree_leaves(par: np.ndarray) -> np.ndarray:
    J = len(par)
    nchild = np.bincount(par[par >= 0], minlength=J)
    leaves = (nchild == 0).astype(np.int64)
    for j in range(J - 1, 0, -1):
        leaves[par[j]] += leaves[j]
    return leaves


def _name(pos, par, rad, chains, lat) -> list:
    """Heuristic names: hips/root, spine, leg, arm, neck (thick end), tail; _L/_R by lateral sign."""
    J = len(pos)
    names = [""] * J
    leaves = _subtree_leaves(par)
    r_root = rad[0]
    counter = defaultdict(int)
    chain_kind = {0: "root"}
    chain_base, continued = {}, set()
    legs_at_root = 0
    for start, members, ci in chains:
        if not members:
            continue
        first, last = members[0], members[-1]
        d = pos[last] - pos[start]
        d = d / max(np.linalg.norm(d), 1e-30)
        tail_r = rad[members[len(members) // 2:]].max()
        if leaves[first] >= 2:
            kind = "spine"
        elif d[2] < -0.5:
            kind = "leg"
        elif abs(d @ lat) > 0.6 and abs(d[2]) < 0.6:
            kind = "arm"
        elif tail_r >= 0.45 * r_root:
            kind = "neck"
        else:
            kind = "tail"
        if kind == "leg" and start == 0:
            legs_at_root += 1
        s = float((pos[members].mean(0) - pos[start]) @ lat)
        side = "_L" if s > 0.3 * rad[start] else "_R" if s < -0.3 * rad[start] else ""
        cont = chain_base.get(start)
        if kind == "spine" and cont is not None and cont[0].startswith("spine") and start not in continued:
            base, i0 = cont[0], cont[1] + 1  # the spine goes on through a junction: keep counting
            continued.add(start)
        else:
            n = counter[(kind, side)]
            counter[(kind, side)] += 1
            base, i0 = f"{kind}{n if n else ''}{side}", 0
        for i, m in enumerate(members):
            names[m] = f"{base}_{i0 + i:02d}"
            chain_kind[m] = kind
            chain_base[m] = (base, i0 + i)
    names[0] = "hips" if legs_at_root >= 2 else "root"
    seen = set()
    for j in range(J):
        nm, k = names[j] or f"joint_{j}", 1
        while nm in seen:
            nm, k = f"{names[j]}.{k:03d}", k + 1
        names[j] = nm
        seen.add(nm)
    return names


def _tails(pos: np.ndarray, par: np.ndarray, rad: np.ndarray, diag: float) -> np.ndarray:
    """Bone tails: the only child, else the child with the biggest subtree, else an extrusion."""
    J = len(pos)
    size = np.ones(J, np.int64)
    for j in range(J - 1, 0, -1):
        size[par[j]] += size[j]
    kids = defaultdict(list)
    for j in range(1, J):
        kids[int(par[j])].append(j)
    tails = np.zeros_like(pos)
    min_len = 1e-3 * diag
    for j in range(J):
        if kids[j]:
            c = max(kids[j], key=lambda k: size[k])
            t = pos[c]
            if np.linalg.norm(t - pos[j]) >= min_len:
                tails[j] = t
                continue
        d = pos[j] - pos[par[j]] if par[j] >= 0 else np.array([0.0, 0.0, 1.0])
        nd = np.linalg.norm(d)
        d = d / nd if nd > 1e-30 else np.array([0.0, 0.0, 1.0])
        L = max(rad[j], 0.25 * nd, min_len)
        tails[j] = pos[j] + d * L
    return tails
