"""Shared helpers for tests/blender/test_ops*.py and test_ui*.py (no tests here; loaded by path).

Loads the repository root as package ``animamimic`` (as Blender does for the extension),
registers the add-on (through the top-level register() once it lists our modules, else our
modules directly) and builds small scenes by hand with bpy.
"""
from __future__ import annotations

import importlib
import importlib.util
import sys
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
OP_MODULES = ("properties", "runner", "canonical_ops", "rig_ops", "animate_ops", "physics_ops", "export_ops",
              "preview")
PANEL_MODULES = ("main_panel",)


def load_package():
    if "animamimic" in sys.modules:
        return sys.modules["animamimic"]
    init = ROOT / "__init__.py"
    if init.is_file():
        spec = importlib.util.spec_from_file_location("animamimic", init, submodule_search_locations=[str(ROOT)])
        mod = importlib.util.module_from_spec(spec)
        sys.modules["animamimic"] = mod
        spec.loader.exec_module(mod)
    else:
        mod = types.ModuleType("animamimic")
        mod.__path__ = [str(ROOT)]
        sys.modules["animamimic"] = mod
    return mod


def _lists_ours(pkg_name: str, names) -> bool:
    try:
        mod = importlib.import_module(f"animamimic.{pkg_name}")
    except ImportError:
        return False
    mods = getattr(mod, "MODULES", None)
    return mods is not None and all(n in mods for n in names)


def uses_package_register() -> bool:
    pkg = load_package()
    return hasattr(pkg, "register") and _lists_ours("ops", OP_MODULES) and _lists_ours("panels", PANEL_MODULES)


def _modules():
    load_package()
    return ([importlib.import_module(f"animamimic.ops.{n}") for n in OP_MODULES]
            + [importlib.import_module(f"animamimic.panels.{n}") for n in PANEL_MODULES])


def register():
    import bpy

    if uses_package_register():
        load_package().register()
        return
    for mod in _modules():
        for c in mod.CLASSES:
            bpy.utils.register_class(c)
        if hasattr(mod, "register"):
            mod.register()


def unregister():
    import bpy

    if uses_package_register():
        load_package().unregister()
        return
    for mod in reversed(_modules()):
        if hasattr(mod, "unregister"):
            mod.unregister()
        for c in reversed(mod.CLASSES):
            bpy.utils.unregister_class(c)


def ops(name: str):
    load_package()
    return importlib.import_module(f"animamimic.ops.{name}")


def bridge_has(*names) -> bool:
    try:
        b = ops("bridge")
    except Exception:  # noqa: BLE001 - not written yet / import error
        return False
    return all(hasattr(b, n) for n in names)


def engine_has(module: str, *names) -> bool:
    try:
        m = importlib.import_module(f"animamimic.animamimic_addon.{module}")
    except Exception:  # noqa: BLE001
        return False
    return all(hasattr(m, n) for n in names)


def clean_scene():
    """Empty the file's objects and data and reset the AnimaMimic settings (keeps registration)."""
    import bpy

    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.armatures, bpy.data.actions, bpy.data.cameras,
                 bpy.data.images, bpy.data.lights):
        for idb in list(coll):
            coll.remove(idb)
    sc = bpy.context.scene
    props = sc.animamimic
    props.clips.clear()
    props.last_result = props.last_warnings = ""
    for group in (props, props.weights):
        for p in group.bl_rna.properties:
            if p.identifier not in ("rna_type", "clips", "weights") and not p.is_readonly:
                group.property_unset(p.identifier)
    sc.camera = None
    sc.frame_start, sc.frame_end = 1, 250
    bpy.context.view_layer.update()


