import numpy as np
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.physics import boundary as bnd

from .conftest import bar_scene


def test_clusters_boundary_share_and_rigid_follow():
    mesh, rig, motion, (v, t) = bar_scene()
    tj = bnd.tet_clusters(v, t, rig)
    cent = v[t].mean(1)
    assert (tj[cent[:, 2] < 0.19] == 0).all() and (tj[cent[:, 2] > 0.21] == 1).all()
    idx, joint = bnd.boundary_vertices(v, t, rig, tj, 0.15)
    assert len(np.unique(idx)) == len(idx)
    assert 0.08 * len(v) < len(idx) < 0.2 * len(v)
    # the pinned vertices are the ones nearest each bone (on the bar's axis)
    r = np.linalg.norm(v[idx, :2], axis=1)
    assert r.max() <= np.linalg.norm(v[:, :2], axis=1).mean()
    mats = bnd.skinning_mats(rig, motion)
    B = bnd.rigid_follow(v[idx], joint, mats)
    M = mats[:, torch.as_tensor(joint)]
    ref = torch.einsum("tnij,nj->tni", M[..., :3, :3], torch.tensor(v[idx])) + M[..., :3, 3]
    assert torch.allclose(B, ref)


def test_tet_skin_weights_reproduce_surface_skinning_and_are_smooth():
    mesh, rig, motion, (v, t) = bar_scene()
    si, sw = bnd.tet_skin_weights(v, mesh.vertices, rig, t)
    assert np.allclose(sw.sum(1), 1) and (sw >= 0).all()
    mats = bnd.skinning_mats(rig, motion)
    xs = bnd.skinned(v, si, sw, mats)
    ys = kin.motion_vertices(rig, motion, mesh.vertices)  # mesh vertices == tet vertices here
    hull = np.unique(mesh.faces)  # hull vertices take the surface weights exactly
    assert np.abs(xs.numpy()[:, hull] - ys[:, hull]).max() < 1e-5
    assert np.abs(xs.numpy() - ys).max() < 0.01  # interior: harmonic, close to the clip ramp
    # interior (harmonic) weights of a bar depend on height only, like the surface ones
    W = np.zeros((len(v), 2))
    np.put_along_axis(W, si, sw, 1)
    inner = (np.abs(v[:, 0]) < 0.04) & (np.abs(v[:, 1]) < 0.04)
    expected = np.clip((v[:, 2] - 0.1) / 0.2, 0, 1)
    assert np.abs(W[inner, 1] - expected[inner]).max() < 0.1
