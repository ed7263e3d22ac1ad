"""Cross-check io.gltf against Blender's own glTF importer (bpy), bind mesh and posed frames.

Blender 4.5 agrees to ~1e-6 of the diagonal on the assets below.  It differs from the glTF spec
(and from io.gltf, which the spec-formula tests pin down) where a skinned mesh node's transform
differs from its armature's (Snake's mouth, T-rex's head) and for bone-parented rigid parts whose
nodes' rest pose is not the bind pose (RobotExpressive); those assets are not compared here.
Clips are chosen that key every animated bone: Blender keeps an unkeyed bone's previous pose
when the action changes, where glTF falls back to the node's rest TRS.
"""
import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.blender]

CASES = [("khronos_Fox", "Walk"), ("khronos_CesiumMan", 0), ("khronos_RiggedSimple", 0),
         ("quaternius_Horse", "AnimalArmature|Gallop"), ("quaternius_Wasp", "WaspArmature|Wasp_Attack")]


def _world_vertices(bpy, depsgraph, objects):
    out = []
    for o in objects:
        if o.type != "MESH":
            continue
        oe = o.evaluated_get(depsgraph)
        me = oe.to_mesh()
        co = np.empty(len(me.vertices) * 3, np.float32)
        me.vertices.foreach_get("co", co)
        M = np.array(oe.matrix_world)
        out.append(co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3])
        oe.to_mesh_clear()
    return np.concatenate(out)


def _dist(a, b):
    """Robust symmetric nearest-neighbour distance (99.5th percentile both ways)."""
    from scipy.spatial import cKDTree

    a, b = a[np.isfinite(a).all(1)], b[np.isfinite(b).all(1)]  # Blender leaves NaN-weight vertices NaN
    return max(np.percentile(cKDTree(b).query(a)[0], 99.5), np.percentile(cKDTree(a).query(b)[0], 99.5))


@pytest.mark.parametrize("name,clip", CASES)
def test_matches_blender_importer(assets_dir, name, clip):
    bpy = pytest.importorskip("bpy")
    from animamimic_addon import kinematics
    from animamimic_addon.io import gltf

    bpy.ops.wm.read_factory_settings(use_empty=True)
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=str(assets_dir / f"{name}.glb"))
    shapes = {pb.custom_shape for o in bpy.data.objects if o.pose for pb in o.pose.bones}  # bone display shapes
    objs = [o for o in bpy.data.objects if o not in before and o not in shapes]
    a = gltf.load_asset(str(assets_dir / f"{name}.glb"))
    diag = a.mesh.diagonal()
    mods = [m for o in objs for m in getattr(o, "modifiers", []) if m.type == "ARMATURE"]
    for m in mods:
        m.show_viewport = False
    bind = _world_vertices(bpy, bpy.context.evaluated_depsgraph_get(), objs)
    assert _dist(bind, a.mesh.vertices) < 1e-5 * diag
    for m in mods:
        m.show_viewport = True
    ci = gltf.clip_index(a, clip)
    arm = [o for o in objs if o.type == "ARMATURE"][0]
    act = [x for x in bpy.data.actions if x.name.startswith(a.clips[ci].name)] if a.clips[ci].name != f"clip{ci}" \
        else [arm.animation_data.action]
    arm.animation_data.action = act[0]
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    mo = gltf.sample_clip(a, ci, fps)
    posed = kinematics.motion_vertices(a.rig, mo, a.mesh.vertices)
    f0 = int(round(act[0].frame_range[0]))
    for k in (0, mo.n_frames // 2, mo.n_frames - 1):
        scene.frame_set(f0 + k)
        got = _world_vertices(bpy, bpy.context.evaluated_depsgraph_get(), objs)
        assert _dist(got, posed[k]) < 1e-5 * diag, (name, k)
