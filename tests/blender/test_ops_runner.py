"""Operator machinery in the bpy module: registration, settings -> config, the job runner
(synchronous headless path, modal polling, cancel, errors, rollback), undo, motion edits."""
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from animamimic_blender_testkit import ops_support

S = ops_support()


@pytest.fixture(autouse=True)
def scene():
    yield from S.operator_scene()


def _worker_threads():
    return [t for t in threading.enumerate() if t.name.startswith("animamimic-") and t.is_alive()]


class Reports:
    def __init__(self):
        self.items = []

    def __call__(self, kind, msg):
        self.items.append((set(kind), msg))


# -- registration ----------------------------------------------------------------------------------

def test_register_unregister_twice_is_clean():
    S.unregister()
    assert not hasattr(bpy.types.Scene, "animamimic")
    assert not hasattr(bpy.types.WindowManager, "animamimic_status")
    assert not hasattr(bpy.ops.animamimic, "animate") or not S.is_registered()
    for _ in range(2):
        S.register()
        assert S.is_registered()
        for op in ("render_canonical", "rig", "animate", "refine_physics", "cancel", "export_gltf", "export_fbx",
                   "write_preview", "clip_add", "clip_remove"):
            assert hasattr(bpy.ops.animamimic, op), op
            getattr(bpy.ops.animamimic, op).get_rna_type()  # raises when the operator type is not registered
        assert hasattr(bpy.types, "VIEW3D_PT_animamimic")
        assert bpy.context.scene.animamimic.preset == "quick"
        S.unregister()
        assert not hasattr(bpy.types.Scene, "animamimic")
        assert not hasattr(bpy.types.Object, "animamimic")
        assert not hasattr(bpy.types, "VIEW3D_PT_animamimic")
        with pytest.raises((KeyError, RuntimeError, AttributeError)):
            bpy.ops.animamimic.animate.get_rna_type()
    S.register()


# -- settings -> engine config -----------------------------------------------------------------------

def test_config_from_props_maps_every_setting(scene):
    from animamimic.animamimic_addon import config as C

    P = S.ops("properties")
    props = scene.animamimic
    cfg = P.config_from_props(props)
    assert C.to_dict(cfg) == C.to_dict(C.preset("quick")) | {"device": "auto"}  # defaults = the quick preset
    props.preset = "high"
    props.iterations = 37
    props.device = "cpu"
    props.weights.mask = 2.5
    props.weights.depth = 0.25
    props.stage2_enabled = False
    props.stage2_iterations = 3
    props.stage2_crossing_guard = False
    props.stage2_silhouette_hold = False
    props.rig_source = "file"
    props.rig_path = "/tmp/some_rig.glb"
    props.track_iterations = 5
    props.time_limit = 30.0
    props.depth_prior = "anchor"
    assert props.perceive_mask == "key" and props.perceive_tracks == "flow" and props.perceive_depth == "none"
    props.perceive_tracks, props.perceive_depth, props.weights_dir = "cotracker3", "vggt", "/tmp/amm-weights"
    cfg = P.config_from_props(props)
    assert cfg.perceive.tracks == "cotracker3" and cfg.perceive.depth == "vggt" and cfg.perceive.mask == "key"
    assert cfg.perceive.weights_dir == "/tmp/amm-weights"
    assert cfg.stage1.pre_iterations == 5 and cfg.stage1.time_budget_s == 30.0
    assert cfg.stage1.depth_prior == "anchor" and C.Config().stage1.depth_prior == "auto"
    assert cfg.stage1.iterations == 37 and cfg.device == "cpu"
    assert cfg.render.resolution == C.preset("high").render.resolution
    assert cfg.stage1.weights.mask == 2.5 and cfg.stage1.weights.depth == 0.25 and cfg.stage1.weights.smooth1 == 0.1
    assert cfg.stage2.enabled is False and cfg.stage2.fit_iterations == 3 and cfg.stage2.crossing_guard is False
    assert cfg.stage2.silhouette_hold is False and C.Config().stage2.silhouette_hold is True
    assert cfg.stage2.shading_hold is False and C.Config().stage2.shading_hold is True
    assert cfg.rig.source == "file" and cfg.rig.path == "/tmp/some_rig.glb"
    # saved with the file: the values are RNA properties of the scene, read back by attribute
    assert scene.animamimic.weights.mask == pytest.approx(2.5)
    # add-on preferences fill what the scene leaves open
    prefs = SimpleNamespace(device="cuda", threads=3, cache_dir="/tmp/amm-cache")
    props.device = "auto"
    d = P.config_dict_from_props(props, prefs)
    assert d["device"] == "cuda" and d["threads"] == 3 and d["cache_dir"] == "/tmp/amm-cache"
    props.device = "cpu"
    props.cache_dir = "/tmp/scene-cache"
    d = P.config_dict_from_props(props, prefs)
    assert d["device"] == "cpu" and d["cache_dir"] == "/tmp/scene-cache"


