"""Artist settings stored on the Scene / Object (saved with the .blend) and live job status.

* ``Scene.animamimic`` (:class:`AMM_Settings`): reference clips, camera, rig source,
  quality, loss weights, device, stage 2, loop / root motion, output folders, last result.
* ``Object.animamimic`` (:class:`AMM_ObjectState`): what the pipeline made for this mesh
  (its canonical camera, its armature, where its files went).
* ``WindowManager.animamimic_status`` (:class:`AMM_Status`): live progress (not saved).
* ``Action.animamimic_source``: the frames folder an Action was fitted to.

Values are read by attribute only (Blender 5.0 removed ``id["prop"]`` access to
``bpy.props`` values).
"""
from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from ..animamimic_addon import plugins
from ..animamimic_addon.fit.config import LossWeights

_LW = LossWeights()
WEIGHT_NAMES = ("rgb", "mask", "track", "depth", "cover", "smooth1", "smooth2", "reg")

# (identifier, name, description, icon, number): the numbers keep saved files' choices when the order changes
RIG_SOURCES = (
    ("armature", "Use existing Armature", "Animate the Armature the mesh already has (modifier or parent), "
                                          "e.g. an imported rigged asset", 'ARMATURE_DATA', 1),
    ("heuristic", "Automatic", "Build a skeleton and skin weights from the mesh (no model weights needed); an "
                               "existing Armature is kept but switched off", 'NONE', 0),
    ("file", "Rig file", "Take the rig from a rigged .glb/.gltf, a UniRig .npz or a RigNet .txt "
                         "(an FBX rig: import it and use the existing Armature)", 'NONE', 2),
    ("unirig", "UniRig output", "Take the rig from UniRig's output file, or run UniRig from a local checkpoint",
     'NONE', 3),
    ("rignet", "RigNet output", "Take the rig from RigNet's output file", 'NONE', 4),
)
PRESETS = (
    ("quick", "Quick", "Low resolution, few iterations (CPU, minutes)"),
    ("default", "Default", "Balanced"),
    ("high", "High", "High resolution, many iterations (GPU recommended)"),
)
DEVICES = (
    ("auto", "Auto", "CUDA when torch sees a GPU, else CPU"),
    ("cpu", "CPU", "Run on the CPU"),
    ("cuda", "CUDA", "Run on the NVIDIA GPU"),
)


def _is_camera(self, obj):
    return obj.type == 'CAMERA'


def _is_armature(self, obj):
    return obj.type == 'ARMATURE'


class AMM_LossWeights(bpy.types.PropertyGroup):
    """Stage 1 loss weights (mirrors animamimic_addon.fit.config.LossWeights)."""

    rgb: FloatProperty(name="RGB", default=_LW.rgb, min=0.0, soft_max=10.0, description="Rendered colour vs frame")
    mask: FloatProperty(name="Mask", default=_LW.mask, min=0.0, soft_max=10.0, description="Silhouette vs mask")
    track: FloatProperty(name="Tracks", default=_LW.track, min=0.0, soft_max=10.0,
                         description="Projected surface points vs 2D tracks")
    depth: FloatProperty(name="Depth", default=_LW.depth, min=0.0, soft_max=10.0,
                         description="Point depth vs estimated depth (needs a depth plug-in)")
    cover: FloatProperty(name="Coverage", default=_LW.cover, min=0.0, soft_max=10.0,
                         description="Parts of the mask the mesh leaves empty pull the nearest part of the mesh "
                                     "(off when Mask is 0)")
    smooth1: FloatProperty(name="Smooth (velocity)", default=_LW.smooth1, min=0.0, soft_max=10.0,
                           description="First-order vertex differences across frames")
    smooth2: FloatProperty(name="Smooth (acceleration)", default=_LW.smooth2, min=0.0, soft_max=10.0,
                           description="Second-order vertex differences across frames")
    reg: FloatProperty(name="Joint limit", default=_LW.reg, min=0.0, soft_max=10.0,
                       description="Penalty on joint rotations beyond the clip angle")


class AMM_Clip(bpy.types.PropertyGroup):
    """One reference clip: a frames folder (or video) and the Action it becomes (``name``)."""

    path: StringProperty(name="Frames", subtype='FILE_PATH',
                         description="Folder of reference frames (PNG/JPG/EXR) or a video file")
    enabled: BoolProperty(name="Use", default=True, description="Fit this clip when animating")


