"""Sparse differentiable rasteriser in plain torch (one code path for CPU and CUDA).

Method (soft silhouette edges + hard visibility):

* Faces are projected with the OpenCV pinhole camera.  Faces with a corner nearer than
  ``cam.near`` or beyond ``cam.far``, with zero screen area, and (``cfg.cull_backfaces``,
  default) back faces are not drawn: no clipping, so no NaN/inf from points behind the camera.
* Coverage / visibility (no grad): a vectorised scanline pass.  Per (face, pixel row) the
  triangle's span at the row centre is found from its edges and only the pixel centres
  inside it are enumerated (``repeat_interleave`` over per-face counts, chunked to
  ``cfg.max_pairs``); a hard z-buffer keeps the nearest face per pixel with
  ``scatter_reduce(amin)`` on a packed (float32 depth bits << 32 | face) int64 key.  All
  frames of the batch go through the same launches; nothing of size pixels x faces exists.
* Soft silhouette (differentiable): SoftRas' edge function ``sigmoid(+-d^2 / sigma)``, but
  with d the screen distance from the pixel centre to the nearest *silhouette edge* instead
  of to every triangle, so the interior is exactly 1 and interior edges leave no seams.
  Silhouette edges are contour edges (neighbour face missing, not drawn, or facing the other
  way; neighbours found on vertices welded by position, so split seams are not contours),
  enumerated in their bbox grown by ``r = sqrt(sigma ln(1/eps))`` px (a fixed-shape table of
  every face edge of the batch, in which other edges enumerate nothing; its pair count comes
  back in the coverage pass's one read of sizes).  Background
  pixels get ``alpha = sigmoid(-d^2/sigma)``; covered pixels ``1 - w (1 - sigmoid(d^2/sigma))``
  where w is the background fraction of the hard mask (bilinear) at two probe points
  ``r + 0.75`` and ``r + 1.75`` px beyond the edge: 1 on a true silhouette, 0 for a contour
  in front of another surface (an arm over the body), which therefore does not soften the
  surface.  Per pixel the edge with the largest effect wins (no grad), then d is recomputed
  differentiably.  The 0.5 iso-line is exactly the hard silhouette and alpha is continuous
  when an edge crosses a pixel centre (0.5 from both sides); it can still jump a little when
  the mask under a probe changes (concave silhouettes, inner contours near the silhouette)
  or a face turns edge-on and an edge stops being a contour.  Known limitation: a contour
  hidden behind a surface but within ~2 px of that surface's silhouette softens it too.
* RGB and depth (differentiable): per pixel, the z-buffer face (or, in the soft band just
  outside the silhouette, the face of the nearest silhouette edge) is interpolated with
  perspective-correct barycentrics (screen barycentrics clamped to the triangle outside it):
  colour (per-corner, per-vertex or bilinear UV texture), Lambert shading with face normals
  under a headlight + ambient (two-sided |n.l|), composited over the background with the
  soft alpha, so RGB gets the silhouette-edge gradients too.  Visibility between
  overlapping surfaces is hard (no depth softmax): occlusion boundaries inside the
  silhouette carry no position gradient.
* ``depth`` is the camera z of that face at the pixel (NOT alpha-weighted), 0 where no face
  is within the soft radius; multiply by ``alpha`` for an alpha-weighted depth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as Fn

from ..camera import Camera, pinhole
from ..errors import InputError
from .config import RenderConfig

__all__ = ["project", "render", "render_preview", "rasterize", "Fragments", "face_adjacency", "soft_radius",
           "surface_points"]

_LOW32 = (1 << 32) - 1


@dataclass
class Fragments:
    """Hard rasterisation: nearest face per pixel and its perspective-correct barycentrics."""

    face_id: torch.Tensor  # (B, H, W) long, -1 on background
    bary: torch.Tensor  # (B, H, W, 3) perspective-correct barycentrics (0 on background)
    depth: torch.Tensor  # (B, H, W) camera z (0 on background)
    mask: torch.Tensor  # (B, H, W) bool


def soft_radius(cfg: RenderConfig) -> float:
    """Pixel distance beyond which a face's soft edge contributes less than eps."""
    return math.sqrt(max(cfg.sigma, 1e-12) * math.log(1.0 / min(max(cfg.eps, 1e-12), 0.5)))


_CAM_CACHE: dict = {}


def _cams(cam, B: int, dtype, device):
    """Per-frame K (B,3,3), R (B,3,3), t (B,3), near (B,), far (B,) tensors and the image size.

    Memoised on the cameras' values (a host-side key): a fit renders the same cameras every
    iteration, so their tensors are made (and copied to the device) once."""
    cams = list(cam) if isinstance(cam, (list, tuple)) else [cam]
    try:
        key = (B, str(dtype), str(device)) + tuple(
            (np.asarray(c.K, np.float64).tobytes(), np.asarray(c.world_to_cam, np.float64).tobytes(), float(c.near),
             float(c.far), int(c.width), int(c.height)) for c in cams)
    except (AttributeError, TypeError, ValueError):
        key = None  # not cameras: _cams_uncached names the problem
    hit = _CAM_CACHE.get(key) if key is not None else None
    if hit is None:
        hit = _cams_uncached(cams, B, dtype, device)
        if key is not None:
            if len(_CAM_CACHE) > 32:
                _CAM_CACHE.clear()
            _CAM_CACHE[key] = hit
    return hit


def _cams_uncached(cams: list, B: int, dtype, device):
    if len(cams) == 0 or not all(isinstance(c, Camera) for c in cams):
        raise InputError("cam", "expected a records.Camera or a list of them")
    if len(cams) not in (1, B):
        raise InputError("cam", f"{len(cams)} cameras for {B} frames")
    W, H = cams[0].width, cams[0].height
    if any((c.width, c.height) != (W, H) for c in cams):
        raise InputError("cam", "all cameras of one render must have the same image size")
    if W < 1 or H < 1:
        raise InputError("cam", f"image size must be positive, got {W}x{H}")
    K = torch.as_tensor(np.stack([c.K for c in cams]), dtype=dtype, device=device)
    M = torch.as_tensor(np.stack([c.world_to_cam for c in cams]), dtype=dtype, device=device)
    near = torch.as_tensor([max(float(c.near), 1e-9) for c in cams], dtype=dtype, device=device)
    far = torch.as_tensor([float(c.far) for c in cams], dtype=dtype, device=device)
    n = B if len(cams) == 1 else 1
    rep = lambda a: a.expand(B, *a.shape[1:]) if n > 1 else a  # noqa: E731
    return rep(K), rep(M[:, :3, :3]), rep(M[:, :3, 3]), rep(near), rep(far), W, H


