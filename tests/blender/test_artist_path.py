"""The artist's path through the panel: the camera shown is the camera used, camera.json import, the
3/4 auto camera, the rig that is already there, missing dependencies, warnings, permissions, ETA,
which validity check runs, and a batch result that continues in the panel."""
from __future__ import annotations

import importlib.util
import json
import math
import os
import stat
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

HERE = Path(__file__).parent


def _load(name, file):
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, HERE / file)
        m = importlib.util.module_from_spec(spec)
        sys.modules[name] = m
        spec.loader.exec_module(m)
    return sys.modules[name]


S = _load("animamimic_tests_ops_support", "test_ops_support.py")
UI = _load("animamimic_tests_ui_panel_kit", "test_ui_panel.py")


@pytest.fixture(autouse=True)
def scene(tmp_path):
    S.ensure_registered()
    S.clean_scene()
    bpy.context.scene.animamimic.output_dir = str(tmp_path / "out")
    yield bpy.context.scene
    S.ops("runner").cancel_current()


def _camera_record(w=64, h=48):
    from animamimic.animamimic_addon.records import Camera

    K = np.array([[70.0, 0, w / 2], [0, 70.0, h / 2], [0, 0, 1]])
    M = np.eye(4)
    M[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # looking along +Y from y = -5
    M[:3, 3] = -M[:3, :3] @ np.array([0.0, -5.0, 1.0])
    return Camera(K, M, w, h, near=0.1, far=50.0)


# -- cameras -------------------------------------------------------------------------------------------

def test_camera_field_is_the_camera_used_even_after_the_canonical_view(scene):
    st = S.ops("state")
    obj = S.column_mesh("Bar")
    canon = S.add_camera("Canonical")
    obj.animamimic.camera = canon
    assert st.camera_for(bpy.context, obj) == canon
    later = S.add_camera("Later", location=(4, -4, 2))
    scene.animamimic.camera = later
    assert st.camera_for(bpy.context, obj) == later


def test_import_camera_json_sets_the_field_and_scene_camera(scene, tmp_path):
    bridge = S.ops("bridge")
    cam = _camera_record()
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(cam.to_dict()))
    obj = S.column_mesh("Bar")
    assert bpy.ops.animamimic.import_camera(filepath=str(path)) == {'FINISHED'}
    cam_o = scene.animamimic.camera
    assert cam_o is not None and scene.camera == cam_o and obj.animamimic.camera == cam_o
    assert S.ops("state").camera_for(bpy.context, obj) == cam_o
    back = bridge.camera_from_blender(cam_o, scene)
    assert (back.width, back.height) == (cam.width, cam.height)
    assert np.allclose(back.K, cam.K, atol=1e-3) and np.allclose(back.world_to_cam, cam.world_to_cam, atol=1e-5)
    bad = tmp_path / "bad.json"
    bad.write_text('{"K": 1}')
    with pytest.raises(RuntimeError, match="not a camera.json"):  # bpy.ops turns the ERROR report into this
        bpy.ops.animamimic.import_camera(filepath=str(bad))
    assert scene.animamimic.camera == cam_o


