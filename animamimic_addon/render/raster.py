"""Sparse differentiable rasteriser in plain torch (one code path for CPU and CUDA).

Method ("contour-aware SoftRas"):

* Faces are projected with the OpenCV pinhole camera.  Faces with a corner nearer than
  ``cam.near`` or beyond ``cam.far``, non-finite or zero screen area, and (by default)
  back faces are not drawn: no clipping, so no NaN/inf from points behind the camera.
* Candidate (pixel, face) pairs are enumerated only inside each face's screen bbox
  (``repeat_interleave`` over per-face counts, chunked to ``cfg.max_pairs``); nothing of
  size pixels x faces is ever allocated.  All frames of the batch go through the same launches.
* Coverage / visibility (no grad): a pixel centre is inside a face when its three
  screen barycentrics are >= 0; a hard z-buffer keeps the nearest covering face
  (``scatter_reduce(amin)`` on a packed (float32 depth bits, face) int64 key).
* Soft silhouette (differentiable): SoftRas' ``D = sigmoid(+-d^2 / sigma)`` (+ inside,
  - outside, d = distance to the triangle's edges) and ``alpha = 1 - prod(1 - D)``, but d
  is measured only to *contour* edges: edges whose neighbour face is missing, not drawn
  or facing the other way.  Interior edges of the surface therefore leave no seams
  (alpha is exactly 1 inside), and only faces with a contour edge need soft pairs (in their
  bbox grown by ``sqrt(sigma ln(1/eps))`` px); pixels covered by a face farther than that
  from its contour are "solid" (alpha 1, no pairs needed).  Occluded contours do not
  soften the surface in front because that surface's coverage is solid.
* RGB and depth (differentiable): per pixel, the z-buffer face (or, in the soft band just
  outside the silhouette, the face with the nearest contour edge) is interpolated with
  perspective-correct barycentrics (clamped to the triangle outside it): colour
  (per-corner, per-vertex or bilinear UV texture), Lambert shading with face normals under
  a headlight + ambient, composited over the background with the soft alpha, so RGB gets
  real silhouette-edge gradients.  Visibility between overlapping surfaces is hard (no
  depth softmax): occlusion boundaries inside the silhouette carry no position gradient.
* ``depth`` is the camera z of that face at the pixel (NOT alpha-weighted), 0 where no face
  is within the soft radius; multiply by ``alpha`` for an alpha-weighted depth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as Fn

from ..errors import InputError
from ..records import Camera
from .config import RenderConfig

__all__ = ["project", "render", "render_preview", "rasterize", "Fragments", "face_adjacency", "soft_radius"]

_SENT = torch.iinfo(torch.int64).max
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


def _cams(cam, B: int, dtype, device):
    """Per-frame K (B,3,3), R (B,3,3), t (B,3), near (B,), far (B,) tensors and the image size."""
    cams = list(cam) if isinstance(cam, (list, tuple)) else [cam]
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
        xy, z = _pinhole(c, K[:, None])
        return xy.reshape(*shp[:-1], 2), z.reshape(shp[:-1])
    K, R, t, _, _, _, _ = _cams(cam, 1, points.dtype, points.device)
    c = points @ R[0].T + t[0]
    return _pinhole(c, K[0])


def _pinhole(c: torch.Tensor, K: torch.Tensor):
    """Pinhole projection of camera-space points c (..., 3) with K broadcastable to (..., 3, 3)."""
    z = c[..., 2]
    zs = torch.where(z.abs() > 1e-12, z, torch.full_like(z, 1e-12))
    X, Y = c[..., 0] / zs, c[..., 1] / zs
    x = K[..., 0, 0] * X + K[..., 0, 1] * Y + K[..., 0, 2]
    y = K[..., 1, 1] * Y + K[..., 1, 2]
    return torch.stack([x, y], -1), z


_ADJ_CACHE: dict = {}


def face_adjacency(faces: torch.Tensor):
    """(F,3) face across edge k (corners k -> k+1), -1 for boundary / non-manifold edges; (F,3) bool winding flip."""
    key = (faces.data_ptr(), tuple(faces.shape), faces._version, str(faces.device))
    hit = _ADJ_CACHE.get(key)
    if hit is not None:
        return hit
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
    out = (adj.reshape(F, 3), flip.reshape(F, 3))
    if len(_ADJ_CACHE) > 16:
        _ADJ_CACHE.clear()
    _ADJ_CACHE[key] = out
    return out


def _bits(x: torch.Tensor) -> torch.Tensor:
    """Monotonic int64 key of non-negative floats (their float32 bit pattern)."""
    return x.float().clamp_min(0).contiguous().view(torch.int32).long()


def _chunks(cnt: torch.Tensor, max_pairs: int):
    """Face ranges [a, b) whose pair counts sum to about max_pairs (a single face may exceed it)."""
    n = cnt.numel()
    if n == 0:
        return []
    cum = torch.cumsum(cnt, 0)
    total = int(cum[-1].item())
    if total == 0:
        return []
    if total <= max_pairs:
        return [(0, n, total)]
    cuts = torch.searchsorted(cum, torch.arange(max_pairs, total, max_pairs, device=cnt.device), right=True)
    bounds = sorted(set([0, n] + [int(c) for c in cuts.tolist() if 0 < int(c) < n]))
    cum_l = cum.tolist()
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        s = cum_l[b - 1] - (cum_l[a - 1] if a else 0)
        if s > 0:
            out.append((a, b, s))
    return out


def _enumerate(itab: torch.Tensor, a: int, b: int, n_pairs: int, W: int):
    """Pairs of faces a..b: local face index, pixel x, pixel y (batch-stacked rows) for each (pixel, face)."""
    dev = itab.device
    cnt = itab[a:b, 1] * itab[a:b, 2]
    pf = torch.repeat_interleave(torch.arange(a, b, device=dev), cnt, output_size=n_pairs)
    t = itab[pf]  # (N, 5): excl, nx, ny, i0, row0
    off = torch.arange(n_pairs, device=dev) + itab[a, 0] - t[:, 0]
    ly = torch.div(off, t[:, 1], rounding_mode="floor")
    x = t[:, 3] + off - ly * t[:, 1]
    y = t[:, 4] + ly
    return pf, x, y


class _Setup:
    """No-grad per-face screen data for one batch."""

    def __init__(self, verts, faces, cam, cfg: RenderConfig, soft: bool):
        B, V, _ = verts.shape
        F = faces.shape[0]
        dt, dev = verts.dtype, verts.device
        K, R, t, near, far, W, H = _cams(cam, B, dt, dev)
        self.B, self.V, self.F, self.W, self.H = B, V, F, W, H
        self.K, self.near = K, near
        self.r = soft_radius(cfg) if soft else 0.0
        self.cam_pts = torch.einsum("bij,bvj->bvi", R, verts) + t[:, None]  # (B,V,3), differentiable
        zc = torch.maximum(self.cam_pts[..., 2], 0.5 * near[:, None])
        self.zc = zc
        X = self.cam_pts[..., 0] / zc
        Y = self.cam_pts[..., 1] / zc
        sx = K[:, None, 0, 0] * X + K[:, None, 0, 1] * Y + K[:, None, 0, 2]
        sy = K[:, None, 1, 1] * Y + K[:, None, 1, 2]
        self.scr = torch.stack([sx, sy], -1)  # (B,V,2) differentiable
        with torch.no_grad():
            P = self.scr.detach()[:, faces]  # (B,F,3,2)
            Zr = self.cam_pts.detach()[..., 2][:, faces]  # (B,F,3) raw z
            Zc = zc.detach()[:, faces]
            x, y = P[..., 0], P[..., 1]
            x0, x1, x2 = x.unbind(-1)
            y0, y1, y2 = y.unbind(-1)
            area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
            valid = ((Zr > near[:, None, None]).all(-1) & (Zr < far[:, None, None]).all(-1)
                     & torch.isfinite(P).all(-1).all(-1) & (area.abs() > 1e-10))
            front = area < 0  # counter-clockwise in Blender's view = clockwise with y down
            drawn = valid & front if cfg.cull_backfaces else valid
            # contour edges: neighbour missing, not drawn or facing the other way
            if soft and F > 0 and self.r > 0:
                adj, flip = face_adjacency(faces)
                nb = adj.clamp_min(0)
                nb_drawn = drawn[:, nb] & (adj >= 0)
                same = (front[:, nb] ^ flip) == front[..., None]
                contour = drawn[..., None] & ~(nb_drawn & same)
            else:
                contour = torch.zeros(B, F, 3, dtype=torch.bool, device=dev)
            has_c = contour.any(-1)
            grow = 0.0
            lim = float(max(W, H) + 2)
            xmin = (x.min(-1).values - grow).clamp(-2, lim)
            xmax = (x.max(-1).values + grow).clamp(-2, lim)
            ymin = (y.min(-1).values - grow).clamp(-2, lim)
            ymax = (y.max(-1).values + grow).clamp(-2, lim)
            i0 = torch.ceil(xmin - 0.5).long().clamp(0, W)
            i1 = torch.floor(xmax - 0.5).long().clamp(-1, W - 1)
            j0 = torch.ceil(ymin - 0.5).long().clamp(0, H)
            j1 = torch.floor(ymax - 0.5).long().clamp(-1, H - 1)
            nx = (i1 - i0 + 1).clamp_min(0) * drawn
            ny = (j1 - j0 + 1).clamp_min(0) * drawn
            # barycentric planes b_k(p) = A_k px + B_k py + C_k, and 1/z plane
            inv_a = 1.0 / torch.where(area.abs() > 1e-10, area, torch.ones_like(area))
            xs1, xs2 = x.roll(-1, -1), x.roll(-2, -1)
            ys1, ys2 = y.roll(-1, -1), y.roll(-2, -1)
            A = (ys1 - ys2) * inv_a[..., None]
            Bc = (xs2 - xs1) * inv_a[..., None]
            C = (xs1 * ys2 - xs2 * ys1) * inv_a[..., None]
            iz = 1.0 / Zc
            plane = torch.stack([(A * iz).sum(-1), (Bc * iz).sum(-1), (C * iz).sum(-1)], -1)  # (B,F,3) 1/z plane
            self.P, self.plane, self.contour, self.has_c, self.drawn = P, plane, contour, has_c, drawn
            bidx = torch.arange(B, device=dev)[:, None].expand(B, F)
            self.i0, self.j0, self.nx, self.ny, self.bidx = i0, j0, nx, ny, bidx


def _coverage(S: _Setup, cfg: RenderConfig, need_z: bool):
    """No-grad scanline pass over drawn faces: (B*H*W,) packed z-buffer key (or None) and hard coverage.

    Per (face, pixel row) the triangle's span at the row centre is intersected with its three
    edges, then only the pixel centres inside the span are enumerated (inclusive, +-1e-5 px,
    so shared edges never leave gaps).
    """
    B, F, W, H = S.B, S.F, S.W, S.H
    dev = S.P.device
    n_pix = B * H * W
    zbuf = torch.full((n_pix,), _SENT, dtype=torch.long, device=dev) if need_z else None
    covered = torch.zeros(n_pix, dtype=torch.bool, device=dev)
    with torch.no_grad():
        ny_all = (S.ny * (S.nx > 0)).reshape(-1)
        ids = (ny_all > 0).nonzero().squeeze(1)  # global bf
        if ids.numel() == 0:
            return zbuf, covered
        ny = ny_all[ids]
        nrow = int(ny.sum().item())
        pf = torch.repeat_interleave(torch.arange(ids.numel(), device=dev), ny, output_size=nrow)
        excl = torch.cumsum(ny, 0) - ny
        row = S.j0.reshape(-1)[ids][pf] + torch.arange(nrow, device=dev) - excl[pf]
        P = S.P.reshape(-1, 6)[ids][pf]  # (R, 6) float
        yc = row.to(P.dtype) + 0.5
        xl = torch.full_like(yc, float("inf"))
        xr = torch.full_like(yc, -float("inf"))
        for k in range(3):
            k1 = (k + 1) % 3
            xa, ya, xb, yb = P[:, 2 * k], P[:, 2 * k + 1], P[:, 2 * k1], P[:, 2 * k1 + 1]
            dy = yb - ya
            ok = (yc >= torch.minimum(ya, yb)) & (yc <= torch.maximum(ya, yb)) & (dy != 0)
            xi = xa + (yc - ya) * (xb - xa) / torch.where(dy != 0, dy, torch.ones_like(dy))
            xl = torch.where(ok, torch.minimum(xl, xi), xl)
            xr = torch.where(ok, torch.maximum(xr, xi), xr)
        good = xl <= xr
        lim = float(W + 2)
        c0 = torch.ceil(xl.clamp(-2, lim) - 0.5 - 1e-5).long().clamp(0, W)
        c1 = torch.floor(xr.clamp(-2, lim) - 0.5 + 1e-5).long().clamp(-1, W - 1)
        nx = ((c1 - c0 + 1).clamp_min(0)) * good
        # batch-stacked row index for the pixel id
        bf_row = ids[pf]
        brow = row + torch.div(bf_row, F, rounding_mode="floor") * H
        cnt_ex = torch.cumsum(nx, 0) - nx
        itab = torch.stack([cnt_ex, nx, torch.ones_like(nx), c0, brow], 1)
        ztab = S.plane.reshape(-1, 3)[bf_row] if need_z else None
        for a, b, n in _chunks(nx, cfg.max_pairs):
            pr, px, py = _enumerate(itab, a, b, n, W)
            pix = py * W + px
            if need_z:
                zt = ztab[pr]
                izv = zt[:, 0] * (px.to(zt.dtype) + 0.5) + zt[:, 1] * yc[pr] + zt[:, 2]
                zkey = (_bits(1.0 / izv.clamp_min(1e-30)) << 32) | bf_row[pr]
                zbuf.scatter_reduce_(0, pix, zkey, "amin")
            covered.index_fill_(0, pix, True)
    return zbuf, covered


def _seg_d2(ax, ay, bx, by, fx, fy):
    """Squared distance from points (fx, fy) to segments a-b, and the closest points."""
    ex, ey = bx - ax, by - ay
    qx, qy = fx - ax, fy - ay
    tt = ((qx * ex + qy * ey) / (ex * ex + ey * ey + 1e-20)).clamp(0, 1)
    cx, cy = ax + tt * ex, ay + tt * ey
    dx, dy = fx - cx, fy - cy
    return dx * dx + dy * dy, cx, cy


def _silhouette_edges(S: _Setup, covered: torch.Tensor, cfg: RenderConfig):
    """No-grad: per pixel the nearest visible silhouette edge within the soft radius ((B*H*W,) edge id or -1), edge list."""
    B, F, W, H = S.B, S.F, S.W, S.H
    dev = S.P.device
    n_pix = B * H * W
    r = S.r
    ebuf = torch.full((n_pix,), _SENT, dtype=torch.long, device=dev)
    with torch.no_grad():
        e_bf, e_k = S.contour.reshape(-1, 3).nonzero(as_tuple=True)
        if e_bf.numel() == 0 or r <= 0:
            return torch.full((n_pix,), -1, dtype=torch.long, device=dev), e_bf, e_k
        P = S.P.reshape(-1, 3, 2)
        A = P[e_bf, e_k]
        Bp = P[e_bf, (e_k + 1) % 3]
        Cp = P[e_bf, (e_k + 2) % 3]
        ex, ey = Bp[:, 0] - A[:, 0], Bp[:, 1] - A[:, 1]
        ln = torch.sqrt(ex * ex + ey * ey).clamp_min(1e-12)
        nxo, nyo = ey / ln, -ex / ln
        flip = (nxo * (Cp[:, 0] - A[:, 0]) + nyo * (Cp[:, 1] - A[:, 1])) > 0  # make the normal point away from the face
        nxo = torch.where(flip, -nxo, nxo)
        nyo = torch.where(flip, -nyo, nyo)
        lim = float(max(W, H) + 2)
        xmin = (torch.minimum(A[:, 0], Bp[:, 0]) - r).clamp(-2, lim)
        xmax = (torch.maximum(A[:, 0], Bp[:, 0]) + r).clamp(-2, lim)
        ymin = (torch.minimum(A[:, 1], Bp[:, 1]) - r).clamp(-2, lim)
        ymax = (torch.maximum(A[:, 1], Bp[:, 1]) + r).clamp(-2, lim)
        i0 = torch.ceil(xmin - 0.5).long().clamp(0, W)
        i1 = torch.floor(xmax - 0.5).long().clamp(-1, W - 1)
        j0 = torch.ceil(ymin - 0.5).long().clamp(0, H)
        j1 = torch.floor(ymax - 0.5).long().clamp(-1, H - 1)
        nx = (i1 - i0 + 1).clamp_min(0)
        ny = (j1 - j0 + 1).clamp_min(0)
        cnt = nx * ny
        excl = torch.cumsum(cnt, 0) - cnt
        row0 = j0 + torch.div(e_bf, F, rounding_mode="floor") * H
        itab = torch.stack([excl, nx, ny, i0, row0], 1)
        etab = torch.stack([A[:, 0], A[:, 1], Bp[:, 0], Bp[:, 1], nxo, nyo], 1)
        ro = max(r, 1.0) + 0.5  # probe distance outside the edge
        r2 = r * r
        for a, b, n in _chunks(cnt, cfg.max_pairs):
            pe, px, py = _enumerate(itab, a, b, n, W)
            fx = px.to(etab.dtype) + 0.5
            row = py % H
            fy = row.to(etab.dtype) + 0.5
            et = etab[pe]
            d2, qx, qy = _seg_d2(et[:, 0], et[:, 1], et[:, 2], et[:, 3], fx, fy)
            pix = py * W + px
            near = d2 < r2
            # covered pixels: the edge is a visible silhouette only if the probe point outside it is background
            ox = torch.floor(qx + et[:, 4] * ro).long()
            oy = torch.floor(qy + et[:, 5] * ro).long()
            inimg = (ox >= 0) & (ox < W) & (oy >= 0) & (oy < H)
            opix = (py - row + oy.clamp(0, H - 1)) * W + ox.clamp(0, W - 1)
            out_bg = ~inimg | ~covered[opix]
            keep = (near & (~covered[pix] | out_bg)).nonzero().squeeze(1)
            key = (_bits(d2[keep]) << 32) | (pe[keep] + 0)
            ebuf.scatter_reduce_(0, pix[keep], key, "amin")
    win = torch.where(ebuf != _SENT, ebuf & _LOW32, torch.full_like(ebuf, -1))
    return win, e_bf, e_k


def _soft_alpha(S: _Setup, faces, covered, win, e_bf, e_k, cfg: RenderConfig):
    """Differentiable alpha (B*H*W,): sigmoid(+-d^2/sigma) to the nearest visible silhouette edge, else hard coverage."""
    dt = S.scr.dtype
    alpha = covered.to(dt)
    pix = (win >= 0).nonzero().squeeze(1)
    if pix.numel() == 0:
        return alpha
    e = win[pix]
    bf, k = e_bf[e], e_k[e]
    b = torch.div(bf, S.F, rounding_mode="floor")
    fv = faces[bf - b * S.F]
    va = fv.gather(1, k[:, None]).squeeze(1) + b * S.V
    vb = fv.gather(1, ((k + 1) % 3)[:, None]).squeeze(1) + b * S.V
    scr = S.scr.reshape(-1, 2)
    pa, pb = scr[va], scr[vb]
    fx = (pix % S.W).to(dt) + 0.5
    fy = (torch.div(pix, S.W, rounding_mode="floor") % S.H).to(dt) + 0.5
    d2, _, _ = _seg_d2(pa[:, 0], pa[:, 1], pb[:, 0], pb[:, 1], fx, fy)
    s = torch.where(covered[pix], d2, -d2) / cfg.sigma
    return alpha.index_copy(0, pix, torch.sigmoid(s))


def _edge_faces(win, e_bf):
    """(B*H*W,) global face (bf) of each pixel's winning silhouette edge, -1 where none."""
    out = torch.full_like(win, -1)
    m = win >= 0
    out[m] = e_bf[win[m]]
    return out


