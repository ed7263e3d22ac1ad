"""Forward kinematics by tree depth level equals the joint-by-joint product, values and gradients."""
import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin


def _fk_per_joint(parents, rest_local, R, t, root=None):
    local = rest_local @ kin.compose(R, t)
    out = []
    for j, p in enumerate(parents):
        if p < 0:
            out.append(local[..., j, :, :] if root is None else root @ local[..., j, :, :])
        else:
            out.append(out[p] @ local[..., j, :, :])
    return torch.stack(out, dim=-3)


def _random_tree(n, seed):
    rng = np.random.default_rng(seed)
    parents = [-1] + [int(rng.integers(0, j)) for j in range(1, n)]
    parents[n // 2] = -1  # a second root
    return parents


@pytest.mark.parametrize("with_root", [False, True])
def test_fk_levels_match_joint_by_joint(with_root):
    torch.manual_seed(0)
    parents = _random_tree(23, 1)
    J = len(parents)
    rest_local = kin.compose(kin.axis_angle_to_matrix(torch.randn(J, 3, dtype=torch.float64)),
                             torch.randn(J, 3, dtype=torch.float64))
    aa = torch.randn(5, J, 3, dtype=torch.float64, requires_grad=True)
    t = torch.randn(5, J, 3, dtype=torch.float64, requires_grad=True)
    root = kin.compose(kin.axis_angle_to_matrix(torch.randn(5, 3, dtype=torch.float64)),
                       torch.randn(5, 3, dtype=torch.float64)) if with_root else None
    R = kin.axis_angle_to_matrix(aa)
    G = kin.forward_kinematics(parents, rest_local, R, t, root=root)
    G_ref = _fk_per_joint(parents, rest_local, R, t, root=root)
    assert torch.allclose(G, G_ref, atol=1e-12)
    w = torch.randn_like(G)
    ga = torch.autograd.grad((G * w).sum(), (aa, t), retain_graph=True)
    gr = torch.autograd.grad((G_ref * w).sum(), (aa, t))
    for a, b in zip(ga, gr):
        assert torch.allclose(a, b, atol=1e-10)


def test_depth_levels_and_bad_parents():
    levels = kin.depth_levels([-1, 0, 1, 0, -1, 4])
    assert [lv[0].tolist() for lv in levels] == [[0, 4], [1, 3, 5], [2]]
    assert levels[1][1].tolist() == [0, 0, 4]
    with pytest.raises(ValueError):
        kin.depth_levels([-1, 2, 0])


def test_numpy_rotation_helpers_match_scipy():
    """Quaternion conversions, slerp (either quaternion sign) and the nearest rotation, against scipy."""
    from scipy.spatial.transform import Rotation, Slerp

    rots = Rotation.random(40, random_state=3)
    R = rots.as_matrix()
    q = kin.matrix_to_quaternion(R)
    np.testing.assert_allclose(kin.quaternion_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(np.abs(q[:, [1, 2, 3, 0]]), np.abs(rots.as_quat()), atol=1e-12)  # scipy: xyzw
    ref = Slerp([0, 1], Rotation.concatenate([rots[0], rots[1]]))([0.3]).as_matrix()[0]
    for sign in (1.0, -1.0):
        got = kin.quaternion_to_matrix(kin.slerp(q[0], sign * q[1], 0.3))
        np.testing.assert_allclose(got, ref, atol=1e-12)
    S = R * np.array([2.0, 0.5, 3.0])  # scaled columns: the polar rotation is R
    np.testing.assert_allclose(kin.nearest_rotation(S), R, atol=1e-12)
    mirrored = R * np.array([1.0, 1.0, -1.0])
    assert np.allclose(np.linalg.det(kin.nearest_rotation(mirrored)), 1.0)
    flips = kin.quaternion_continuity(q[:, None] * np.where(np.arange(40) % 2, -1.0, 1.0)[:, None, None])
    assert ((flips[1:, 0] * flips[:-1, 0]).sum(-1) >= 0).all()


def test_rotation_helpers_live_in_kinematics_only():
    """No other engine, operator or panel module defines a quaternion, slerp, Rodrigues or polar-rotation helper."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    names = {"slerp", "quat_to_matrix", "quaternion_to_matrix", "matrix_to_quaternion", "polar_rotation",
             "rotation_part", "nearest_rotation", "axis_angle_matrix", "axis_angle_to_matrix", "quaternion_continuity"}
    found = []
    for d in ("animamimic_addon", "ops", "panels"):
        for f in (root / d).rglob("*.py"):
            if f.name == "kinematics.py" and f.parent.name == "animamimic_addon":
                continue
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.FunctionDef) and node.name in names:
                    found.append(f"{f.relative_to(root)}:{node.name}")
    assert found == []
