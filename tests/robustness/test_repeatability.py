"""Identical input gives identical output: the tet mesh (fTetWild is non-deterministic, even on one thread)
comes from a content-hashed cache, so stage 2's result and its keep decision repeat exactly."""
from __future__ import annotations

import numpy as np
import torch

from animamimic_addon.physics import stage2, tets
from animamimic_addon.physics.config import Stage2Config
from animamimic_addon.records import Mesh


def _bar_surface():
    v, t = tets.box_tets((2, 2, 6), (-0.05, -0.05, 0.0), (0.05, 0.05, 0.4))
    f = tets.boundary_faces(t)
    used = np.unique(f)
    remap = -np.ones(len(v), np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(v[used].astype(np.float32), remap[f], name="bar")


def test_tet_mesh_is_identical_for_identical_input(tmp_path, monkeypatch):
    monkeypatch.setenv("ANIMAMIMIC_TET_CACHE", str(tmp_path / "tets"))
    mesh = _bar_surface()
    a = tets.tetrahedralize(mesh, 0.15, threads=1)
    b = tets.tetrahedralize(mesh, 0.15, threads=1)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert len(list((tmp_path / "tets").glob("tets-*.npz"))) == 1
    tets.tetrahedralize(mesh, 0.2, threads=1)  # another setting: another entry, never the stale one
    assert len(list((tmp_path / "tets").glob("tets-*.npz"))) == 2


def test_a_surface_a_rounding_away_uses_the_same_entry_and_a_moved_one_does_not(tmp_path, monkeypatch):
    """A cache filled on one machine serves another, whose loader rounds a few coordinates differently."""
    monkeypatch.setenv("ANIMAMIMIC_TET_CACHE", str(tmp_path))
    mesh = _bar_surface()
    a = tets.tetrahedralize(mesh, 0.2, threads=1)
    V = mesh.vertices.copy()
    V[::3] = np.nextafter(V[::3], np.float32(np.inf))  # a last-bit difference in a third of the vertices
    b = tets.tetrahedralize(Mesh(V, mesh.faces, name="bar"), 0.2, threads=1)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert len(list(tmp_path.glob("tets-*.npz"))) == 1
    moved = mesh.vertices + np.float32(0.01)  # another surface: its own entry
    tets.tetrahedralize(Mesh(moved, mesh.faces, name="bar"), 0.2, threads=1)
    assert len(list(tmp_path.glob("tets-*.npz"))) == 2


def test_damaged_cache_entry_is_recomputed(tmp_path, monkeypatch):
    monkeypatch.setenv("ANIMAMIMIC_TET_CACHE", str(tmp_path))
    mesh = _bar_surface()
    tv, tt = tets.tetrahedralize(mesh, 0.2, threads=1)
    (entry,) = tmp_path.glob("tets-*.npz")
    np.savez(entry, verts=tv, tets=tt[:, ::-1], source=mesh.vertices)  # inverted tets: must not be used
    tv2, tt2 = tets.tetrahedralize(mesh, 0.2, threads=1)
    assert np.all(tets.tet_volumes(tv2, tt2) > 0)


def test_stage2_result_and_keep_decision_repeat(tmp_path, monkeypatch):
    monkeypatch.setenv("ANIMAMIMIC_TET_CACHE", str(tmp_path))
    import importlib.util
    import sys
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "physics_conftest_bar", Path(__file__).resolve().parents[1] / "physics" / "conftest.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, mod)
    spec.loader.exec_module(mod)
    mesh, rig, motion, _ = mod.bar_scene(shape=(2, 2, 6), n_frames=4)
    cfg = Stage2Config(levels=1, fit_iterations=1, global_search=2, reference_size=0.0, edge_length_fac=0.2,
                       youngs=2e4)
    target = torch.as_tensor(mesh.vertices)[None].repeat(motion.n_frames, 1, 1) * 1.001

    def loss(verts, fi):
        return 1e4 * ((verts - target[fi]) ** 2).sum(-1).mean()

    runs = [stage2.refine(mesh, rig, motion, loss, cfg) for _ in range(2)]
    (vm1, r1), (vm2, r2) = runs
    assert r1["improved"] == r2["improved"]
    assert r1["loss_final"] == r2["loss_final"]
    np.testing.assert_array_equal(vm1.positions, vm2.positions)
