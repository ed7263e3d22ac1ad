"""Optimisation NaN/Inf guards: a non-finite loss or gradient injected into stage 1 / stage 2 is
rejected (parameters kept), the learning rate halved and a warning reported; the result stays
finite and is bit-identical across two CPU runs with the same seed."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
from robustness_kit import tiny_config

from animamimic_addon.fit import stage1
from animamimic_addon.fit.losses import VertexLoss


class Poisoned:
    """A VertexLoss whose ``bad`` calls (0-based) give a NaN loss ('loss') or a NaN gradient ('grad')."""

    def __init__(self, inner, bad: dict):
        self.inner, self.bad, self.calls = inner, bad, 0

    def __getattr__(self, k):
        return getattr(self.inner, k)

    def __call__(self, verts, *a, **kw):
        loss, terms = self.inner(verts, *a, **kw)
        kind = self.bad.get(self.calls)
        self.calls += 1
        if kind == "loss":
            loss = loss + torch.tensor(float("nan"))
        elif kind == "grad":  # value unchanged (0), gradient 0 * inf = NaN
            loss = loss + torch.sqrt(((verts - verts.detach()) ** 2).sum())
        elif kind == "inf":
            loss = loss * torch.tensor(float("inf"))
        return loss, terms


def _fit(mesh, rig, ref, cfg, bad, monkeypatch):
    lrs = []
    real_step = torch.optim.Adam.step

    def spy(self, *a, **kw):
        lrs.append(self.param_groups[0]["lr"])
        return real_step(self, *a, **kw)

    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    loss = Poisoned(VertexLoss(mesh, ref, ref.camera, cfg, device="cpu"), bad)
    motion, rep = stage1.fit_motion(mesh, rig, ref, cfg, loss_fn=loss)
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    return motion, rep, lrs


@pytest.mark.parametrize("kind", ["loss", "grad", "inf"])
def test_stage1_rejects_non_finite_step(demo, demo_rig, reference, monkeypatch, kind):
    torch.set_num_threads(1)
    mesh = demo[0]
    cfg = tiny_config(stage1__iterations=8, stage1__pre_iterations=0, stage1__warmup=0, stage1__lr_decay=1.0)
    m0, r0, lr0 = _fit(mesh, demo_rig, reference, cfg, {}, monkeypatch)
    m1, r1, lr1 = _fit(mesh, demo_rig, reference, cfg, {3: kind}, monkeypatch)
    m2, r2, lr2 = _fit(mesh, demo_rig, reference, cfg, {3: kind}, monkeypatch)
    assert r0["rejected_steps"] == 0 and len(lr0) == 8
    assert r1["rejected_steps"] == 1
    assert any("iteration 3" in w and "rejected" in w and "lr halved" in w for w in r1["warnings"]), r1["warnings"]
    # the poisoned step was not taken, every later step ran at half the rate
    assert len(lr1) == 7
    assert lr1[:3] == pytest.approx(lr0[:3])
    assert lr1[3:] == pytest.approx([0.5 * x for x in lr0[4:]])
    if kind != "grad":  # a NaN gradient with a finite loss keeps the loss in the curve
        assert r1["loss_curve"][3] is None
    for m in (m1, m0):
        assert np.isfinite(m.rotations).all() and np.isfinite(m.translations).all()
    assert np.isfinite(r1["loss"])
    # deterministic on CPU for a seed
    np.testing.assert_array_equal(m1.rotations, m2.rotations)
    np.testing.assert_array_equal(m1.translations, m2.translations)
    assert r1["loss_curve"] == r2["loss_curve"]


def test_stage1_every_step_non_finite_stops_and_stays_finite(demo, demo_rig, reference, monkeypatch):
    mesh = demo[0]
    cfg = tiny_config(stage1__iterations=30, stage1__pre_iterations=0, stage1__max_rejects=4)
    m, rep, lrs = _fit(mesh, demo_rig, reference, cfg, {i: "loss" for i in range(100)}, monkeypatch)
    assert rep["rejected_steps"] == 4 and lrs == []
    assert any("stopped after 4 rejected" in w for w in rep["warnings"])
    assert np.isfinite(m.rotations).all() and np.isfinite(m.translations).all()


def _bar_scene():
    path = Path(__file__).resolve().parents[1] / "physics" / "conftest.py"
    spec = importlib.util.spec_from_file_location("robustness_physics_scene", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.bar_scene(n_frames=4)


@pytest.mark.parametrize("kind", ["loss", "grad"])
def test_stage2_rejects_non_finite_step(kind):
    pytest.importorskip("warp")
    from animamimic_addon import kinematics as kin
    from animamimic_addon.physics import stage2
    from animamimic_addon.physics.config import Stage2Config

    mesh, rig, motion, tet = _bar_scene()
    y = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices)).float() * 1.01
    cfg = Stage2Config(levels=1, fit_iterations=4, fit_lr=0.2, global_search=0)  # Adam steps only

    def run(bad):
        calls = [0]

        def loss(verts, fi):
            v = 1e3 * ((verts - y[fi]) ** 2).sum(-1).mean()
            calls[0] += 1
            if calls[0] - 1 in bad:  # call 0 is the skinning baseline
                if kind == "loss":
                    v = v + torch.tensor(float("nan"))
                else:  # finite loss, NaN gradient: must reach log E through the adjoint, not become 0
                    v = v + torch.sqrt(((verts - verts.detach()) ** 2).sum())
            return v

        return stage2.refine(mesh, rig, motion, loss, cfg, tet_mesh=tet)

    vm1, rep1 = run({2})
    vm2, rep2 = run({2})
    assert rep1["rejected_steps"] == 1
    assert rep1["lr_final"] == pytest.approx(0.1)
    assert any("non-finite" in w and "rejected" in w for w in rep1["warnings"]), rep1["warnings"]
    assert np.isfinite(vm1.positions).all()
    np.testing.assert_array_equal(vm1.positions, vm2.positions)
