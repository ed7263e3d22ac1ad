"""Inside/outside voxel grid by generalised winding number, plus the distance-to-boundary field.

Robust to polygon soups, holes, self-intersections and flipped pieces (``|w| > 0.5``).
Open shells (single-sided cloth, cards, a lone triangle) have no interior: the voxels the
surface touches are added only where they are not next to a closed part, so thin open
parts still get a 1-voxel volume without bridging nearby closed limbs.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

_N26 = np.ones((3, 3, 3), bool)


@dataclass
class VoxelGrid:
    """Boolean volume on a regular grid: voxel (i, j, k) has centre origin + pitch * (i, j, k)."""

    inside: np.ndarray  # (X, Y, Z) bool
    dist: np.ndarray  # (X, Y, Z) float32 distance to the nearest outside voxel, in voxels (0 outside)
    origin: np.ndarray  # (3,) float64 world centre of voxel (0, 0, 0)
    pitch: float
    n_shell: int = 0  # voxels added from open surface parts (no winding-number interior)

    def to_world(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (..., 3) -> world positions (..., 3)."""
        return self.origin + self.pitch * np.asarray(ijk, np.float64)

    def to_index(self, points: np.ndarray) -> np.ndarray:
        """World positions (..., 3) -> nearest voxel indices (..., 3), clipped to the grid."""
        ijk = np.rint((np.asarray(points, np.float64) - self.origin) / self.pitch).astype(np.int64)
        return np.clip(ijk, 0, np.array(self.inside.shape) - 1)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: the voxel of each point is inside."""
        ijk = self.to_index(points).reshape(-1, 3)
        return self.inside[ijk[:, 0], ijk[:, 1], ijk[:, 2]]


def surface_samples(vertices: np.ndarray, faces: np.ndarray, spacing: float, max_points: int = 4_000_000
                    ) -> np.ndarray:
    """Points on every triangle no farther than ``spacing`` apart (vertices, edges and interior)."""
    tri = vertices[faces]  # (F, 3, 3)
    e = np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2).max(1)
    n = np.clip(np.ceil(e / max(spacing, 1e-30)).astype(np.int64), 1, 64)
    total = int(((n + 1) * (n + 2) // 2).sum())
    if total > max_points:  # coarsen uniformly so memory stays bounded
        n = np.maximum(1, (n * np.sqrt(max_points / total)).astype(np.int64))
    out = [tri.reshape(-1, 3)]
    for k in np.unique(n):
        if k <= 1:
            continue
        sel = tri[n == k]
        a, b = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
        m = (a + b) <= k
        u, v = a[m] / k, b[m] / k
        w = 1 - u - v
        pts = (w[None, :, None] * sel[:, None, 0] + u[None, :, None] * sel[:, None, 1]
               + v[None, :, None] * sel[:, None, 2])
        out.append(pts.reshape(-1, 3))
    return np.concatenate(out)


def split_long_edges(V: np.ndarray, F: np.ndarray, max_edge: float, max_faces: int = 2_000_000
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Subdivide triangles until no edge is longer than ``max_edge`` (bounded face count)."""
    import trimesh

    e = np.linalg.norm(V[F[:, [1, 2, 0]]] - V[F], axis=2).max(1)
    est = float(((e / max_edge) ** 2).clip(1, None).sum())
    if est <= len(F) * 1.05 or est > max_faces:
        return V, F
    return trimesh.remesh.subdivide_to_size(V, F, max_edge, max_iter=20)


def _winding_inside(Vw: np.ndarray, F: np.ndarray, origin: np.ndarray, pitch: float, shape: tuple,
                    touched: np.ndarray) -> np.ndarray:
    """|winding number| > 0.5 per voxel, evaluated exactly only near the surface and where the
    even-index coarse lattice disagrees; elsewhere the (surface-free) coarse cell's value is used."""
    import igl

    def wn(ijk):
        if len(ijk) == 0:
            return np.zeros(0, bool)
        return np.abs(igl.fast_winding_number(Vw, F, np.ascontiguousarray(origin + pitch * ijk))) > 0.5

    cshape = tuple((n + 1) // 2 for n in shape)
    cijk = np.stack(np.meshgrid(*[np.arange(n) for n in cshape], indexing="ij"), -1).reshape(-1, 3)
    coarse = wn(2.0 * cijk).reshape(cshape)
    lo = [np.arange(n) // 2 for n in shape]
    hi = [(np.arange(n) + 1) // 2 for n in shape]
    vals = [coarse[np.ix_(a, b, cc)] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for cc in (lo[2], hi[2])]
    first = vals[0]
    agree = np.ones(shape, bool)
    for v in vals[1:]:
        agree &= v == first
    exact = ~agree | ndimage.binary_dilation(touched, _N26, iterations=2)
    out = first.copy()
    ids = np.argwhere(exact)
    out[tuple(ids.T)] = wn(ids.astype(np.float64))
    return out


def voxelize(vertices: np.ndarray, faces: np.ndarray, pitch_frac: float = 1 / 150,
             max_voxels: int = 3_000_000) -> VoxelGrid:
    """Winding-number voxel grid of a triangle soup at pitch ``pitch_frac`` x bbox diagonal."""
    V = np.ascontiguousarray(vertices, np.float64)
    F = np.ascontiguousarray(faces, np.int64)
    lo, hi = V.min(0), V.max(0)
    diag = float(np.linalg.norm(hi - lo))
    pitch = diag * pitch_frac
    ext = hi - lo
    while True:
        shape = np.ceil(ext / pitch).astype(np.int64) + 5  # 2 voxels of padding each side
        shape += shape % 2 == 0  # odd sizes: the coarse (even-index) lattice covers both ends
        if int(np.prod(shape)) <= max_voxels:
            break
        pitch *= 1.1
    origin = lo - 2 * pitch
    # Normalise coordinates for the winding-number query (scale-free numerics).
    c = (lo + hi) / 2
    s = 1.0 / max(diag, 1e-300)
    # Long thin triangles put most queries in the exact near field (slow) and need many surface
    # samples: split edges above 4 voxels first.
    Vsub, Fsub = split_long_edges(V, F, 4 * pitch)
    Vw = np.ascontiguousarray((Vsub - c) * s)
    # Voxels touched by the surface.
    pts = surface_samples(Vsub, Fsub, 0.5 * pitch)
    ijk = np.clip(np.rint((pts - origin) / pitch).astype(np.int64), 0, shape - 1)
    touched = np.zeros(tuple(shape), bool)
    touched[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    closed = _winding_inside(Vw, Fsub, (origin - c) * s, pitch * s, tuple(shape), touched)
    near_closed = ndimage.binary_dilation(closed, _N26, iterations=1)
    shell = touched & ~near_closed
    if shell.any():
        # reconnect open parts to the closed volume through the touched ring between them
        shell |= touched & ndimage.binary_dilation(shell, _N26, iterations=1)
    inside = closed | shell
    dist = ndimage.distance_transform_edt(inside).astype(np.float32)
    return VoxelGrid(inside=inside, dist=dist, origin=origin, pitch=float(pitch), n_shell=int(shell.sum()))
