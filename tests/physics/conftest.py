"""Small synthetic scenes for the physics tests: a two-bone bar on a regular tet grid."""
import numpy as np
import pytest
import torch

from animamimic_addon import kinematics as kin
from animamimic_addon.physics import tets as tetmod
from animamimic_addon.records import Mesh, Motion, Rig


def bar_scene(shape=(2, 2, 8), n_frames=10, bend=0.6, shift=0.1):
    """(mesh, rig, motion, (tet_verts, tets)): a 0.1 x 0.1 x 0.4 m bar, two bones along +Z."""
    v, t = tetmod.box_tets(shape, (-0.05, -0.05, 0.0), (0.05, 0.05, 0.4))
    mesh = Mesh(v.astype(np.float32), tetmod.boundary_faces(t), name="bar")
    rest = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    rest[1, 2, 3] = 0.2
    w = np.clip((v[:, 2] - 0.1) / 0.2, 0, 1)
    rig = Rig(["a", "b"], [-1, 0], rest, np.stack([np.zeros(len(v), int), np.ones(len(v), int)], 1),
              np.stack([1 - w, w], 1), tails=np.array([[0, 0, 0.2], [0, 0, 0.4]], np.float32))
    ang = bend * np.sin(np.linspace(0, np.pi, n_frames))
    R = np.tile(np.eye(3, dtype=np.float32), (n_frames, 2, 1, 1))
    aa = torch.tensor(np.stack([ang, 0 * ang, 0 * ang], 1), dtype=torch.float32)
    R[:, 1] = kin.axis_angle_to_matrix(aa).numpy()
    tr = np.zeros((n_frames, 2, 3), np.float32)
    tr[:, 0, 0] = shift * np.sin(np.linspace(0, 2 * np.pi, n_frames))
    return mesh, rig, Motion(24.0, R, tr, names=["a", "b"]), (v, t)


@pytest.fixture
def bar():
    return bar_scene()
