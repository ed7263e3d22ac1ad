"""A 1M+ face mesh (the demo horse, midpoint-subdivided 5 times: 2.2M faces): the rig is solved on a
decimated proxy with a notice, and rig / perceive / one render each finish within a time budget.
(The quick over-threshold case with a lowered rig.max_faces is in test_bad_inputs.py.)"""
from __future__ import annotations

import time

import numpy as np
import pytest
from robustness_kit import tiny_config

BUDGET_S = {"rig": 240.0, "perceive": 240.0, "render": 60.0}


@pytest.mark.slow
def test_million_face_mesh_rig_perceive_render(demo):
    import trimesh

    from animamimic_addon import pipeline
    from animamimic_addon.perceive import reference as reference_mod
    from animamimic_addon.records import Frames, Mesh
    from animamimic_addon.render.clips import render_frames
    from animamimic_addon.rig import make_rig

    mesh, fr, cam = demo
    V, F = mesh.vertices.astype(np.float64), mesh.faces
    for _ in range(5):
        V, F = trimesh.remesh.subdivide(V, F)
    big = Mesh(V.astype(np.float32), F.astype(np.int64), name="big")
    assert len(big.faces) > 1_000_000
    cfg = tiny_config(rig__time_budget_s=BUDGET_S["rig"])
    seconds = {}

    t = time.perf_counter()
    rig = make_rig(big, cfg.rig)
    seconds["rig"] = time.perf_counter() - t
    rig.validate(big.n_vertices)
    assert rig.meta["proxy_vertices"] < big.n_vertices / 10

    fr2, cam2 = pipeline.working_frames(Frames(fr.images[:2], fr.fps, fr.paths[:2]), cam, cfg.render.resolution)
    t = time.perf_counter()
    ref = reference_mod.process(fr2, big, cam2, cfg.perceive, None, None)
    seconds["perceive"] = time.perf_counter() - t
    assert ref.masks.shape[0] == 2

    t = time.perf_counter()
    imgs, _ = render_frames(big.vertices[None], big, cam2, "cpu")
    seconds["render"] = time.perf_counter() - t
    assert np.isfinite(imgs).all()
    print("1M-face timings (s):", {k: round(v, 1) for k, v in seconds.items()}, "faces", len(big.faces))
    for k, v in seconds.items():
        assert v < BUDGET_S[k], (k, v)
