"""Cancel and reload leave no threads and a consistent scene; Blender operators on bad input report
one ERROR line and change nothing; the bridge reads meshes in world space (modifiers, non-uniform
scale, parenting)."""
from __future__ import annotations

import importlib.util
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from robustness_kit import have_bpy, one_line, tiny_config

ROOT = Path(__file__).resolve().parents[2]


def _ours():
    return [t for t in threading.enumerate() if t.is_alive() and t.name.startswith("animamimic-")]


def _wait_stage(job, stage, it=1, timeout=240):
    t0 = time.time()
    while time.time() - t0 < timeout and not job.done:
        p = job.progress
        if p.stage == stage and p.iteration >= it:
            return p
        time.sleep(0.02)
    raise AssertionError(f"never reached {stage} {it}: {job.progress} error={job.error!r}")


# ----------------------------------------------------------------------------- engine: cancel

def test_cancel_during_stage1_leaves_no_thread_and_no_checkpoint(demo, demo_rig, tmp_path):
    from animamimic_addon import job as job_mod
    from animamimic_addon import pipeline

    mesh, fr, cam = demo
    before = {t.ident for t in threading.enumerate()}
    cfg = tiny_config(stage1__iterations=100000, stage1__pre_iterations=0)

    def work(ctx):
        return pipeline.run_pipeline(mesh, fr, cfg, camera=cam, rig=demo_rig, cache_dir=str(tmp_path), ctx=ctx,
                                     stage2_policy="never")

    job = job_mod.track(job_mod.Job(work, name="robust-cancel").start())
    _wait_stage(job, "stage1", 2)
    assert _ours()
    job.cancel()
    assert job.join(30) and job.cancelled
    assert not _ours()
    assert {t.ident for t in threading.enumerate() if t.is_alive()} <= before | {threading.get_ident()}
    assert not list((tmp_path / "checkpoints").glob("stage1-*")), "a cancelled stage must not checkpoint"
    assert job_mod.stop_all(1.0)


# ----------------------------------------------------------------------------- Blender

needs_bpy = pytest.mark.skipif(not have_bpy(), reason="needs the bpy module")


def _support():
    name = "animamimic_tests_ops_support"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "tests" / "blender" / "test_ops_support.py")
        m = importlib.util.module_from_spec(spec)
        sys.modules[name] = m
        spec.loader.exec_module(m)
    return sys.modules[name]


@pytest.fixture()
def S():
    import bpy

    s = _support()
    s.ensure_registered()
    s.clean_scene()
    yield s
    s.ops("runner").cancel_current()
    s.ensure_registered()
    bpy.context.view_layer.update()


def _snapshot():
    import bpy

    return (sorted(o.name for o in bpy.data.objects), len(bpy.data.actions), len(bpy.data.armatures),
            sorted((o.name, len(o.modifiers), len(o.vertex_groups)) for o in bpy.data.objects))


def _mesh_obj(name, verts, faces):
    import bpy

    me = bpy.data.meshes.new(name)
    me.from_pydata([tuple(map(float, v)) for v in verts], [], [tuple(f) for f in faces])
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


@needs_bpy
def test_reload_twice_with_a_pipeline_job_running(S, demo, demo_rig):
    """Unregister/register twice while stage 1 runs in a worker: the job is cancelled and joined,
    nothing is applied, no thread is left, and the add-on works again."""
    import bpy

    R = S.ops("runner")
    import importlib
    from types import SimpleNamespace

    eng = SimpleNamespace(**{n: importlib.import_module(f"animamimic.animamimic_addon.{n}")
                             for n in ("config", "pipeline", "records")})

    mesh, fr, cam = demo
    cfg = eng.config.from_dict(eng.config.to_dict(tiny_config(stage1__iterations=100000, stage1__pre_iterations=0)))
    rig = eng.records.Rig(demo_rig.names, demo_rig.parents, demo_rig.rest, demo_rig.skin_index,
                          demo_rig.skin_weight, demo_rig.tails)

    def work(ctx):
        return eng.pipeline.run_pipeline(eng.records.Mesh(mesh.vertices, mesh.faces),
                                         eng.records.Frames(fr.images, fr.fps, fr.paths), cfg,
                                         camera=eng.records.Camera(cam.K, cam.world_to_cam, cam.width, cam.height),
                                         rig=rig, ctx=ctx, stage2_policy="never")

    S.column_mesh("Keep")
    snap = _snapshot()
    applied = []
    run = R.Run(R.Plan("Robustness job", work, (), apply=lambda c, r: applied.append(r) or "applied")).start()
    _wait_stage(run.job, "stage1", 1)
    assert _ours()
    for _ in range(2):
        S.unregister()
        assert not _ours(), "unregister must stop the worker"
        S.register()
    assert run.job.done and run.job.cancelled
    assert not _ours() and applied == []
    assert _snapshot() == snap
    assert R.current_run() is None
    assert bpy.ops.animamimic.cancel.poll() is False


