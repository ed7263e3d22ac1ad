"""Renderer: cameras, hard fragments, soft images, finite-difference gradients, bad input."""
import math

import numpy as np
import pytest
import torch
import trimesh

from animamimic_addon.camera import Camera, frame_object, intrinsics, look_at
from animamimic_addon.errors import InputError
from animamimic_addon.render import RenderConfig, project, rasterize, render, render_preview, soft_radius


def _sphere(sub=2, dtype=torch.float64):
    m = trimesh.creation.icosphere(sub)
    return torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces, dtype=torch.long), m


def _blob(sub=2, seed=0, dtype=torch.float64):
    """A bumpy closed mesh (not convex), so self-occlusion and inner contours happen."""
    v, f, m = _sphere(sub, dtype)
    g = torch.Generator().manual_seed(seed)
    v = v * (1 + 0.25 * torch.sin(3 * v[:, :1]) * torch.cos(2 * v[:, 2:3])) + 0.02 * torch.randn(v.shape, generator=g,
                                                                                                  dtype=dtype)
    return v, f


# ---------------------------------------------------------------- cameras

def test_look_at_convention():
    M = look_at((0, -5, 0), (0, 0, 0))
    R = M[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(R[2], [0, 1, 0])  # z forward = +Y
    assert np.allclose(R[0], [1, 0, 0])  # x right = +X
    assert np.allclose(R[1], [0, 0, -1])  # y down = -Z
    assert np.allclose((M @ [0, -5, 0, 1])[:3], 0)
    # looking straight down does not break
    M2 = look_at((0, 0, 5), (0, 0, 0))
    assert np.isfinite(M2).all() and np.allclose(M2[:3, :3] @ M2[:3, :3].T, np.eye(3))


def test_intrinsics_fov():
    K = intrinsics(200, 100, 90.0)
    assert K[0, 0] == pytest.approx(100.0) and K[0, 2] == 100.0 and K[1, 2] == 50.0
    Kv = intrinsics(200, 100, 90.0, "vertical")
    assert Kv[1, 1] == pytest.approx(50.0)
    with pytest.raises(InputError):
        intrinsics(10, 10, 0.0)


def test_frame_object_keeps_object_in_view():
    _, _, m = _sphere(2)
    v = m.vertices * np.array([0.5, 0.3, 1.8]) + np.array([3.0, -2.0, 1.0])
    for az, el, (W, H) in [(0, 10, (160, 120)), (90, 30, (64, 128)), (-45, -20, (100, 100))]:
        cam = frame_object(v, W, H, azimuth_deg=az, elevation_deg=el, margin=1.15)
        uv, z = cam.project(v)
        assert (z > cam.near).all() and (z < cam.far).all()
        half = np.array([W, H]) / 2
        rel = np.abs(uv - half) / half
        assert rel.max() <= 1 / 1.15 + 1e-6  # inside the margin
        assert rel.max() > 0.8  # and actually tight
    cam = frame_object(v, 64, 64)  # default view: from -Y looking at +Y
    R = cam.world_to_cam[:3, :3]
    assert R[2, 1] > 0.9 and cam.position[1] < v[:, 1].min()


def test_orbit_about_vertical_axis():
    _, _, m = _sphere(1)
    cam = frame_object(m.vertices, 64, 64, elevation_deg=0.0)
    c = np.zeros(3)
    for deg in (45.0, -45.0, 90.0):
        cam2 = cam.orbit(deg, c)
        p0, p1 = cam.position, cam2.position
        assert np.linalg.norm(p1 - c) == pytest.approx(np.linalg.norm(p0 - c))
        assert p1[2] == pytest.approx(p0[2])
        ang = math.degrees(math.atan2(p1[1], p1[0]) - math.atan2(p0[1], p0[0]))
        assert (ang - deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-9)
        uv, _ = cam2.project(c[None])  # still looks at the centre
        assert np.allclose(uv[0], [32, 32], atol=1e-9)
    # orbit by azimuth == frame_object at that azimuth (same orientation and view axis; distance is refit)
    a = cam.orbit(30.0, 0.5 * (m.vertices.min(0) + m.vertices.max(0)))
    b = frame_object(m.vertices, 64, 64, azimuth_deg=30.0, elevation_deg=0.0)
    assert np.allclose(a.world_to_cam[:3, :3], b.world_to_cam[:3, :3], atol=1e-9)
    assert abs(a.world_to_cam[0, 3]) < 1e-9 and abs(b.world_to_cam[0, 3]) < 1e-9


def test_project_matches_numpy_and_batched():
    _, _, m = _sphere(1)
    cam = frame_object(m.vertices, 80, 60, azimuth_deg=20)
    pts = np.random.default_rng(0).normal(size=(50, 3))
    uv, z = cam.project(pts)
    xy, d = project(torch.tensor(pts), cam)
    assert np.allclose(xy.numpy(), uv) and np.allclose(d.numpy(), z)
    cams = [cam, cam.orbit(45, (0, 0, 0))]
    xyb, _ = project(torch.tensor(pts)[None].repeat(2, 1, 1), cams)
    assert np.allclose(xyb[1].numpy(), cams[1].project(pts)[0])
    # the camera's own projection: torch in (differentiable) equals numpy in
    tp = torch.tensor(pts, requires_grad=True)
    xt, zt = cam.project(tp)
    assert np.allclose(xt.detach().numpy(), uv) and np.allclose(zt.detach().numpy(), z)
    xt.sum().backward()
    assert torch.isfinite(tp.grad).all() and tp.grad.abs().sum() > 0


def test_camera_scaled_and_at_most_keep_the_view():
    _, _, m = _sphere(1)
    cam = frame_object(m.vertices, 80, 60, azimuth_deg=20)
    pts = np.random.default_rng(1).normal(size=(30, 3))
    uv = cam.project(pts)[0]
    small = cam.scaled(40)  # longest side 40: 40 x 30, every pixel coordinate halved
    assert (small.width, small.height) == (40, 30)
    assert np.allclose(small.project(pts)[0], uv / 2) and np.allclose(small.world_to_cam, cam.world_to_cam)
    big = cam.scaled((160, 90))  # an explicit size scales x and y on their own
    assert np.allclose(big.project(pts)[0], uv * [2.0, 1.5])
    assert cam.at_most(100) is cam and cam.at_most(0) is cam
    assert (cam.at_most(40).width, cam.at_most(40).height) == (40, 30)
    assert cam.scaled(4).width == 8  # never below 8 px


# ---------------------------------------------------------------- hard fragments

def test_rasterize_bary_reprojects_to_pixel_centre():
    v, f = _blob(2)
    cam = frame_object(v.numpy(), 48, 40, azimuth_deg=30)
    fr = rasterize(v[None], f, cam)
    assert fr.mask.any() and (fr.face_id[fr.mask] >= 0).all() and (fr.face_id[~fr.mask] == -1).all()
    b, yy, xx = torch.nonzero(fr.mask, as_tuple=True)
    fid = fr.face_id[b, yy, xx]
    bary = fr.bary[b, yy, xx]
    assert torch.allclose(bary.sum(-1), torch.ones_like(bary[:, 0]))
    assert (bary > -1e-6).all()
    pts = (bary[:, :, None] * v[f[fid]]).sum(1)
    xy, z = project(pts, cam)
    err = (xy - torch.stack([xx + 0.5, yy + 0.5], -1).to(xy.dtype)).abs().max()
    assert float(err) < 1e-3
    assert torch.allclose(z, fr.depth[b, yy, xx], rtol=1e-6)
    # the visible point is the nearest hit of the pixel ray (Moller-Trumbore against every face)
    origin = np.linalg.inv(cam.world_to_cam)[:3, 3]
    sel = np.random.default_rng(0).choice(len(fid), 60, replace=False)
    P = pts.numpy()[sel]
    dirs = (P - origin) / np.linalg.norm(P - origin, axis=1, keepdims=True)
    tri = v.numpy()[f.numpy()]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    for k in range(len(sel)):
        pv = np.cross(dirs[k], e2)
        det = (e1 * pv).sum(1)
        ok = np.abs(det) > 1e-12
        inv = 1.0 / np.where(ok, det, 1.0)
        tv = origin - tri[:, 0]
        uu = (tv * pv).sum(1) * inv
        qv = np.cross(tv, e1)
        vv = (dirs[k] * qv).sum(1) * inv
        tt = (e2 * qv).sum(1) * inv
        hit = ok & (uu >= -1e-9) & (vv >= -1e-9) & (uu + vv <= 1 + 1e-9) & (tt > 0)
        assert hit.any()
        assert np.linalg.norm(P[k] - origin) <= tt[hit].min() + 1e-6


def test_hard_and_soft_agree():
    v, f = _blob(3)
    cam = frame_object(v.numpy(), 96, 80)
    o = render(v[None], f, cam, outputs=("alpha", "rgb", "depth", "mask"))
    h = render_preview(v[None], f, cam, hard=True)
    s = render_preview(v[None], f, cam)
    mask = o["mask"][0]
    a = o["alpha"][0]
    inter = ((a > 0.5) & mask).sum()
    union = ((a > 0.5) | mask).sum()
    assert float(inter / union) > 0.99
    m = mask.double()
    border = (m - torch.nn.functional.max_pool2d(-m[None, None], 3, 1, 1)[0, 0].neg()).sum()  # inner boundary pixels
    assert float((a - m).abs().sum()) < 1.0 * float(border)  # the soft edge integrates to under a pixel of width
    # the soft edge lies only within the soft radius of the silhouette, and there are no interior seams
    edge = (m - torch.nn.functional.max_pool2d(-m[None, None], 3, 1, 1)[0, 0].neg()) > 0
    r = soft_radius(RenderConfig())
    k = 2 * math.ceil(2 * r + 1.75) + 3  # an edge within r whose background probe (<= r + 1.75 px out) is empty
    band = torch.nn.functional.max_pool2d(edge.double()[None, None], k, 1, k // 2)[0, 0] > 0
    soft = (a > 1e-9) & (a < 1 - 1e-9)
    assert soft.any() and not (soft & ~band).any()
    assert (a[mask & ~band] == 1).all()
    # preview (no grad) gives the same soft images as render
    for k in ("alpha", "rgb", "depth"):
        assert torch.allclose(s[k], o[k].detach(), atol=1e-12)
    # hard preview: identical inside the mask (no soft edge there), background outside
    inner = mask & (a > 1 - 1e-6)
    assert torch.allclose(h["rgb"][0][inner], o["rgb"][0][inner].detach(), atol=1e-9)
    assert torch.allclose(h["depth"][0][mask], o["depth"][0][mask].detach())
    assert (h["alpha"][0] == mask.double()).all()


def test_batch_equals_single_frames_and_camera_list():
    v, f = _blob(2)
    cam = frame_object(v.numpy(), 40, 40)
    vb = torch.stack([v, v + torch.tensor([0.1, 0, 0.05], dtype=v.dtype), v * 0.9])
    ob = render(vb, f, cam)
    for i in range(3):
        oi = render(vb[i:i + 1], f, cam)
        for k in ob:
            assert torch.allclose(ob[k][i], oi[k][0], atol=1e-10), k
    cams = [cam, cam.orbit(45, (0, 0, 0)), cam.orbit(-45, (0, 0, 0))]
    oc = render(v[None].repeat(3, 1, 1), f, cams)
    o1 = render(v[None], f, cams[1])
    assert torch.allclose(oc["rgb"][1], o1["rgb"][0], atol=1e-10)


def test_colours_and_texture():
    v, f = _blob(2)
    F = f.shape[0]
    cam = frame_object(v.numpy(), 40, 40)
    red = torch.zeros(F, 3, 3, dtype=v.dtype)
    red[..., 0] = 1
    o = render(v[None], f, cam, color=red, background=(0.0, 0.0, 1.0))
    m = rasterize(v[None], f, cam).mask[0]
    rgb = o["rgb"][0]
    solid = m & (o["alpha"][0] > 1 - 1e-9)
    assert (rgb[m][:, 1] == 0).all() and (rgb[solid][:, 0] >= RenderConfig().ambient - 1e-9).all()
    assert torch.allclose(rgb[~m & (o["alpha"][0] < 1e-9)], torch.tensor([0.0, 0.0, 1.0], dtype=v.dtype))
    # per-vertex colour (B,V,3) equals the same per-corner colour
    vc = torch.rand(1, v.shape[0], 3, dtype=v.dtype)
    o1 = render(v[None], f, cam, color=vc)
    o2 = render(v[None], f, cam, color=vc[0][f])
    assert torch.allclose(o1["rgb"], o2["rgb"])
    # constant texture gives that colour; texture gradients exist
    tex = torch.full((8, 8, 3), 0.25, dtype=v.dtype)
    tex[..., 1] = 0.75
    tex.requires_grad_(True)
    uv = torch.rand(F, 3, 2, dtype=v.dtype)
    lights = {"ambient": 1.0, "directional": []}
    o3 = render(v[None], f, cam, uv=uv, texture=tex, lights=lights)
    inner = m & (o3["alpha"][0] > 1 - 1e-9)
    assert torch.allclose(o3["rgb"][0][inner], torch.tensor([0.25, 0.75, 0.25], dtype=v.dtype))
    o3["rgb"].sum().backward()
    assert tex.grad is not None and tex.grad.abs().sum() > 0


def test_texture_orientation():
    """uv (0,0) is the bottom-left of the image: row 0 of the texture is v = 1."""
    v = torch.tensor([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    uvv = torch.tensor([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=torch.float64)
    tex = torch.zeros(2, 2, 3, dtype=torch.float64)
    tex[0, :, 0] = 1  # top row red
    tex[1, :, 2] = 1  # bottom row blue
    cam = Camera(intrinsics(32, 32, 60), look_at((0, -4, 0), (0, 0, 0)), 32, 32)
    o = render(v[None], f, cam, uv=uvv[f], texture=tex, lights={"ambient": 1.0, "directional": []})
    rgb = o["rgb"][0]
    (xt, yt), (xb, yb) = cam.project([[0, 0, 0.5], [0, 0, -0.5]])[0].astype(int)
    assert rgb[yt, xt, 0] > 0.95 and rgb[yb, xb, 2] > 0.95


# ---------------------------------------------------------------- gradients vs finite differences

def _fd_check(loss_fn, v, n_dirs=3, h=1e-6, seed=0, tol=2e-3):
    g = torch.Generator().manual_seed(seed)
    vv = v.clone().requires_grad_(True)
    loss_fn(vv).backward()
    grad = vv.grad
    assert torch.isfinite(grad).all()
    assert grad.abs().sum() > 0
    for _ in range(n_dirs):
        d = torch.randn(v.shape, generator=g, dtype=v.dtype)
        with torch.no_grad():
            fd = (loss_fn(v + h * d) - loss_fn(v - h * d)) / (2 * h)
        an = (grad * d).sum()
        assert float((an - fd).abs()) <= tol * max(float(fd.abs()), float(an.abs()), 1e-3), (float(an), float(fd))


def test_silhouette_gradient_matches_fd():
    v, f = _blob(2, seed=1)
    cam = frame_object(v.numpy(), 40, 36, azimuth_deg=15)
    w = torch.rand(1, 36, 40, dtype=v.dtype, generator=torch.Generator().manual_seed(3))
    _fd_check(lambda x: (render(x[None], f, cam, outputs=("alpha",))["alpha"] * w).sum(), v)
    # the gradient is a real edge gradient: a translation of the object moves the silhouette
    target = render_preview(v[None] + torch.tensor([0.05, 0, 0], dtype=v.dtype), f, cam, outputs=("alpha",))["alpha"]
    t = torch.zeros(3, dtype=v.dtype, requires_grad=True)
    ((render((v + t)[None], f, cam, outputs=("alpha",))["alpha"] - target) ** 2).sum().backward()
    assert t.grad[0] < 0  # moving towards +x reduces the loss


def test_rgb_gradient_matches_fd():
    v, f = _blob(2, seed=2)
    cam = frame_object(v.numpy(), 36, 36, azimuth_deg=-20)
    vc = torch.rand(1, v.shape[0], 3, dtype=v.dtype, generator=torch.Generator().manual_seed(4))
    w = torch.rand(1, 36, 36, 3, dtype=v.dtype, generator=torch.Generator().manual_seed(5))
    _fd_check(lambda x: (render(x[None], f, cam, color=vc, background=0.3, outputs=("rgb",))["rgb"] * w).sum(), v)
    # colour gradient
    c = vc.clone().requires_grad_(True)
    (render(v[None], f, cam, color=c, outputs=("rgb",))["rgb"] * w).sum().backward()
    assert c.grad.abs().sum() > 0


def test_depth_gradient_matches_fd():
    v, f = _blob(2, seed=3)
    cam = frame_object(v.numpy(), 32, 32)
    w = torch.rand(1, 32, 32, dtype=v.dtype, generator=torch.Generator().manual_seed(6))
    _fd_check(lambda x: (render(x[None], f, cam, outputs=("depth",))["depth"] * w).sum(), v)


# ---------------------------------------------------------------- bad input

def _finite_everywhere(out, v):
    for k, x in out.items():
        if x.dtype.is_floating_point:
            assert torch.isfinite(x).all(), k
    loss = sum(x.sum() for x in out.values() if x.dtype.is_floating_point)
    loss.backward()
    assert v.grad is not None and torch.isfinite(v.grad).all()


def test_empty_and_degenerate_meshes():
    cam = Camera(intrinsics(24, 20, 50), look_at((0, -4, 0), (0, 0, 0)), 24, 20)
    v = torch.zeros(1, 0, 3, dtype=torch.float64, requires_grad=True)
    o = render(v, torch.zeros(0, 3, dtype=torch.long), cam)
    assert o["alpha"].shape == (1, 20, 24) and o["alpha"].abs().sum() == 0
    _finite_everywhere(o, v)
    v = torch.tensor([[[0, 0, 0], [1, 0, 0], [2, 0, 0], [0.5, 0, 0.5], [0.5, 0, 0.5]]], dtype=torch.float64,
                     requires_grad=True)
    f = torch.tensor([[0, 1, 2], [0, 3, 4], [3, 3, 3], [0, 1, 3]])  # collinear, repeated, point, one real face
    o = render(v, f, cam)
    _finite_everywhere(o, v)
    assert o["alpha"].sum() > 0
    with pytest.raises(InputError):
        render(torch.zeros(1, 3, 3), torch.tensor([[0, 1, 5]]), cam)
    with pytest.raises(InputError):
        render(torch.full((1, 3, 3), float("nan")), torch.tensor([[0, 1, 2]]), cam)


def test_camera_inside_mesh_and_looking_away():
    v, f = _blob(2)
    cam_in = Camera(intrinsics(32, 32, 90), look_at((0, 0, 0), (0, 1, 0)), 32, 32, near=0.01)
    vv = v[None].clone().requires_grad_(True)
    _finite_everywhere(render(vv, f, cam_in), vv)
    cam_away = Camera(intrinsics(32, 32, 40), look_at((0, -5, 0), (0, -10, 0)), 32, 32)
    vv = v[None].clone().requires_grad_(True)
    o = render(vv, f, cam_away)
    assert o["alpha"].abs().sum() == 0
    _finite_everywhere(o, vv)
    # a face crossing the near plane (camera just in front of the surface)
    cam_close = Camera(intrinsics(32, 32, 90), look_at((0, -1.05, 0), (0, 0, 0)), 32, 32, near=0.1)
    vv = v[None].clone().requires_grad_(True)
    _finite_everywhere(render(vv, f, cam_close), vv)
    fr = rasterize(v[None], f, cam_close)
    assert torch.isfinite(fr.bary).all() and torch.isfinite(fr.depth).all()


def test_chunking_gives_same_result():
    v, f = _blob(2)
    cam = frame_object(v.numpy(), 64, 48)
    a = render(v[None], f, cam)
    b = render(v[None], f, cam, cfg=RenderConfig(max_pairs=257))
    for k in a:
        assert torch.allclose(a[k], b[k]), k


def test_two_sided_open_mesh():
    """An open, single-sided plane seen from behind: culled by default, drawn when two-sided."""
    v = torch.tensor([[-1, 0, -1], [1, 0, -1], [1, 0, 1], [-1, 0, 1]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    front = Camera(intrinsics(32, 32, 60), look_at((0, -4, 0), (0, 0, 0)), 32, 32)
    back = Camera(intrinsics(32, 32, 60), look_at((0, 4, 0), (0, 0, 0)), 32, 32)
    a_front = render(v[None], f, front, outputs=("alpha",))["alpha"]
    a_back = render(v[None], f, back, outputs=("alpha",))["alpha"]
    assert a_front.sum() > 50 and a_back.sum() == 0  # Blender's +Y-facing winding seen from -Y is the front
    a2 = render(v[None], f, back, outputs=("alpha",), cfg=RenderConfig(cull_backfaces=False))["alpha"]
    assert torch.allclose(a2.sum(), a_front.sum(), rtol=1e-6)
    # no seam along the diagonal shared edge: inside is exactly 1
    assert (a_front[0, 12:20, 12:20] == 1).all()


def test_background_image_gets_gradient():
    v, f = _blob(1)
    cam = frame_object(v.numpy(), 24, 20)
    bg = torch.rand(1, 20, 24, 3, dtype=v.dtype, requires_grad=True)
    o = render(v[None], f, cam, background=bg, outputs=("alpha", "rgb"))
    far = o["alpha"][0] == 0
    assert torch.allclose(o["rgb"][0][far], bg[0][far])
    o["rgb"].sum().backward()
    assert torch.allclose(bg.grad[0], (1 - o["alpha"][0].detach())[..., None].expand(20, 24, 3))


@pytest.mark.parametrize("name", ["khronos_Fox.glb", "quaternius_Horse.glb"])
def test_real_asset(assets_dir, name):
    """Artist meshes (open parts, duplicated seam vertices, several primitives): sane images and gradients."""
    m = trimesh.load(assets_dir / name, force="mesh")
    v = torch.tensor(np.asarray(m.vertices), dtype=torch.float32)
    f = torch.tensor(np.asarray(m.faces), dtype=torch.long)
    cam = frame_object(v.numpy(), 96, 80, azimuth_deg=60)
    vv = v[None].clone().requires_grad_(True)
    o = render(vv, f, cam, outputs=("alpha", "rgb", "depth", "mask"))
    mask, a = o["mask"][0], o["alpha"][0].detach()
    assert mask.sum() > 500
    iou = ((a > 0.5) & mask).sum() / ((a > 0.5) | mask).sum()
    assert float(iou) > 0.97
    (o["alpha"].sum() + o["rgb"].sum() + o["depth"].sum()).backward()
    assert torch.isfinite(vv.grad).all() and (vv.grad.abs().sum(-1) > 0).sum() > 20
    # float32 and float64 agree
    o64 = render(v[None].double(), f, cam, outputs=("alpha",))
    assert float((o64["alpha"][0].float() - a).abs().max()) < 1e-3


def test_scatter_amax_fallback_matches_scatter_reduce():
    from animamimic_addon.render.raster import _scatter_amax_sorted_
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, 50, (1000,), generator=g)
    key = torch.randint(0, 1 << 60, (1000,), generator=g)
    a = torch.full((60,), -1, dtype=torch.long)
    b = a.clone()
    a.scatter_reduce_(0, idx, key, "amax")
    _scatter_amax_sorted_(b, idx, key)
    assert torch.equal(a, b)


def test_face_adjacency():
    from animamimic_addon.render import face_adjacency
    # two triangles sharing edge (1,2), one with flipped winding, plus a fan of 3 faces on edge (0,1)
    f = torch.tensor([[0, 1, 2], [2, 1, 3], [1, 2, 4]])
    adj, flip = face_adjacency(f)
    assert adj[0, 1] == -1 and adj[1, 0] == -1  # edge (1,2) has 3 faces: non-manifold -> boundary
    f2 = torch.tensor([[0, 1, 2], [2, 1, 3], [0, 4, 1]])
    adj, flip = face_adjacency(f2)
    assert adj[0, 1] == 1 and adj[1, 0] == 0 and not flip[0, 1]
    assert adj[0, 0] == 2 and adj[2, 2] == 0 and adj[2, 0] == -1
    f3 = torch.tensor([[0, 1, 2], [1, 2, 3]])  # inconsistent winding across (1,2)
    adj, flip = face_adjacency(f3)
    assert adj[0, 1] == 1 and flip[0, 1] and flip[1, 0]


def test_split_vertices_render_like_welded():
    """glTF duplicates vertices along seams / flat-shaded faces: those edges are not silhouette edges."""
    v, f = _blob(3)
    vs = v[f.reshape(-1)]  # every face with its own three vertices
    fs = torch.arange(vs.shape[0]).reshape(-1, 3)
    cam = frame_object(v.numpy(), 96, 80)
    a = render(v[None], f, cam, outputs=("alpha", "rgb"))
    b = render(vs[None], fs, cam, outputs=("alpha", "rgb"))
    assert torch.allclose(a["alpha"], b["alpha"], atol=1e-9)
    assert torch.allclose(a["rgb"], b["rgb"], atol=1e-9)
    mask = a["alpha"][0] > 0.5
    assert abs(float(b["alpha"].sum()) / float(mask.sum()) - 1.0) < 0.02  # soft area = hard area


def test_surface_points_match_bary():
    from animamimic_addon.render import surface_points
    v, f = _blob(2)
    cam = frame_object(v.numpy(), 32, 32)
    fr = rasterize(v[None], f, cam)
    p = surface_points(fr, v[None], f)
    xy, z = project(p[fr.mask], cam)
    yy, xx = torch.nonzero(fr.mask[0], as_tuple=True)
    assert (xy - torch.stack([xx, yy], -1).double() - 0.5).abs().max() < 1e-3
    assert (p[~fr.mask] == 0).all()


def test_background_per_frame_colour():
    v, f = _blob(1)
    cam = frame_object(v.numpy(), 24, 20)
    vb = v[None].repeat(2, 1, 1)
    cols = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=v.dtype)
    o1 = render(vb, f, cam, background=cols, outputs=("rgb",))
    o2 = render(vb, f, cam, background=cols[:, None, None, :], outputs=("rgb",))
    o3 = render(vb, f, cam, background=cols[:, None, None, :].expand(2, 20, 24, 3).clone(), outputs=("rgb",))
    assert torch.allclose(o1["rgb"], o2["rgb"]) and torch.allclose(o1["rgb"], o3["rgb"])
    assert torch.allclose(o1["rgb"][1, 0, 0], cols[1])
    with pytest.raises(InputError):
        render(vb, f, cam, background=torch.zeros(3, 3), outputs=("rgb",))


def test_alpha_moves_smoothly():
    """Sliding the mesh by 0.02 px per step changes alpha by about the slope of the soft edge, not in jumps."""
    v, f = _blob(3, seed=0)
    cam = frame_object(v.numpy(), 96, 80, azimuth_deg=40)
    step = 0.02 / (cam.K[0, 0] / np.linalg.norm(cam.position))
    prev, jumps = None, []
    for i in range(16):
        a = render((v + torch.tensor([step * i, 0, 0.3 * step * i], dtype=v.dtype))[None], f, cam,
                   outputs=("alpha",))["alpha"][0]
        if prev is not None:
            jumps.append(float((a - prev).abs().max()))
        prev = a
    jumps = np.array(jumps)
    assert np.median(jumps) < 0.03  # max slope of sigmoid(d^2/0.5) is ~0.65 per px -> ~0.013 per step
    assert jumps.max() < 0.4


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    """One code path: the CUDA images and gradients equal the CPU ones."""
    v, f = _blob(3)
    cam = frame_object(v.numpy(), 64, 48)
    vc = torch.rand(1, v.shape[0], 3, dtype=v.dtype, generator=torch.Generator().manual_seed(0))
    outs = {}
    for dev in ("cpu", "cuda"):
        x = v[None].to(dev).requires_grad_(True)
        o = render(x, f.to(dev), cam, color=vc.to(dev), background=0.2, outputs=("alpha", "rgb", "depth", "face_id"))
        (o["alpha"].sum() + o["rgb"].sum() + o["depth"].sum()).backward()
        outs[dev] = {k: t.detach().cpu() for k, t in o.items()}
        outs[dev]["grad"] = x.grad.cpu()
        fr = rasterize(x.detach(), f.to(dev), cam)
        outs[dev]["frag_face"] = fr.face_id.cpu()
    for k in outs["cpu"]:
        a, b = outs["cpu"][k], outs["cuda"][k]
        if a.dtype.is_floating_point:
            assert torch.allclose(a, b, atol=1e-6, rtol=1e-6), k
        else:
            assert (a != b).float().mean() < 1e-3, k


def test_adjacency_cache_is_not_fooled_by_reused_memory():
    from animamimic_addon.render import raster as RR

    f1 = torch.tensor([[0, 1, 2], [2, 1, 3]])
    a1, _ = RR.face_adjacency(f1)
    f2 = f1.clone()
    f2[1] = torch.tensor([0, 3, 1])  # other faces, same shape
    a2, _ = RR.face_adjacency(f2)
    assert a1[0, 1] == 1 and a2[0, 1] == -1 and a2[0, 0] == 1
    v = torch.zeros(1, 4, 3)
    v[0, :, 0] = torch.arange(4.0)
    w1 = RR.welded_faces(f1, v)
    v2 = torch.zeros(1, 4, 3)  # all four corners at one place: one welded vertex
    assert (RR.welded_faces(f1.clone(), v2) == 0).all() and (w1 == f1).all()
