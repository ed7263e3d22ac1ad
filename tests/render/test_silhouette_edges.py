"""Soft silhouette against a dense reference written here: every pixel centre x every contour edge.

The reference finds the contour edges itself (welded positions, an edge -> faces dict, the
drawn / facing rule of render/raster.py's docstring), measures every (pixel, edge) distance
and both probe points with plain bilinear sampling, and picks per pixel the edge with the
largest effect (float32 effect, ties to the larger face-edge id (b F + f) 3 + k, as the
renderer's packed key does).  Alpha and its vertex gradient must match the renderer's.
"""
import numpy as np
import pytest
import torch
import trimesh

from animamimic_addon.camera import frame_object
from animamimic_addon.render import RenderConfig, project, rasterize, render, soft_radius


def _blob(sub=2, seed=0):
    """A bumpy closed mesh (not convex): inner contours and self-occlusion happen."""
    m = trimesh.creation.icosphere(sub)
    v = torch.tensor(m.vertices, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    v = v * (1 + 0.3 * torch.sin(3 * v[:, :1]) * torch.cos(2 * v[:, 2:3])) + 0.03 * torch.randn(
        v.shape, generator=g, dtype=torch.float64)
    return v, torch.tensor(m.faces, dtype=torch.long)


def _two_blobs():
    """A small blob in front of a big one: its contours lie over the big one's surface near its silhouette, where
    the probes see part background, so the largest effect and the nearest edge differ."""
    v, f = _blob(2)
    vs, fs = _blob(1, seed=2)
    return torch.cat([v, vs * 0.35 + torch.tensor([0.0, -1.2, 0.9], dtype=v.dtype)]), torch.cat([f, fs + v.shape[0]])


def _frames(v):
    """Two poses: the mesh and a turned, shifted copy."""
    c, s = np.cos(0.4), np.sin(0.4)
    R = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=v.dtype)
    return torch.stack([v, v @ R.T + torch.tensor([0.15, 0.0, -0.1], dtype=v.dtype)])


def _contour_edges(verts, faces, cam, cull: bool):
    """(b, f, k) of every contour edge (corner k -> k + 1), from a dict of welded edges."""
    v0 = verts[0].numpy()
    ext = float((v0.max(0) - v0.min(0)).max())
    _, weld = np.unique(np.round((v0 - v0.min(0)) / (ext * 1e-6)).astype(np.int64), axis=0, return_inverse=True)
    wf = weld.reshape(-1)[faces.numpy()]
    users = {}
    for f, tri in enumerate(wf):
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            users.setdefault((min(a, b), max(a, b)), []).append((f, k, a))
    out = []
    for b in range(verts.shape[0]):
        xy, z = project(verts[b], cam)
        P = xy[faces].numpy()
        Z = z[faces].numpy()
        area = ((P[:, 1, 0] - P[:, 0, 0]) * (P[:, 2, 1] - P[:, 0, 1])
                - (P[:, 1, 1] - P[:, 0, 1]) * (P[:, 2, 0] - P[:, 0, 0]))
        front = area < 0
        valid = (Z > max(cam.near, 1e-9)).all(1) & (Z < cam.far).all(1) & (np.abs(area) > 1e-10)
        drawn = valid & front if cull else valid
        for f, tri in enumerate(wf):
            if not drawn[f]:
                continue
            for k in range(3):
                a, c = int(tri[k]), int(tri[(k + 1) % 3])
                others = [u for u in users[(min(a, c), max(a, c))] if u[0] != f or u[1] != k]
                smooth = False
                if a != c and len(others) == 1:
                    g, _, ga = others[0]
                    same_dir = ga == a  # the neighbour runs the edge the same way: its winding is flipped
                    smooth = bool(drawn[g]) and (bool(front[g]) ^ same_dir) == bool(front[f])
                if not smooth:
                    out.append((b, f, k))
    return out