def test_auto_canonical_camera_is_a_three_quarter_view():
    from animamimic.animamimic_addon.perceive import canonical
    from animamimic.animamimic_addon.records import Mesh

    g = np.stack(np.meshgrid([-1.0, 1.0], [-0.4, 0.4], [0.0, 1.2], indexing="ij"), -1).reshape(-1, 3)
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],
                      [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    _, cam = canonical.canonical_view(Mesh(g, faces), None, res=48)
    R, t = cam.world_to_cam[:3, :3], cam.world_to_cam[:3, 3]
    eye = -R.T @ t
    d = eye - 0.5 * (g.min(0) + g.max(0))
    d /= np.linalg.norm(d)
    azimuth = math.degrees(math.atan2(d[0], -d[1]))
    elevation = math.degrees(math.asin(d[2]))
    assert 30 <= abs(azimuth) <= 45 and 10 <= elevation <= 20, (azimuth, elevation)
    tip = bpy.types.Scene.bl_rna.properties["animamimic"].fixed_type.properties["camera"].description
    assert "3/4" in tip and "20 degrees" in tip


# -- the rig that is already there --------------------------------------------------------------------

def test_use_existing_armature_is_offered_first_and_animates_that_rig(scene):
    obj = S.column_mesh("Bar")
    old = S.rig_by_hand(obj)
    S.select_only(obj)
    log = UI.draw_all()
    rig_ops = [e for e in log if e.kind == "operator" and e.idname == "animamimic.rig"]
    assert rig_ops[0].props.source == "armature" and "existing" in rig_ops[0].text.lower()
    assert old.name in rig_ops[0].text
    items = [i.identifier for i in bpy.types.Scene.bl_rna.properties["animamimic"].fixed_type
             .properties["rig_source"].enum_items]
    assert items[0] == "armature"
    assert bpy.ops.animamimic.rig(source="armature") == {'FINISHED'}
    assert obj.animamimic.armature == old
    assert S.ops("state").find_armature(obj) == old


def test_new_rig_keeps_the_old_armature_switched_off(scene):
    writeback = S.ops("writeback")
    obj = S.column_mesh("Bar")
    old = S.rig_by_hand(obj)
    act = S.animate_by_hand(old, name="OldClip")
    act.use_fake_user = True
    groups = {g.name for g in obj.vertex_groups}
    rng = np.random.default_rng(3)
    from animamimic.animamimic_addon.records import Rig

    V = len(obj.data.vertices)
    rest = np.tile(np.eye(4), (2, 1, 1))
    rest[1, 2, 3] = 1.0
    rig = Rig(["n0", "n1"], [-1, 0], rest, rng.integers(0, 2, (V, 1)), np.ones((V, 1)), tails=None)
    arm, warnings = writeback.write_armature(rig, obj)
    assert writeback.is_ours(arm) and not writeback.is_ours(old)
    m_old = next(m for m in obj.modifiers if m.object == old)
    assert not m_old.show_viewport and not m_old.show_render
    assert groups <= {g.name for g in obj.vertex_groups}
    assert "OldClip" in bpy.data.actions and old.name in bpy.data.objects
    assert obj.modifiers[0].object == arm
    assert any(old.name in w for w in warnings)


def test_batch_rig_existing_is_the_armature_source(tmp_path):
    sys.path.insert(0, str(S.ROOT))
    try:
        import batch
    finally:
        sys.path.remove(str(S.ROOT))
    for name in ("existing", "armature"):
        args = batch.parse_args(["--mesh", "m.glb", "--frames", "f", "--out", str(tmp_path), "--rig", name])
        assert args.rig == "armature"


# -- dependencies, messages, files ----------------------------------------------------------------------

def test_missing_dependencies_banner_and_disabled_compute_buttons(scene, monkeypatch):
    pkg = S.load_package()
    monkeypatch.setattr(pkg, "missing_modules", lambda: ["torch", "warp"])
    S.column_mesh("Bar")
    log = UI.draw_all()
    first = log[0]
    assert first.kind == "label" and "torch" in first.text and "warp" in first.text
    pref = [e for e in log if e.kind == "operator" and e.idname == "preferences.addon_show"]
    assert pref and pref[0].props.module == pkg.__name__
    b = UI.buttons(log)
    for idname in ("animamimic.render_canonical", "animamimic.rig"):
        enabled, why = b[idname]
        assert not enabled and "torch" in why, (idname, why)
    assert not bpy.ops.animamimic.rig.poll()


def test_warnings_use_the_warning_icon(scene):
    panel = S.load_package().panels.main_panel
    scene.animamimic.last_result = "Animate: Actions Walk (3.0 s)"
    scene.animamimic.last_warnings = "root motion removed; something else"
    log = UI.draw_all()
    icons = {e.text: e.icon for e in log if e.kind == "label"}
    assert icons["root motion removed"] == panel.WARNING_ICON
    if bpy.app.version >= (4, 3, 0):
        assert panel.WARNING_ICON == 'WARNING_LARGE'  # not the ERROR icon failures use
    assert icons["Animate: Actions Walk (3.0 s)"] == 'CHECKMARK'


def test_written_files_get_the_umask_permissions(tmp_path):
    from animamimic.animamimic_addon.io import atomic
    from animamimic.animamimic_addon.perceive import canonical

    old = os.umask(0o022)
    try:
        cam = _camera_record(16, 12)
        paths = canonical.save_canonical(tmp_path / "c", np.zeros((12, 16, 3), np.float32), cam, "a prompt")
        atomic.atomic_write_text(tmp_path / "x.txt", "x")
    finally:
        os.umask(old)
    for p in list(paths.values()) + [tmp_path / "x.txt"]:
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644, p


def test_eta_in_batch_lines_and_the_panel(scene):
    from animamimic.animamimic_addon.job import Progress, eta_seconds, format_seconds

    assert eta_seconds(10.0, 0.25) == pytest.approx(30.0) and eta_seconds(10.0, 0.0) is None
    assert format_seconds(3725) == "1:02:05" and format_seconds(42) == "0:42"
    p = Progress("stage1", 30, 120, loss=0.5, fraction=0.25, elapsed=10.0)
    line = p.line()
    assert line.startswith("stage1 30/120 loss 0.5") and "0:10 elapsed" in line and "about 0:30 left" in line
    runner = S.ops("runner")
    runner.publish(bpy.context, "Animate", p)
    st = bpy.context.window_manager.animamimic_status
    assert st.timing == "0:10 elapsed, about 0:30 left"
    texts = UI.labels(UI.draw_all())
    assert st.timing in texts
    runner.clear_status(bpy.context)


def test_validator_found_in_the_dependencies_folder(scene, tmp_path, monkeypatch):
    E = S.ops("export_ops")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(E, "ADDON_ROOT", tmp_path / "addon")
    assert E.gltf_transform_exe("") is None
    assert "structural check only" in E.validity_check("")
    venv = tmp_path / "venv"
    site = venv / "lib" / "python3.11" / "site-packages"
    site.mkdir(parents=True)
    exe = venv / "node_modules" / ".bin" / "gltf-transform"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    assert E.gltf_transform_exe(str(site)) == str(exe)  # beside the venv whose site-packages is the folder
    assert "Khronos glTF validator" in E.validity_check(str(site))
    S.column_mesh("Bar")
    assert any(t.startswith("Check: ") for t in UI.labels(UI.draw_all()))


def test_readme_says_where_blender_comes_from_and_what_install_does():
    text = (S.ROOT / "README.md").read_text()
    assert "bash .ci/install && .venv/bin/python batch.py --demo --out out/demo" in text
    assert "bash .ci/install && .venv/bin/python -m pytest" in text
    assert "blender.org" in text and "3.4" in text and ("snap" in text or "Flathub" in text)
    assert "What `.ci/install` does" in text and "`.venv/bin/python`" in text
    install = (S.ROOT / ".ci" / "install").read_text()
    assert "three@0.170.0" in install and "@gltf-transform/cli" in install


# -- one scene format -----------------------------------------------------------------------------------

def test_write_result_is_a_panel_result(scene):
    """batch.py's write-back (writeback.write_result): the names and properties the panel's operators use."""
    from types import SimpleNamespace

    from animamimic.animamimic_addon import records
    from animamimic_blender_testkit import cylinder, cylinder_rig, lbs, random_motion

    writeback, state = S.ops("writeback"), S.ops("state")
    rng = np.random.default_rng(5)
    obj = cylinder(scene)
    rig = cylinder_rig(obj, rng)
    motion = random_motion(rng, 5, 3, names=rig.names, amount=0.3)
    rest = S.ops("bridge").mesh_from_object(obj, rest=True).vertices
    vm = records.VertexMotion(24.0, lbs(rig, motion, rest) + 0.01)
    res = SimpleNamespace(rig=rig, motion=motion, vertex_motion=vm, camera=_camera_record())
    arm, act, cam_o, warnings = writeback.write_result(bpy.context, obj, res, "AnimaMimic", source="/frames/x")
    assert obj.animamimic.armature == arm and writeback.is_ours(arm)
    assert act.animamimic_source == "/frames/x" and arm.animation_data.action == act
    keys = [k.name for k in obj.data.shape_keys.key_blocks[1:]]
    assert keys[0] == "AnimaMimic_physics_0000" and len(keys) == 5
    assert keys[0].startswith(writeback.cache_name(act.name))
    assert scene.camera == cam_o == scene.animamimic.camera == obj.animamimic.camera
    assert state.camera_for(bpy.context, obj) == cam_o
    assert (scene.frame_start, scene.frame_end) == (1, 5)
    S.select_only(obj)
    assert state.stage(bpy.context) == "animated"
    assert S.ops("physics_ops").action_clip_path(bpy.context, act) == "/frames/x"


@pytest.mark.slow  # batch on the demo with tiny settings (~40 s on 2 contended cores)
def test_batch_result_continues_in_the_panel(tmp_path):
    sys.path.insert(0, str(S.ROOT))
    try:
        import batch
    finally:
        sys.path.remove(str(S.ROOT))
    toml = tmp_path / "tiny.toml"
    toml.write_text('seed = 3\nthreads = 1\ndevice = "cpu"\n[render]\nresolution = 64\n[perceive]\nn_tracks = 60\n'
                    'grabcut_iters = 0\n[stage1]\niterations = 3\npre_iterations = 2\nwarmup = 1\n'
                    '[stage2]\nenabled = false\n')
    frames = tmp_path / "frames"
    frames.mkdir()
    for p in sorted((S.ROOT / "demo" / "frames").glob("*.png"))[:4]:
        (frames / p.name).write_bytes(p.read_bytes())
    out = tmp_path / "out"
    assert batch.main(["--demo", "--frames", str(frames), "--config", str(toml), "--out", str(out)]) == 0
    assert len(list((out / "preview").glob("preview_*.png"))) == 4
    bpy.ops.wm.open_mainfile(filepath=str(out / "result.blend"))
    sc = bpy.context.scene
    mesh = next(o for o in bpy.data.objects if o.type == 'MESH')
    assert not [o.name for o in bpy.data.objects if o.type == 'EMPTY'], "stripped rig's empties carried over"
    assert sc.camera is not None and sc.animamimic.camera == sc.camera and mesh.animamimic.camera == sc.camera
    arm = mesh.animamimic.armature
    assert arm is not None and S.ops("writeback").is_ours(arm)
    act = arm.animation_data.action
    assert act.name == "AnimaMimic" and act.animamimic_source == str(frames.resolve())
    assert "AnimaMimic" in {t.name for t in arm.animation_data.nla_tracks}
    bpy.context.view_layer.objects.active = mesh
    sc.animamimic.output_dir = str(tmp_path / "panel")
    st = S.ops("state")
    assert st.stage(bpy.context) == "animated"
    assert S.ops("physics_ops").AMM_OT_refine_physics.reason(bpy.context) is None
    assert S.ops("preview").AMM_OT_write_preview.reason(bpy.context) is None
    assert bpy.ops.animamimic.write_preview(max_frames=2, height=48) == {'FINISHED'}
