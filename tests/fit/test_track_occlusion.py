"""Occlusion-aware track visibility (fit.losses.occluded_points, VertexLoss.update_track_visibility)."""
import numpy as np
import pytest
import torch

from animamimic_addon.fit.losses import occluded_points
from animamimic_addon.records import Camera

trimesh = pytest.importorskip("trimesh")

F_PX, SIZE = 80.0, 64


def _scene():
    """A big box at depth 5 and a small box that is beside it (frame 0) then in front of it (frame 1)."""
    back = trimesh.creation.box(extents=(2.0, 2.0, 0.5))
    back.apply_translation((0.0, 0.0, 5.0))
    front = trimesh.creation.box(extents=(0.6, 0.6, 0.3))
    verts0 = np.concatenate([back.vertices, front.vertices + (3.0, 0.0, 3.0)])  # outside the view of the back box
    verts1 = np.concatenate([back.vertices, front.vertices + (0.0, 0.0, 3.0)])  # in front of its centre
    faces = np.concatenate([back.faces, front.faces + len(back.vertices)])
    cam = Camera(np.array([[F_PX, 0, SIZE / 2], [0, F_PX, SIZE / 2], [0, 0, 1]]), np.eye(4), SIZE, SIZE, 0.1, 100.0)
    # track points: a grid on the back box's camera-facing side (z = 4.75)
    g = np.linspace(-0.9, 0.9, 13)
    X, Y = np.meshgrid(g, g)
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 4.75)], -1)
    return np.stack([verts0, verts1]).astype(np.float32), faces, cam, pts


def test_occluded_points_drop_hidden_track_points():
    verts, faces, cam, pts = _scene()
    v = torch.as_tensor(verts)
    P = torch.as_tensor(np.stack([pts, pts]), dtype=torch.float32)
    hidden = occluded_points(v, torch.as_tensor(faces), P, cam, tol=0.05).numpy()
    assert hidden.shape == (2, len(pts))
    assert not hidden[0].any()  # nothing in front of the back box in frame 0
    # frame 1: the front box (|x|,|y| <= 0.3 at z = 3.15) covers |x|,|y| <= 0.3 * 4.75 / 3.15 on the back face
    half_px = 0.3 / 3.15 * F_PX
    px = np.abs(pts[:, :2] / pts[:, 2:3] * F_PX).max(1)
    inside, outside = px < half_px - 2.0, px > half_px + 2.0
    assert inside.sum() >= 9 and outside.sum() >= 100
    assert hidden[1][inside].all()
    assert not hidden[1][outside].any()
    # the front box's own surface points are never hidden
    fpts = torch.as_tensor(verts[1, len(verts[1]) - 8:].mean(0) + np.array([[0.0, 0.0, -0.15]]), dtype=torch.float32)
    assert not occluded_points(v[1:], torch.as_tensor(faces), fpts[None], cam, tol=0.05).any()


def test_vertex_loss_update_track_visibility():
    from animamimic_addon.config import Config
    from animamimic_addon.fit.losses import VertexLoss
    from animamimic_addon.records import Frames, Mesh, Reference

    verts, faces, cam, pts = _scene()
    mesh = Mesh(vertices=verts[0].astype(np.float32), faces=faces.astype(np.int64))
    # express the grid points as (face, bary) on the back box's z = 4.75 side by locating them on its triangles
    side = np.nonzero(np.abs(verts[0][faces][:, :, 2] - 4.75).max(1) < 1e-6)[0]
    fid, bary = np.zeros(len(pts), np.int64), np.zeros((len(pts), 3))
    for n, p in enumerate(pts):
        for f in side:
            a, b, c = verts[0][faces[f], :2].astype(np.float64)
            l12 = np.linalg.solve(np.stack([b - a, c - a], 1), p[:2] - a)
            w = np.array([1 - l12.sum(), l12[0], l12[1]])
            if w.min() >= -1e-9:
                fid[n], bary[n] = f, w
                break
    T, N = 2, len(pts)
    xy = np.zeros((T, N, 2), np.float32)
    ref = Reference(frames=Frames(images=np.zeros((T, SIZE, SIZE, 3), np.float32), fps=24.0),
                    masks=np.zeros((T, SIZE, SIZE), np.float32), camera=cam, tracks=xy,
                    track_vis=np.ones((T, N), np.float32), track_face=fid.astype(np.int64),
                    track_bary=bary.astype(np.float32))
    cfg = Config()
    cfg.stage1.weights.rgb = cfg.stage1.weights.mask = 0.0
    cfg.render.resolution = SIZE
    loss = VertexLoss(mesh, ref, cam, cfg, device="cpu")
    frac = loss.update_track_visibility(torch.as_tensor(verts), tol=0.01)
    hidden = occluded_points(torch.as_tensor(verts), torch.as_tensor(faces),
                             torch.as_tensor(np.stack([pts, pts]), dtype=torch.float32), cam, 0.01 * loss.diag)
    assert 0.0 < frac < 0.5
    np.testing.assert_array_equal(loss.track_vis.numpy() == 0, hidden.numpy())
    assert float(loss.track_vis_ref.min()) == 1.0  # perception's visibility is kept
    loss.update_track_visibility(torch.as_tensor(verts[:1]).expand(2, -1, -1).contiguous(), tol=0.01)
    assert float(loss.track_vis.min()) == 1.0 and loss.track_occluded_fraction == 0.0  # recovers when unoccluded
