"""Every AnimaMimic operator run from a script in the bpy module, on small real scenes:
Render canonical view, Rig, Animate (two clips -> two Actions, loop, in place), Refine
physics, Write preview, Export glTF (validated) / FBX, and undo / cancel leaving the scene as before."""
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from animamimic_blender_testkit import ops_support

S = ops_support()


def need_engine(module, *names):
    if not S.engine_has(module, *names):
        pytest.skip(f"engine piece animamimic_addon.{module}.{'/'.join(names)} is not on main yet")


def need_bridge(*names):
    if not S.bridge_has(*names):
        pytest.skip(f"ops/bridge.py lacks {', '.join(names)}")


@pytest.fixture(autouse=True)
def scene(tmp_path):
    yield from S.operator_scene(tmp_path / "out")


def _threads():
    return [t for t in threading.enumerate() if t.name.startswith("animamimic-") and t.is_alive()]


def _write_frames(folder: Path, images):
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    for i, im in enumerate(images):
        cv2.imwrite(str(folder / f"frame_{i + 1:04d}.png"),
                    cv2.cvtColor((np.clip(im, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
    return folder


def _rendered_clip(mesh_obj, cam_obj, folder: Path, n=6, bend_deg=25.0, size=96):
    """Reference frames: the hand-rigged column bending over n frames, drawn by the preview rasteriser."""
    P = S.ops("preview")
    arm = S.ops("state").find_armature(mesh_obj)
    act = S.animate_by_hand(arm, frames=(1, n), name="_truth")
    verts, faces = P.evaluated_vertices(bpy.context, mesh_obj, range(1, n + 1))
    cam = S.ops("bridge").camera_from_blender(cam_obj, bpy.context.scene)
    s = size / max(cam.width, cam.height)
    K = cam.K.copy()
    K[:2] *= s
    w, h = int(round(cam.width * s)), int(round(cam.height * s))
    imgs = [P.render_mesh(v, faces, K, cam.world_to_cam, w, h, background=(1, 1, 1)) for v in verts]
    arm.animation_data.action = None
    bpy.data.actions.remove(act)
    for pb in arm.pose.bones:
        pb.rotation_quaternion = (1, 0, 0, 0)
    return _write_frames(folder, imgs)


# -- export (needs only bpy + our operators) ---------------------------------------------------------

def test_export_gltf_and_fbx_keep_armature_actions_and_shape_keys(scene, tmp_path):
    obj = S.column_mesh("Bar")
    arm = S.rig_by_hand(obj)
    act1 = S.animate_by_hand(arm, name="Walk")
    act1.use_fake_user = True
    S.ops("writeback").stash_action(arm, act1, 1)
    arm.animation_data.action = None
    S.animate_by_hand(arm, frames=(1, 6), name="Wave")
    obj.shape_key_add(name="Basis")
    kb = obj.shape_key_add(name="Bulge")
    kb.data[0].co.x += 0.1
    kb.value = 0.0
    kb.keyframe_insert("value", frame=1)
    kb.value = 1.0
    kb.keyframe_insert("value", frame=6)
    S.select_only(obj)
    glb = tmp_path / "bar.glb"
    assert bpy.ops.animamimic.export_gltf(filepath=str(glb)) == {'FINISHED'}
    assert glb.is_file() and glb.stat().st_size > 1000
    msg = scene.animamimic.last_result
    assert "Export glTF" in msg and ("0 errors" in msg or "structural check passed" in msg), msg
    doc = _glb_json(glb)
    assert len(doc["skins"]) == 1 and len(doc["skins"][0]["joints"]) == 2
    names = sorted(a["name"] for a in doc["animations"])
    assert "Walk" in names[0] or "Walk" in " ".join(names)
    assert any("Wave" in n for n in names), names
    assert any("targets" in p for m in doc["meshes"] for p in m["primitives"]), "shape keys -> morph targets"
    # the selection the artist had is back
    assert [o.name for o in bpy.context.view_layer.objects if o.select_get()] == ["Bar"]
    fbx = tmp_path / "bar.fbx"
    assert bpy.ops.animamimic.export_fbx(filepath=str(fbx)) == {'FINISHED'}
    assert fbx.is_file() and fbx.stat().st_size > 1000
    # reimport the FBX into an empty scene: armature, both actions and the shape keys come back
    S.clean_scene()
    bpy.ops.import_scene.fbx(filepath=str(fbx))
    arms = [o for o in bpy.data.objects if o.type == 'ARMATURE']
    meshes = [o for o in bpy.data.objects if o.type == 'MESH']
    assert len(arms) == 1 and len(arms[0].data.bones) == 2
    assert meshes[0].data.shape_keys is not None and len(meshes[0].data.shape_keys.key_blocks) == 2
    act_names = " ".join(a.name for a in bpy.data.actions)
    assert "Walk" in act_names and "Wave" in act_names


def _glb_json(path):
    import struct

    data = Path(path).read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


def test_validator_parser_and_structural_fallback(scene, tmp_path, monkeypatch):
    E = S.ops("export_ops")
    csv = ("code,message,severity,pointer\n"
           "ACCESSOR_MIN_MISMATCH,Declared minimum value for this component (0) does not match,0,/accessors/3\n"
           "UNUSED_OBJECT,This object may be unused.,2,/textures/0\n")
    c = E.parse_validator_csv(csv)
    assert c["errors"] == 1 and c["infos"] == 1 and c["first_errors"][0].startswith("ACCESSOR_MIN_MISMATCH")
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    if E.gltf_transform_exe() is not None:
        ok, msg = E.validate_gltf(str(bad))
        assert not ok and msg
    monkeypatch.setattr(E, "gltf_transform_exe", lambda: None)
    if S.engine_has("io.gltf", "load_asset"):
        ok, msg = E.validate_gltf(str(bad))
        assert not ok and "structural check failed" in msg


# -- canonical view ----------------------------------------------------------------------------------

def test_render_canonical_auto_framed_stores_camera(scene, tmp_path):
    need_engine("perceive.canonical", "canonical_view", "save_canonical", "motion_prompt")
    need_bridge("mesh_from_object", "camera_to_blender", "camera_from_blender")
    obj = S.column_mesh("Bar")
    scene.animamimic.canonical_size = 64
    assert scene.camera is None
    assert bpy.ops.animamimic.render_canonical() == {'FINISHED'}, scene.animamimic.last_result
    out = Path(obj.animamimic.canonical_dir)
    for n in ("canonical.png", "camera.json", "prompt.txt"):
        assert (out / n).is_file(), n
    cam_obj = obj.animamimic.camera
    assert cam_obj is not None and cam_obj.type == 'CAMERA' and scene.camera == cam_obj
    saved = json.loads((out / "camera.json").read_text())
    from animamimic.animamimic_addon.records import Camera

    saved = Camera.from_dict(saved)
    back = S.ops("bridge").camera_from_blender(cam_obj, scene)
    assert (back.width, back.height) == (saved.width, saved.height)
    np.testing.assert_allclose(back.K, saved.K, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(back.world_to_cam, saved.world_to_cam, atol=1e-4)
    import cv2

    img = cv2.imread(str(out / "canonical.png"))
    assert img.shape[:2] == (saved.height, saved.width) and img.std() > 5  # the object is in the picture
    assert "bar" in (out / "prompt.txt").read_text().lower()
    # animate's camera is now this one
    assert S.ops("state").camera_for(bpy.context, obj) == cam_obj


class FakeWindowManager:
    """Records the WindowManager calls of the UI path; arguments are checked against the real RNA functions."""

    def __init__(self, real):
        object.__setattr__(self, "_real", real)
        object.__setattr__(self, "calls", [])

    def _record(self, name, args, kw):
        params = [p.identifier for p in bpy.types.WindowManager.bl_rna.functions[name].parameters if not p.is_output]
        assert len(args) + len(kw) <= len(params) and set(kw) <= set(params), (name, args, kw, params)
        self.calls.append((name, args, kw))

    def __getattr__(self, name):
        if name in ("event_timer_add", "event_timer_remove", "modal_handler_add", "progress_begin",
                    "progress_update", "progress_end"):
            return lambda *a, **k: self._record(name, a, k) or ("timer" if name == "event_timer_add" else None)
        return getattr(self._real, name)


def test_invoke_and_modal_ui_path(scene, monkeypatch):
    """invoke() then modal() as the UI runs them (bpy.ops never calls invoke in the bpy module, so
    they are called directly with a recording window manager): timer, modal handler, progress
    widget, status text, the job in a worker thread, the result applied on the last TIMER event."""
    need_engine("perceive.canonical", "canonical_view", "save_canonical")
    need_bridge("mesh_from_object", "camera_to_blender")
    from types import SimpleNamespace

    R = S.ops("runner")
    CO = S.ops("canonical_ops").AMM_OT_render_canonical
    S.column_mesh("Bar")
    scene.animamimic.canonical_size = 64
    monkeypatch.setattr(R, "headless", lambda context: False)  # as in the UI
    C = bpy.context
    wm = FakeWindowManager(C.window_manager)
    status_texts = []
    ctx = SimpleNamespace(scene=C.scene, view_layer=C.view_layer, active_object=C.active_object, window=C.window,
                          window_manager=wm, screen=None,
                          workspace=SimpleNamespace(status_text_set=status_texts.append),
                          evaluated_depsgraph_get=C.evaluated_depsgraph_get)
    reports = []
    op = SimpleNamespace(bl_label=CO.bl_label, report=lambda k, m: reports.append((k, m)))
    op.plan_for = lambda c: CO.build_plan(c)
    op._plan_or_report = lambda c: R.JobOperator._plan_or_report(op, c)
    op.execute = lambda c: R.JobOperator.execute(op, c)
    op._end_modal = lambda c: R.JobOperator._end_modal(op, c)
    assert R.JobOperator.invoke(op, ctx, SimpleNamespace(type='LEFTMOUSE', value='PRESS')) == {'RUNNING_MODAL'}
    names = [c[0] for c in wm.calls]
    assert names == ["event_timer_add", "modal_handler_add", "progress_begin"]
    assert wm.calls[0][2].get("window") == C.window and wm.calls[1][1] == (op,)
    run = R.current_run()
    assert run is not None and C.window_manager.animamimic_status.running
    timer = SimpleNamespace(type='TIMER', value='NOTHING')
    state, t0 = {'RUNNING_MODAL'}, time.time()
    while state == {'RUNNING_MODAL'} and time.time() - t0 < 60:
        time.sleep(0.05)
        state = R.JobOperator.modal(op, ctx, timer)
    assert state == {'FINISHED'}, reports
    names = [c[0] for c in wm.calls]
    assert "progress_update" in names and names[-2:] == ["event_timer_remove", "progress_end"]
    assert status_texts[-1] is None and any("Render canonical view" in t for t in status_texts[:-1])
    assert bpy.data.objects["Bar"].animamimic.camera is not None and not _threads()
    assert reports[-1][0] == {'INFO'} and not C.window_manager.animamimic_status.running


def test_render_canonical_uses_scene_camera(scene):
    need_engine("perceive.canonical", "canonical_view", "save_canonical")
    need_bridge("mesh_from_object", "camera_from_blender")
    obj = S.column_mesh("Bar")
    cam = S.add_camera()
    scene.render.resolution_x, scene.render.resolution_y = 320, 240
    scene.animamimic.canonical_size = 80
    n_cams = len(bpy.data.cameras)
    assert bpy.ops.animamimic.render_canonical() == {'FINISHED'}, scene.animamimic.last_result
    assert obj.animamimic.camera == cam and len(bpy.data.cameras) == n_cams
    saved = json.loads((Path(obj.animamimic.canonical_dir) / "camera.json").read_text())
    assert (saved["width"], saved["height"]) == (80, 60)


# -- rig -------------------------------------------------------------------------------------------

def test_rig_builds_armature_and_undo_removes_it(scene):
    need_engine("rig", "make_rig")
    need_bridge("mesh_from_object", "rig_to_armature")
    obj = S.column_mesh("Bar", rings=10, seg=10)
    bpy.ops.ed.undo_push(message="before rig")
    assert bpy.ops.animamimic.rig('EXEC_DEFAULT', True) == {'FINISHED'}, scene.animamimic.last_result
    obj = bpy.data.objects["Bar"]
    arm = obj.animamimic.armature
    assert arm is not None and arm.type == 'ARMATURE' and len(arm.data.bones) >= 1
    assert any(m.type == 'ARMATURE' and m.object == arm for m in obj.modifiers)
    assert {g.name for g in obj.vertex_groups} >= {b.name for b in arm.data.bones if b.use_deform} - {""}
    assert S.ops("state").stage(bpy.context) == "rigged"
    # rigging again replaces our armature instead of stacking a second one
    assert bpy.ops.animamimic.rig() == {'FINISHED'}
    assert len([o for o in bpy.data.objects if o.type == 'ARMATURE']) == 1
    bpy.ops.ed.undo()
    obj = bpy.data.objects["Bar"]
    assert not [o for o in bpy.data.objects if o.type == 'ARMATURE']
    assert not [m for m in obj.modifiers if m.type == 'ARMATURE'] and len(obj.vertex_groups) == 0


def test_rig_from_existing_armature(scene):
    need_bridge("armature_to_rig", "mesh_from_object")
    obj = S.column_mesh("Bar")
    arm = S.rig_by_hand(obj)
    obj.animamimic.armature = None
    scene.animamimic.rig_source = "armature"
    n = len(bpy.data.objects)
    assert bpy.ops.animamimic.rig() == {'FINISHED'}, scene.animamimic.last_result
    assert obj.animamimic.armature == arm and len(bpy.data.objects) == n
    assert "2 bones" in scene.animamimic.last_result


def test_rig_from_a_rigged_gltf_file(scene, assets_dir):
    need_engine("rig", "make_rig")
    need_bridge("mesh_from_object", "rig_to_armature")
    path = assets_dir / "khronos_RiggedSimple.glb"
    obj = _import_static_mesh(path)
    props = scene.animamimic
    props.rig_source = "file"
    props.rig_path = str(path)
    assert bpy.ops.animamimic.rig() == {'FINISHED'}, props.last_result
    arm = obj.animamimic.armature
    assert arm is not None and len(arm.data.bones) == 2  # the file's own two joints
    assert len(obj.vertex_groups) == 2 and "2 bones" in props.last_result
    props.rig_path = str(path.with_suffix(".fbx"))
    assert "rig file not found" in S.ops("rig_ops").AMM_OT_rig.disabled_reason(bpy.context)


# -- animate / physics / preview ---------------------------------------------------------------------

ANIMATE_NEEDS = (("pipeline", "run_pipeline"), ("io.frames", "load_frames"), ("perceive.reference", "process"),
                 ("fit.stage1", "fit_motion"))


def _animate_scene(scene, tmp_path, n=6):
    for mod, name in ANIMATE_NEEDS:
        need_engine(mod, name)
    need_bridge("mesh_from_object", "armature_to_rig", "motion_to_action", "camera_from_blender")
    obj = S.column_mesh("Bar", rings=8, seg=10)
    S.rig_by_hand(obj)
    cam = S.add_camera(location=(0, -5, 1), rotation=(np.pi / 2, 0, 0))
    scene.render.resolution_x = scene.render.resolution_y = 96
    frames = _rendered_clip(obj, cam, tmp_path / "clipA", n=n)
    props = scene.animamimic
    props.iterations = 4
    props.track_iterations = 10
    props.preset = "quick"
    S.select_only(obj)
    return obj, frames


def test_animate_two_clips_two_actions_loop_in_place(scene, tmp_path):
    obj, frames = _animate_scene(scene, tmp_path)
    props = scene.animamimic
    bpy.ops.animamimic.clip_add(path=str(frames), name="Bend")
    bpy.ops.animamimic.clip_add(path=str(frames), name="Bend2")
    props.loop, props.loop_frames, props.root_motion = True, 2, "in_place"
    assert bpy.ops.animamimic.animate.poll(), S.ops("animate_ops").AMM_OT_animate.disabled_reason(bpy.context)
    bpy.ops.ed.undo_push(message="before animate")
    t0 = time.time()
    assert bpy.ops.animamimic.animate('EXEC_DEFAULT', True) == {'FINISHED'}, props.last_result
    print(f"animate 2 clips: {time.time() - t0:.1f} s")
    arm = S.ops("state").find_armature(obj)
    assert "Bend" in bpy.data.actions and "Bend2" in bpy.data.actions
    assert arm.animation_data.action.name == "Bend"
    stashed = [s.action.name for t in arm.animation_data.nla_tracks for s in t.strips]
    # every clip on a muted NLA track of its name (the exporters take them from there), the first one active
    assert stashed == ["Bend", "Bend2"] and all(t.mute for t in arm.animation_data.nla_tracks)
    assert bpy.data.actions["Bend"].animamimic_source == str(frames)
    assert (scene.frame_start, scene.frame_end) == (1, 6)
    # loop: the last frame's pose equals the first frame's
    B = S.ops("bridge")
    m = B.action_to_motion(arm, bpy.data.actions["Bend"], scene.render.fps, (1, 6))
    np.testing.assert_allclose(m.rotations[-1], m.rotations[0], atol=2e-3)
    out = Path(props.output_dir) / "Bar"
    rep = json.loads((out / "Bend_report.json").read_text())
    s1 = rep["reports"]["stage1"]
    n_it = 4 + int(s1.get("pre_iterations", 0))  # Iterations + the track-only warm start (0 without tracks)
    assert s1.get("pre_iterations", 10) in (0, 10)
    assert s1["iterations"] == n_it and len(s1["loss_curve"]) == n_it
    assert "Animate: Actions Bend" in props.last_result and "mask" in props.last_result  # final loss terms
    assert S.ops("state").stage(bpy.context) == "animated"
    # animating again replaces the Actions (same names, no .001 copies, one track per clip)
    props.iterations = 1
    props.clips[1].enabled = False
    assert bpy.ops.animamimic.animate() == {'FINISHED'}, props.last_result
    assert sorted(a.name for a in bpy.data.actions) == ["Bend", "Bend2"]
    assert arm.animation_data.action.name == "Bend"
    assert sorted(t.name for t in arm.animation_data.nla_tracks) == ["Bend", "Bend2"]
    # undo takes the whole operator back: no Actions, no NLA tracks, the frame range as before
    bpy.ops.ed.undo()
    scene = bpy.context.scene
    arm = S.ops("state").find_armature(bpy.data.objects["Bar"])
    assert "Bend" not in bpy.data.actions and "Bend2" not in bpy.data.actions
    assert arm.animation_data is None or (arm.animation_data.action is None and not len(arm.animation_data.nla_tracks))
    assert scene.frame_end == 250 and S.ops("state").stage(bpy.context) == "rigged"


def test_animate_cancel_mid_run_leaves_scene_unchanged(scene, tmp_path):
    obj, frames = _animate_scene(scene, tmp_path)
    bpy.ops.animamimic.clip_add(path=str(frames), name="Bend")
    scene.animamimic.iterations = 100000
    R = S.ops("runner")
    plan = S.ops("animate_ops").AMM_OT_animate.build_plan(bpy.context)
    run = R.Run(plan).start()
    t0 = time.time()
    while run.job.progress.stage != "stage1" and not run.job.done and time.time() - t0 < 120:
        time.sleep(0.05)
    assert not run.job.done, run.job.error_traceback
    assert bpy.ops.animamimic.cancel() == {'FINISHED'}
    assert run.wait(60)
    assert run.finish(bpy.context, lambda k, m: None) == {'CANCELLED'}
    assert not _threads()
    assert len(bpy.data.actions) == 0 and S.ops("state").active_action(S.ops("state").find_armature(obj)) is None
    assert "cancelled" in scene.animamimic.last_result


def test_write_preview_sequence_and_loss_plot(scene, tmp_path):
    need_bridge("camera_from_blender")
    need_engine("io.frames", "load_frames")
    import cv2

    obj = S.column_mesh("Bar")
    arm = S.rig_by_hand(obj)
    S.add_camera()
    scene.render.resolution_x, scene.render.resolution_y = 160, 120
    frames = _write_frames(tmp_path / "ref", [np.full((120, 160, 3), 0.5)] * 5)
    act = S.animate_by_hand(arm, frames=(1, 5), name="Bend")
    act.animamimic_source = str(frames)
    out = Path(scene.animamimic.output_dir) / "Bar"
    out.mkdir(parents=True)
    curve = list(np.geomspace(1.0, 0.01, 30))
    (out / "Bend_report.json").write_text(json.dumps({"reports": {"stage1": {"loss_curve": curve}}}))
    assert bpy.ops.animamimic.write_preview(height=64) == {'FINISHED'}, scene.animamimic.last_result
    seq = sorted((out / "preview").glob("Bend_0*.png"))
    assert [p.name for p in seq] == [f"Bend_{i:04d}.png" for i in range(1, 6)]
    im = cv2.imread(str(seq[0]))
    assert im.shape == (64, 4 * 85, 3)  # reference | result | -45 | +45, each 85 x 64
    loss = cv2.imread(str(out / "preview" / "Bend_loss.png"))
    assert loss is not None and loss.std() > 1
    img = bpy.data.images["Bend_0001.png"]
    assert img.source == 'SEQUENCE'
    # the result panels differ between the first and last frame (the column bends)
    a = cv2.imread(str(seq[0])).astype(float)
    b = cv2.imread(str(seq[-1])).astype(float)
    w = a.shape[1] // 4
    assert np.abs(a[:, w:] - b[:, w:]).mean() > 0.5
    assert np.abs(a[:, :w - 2] - b[:, :w - 2]).mean() < 0.5  # the (static) reference panel does not


def test_preview_rasteriser_covers_the_projected_area():
    P = S.ops("preview")
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    w2c = np.eye(4)
    w2c[2, 3] = 5.0  # square of side 1 at z = 5 -> 20 px wide
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    img = P.render_mesh(v, f, K, w2c, 100, 100, color=(0, 0, 0), background=(1, 1, 1))
    covered = (1 - img.mean(2)).sum()  # anti-aliased coverage, in pixels
    assert abs(covered / 400 - 1) < 0.05
    ys, xs = np.nonzero(img.mean(2) < 0.5)
    assert abs(xs.mean() - 50) < 1 and abs(ys.mean() - 50) < 1
    # orbiting moves the camera on a circle about the vertical (world Z) through the centre
    from scipy.spatial.transform import Rotation

    from animamimic_addon.camera import orbit_matrix

    c = np.array([0.3, -0.2, 0.7])
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("xyz", [80, 10, 30], degrees=True).as_matrix()
    M[:3, 3] = (1.0, -4.0, 1.5)
    w2c2 = np.linalg.inv(M)
    for deg in (45.0, -45.0):
        o = np.linalg.inv(orbit_matrix(w2c2, deg, c))
        Rz = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        np.testing.assert_allclose(o[:3, 3], c + Rz @ (M[:3, 3] - c), atol=1e-9)
        np.testing.assert_allclose(o[:3, :3], Rz @ M[:3, :3], atol=1e-9)
    plot = P.plot_curves({"loss": [1.0, 0.5, None, 0.1], "mask": [0.3, 0.2, 0.1, 0.05]})
    assert plot.shape == (360, 640, 3) and plot.min() < 0.5


@pytest.mark.slow  # tetrahedralise + Warp FEM kernel compile (~20 s on 2 cores when the kernel cache is cold)
def test_refine_physics_writes_shape_keys(scene, tmp_path):
    need_engine("physics.stage2", "refine")
    need_engine("fit.losses", "VertexLoss")
    need_bridge("vertex_motion_to_shape_keys", "action_to_motion")
    obj, frames = _animate_scene(scene, tmp_path, n=4)
    bpy.ops.animamimic.clip_add(path=str(frames), name="Bend")
    assert bpy.ops.animamimic.animate() == {'FINISHED'}, scene.animamimic.last_result
    props = scene.animamimic
    props.stage2_iterations = 1
    assert bpy.ops.animamimic.refine_physics.poll(), \
        S.ops("physics_ops").AMM_OT_refine_physics.disabled_reason(bpy.context)
    assert bpy.ops.animamimic.refine_physics() == {'FINISHED'}, props.last_result
    keys = obj.data.shape_keys
    assert keys is not None and len([k for k in keys.key_blocks if k.name.startswith("Bend_physics_")]) == 4
    rep = json.loads((Path(props.output_dir) / "Bar" / "Bend_report.json").read_text())
    assert "stage1" in rep["reports"] and "loss_final" in rep["reports"]["stage2"]
    assert rep["reports"]["stage2"]["crossing_guard"]["rounds"] >= 0  # the guard ran (on by default)
    assert 0.0 <= rep["reports"]["stage2"]["silhouette_hold"]["displacement_kept"] <= 1.0  # so did the hold
    assert "loss" in props.last_result


# -- the artist's whole workflow on the bundled demo (real CC0 asset, real frames) -------------------

DEMO = S.ROOT / "demo"


def _import_static_mesh(path):
    """Import a glTF and strip its rig and animation, as an artist's static mesh would come in (as batch.py does)."""
    import batch

    bpy.ops.import_scene.gltf(filepath=str(path))
    obj, _ = batch.prepare_imported(bpy, keep_armature=False)
    S.select_only(obj)
    return obj


@pytest.mark.slow  # heuristic rig + perceive + stage 1 on 24 real frames (~1 min on 2 contended cores)
def test_demo_workflow_canonical_rig_animate_preview_export(scene, tmp_path):
    if not (DEMO / "horse.glb").is_file() or not (DEMO / "frames").is_dir():
        pytest.skip("bundled demo not found")
    for mod, name in ANIMATE_NEEDS + (("rig", "make_rig"), ("perceive.canonical", "canonical_view")):
        need_engine(mod, name)
    from animamimic.animamimic_addon.records import Camera

    obj = _import_static_mesh(DEMO / "horse.glb")
    cam = Camera.from_dict(json.loads((DEMO / "camera.json").read_text()))
    cam_obj = S.ops("bridge").camera_to_blender(cam, "DemoCamera")
    props = scene.animamimic
    props.camera = cam_obj
    props.canonical_size = 256
    props.iterations = 8
    props.track_iterations = 20
    timings = {}
    for op in ("render_canonical", "rig"):
        t0 = time.time()
        assert getattr(bpy.ops.animamimic, op)() == {'FINISHED'}, props.last_result
        timings[op] = time.time() - t0
    assert obj.animamimic.camera == cam_obj
    bpy.ops.animamimic.clip_add(path=str(DEMO / "frames"), name="Walk")
    t0 = time.time()
    assert bpy.ops.animamimic.animate() == {'FINISHED'}, props.last_result
    timings["animate"] = time.time() - t0
    arm = S.ops("state").find_armature(obj)
    act = arm.animation_data.action
    assert act.name == "Walk" and (scene.frame_start, scene.frame_end) == (1, 24)
    assert bpy.ops.animamimic.write_preview(max_frames=2, height=96) == {'FINISHED'}, props.last_result
    out = Path(props.output_dir) / bpy.path.clean_name(obj.name)
    assert (out / "preview" / "Walk_0002.png").is_file() and (out / "preview" / "Walk_loss.png").is_file()
    glb = tmp_path / "horse.glb"
    assert bpy.ops.animamimic.export_gltf(filepath=str(glb)) == {'FINISHED'}
    assert "0 errors" in props.last_result or "structural check passed" in props.last_result, props.last_result
    doc = _glb_json(glb)
    assert [a["name"] for a in doc["animations"]] == ["Walk"]
    print("demo workflow seconds:", {k: round(v, 1) for k, v in timings.items()})
