"""Synthetic ground truth for stage-1 tests and benchmarks: a bent, skinned cylinder.

``cylinder_scene`` builds a coloured cylinder along +Z with a chain of joints, a known
motion that bends it (and moves the root), a camera looking at it and the Reference a
perfect perception front-end would give: tracks = projections of surface points of the
true posed mesh (visible when facing the camera), masks/images/depth rendered with the
engine renderer when it is available (``render=True``).
"""
from __future__ import annotations

import numpy as np
import torch

from .. import camera
from .. import kinematics as kin
from ..records import Camera, Frames, Mesh, Motion, Reference, Rig


def look_at(eye, target, width: int, height: int, fov_deg: float = 40.0, up=(0.0, 0.0, 1.0)) -> Camera:
    """OpenCV camera at ``eye`` looking at ``target`` (world Z up), square pixels, centred."""
    K, w2c = camera.intrinsics(width, height, fov_deg), camera.look_at(eye, target, up)
    return Camera(K, w2c, width, height, 0.01, 100.0)


def cylinder_mesh(length=1.0, radius=0.12, rings=17, segments=16) -> Mesh:
    """Capped cylinder along +Z from 0 to ``length`` with per-corner colours (bands x sectors)."""
    z = np.linspace(0, length, rings)
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    verts = [np.concatenate([ring, np.full((segments, 1), zi)], 1) for zi in z]
    verts = np.concatenate(verts + [np.array([[0, 0, 0.0], [0, 0, length]])], 0)
    faces = []
    for i in range(rings - 1):
        for k in range(segments):
            a0, a1 = i * segments + k, i * segments + (k + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [[a0, a1, b1], [a0, b1, b0]]
    bottom, top = rings * segments, rings * segments + 1
    for k in range(segments):
        faces.append([bottom, (k + 1) % segments, k])
        t0 = (rings - 1) * segments
        faces.append([top, t0 + k, t0 + (k + 1) % segments])
    faces = np.array(faces, np.int64)
    # colour per face: checker of height bands and angular sectors, shared by its corners
    cent = verts[faces].mean(1)
    band = np.floor(cent[:, 2] / length * 6).astype(int)
    sector = np.floor((np.arctan2(cent[:, 1], cent[:, 0]) + np.pi) / (2 * np.pi) * 6).astype(int)
    palette = np.array([[0.9, 0.2, 0.2], [0.2, 0.8, 0.3], [0.2, 0.3, 0.9], [0.9, 0.8, 0.2], [0.8, 0.3, 0.8],
                        [0.2, 0.8, 0.8]], np.float32)
    col = palette[(band + 2 * sector) % 6] * (0.6 + 0.4 * ((band + sector) % 2))[:, None]
    color = np.repeat(col[:, None], 3, 1)
    return Mesh(verts.astype(np.float32), faces, color=color, name="cylinder")


def chain_rig(mesh: Mesh, n_joints=4, length=1.0) -> Rig:
    """A chain of joints along +Z with smooth (Gaussian-blended) skin weights, top 4."""
    zj = np.linspace(0, length, n_joints + 1)[:-1]
    rest = np.tile(np.eye(4, dtype=np.float32), (n_joints, 1, 1))
    rest[:, 2, 3] = zj
    seg = length / n_joints
    centre = zj + seg / 2
    d = mesh.vertices[:, 2:3] - centre[None]
    w = np.exp(-0.5 * (d / (0.45 * seg)) ** 2)
    k = min(4, n_joints)
    idx = np.argsort(-w, 1)[:, :k]
    ww = np.take_along_axis(w, idx, 1)
    ww /= ww.sum(1, keepdims=True)
    tails = rest[:, :3, 3] + np.array([0, 0, seg], np.float32)
    return Rig([f"j{i}" for i in range(n_joints)], np.arange(n_joints) - 1, rest, idx, ww.astype(np.float32),
               tails=tails, meta={"source": "synthetic"})


def bend_motion(n_frames: int, n_joints: int, amplitude_deg=35.0, root_shift=0.15, fps=24.0, seed=0) -> Motion:
    """Smooth bending (each joint about X/Y with phase offsets) plus a root translation and twist."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n_frames)[:, None]
    phase = rng.uniform(0, 2 * np.pi, (1, n_joints, 3))
    amp = np.radians(amplitude_deg) * np.array([1.0, 0.7, 0.3])[None, None]
    aa = amp * np.sin(2 * np.pi * t[..., None] + phase) * np.minimum(1, 4 * t[..., None])  # starts near rest
    aa[:, 0] *= 0.5
    R = kin.axis_angle_to_matrix(torch.as_tensor(aa, dtype=torch.float32)).numpy()
    T = np.zeros((n_frames, n_joints, 3), np.float32)
    T[:, 0, 0] = root_shift * np.sin(np.pi * t[:, 0])
    T[:, 0, 1] = 0.5 * root_shift * (1 - np.cos(np.pi * t[:, 0]))
    return Motion(fps, R, T, names=[f"j{i}" for i in range(n_joints)], name="truth")


def sample_surface(mesh: Mesh, n: int, seed=0):
    """(face (n,), bary (n, 3)): area-weighted random surface points."""
    rng = np.random.default_rng(seed)
    tri = mesh.vertices[mesh.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return face.astype(np.int64), np.stack([1 - u - v, u, v], 1).astype(np.float32)


def reference_from_vertices(mesh: Mesh, verts: np.ndarray, cam: Camera, n_tracks=200, fps=24.0, render=True,
                            render_cfg=None, seed=0, with_depth=False) -> Reference:
    """Perfect-perception Reference for posed vertices (T, V, 3) seen by ``cam``."""
    T = verts.shape[0]
    face, bary = sample_surface(mesh, n_tracks, seed)
    tri = verts[:, mesh.faces[face]]  # (T, N, 3, 3)
    pts = (bary[None, :, :, None] * tri).sum(2)
    xy, z = (a.astype(np.float32) for a in cam.project(pts))
    n = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    view = pts - cam.position[None, None]
    vis = ((n * view).sum(-1) < 0).astype(np.float32)  # front-facing
    if render:  # and not occluded: the z-buffer at the track's pixel is (about) the point's depth
        from ..render import rasterize

        zb = rasterize(torch.as_tensor(verts), torch.as_tensor(mesh.faces), cam).depth.numpy()
        col = np.clip(np.floor(xy[..., 0]).astype(int), 0, cam.width - 1)
        row = np.clip(np.floor(xy[..., 1]).astype(int), 0, cam.height - 1)
        inside = (xy[..., 0] >= 0) & (xy[..., 0] < cam.width) & (xy[..., 1] >= 0) & (xy[..., 1] < cam.height)
        zt = zb[np.arange(len(verts))[:, None], row, col]
        tol = 0.02 * float(np.linalg.norm(verts.max((0, 1)) - verts.min((0, 1))))
        vis = vis * (inside & (np.abs(zt - z) < tol)).astype(np.float32)
    H, W = cam.height, cam.width
    images = np.zeros((T, H, W, 3), np.float32)
    masks = np.zeros((T, H, W), np.float32)
    depth = None
    if render:
        from ..render import render as render_fn
        from ..render.config import RenderConfig

        look = {"color": None if mesh.color is None else torch.as_tensor(mesh.color)}  # as VertexLoss renders
        if mesh.uv is not None and mesh.texture is not None:
            look.update(uv=torch.as_tensor(mesh.uv), texture=torch.as_tensor(mesh.texture))
        out = render_fn(torch.as_tensor(verts), torch.as_tensor(mesh.faces), cam, outputs=("alpha", "rgb", "depth"),
                        cfg=render_cfg or RenderConfig(), **look)
        masks = out["alpha"].detach().numpy().astype(np.float32)
        images = out["rgb"].detach().numpy().astype(np.float32)
        if with_depth:
            depth = out["depth"].detach().numpy().astype(np.float32)
    frames = Frames(images, fps, [])
    return Reference(frames, cam, masks, face, bary, xy, vis, depth)


def cylinder_scene(n_frames=12, n_joints=4, size=64, n_tracks=200, render=True, seed=0, amplitude_deg=35.0,
                   render_cfg=None, with_depth=False):
    """(mesh, rig, true motion, true vertices (T,V,3), reference) of a bending cylinder."""
    mesh = cylinder_mesh()
    rig = chain_rig(mesh, n_joints)
    motion = bend_motion(n_frames, n_joints, amplitude_deg, seed=seed)
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = look_at((0.3, -3.2, 0.9), (0, 0, 0.45), size, size, fov_deg=35.0)
    ref = reference_from_vertices(mesh, verts, cam, n_tracks, motion.fps, render, render_cfg, seed, with_depth)
    return mesh, rig, motion, verts, ref


def frame_camera(vertices: np.ndarray, width: int, height: int, azimuth_deg=0.0, elevation_deg=15.0,
                 fov_deg=35.0, margin=1.15) -> Camera:
    """Camera looking at the bbox centre of (..., V, 3) points from the front (-Y), framing them all."""
    pts = np.asarray(vertices, np.float64).reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    c = (lo + hi) / 2
    r = 0.5 * np.linalg.norm(hi - lo) * margin
    dist = r / np.sin(np.radians(fov_deg) / 2)
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = c + dist * np.array([np.sin(az) * np.cos(el), -np.cos(az) * np.cos(el), np.sin(el)])
    cam = look_at(eye, c, width, height, fov_deg)
    cam.near, cam.far = max(1e-4, 0.05 * (dist - r)), 2 * (dist + r)
    return cam


def asset_scene(path, clip=None, n_frames=16, fps=12.0, size=96, n_tracks=300, render=True, render_cfg=None,
                seed=0, with_depth=False, azimuth_deg=0.0):
    """(mesh, rig, true motion, true vertices, reference) from a rigged, animated glTF clip."""
    from ..io.gltf import load_asset, sample_clip

    asset = load_asset(path)
    if clip is None:
        names = [c.name for c in asset.clips]
        pick = [n for n in names if any(k in n.lower() for k in ("walk", "run", "gallop"))]
        clip = pick[0] if pick else 0
    motion = sample_clip(asset, clip, fps, n_frames)
    mesh, rig = asset.mesh, asset.rig
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), size, size, azimuth_deg)
    ref = reference_from_vertices(mesh, verts, cam, n_tracks, fps, render, render_cfg, seed, with_depth)
    return mesh, rig, motion, verts, ref


def segment_cylinder(a, b, radius: float, rings: int = 9, segments: int = 12) -> Mesh:
    """:func:`cylinder_mesh` from point ``a`` to point ``b`` (its colours kept)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    L = float(np.linalg.norm(b - a))
    m = cylinder_mesh(L, radius, rings, segments)
    z = (b - a) / L
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], 1)
    return Mesh((m.vertices @ R.T + a).astype(np.float32), m.faces, color=m.color, name="segment")