@needs_bpy
@pytest.mark.parametrize("case", ["no faces", "nan vertex", "not a mesh"])
def test_rig_operator_bad_mesh_reports_error_scene_unchanged(S, case):
    import bpy

    if case == "no faces":
        obj = _mesh_obj("Bad", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [])
    elif case == "nan vertex":
        obj = _mesh_obj("Bad", [(0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)],
                        [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)])
        obj.data.vertices[0].co = (float("nan"), 0.0, 0.0)
    else:
        obj = bpy.data.objects.new("Bad", None)
        bpy.context.scene.collection.objects.link(obj)
    S.select_only(obj)
    snap = _snapshot()
    try:
        res = bpy.ops.animamimic.rig()
    except RuntimeError as e:  # poll failed or the operator reported ERROR
        msg = str(e).strip()
        one_line(msg)
        if case == "not a mesh":  # refused by poll, with the reason shown on the disabled button
            assert "poll" in msg and "mesh" in S.ops("rig_ops").AMM_OT_rig.disabled_reason(bpy.context)
        else:  # reported as one ERROR line naming the mesh
            assert msg.startswith("Error:") and "'Bad'" in msg, msg
    else:
        assert res == {"CANCELLED"}
    assert not S.ops("runner").current_run()
    assert _snapshot() == snap
    assert not _ours()


@needs_bpy
def test_mesh_from_object_world_space_modifiers_scale_parent(S):
    """Evaluated mesh (a Subdivision modifier), non-uniform scale and a rotated, translated parent."""
    import bpy
    from mathutils import Matrix

    bridge = S.ops("bridge")
    obj = _mesh_obj("Box", [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)],
                    [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    parent = bpy.data.objects.new("Parent", None)
    bpy.context.scene.collection.objects.link(parent)
    parent.location = (1.0, -2.0, 0.5)
    parent.rotation_euler = (0.3, -0.2, 0.9)
    obj.parent = parent
    obj.scale = (2.0, 0.5, 3.0)
    obj.location = (0.2, 0.1, -0.4)
    bpy.context.view_layer.update()
    M = np.array(obj.matrix_world)
    m0 = bridge.mesh_from_object(obj)
    co = np.array([v.co for v in obj.data.vertices])
    expect = co @ M[:3, :3].T + M[:3, 3]
    np.testing.assert_allclose(np.sort(m0.vertices, 0), np.sort(expect, 0), atol=1e-5)
    mod = obj.modifiers.new("Subd", "SUBSURF")
    mod.levels = 1
    bpy.context.view_layer.update()
    m1 = bridge.mesh_from_object(obj)
    assert m1.n_vertices == 26 and len(m1.faces) == 48  # evaluated: 24 quads -> 48 triangles
    # the subdivided cube stays inside the world-space box of the original
    inv = np.linalg.inv(M)
    local = m1.vertices @ inv[:3, :3].T + inv[:3, 3]
    assert local.min() > -1e-5 and local.max() < 1 + 1e-5
    assert np.isfinite(m1.vertices).all()
    # mirrored (negative) scale keeps outward winding: positive signed volume
    obj.scale = (-2.0, 0.5, 3.0)
    obj.modifiers.remove(mod)
    bpy.context.view_layer.update()
    m2 = bridge.mesh_from_object(obj)
    v, f = m2.vertices.astype(np.float64), m2.faces
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert vol > 0, vol
    assert Matrix  # mathutils available
