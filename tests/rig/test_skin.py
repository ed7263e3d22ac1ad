"""Bone-heat skinning pieces: fallbacks, truncation, proxy transfer, winding voxels."""
import numpy as np
import trimesh

from animamimic_addon.rig.skin import heat_weights, skin_mesh, top_k, transfer
from animamimic_addon.rig.voxels import voxelize


def test_hidden_component_falls_back_to_nearest_bone():
    """Sphere B sees no bone (sphere A's surface hides the bone inside A): no singular system."""
    a = trimesh.creation.icosphere(2, radius=0.5)
    b = trimesh.creation.icosphere(2, radius=0.2)
    b.apply_translation([1.5, 0, 0])
    m = trimesh.util.concatenate([a, b])
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    owner = np.array([0, 1])
    A = np.array([[-0.3, 0, 0], [0.0, 0, 0]])
    B = np.array([[0.0, 0, 0], [0.3, 0, 0]])
    W = heat_weights(V, F, owner, A, B, 2)
    assert np.isfinite(W).all() and np.allclose(W.sum(1), 1)
    inB = np.arange(len(V)) >= len(a.vertices)
    assert (W[inB, 1] > 0.9).all()  # joint 1's segment ends nearest to sphere B
    # A's left half belongs to joint 0, right half to joint 1
    assert W[~inB][V[~inB, 0] < -0.3, 0].min() > 0.6
    assert W[~inB][V[~inB, 0] > 0.3, 1].min() > 0.6


def test_top_k_drops_small_and_renormalises():
    W = np.array([[0.5, 0.3, 0.1, 0.05, 0.03, 0.02], [0.01] * 5 + [0.95], [1 / 6] * 6])
    idx, w = top_k(W, 4, 0.025)
    assert idx.shape == (3, 4) and np.allclose(w.sum(1), 1)
    assert set(idx[0]) == {0, 1, 2, 3} and w[0, 0] > w[0, 1]
    assert w[1, 0] == 1.0 and idx[1, 0] == 5  # the 0.01s are dropped
    assert (w[2] > 0).sum() == 4


def test_transfer_barycentric_exact_on_linear_field():
    src = trimesh.creation.icosphere(2)
    Vs = np.asarray(src.vertices)
    W = np.stack([Vs[:, 0] + 2, np.full(len(Vs), 1.0)], 1)
    W = W / W.sum(1, keepdims=True)
    P = trimesh.sample.sample_surface(src, 200, seed=0)[0]
    Wt = transfer(Vs, np.asarray(src.faces), W, P)
    assert np.allclose(Wt.sum(1), 1)
    assert np.abs(Wt - W[np.argmin(np.linalg.norm(P[:, None] - Vs[None], axis=2), 1)]).max() < 0.1


def test_proxy_path_matches_full_resolution():
    m = trimesh.creation.capsule(height=2.0, radius=0.3, count=[48, 64])
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    heads = np.array([[0, 0, -1.0], [0, 0, 0.0], [0, 0, 1.0]])
    parents = np.array([-1, 0, 1])
    tails = np.array([[0, 0, 0.0], [0, 0, 1.0], [0, 0, 1.2]])
    i_full, w_full, _ = skin_mesh(V, F, heads, parents, tails, max_faces=10 ** 9)
    i_prox, w_prox, st = skin_mesh(V, F, heads, parents, tails, max_faces=len(F) // 4)
    assert st["proxy_vertices"] < len(V)
    Wf = np.zeros((len(V), 3))
    Wp = np.zeros((len(V), 3))
    np.add.at(Wf, (np.arange(len(V))[:, None].repeat(4, 1), i_full), w_full)
    np.add.at(Wp, (np.arange(len(V))[:, None].repeat(4, 1), i_prox), w_prox)
    assert np.abs(Wf - Wp).sum(1).mean() < 0.05


def test_winding_voxels_flipped_and_open():
    box = trimesh.creation.box([1, 1, 1])
    flipped = trimesh.Trimesh(box.vertices, box.faces[:, ::-1])  # inside-out: w = -1
    g1 = voxelize(np.asarray(box.vertices), np.asarray(box.faces), 1 / 40)
    g2 = voxelize(np.asarray(flipped.vertices), np.asarray(flipped.faces), 1 / 40)
    assert g1.inside.sum() > 0 and g1.n_shell == 0
    assert abs(int(g1.inside.sum()) - int(g2.inside.sum())) <= 1e-3 * g1.inside.sum()  # voxels on the surface
    # a box with one face missing still has its inside (|w| > 0.5 for most of it)
    holed = trimesh.Trimesh(box.vertices, box.faces[2:])
    g3 = voxelize(np.asarray(holed.vertices), np.asarray(holed.faces), 1 / 40)
    assert g3.inside.sum() > 0.7 * g1.inside.sum()
    assert g1.dist.max() > 5  # distance field in voxels