LEG_FEET = ((0.3, -0.12), (0.3, 0.12), (-0.3, -0.12), (-0.3, 0.12))  # (x, y) of the four legs: front first


def quadruped_mesh_rig() -> tuple[Mesh, Rig]:
    """A cylinder quadruped (body along +X at height 0.6, a neck and head toward +X, four legs of two joints) and
    its rig with rigid weights: root (body), neck, and per leg a hip (at 0.55) and a knee (at 0.3)."""
    parts = [((-0.42, 0.0, 0.6), (0.42, 0.0, 0.6), 0.13), ((0.38, 0.0, 0.66), (0.62, 0.0, 0.9), 0.07)]
    parts += [((x, y, 0.55), (x, y, 0.03), 0.05) for x, y in LEG_FEET]
    meshes = [segment_cylinder(a, b, r) for a, b, r in parts]
    heads = [(0.0, 0.0, 0.6), (0.38, 0.0, 0.66)]
    tails = [(0.42, 0.0, 0.6), (0.62, 0.0, 0.9)]
    parents = [-1, 0]
    for x, y in LEG_FEET:
        heads += [(x, y, 0.55), (x, y, 0.3)]
        tails += [(x, y, 0.3), (x, y, 0.03)]
        parents += [0, len(heads) - 2]
    owner = []
    for k, m in enumerate(meshes):  # body -> root, neck -> neck, a leg's upper half -> hip, lower -> knee
        own = np.full(m.n_vertices, k)
        if k >= 2:
            own = np.where(m.vertices[:, 2] > 0.3, 2 + 2 * (k - 2), 3 + 2 * (k - 2))
        owner.append(own)
    offs = np.cumsum([0] + [m.n_vertices for m in meshes])
    mesh = Mesh(np.concatenate([m.vertices for m in meshes]).astype(np.float32),
                np.concatenate([m.faces + o for m, o in zip(meshes, offs)]),
                color=np.concatenate([m.color for m in meshes]), name="quadruped")
    J = len(heads)
    rest = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    rest[:, :3, 3] = heads
    rig = Rig([f"j{j}" for j in range(J)], np.asarray(parents), rest, np.concatenate(owner)[:, None],
              np.ones((mesh.n_vertices, 1), np.float32), tails=np.asarray(tails, np.float32),
              meta={"source": "synthetic"})
    return mesh, rig