def _closest(A, Bv, px, py):
    """Squared distance from points (px, py) to segments A-Bv (coordinates in the last axis of A, Bv), closest
    points."""
    ex, ey = Bv[..., 0] - A[..., 0], Bv[..., 1] - A[..., 1]
    t = (((px - A[..., 0]) * ex + (py - A[..., 1]) * ey) / (ex * ex + ey * ey)).clamp(0, 1)
    qx, qy = A[..., 0] + t * ex, A[..., 1] + t * ey
    return (px - qx) ** 2 + (py - qy) ** 2, qx, qy


def _bilinear_bg(bg, sx, sy):
    """Bilinear background fraction at pixel coordinates (sx, sy); 1 outside the image."""
    H, W = bg.shape
    x, y = sx - 0.5, sy - 0.5
    x0, y0 = torch.floor(x), torch.floor(y)
    tx, ty = x - x0, y - y0
    total = torch.zeros_like(sx)
    for dx, dy, wgt in ((0, 0, (1 - tx) * (1 - ty)), (1, 0, tx * (1 - ty)), (0, 1, (1 - tx) * ty), (1, 1, tx * ty)):
        cx, cy = x0.long() + dx, y0.long() + dy
        inside = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
        val = torch.where(inside, bg[cy.clamp(0, H - 1), cx.clamp(0, W - 1)], torch.ones_like(sx))
        total = total + wgt * val
    return total


def _reference_alpha(verts, faces, cam, cfg):
    """(B, H, W) soft alpha, differentiable in verts, and (B, H, W) winning face-edge id (-1 = none) with its
    margin over the runner-up's float32 effect."""
    B, F = verts.shape[0], faces.shape[0]
    H, W = cam.height, cam.width
    r = soft_radius(cfg)
    mask = rasterize(verts.detach(), faces, cam, cfg).mask
    edges = _contour_edges(verts.detach(), faces, cam, cfg.cull_backfaces)
    ys, xs = torch.meshgrid(torch.arange(H, dtype=verts.dtype) + 0.5, torch.arange(W, dtype=verts.dtype) + 0.5,
                            indexing="ij")
    alphas, wins, margins = [], [], []
    for b in range(B):
        xy, _ = project(verts[b], cam)
        eb = [(f, k) for bb, f, k in edges if bb == b]
        ids = torch.tensor([(b * F + f) * 3 + k for f, k in eb], dtype=torch.long)
        fi = torch.tensor([f for f, _ in eb], dtype=torch.long)
        ki = torch.tensor([k for _, k in eb], dtype=torch.long)
        A, Bv, C = xy[faces[fi, ki]], xy[faces[fi, (ki + 1) % 3]], xy[faces[fi, (ki + 2) % 3]]
        px, py = xs.reshape(-1, 1), ys.reshape(-1, 1)  # (pixels, 1) against (1, edges)
        with torch.no_grad():
            d2, qx, qy = _closest(A.detach(), Bv.detach(), px, py)
            e = Bv.detach() - A.detach()
            n = torch.stack([e[:, 1], -e[:, 0]], 1) / e.norm(dim=1, keepdim=True)
            n = torch.where(((n * (C.detach() - A.detach())).sum(1) > 0)[:, None], -n, n)  # away from the face
            bg = (~mask[b]).to(verts.dtype)
            cov = mask[b].reshape(-1, 1)
            w = sum(_bilinear_bg(bg, qx + n[:, 0] * (r + o), qy + n[:, 1] * (r + o)) for o in (0.75, 1.75)) / 2
            w = torch.where(cov, w, torch.ones_like(w))
            amount = w * (1 - torch.sigmoid(d2 / cfg.sigma))  # w = 1 on background pixels
            a32 = torch.where((d2 < r * r) & (w > 0), amount.float().double(), torch.full_like(amount, -1.0))
            best = a32.max(1).values
            tie = a32 == best[:, None]
            pick = torch.where(tie, ids.expand_as(a32), torch.full_like(a32, -1, dtype=torch.long)).max(1).values
            col = (ids[None] == pick[:, None]).double().argmax(1)
            runner = torch.where(ids[None] == pick[:, None], torch.full_like(a32, -1.0), a32).max(1).values
            has = best >= 0
            wsel = w.gather(1, col[:, None])[:, 0]
        d2w, _, _ = _closest(A[col], Bv[col], px[:, 0], py[:, 0])  # differentiable, each pixel's winner
        c = mask[b].reshape(-1)
        soft = torch.where(c, 1 - wsel * (1 - torch.sigmoid(d2w / cfg.sigma)), torch.sigmoid(-d2w / cfg.sigma))
        alphas.append(torch.where(has, soft, c.to(verts.dtype)).reshape(H, W))
        wins.append(torch.where(has, pick, -1).reshape(H, W))
        margins.append(torch.where(has, best - runner, torch.inf).reshape(H, W))
    return torch.stack(alphas), torch.stack(wins), torch.stack(margins)


