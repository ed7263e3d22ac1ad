"""Exports a game engine can use as they are: only the AnimaMimic clips of the mesh, each one glTF
animation carrying skeleton and morph-weight channels, named after the clip; Blender re-imports both;
three.js (GLTFLoader + AnimationMixer in node) plays the clip as Blender's depsgraph does."""
from __future__ import annotations

import json
import shutil
import struct
import subprocess
from pathlib import Path

import bpy
import numpy as np
import pytest
from animamimic.animamimic_addon import records
from animamimic.ops import bridge, export_ops, writeback
from animamimic_blender_testkit import cylinder, cylinder_rig, lbs, random_motion

ROOT = Path(__file__).resolve().parents[2]
CHECK = ROOT / "tests" / "io" / "threejs_check.mjs"
FPS = 24.0


def _doc(path) -> dict:
    data = Path(path).read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    return json.loads(data[20:20 + n])


def _foreign_rig(obj):
    """An 'imported' Armature deforming obj with three Actions of its own (bones the new rig does not have)."""
    data = bpy.data.armatures.new("Imported")
    arm = bpy.data.objects.new("Imported", data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for n, z in (("OldRoot", 0.0), ("OldTip", 1.5)):
        eb = data.edit_bones.new(n)
        eb.head, eb.tail = (0.5, -1.0, z), (0.5, -1.0, z + 1.0)
    bpy.ops.object.mode_set(mode="OBJECT")
    vg = obj.vertex_groups.new(name="OldRoot")
    vg.add(list(range(len(obj.data.vertices))), 1.0, "REPLACE")
    mod = obj.modifiers.new("Imported", "ARMATURE")
    mod.object = arm
    ad = arm.animation_data_create()
    for i, name in enumerate(("Attack", "Idle", "Run_old")):
        act = bpy.data.actions.new(name)
        act.use_fake_user = True
        ad.action = act
        pb = arm.pose.bones["OldRoot"]
        for f in (1, 5):
            pb.rotation_quaternion = (1, 0.1 * (i + f), 0, 0)
            pb.keyframe_insert("rotation_quaternion", frame=f)
        writeback.stash_action(arm, act, 1)
    ad.action = bpy.data.actions["Attack"]
    return arm


@pytest.fixture()
def result_scene(empty_scene):
    """A mesh that had an imported rig, re-rigged and animated by AnimaMimic: clips Walk (with a physics
    cache) and Run, written through ops/writeback.py exactly as the panel and batch write them."""
    from animamimic_blender_testkit import load_package

    load_package().register()
    rng = np.random.default_rng(29)
    obj = cylinder(empty_scene)
    old = _foreign_rig(obj)
    rig = cylinder_rig(obj, rng)
    arm, warnings = writeback.write_armature(rig, obj)
    walk = random_motion(rng, 6, 3, fps=FPS, names=rig.names, amount=0.4)
    run = random_motion(rng, 4, 3, fps=FPS, names=rig.names, amount=0.4)
    acts, _ = writeback.write_actions(arm, rig, [writeback.ClipMotion("Walk", walk, "/frames/walk"),
                                                 writeback.ClipMotion("Run", run, "/frames/run")], 1)
    rest = bridge.mesh_from_object(obj, rest=True).vertices
    target = lbs(rig, walk, rest) + 0.03 * np.sin(rest * 4.0)[None]
    writeback.write_shape_cache(obj, records.VertexMotion(FPS, target), acts[0], 1, "add")
    return dict(obj=obj, arm=arm, old=old, rig=rig, warnings=warnings, walk=walk, diag=float(
        np.linalg.norm(np.ptp(rest, 0))))


def _export(sc, tmp_path):
    path = tmp_path / "result.glb"
    export_ops.export_objects([sc["obj"], sc["arm"]], str(path), None)
    return path


def test_old_rig_is_kept_but_hidden(result_scene):
    sc = result_scene
    obj, old = sc["obj"], sc["old"]
    mod = obj.modifiers["Imported"]
    assert mod.object == old and not mod.show_viewport and not mod.show_render
    assert "OldRoot" in obj.vertex_groups
    assert {"Attack", "Idle", "Run_old"} <= set(bpy.data.actions.keys())
    assert obj.modifiers[0].object == sc["arm"], "the new rig's modifier comes first"
    assert any("Imported" in w for w in sc["warnings"])


def test_gltf_holds_only_the_clips_each_with_skeleton_and_morphs(result_scene, tmp_path, capfd):
    sc = result_scene
    path = _export(sc, tmp_path)
    out, err = capfd.readouterr()
    assert "not found" not in out + err, "exporter warned about foreign animation targets"
    doc = _doc(path)
    names = sorted(a["name"] for a in doc["animations"])
    assert names == ["Run", "Walk"], names
    nodes = doc["nodes"]
    by = {a["name"]: {(nodes[c["target"]["node"]].get("name"), c["target"]["path"]) for c in a["channels"]}
          for a in doc["animations"]}
    assert any(p == "weights" for _, p in by["Walk"]) and any(p == "rotation" for _, p in by["Walk"])
    assert not any(p == "weights" for _, p in by["Run"])
    joints = {nodes[j]["name"] for s in doc["skins"] for j in s["joints"]}
    assert joints == set(sc["rig"].names)
    # the scene is as it was: active Actions, NLA tracks and mutes
    assert sc["arm"].animation_data.action.name == "Walk"
    assert sc["obj"].data.shape_keys.animation_data.action is not None
    assert all(tr.mute for tr in sc["arm"].animation_data.nla_tracks)
    # Blender's importer keeps each clip as NLA tracks of that name on the Armature and the Key
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    arm2 = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh2 = next(o for o in bpy.data.objects if o.type == "MESH")
    assert {"Walk", "Run"} <= {t.name for t in arm2.animation_data.nla_tracks}
    assert "Walk" in {t.name for t in mesh2.data.shape_keys.animation_data.nla_tracks}


def test_one_clip_reimport_plays_skeleton_and_shape_keys(result_scene, tmp_path):
    sc = result_scene
    ad = sc["arm"].animation_data
    run = bpy.data.actions["Run"]
    ad.nla_tracks.remove(next(t for t in ad.nla_tracks if t.name == "Run"))
    run.use_fake_user = False
    bpy.data.actions.remove(run)
    path = _export(sc, tmp_path)
    assert [a["name"] for a in _doc(path)["animations"]] == ["Walk"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    arm2 = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh2 = next(o for o in bpy.data.objects if o.type == "MESH")
    assert arm2.animation_data.action is not None and "Walk" in arm2.animation_data.action.name
    kad = mesh2.data.shape_keys.animation_data
    assert kad is not None and kad.action is not None and "Walk" in kad.action.name


def test_fbx_holds_only_the_clips(result_scene, tmp_path):
    sc = result_scene
    path = tmp_path / "result.fbx"
    export_ops.export_objects([sc["obj"], sc["arm"]], None, str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(path))
    names = " ".join(a.name for a in bpy.data.actions)
    assert "Walk" in names and "Run" in names
    assert not any(n in names for n in ("Attack", "Idle", "Run_old")), names


def _blender_samples(sc, frames):
    """Blender's depsgraph at scene frames: world skinning matrices (Y-up, as glTF) and shape-key values."""
    arm, obj = sc["arm"], sc["obj"]
    C = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
    out = []
    for f in frames:
        bpy.context.scene.frame_set(int(f))
        dg = bpy.context.evaluated_depsgraph_get()
        ev = arm.evaluated_get(dg)
        A = np.array(ev.matrix_world)
        skin = {}
        for pb in ev.pose.bones:
            B = np.array(arm.data.bones[pb.name].matrix_local)
            S = A @ np.array(pb.matrix) @ np.linalg.inv(B) @ np.linalg.inv(A)
            skin[pb.name] = C @ S @ np.linalg.inv(C)
        morph = {kb.name: float(kb.value) for kb in obj.data.shape_keys.key_blocks[1:]}
        out.append((skin, morph))
    return out


def test_threejs_plays_the_clip_as_blender_does(result_scene, tmp_path):
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the three.js check needs node and npm three@0.170.0")
    if not (ROOT / "node_modules" / "three" / "package.json").is_file():
        pytest.skip("three.js is not installed (npm install three@0.170.0; .ci/install does it)")
    sc = result_scene
    path = _export(sc, tmp_path)
    frames = [1, 2, 4, 6]
    r = subprocess.run([node, str(CHECK), str(path), str(FPS), ",".join(map(str, frames)), "Walk"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:] + r.stdout[-2000:]
    got = json.loads(r.stdout)
    assert got["warnings"] == [], got["warnings"][:3]
    assert [c["name"] for c in got["clips"]] == ["Run", "Walk"]
    walk = next(c for c in got["clips"] if c["name"] == "Walk")
    assert walk["morph_tracks"] >= 1, "the clip carries the morph weights itself"
    assert abs(got["t0"] - 1 / FPS) < 1e-6 and abs(walk["duration"] - 6 / FPS) < 1e-6, \
        "skeleton and morphs both span frames 1-6 (times frame / fps)"
    ref = _blender_samples(sc, frames)
    err_R = err_t = err_w = 0.0
    for s, (skin, morph) in zip(got["samples"], ref):
        assert set(s["skin"]) == set(skin)
        for n, S in skin.items():
            T = np.array(s["skin"][n]).reshape(4, 4).T  # three.js stores column-major
            err_R = max(err_R, float(np.abs(T[:3, :3] - S[:3, :3]).max()))
            err_t = max(err_t, float(np.abs(T[:3, 3] - S[:3, 3]).max()) / sc["diag"])
        w3 = {k: v for m in s["morph"].values() for k, v in m.items()}
        assert set(w3) == set(morph)
        err_w = max(err_w, max(abs(w3[k] - morph[k]) for k in morph))
    print(f"three.js vs Blender over {len(frames)} frames: skinning rotation max {err_R:.2e}, translation max "
          f"{err_t:.2e} of the diagonal, morph weight max {err_w:.2e}")
    assert err_R < 1e-4 and err_t < 1e-4 and err_w < 1e-5


def test_imported_rigged_asset_exports_only_our_clip(empty_scene, assets_dir, tmp_path, capfd):
    """The Fox's own three animations stay in the file, switched off; the export holds our clip alone."""
    from animamimic_blender_testkit import load_package

    load_package().register()
    bpy.ops.import_scene.gltf(filepath=str(assets_dir / "khronos_Fox.glb"))
    obj = next(o for o in bpy.data.objects if o.type == "MESH" and o.find_armature() is not None)
    old_actions = set(bpy.data.actions.keys())
    assert len(old_actions) >= 3
    rest = bridge.mesh_from_object(obj, rest=True).vertices
    lo, hi = rest.min(0), rest.max(0)
    R = np.tile(np.eye(4), (2, 1, 1))
    R[:, :3, 3] = [0.5 * (lo + hi), 0.5 * (lo + hi) + [0, 0, 0.25 * (hi - lo)[2]]]
    V = len(obj.data.vertices)
    up = (rest[:, 2] > 0.5 * (lo + hi)[2]).astype(np.int64)[:, None]
    rig = records.Rig(["body", "head"], [-1, 0], R, up, np.ones((V, 1)))
    arm, _ = writeback.write_armature(rig, obj)
    motion = random_motion(np.random.default_rng(1), 4, 2, fps=FPS, names=rig.names, amount=0.2)
    writeback.write_actions(arm, rig, [writeback.ClipMotion("AnimaMimic", motion, "/frames")], 1)
    capfd.readouterr()
    path = _export(dict(obj=obj, arm=arm), tmp_path)
    out, err = capfd.readouterr()
    assert "not found" not in out + err
    doc = _doc(path)
    assert [a["name"] for a in doc["animations"]] == ["AnimaMimic"]
    assert {doc["nodes"][j]["name"] for s in doc["skins"] for j in s["joints"]} == {"body", "head"}
    assert old_actions <= set(bpy.data.actions.keys()), "the imported rig's Actions are kept in the file"