def limb_toward_camera_scene(n_frames=10, size=64, n_tracks=300, swing_deg=50.0, render=True, seed=0):
    """(mesh, rig, true motion, true vertices, reference) of :func:`quadruped_mesh_rig` seen from the front (+X,
    a little to its right and above), its near front leg swinging toward the camera (about the left-right axis,
    the foot forward) from rest to ``swing_deg``, the other joints still: the swing runs along the viewing ray."""
    mesh, rig = quadruped_mesh_rig()
    t = np.linspace(0.0, 1.0, n_frames)
    ease = 0.5 - 0.5 * np.cos(np.pi * t)
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (n_frames, rig.n_joints, 3, 3)).copy()
    aa = np.zeros((n_frames, 3), np.float32)
    aa[:, 1] = -np.radians(swing_deg) * ease  # about +Y, negative: the foot swings toward +X
    R[:, 2] = kin.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    motion = Motion(24.0, R, np.zeros((n_frames, rig.n_joints, 3), np.float32), names=list(rig.names), name="truth")
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = look_at((3.2, -0.45, 1.0), (0.05, 0.0, 0.45), size, size, fov_deg=32.0)
    ref = reference_from_vertices(mesh, verts, cam, n_tracks, motion.fps, render, None, seed)
    return mesh, rig, motion, verts, ref