# -- runner ------------------------------------------------------------------------------------------

def _slow_job(ctx, n, dt):
    for i in range(n):
        time.sleep(dt)
        ctx.progress("test", i + 1, n, loss=1.0 / (i + 1), fraction=(i + 1) / n)
    return n


def test_cancel_mid_run_leaves_no_thread_and_no_change(scene):
    R = S.ops("runner")
    applied = []
    plan = R.Plan("Test job", _slow_job, (100000, 0.002), apply=lambda c, r: applied.append(r) or "x")
    n_obj = len(bpy.data.objects)
    run = R.Run(plan).start()
    t0 = time.time()
    while run.job.progress.iteration < 3 and time.time() - t0 < 20:
        time.sleep(0.01)
    assert run.job.progress.iteration >= 3 and not run.job.done
    assert _worker_threads(), "the job runs in a worker thread"
    # every long operator is disabled while a job runs, with the reason
    assert not bpy.ops.animamimic.rig.poll()
    assert "running" in S.ops("rig_ops").AMM_OT_rig.disabled_reason(bpy.context)
    assert bpy.ops.animamimic.cancel.poll()
    assert bpy.ops.animamimic.cancel() == {'FINISHED'}
    assert run.wait(20)
    assert not _worker_threads()
    rep = Reports()
    assert run.finish(bpy.context, rep) == {'CANCELLED'}
    assert applied == [] and len(bpy.data.objects) == n_obj
    assert rep.items[0][0] == {'WARNING'} and "cancelled" in rep.items[0][1]
    assert "cancelled" in scene.animamimic.last_result
    assert R.current_run() is None and not bpy.ops.animamimic.cancel.poll()


def test_loading_a_file_stops_the_running_job(scene, tmp_path):
    R = S.ops("runner")
    path = tmp_path / "other.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    applied = []
    run = R.Run(R.Plan("Long job", _slow_job, (100000, 0.002), apply=lambda c, r: applied.append(r))).start()
    while run.job.progress.iteration < 2:
        time.sleep(0.01)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert run.job.done and run.job.cancelled and not _worker_threads()
    assert R.current_run() is None and applied == []
    S.ensure_registered()


def test_modal_polls_progress_then_applies(scene):
    """Drive JobOperator.modal with fake TIMER events (headless Blender never sends them)."""
    R = S.ops("runner")

    def apply(context, result):
        bpy.data.objects.new("made_by_apply", None)
        return f"{result} steps"

    run = R.Run(R.Plan("Modal job", _slow_job, (40, 0.005), apply=apply)).start()
    rep = Reports()
    op = SimpleNamespace(_run=run, _timer=None, report=rep)
    op._end_modal = lambda c: None
    timer = SimpleNamespace(type='TIMER', value='NOTHING')
    seen, state = [], {'RUNNING_MODAL'}
    t0 = time.time()
    while state == {'RUNNING_MODAL'} and time.time() - t0 < 30:
        state = R.JobOperator.modal(op, bpy.context, timer)
        st = bpy.context.window_manager.animamimic_status
        if state == {'RUNNING_MODAL'}:
            seen.append((st.running, st.iteration, st.fraction))
        time.sleep(0.02)
    assert state == {'FINISHED'}
    assert any(r and i > 0 for r, i, _ in seen), "live progress reached the window-manager status"
    assert all(0.0 <= f <= 1.0 for _, _, f in seen)
    assert "made_by_apply" in bpy.data.objects
    assert not bpy.context.window_manager.animamimic_status.running
    assert rep.items[-1][0] == {'INFO'} and "40 steps" in rep.items[-1][1]
    assert "Modal job: 40 steps" in scene.animamimic.last_result
    # other events pass through to Blender while the job runs
    run2 = R.Run(R.Plan("Modal job 2", _slow_job, (100000, 0.002))).start()
    op2 = SimpleNamespace(_run=run2, _timer=None, report=rep, _end_modal=lambda c: None)
    assert R.JobOperator.modal(op2, bpy.context, SimpleNamespace(type='MOUSEMOVE', value='NOTHING')) == {'PASS_THROUGH'}
    # ESC cancels
    assert R.JobOperator.modal(op2, bpy.context, SimpleNamespace(type='ESC', value='PRESS')) == {'RUNNING_MODAL'}
    assert run2.wait(20)
    assert R.JobOperator.modal(op2, bpy.context, timer) == {'CANCELLED'}
    assert not _worker_threads()


