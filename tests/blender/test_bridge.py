"""Blender bridge against Blender itself: the depsgraph is the reference for every check."""
from __future__ import annotations

import math

import bpy
import numpy as np
import pytest
from animamimic.animamimic_addon import records
from animamimic.animamimic_addon.errors import InputError
from animamimic.animamimic_addon.io import blender_math as bm
from animamimic.ops import bridge
from animamimic_blender_testkit import cylinder, cylinder_rig, lbs, random_motion

ASSETS = ["khronos_CesiumMan", "khronos_Fox", "khronos_RiggedSimple", "quaternius_Horse", "quaternius_Snake",
          "quaternius_Trex", "quaternius_Wasp", "threejs_RobotExpressive"]


# ----------------------------------------------------------------------------- Blender as the reference

@pytest.mark.parametrize("asset", ASSETS)
def test_engine_lbs_matches_blender_depsgraph(empty_scene, assets_dir, asset):
    """Import with Blender's glTF importer, read rig + action through the bridge, pose with the engine's
    LBS and compare with Blender's evaluated mesh on 5 frames, for every mesh the armature deforms
    (skinned through the Armature modifier or bone-parented rigid parts).  Morph targets are muted
    (the engine's Motion has no morph channels); NLA is off so the active action alone plays."""
    bpy.ops.import_scene.gltf(filepath=str(assets_dir / f"{asset}.glb"), disable_bone_shape=True)
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    assert len(arms) == 1
    arm = arms[0]
    action = arm.animation_data.action
    assert action is not None
    arm.animation_data.use_nla = False
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and bridge.deforming_armature(o)[0] == arm]
    assert meshes
    for m in meshes:
        if m.data.shape_keys is not None:
            for kb in m.data.shape_keys.key_blocks:
                kb.mute = True
    f0, f1 = math.ceil(action.frame_range[0]), math.floor(action.frame_range[1])
    motion = bridge.action_to_motion(arm, action, None, (f0, f1))
    frames = bridge.action_frames(action, motion.fps, (f0, f1))
    assert motion.n_frames == len(frames) == f1 - f0 + 1
    idx = np.unique(np.linspace(0, motion.n_frames - 1, 5).round().astype(int))
    moved = 0.0
    for m in meshes:
        rig = bridge.armature_to_rig(arm, m)
        rig.validate(len(m.data.vertices))
        rest = bridge.mesh_from_object(m, rest=True)
        posed = lbs(rig, motion, rest.vertices, idx)
        keep = np.ones(rest.n_vertices, bool)
        keep[rig.meta["unweighted"]] = False  # no weight at all in the file (Wasp: 6 NaN rows); Blender keeps them put
        diag = rest.diagonal()
        for k, i in enumerate(idx):
            empty_scene.frame_set(int(frames[i]))
            ref = bridge.mesh_from_object(m).vertices
            err = np.abs(posed[k] - ref)[keep].max() / diag
            assert err < 1e-4, f"{asset}/{m.name} frame {frames[i]}: engine LBS off by {err:.2e} of the diagonal"
            moved = max(moved, np.abs(ref - rest.vertices).max() / diag)
    assert moved > 1e-3  # the clip really moves the mesh
    if asset == "quaternius_Wasp":
        assert sum(len(bridge.armature_to_rig(arm, m).meta["unweighted"]) for m in meshes) == 6


# ----------------------------------------------------------------------------- mesh reading

def _two_cubes(scene):
    v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], np.float32)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    verts = np.vstack([v, v + [3, 0, 0]])
    faces = [q for q in quads] + [[i + 8 for i in q] for q in quads]
    me = bpy.data.meshes.new("cubes")
    me.from_pydata(verts.tolist(), [], faces)
    uv = me.uv_layers.new(name="UVMap")
    nl = len(me.loops)
    uvs = np.random.default_rng(0).random((nl, 2)).astype(np.float32)
    uv.uv.foreach_set("vector", uvs.ravel())
    obj = bpy.data.objects.new("cubes", me)
    scene.collection.objects.link(obj)
    obj.location = (1, 2, 3)
    obj.rotation_euler = (0.3, -0.2, 0.5)
    obj.scale = (2, 1, 0.5)
    return obj, uvs


def _use_nodes(mat):
    if bpy.app.version < (5, 0, 0):  # 5.0: materials always use nodes (use_nodes is deprecated)
        mat.use_nodes = True


