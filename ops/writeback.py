"""Writing a result into the Blender scene: the one place the operators and batch.py share.

A result written here looks the same whichever path made it, so a batch ``result.blend``
opened in Blender continues in the panel like a panel result:

* the Armature (ours is marked ``animamimic_rig`` on its data and stored on
  ``Object.animamimic.armature``; a foreign Armature the mesh had is switched off, not deleted),
* one Action per clip, named after the clip, ``Action.animamimic_source`` = its frames, kept
  with a fake user and on a muted NLA track of the same name (the exporter finds every clip
  there); the first clip is the active Action; re-animating replaces an Action of the same name,
* the shape-key cache of a clip: keys ``<clip>_physics_####``, its Action on a muted NLA track of
  the Key named after the clip (so an export merges skeleton and morph channels into one animation),
* the camera: stored on the mesh, in the panel's Camera field and as ``scene.camera``,
* the preview image sequence (the *Write preview* operator's job).
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy

from . import state

OURS_RIG = "animamimic_rig"  # custom property on Armature data AnimaMimic built


def cache_name(action_name: str) -> str:
    """Base name of the shape-key cache of an Action: keys ``<action>_physics_0000`` ..."""
    return f"{action_name}_physics"


@dataclass
class ClipMotion:
    """One fitted clip to write: its Action name, motion (records.Motion) and frames source."""

    name: str
    motion: object
    source: str = ""


# ----------------------------------------------------------------------------- armature

def is_ours(arm) -> bool:
    return arm is not None and arm.type == 'ARMATURE' and bool(arm.data.get(OURS_RIG))


def foreign_armatures(mesh_obj) -> list:
    """Armatures deforming or parenting ``mesh_obj`` that AnimaMimic did not build (an imported rig)."""
    out = []
    for m in mesh_obj.modifiers:
        if m.type == 'ARMATURE' and m.object is not None and not is_ours(m.object) and m.object not in out:
            out.append(m.object)
    p = mesh_obj.parent
    if p is not None and p.type == 'ARMATURE' and not is_ours(p) and p not in out:
        out.append(p)
    return out


def remove_our_armature(mesh_obj) -> list:
    """Remove an Armature AnimaMimic built earlier for ``mesh_obj`` and switch a foreign one off.

    A foreign Armature (an imported rig) keeps its modifier, vertex groups and Actions; its
    modifier is only disabled, so the new rig alone deforms the mesh and is exported.
    Returns warnings.
    """
    warnings = []
    arm = state.find_armature(mesh_obj)
    while arm is not None and is_ours(arm):
        bones = {b.name for b in arm.data.bones}
        for m in [m for m in mesh_obj.modifiers if m.type == 'ARMATURE' and m.object == arm]:
            mesh_obj.modifiers.remove(m)
        for g in [g for g in mesh_obj.vertex_groups if g.name in bones]:
            mesh_obj.vertex_groups.remove(g)
        if mesh_obj.parent == arm:
            mw = mesh_obj.matrix_world.copy()
            mesh_obj.parent = None
            mesh_obj.matrix_world = mw
        data = arm.data
        bpy.data.objects.remove(arm, do_unlink=True)
        if data.users == 0:
            bpy.data.armatures.remove(data)
        mesh_obj.animamimic.armature = None
        arm = state.find_armature(mesh_obj)
    for m in mesh_obj.modifiers:
        if m.type == 'ARMATURE' and m.object is not None and m.show_viewport:
            m.show_viewport = m.show_render = False
            warnings.append(f"disabled the existing Armature modifier {m.name!r} (a new rig replaces it; "
                            f"{m.object.name!r} and its Actions are kept, outside the result and its export)")
    return warnings


def write_armature(rig, mesh_obj, name: str | None = None):
    """A new Armature for ``rig`` deforming ``mesh_obj`` (replacing ours, hiding a foreign one); (arm, warnings)."""
    from . import bridge

    warnings = remove_our_armature(mesh_obj)
    arm = bridge.rig_to_armature(rig, mesh_obj, name or f"{mesh_obj.name}_rig")
    arm.data[OURS_RIG] = True
    # the Armature modifier the exporters and Object.find_armature() see first is ours
    mods = mesh_obj.modifiers
    ours = next(m for m in mods if m.type == 'ARMATURE' and m.object == arm)
    if hasattr(mods, "move"):
        mods.move(list(mods).index(ours), 0)
    mesh_obj.animamimic.armature = arm
    return arm, warnings


def use_armature(mesh_obj, arm) -> None:
    """Animate an Armature the mesh already has (imported rig data): remembered on the mesh, its
    modifier switched on and any other Armature modifier off."""
    mesh_obj.animamimic.armature = arm
    for m in mesh_obj.modifiers:
        if m.type == 'ARMATURE':
            on = m.object == arm
            if m.show_viewport != on or m.show_render != on:
                m.show_viewport = m.show_render = on


# ----------------------------------------------------------------------------- actions

def set_active_action(owner, action) -> None:
    ad = owner.animation_data or owner.animation_data_create()
    ad.action = action
    if hasattr(ad, "action_slot") and ad.action_slot is None and len(getattr(action, "slots", ())):
        ad.action_slot = action.slots[0]


def stash_action(owner, action, frame_start: int, track_name: str | None = None) -> None:
    """Keep ``action`` on a muted NLA track named ``track_name`` (default the Action's name) of ``owner``.

    An earlier track of that name is replaced.  The exporters find every clip there.
    """
    ad = owner.animation_data or owner.animation_data_create()
    name = track_name or action.name
    for tr in list(ad.nla_tracks):
        if tr.name == name or any(s.action == action for s in tr.strips):
            ad.nla_tracks.remove(tr)
    track = ad.nla_tracks.new()
    track.name = name
    strip = track.strips.new(name, int(frame_start), action)
    if hasattr(strip, "action_slot") and strip.action_slot is None and len(getattr(action, "slots", ())):
        strip.action_slot = action.slots[0]
    track.mute = True


def replace_action(arm, old) -> None:
    """Take an earlier Action out of the armature's NLA tracks and the file (it is being replaced)."""
    ad = arm.animation_data
    if ad is not None:
        for tr in list(ad.nla_tracks):
            if any(st.action == old for st in tr.strips):
                ad.nla_tracks.remove(tr)
        if ad.action == old:
            ad.action = None
    old.use_fake_user = False
    bpy.data.actions.remove(old)


def write_actions(arm_obj, rig, clips, frame_start: int = 1, scene=None):
    """One Action per :class:`ClipMotion` on ``arm_obj`` (first one active); returns (actions, warnings)."""
    from . import bridge

    scene = scene or bpy.context.scene
    actions, warnings = [], []
    for c in clips:
        act = bridge.motion_to_action(rig, c.motion, arm_obj, c.name, frame_start=frame_start)
        act.animamimic_source = c.source
        act.use_fake_user = True
        actions.append(act)
    # commit: the new Actions take over the names of earlier ones (re-animating replaces, not .001)
    mesh_obj = next((o for o in bpy.data.objects if o.type == 'MESH' and state.find_armature(o) == arm_obj), None)
    for c, act in zip(clips, actions):
        old = bpy.data.actions.get(c.name)
        if old is not None and old != act:
            replace_action(arm_obj, old)
            act.name = c.name
        keys = mesh_obj.data.shape_keys if mesh_obj is not None else None
        if keys is not None and any(k.name.startswith(f"{cache_name(act.name)}_") for k in keys.key_blocks):
            warnings.append(f"the shape-key cache {cache_name(act.name)} was made for the previous motion: "
                            "run Refine physics again")
    for act in actions:
        stash_action(arm_obj, act, frame_start)
    set_active_action(arm_obj, actions[0])
    scene.frame_start = frame_start
    scene.frame_end = frame_start + clips[0].motion.n_frames - 1
    scene.render.fps = max(1, int(round(clips[0].motion.fps)))
    scene.render.fps_base = max(1, int(round(clips[0].motion.fps))) / float(clips[0].motion.fps)
    return actions, warnings


# ----------------------------------------------------------------------------- shape-key cache

def write_shape_cache(mesh_obj, vmotion, action, frame_start: int = 1, mode: str = "add") -> list:
    """The shape-key cache of ``action`` (keys ``<action>_physics_####``) on ``mesh_obj``; returns the key names."""
    from . import bridge

    older = [a for a in bpy.data.actions if a.get("animamimic_clip") == action.name]
    names = bridge.vertex_motion_to_shape_keys(mesh_obj, vmotion, cache_name(action.name), frame_start=frame_start,
                                               mode=mode)
    key = mesh_obj.data.shape_keys
    sk_action = key.animation_data.action
    for a in older:  # the previous cache of this clip: its keys are gone, so is its Action
        if a != sk_action:
            a.use_fake_user = False
            bpy.data.actions.remove(a)
    sk_action.animamimic_source = getattr(action, "animamimic_source", "")
    sk_action["animamimic_clip"] = action.name
    sk_action.use_fake_user = True
    stash_action(key, sk_action, frame_start, track_name=action.name)
    set_active_action(key, sk_action)
    return names


# ----------------------------------------------------------------------------- camera

def write_camera(cam_rec, mesh_obj, scene=None, name: str | None = None):
    """A camera object for ``cam_rec``: the mesh's canonical camera, the panel's Camera and ``scene.camera``."""
    from . import bridge

    scene = scene or bpy.context.scene
    cam_o = bridge.camera_to_blender(cam_rec, name or f"{mesh_obj.name}_canonical", scene=scene)
    use_camera(cam_o, mesh_obj, scene)
    return cam_o


def use_camera(cam_o, mesh_obj, scene=None) -> None:
    """Make ``cam_o`` the camera the fit uses for ``mesh_obj`` (and the one the panel shows)."""
    scene = scene or bpy.context.scene
    if cam_o.name not in scene.collection.all_objects:
        scene.collection.objects.link(cam_o)
    if mesh_obj is not None:
        mesh_obj.animamimic.camera = cam_o
    scene.animamimic.camera = cam_o
    scene.camera = cam_o


# ----------------------------------------------------------------------------- preview

def write_preview(context, mesh_obj, out_dir: str | None = None, prefix: str | None = None, height: int = 256,
                  max_frames: int = 0) -> list:
    """The *Write preview* image sequence of the mesh's active Action, synchronously; returns the PNG paths."""
    from ..animamimic_addon.job import Job
    from .preview import AMM_OT_write_preview

    context.view_layer.objects.active = mesh_obj
    plan = AMM_OT_write_preview.build_plan(context, max_frames, height, out_dir=out_dir, prefix=prefix)
    paths, _curve = Job(plan.fn, *plan.args, name="preview").run()
    return paths


# ----------------------------------------------------------------------------- one whole result

def write_result(context, mesh_obj, result, action_name: str = "AnimaMimic", source: str = "", arm_obj=None,
                 shape_mode: str = "add", frame_start: int = 1, in_place: bool = False, loop: bool = False,
                 loop_frames: int = 6):
    """A pipeline Result (rig, motion, optional vertex motion, camera) written as a panel result would be.

    ``arm_obj``: an Armature the rig was read from (rig source 'armature'), else a new one is built.
    Returns (armature, action, camera object, warnings).
    """
    from .motion_post import edit_motion

    motion, warnings = edit_motion(result.motion, result.rig, action_name, in_place=in_place, loop=loop,
                                   loop_frames=loop_frames, diagonal=_diagonal(mesh_obj))
    if arm_obj is None:
        arm_obj, w = write_armature(result.rig, mesh_obj)
        warnings += w
    else:
        use_armature(mesh_obj, arm_obj)
    actions, w = write_actions(arm_obj, result.rig, [ClipMotion(action_name, motion, source)], frame_start,
                               context.scene)
    warnings += w
    if result.vertex_motion is not None and not (loop or in_place):
        write_shape_cache(mesh_obj, result.vertex_motion, actions[0], frame_start, shape_mode)
    elif result.vertex_motion is not None:
        warnings.append("the physics pass was not written: it follows the fitted motion, not the looped / "
                        "in-place one (run Refine physics on the edited Action)")
    cam_o = write_camera(result.camera, mesh_obj, context.scene)
    return arm_obj, actions[0], cam_o, warnings


def _diagonal(obj) -> float:
    import numpy as np
    from mathutils import Vector

    bb = np.array([obj.matrix_world @ Vector(c) for c in obj.bound_box])
    return float(np.linalg.norm(bb.max(0) - bb.min(0)))