def test_job_error_is_one_line_and_writes_nothing(scene):
    R = S.ops("runner")
    from animamimic.animamimic_addon.errors import InputError

    def bad(ctx):
        ctx.progress("x", 1, 2)
        raise InputError("frames folder '/nowhere'", "not found")

    applied = []
    rep = Reports()
    run = R.Run(R.Plan("Bad job", bad, (), apply=lambda c, r: applied.append(1))).run_sync()
    assert run.finish(bpy.context, rep) == {'CANCELLED'}
    assert applied == []
    kind, msg = rep.items[0]
    assert kind == {'ERROR'} and "\n" not in msg and "/nowhere" in msg and "not found" in msg


def test_failed_apply_is_rolled_back(scene):
    """A write that fails half-way leaves the scene as it was (Snapshot)."""
    R = S.ops("runner")
    obj = S.column_mesh("Roll")
    obj.vertex_groups.new(name="keep")
    before_mods = [m.name for m in obj.modifiers]

    def apply(context, result):
        o = bpy.data.objects["Roll"]
        o.vertex_groups.new(name="added")
        o.modifiers.new("ArmAdded", 'ARMATURE')
        o.shape_key_add(name="Basis")
        o.shape_key_add(name="K1")
        bpy.data.actions.new("half_written")
        cam = bpy.data.objects.new("cam_added", bpy.data.cameras.new("cam_added"))
        context.scene.collection.objects.link(cam)
        context.scene.camera = cam
        context.scene.frame_end = 17
        o.animamimic.canonical_dir = "/tmp/x"
        raise RuntimeError("bridge failed at frame 3\nsecond line")

    rep = Reports()
    run = R.Run(R.Plan("Half", lambda ctx: 1, (), apply=apply, targets=("Roll",))).run_sync()
    assert run.finish(bpy.context, rep) == {'CANCELLED'}
    obj = bpy.data.objects["Roll"]
    assert [g.name for g in obj.vertex_groups] == ["keep"]
    assert [m.name for m in obj.modifiers] == before_mods
    assert obj.data.shape_keys is None
    assert "half_written" not in bpy.data.actions and "cam_added" not in bpy.data.objects
    assert scene.camera is None and scene.frame_end == 250 and obj.animamimic.canonical_dir == ""
    kind, msg = rep.items[0]
    assert kind == {'ERROR'} and "scene unchanged" in msg and "\n" not in msg


def test_operator_input_error_reports_and_changes_nothing(scene):
    """Animate with a frames folder that vanished between poll and run: one-line error, no Action."""
    obj = S.column_mesh("M")
    arm = S.rig_by_hand(obj)
    S.add_camera()
    clip = scene.animamimic.clips.add()
    clip.name, clip.path = "Walk", "/nonexistent/frames/folder"
    assert "frames not found" in S.ops("animate_ops").AMM_OT_animate.disabled_reason(bpy.context)
    assert not bpy.ops.animamimic.animate.poll()
    with pytest.raises(RuntimeError, match="poll"):
        bpy.ops.animamimic.animate()
    assert arm.animation_data is None and len(bpy.data.actions) == 0


def test_undo_restores_scene_after_operator(scene):
    """ed.undo works in the bpy module: an UNDO operator's change is reverted.

    Called as the UI calls it: ('EXEC_DEFAULT', True) asks Blender to push the undo step
    (a plain script call pushes none)."""
    assert len(scene.animamimic.clips) == 0
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.animamimic.clip_add('EXEC_DEFAULT', True, path="/tmp", name="Walk") == {'FINISHED'}
    assert len(bpy.context.scene.animamimic.clips) == 1
    bpy.ops.ed.undo()
    assert len(bpy.context.scene.animamimic.clips) == 0


# -- motion edits ------------------------------------------------------------------------------------

def _random_motion(T=20, J=3, seed=0):
    from animamimic.animamimic_addon.records import Motion
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0, 0.6, (T * J, 3))).as_matrix().reshape(T, J, 3, 3)
    t = rng.normal(0, 0.2, (T, J, 3))
    return Motion(24.0, R, t)