def test_mesh_from_object_world_uv_parts_and_colour(empty_scene):
    obj, uvs = _two_cubes(empty_scene)
    red = bpy.data.materials.new("red")
    _use_nodes(red)
    bsdf = red.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (0.2, 0.05, 0.01, 1)
    tex = bpy.data.materials.new("tex")
    _use_nodes(tex)
    img = bpy.data.images.new("img", 2, 3)  # width 2, height 3; Blender stores the bottom row first
    px = np.zeros((3, 2, 4), np.float32)
    px[..., 3] = 1
    px[0, :, 0] = 1.0  # bottom row red
    px[2, :, 2] = 1.0  # top row blue
    img.pixels.foreach_set(px.ravel())
    node = tex.node_tree.nodes.new("ShaderNodeTexImage")
    node.image = img
    tex.node_tree.links.new(node.outputs["Color"], tex.node_tree.nodes["Principled BSDF"].inputs["Base Color"])
    obj.data.materials.append(red)
    obj.data.materials.append(tex)
    obj.data.polygons.foreach_set("material_index", np.array([0] * 6 + [1] * 6, np.int32))
    bpy.context.view_layer.update()

    m = bridge.mesh_from_object(obj)
    M = np.array(obj.matrix_world)
    co = np.array([v.co for v in obj.data.vertices])
    assert np.allclose(m.vertices, co @ M[:3, :3].T + M[:3, 3], atol=1e-5)
    assert m.n_faces == 24 and m.faces.max() == 15
    assert sorted(np.unique(m.part_ids).tolist()) == [0, 1] and (m.part_ids[:8] == 0).all()
    # per-corner UVs come from the triangle's loops
    tri_loops = np.array([t.loops[:] for t in obj.data.loop_triangles])
    assert np.allclose(m.uv, uvs[tri_loops])
    # outward normals survive the (positive-determinant) world transform
    centre = m.vertices[:8].mean(0)
    assert (((m.vertices[:8] - centre) * m.normals[:8]).sum(1) > 0).all()
    assert m.texture.shape == (3, 2, 3)
    assert np.allclose(m.texture[0], [0, 0, 1]) and np.allclose(m.texture[2], [1, 0, 0])  # row 0 = top
    assert np.allclose(m.color[:12], bm.linear_to_srgb(np.array([0.2, 0.05, 0.01])), atol=1e-6)
    assert np.allclose(m.color[12:], 1.0)  # textured faces: white factor, the texture carries the colour


def test_mesh_from_object_mirrored_keeps_winding(empty_scene):
    obj, _ = _two_cubes(empty_scene)
    obj.scale = (-1, 1, 1)
    bpy.context.view_layer.update()
    m = bridge.mesh_from_object(obj)
    a, b, c = (m.vertices[m.faces[:, i]] for i in range(3))
    fn = np.cross(b - a, c - a)
    centre = np.where(m.part_ids[m.faces[:, 0]][:, None] == 0, m.vertices[:8].mean(0), m.vertices[8:].mean(0))
    assert ((fn * (a - centre)).sum(1) > 0).all()


def test_mesh_to_object_round_trip(empty_scene):
    rng = np.random.default_rng(5)
    v = rng.normal(size=(30, 3)).astype(np.float32)
    f = np.array([[i, (i + 1 + k) % 30, (i + 2 + 2 * k) % 30] for k in (0, 4) for i in range(20)])  # distinct
    uv = rng.random((40, 3, 2)).astype(np.float32)
    col = rng.random((40, 3, 3)).astype(np.float32)
    obj = bridge.mesh_to_object(records.Mesh(v, f, uv=uv, color=col, name="soup"))
    back = bridge.mesh_from_object(obj)
    assert np.allclose(back.vertices, v, atol=1e-6) and (back.faces == f).all()
    # Blender converts sRGB through its colour pipeline
    assert np.allclose(back.uv, uv, atol=1e-6) and np.allclose(back.color, col, atol=2e-4)
    with pytest.raises(InputError, match="out of range"):
        bridge.mesh_to_object(records.Mesh(v, f + 30))
    with pytest.raises(InputError, match="no faces"):
        bridge.mesh_to_object(records.Mesh(v, np.zeros((0, 3))))


def test_bad_input_one_line_errors(empty_scene):
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    empty_scene.collection.objects.link(cam)
    with pytest.raises(InputError, match="'Cam'.*not a mesh") as e:
        bridge.mesh_from_object(cam)
    assert "\n" not in str(e.value)
    me = bpy.data.meshes.new("pts")
    me.from_pydata([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1)], [])
    pts = bpy.data.objects.new("pts", me)
    empty_scene.collection.objects.link(pts)
    with pytest.raises(InputError, match="'pts'.*no faces"):
        bridge.mesh_from_object(pts)
    with pytest.raises(InputError, match="nothing selected"):
        bridge.mesh_from_object(None)
    with pytest.raises(InputError, match="not an armature"):
        bridge.armature_to_rig(pts)