class AMM_Settings(bpy.types.PropertyGroup):
    """Pipeline settings of one scene."""

    clips: CollectionProperty(type=AMM_Clip, name="Reference clips")
    clip_index: IntProperty(name="Active clip", default=0, min=0)
    camera: PointerProperty(type=bpy.types.Object, poll=_is_camera, name="Camera",
                            description="The camera the canonical view, the fit and the preview use, always "
                                        "(empty: the scene camera, else an auto-framed 3/4 view, 35 degrees round "
                                        "from the front and 15 up: stage 1's depth priors need a view at least "
                                        "about 20 degrees off the front)")
    canonical_size: IntProperty(name="Image size", default=512, min=64, max=4096,
                                description="Longest side of the canonical image in pixels")
    prompt_motion: StringProperty(name="Motion", default="walks forward",
                                  description="Motion asked for in the suggested image-to-video prompt")
    rig_source: EnumProperty(name="Rig source", items=RIG_SOURCES, default="heuristic")
    perceive_mask: EnumProperty(name="Masks", items=plugins.enum_items("mask"), default="key")
    perceive_tracks: EnumProperty(name="Tracks", items=plugins.enum_items("tracks"), default="flow")
    perceive_depth: EnumProperty(name="Depth", items=plugins.enum_items("depth"), default="none")
    weights_dir: StringProperty(name="Model weights", subtype='DIR_PATH',
                                description="Local folder of the learned plug-ins' checkpoints (never downloaded)")
    rig_path: StringProperty(name="Rig file", subtype='FILE_PATH',
                             description="Rig file (.glb/.gltf, UniRig .npz, RigNet .txt) or a local UniRig checkpoint")
    preset: EnumProperty(name="Quality", items=PRESETS, default="quick")
    iterations: IntProperty(name="Iterations", default=0, min=0, soft_max=5000,
                            description="Stage 1 iterations (0 = the quality preset's)")
    track_iterations: IntProperty(name="Track warm-up", default=-1, min=-1, soft_max=1000,
                                  description="Stage 1 tracks-only iterations before the rendered ones "
                                              "(-1 = the quality preset's)")
    time_limit: FloatProperty(name="Time limit (s)", default=0.0, min=0.0, soft_max=3600.0,
                              description="Stop stage 1 after this many seconds and keep the best so far (0 = none)")
    weights: PointerProperty(type=AMM_LossWeights)
    device: EnumProperty(name="Device", items=DEVICES, default="auto")
    stage2_enabled: BoolProperty(name="Physics refinement", default=True,
                                 description="Allow Refine physics (stage 2, soft tissue FEM)")
    stage2_iterations: IntProperty(name="Material fit iterations", default=0, min=0, soft_max=200,
                                   description="Stage 2 material-fit iterations (0 = the quality preset's)")
    stage2_silhouette_hold: BoolProperty(
        name="Keep what the video shows", default=True,
        description="Hold the physics offsets back wherever they would change the mesh's "
                    "outline in the reference view, or move a pixel's colour further from "
                    "the frame (the frames fix those; stage 1 fitted them)")
    stage2_crossing_guard: BoolProperty(
        name="No new self-intersections", default=True,
        description="Undo the physics offsets where they would push the surface through "
                    "itself more than the Armature does (the simulation has no contact)")
    shape_mode: EnumProperty(name="Shape keys", default="add", items=(
        ("add", "On top of Armature", "Shape keys hold the physics offsets; the Armature still deforms"),
        ("replace", "Instead of Armature", "Shape keys hold the whole motion; the Armature modifier is off"),
    ))
    loop: BoolProperty(name="Loop", default=False, description="Blend the end of the motion into its start")
    loop_frames: IntProperty(name="Blend frames", default=6, min=1, soft_max=60,
                             description="Frames at the end blended towards the first frame")
    root_motion: EnumProperty(name="Root motion", default="keep", items=(
        ("keep", "Keep", "Keep the root's travel"),
        ("in_place", "In place", "Remove horizontal root travel (game-engine locomotion)"),
    ))
    depth_prior: EnumProperty(name="Depth from one view", default="auto", items=(
        ("auto", "Automatic", "No sidestep where the mesh has one mirror plane, is not an upright figure and the "
                              "camera looks across the plane, else hold the depth"),
        ("lateral", "No sidestep", "The body moves in its mirror plane (forward, back, up, down), never sideways; "
                                   "the camera's view of that plane then fixes the depth"),
        ("anchor", "Hold depth", "The mesh keeps its distance from the camera on average (with no mirror "
                                  "plane, its root does)"),
        ("both", "Both", "No sidestep and hold depth together"),
    ))
    action_name: StringProperty(name="Action name", default="AnimaMimic",
                                description="Name of the Action when a clip has no name")
    output_dir: StringProperty(name="Output folder", subtype='DIR_PATH',
                               description="Canonical view, previews, reports (empty: next to the .blend)")
    cache_dir: StringProperty(name="Cache folder", subtype='DIR_PATH',
                              description="Processed reference cache (empty: inside the output folder)")
    show_advanced: BoolProperty(name="Advanced", default=False, description="Show loss weights")
    last_result: StringProperty(name="Last result", default="")
    last_warnings: StringProperty(name="Warnings", default="")


