"""Articulation model from rig geometry (rig/articulation.py) and its bounded reparametrisation (fit/params.py)."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import creature  # noqa: E402

from animamimic_addon import kinematics as kin  # noqa: E402
from animamimic_addon.fit.config import ArticulationConfig  # noqa: E402
from animamimic_addon.fit.params import init_params, params_from_motion  # noqa: E402
from animamimic_addon.records import Mesh, Motion, Rig  # noqa: E402
from animamimic_addon.rig.articulation import chains_of, classify  # noqa: E402

LEGS = creature.PARTS[1:5]


def quadruped():
    """The procedural quadruped's mesh and a hand-made rig: root, 2 spine, 4 legs x 3 joints, neck 2, tail 2."""
    tm = creature.soup(drop=0.0)
    V = np.asarray(tm.vertices, np.float32)
    heads, parents = [(0.0, 0.0, 0.6)], [-1]
    for x in (0.2, 0.35):  # spine toward the front
        heads.append((x, 0.0, 0.6))
        parents.append(len(heads) - 2)
    for a, b, _ in LEGS:
        a, b = np.asarray(a), np.asarray(b)
        par = 2 if a[0] > 0 else 0
        for k, f in enumerate((0.0, 0.45, 0.85)):
            heads.append(tuple(a + f * (b - a)))
            parents.append(par if k == 0 else len(heads) - 2)
    for p in ((0.45, 0.0, 0.7), (0.6, 0.0, 0.9)):  # neck from the front spine joint
        heads.append(p)
        parents.append(2 if p[0] < 0.5 else len(heads) - 2)
    for p in ((-0.45, 0.0, 0.62), (-0.7, 0.0, 0.67)):  # tail from the root
        heads.append(p)
        parents.append(0 if p[0] > -0.5 else len(heads) - 2)
    H = np.asarray(heads, np.float32)
    J = len(H)
    rest = np.tile(np.eye(4, dtype=np.float32), (J, 1, 1))
    rest[:, :3, 3] = H
    own = np.argmin(np.linalg.norm(V[:, None] - H[None], axis=-1), 1)  # nearest joint skins each vertex
    rig = Rig([f"j{j}" for j in range(J)], np.asarray(parents), rest, own[:, None], np.ones((len(V), 1), np.float32))
    return Mesh(V, np.asarray(tm.faces)), rig


@pytest.fixture(scope="module")
def quad():
    mesh, rig = quadruped()
    return mesh, rig, classify(rig, mesh.vertices, np.array([0.0, 1.0, 0.0]), ArticulationConfig())


def test_chains_split_at_branchings():
    parents = np.array([-1, 0, 1, 1, 3, 0])
    assert chains_of(parents) == [[1], [2], [3, 4], [5]]


def test_quadruped_legs_feet_twins(quad):
    mesh, rig, art = quad
    legs = [ch for ch, k in art.chains if k == "leg"]
    assert len(legs) == 4 and all(len(ch) == 3 for ch in legs)
    assert len(art.feet) == 4  # every leg ends on the rest ground
    assert sorted(art.kinds).count("limb_upper") == 4 and sorted(art.kinds).count("limb_hinge") == 8
    assert art.kinds[0] == "root" and all(art.kinds[j] == "body" for j in (1, 2, 15, 16, 17, 18))
    heads = rig.heads
    for a, b in art.twins.items():  # twins: the same leg across the plane y = 0
        ea, eb = heads[art.chains[a][0][-1]], heads[art.chains[b][0][-1]]
        assert abs(ea[0] - eb[0]) < 1e-6 and abs(ea[1] + eb[1]) < 1e-6
    assert len(art.twins) == 4
    # a hinge's axis is the left-right axis (legs are vertical, rest frames are the identity)
    for j, k in enumerate(art.kinds):
        if k == "limb_hinge":
            assert abs(abs(art.basis[j][:, 0] @ np.array([0.0, 1.0, 0.0])) - 1) < 1e-6
            assert art.limits[j, 1] == 0 and art.limits[j, 2] == 0


def test_no_mirror_plane_no_limbs(quad):
    mesh, rig, _ = quad
    art = classify(rig, mesh.vertices, None, ArticulationConfig())
    # no limbs: a limbless body moves by bending its whole length, so its joints are not bounded
    assert all(k in ("root", "free") for k in art.kinds) and not art.feet and not art.twins
    assert not np.isfinite(art.limits).all(axis=1).any()
    with_legs = classify(rig, mesh.vertices, np.array([0.0, 1.0, 0.0]), ArticulationConfig())
    assert "body" in with_legs.kinds  # the same spine carried by legs bends a bounded angle per segment


def test_feet_only_on_the_rest_ground(quad):
    mesh, rig, _ = quad
    V = mesh.vertices.copy()
    lifted = V[:, 0] > 0.2  # raise the front half (front legs lifted off the ground)
    V[lifted, 2] += 0.1
    art = classify(rig, V, np.array([0.0, 1.0, 0.0]), ArticulationConfig())
    assert len(art.feet) == 2


def test_hinge_cannot_twist_and_angles_stay_bounded(quad):
    mesh, rig, art = quad
    cfg = ArticulationConfig()
    p = init_params(3, rig.n_joints, articulation=art)
    assert p.bounded is not None and torch.allclose(p.rotations(), torch.eye(3).expand(3, rig.n_joints, 3, 3))
    with torch.no_grad():
        p.bounded.u.copy_(torch.randn_like(p.bounded.u) * 5.0)  # far past every limit
        p.rot6d.copy_(torch.randn_like(p.rot6d))
    R = p.rotations().detach().double()
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(R.reshape(-1, 3, 3).numpy()).as_rotvec().reshape(3, rig.n_joints, 3)
    for j, k in enumerate(art.kinds):
        a = np.einsum("ba,tb->ta", art.basis[j], rv[:, j])  # angles about the joint's basis axes
        if k == "limb_hinge":
            assert np.abs(a[:, 1:]).max() < 1e-5  # one angle: no twist, no abduction
            assert np.abs(a[:, 0]).max() <= math.radians(cfg.flex_deg) + 1e-5
        elif k == "limb_upper":
            assert np.abs(a[:, 1]).max() <= math.radians(cfg.upper_twist_deg) + 1e-5
            assert np.abs(a[:, 2]).max() <= math.radians(cfg.upper_abduction_deg) + 1e-5
        elif k == "body":
            assert np.abs(a[:, 1]).max() <= math.radians(cfg.body_twist_deg) + 1e-5
    root = np.linalg.norm(rv[:, 0], axis=-1)
    assert root.max() > 0.1  # the root keeps its free 6D rotation


def test_warm_start_keeps_bounded_rotations(quad):
    mesh, rig, art = quad
    T, J = 4, rig.n_joints
    aa = np.zeros((T, J, 3), np.float32)
    for j, k in enumerate(art.kinds):
        if k == "limb_hinge":
            aa[:, j] = np.linspace(0.1, 0.8, T)[:, None] * art.basis[j][:, 0]
    R = kin.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    m = Motion(24.0, R, np.zeros((T, J, 3), np.float32), names=rig.names)
    p = params_from_motion(m, rig=rig, articulation=art)
    assert torch.allclose(p.rotations(), torch.as_tensor(R), atol=1e-5)
