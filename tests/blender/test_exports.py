"""Round trips through Blender's own glTF and FBX exporters and importers (real clients), with the
Khronos validator on every glTF file."""
from __future__ import annotations

import json
import struct

import bpy
import numpy as np
from animamimic.animamimic_addon import records
from animamimic.animamimic_addon.io import gltf
from animamimic.ops import bridge
from animamimic_blender_testkit import cylinder, cylinder_rig, gltf_errors, lbs, random_motion


def _export_glb(path, **kw):
    bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB", export_animations=True, export_skins=True,
                              export_morph=True, **kw)


def _animated_cylinder(scene, seed: int, n_frames: int):
    """(mesh object, rig, motion, Armature) of a cylinder rigged and keyed from a seeded random motion."""
    rng = np.random.default_rng(seed)
    obj = cylinder(scene)
    rig = cylinder_rig(obj, rng)
    motion = random_motion(rng, n_frames, 3)
    arm = bridge.rig_to_armature(rig, obj, "CylRig")
    bridge.motion_to_action(rig, motion, arm, "CylAct", frame_start=1)
    return obj, rig, motion, arm


def _nearest(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Index into dst of each src point's nearest neighbour (exporters reorder and split vertices)."""
    out = np.empty(len(src), np.int64)
    for s in range(0, len(src), 512):
        d = ((src[s:s + 512, None, :] - dst[None]) ** 2).sum(-1)
        out[s:s + 512] = d.argmin(1)
    return out


def _reimport_gltf(path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    mesh = next(o for o in bpy.data.objects if o.type == "MESH")
    arm.animation_data.use_nla = False
    return arm, mesh


def _check_reimported_pose(arm, mesh, rest0, posed0, frames, tol):
    """Blender's evaluated re-imported mesh and the engine's LBS of the re-imported rig + action both equal
    the original posed vertices on every frame."""
    action = arm.animation_data.action
    assert tuple(action.frame_range) == (frames[0], frames[-1])
    rig = bridge.armature_to_rig(arm, mesh)
    motion = bridge.action_to_motion(arm, action, None, (frames[0], frames[-1]))
    rest = bridge.mesh_from_object(mesh, rest=True).vertices
    m = _nearest(rest, rest0)
    assert np.abs(rest - rest0[m]).max() < 1e-5 * np.linalg.norm(np.ptp(rest0, 0))
    diag = float(np.linalg.norm(np.ptp(rest0, 0)))
    ours = lbs(rig, motion, rest)
    for i, f in enumerate(frames):
        bpy.context.scene.frame_set(int(f))
        ref = bridge.mesh_from_object(mesh).vertices
        assert np.abs(ref - posed0[i][m]).max() / diag < tol, f"Blender re-import, frame {f}"
        assert np.abs(ours[i] - posed0[i][m]).max() / diag < tol, f"engine on re-import, frame {f}"


def test_validator_helper_detects_errors(tmp_path, gltf_validator, assets_dir):
    """The validation check can fail: a GLB with a wrong accessor count is reported."""
    data = (assets_dir / "khronos_RiggedSimple.glb").read_bytes()
    n = struct.unpack("<I", data[12:16])[0]
    doc = json.loads(data[20:20 + n])
    doc["accessors"][0]["count"] += 7
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    out = data[:12] + struct.pack("<I", len(js)) + data[16:20] + js + data[20 + n:]
    out = out[:8] + struct.pack("<I", len(out)) + out[12:]
    bad = tmp_path / "bad.glb"
    bad.write_bytes(out)
    assert gltf_errors(gltf_validator, bad)
    assert gltf_errors(gltf_validator, assets_dir / "khronos_RiggedSimple.glb") == []


def test_cylinder_rig_gltf_round_trip(empty_scene, tmp_path, gltf_validator):
    rng = np.random.default_rng(10)
    obj = cylinder(empty_scene)
    rig = cylinder_rig(obj, rng)
    motion = random_motion(rng, 5, 3)
    rest0 = bridge.mesh_from_object(obj).vertices
    posed0 = lbs(rig, motion, rest0)
    arm = bridge.rig_to_armature(rig, obj, "CylRig")
    bridge.motion_to_action(rig, motion, arm, "CylAct", frame_start=1)
    path = tmp_path / "cyl.glb"
    _export_glb(path)
    assert gltf_errors(gltf_validator, path) == []
    arm2, mesh2 = _reimport_gltf(path)
    assert sorted(b.name for b in arm2.data.bones) == sorted(rig.names)
    _check_reimported_pose(arm2, mesh2, rest0, posed0, [1, 2, 3, 4, 5], 1e-4)


def test_asset_rig_gltf_round_trip(empty_scene, tmp_path, gltf_validator, assets_dir):
    """The engine's own reading of an asset (io.gltf, no Blender) -> bridge -> Blender export -> re-import."""
    asset = gltf.load_asset(assets_dir / "khronos_Fox.glb")
    motion = gltf.sample_clip(asset, "Walk", 24.0, n_frames=5)
    rig, mesh = asset.rig, asset.mesh
    posed0 = lbs(rig, motion, mesh.vertices)
    obj = bridge.mesh_to_object(mesh, "Fox")
    arm = bridge.rig_to_armature(rig, obj, "FoxRig")
    bridge.motion_to_action(rig, motion, arm, "Walk", frame_start=1)
    diag = mesh.diagonal()
    for i in (0, 4):  # the written armature + action already reproduce the engine's pose in Blender
        empty_scene.frame_set(1 + i)
        assert np.abs(bridge.mesh_from_object(obj).vertices - posed0[i]).max() / diag < 1e-5
    path = tmp_path / "fox.glb"
    _export_glb(path)
    assert gltf_errors(gltf_validator, path) == []
    arm2, mesh2 = _reimport_gltf(path)
    _check_reimported_pose(arm2, mesh2, mesh.vertices, posed0, [1, 2, 3, 4, 5], 1e-4)


def test_cylinder_rig_fbx_round_trip(empty_scene, tmp_path):
    """Blender's FBX exporter + importer: same bones (names, parents, heads) and frame range."""
    obj, rig, motion, arm = _animated_cylinder(empty_scene, 11, 6)
    heads0 = {b.name: np.array(arm.matrix_world @ b.head_local) for b in arm.data.bones}
    parents0 = {b.name: b.parent.name if b.parent else None for b in arm.data.bones}
    empty_scene.frame_start, empty_scene.frame_end = 1, 6  # the FBX exporter bakes the scene's range
    path = tmp_path / "cyl.fbx"
    bpy.ops.export_scene.fbx(filepath=str(path), bake_anim=True, add_leaf_bones=False,
                             bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(path), anim_offset=0.0)  # the importer's default shifts keys by +1 frame
    arm2 = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bones = arm2.data.bones
    assert {b.name: b.parent.name if b.parent else None for b in bones} == parents0
    for b in bones:
        assert np.allclose(np.array(arm2.matrix_world @ b.head_local), heads0[b.name], atol=1e-4)
    action = arm2.animation_data.action
    assert tuple(round(f, 3) for f in action.frame_range) == (1.0, 6.0)
    mesh2 = next(o for o in bpy.data.objects if o.type == "MESH")
    assert sorted(g.name for g in mesh2.vertex_groups) == sorted(rig.names)


def test_shape_key_cache_gltf_has_morph_targets(empty_scene, tmp_path, gltf_validator):
    obj, rig, motion, arm = _animated_cylinder(empty_scene, 12, 4)
    rest = bridge.mesh_from_object(obj, rest=True).vertices
    target = lbs(rig, motion, rest) + 0.03 * np.sin(rest * 4.0)[None]
    bridge.vertex_motion_to_shape_keys(obj, records.VertexMotion(24.0, target), "Cache", frame_start=1)
    path = tmp_path / "cache.glb"
    _export_glb(path)
    assert gltf_errors(gltf_validator, path) == []
    n = struct.unpack("<I", path.read_bytes()[12:16])[0]
    doc = json.loads(path.read_bytes()[20:20 + n])
    prim = doc["meshes"][0]["primitives"][0]
    assert len(prim["targets"]) == 4
    paths = {ch["target"]["path"] for a in doc["animations"] for ch in a["channels"]}
    assert "weights" in paths and "rotation" in paths
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path), disable_bone_shape=True)
    mesh2 = next(o for o in bpy.data.objects if o.type == "MESH")
    assert len(mesh2.data.shape_keys.key_blocks) == 5