def _colour_table(color, B, V, F, faces, dt, dev):
    """Normalise a colour argument to ('corner', (F,3,3)) / ('bcorner', (B*F,3,3)) / ('vertex', (B*V,3))."""
    if color is None:
        return None
    c = torch.as_tensor(color, dtype=dt, device=dev)
    if c.dim() == 3 and tuple(c.shape) == (F, 3, 3):
        return ("corner", c)
    if c.dim() == 4 and tuple(c.shape) == (B, F, 3, 3):
        return ("bcorner", c.reshape(B * F, 3, 3))
    if c.dim() == 3 and tuple(c.shape) == (B, V, 3):
        return ("vertex", c.reshape(B * V, 3))
    if c.dim() == 2 and tuple(c.shape) == (V, 3):
        return ("vertex", c.expand(B, V, 3).reshape(B * V, 3))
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
    if not torch.is_tensor(verts) or verts.dim() != 3 or verts.shape[-1] != 3:
        raise InputError("verts", f"expected a (B, V, 3) tensor, got {getattr(verts, 'shape', type(verts))}")
    if not torch.is_tensor(faces) or faces.dim() != 2 or (faces.numel() and faces.shape[1] != 3):
        raise InputError("faces", f"expected an (F, 3) tensor, got {getattr(faces, 'shape', type(faces))}")
    faces = faces.reshape(-1, 3).to(device=verts.device, dtype=torch.long)
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= verts.shape[1]):
        raise InputError("faces", f"vertex index out of range 0..{verts.shape[1] - 1}")
    if verts.numel() and not bool(torch.isfinite(verts).all()):
        raise InputError("verts", "contains NaN or inf")
    return faces


