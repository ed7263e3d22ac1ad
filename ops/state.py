"""Workflow state read from the scene: which mesh, rig, camera, clips and actions there are.

Every operator's poll() and the panel use these, so a disabled button and the reason
shown next to it always agree.
"""
from __future__ import annotations

import os

import bpy


class basis_shape:
    """Context manager: show only the Basis shape key while reading the rest mesh (a physics cache is ignored)."""

    def __init__(self, obj):
        self.obj = obj
        self.saved = None

    def __enter__(self):
        keys = self.obj.data.shape_keys if self.obj is not None and self.obj.type == 'MESH' else None
        if keys is not None and len(keys.key_blocks):
            self.saved = (self.obj.show_only_shape_key, self.obj.active_shape_key_index)
            self.obj.show_only_shape_key = True
            self.obj.active_shape_key_index = 0
        return self.obj

    def __exit__(self, *exc):
        if self.saved is not None:
            self.obj.show_only_shape_key, self.obj.active_shape_key_index = self.saved
        return False


def rest_mesh(obj):
    """Engine Mesh of ``obj`` at rest: Armature in rest position, Basis shape only (via the bridge)."""
    from . import bridge

    with basis_shape(obj):
        return bridge.mesh_from_object(obj, rest=True)


def settings(context):
    return context.scene.animamimic


def selection(context):
    """(scene, its AnimaMimic settings, the selected mesh object): what an operator's plan starts from."""
    return context.scene, settings(context), active_mesh(context)


def active_mesh(context):
    """The active object when it is a mesh (also when an armature of it is active: its mesh)."""
    obj = getattr(context, "active_object", None)
    if obj is None and getattr(context, "view_layer", None) is not None:
        obj = context.view_layer.objects.active
    if obj is None:
        return None
    if obj.type == 'MESH':
        return obj
    if obj.type == 'ARMATURE':
        for child in obj.children:
            if child.type == 'MESH' and find_armature(child) == obj:
                return child
    return None


def find_armature(mesh_obj):
    """The Armature deforming ``mesh_obj``: the one AnimaMimic stored, else a modifier's, else the parent."""
    if mesh_obj is None:
        return None
    st = getattr(mesh_obj, "animamimic", None)
    arm = st.armature if st is not None else None
    if arm is not None and arm.name in bpy.data.objects and arm.type == 'ARMATURE':
        return arm
    for mod in mesh_obj.modifiers:
        if mod.type == 'ARMATURE' and mod.object is not None:
            return mod.object
    if mesh_obj.parent is not None and mesh_obj.parent.type == 'ARMATURE':
        return mesh_obj.parent
    return None


def camera_for(context, mesh_obj):
    """Camera the fit uses: the panel's Camera field, else the mesh's canonical camera, else the scene camera.

    The field comes first so that the camera shown is the camera used, also when it is set after
    the canonical view was rendered (rendering it fills the field in).
    """
    st = getattr(mesh_obj, "animamimic", None) if mesh_obj is not None else None
    for cam in (settings(context).camera, (st.camera if st is not None else None), context.scene.camera):
        if cam is not None and cam.type == 'CAMERA' and cam.name in bpy.data.objects:
            return cam
    return None


def active_action(arm_obj):
    ad = arm_obj.animation_data if arm_obj is not None else None
    return ad.action if ad is not None else None


def clip_action_name(props, clip, index: int) -> str:
    base = clip.name.strip() or props.action_name.strip() or "AnimaMimic"
    return base if index == 0 or clip.name.strip() else f"{base}.{index:03d}"


def enabled_clips(props):
    """[(index, clip)] of clips switched on."""
    return [(i, c) for i, c in enumerate(props.clips) if c.enabled]


def clip_problem(clip) -> str | None:
    if not clip.path.strip():
        return f"clip {clip.name or '(unnamed)'}: no frames folder set"
    p = bpy.path.abspath(clip.path)
    if not os.path.exists(p):
        return f"frames not found: {p}"
    return None


def output_dir(context, mesh_obj=None) -> str:
    """Folder for canonical view, previews and reports (next to the .blend when saved)."""
    props = settings(context)
    if props.output_dir.strip():
        base = bpy.path.abspath(props.output_dir)
    elif bpy.data.filepath:
        base = os.path.join(os.path.dirname(bpy.data.filepath), "animamimic")
    else:
        import tempfile

        base = os.path.join(tempfile.gettempdir(), "animamimic")
    if mesh_obj is not None:
        base = os.path.join(base, bpy.path.clean_name(mesh_obj.name))
    return os.path.abspath(base)


def cache_dir(context, mesh_obj=None) -> str:
    """Processed-reference cache: the scene's cache folder, else the preferences', else inside the output folder."""
    from .properties import addon_preferences

    props = settings(context)
    if props.cache_dir.strip():
        return os.path.abspath(bpy.path.abspath(props.cache_dir))
    prefs = addon_preferences()
    if prefs is not None and getattr(prefs, "cache_dir", "").strip():
        return os.path.abspath(bpy.path.abspath(prefs.cache_dir))
    return os.path.join(output_dir(context, mesh_obj), "cache")


def stage(context) -> str:
    """Workflow state: 'nothing', 'mesh', 'rigged', 'animated' (for the panel and tests)."""
    mesh = active_mesh(context)
    if mesh is None:
        return "nothing"
    arm = find_armature(mesh)
    if arm is None:
        return "mesh"
    return "animated" if active_action(arm) is not None else "rigged"