# ----------------------------------------------------------------------------- writing rigs and actions

def test_bone_matrix_math_matches_blender(empty_scene):
    """blender_math.bone_matrix (numpy) reproduces Bone.matrix_local, including bones along -Y."""
    rng = np.random.default_rng(3)
    heads = rng.normal(size=(8, 3))
    dirs = rng.normal(size=(8, 3))
    dirs[0], dirs[1], dirs[2] = (0, -1, 0), (0, 1, 0), (1e-4, -1, 0)
    tails = heads + dirs
    rolls = rng.uniform(-3, 3, 8)
    arm = bpy.data.objects.new("A", bpy.data.armatures.new("A"))
    empty_scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for i in range(8):
        eb = arm.data.edit_bones.new(f"b{i}")
        eb.head, eb.tail, eb.roll = heads[i].tolist(), tails[i].tolist(), float(rolls[i])
    bpy.ops.object.mode_set(mode="OBJECT")
    ours = bm.bone_matrix(heads, tails, rolls)
    theirs = np.array([np.array(arm.data.bones[f"b{i}"].matrix_local) for i in range(8)])
    assert np.abs(ours - theirs).max() < 1e-4
    # roll_for_z turns the bone's Z onto the requested axis (projected)
    want = rng.normal(size=(8, 3))
    r = bm.roll_for_z(heads, tails, want)
    z = bm.bone_matrix(heads, tails, r)[:, :3, 2]
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    wp = want - (want * d).sum(1, keepdims=True) * d
    assert np.allclose(z, wp / np.linalg.norm(wp, axis=1, keepdims=True), atol=1e-6)


def test_rig_and_motion_to_blender_match_engine(empty_scene):
    """Engine Rig + Motion -> Armature + Action: Blender's deformed mesh equals the engine's LBS, and
    reading the armature and action back reproduces the same posed vertices."""
    rng = np.random.default_rng(0)
    obj = cylinder(empty_scene)
    rig = cylinder_rig(obj, rng)
    motion = random_motion(rng, 4, 3)
    rest = bridge.mesh_from_object(obj).vertices
    n_obj = len(bpy.data.objects)
    arm = bridge.rig_to_armature(rig, obj, "CylRig")
    assert len(bpy.data.objects) == n_obj + 1 and obj.parent == arm
    assert np.allclose(np.array(obj.matrix_world), np.array(arm.matrix_world) @ np.array(obj.matrix_world))
    assert [g.name for g in obj.vertex_groups] == rig.names
    action = bridge.motion_to_action(rig, motion, arm, "CylAct", frame_start=1)
    ad = arm.animation_data
    assert ad.action == action
    if hasattr(action, "slots"):  # 4.4+: the slot must be assigned or nothing animates
        assert ad.action_slot is not None and len(action.slots) == 1
    assert tuple(action.frame_range) == (1.0, 4.0)
    posed = lbs(rig, motion, rest)
    diag = float(np.linalg.norm(np.ptp(rest, 0)))
    for t in range(4):
        empty_scene.frame_set(1 + t)
        ref = bridge.mesh_from_object(obj).vertices
        assert np.abs(ref - posed[t]).max() / diag < 1e-5
        assert np.abs(ref - rest).max() / diag > 1e-2
    # back through the reader: other rest frames (Blender's), same deformation
    rig2 = bridge.armature_to_rig(arm, obj)
    assert rig2.names == rig.names and (rig2.parents == rig.parents).all()
    assert np.allclose(rig2.heads, rig.heads, atol=1e-5)
    assert np.allclose(rig2.dense_weights(), rig.dense_weights(), atol=1e-6)
    motion2 = bridge.action_to_motion(arm, action, 24.0, (1, 4))
    assert motion2.n_frames == 4
    assert np.abs(lbs(rig2, motion2, bridge.mesh_from_object(obj, rest=True).vertices) - posed).max() / diag < 1e-5