def column_mesh(name="Column", rings=6, seg=8, height=2.0, radius=0.25):
    """A closed cylinder mesh object (Z up) linked to the scene, made active and selected."""
    import bpy

    verts = []
    for r in range(rings):
        z = height * r / (rings - 1)
        for s in range(seg):
            a = 2 * np.pi * s / seg
            verts.append((radius * np.cos(a), radius * np.sin(a), z))
    faces = []
    for r in range(rings - 1):
        for s in range(seg):
            a, b = r * seg + s, r * seg + (s + 1) % seg
            faces.append((a, b, b + seg, a + seg))
    faces.append(tuple(range(seg))[::-1])
    faces.append(tuple(range((rings - 1) * seg, rings * seg)))
    me = bpy.data.meshes.new(name)
    me.from_pydata(verts, [], faces)
    me.update()
    obj = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(obj)
    select_only(obj)
    return obj


def select_only(obj):
    import bpy

    vl = bpy.context.view_layer
    vl.update()
    for o in vl.objects:
        if o is not None:
            o.select_set(False)
    if obj is not None:
        obj.select_set(True)
    vl.objects.active = obj


def rig_by_hand(mesh_obj, n_bones=2):
    """An Armature (chain along Z), vertex groups by height and an Armature modifier, built with bpy alone."""
    import bpy

    arm_data = bpy.data.armatures.new(mesh_obj.name + "_arm")
    arm = bpy.data.objects.new(mesh_obj.name + "_arm", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    select_only(arm)
    bpy.ops.object.mode_set(mode='EDIT')
    zs = np.linspace(0, 2.0, n_bones + 1)
    prev = None
    for i in range(n_bones):
        eb = arm_data.edit_bones.new(f"b{i}")
        eb.head, eb.tail = (0, 0, zs[i]), (0, 0, zs[i + 1])
        if prev is not None:
            eb.parent, eb.use_connect = prev, True
        prev = eb
    bpy.ops.object.mode_set(mode='OBJECT')
    co = np.array([v.co[:] for v in mesh_obj.data.vertices])
    for i in range(n_bones):
        g = mesh_obj.vertex_groups.new(name=f"b{i}")
        for vi, z in enumerate(co[:, 2]):
            w = float(np.clip(1 - abs(z - 0.5 * (zs[i] + zs[i + 1])) / (zs[1] - zs[0]), 0, 1))
            if w > 0:
                g.add([vi], w, 'REPLACE')
    mod = mesh_obj.modifiers.new("Armature", 'ARMATURE')
    mod.object = arm
    mesh_obj.parent = arm
    select_only(mesh_obj)
    return arm


def animate_by_hand(arm, frames=(1, 10), name="HandAction"):
    import bpy

    bpy.context.scene.frame_set(frames[0])
    pb = arm.pose.bones[-1]
    pb.rotation_mode = 'QUATERNION'
    pb.rotation_quaternion = (1, 0, 0, 0)
    pb.keyframe_insert("rotation_quaternion", frame=frames[0])
    pb.rotation_quaternion = (0.92388, 0.38268, 0, 0)
    pb.keyframe_insert("rotation_quaternion", frame=frames[1])
    act = arm.animation_data.action
    act.name = name
    return act


def add_camera(name="Cam", location=(0, -6, 1), rotation=(np.pi / 2, 0, 0)):
    import bpy

    cd = bpy.data.cameras.new(name)
    cam = bpy.data.objects.new(name, cd)
    cam.location = location
    cam.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    return cam




def is_registered() -> bool:
    import bpy

    return hasattr(bpy.types.Scene, "animamimic") and hasattr(bpy.ops.animamimic, "animate")


def ensure_registered():
    if not is_registered():
        register()


def operator_scene(output_dir=None):
    """Body of the operator tests' scene fixture: registered, a clean scene (results in ``output_dir`` on the
    CPU when given), and any job still running cancelled afterwards."""
    import bpy

    ensure_registered()
    clean_scene()
    if output_dir is not None:
        props = bpy.context.scene.animamimic
        props.output_dir = str(output_dir)
        props.device = "cpu"
    yield bpy.context.scene
    ops("runner").cancel_current()
