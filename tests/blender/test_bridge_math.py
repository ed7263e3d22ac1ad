"""Pure-numpy conversion math of the bridge (animamimic_addon/io/blender_math.py); runs without bpy."""
from __future__ import annotations

import numpy as np

try:  # inside the Blender test package the engine is reached through the alias
    from animamimic.animamimic_addon import kinematics as kin
    from animamimic.animamimic_addon.io import blender_math as bm
except ImportError:  # no bpy: the module itself needs no Blender
    from animamimic_addon import kinematics as kin
    from animamimic_addon.io import blender_math as bm


def _rot(rng, n):
    return kin.quaternion_to_matrix(rng.normal(size=(n, 4)))


def _fk(parents, local):
    out = np.empty_like(local)
    for j, p in enumerate(parents):
        out[..., j, :, :] = local[..., j, :, :] if p < 0 else out[..., p, :, :] @ local[..., j, :, :]
    return out


def test_basis_conjugation_reproduces_engine_skinning():
    """With X = D M inv(D), Blender's pose (P_j = P_p inv(B_p) B_j X_j, skinning A P inv(B) inv(A))
    equals the engine's (G_j = G_p inv(E_p) E_j M_j, skinning G inv(E)), for any rest orientations
    and an armature object with rotation, translation and uniform scale."""
    rng = np.random.default_rng(0)
    J, T = 6, 4
    parents = np.array([-1, 0, 1, 1, 3, -1])
    E = bm.rigid(_rot(rng, J), rng.normal(size=(J, 3)))
    heads = rng.normal(size=(J, 3))
    B = bm.bone_matrix(heads, heads + rng.normal(size=(J, 3)), rng.uniform(-3, 3, J))
    A = bm.rigid(_rot(rng, 1)[0] * 2.5, rng.normal(size=3))
    M = bm.rigid(_rot(rng, T * J).reshape(T, J, 3, 3), rng.normal(size=(T, J, 3)))
    D = bm.rest_offset(A[None] @ B, E)
    X = bm.basis_from_motion(M[..., :3, :3], M[..., :3, 3], D)
    # engine
    Er = E.copy()
    Er[parents >= 0] = np.linalg.inv(E[parents[parents >= 0]]) @ E[parents >= 0]
    G = _fk(parents, Er[None] @ M)
    S_engine = G @ np.linalg.inv(E)[None]
    # Blender
    Bl = B.copy()
    Bl[parents >= 0] = np.linalg.inv(B[parents[parents >= 0]]) @ B[parents >= 0]
    P = _fk(parents, Bl[None] @ X)
    S_blender = A[None, None] @ P @ np.linalg.inv(B)[None] @ np.linalg.inv(A)[None, None]
    assert np.abs(S_engine - S_blender).max() < 1e-9
    R, t = bm.motion_from_basis(X, D)
    assert np.allclose(R, M[..., :3, :3]) and np.allclose(t, M[..., :3, 3])
    # and the identity conjugation is wrong whenever the frames differ (the test can fail)
    P_wrong = _fk(parents, Bl[None] @ M)
    S_wrong = A[None, None] @ P_wrong @ np.linalg.inv(B)[None] @ np.linalg.inv(A)[None, None]
    assert np.abs(S_wrong - S_engine).max() > 1e-2


def test_quaternions_decompose_and_continuity():
    rng = np.random.default_rng(1)
    R = _rot(rng, 200)
    q = kin.matrix_to_quaternion(R)
    assert np.allclose(np.linalg.norm(q, axis=1), 1) and (q[:, 0] >= 0).all()
    assert np.allclose(kin.quaternion_to_matrix(q), R, atol=1e-12)
    # near-180-degree rotations take the other branches of Shepperd's method
    for axis in np.eye(3):
        Rx = kin.quaternion_to_matrix(np.r_[1e-9, axis][None])
        assert np.allclose(kin.quaternion_to_matrix(kin.matrix_to_quaternion(Rx)), Rx)
    X = bm.compose_loc_quat_scale(rng.normal(size=(7, 3)), rng.normal(size=(7, 4)), rng.uniform(0.3, 3, (7, 3)))
    loc, quat, scale = bm.decompose(X)
    assert np.allclose(bm.compose_loc_quat_scale(loc, quat, scale), X)
    qs = np.tile(q[:1], (5, 1))
    qs[1::2] *= -1
    c = kin.quaternion_continuity(qs[:, None])[:, 0]
    assert ((c * c[:1]).sum(1) > 0).all() and np.allclose(np.abs(c), np.abs(qs))