def quadruped_walk_scene(n_frames=24, period=12.0, swing_deg=30.0, size=48, n_tracks=300, elevation_deg=5.0,
                         render=True, seed=0):
    """(mesh, rig, true motion, true vertices, reference) of :func:`quadruped_mesh_rig` walking on the spot, seen
    from its side (-Y, the near legs at y < 0): each hip swings about the left-right axis (+Y) by ``swing_deg``
    x sin(2 pi t / ``period`` + phase) and its knee bends by up to ``swing_deg`` a quarter period ahead; phases 0
    and pi for the front legs (near, far), pi / 2 and 3 pi / 2 for the hind legs: mirror twins half a period
    apart."""
    mesh, rig = quadruped_mesh_rig()
    t = np.arange(n_frames)
    R = np.broadcast_to(np.eye(3, dtype=np.float32), (n_frames, rig.n_joints, 3, 3)).copy()
    for k, phase in enumerate((0.0, np.pi, 0.5 * np.pi, 1.5 * np.pi)):  # LEG_FEET order
        a = 2 * np.pi * t / period + phase
        hip = np.radians(swing_deg) * np.sin(a)
        knee = np.radians(swing_deg) * (0.5 + 0.5 * np.sin(a + 0.5 * np.pi))
        for j, angle in ((2 + 2 * k, hip), (3 + 2 * k, knee)):
            aa = np.zeros((n_frames, 3), np.float32)
            aa[:, 1] = angle
            R[:, j] = kin.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    motion = Motion(24.0, R, np.zeros((n_frames, rig.n_joints, 3), np.float32), names=list(rig.names), name="walk")
    verts = kin.motion_vertices(rig, motion, mesh.vertices)
    cam = frame_camera(np.concatenate([verts.reshape(-1, 3), mesh.vertices]), size, size, 0.0, elevation_deg)
    ref = reference_from_vertices(mesh, verts, cam, n_tracks, motion.fps, render, None, seed)
    return mesh, rig, motion, verts, ref