def test_loop_blends_end_into_start():
    M = S.ops("motion_post")
    m = _random_motion()
    out = M.make_loop(m, 6)
    np.testing.assert_allclose(out.rotations[-1], m.rotations[0], atol=1e-5)
    np.testing.assert_allclose(out.translations[-1], m.translations[0], atol=1e-6)
    np.testing.assert_allclose(out.rotations[:-6], m.rotations[:-6], atol=1e-6)  # untouched before the blend
    w = M.loop_weights(20, 6)
    assert w[:14].max() == 0 and np.all(np.diff(w[13:]) > 0) and w[-1] == 1.0


def test_root_in_place_removes_horizontal_travel_only():
    from animamimic.animamimic_addon.records import Rig

    M = S.ops("motion_post")
    rest = np.tile(np.eye(4), (2, 1, 1))
    c, s = np.cos(0.7), np.sin(0.7)
    rest[0, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]  # a root rotated about Z
    rest[1, :3, 3] = (0, 0, 1)
    rig = Rig(["root", "child"], [-1, 0], rest, np.zeros((4, 1), np.int64), np.ones((4, 1), np.float32))
    m = _random_motion(T=15, J=2)
    m.translations[:, 0] += np.linspace(0, 3, 15)[:, None] * np.array([1.0, 0.5, 0.0])  # walks away
    assert M.root_travel(m, rig) > 2.5
    out = M.root_in_place(m, rig)
    assert M.root_travel(out, rig) < 1e-5
    world_z = lambda mo: (mo.translations[:, 0] @ rest[0, :3, :3].T)[:, 2]  # noqa: E731
    np.testing.assert_allclose(world_z(out), world_z(m), atol=1e-6)  # the bob is kept
    np.testing.assert_allclose(out.translations[:, 1], m.translations[:, 1])  # children untouched
    np.testing.assert_allclose(out.rotations, m.rotations)


def test_rig_reordered_depth_first_like_blender_bones():
    from animamimic.animamimic_addon import kinematics
    from animamimic.animamimic_addon.records import Motion, Rig

    RO = S.ops("rig_ops")
    parents = [-1, 0, 1, 0, 3, 1, 0]
    assert RO.depth_first_order(parents) == [0, 1, 2, 5, 3, 4, 6]
    J, V = len(parents), 30
    rng = np.random.default_rng(1)
    rest = np.tile(np.eye(4), (J, 1, 1))
    rest[:, :3, 3] = rng.normal(size=(J, 3))
    idx = rng.integers(0, J, (V, 2))
    w = rng.random((V, 2))
    w /= w.sum(1, keepdims=True)
    rig = Rig([f"j{i}" for i in range(J)], parents, rest, idx, w)
    new = RO.reorder_rig(rig, RO.depth_first_order(parents))
    new.validate(V)
    assert new.names == ["j0", "j1", "j2", "j5", "j3", "j4", "j6"]
    assert [new.names[p] if p >= 0 else None for p in new.parents] == \
        [rig.names[p] if p >= 0 else None for p in (rig.parents[[0, 1, 2, 5, 3, 4, 6]])]
    # the same pose (by joint name) deforms the mesh identically
    verts = rng.normal(size=(V, 3)).astype(np.float32)
    m = _random_motion(T=2, J=J)
    order = [rig.names.index(n) for n in new.names]
    m_new = Motion(m.fps, m.rotations[:, order], m.translations[:, order])
    a = kinematics.motion_vertices(rig, m, verts)
    b = kinematics.motion_vertices(new, m_new, verts)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_rest_mesh_ignores_armature_pose_and_shape_keys(scene):
    if not S.bridge_has("mesh_from_object"):
        pytest.skip("ops/bridge.py lacks mesh_from_object")
    st = S.ops("state")
    obj = S.column_mesh("Soft")
    basis = np.array([v.co[:] for v in obj.data.vertices])
    arm = S.rig_by_hand(obj)
    S.animate_by_hand(arm)
    bpy.context.scene.frame_set(10)  # bent pose
    obj.shape_key_add(name="Basis")
    kb = obj.shape_key_add(name="Soft_physics_0000")
    for d in kb.data:
        d.co.x += 0.3
    kb.value = 1.0
    posed = S.ops("bridge").mesh_from_object(obj).vertices
    assert np.abs(posed - basis).max() > 0.2
    rest = st.rest_mesh(obj).vertices
    np.testing.assert_allclose(rest, basis, atol=1e-5)
    assert obj.show_only_shape_key is False and kb.value == 1.0  # settings put back