def _background(background, B, H, W, dt, dev):
    bg = torch.as_tensor(background, dtype=dt, device=dev)
    if bg.dim() == 0:
        return bg.expand(B, H, W, 3)
    if bg.dim() == 1:
        return bg.reshape(1, 1, 1, -1).expand(B, H, W, 3)
    if bg.dim() == 3:
        return bg.expand(B, H, W, 3)
    return bg.expand(B, H, W, 3)


def _render(verts, faces, cam, color, uv, texture, outputs, cfg, background, lights, soft: bool):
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
    S = _Setup(verts, faces, cam, cfg, soft)
    W, H = S.W, S.H
    need_sel = any(o in outputs for o in ("rgb", "depth", "face_id", "bary"))
    zbuf, covered = _coverage(S, cfg, need_sel)
    keep_graph = verts.sum() * 0.0 if verts.requires_grad else None  # keeps backward valid on empty images
    out = {}
    n_pix = B * H * W
    if soft:
        win, e_bf, e_k = _silhouette_edges(S, covered, cfg)
        alpha = _soft_alpha(S, faces, covered, win, e_bf, e_k, cfg)
    else:
        win = None
        alpha = covered.to(dt)
    if keep_graph is not None:
        alpha = alpha + keep_graph
    if "mask" in outputs:
        out["mask"] = covered.reshape(B, H, W)
    if "alpha" in outputs:
        out["alpha"] = alpha.reshape(B, H, W)
    if not need_sel:
        return out
    sel = torch.where(covered, zbuf & _LOW32, torch.full_like(zbuf, -1))
    if win is not None:
        sel = torch.where(covered, sel, _edge_faces(win, e_bf))
    pa = (sel >= 0).nonzero().squeeze(1)
    bf = sel[pa]
    b = torch.div(bf, F, rounding_mode="floor") if F else bf
    fl = bf - b * F
    if "face_id" in outputs:
        fid = torch.full((n_pix,), -1, dtype=torch.long, device=dev)
        fid[pa] = fl
        out["face_id"] = fid.reshape(B, H, W)
    vid = faces[fl] + b[:, None] * V  # (A,3)
    cor = S.scr.reshape(-1, 2)[vid]  # (A,3,2)
    zc = S.zc.reshape(-1)[vid]  # (A,3)
    px = (pa % W).to(dt) + 0.5
    py = (torch.div(pa, W, rounding_mode="floor") % H).to(dt) + 0.5
    bary, depth = _persp_bary(cor, zc, px, py)
    if "bary" in outputs:
        bimg = torch.zeros(n_pix, 3, dtype=dt, device=dev).index_copy(0, pa, bary)
        out["bary"] = bimg.reshape(B, H, W, 3)
    if "depth" in outputs:
        dimg = torch.zeros(n_pix, dtype=dt, device=dev).index_copy(0, pa, depth)
        if keep_graph is not None:
            dimg = dimg + keep_graph
        out["depth"] = dimg.reshape(B, H, W)
    if "rgb" in outputs:
        albedo = torch.ones(pa.numel(), 3, dtype=dt, device=dev)
        ct = _colour_table(color, B, V, F, faces, dt, dev)
        if ct is not None:
            kind, tab = ct
            cc = tab[fl] if kind == "corner" else tab[bf] if kind == "bcorner" else tab[vid]
            albedo = (bary[..., None] * cc).sum(1)
        if texture is not None:
            if uv is None:
                raise InputError("uv", "a texture needs per-corner uv (F,3,2)")
            albedo = albedo * _sample_texture(texture, uv, fl, bary, dt, dev)
        pc = S.cam_pts.reshape(-1, 3)[vid]  # (A,3,3)
        n = torch.cross(pc[:, 1] - pc[:, 0], pc[:, 2] - pc[:, 0], dim=-1)
        n = n / torch.sqrt((n * n).sum(-1, keepdim=True) + 1e-30)
        amb, dirs = _lights(lights, cfg, dt, dev)
        shade = torch.full((pa.numel(),), amb, dtype=dt, device=dev)
        for d, inten in dirs:
            shade = shade + inten * (n @ d).abs()
        fg = torch.zeros(n_pix, 3, dtype=dt, device=dev).index_copy(0, pa, albedo * shade[:, None])
        bg = _background(background, B, H, W, dt, dev).reshape(n_pix, 3)
        a = alpha[:, None]
        out["rgb"] = (a * fg + (1 - a) * bg).reshape(B, H, W, 3)
    return out