class AMM_ObjectState(bpy.types.PropertyGroup):
    """What the pipeline produced for one mesh object."""

    camera: PointerProperty(type=bpy.types.Object, poll=_is_camera, name="Canonical camera")
    armature: PointerProperty(type=bpy.types.Object, poll=_is_armature, name="Armature")
    canonical_dir: StringProperty(name="Canonical files", subtype='DIR_PATH')


class AMM_Status(bpy.types.PropertyGroup):
    """Live progress of the running job (window manager, not saved)."""

    running: BoolProperty(default=False)
    operator: StringProperty(default="")
    stage: StringProperty(default="")
    iteration: IntProperty(default=0)
    total: IntProperty(default=0)
    loss: FloatProperty(default=0.0)
    has_loss: BoolProperty(default=False)
    fraction: FloatProperty(default=0.0, min=0.0, max=1.0, subtype='FACTOR')
    message: StringProperty(default="")
    terms: StringProperty(default="", description="Latest named loss terms")
    timing: StringProperty(default="", description="Elapsed time and the estimated time left")


CLASSES = (AMM_LossWeights, AMM_Clip, AMM_Settings, AMM_ObjectState, AMM_Status)


def register():
    bpy.types.Scene.animamimic = PointerProperty(type=AMM_Settings)
    bpy.types.Object.animamimic = PointerProperty(type=AMM_ObjectState)
    bpy.types.WindowManager.animamimic_status = PointerProperty(type=AMM_Status)
    bpy.types.Action.animamimic_source = StringProperty(name="AnimaMimic frames", subtype='FILE_PATH')


def unregister():
    for owner, name in ((bpy.types.Action, "animamimic_source"), (bpy.types.WindowManager, "animamimic_status"),
                        (bpy.types.Object, "animamimic"), (bpy.types.Scene, "animamimic")):
        if hasattr(owner, name):
            delattr(owner, name)


# -- settings -> engine config ---------------------------------------------------------------------

def _abspath(p: str) -> str:
    return bpy.path.abspath(p) if p else ""


def addon_preferences():
    """The add-on preferences (device, threads, cache folder), or None when not enabled as an add-on."""
    try:
        from .. import preferences
    except ImportError:
        return None
    try:
        return preferences()
    except Exception:  # noqa: BLE001 - no preferences outside an enabled add-on
        return None


def config_dict_from_props(props, prefs=None) -> dict:
    """Nested config dict (``animamimic_addon.config`` layout) from the scene settings.

    The add-on preferences fill in what the scene leaves open: the device when the scene
    says 'auto', torch CPU threads, and the cache folder when the scene has none.
    """
    from ..animamimic_addon.config import preset, to_dict

    d = to_dict(preset(props.preset))
    d["device"] = props.device
    d["cache_dir"] = _abspath(props.cache_dir)
    if prefs is not None:
        if props.device == "auto" and getattr(prefs, "device", "auto") != "auto":
            d["device"] = prefs.device
        if int(getattr(prefs, "threads", 0)) > 0:
            d["threads"] = int(prefs.threads)
        if not d["cache_dir"] and getattr(prefs, "cache_dir", ""):
            d["cache_dir"] = _abspath(prefs.cache_dir)
    d["rig"]["source"] = props.rig_source
    d["rig"]["path"] = _abspath(props.rig_path)
    d["perceive"]["mask"], d["perceive"]["tracks"] = props.perceive_mask, props.perceive_tracks
    d["perceive"]["depth"], d["perceive"]["weights_dir"] = props.perceive_depth, _abspath(props.weights_dir)
    if props.iterations > 0:
        d["stage1"]["iterations"] = int(props.iterations)
    if props.track_iterations >= 0 and "pre_iterations" in d["stage1"]:
        d["stage1"]["pre_iterations"] = int(props.track_iterations)
    if props.time_limit > 0 and "time_budget_s" in d["stage1"]:
        d["stage1"]["time_budget_s"] = float(props.time_limit)
    for n in WEIGHT_NAMES:
        d["stage1"]["weights"][n] = float(f"{getattr(props.weights, n):.6g}")  # float32 -> tidy
    d["stage1"]["depth_prior"] = props.depth_prior
    d["stage2"]["enabled"] = bool(props.stage2_enabled)
    if props.stage2_iterations > 0:
        d["stage2"]["fit_iterations"] = int(props.stage2_iterations)
    d["stage2"]["crossing_guard"] = bool(props.stage2_crossing_guard)
    d["stage2"]["silhouette_hold"] = bool(props.stage2_silhouette_hold)
    d["stage2"]["shading_hold"] = bool(props.stage2_silhouette_hold)
    return d


def config_from_props(props, prefs=None):
    """Engine :class:`Config` from the scene settings (validated by ``config.from_dict``)."""
    from ..animamimic_addon.config import from_dict

    return from_dict(config_dict_from_props(props, prefs if prefs is not None else addon_preferences()))