def project(points: torch.Tensor, cam):
    """Pixel coordinates (..., 2) and camera z (...) of world points (differentiable)."""
    if isinstance(cam, (list, tuple)):
        B = points.shape[0]
        K, R, t, _, _, _, _ = _cams(cam, B, points.dtype, points.device)
        shp = points.shape
        p = points.reshape(B, -1, 3)
        c = torch.einsum("bij,bnj->bni", R, p) + t[:, None]
        xy, z = pinhole(c, K[:, None])
        return xy.reshape(*shp[:-1], 2), z.reshape(shp[:-1])
    K, R, t, _, _, _, _ = _cams(cam, 1, points.dtype, points.device)
    c = points @ R[0].T + t[0]
    return pinhole(c, K[0])


_ADJ_CACHE: dict = {}
_WELD_CACHE: dict = {}
_RANGE_CACHE: dict = {}


def _faces_cached(cache: dict, faces: torch.Tensor, extra: tuple, compute):
    """``compute()`` memoised per faces tensor (+ ``extra``): the entry holds ``faces`` so its
    memory (part of the key) cannot be reused by another mesh, and a hit must match in content."""
    key = (faces.data_ptr(), tuple(faces.shape), faces._version, str(faces.device)) + extra
    hit = cache.get(key)
    if hit is not None and (hit[0] is faces or torch.equal(hit[0], faces)):
        return hit[1]
    out = compute()
    if len(cache) > 16:
        cache.clear()
    cache[key] = (faces, out)
    return out


def welded_faces(faces: torch.Tensor, verts: torch.Tensor, tol: float = 1e-6) -> torch.Tensor:
    """(F,3) faces re-indexed so vertices at the same position (``tol`` x extent) share one index.

    Split vertices (UV seams, flat shading: glTF duplicates them) would otherwise make every
    edge between them a contour.  Cached per faces tensor and vertex count, from the first
    positions seen (the weld does not change with the pose).
    """

    def weld():
        with torch.no_grad():
            v = verts.detach().reshape(-1, verts.shape[-2], 3)[0].double()
            if v.numel() and not bool(torch.isfinite(v).all()):  # once per mesh: the weld is cached
                raise InputError("verts", "contains NaN or inf")
            ext = float((v.amax(0) - v.amin(0)).max().clamp_min(1e-12)) if v.numel() else 1.0
            q = torch.round((v - v.amin(0)) / (ext * tol)).long() if v.numel() else v.long()
            _, inv = torch.unique(q, dim=0, return_inverse=True)
            return inv[faces] if faces.numel() else faces

    return _faces_cached(_WELD_CACHE, faces, (int(verts.shape[-2]),), weld)


def face_adjacency(faces: torch.Tensor):
    """(F,3) face across edge k (corners k -> k+1), -1 for boundary / non-manifold edges; (F,3) bool winding flip."""
    return _faces_cached(_ADJ_CACHE, faces, (), lambda: _face_adjacency(faces))