def _persp_bary(cor, zc, px, py):
    """Perspective-correct barycentrics (A,3) (screen ones clamped to the triangle) and depth (A,) of pixel centres."""
    x, y = cor[..., 0], cor[..., 1]
    x1, x2 = x.roll(-1, -1), x.roll(-2, -1)
    y1, y2 = y.roll(-1, -1), y.roll(-2, -1)
    e = (x1 - px[:, None]) * (y2 - py[:, None]) - (y1 - py[:, None]) * (x2 - px[:, None])
    area = e.sum(-1, keepdim=True)
    area = torch.where(area.abs() > 1e-12, area, torch.full_like(area, 1e-12))
    bs = (e / area).clamp_min(0)
    bs = bs / bs.sum(-1, keepdim=True).clamp_min(1e-12)
    w = bs / zc
    s = w.sum(-1, keepdim=True)
    return w / s, 1.0 / s.squeeze(-1)


def _sample_texture(texture, uv, fl, bary, dt, dev):
    """Bilinear texture colour at interpolated per-corner UVs (v up, row 0 = top), wrapping."""
    tex = torch.as_tensor(texture, dtype=dt, device=dev)
    uvt = torch.as_tensor(uv, dtype=dt, device=dev)
    if tex.dim() != 3 or tex.shape[-1] != 3:
        raise InputError("texture", f"expected (H, W, 3), got {tuple(tex.shape)}")
    if uvt.dim() != 3 or uvt.shape[1:] != (3, 2):
        raise InputError("uv", f"expected (F, 3, 2), got {tuple(uvt.shape)}")
    st = (bary[..., None] * uvt[fl]).sum(1)
    st = st - torch.floor(st.detach())
    grid = torch.stack([2 * st[:, 0] - 1, 1 - 2 * st[:, 1]], -1).reshape(1, -1, 1, 2)
    s = Fn.grid_sample(tex.permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return s[0, :, :, 0].T


def render(verts, faces, cam, *, color=None, uv=None, texture=None, outputs=("alpha", "rgb", "depth"),
           cfg: RenderConfig = RenderConfig(), background=0.0, lights=None) -> dict:
    """Differentiable soft render of B frames: dict of (B,H,W) alpha, (B,H,W,3) rgb, (B,H,W) depth (+ face_id, mask, bary)."""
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
