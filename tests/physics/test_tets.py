import os

import numpy as np
import pytest
import trimesh

from animamimic_addon.errors import InputError
from animamimic_addon.physics import tets as tetmod
from animamimic_addon.records import Mesh


@pytest.fixture(scope="module")
def sphere_tets(tmp_path_factory):
    s = trimesh.creation.icosphere(2, radius=0.5)
    mesh = Mesh(s.vertices, s.faces, name="sphere")
    cwd = tmp_path_factory.mktemp("cwd")
    old = os.getcwd()
    os.chdir(cwd)
    try:
        tv, tt = tetmod.tetrahedralize(mesh, 0.15)
    finally:
        os.chdir(old)
    return mesh, tv, tt, cwd


def test_box_tets_positive_and_fill_the_box():
    v, t = tetmod.box_tets((3, 2, 4), (0, 0, 0), (0.3, 0.2, 0.4))
    vol = tetmod.tet_volumes(v, t)
    assert t.shape == (3 * 2 * 4 * 6, 4)
    assert vol.min() > 0
    assert np.isclose(vol.sum(), 0.3 * 0.2 * 0.4)
    f = tetmod.boundary_faces(t)
    assert len(f) == 2 * 2 * (3 * 2 + 2 * 4 + 3 * 4)  # two triangles per boundary square


def test_tetrahedralize_positive_volumes_and_clean_cwd(sphere_tets):
    mesh, tv, tt, cwd = sphere_tets
    vol = tetmod.tet_volumes(tv, tt)
    assert len(tt) > 50 and vol.min() > 0
    sphere_vol = trimesh.Trimesh(mesh.vertices, mesh.faces).volume
    assert abs(vol.sum() - sphere_vol) < 0.05 * sphere_vol
    assert np.unique(tt).size == len(tv)  # no unreferenced vertices
    assert os.listdir(cwd) == []  # fTetWild's __tracked_surface.stl went to a temp dir


def test_embedding_reproduces_surface_at_rest(sphere_tets):
    mesh, tv, tt, _ = sphere_tets
    idx, bary = tetmod.embed(mesh.vertices, tv, tt)
    assert np.allclose(bary.sum(1), 1)
    rec = tetmod.embedded_positions(tv, tt, idx, bary)
    assert np.abs(rec - mesh.vertices).max() < 1e-6 * mesh.diagonal()
    # most surface points lie in (or within fTetWild's envelope of) their tet
    assert (bary.min(1) > -0.05).mean() > 0.95


def test_embedding_finds_containing_tet():
    v, t = tetmod.box_tets((3, 3, 3))
    rng = np.random.default_rng(0)
    p = rng.uniform(0.01, 0.99, (200, 3))
    idx, bary = tetmod.embed(p, v, t)
    assert bary.min() > -1e-9  # inside the box: every point has a containing tet
    assert np.abs(tetmod.embedded_positions(v, t, idx, bary) - p).max() < 1e-12


def test_tetrahedralize_rejects_bad_input():
    with pytest.raises(InputError, match="at least 4"):
        tetmod.tetrahedralize(Mesh(np.eye(3), np.array([[0, 1, 2]])), 0.1)
    s = trimesh.creation.box()
    v = np.array(s.vertices)
    v[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        tetmod.tetrahedralize(Mesh(v, s.faces), 0.1)


def test_a_wider_envelope_needs_fewer_tets_for_many_small_pieces():
    # twenty small spheres (a generated mesh of loose pieces): a tight envelope resolves each in small tets
    parts = [trimesh.creation.icosphere(2, radius=0.03).apply_translation((0.1 * (i % 5), 0.1 * (i // 5), 0.0))
             for i in range(20)]
    s = trimesh.util.concatenate(parts)
    mesh = Mesh(s.vertices, s.faces, name="pieces")
    tight = tetmod.tetrahedralize(mesh, 0.12, envelope=1e-3)[1]
    wide = tetmod.tetrahedralize(mesh, 0.12, envelope=1e-2)[1]
    assert len(wide) < 0.5 * len(tight), (len(wide), len(tight))
    with pytest.raises(InputError, match="envelope"):
        tetmod.tetrahedralize(mesh, 0.12, envelope=0.0)