def test_orthonormalize_and_transforms():
    rng = np.random.default_rng(2)
    R = _rot(rng, 5)
    M = bm.rigid(R * 3.0, rng.normal(size=(5, 3)))
    O = bm.orthonormalize(M)
    assert np.allclose(O[:, :3, :3], R) and np.allclose(O[:, :3, 3], M[:, :3, 3])
    mirrored = M.copy()
    mirrored[:, :3, 0] *= -1
    assert np.allclose(np.linalg.det(bm.orthonormalize(mirrored)[:, :3, :3]), 1.0)
    p = rng.normal(size=(10, 3))
    assert np.allclose(bm.transform_points(M[0], p), (M[0] @ np.c_[p, np.ones(10)].T).T[:, :3])
    n = bm.transform_normals(M[0], np.array([[0, 0, 1.0]]))
    assert np.allclose(np.linalg.norm(n), 1)


def test_bone_frames():
    d = np.array([[0, 1, 0], [0, -1, 0], [1, 0, 0], [0.3, -0.9, 0.1]], np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = bm.rotation_y_to(d)
    assert np.allclose(R[:, :, 1], d) and np.allclose(np.linalg.det(R), 1)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3))
    heads = np.zeros((4, 3))
    B = bm.bone_matrix(heads, d, np.full(4, 0.7))
    assert np.allclose(B[:, :3, 1], d)


def test_default_tails():
    rest = np.tile(np.eye(4), (4, 1, 1))
    rest[:, :3, 3] = [[0, 0, 0], [0, 0, 1], [1, 0, 2], [-1, 0, 2]]
    parents = np.array([-1, 0, 1, 1])
    tails = bm.default_tails(rest, parents, 1e-3)
    assert np.allclose(tails[0], [0, 0, 1])  # single child
    assert np.allclose(tails[1], [0, 0, 2])  # mean of two children
    assert np.allclose(tails[2], rest[2, :3, 3] + 0.5 * (rest[2, :3, 3] - rest[1, :3, 3]))  # leaf: extrude
    assert (np.linalg.norm(tails - rest[:, :3, 3], axis=1) >= 1e-3).all()
    lone = bm.default_tails(np.eye(4)[None], np.array([-1]), 0.1)
    assert np.allclose(lone[0], [0, 0.1, 0])  # lone root: along its rest Y


def test_connected_components_against_union_find():
    rng = np.random.default_rng(3)
    n = 500
    edges = rng.integers(0, n, size=(380, 2))
    labels = bm.connected_components(n, edges)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a
    for a, b in edges:
        parent[find(a)] = find(b)
    roots = np.array([find(i) for i in range(n)])
    # same partition
    assert len(np.unique(labels)) == len(np.unique(roots))
    pairs = set(zip(labels.tolist(), roots.tolist()))
    assert len(pairs) == len(np.unique(labels))
    chain = np.c_[np.arange(9999), np.arange(1, 10000)]  # long path: pointer jumping keeps it fast
    assert (bm.connected_components(10000, chain[::-1]) == 0).all()


def test_srgb_and_blend_skinning():
    assert np.allclose(bm.linear_to_srgb(np.array([0.0, 1.0, 0.0031308])), [0.0, 1.0, 0.0031308 * 12.92])
    assert abs(float(bm.linear_to_srgb(np.array(0.214))) - 0.5) < 1e-3
    rng = np.random.default_rng(4)
    mats = bm.rigid(_rot(rng, 3), rng.normal(size=(3, 3)))
    pts = rng.normal(size=(5, 3))
    idx = np.array([[0, 1]] * 5)
    w = np.array([[0.25, 0.75]] * 5)
    Av, out = bm.blend_skinning(pts, mats, idx, w)
    manual = 0.25 * bm.transform_points(mats[0], pts) + 0.75 * bm.transform_points(mats[1], pts)
    assert np.allclose(out, manual) and np.allclose(Av[0], 0.25 * mats[0, :3, :3] + 0.75 * mats[1, :3, :3])