def _face_adjacency(faces: torch.Tensor):
    F = faces.shape[0]
    dev = faces.device
    a = faces.reshape(-1)
    b = faces.roll(-1, dims=1).reshape(-1)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    nv = int(faces.max().item()) + 1 if F else 1
    k = lo * nv + hi
    order = torch.argsort(k, stable=True)
    ks = k[order]
    _, inv, counts = torch.unique_consecutive(ks, return_inverse=True, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    pos = torch.arange(ks.numel(), device=dev) - starts[inv]
    two = (counts[inv] == 2) & (lo[order] != hi[order])
    partner = order[(starts[inv] + 1 - pos).clamp(0, max(ks.numel() - 1, 0))]
    adj = torch.full((F * 3,), -1, dtype=torch.long, device=dev)
    adj[order[two]] = partner[two] // 3
    flip = torch.zeros(F * 3, dtype=torch.bool, device=dev)
    # consistent winding: the partner traverses the edge in the opposite direction
    flip[order[two]] = (a[order[two]] == a[partner[two]])
    return adj.reshape(F, 3), flip.reshape(F, 3)


_NEIGHBOUR_CACHE: dict = {}


def _neighbour_code(faces: torch.Tensor, verts: torch.Tensor):
    """Per mesh (cached): (F,3) face across each edge of the welded mesh (0 where none) and (F,3) code c.  With
    s = drawn (front + 1) per face, edge k of a drawn face f is smooth (not a contour) iff s[neighbour] ==
    |c - s[f]|: c = 0 for a consistently wound neighbour (same facing), 3 for a flipped one (opposite facing), -10
    without a neighbour (never equal)."""
    wf = welded_faces(faces, verts)

    def make():
        adj, flip = face_adjacency(wf)
        return adj.clamp_min(0), torch.where(adj >= 0, flip.long() * 3, -10)

    return _faces_cached(_NEIGHBOUR_CACHE, wf, (), make)


def _bits(x: torch.Tensor) -> torch.Tensor:
    """Monotonic int64 key of non-negative floats (their float32 bit pattern)."""
    return x.float().clamp_min(0).contiguous().view(torch.int32).long()


def _scatter_amax_(buf: torch.Tensor, idx: torch.Tensor, key: torch.Tensor) -> None:
    """buf[idx] = max(buf[idx], key) for int64 keys (sort-based fallback where scatter_reduce lacks int64)."""
    try:
        buf.scatter_reduce_(0, idx, key, "amax")
        return
    except (RuntimeError, NotImplementedError):
        pass
    _scatter_amax_sorted_(buf, idx, key)


def _scatter_amax_sorted_(buf: torch.Tensor, idx: torch.Tensor, key: torch.Tensor) -> None:
    """Sort-based int64 scatter-max: the last key of each index after a (index, key) lexicographic sort."""
    if idx.numel() == 0:
        return
    o = torch.argsort(key, stable=True)
    i1 = idx[o]
    o2 = torch.argsort(i1, stable=True)
    i2, k2 = i1[o2], key[o][o2]
    last = torch.ones_like(i2, dtype=torch.bool)
    last[:-1] = i2[1:] != i2[:-1]
    i3, k3 = i2[last], k2[last]
    buf[i3] = torch.maximum(buf[i3], k3)


def _chunks(cnt: torch.Tensor, max_pairs: int, total: int | None = None):
    """Face ranges (a, b, pairs, pairs before a) of [a, b) whose pair counts sum to about max_pairs (a single
    face may exceed it).  ``total``: the sum of ``cnt`` when the caller has read it already (no host read then,
    unless there is more than one chunk)."""
    n = cnt.numel()
    if n == 0 or total == 0:
        return []
    if total is None or total > max_pairs:
        cum = torch.cumsum(cnt, 0)
        total = int(cum[-1].item()) if total is None else total
    if total == 0:
        return []
    if total <= max_pairs:
        return [(0, n, total, 0)]
    cuts = torch.searchsorted(cum, torch.arange(max_pairs, total, max_pairs, device=cnt.device), right=True)
    bounds = torch.unique(torch.cat([torch.tensor([0, n], device=cnt.device), cuts.clamp(0, n)]))
    ends = cum[bounds[1:] - 1]
    starts = torch.cat([torch.zeros(1, dtype=cum.dtype, device=cum.device), cum[bounds[1:-1] - 1]])
    out = []
    for a, b, c, s in zip(bounds[:-1].tolist(), bounds[1:].tolist(), (ends - starts).tolist(),
                          starts.tolist()):  # few chunks: small lists
        if c > 0:
            out.append((a, b, c, s))
    return out


class _Setup:
    """Per-batch screen data: differentiable projected vertices / face corners and no-grad per-face tables."""

    def __init__(self, verts, faces, cam, cfg: RenderConfig, soft: bool):
        B, V, _ = verts.shape
        F = faces.shape[0]
        dt, dev = verts.dtype, verts.device
        K, R, t, near, far, W, H = _cams(cam, B, dt, dev)
        self.B, self.V, self.F, self.W, self.H = B, V, F, W, H
        self.faces = faces
        self.r = soft_radius(cfg) if soft else 0.0
        self.cam_pts = torch.einsum("bij,bvj->bvi", R, verts) + t[:, None]  # (B,V,3), differentiable
        zc = torch.maximum(self.cam_pts[..., 2], 0.5 * near[:, None])  # only undrawn faces are clamped
        self.iz = 1.0 / zc  # (B,V)
        X = self.cam_pts[..., 0] * self.iz
        Y = self.cam_pts[..., 1] * self.iz
        sx = K[:, None, 0, 0] * X + K[:, None, 0, 1] * Y + K[:, None, 0, 2]
        sy = K[:, None, 1, 1] * Y + K[:, None, 1, 2]
        self.scr = torch.stack([sx, sy], -1)  # (B,V,2) differentiable
        self.vid = (faces[None] + torch.arange(B, device=dev)[:, None, None] * V).reshape(-1)  # (B*F*3,)
        self.corners = self.scr.reshape(-1, 2).index_select(0, self.vid).reshape(B * F, 6)  # differentiable
        with torch.no_grad():
            P = self.corners.detach().reshape(B, F, 3, 2)
            Zr = self.cam_pts.detach()[..., 2].reshape(-1).index_select(0, self.vid).reshape(B, F, 3)
            izc = self.iz.detach().reshape(-1).index_select(0, self.vid).reshape(B, F, 3)
            x, y = P[..., 0], P[..., 1]
            x0, x1, x2 = x.unbind(-1)
            y0, y1, y2 = y.unbind(-1)
            area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
            valid = ((Zr > near[:, None, None]).all(-1) & (Zr < far[:, None, None]).all(-1)
                     & torch.isfinite(area) & (area.abs() > 1e-10))
            front = area < 0  # counter-clockwise in Blender's view = clockwise with y down
            drawn = valid & front if cfg.cull_backfaces else valid
            lim = float(max(W, H) + 2)
            xmin = x.amin(-1).clamp(-2, lim)
            xmax = x.amax(-1).clamp(-2, lim)
            ymin = y.amin(-1).clamp(-2, lim)
            ymax = y.amax(-1).clamp(-2, lim)
            i0 = torch.ceil(xmin - 0.5).long().clamp(0, W)
            i1 = torch.floor(xmax - 0.5).long().clamp(-1, W - 1)
            j0 = torch.ceil(ymin - 0.5).long().clamp(0, H)
            j1 = torch.floor(ymax - 0.5).long().clamp(-1, H - 1)
            ok = drawn & (i1 >= i0)
            self.j0 = j0
            self.ny = (j1 - j0 + 1).clamp_min(0) * ok
            # 1/z plane iz(p) = a px + b py + c of each face (perspective-correct depth at pixel centres)
            inv_a = 1.0 / torch.where(area.abs() > 1e-10, area, torch.ones_like(area))
            ys1, ys2 = y.roll(-1, -1), y.roll(-2, -1)
            xs1, xs2 = x.roll(-1, -1), x.roll(-2, -1)
            self.plane = torch.stack([((ys1 - ys2) * izc).sum(-1) * inv_a, ((xs2 - xs1) * izc).sum(-1) * inv_a,
                                      ((xs1 * ys2 - xs2 * ys1) * izc).sum(-1) * inv_a], -1)  # (B,F,3)
            self.P = P
            # contour edges (B,F,3) (soft renders only): neighbour missing, not drawn or facing the other way
            self.contour = None
            if soft and F > 0 and self.r > 0:
                nb, code = _neighbour_code(faces, verts)
                s = drawn * (front + 1)  # 0: not drawn, 1: back, 2: front
                self.contour = drawn[..., None] & (s[:, nb] != (code - s[..., None]).abs())

    def face_shade(self, lights, cfg: RenderConfig):
        """(B*F,) Lambert shade of each face: ambient + sum_i I_i |n . d_i| (two-sided, camera space)."""
        pc = self.cam_pts.reshape(-1, 3).index_select(0, self.vid).reshape(-1, 3, 3)
        n = torch.cross(pc[:, 1] - pc[:, 0], pc[:, 2] - pc[:, 0], dim=-1)
        n = n * torch.rsqrt((n * n).sum(-1, keepdim=True) + 1e-30)
        amb, dirs = _lights(lights, cfg, n.dtype, n.device)
        shade = torch.full(n.shape[:1], amb, dtype=n.dtype, device=n.device)
        for d, inten in dirs:
            shade = shade + inten * (n @ d).abs()
        return shade


def _read_sizes(S: _Setup, finite: torch.Tensor | None, edges: _EdgeTable | None):
    """The one host read before the scanline pass: (row count of the coverage pass, pixel pairs of the
    silhouette edges or 0).  ``finite`` (a 0-d bool: all vertices finite) comes back in the same read;
    InputError when it is false."""
    with torch.no_grad():
        parts = [S.ny.sum()]
        if finite is not None:
            parts.append(finite.to(S.ny.dtype))
        if edges is not None:
            parts.append(edges.total)
        got = torch.stack(parts).tolist()
    if finite is not None and not got[1]:
        raise InputError("verts", "contains NaN or inf")
    return got[0], (got[-1] if edges is not None else 0)


def _coverage(S: _Setup, cfg: RenderConfig, need_z: bool, nrow: int):
    """No-grad scanline pass over drawn faces: (B*H*W,) packed z-buffer key (-1 = empty; or None) and coverage.

    Per (face, pixel row) the triangle's span at the row centre is intersected with its three
    edges, then only the pixel centres inside the span are enumerated (inclusive, +-1e-5 px,
    so shared edges never leave gaps).  ``nrow``: the total row count (``S.ny`` summed, read by
    :func:`_read_sizes`).
    """
    B, F, W, H = S.B, S.F, S.W, S.H
    dev = S.P.device
    n_pix = B * H * W
    zbuf = torch.full((n_pix,), -1, dtype=torch.long, device=dev) if need_z else None
    covered = torch.zeros(n_pix, dtype=torch.bool, device=dev)
    with torch.no_grad():
        ny = S.ny.reshape(-1)  # rows per face (0: not drawn); faces with none enumerate nothing
        if nrow == 0:
            return zbuf, covered
        pf = torch.repeat_interleave(torch.arange(ny.numel(), device=dev), ny, output_size=nrow)  # global bf
        excl = torch.cumsum(ny, 0) - ny
        row = S.j0.reshape(-1)[pf] + torch.arange(nrow, device=dev) - excl[pf]
        P = S.P.reshape(-1, 6).index_select(0, pf)  # (R, 6) float
        yc = row.to(P.dtype) + 0.5
        ycc = yc[:, None]
        xa, ya = P[:, 0::2], P[:, 1::2]  # (R, 3) corners k; the edge k -> k + 1
        xb, yb = xa.roll(-1, 1), ya.roll(-1, 1)
        dy = yb - ya
        ok = (ycc >= torch.minimum(ya, yb)) & (ycc <= torch.maximum(ya, yb)) & (dy != 0)
        xi = xa + (ycc - ya) * (xb - xa) / torch.where(dy != 0, dy, torch.ones_like(dy))
        xl = torch.where(ok, xi, float("inf")).amin(1)  # the span: min / max over the edges the row crosses
        xr = torch.where(ok, xi, -float("inf")).amax(1)
        good = xl <= xr
        lim = float(W + 2)
        c0 = torch.ceil(xl.clamp(-2, lim) - 0.5 - 1e-5).long().clamp(0, W)
        c1 = torch.floor(xr.clamp(-2, lim) - 0.5 + 1e-5).long().clamp(-1, W - 1)
        nx = ((c1 - c0 + 1).clamp_min(0)) * good
        bf_row = pf
        brow = row + torch.div(bf_row, F, rounding_mode="floor") * H  # batch-stacked row
        excl = torch.cumsum(nx, 0) - nx
        itab = torch.stack([brow * W + c0 - excl, c0 - excl, bf_row], 1)  # pixel = k + [0], column = k + [1]
        if need_z:
            pl = S.plane.reshape(-1, 3).index_select(0, bf_row)
            ztab = torch.stack([pl[:, 0], pl[:, 1] * yc + pl[:, 2]], 1)  # iz = a * (col + 0.5) + zrow
        for a, b, n, s0 in _chunks(nx, cfg.max_pairs):
            pr = torch.repeat_interleave(torch.arange(a, b, device=dev), nx[a:b], output_size=n)
            k = torch.arange(s0, s0 + n, device=dev)
            t = itab.index_select(0, pr)
            pix = k + t[:, 0]
            if need_z:
                zt = ztab.index_select(0, pr)
                izv = zt[:, 0] * ((k + t[:, 1]).to(zt.dtype) + 0.5) + zt[:, 1]
                _scatter_amax_(zbuf, pix, (_bits(izv) << 32) | t[:, 2])
            else:
                covered.index_fill_(0, pix, True)
    if need_z:
        covered = zbuf >= 0
    return zbuf, covered


_CONST_CACHE: dict = {}


def _const(key: tuple, make):
    """Small constant tensor ``make()`` memoised on ``key`` (which names its dtype / device): made once, not per
    render."""
    hit = _CONST_CACHE.get(key)
    if hit is None:
        if len(_CONST_CACHE) > 64:
            _CONST_CACHE.clear()
        hit = _CONST_CACHE[key] = make()
    return hit


@dataclass
class _EdgeTable:
    """No-grad table of every face edge of a batch, id (b F + f) 3 + k (corner k -> k + 1): fixed shape.

    cnt (E,): pixel centres in the edge's bbox grown by the soft radius, 0 unless it is a contour
    edge; ints (4, E): pairs before the edge, bbox width, pixel index of the bbox's first pixel,
    index of the frame's pixel (0, 0) in the padded mask; flts (9, E): the first pixel's centre
    (x, y), corner a (x, y), e = b - a (x, y), |e|^2 + 1e-20, unit normal pointing away from the
    face (x, y)."""

    cnt: torch.Tensor
    ints: torch.Tensor
    flts: torch.Tensor
    total: torch.Tensor  # 0-d: cnt summed (read back by _read_sizes)
    pad: int  # mask padding (px): every probe of a pair within the soft radius lies inside it


def _edge_table(S: _Setup) -> _EdgeTable | None:
    """The silhouette edges' table (None without faces or soft radius); non-contour edges enumerate no pixel."""
    B, F, W, H, r = S.B, S.F, S.W, S.H, S.r
    if F == 0 or r <= 0:
        return None
    dev = S.P.device
    pad = int(math.ceil(2 * r + 1.75)) + 2  # |probe - pixel centre| < 2 r + 1.75, + the bilinear corner
    with torch.no_grad():
        Pa = S.P  # (B, F, 3, 2) corner k
        Pb = Pa.roll(-1, 2)
        e, c = Pb - Pa, Pa.roll(-2, 2) - Pa
        ex, ey = e.unbind(-1)
        l2 = ex * ex + ey * ey
        ln = torch.sqrt(l2).clamp_min(1e-12)
        nxo, nyo = ey / ln, -ex / ln
        flip = (nxo * c[..., 0] + nyo * c[..., 1]) > 0  # make the normal point away from the face
        nxo = torch.where(flip, -nxo, nxo)
        nyo = torch.where(flip, -nyo, nyo)
        lim = float(max(W, H) + 2)
        c0 = torch.ceil((torch.minimum(Pa, Pb) - r).clamp(-2, lim) - 0.5).long().clamp_min(0)  # (x, y) first
        last = _const(("last", W, H, dev), lambda: torch.tensor([W - 1, H - 1], device=dev))
        c1 = torch.minimum(torch.floor((torch.maximum(Pa, Pb) + r).clamp(-2, lim) - 0.5).long(), last)
        ext = (c1 - c0 + 1).clamp_min(0)
        cnt = ext.prod(-1) * S.contour  # (B, F, 3)
        cum = torch.cumsum(cnt.reshape(-1), 0)
        rows = _const(("rows", B, W, H, pad, dev), lambda: _frame_rows(B, W, H, pad, dev))
        first = c0[..., 1] * W + c0[..., 0] + rows[0]
        ints = torch.stack([cum.view_as(cnt) - cnt, ext[..., 0], first, rows[1].expand_as(cnt)]).reshape(4, -1)
        c0f = c0.to(Pa.dtype) + 0.5
        flts = torch.stack([c0f[..., 0], c0f[..., 1], Pa[..., 0], Pa[..., 1], ex, ey, l2 + 1e-20, nxo,
                            nyo]).reshape(9, -1)
    return _EdgeTable(cnt.reshape(-1), ints, flts, cum[-1], pad)


def _frame_rows(B: int, W: int, H: int, pad: int, dev):
    """(2, B, 1, 1) per frame b: the index of its first pixel, b H W, and of its pixel (0, 0) in the (B, H + 2 pad,
    W + 2 pad) padded mask."""
    b = torch.arange(B, device=dev)
    Wp, Hp = W + 2 * pad, H + 2 * pad
    return torch.stack([b * (H * W), (b * Hp + pad) * Wp + pad]).reshape(2, B, 1, 1)


def _closest(ax, ay, ex, ey, fx, fy, den=None):
    """Squared distance from points (fx, fy) to segments a -> a + e, and the closest points; den: |e|^2 + 1e-20
    when known, else computed here after the numerator (the plain formula's graph, so its gradients sum in the
    plain formula's order)."""
    qx, qy = fx - ax, fy - ay
    tt = ((qx * ex + qy * ey) / (ex * ex + ey * ey + 1e-20 if den is None else den)).clamp(0, 1)
    cx, cy = ax + tt * ex, ay + tt * ey
    dx, dy = fx - cx, fy - cy
    return dx * dx + dy * dy, cx, cy


def _seg_d2(ax, ay, bx, by, fx, fy):
    """Squared distance from points (fx, fy) to segments a-b, and the closest points."""
    return _closest(ax, ay, bx - ax, by - ay, fx, fy)


def _edge_pairs(T: _EdgeTable, a: int, b: int, n: int, s0: int, W: int, r2: float):
    """(pixel centre, edge) pairs of edges a..b (pairs s0 .. s0 + n) within the soft radius: edge id, pixel index,
    squared distance, closest point (x, y), outward normal (x, y), padded-mask index of the frame's pixel (0, 0)."""
    dev = T.cnt.device
    pe = torch.repeat_interleave(torch.arange(a, b, device=dev), T.cnt[a:b], output_size=n)
    excl, nx, first, pbase = T.ints.index_select(1, pe).unbind(0)
    fx0, fy0, ax, ay, ex, ey, den, ox, oy = T.flts.index_select(1, pe).unbind(0)
    off = torch.arange(s0, s0 + n, device=dev) - excl
    ly = torch.div(off, nx, rounding_mode="floor")
    lx = off - ly * nx
    d2, cx, cy = _closest(ax, ay, ex, ey, fx0 + lx.to(fx0.dtype), fy0 + ly.to(fy0.dtype), den)
    sel = (d2 < r2).nonzero().squeeze(1)
    return tuple(t.index_select(0, sel) for t in (pe, first + ly * W + lx, d2, cx, cy, ox, oy, pbase))


def _probe_bg(bg: torch.Tensor, Wp: int, ro, cx, cy, ox, oy, pbase):
    """Background fraction (bilinear in the hard mask) summed over the probe points cx + ro_i (ox, oy) beyond
    the edge, in the order probe, corner (00, 10, 01, 11); bg the flat (B, H + 2 pad, W + 2 pad) background
    mask, padded with background (Wp = W + 2 pad)."""
    sx = cx + ox * ro - 0.5  # (probes, N)
    sy = cy + oy * ro - 0.5
    x0f, y0f = torch.floor(sx), torch.floor(sy)
    tx, ty = sx - x0f, sy - y0f
    ux, uy = 1 - tx, 1 - ty
    wt = torch.stack([ux, tx, ux, tx], 1) * torch.stack([uy, uy, ty, ty], 1)  # (probes, 4, N)
    dev = bg.device
    corner = _const(("corner", Wp, dev), lambda: torch.tensor([0, 1, Wp, Wp + 1], device=dev)[None, :, None])
    idx = (pbase + y0f.long() * Wp + x0f.long())[:, None] + corner  # (probes, 4, N)
    w, *terms = (wt * bg.index_select(0, idx.reshape(-1)).reshape(wt.shape)).reshape(-1, cx.shape[0]).unbind(0)
    for t in terms:
        w = w + t
    return w


def _silhouette_edges(S: _Setup, covered: torch.Tensor, T: _EdgeTable | None, total: int, cfg: RenderConfig):
    """No-grad: per pixel the silhouette edge with the largest effect within the soft radius, as a (B*H*W,) packed
    key (effect's float32 bits << 32 | face-edge id (b F + f) 3 + k; -1: none), and its probe weight w ((B*H*W,)
    background fraction, 1 on background pixels); (all -1, None) without edges.  ``total``: the table's pair
    count (read by :func:`_read_sizes`)."""
    B, W, H = S.B, S.W, S.H
    dev, dt = S.P.device, S.P.dtype
    n_pix = B * H * W
    if T is None or total == 0:
        return torch.full((n_pix,), -1, dtype=torch.long, device=dev), None
    sigma, pad = cfg.sigma, T.pad
    ebuf = torch.full((n_pix,), -1, dtype=torch.long, device=dev)  # amax of (effect bits, edge): the winner
    with torch.no_grad():
        bg = Fn.pad((~covered).reshape(B, H, W), (pad, pad, pad, pad), value=True).reshape(-1)
        ro = _const(("ro", S.r, dt, dev), lambda: torch.tensor([[S.r + 0.75], [S.r + 1.75]], dtype=dt, device=dev))
        kept = []
        for a, b, n, s0 in _chunks(T.cnt, cfg.max_pairs, total):
            pe, pix, d2, cx, cy, ox, oy, pbase = _edge_pairs(T, a, b, n, s0, W, S.r * S.r)
            cov = covered.index_select(0, pix)
            # covered pixels: weight = background fraction (bilinear in the hard mask) at probes beyond the edge
            w = torch.where(cov, _probe_bg(bg, W + 2 * pad, ro, cx, cy, ox, oy, pbase) / ro.shape[0], 1.0)
            om = 1 - torch.sigmoid(d2 / sigma)
            amount = torch.where(cov, w * om, om)  # alpha deficit (covered) or alpha (background)
            key = torch.where(w > 0, (_bits(amount) << 32) | pe, -2)  # -2: no effect (the buffer starts at -1)
            _scatter_amax_(ebuf, pix, key)
            kept.append((pix, key, w))
    wbuf = torch.zeros(n_pix, dtype=dt, device=dev)
    for pk, kk, wk in kept:  # the winner's weight: one (pixel, edge) key wins per pixel
        wbuf.index_add_(0, pk, wk * (ebuf.index_select(0, pk) == kk))
    return ebuf, wbuf


def _soft_alpha(S: _Setup, covered, ekey, wbuf, cfg: RenderConfig):
    """Differentiable alpha (B*H*W,): soft edge of the winning silhouette edge (``ekey``, ``wbuf``: see
    :func:`_silhouette_edges`), else hard coverage.

    Background pixels: sigmoid(-d^2/sigma); covered pixels: 1 - w (1 - sigmoid(d^2/sigma)) with w
    the fraction of probe points beyond the edge that are background (1 on a plain silhouette).
    """
    dt = S.scr.dtype
    alpha = covered.to(dt)
    pix = (ekey >= 0).nonzero().squeeze(1)
    if pix.numel() == 0:
        return alpha
    e = ekey.index_select(0, pix) & _LOW32
    bf = torch.div(e, 3, rounding_mode="floor")
    k = e - 3 * bf
    k1 = (k + 1) % 3
    g = S.corners.index_select(0, bf)  # (N,6) differentiable
    ab = torch.gather(g, 1, torch.stack([2 * k, 2 * k + 1, 2 * k1, 2 * k1 + 1], 1))
    fx = (pix % S.W).to(dt) + 0.5
    fy = (torch.div(pix, S.W, rounding_mode="floor") % S.H).to(dt) + 0.5
    d2, _, _ = _seg_d2(ab[:, 0], ab[:, 1], ab[:, 2], ab[:, 3], fx, fy)
    cov = covered[pix]
    sg = torch.sigmoid(torch.where(cov, d2, -d2) / cfg.sigma)
    w = wbuf.index_select(0, pix).to(dt)
    return alpha.index_copy_(0, pix, torch.where(cov, 1 - w * (1 - sg), sg))


def _colour_table(color, S: _Setup, dt, dev):
    """Per-face corner colours (B*F, 9) from (F,3,3), (B,F,3,3), (B,V,3) or (V,3) input, or None."""
    if color is None:
        return None
    B, V, F = S.B, S.V, S.F
    c = torch.as_tensor(color, dtype=dt, device=dev)
    if c.dim() == 3 and tuple(c.shape) == (F, 3, 3):
        return c.reshape(1, F, 9).expand(B, F, 9).reshape(B * F, 9)
    if c.dim() == 4 and tuple(c.shape) == (B, F, 3, 3):
        return c.reshape(B * F, 9)
    if c.dim() == 3 and tuple(c.shape) == (B, V, 3):
        return c.reshape(B * V, 3).index_select(0, S.vid).reshape(B * F, 9)
    if c.dim() == 2 and tuple(c.shape) == (V, 3):
        return c.expand(B, V, 3).reshape(B * V, 3).index_select(0, S.vid).reshape(B * F, 9)
    raise InputError("color", f"expected (F,3,3), (B,F,3,3), (B,V,3) or (V,3), got {tuple(c.shape)}")


def _lights(lights, cfg: RenderConfig, dt, dev):
    """(ambient, list of (direction travelled by the light in camera space (3,), intensity))."""
    if lights is None:
        return cfg.ambient, [(torch.tensor([0.0, 0.0, 1.0], dtype=dt, device=dev), cfg.diffuse)]
    amb = float(lights.get("ambient", cfg.ambient))
    out = []
    for d, i in lights.get("directional", []):
        v = torch.as_tensor(d, dtype=dt, device=dev).reshape(3)
        out.append((v / v.norm().clamp_min(1e-12), float(i)))
    return amb, out


def _validate(verts, faces):
    """Check shapes, index range and finiteness (InputError otherwise); faces as long on verts' device."""
    if not torch.is_tensor(verts) or verts.dim() != 3 or verts.shape[-1] != 3:
        raise InputError("verts", f"expected a (B, V, 3) tensor, got {getattr(verts, 'shape', type(verts))}")
    if not torch.is_tensor(faces) or faces.dim() != 2 or (faces.numel() and faces.shape[1] != 3):
        raise InputError("faces", f"expected an (F, 3) tensor, got {getattr(faces, 'shape', type(faces))}")
    faces = faces.reshape(-1, 3).to(device=verts.device, dtype=torch.long)
    V = int(verts.shape[1])
    in_range = _faces_cached(_RANGE_CACHE, faces, (V,), lambda: not faces.numel() or bool(
        (faces.min() >= 0) & (faces.max() < V)))  # one check per faces tensor, not per render
    if not in_range:
        raise InputError("faces", f"vertex index out of range 0..{V - 1}")
    return faces  # finiteness of verts: checked by _coverage, in the same host sync as its row count


def _background(background, B, H, W, dt, dev):
    """Background as a (B,H,W,3) view: a value, an RGB, a colour per frame (B,3), an image (H,W,3) or images."""
    bg = torch.as_tensor(background, dtype=dt, device=dev)
    try:
        if bg.dim() <= 1:
            return bg.reshape(1, 1, 1, -1).expand(B, H, W, 3)
        if bg.dim() == 2:
            return bg.reshape(-1, 1, 1, 3).expand(B, H, W, 3)
        return bg.expand(B, H, W, 3)
    except RuntimeError:
        raise InputError("background", f"cannot broadcast {tuple(bg.shape)} to ({B}, {H}, {W}, 3)") from None


def _render(verts, faces, cam, color, uv, texture, outputs, cfg, background, lights, soft: bool):
    """Shared body of render / render_preview / rasterize (soft=False: hard edges, alpha = coverage)."""
    faces = _validate(verts, faces)
    B, V, _ = verts.shape
    F = faces.shape[0]
    dt, dev = verts.dtype, verts.device
    if not dt.is_floating_point:
        raise InputError("verts", "must be a floating-point tensor")
    outputs = tuple(outputs)
    unknown = set(outputs) - {"alpha", "rgb", "depth", "face_id", "mask", "bary"}
    if unknown:
        raise InputError("outputs", f"unknown output(s) {sorted(unknown)}")
    if texture is not None and uv is None:
        raise InputError("uv", "a texture needs per-corner uv (F,3,2)")
    S = _Setup(verts, faces, cam, cfg, soft)
    W, H = S.W, S.H
    n_pix = B * H * W
    need_sel = any(o in outputs for o in ("rgb", "depth", "face_id", "bary"))
    edges = _edge_table(S) if soft else None
    nrow, n_edge_pairs = _read_sizes(S, torch.isfinite(verts).all() if verts.numel() else None, edges)
    zbuf, covered = _coverage(S, cfg, need_sel, nrow)
    out = {}
    ekey, wbuf = _silhouette_edges(S, covered, edges, n_edge_pairs, cfg) if soft else (None, None)
    alpha = _soft_alpha(S, covered, ekey, wbuf, cfg) if wbuf is not None else covered.to(dt)
    if "mask" in outputs:
        out["mask"] = covered.reshape(B, H, W)
    if "alpha" in outputs:
        out["alpha"] = alpha.reshape(B, H, W)
    if need_sel:
        if wbuf is not None:  # and the soft band just outside: the face of the nearest silhouette edge
            pa = (covered | (ekey >= 0)).nonzero().squeeze(1)
            bf = torch.where(covered.index_select(0, pa), zbuf.index_select(0, pa) & _LOW32,
                             torch.div(ekey.index_select(0, pa) & _LOW32, 3, rounding_mode="floor"))
        else:
            pa = covered.nonzero().squeeze(1)
            bf = zbuf.index_select(0, pa) & _LOW32  # amax of (1/z bits, face): the nearest face
        b = torch.div(bf, F, rounding_mode="floor") if F else bf
        fl = bf - b * F
        if "face_id" in outputs:
            fid = torch.full((n_pix,), -1, dtype=torch.long, device=dev).index_copy_(0, pa, fl)
            out["face_id"] = fid.reshape(B, H, W)
        parts = [S.corners, S.iz.reshape(-1).index_select(0, S.vid).reshape(B * F, 3)]
        want_rgb = "rgb" in outputs
        ctab = _colour_table(color, S, dt, dev) if want_rgb else None
        if want_rgb:
            parts.append(S.face_shade(lights, cfg)[:, None])
            if ctab is not None:
                parts.append(ctab)
        g = torch.cat(parts, 1).index_select(0, bf).t().contiguous().unbind(0)  # K x (A,): one gather, SoA rows
        px = (pa % W).to(dt) + 0.5
        py = (torch.div(pa, W, rounding_mode="floor") % H).to(dt) + 0.5
        bary, depth = _persp_bary(g[0:6], g[6:9], px, py)
        if "bary" in outputs:
            bimg = torch.zeros(n_pix, 3, dtype=dt, device=dev).index_copy_(0, pa, torch.stack(bary, 1))
            out["bary"] = bimg.reshape(B, H, W, 3)
        if "depth" in outputs:
            out["depth"] = torch.zeros(n_pix, dtype=dt, device=dev).index_copy_(0, pa, depth).reshape(B, H, W)
        if want_rgb:
            shade = g[9]
            if ctab is not None:
                c = g[10:19]
                albedo = torch.stack([bary[0] * c[i] + bary[1] * c[3 + i] + bary[2] * c[6 + i] for i in range(3)], 1)
            else:
                albedo = None  # white
            if texture is not None:
                tex = _sample_texture(texture, uv, fl, bary, dt, dev)
                albedo = tex if albedo is None else albedo * tex
            fg = shade[:, None].expand(-1, 3) if albedo is None else albedo * shade[:, None]
            a = alpha.index_select(0, pa)[:, None]
            bgt = torch.as_tensor(background, dtype=dt, device=dev)
            if bgt.dim() <= 1:  # constant colour: no per-pixel gather
                bga = bgt.reshape(1, -1).expand(1, 3)
                bg = bga.expand(n_pix, 3)
            elif bgt.numel() == B * 3 and (bgt.dim() == 2 or tuple(bgt.shape[1:3]) == (1, 1)):  # a colour per frame
                bgc = bgt.reshape(B, 3)
                bga = bgc.index_select(0, b)
                bg = bgc[:, None, :].expand(B, H * W, 3).reshape(n_pix, 3)
            else:
                bg = _background(bgt, B, H, W, dt, dev).reshape(n_pix, 3)
                bga = bg.index_select(0, pa)
            img = bg.clone()  # contiguous (bg may be an expanded constant)
            out["rgb"] = img.index_copy_(0, pa, bga + a * (fg - bga)).reshape(B, H, W, 3)
    if verts.requires_grad and torch.is_grad_enabled():  # keep backward valid when nothing is visible
        zero = verts.sum() * 0.0
        for k in ("alpha", "rgb", "depth"):
            if k in out and not out[k].requires_grad:
                out[k] = out[k] + zero
    return out


def _persp_bary(cor, iz, px, py):
    """Perspective-correct barycentrics (3 x (A,)), screen ones clamped to the triangle, and depth (A,) at pixel
    centres."""
    b0, b1, b2, depth = _PerspBary.apply(*cor, *iz, px, py)
    return (b0, b1, b2), depth


def _interp_fwd(x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py):
    """Shared forward of _PerspBary: clamped edge functions e, weights w = e / z, 1 / sum(w), sum(e)."""
    dx0, dy0, dx1, dy1, dx2, dy2 = x0 - px, y0 - py, x1 - px, y1 - py, x2 - px, y2 - py
    r0 = dx1 * dy2 - dy1 * dx2
    r1 = dx2 * dy0 - dy2 * dx0
    r2 = dx0 * dy1 - dy0 * dx1
    sgn = torch.where(r0 + r1 + r2 < 0, -1.0, 1.0).to(r0.dtype)
    e0, e1, e2 = (r0 * sgn).clamp_min(0), (r1 * sgn).clamp_min(0), (r2 * sgn).clamp_min(0)
    w0, w1, w2 = e0 * iz0, e1 * iz1, e2 * iz2
    inv = 1.0 / (w0 + w1 + w2).clamp_min(1e-30)
    return (dx0, dy0, dx1, dy1, dx2, dy2), sgn, (e0, e1, e2), (w0, w1, w2), inv


class _PerspBary(torch.autograd.Function):
    """Fused perspective-correct interpolation at pixel centres (saves only its inputs; backward by hand)."""

    @staticmethod
    def forward(ctx, x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py):
        _, _, (e0, e1, e2), (w0, w1, w2), inv = _interp_fwd(x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py)
        ctx.save_for_backward(x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py)
        return w0 * inv, w1 * inv, w2 * inv, (e0 + e1 + e2) * inv

    @staticmethod
    def backward(ctx, gb0, gb1, gb2, gd):
        x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py = ctx.saved_tensors
        (dx0, dy0, dx1, dy1, dx2, dy2), sgn, (e0, e1, e2), (w0, w1, w2), inv = _interp_fwd(
            x0, y0, x1, y1, x2, y2, iz0, iz1, iz2, px, py)
        z = torch.zeros_like(inv)
        gb0 = z if gb0 is None else gb0
        gb1 = z if gb1 is None else gb1
        gb2 = z if gb2 is None else gb2
        gd = z if gd is None else gd
        E = e0 + e1 + e2
        g_inv = gd * E + gb0 * w0 + gb1 * w1 + gb2 * w2
        g_ws = -g_inv * inv * inv
        gw0, gw1, gw2 = gb0 * inv + g_ws, gb1 * inv + g_ws, gb2 * inv + g_ws
        g_e = gd * inv
        ge0, ge1, ge2 = gw0 * iz0 + g_e, gw1 * iz1 + g_e, gw2 * iz2 + g_e
        g_iz = (gw0 * e0, gw1 * e1, gw2 * e2)
        g0 = ge0 * sgn * (e0 > 0)
        g1 = ge1 * sgn * (e1 > 0)
        g2 = ge2 * sgn * (e2 > 0)
        # r0 = dx1 dy2 - dy1 dx2, r1 = dx2 dy0 - dy2 dx0, r2 = dx0 dy1 - dy0 dx1
        gx0 = g2 * dy1 - g1 * dy2
        gy0 = g1 * dx2 - g2 * dx1
        gx1 = g0 * dy2 - g2 * dy0
        gy1 = g2 * dx0 - g0 * dx2
        gx2 = g1 * dy0 - g0 * dy1
        gy2 = g0 * dx1 - g1 * dx0
        return gx0, gy0, gx1, gy1, gx2, gy2, g_iz[0], g_iz[1], g_iz[2], None, None


def _sample_texture(texture, uv, fl, bary, dt, dev):
    """Bilinear texture colour at interpolated per-corner UVs (v up, row 0 = top), wrapping."""
    tex = torch.as_tensor(texture, dtype=dt, device=dev)
    uvt = torch.as_tensor(uv, dtype=dt, device=dev)
    if tex.dim() != 3 or tex.shape[-1] != 3:
        raise InputError("texture", f"expected (H, W, 3), got {tuple(tex.shape)}")
    if uvt.dim() != 3 or tuple(uvt.shape[1:]) != (3, 2):
        raise InputError("uv", f"expected (F, 3, 2), got {tuple(uvt.shape)}")
    u = uvt.reshape(-1, 6).index_select(0, fl).t()
    st = torch.stack([bary[0] * u[0] + bary[1] * u[2] + bary[2] * u[4],
                      bary[0] * u[1] + bary[1] * u[3] + bary[2] * u[5]], 1)
    st = st - torch.floor(st.detach())
    grid = torch.stack([2 * st[:, 0] - 1, 1 - 2 * st[:, 1]], -1).reshape(1, -1, 1, 2)
    s = Fn.grid_sample(tex.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return s[0, :, :, 0].T


def render(verts, faces, cam, *, color=None, uv=None, texture=None, outputs=("alpha", "rgb", "depth"),
           cfg: RenderConfig = RenderConfig(), background=0.0, lights=None) -> dict:
    """Differentiable soft render of B frames: dict of (B,H,W) alpha, (B,H,W,3) rgb, (B,H,W) depth
    (+ face_id, mask, bary).

    verts (B,V,3) world-space tensor on any device (float32 or float64); faces (F,3) long;
    cam a records.Camera or a list of B cameras of one image size (image = cam.width x cam.height).
    color: per corner (F,3,3) / (B,F,3,3), or per vertex (B,V,3) / (V,3); default white.
    uv (F,3,2) per-corner UV (v up) with texture (Ht,Wt,3) (row 0 = top): bilinear, wrapping,
    multiplied into the colour; differentiable w.r.t. the texture.  background: a value, an RGB
    (3,), a colour per frame (B,3) or (B,1,1,3), or images (H,W,3) / (B,H,W,3) (differentiable).
    lights: None = cfg.ambient + cfg.diffuse headlight, or {"ambient": a, "directional":
    [(direction the light travels, camera space (3,), intensity), ...]}; shading is two-sided
    Lambert with face normals.  outputs: any of "alpha", "rgb", "depth" (camera z, not
    alpha-weighted, 0 where nothing is within the soft radius), "face_id" (the face shaded at
    the pixel, also in the soft band outside the silhouette; -1 = none; rasterize() gives hard ids),
    "mask" (hard coverage, bool), "bary" (perspective-correct).  Gradients: alpha, rgb and depth
    w.r.t. verts (silhouette edges through alpha), rgb w.r.t. colours, texture and background.
    """
    return _render(verts, faces, cam, color, uv, texture, outputs, cfg, background, lights, soft=True)


def render_preview(verts, faces, cam, *, color=None, uv=None, texture=None, outputs=("alpha", "rgb", "depth"),
                   cfg: RenderConfig = RenderConfig(), background=0.0, lights=None, hard: bool = False) -> dict:
    """No-grad render: the same images as render() (hard=False) or aliased hard-edged ones (hard=True)."""
    with torch.no_grad():
        return _render(verts.detach(), faces, cam, color, uv, texture, outputs, cfg, background, lights,
                       soft=not hard)


def rasterize(verts, faces, cam, cfg: RenderConfig = RenderConfig()) -> Fragments:
    """Hard z-buffer (no grad): nearest face id, perspective-correct barycentrics, depth and mask per pixel."""
    with torch.no_grad():
        o = _render(verts.detach(), faces, cam, None, None, None, ("face_id", "bary", "depth", "mask"), cfg, 0.0,
                    None, soft=False)
    return Fragments(o["face_id"], o["bary"], o["depth"], o["mask"])


def surface_points(frags: Fragments, verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B,H,W,3) surface point under each pixel centre from hard fragments (0 on background); differentiable in
    verts."""
    faces = faces.to(device=verts.device, dtype=torch.long)
    B, V, _ = verts.shape
    fid = frags.face_id.clamp_min(0)
    b = torch.arange(B, device=verts.device).reshape(B, 1, 1).expand_as(fid)
    tri = verts.reshape(-1, 3)[(faces[fid] + (b * V)[..., None]).reshape(-1)].reshape(*fid.shape, 3, 3)
    p = (frags.bary.to(verts.dtype)[..., None] * tri).sum(-2)
    return torch.where(frags.mask[..., None], p, torch.zeros_like(p))