@pytest.mark.parametrize("two, cull, margin, size", [(False, True, 1.15, (40, 34)), (False, False, 1.15, (36, 36)),
                                                     (False, True, 0.7, (38, 30)),  # 0.7: the mesh runs off the image
                                                     (True, True, 1.15, (40, 34))])
def test_soft_alpha_and_gradient_match_a_dense_reference(two, cull, margin, size):
    v, f = _two_blobs() if two else _blob(2)
    cam = frame_object(v.numpy(), size[0], size[1], azimuth_deg=25.0, elevation_deg=15.0, margin=margin)
    cfg = RenderConfig(cull_backfaces=cull)
    verts = _frames(v)
    vr = verts.clone().requires_grad_(True)
    ref, win, gap = _reference_alpha(vr, f, cam, cfg)
    assert (win >= 0).sum() > 0.1 * win.numel() and (ref > 0).any() and (ref < 1).any()
    vi = verts.clone().requires_grad_(True)
    out = render(vi, f, cam, outputs=("alpha", "face_id"), cfg=cfg)
    alpha = out["alpha"]
    # exact ties (the same segment as the contour of a front and a back face) go to the larger id in both; a
    # near-tie (effects within float32 rounding) may go either way
    clear = (gap == 0) | (gap > 1e-6)
    assert clear.float().mean() > 0.98
    assert torch.allclose(alpha[clear], ref[clear], atol=1e-10, rtol=0)
    assert (alpha - ref).abs().max() < 1e-6
    # the soft band outside the silhouette shades the face of the winning edge
    band = (win >= 0) & ~rasterize(verts, f, cam, cfg).mask
    assert torch.equal(out["face_id"][band], torch.div(win[band], 3, rounding_mode="floor") % f.shape[0])
    wts = torch.rand(alpha.shape, generator=torch.Generator().manual_seed(3), dtype=alpha.dtype) * clear
    (alpha * wts).sum().backward()
    (ref * wts).sum().backward()
    assert vi.grad.abs().max() > 1e-3
    assert torch.allclose(vi.grad, vr.grad, atol=1e-8 * float(vr.grad.abs().max()), rtol=0)


def test_chunked_edges_give_the_same_images():
    """Edge pairs split over many chunks (small max_pairs) give bit-identical alpha and gradients."""
    v, f = _blob(2, seed=1)
    cam = frame_object(v.numpy(), 48, 40, azimuth_deg=-30.0)
    verts = _frames(v)
    res = []
    for mp in (RenderConfig().max_pairs, 1024):
        vv = verts.clone().requires_grad_(True)
        a = render(vv, f, cam, outputs=("alpha",), cfg=RenderConfig(max_pairs=mp))["alpha"]
        (a * a).sum().backward()
        res.append((a.detach(), vv.grad))
    assert torch.equal(res[0][0], res[1][0]) and torch.equal(res[0][1], res[1][1])