def test_motion_to_action_scales_frames_to_scene_fps(empty_scene):
    rng = np.random.default_rng(1)
    obj = cylinder(empty_scene)
    rig = cylinder_rig(obj, rng)
    arm = bridge.rig_to_armature(rig, obj)
    motion = random_motion(rng, 3, 3, fps=12.0, names=["tip", "mid", "root"])  # other joint order
    act = bridge.motion_to_action(rig, motion, arm, "Half", frame_start=10, fps=24.0)
    assert tuple(act.frame_range) == (10.0, 14.0)
    back = bridge.action_to_motion(arm, act, 12.0, (10, 14), rig=rig)
    order = [2, 1, 0]
    assert np.allclose(back.rotations, motion.rotations[:, order], atol=1e-5)
    assert np.allclose(back.translations, motion.translations[:, order], atol=1e-5)


def test_writers_leave_nothing_on_failure(empty_scene):
    rng = np.random.default_rng(2)
    obj = cylinder(empty_scene)
    rig = cylinder_rig(obj, rng)
    before = (len(bpy.data.objects), len(bpy.data.armatures), len(obj.vertex_groups), len(obj.modifiers))
    bad = records.Rig(rig.names, rig.parents, rig.rest, rig.skin_index[:-1], rig.skin_weight[:-1])
    with pytest.raises(InputError, match="weights cover"):
        bridge.rig_to_armature(bad, obj)
    long = records.Rig(["x" * 80, "mid", "tip"], rig.parents, rig.rest, rig.skin_index, rig.skin_weight)
    with pytest.raises(InputError, match="names were changed"):  # Blender truncates names > 63 bytes
        bridge.rig_to_armature(long, obj)
    assert (len(bpy.data.objects), len(bpy.data.armatures), len(obj.vertex_groups), len(obj.modifiers)) == before
    arm = bridge.rig_to_armature(rig, obj)
    n_actions = len(bpy.data.actions)
    nan = random_motion(rng, 2, 3)
    nan.rotations[1, 1, 0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        bridge.motion_to_action(rig, nan, arm)
    with pytest.raises(InputError, match="no channel"):
        bridge.motion_to_action(rig, random_motion(rng, 2, 3, names=["a", "b", "c"]), arm)
    assert len(bpy.data.actions) == n_actions


# ----------------------------------------------------------------------------- shape-key cache

@pytest.mark.parametrize("mode", ["add", "replace"])
def test_shape_key_cache_plays_target(empty_scene, mode):
    """VertexMotion -> one keyed shape key per frame; the evaluated mesh equals the target on every frame,
    on top of the Armature ('add') or instead of it ('replace'); writing again replaces the cache."""
    rng = np.random.default_rng(4)
    obj = cylinder(empty_scene)
    rig = cylinder_rig(obj, rng)
    arm = bridge.rig_to_armature(rig, obj)
    motion = random_motion(rng, 4, 3)
    bridge.motion_to_action(rig, motion, arm, "Act", frame_start=1)
    rest = bridge.mesh_from_object(obj, rest=True).vertices
    posed = lbs(rig, motion, rest)
    bulge = 0.05 * np.sin(np.arange(4)[:, None, None] + rest[None, :, :] * 3.0)
    target = (posed + bulge).astype(np.float32)
    vm = records.VertexMotion(24.0, target)
    for _ in range(2):
        names = bridge.vertex_motion_to_shape_keys(obj, vm, "Cache", frame_start=1, mode=mode)
    kb = obj.data.shape_keys.key_blocks
    assert len(kb) == 5 and names == [f"Cache_{i:04d}" for i in range(4)]
    diag = float(np.linalg.norm(np.ptp(rest, 0)))
    for t in range(4):
        empty_scene.frame_set(1 + t)
        assert [round(kb[n].value, 6) for n in names] == [1.0 if i == t else 0.0 for i in range(4)]
        got = bridge.mesh_from_object(obj).vertices
        assert np.abs(got - target[t]).max() / diag < 1e-5, mode
    arm_mods = [m for m in obj.modifiers if m.type == "ARMATURE"]
    assert all(m.show_viewport == (mode == "add") for m in arm_mods)


def test_shape_key_cache_on_bone_parented_part(empty_scene, assets_dir):
    """A rigid part parented to a bone (RobotExpressive's foot) follows its world matrix; the cache
    still lands exactly on the target."""
    bpy.ops.import_scene.gltf(filepath=str(assets_dir / "threejs_RobotExpressive.glb"), disable_bone_shape=True)
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    arm.animation_data.use_nla = False
    foot = bpy.data.objects["Foot.L"]
    assert bridge.deforming_armature(foot) == (arm, "BONE")
    frames = [5, 6, 7]
    ref = []
    for f in frames:
        empty_scene.frame_set(f)
        ref.append(bridge.mesh_from_object(foot).vertices)
    ref = np.stack(ref)
    diag = float(np.linalg.norm(np.ptp(ref[0], 0)))
    target = ref + 0.05 * diag * np.sin(ref * 10.0 / diag)
    bridge.vertex_motion_to_shape_keys(foot, records.VertexMotion(24.0, target), "Cache", frame_start=5)
    for i, f in enumerate(frames):
        empty_scene.frame_set(f)
        assert np.abs(bridge.mesh_from_object(foot).vertices - target[i]).max() / diag < 1e-5


def test_shape_key_cache_bad_input(empty_scene):
    obj = cylinder(empty_scene)
    V = len(obj.data.vertices)
    with pytest.raises(InputError, match="needs"):
        bridge.vertex_motion_to_shape_keys(obj, records.VertexMotion(24, np.zeros((2, V + 1, 3))), "C")
    with pytest.raises(InputError, match="mode"):
        bridge.vertex_motion_to_shape_keys(obj, records.VertexMotion(24, np.zeros((2, V, 3))), "C", mode="x")
    assert obj.data.shape_keys is None


# ----------------------------------------------------------------------------- cameras

def test_camera_round_trip_and_projection(empty_scene):
    from animamimic.animamimic_addon import camera as rcam
    from bpy_extras.object_utils import world_to_camera_view

    K = np.array([[700.0, 0, 300.0], [0, 700.0, 250.0], [0, 0, 1]])
    w2c = rcam.look_at(np.array([3.0, -4.0, 2.0]), np.array([0.0, 0.0, 0.5]))
    cam = records.Camera(K, w2c, 640, 480, near=0.1, far=50.0)
    obj = bridge.camera_to_blender(cam, "Cam")
    bpy.context.view_layer.update()
    back = bridge.camera_from_blender(obj, empty_scene)
    assert np.allclose(back.K, cam.K, atol=1e-4) and np.allclose(back.world_to_cam, cam.world_to_cam, atol=1e-6)
    assert (back.width, back.height) == (640, 480)
    pts = np.random.default_rng(0).normal(size=(20, 3)) * 0.5
    uv, z = cam.project(pts)
    from mathutils import Vector
    for p, (u, v) in zip(pts, uv):
        ndc = world_to_camera_view(empty_scene, obj, Vector(p))
        assert abs(ndc.x * 640 - u) < 1e-3 and abs((1 - ndc.y) * 480 - v) < 1e-3
    with pytest.raises(InputError, match="not a camera"):
        bridge.camera_from_blender(None, empty_scene)


def test_branching_rig_in_breadth_first_order(empty_scene):
    """Blender stores bones depth-first; a rig listed breadth-first (as the heuristic rigger does) must
    still build, and its Action must deform the mesh exactly like the engine's LBS."""
    rng = np.random.default_rng(3)
    obj = cylinder(empty_scene)
    M = np.array(obj.matrix_world)
    pts = bm.transform_points(M, np.array([[0, 0, 0.0], [0.3, 0, 1.0], [-0.3, 0, 1.0], [0.3, 0, 2.0], [-0.3, 0, 2.0]]))
    rest = np.tile(np.eye(4), (5, 1, 1))
    rest[:, :3, 3] = pts
    names = ["root", "a_00", "b_00", "a_01", "b_01"]  # breadth-first: depth-first would be root a_00 a_01 b_00 b_01
    parents = [-1, 0, 0, 1, 2]
    V = len(obj.data.vertices)
    verts = bridge.mesh_from_object(obj).vertices
    d = np.linalg.norm(verts[:, None] - pts[None], axis=-1)
    k = np.argsort(d, 1)[:, :2]
    w = np.take_along_axis(1.0 / (d + 1e-3), k, 1)
    rig = records.Rig(names, parents, rest, k, w / w.sum(1, keepdims=True))
    arm = bridge.rig_to_armature(rig, obj, "BranchRig")
    assert [b.name for b in arm.data.bones] != names  # Blender did reorder them
    motion = random_motion(rng, 3, 5)
    bridge.motion_to_action(rig, motion, arm, "BranchAct", frame_start=1)
    posed = lbs(rig, motion, verts)
    diag = float(np.linalg.norm(np.ptp(verts, 0)))
    for t in range(3):
        empty_scene.frame_set(1 + t)
        assert np.abs(bridge.mesh_from_object(obj).vertices - posed[t]).max() / diag < 1e-5
    assert V == len(verts)
