"""Operators "Export glTF" / "Export FBX": Blender's exporters with settings that keep the
Armature, every Action and the shape keys, then a validity check of the written glTF."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import bpy

from . import state

ADDON_ROOT = Path(__file__).resolve().parents[1]


def validator_folders(deps_dir: str | None = None) -> list:
    """Where the Khronos validator CLI (gltf-transform) is looked for, in order: next to the add-on, then
    the Dependencies folder of the preferences (its node_modules/.bin, its bin/ and the folder itself, and
    the same beside a venv's site-packages), like the Python dependencies; then PATH."""
    if deps_dir is None:
        from .properties import addon_preferences

        prefs = addon_preferences()
        deps_dir = bpy.path.abspath(prefs.deps_dir) if prefs is not None and getattr(prefs, "deps_dir", "") else ""
    out = [ADDON_ROOT / "node_modules" / ".bin"]
    if deps_dir:
        d = Path(deps_dir)
        for base in (d, *list(d.parents)[:3]):
            out += [base / "node_modules" / ".bin", base / "bin"]
        out.insert(1, d)
    return out


def gltf_transform_exe(deps_dir: str | None = None) -> str | None:
    """The Khronos validator CLI (gltf-transform), found as :func:`validator_folders` says, else None."""
    for folder in validator_folders(deps_dir):
        p = folder / "gltf-transform"
        if p.is_file() and os.access(p, os.X_OK):
            return str(p)
    return shutil.which("gltf-transform")


def validity_check(deps_dir: str | None = None) -> str:
    """Which check an export gets, in words, for the panel."""
    exe = gltf_transform_exe(deps_dir)
    if exe is not None:
        return f"Khronos glTF validator ({exe})"
    return "structural check only (no gltf-transform next to the add-on, in the Dependencies folder or on PATH)"


def parse_validator_csv(text: str) -> dict:
    """Counts of issue severities in gltf-transform's ``--format csv`` table, plus the first error lines."""
    counts = {"errors": 0, "warnings": 0, "infos": 0, "hints": 0}
    first = []
    for line in text.splitlines():
        cells = [c.strip().strip('"') for c in line.split(",")]
        if len(cells) < 3 or cells[0].lower() == "code":
            continue
        sev = cells[2].lower() if len(cells) > 2 else ""
        if sev.startswith("0") or sev == "error":
            counts["errors"] += 1
            first.append(f"{cells[0]}: {cells[1]}")
        elif sev.startswith("1") or sev == "warning":
            counts["warnings"] += 1
        elif sev.startswith("2") or sev == "info":
            counts["infos"] += 1
        elif sev.startswith("3") or sev == "hint":
            counts["hints"] += 1
    counts["first_errors"] = first[:3]
    return counts


def validate_gltf(path: str, timeout: float = 120.0) -> tuple[bool, str]:
    """(ok, one-line summary): the Khronos validator when present, else a structural read with the engine's loader."""
    exe = gltf_transform_exe()
    if exe is not None:
        try:
            p = subprocess.run([exe, "validate", str(path), "--format", "csv"], capture_output=True, text=True,
                               timeout=timeout)
        except (OSError, subprocess.TimeoutExpired) as e:
            return False, f"validator could not run ({type(e).__name__})"
        c = parse_validator_csv(p.stdout)
        if p.returncode != 0 and c["errors"] == 0:
            tail = (p.stderr or p.stdout).strip().splitlines()
            return False, f"validator failed: {tail[-1] if tail else 'exit code %d' % p.returncode}"
        if c["errors"]:
            return False, f"glTF validator: {c['errors']} error(s), e.g. {c['first_errors'][0]}"
        return True, f"glTF validator: 0 errors, {c['warnings']} warning(s)"
    from ..animamimic_addon.io import gltf as gltf_io

    try:
        asset = gltf_io.load_asset(str(path))
    except Exception as e:  # noqa: BLE001 - any read failure means the file is not usable
        return False, f"structural check failed: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
    return True, f"structural check passed ({_describe_asset(asset)})"


def _operator_has(op, name: str) -> bool:
    return name in op.get_rna_type().properties.keys()


def write_gltf(path: str) -> None:
    """Blender's glTF exporter on the selection: one animation per clip, skeleton and morph weights together.

    Each clip is an NLA track of the Armature named after the clip, and the clip's shape-key cache
    a track of the same name on the mesh's Key (:class:`ClipLayout` arranges it for the export),
    so 'merge by NLA track name' gives one glTF animation per clip carrying both.  Only the
    exported Armature's own clips are written: other Actions in the file (an imported rig's) are not.
    """
    fmt = "GLB" if path.lower().endswith(".glb") else "GLTF_SEPARATE"
    op = bpy.ops.export_scene.gltf
    kw = dict(filepath=path, export_format=fmt, use_selection=True, export_yup=True, export_apply=False,
              export_skins=True, export_animations=True, export_animation_mode='ACTIONS',
              export_morph=True, export_morph_animation=True, export_def_bones=False,
              export_force_sampling=True)
    for name, value in (("export_merge_animation", 'NLA_TRACK'), ("export_anim_single_armature", False)):
        if _operator_has(op, name):
            kw[name] = value
    objs = [o for o in bpy.context.selected_objects]
    with ClipLayout(objs, tracks_play=False):
        op(**kw)


def write_fbx(path: str) -> None:
    """Blender's FBX exporter on the selection: Armature, one take per clip (its NLA strip), shape keys."""
    objs = [o for o in bpy.context.selected_objects]
    with ClipLayout(objs, tracks_play=True):
        bpy.ops.export_scene.fbx(
            filepath=path, use_selection=True, object_types={'ARMATURE', 'MESH'},
            use_mesh_modifiers=False, add_leaf_bones=False, use_armature_deform_only=False,
            bake_anim=True, bake_anim_use_all_actions=False, bake_anim_use_nla_strips=True,
            bake_anim_use_all_bones=True, bake_anim_force_startend_keying=True,
            bake_anim_simplify_factor=0.0)


def export_clips(arm) -> list:
    """The Actions an export of ``arm`` carries: AnimaMimic's clips (Actions with a frames source) when it
    has any, else every Action it plays or holds on its NLA tracks (a hand-animated rig)."""
    ad = arm.animation_data
    if ad is None:
        return []
    acts = []
    for a in [ad.action] + [st.action for tr in ad.nla_tracks for st in tr.strips]:
        if a is not None and a not in acts:
            acts.append(a)
    ours = [a for a in acts if getattr(a, "animamimic_source", "")]
    return ours or acts


class ClipLayout:
    """For the exporters: each clip alone on an NLA track named after it (Armature and mesh Key), no
    active Action, every other strip muted; everything is put back afterwards.

    ``tracks_play``: the clips' tracks unmuted (the FBX exporter skips muted tracks and reads only the
    Armature's tracks, so the mesh's Key is left as it is; the glTF one samples strips one at a time
    with the NLA off and merges the Key's track of a clip's name into that clip).
    """

    def __init__(self, objs, tracks_play: bool):
        self.objs, self.tracks_play = list(objs), tracks_play
        self.undo = []

    def _set(self, obj, attr, value):
        old = getattr(obj, attr)
        if old != value:
            self.undo.append(lambda o=obj, a=attr, v=old: setattr(o, a, v))
            setattr(obj, attr, value)

    def _track(self, owner, name, action, frame_start):
        ad = owner.animation_data
        tr = ad.nla_tracks.new()
        tr.name = name
        st = tr.strips.new(name, int(frame_start), action)
        if hasattr(st, "action_slot") and st.action_slot is None and len(getattr(action, "slots", ())):
            st.action_slot = action.slots[0]
        self.undo.append(lambda ad=ad, tr=tr: ad.nla_tracks.remove(tr))
        return tr

    def _clear_active(self, ad):
        if ad.action is None:
            return
        act, slot = ad.action, getattr(ad, "action_slot", None)

        def restore(ad=ad, act=act, slot=slot):
            ad.action = act
            if slot is not None and hasattr(ad, "action_slot"):
                ad.action_slot = slot
        self.undo.append(restore)
        ad.action = None

    def _arrange(self, owner, keep: dict):
        """keep: {track name: action} the owner's export carries; others' strips are muted."""
        ad = owner.animation_data
        have = {}
        for tr in ad.nla_tracks:
            acts = [st.action for st in tr.strips]
            if len(acts) == 1 and keep.get(tr.name) == acts[0]:
                have[tr.name] = tr
        for name, act in keep.items():
            if name not in have:
                have[name] = self._track(owner, name, act, act.frame_range[0])
        self._clear_active(ad)
        for tr in ad.nla_tracks:
            ours = have.get(tr.name) == tr
            self._set(tr, "mute", not (ours and self.tracks_play))
            for st in tr.strips:
                self._set(st, "mute", not ours)

    def __enter__(self):
        try:
            clip_names = {}
            for arm in [o for o in self.objs if o.type == 'ARMATURE' and o.animation_data is not None]:
                if arm.animation_data.use_tweak_mode:
                    self._set(arm.animation_data, "use_tweak_mode", False)
                active = arm.animation_data.action
                clips = export_clips(arm)
                names = {}
                for a in clips:
                    tr = next((tr for tr in arm.animation_data.nla_tracks
                               if [st.action for st in tr.strips] == [a]), None)
                    names[tr.name if tr is not None else a.name] = a
                self._arrange(arm, names)
                for n, a in names.items():
                    clip_names[a.name] = n
                if active is not None and active.name in clip_names:
                    clip_names.setdefault("", clip_names[active.name])
            # the FBX exporter bakes shape keys as they play (the Key's active Action), not per NLA track
            for obj in [o for o in self.objs if o.type == 'MESH' and o.data.shape_keys is not None
                        and not self.tracks_play]:
                key = obj.data.shape_keys
                ad = key.animation_data
                if ad is None:
                    continue
                keep = {}
                for tr in ad.nla_tracks:
                    acts = [st.action for st in tr.strips]
                    if len(acts) == 1 and tr.name in clip_names.values():
                        keep[tr.name] = acts[0]
                if ad.action is not None:
                    clip = ad.action.get("animamimic_clip", "")
                    name = clip_names.get(clip) or clip_names.get("")
                    if name and name not in keep:
                        keep[name] = ad.action
                self._arrange(key, keep)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc):
        while self.undo:
            self.undo.pop()()
        return False


def export_objects(objs, glb_path: str | None = None, fbx_path: str | None = None) -> dict:
    """Export ``objs`` (mesh + Armature) with the settings above and validate the glTF; for batch."""
    out = {}
    with _Selection(bpy.context, objs):
        if glb_path:
            write_gltf(glb_path)
            ok, msg = validate_gltf(glb_path)
            out.update(glb=os.path.basename(glb_path), glb_valid=ok, glb_validation=msg)
        if fbx_path:
            write_fbx(fbx_path)
            out["fbx"] = os.path.basename(fbx_path)
    return out


def _describe_asset(asset) -> str:
    parts = []
    for attr, label in (("rig", "rig"), ("clips", "clips"), ("animations", "animations"), ("morphs", "morph targets")):
        v = getattr(asset, attr, None)
        if v is None:
            continue
        if attr == "rig":
            parts.append(f"{v.n_joints} joints")
        else:
            try:
                parts.append(f"{len(v)} {label}")
            except TypeError:
                pass
    return ", ".join(parts) or "readable"


def _export_objects(context):
    mesh_obj = state.active_mesh(context)
    arm = state.find_armature(mesh_obj)
    return [o for o in (mesh_obj, arm) if o is not None]


class _Selection:
    """Select exactly the exported objects for the exporter, then put the user's selection back."""

    def __init__(self, context, objs):
        self.context, self.objs = context, objs

    def __enter__(self):
        vl = self.context.view_layer
        self.before = [o.name for o in vl.objects if o.select_get()]
        self.active = vl.objects.active.name if vl.objects.active else None
        for o in vl.objects:
            o.select_set(o in self.objs)
        vl.objects.active = self.objs[0]
        return self

    def __exit__(self, *exc):
        vl = self.context.view_layer
        for o in vl.objects:
            o.select_set(o.name in self.before)
        vl.objects.active = bpy.data.objects.get(self.active) if self.active else None
        return False


def _default_path(context, ext: str) -> str:
    mesh_obj = state.active_mesh(context)
    name = bpy.path.clean_name(mesh_obj.name if mesh_obj else "animamimic")
    return os.path.join(state.output_dir(context), f"{name}{ext}")


def _reason(context):
    mesh_obj = state.active_mesh(context)
    if mesh_obj is None:
        return "select a mesh object"
    if state.find_armature(mesh_obj) is None:
        return "no rig yet: press Rig first"
    return None


class _ExportOperator:
    """Shared poll (with its reason), file-browser invoke and writing of the two export operators."""

    extension = ".glb"

    @classmethod
    def disabled_reason(cls, context):
        return _reason(context)

    @classmethod
    def poll(cls, context):
        why = _reason(context)
        if why:
            cls.poll_message_set(why)
        return why is None

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = _default_path(context, self.extension)
        if bpy.app.background:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {'RUNNING_MODAL'}

    def export_to_file(self, context, suffixes: tuple, writer, what: str):
        """Write the mesh and its rig with ``writer(path)`` to the chosen path (``suffixes[0]`` added when it ends
        in none of ``suffixes``); returns (path, "exported NAME (N KiB)"), or None when the exporter failed
        (reported)."""
        path = bpy.path.abspath(self.filepath or _default_path(context, suffixes[0]))
        if not path.lower().endswith(suffixes):
            path += suffixes[0]
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        objs = _export_objects(context)
        try:
            with _Selection(context, objs):
                writer(path)
        except RuntimeError as e:
            self.report({'ERROR'}, f"{what} export failed: {str(e).strip().splitlines()[-1]}")
            return None
        return path, f"exported {os.path.basename(path)} ({os.path.getsize(path) // 1024} KiB)"


class AMM_OT_export_gltf(_ExportOperator, bpy.types.Operator):
    """Export the mesh, its Armature, every Action and the shape keys to glTF (.glb), then validate the file"""

    bl_idname = "animamimic.export_gltf"
    bl_label = "Export glTF"
    bl_options = {'REGISTER'}

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', default="")
    filter_glob: bpy.props.StringProperty(default="*.glb;*.gltf", options={'HIDDEN'})
    validate: bpy.props.BoolProperty(name="Validate", default=True)

    def execute(self, context):
        written = self.export_to_file(context, (".glb", ".gltf"), write_gltf, "glTF")
        if written is None:
            return {'CANCELLED'}
        path, msg = written
        props = state.settings(context)
        if self.validate:
            ok, vmsg = validate_gltf(path)
            props.last_result = f"Export glTF: {msg}; {vmsg}"
            if not ok:
                self.report({'ERROR'}, props.last_result)
                return {'FINISHED'}
        else:
            props.last_result = f"Export glTF: {msg}"
        self.report({'INFO'}, props.last_result)
        return {'FINISHED'}


class AMM_OT_export_fbx(_ExportOperator, bpy.types.Operator):
    """Export the mesh, its Armature, every Action (as takes) and the shape keys to FBX"""

    bl_idname = "animamimic.export_fbx"
    bl_label = "Export FBX"
    bl_options = {'REGISTER'}
    extension = ".fbx"

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', default="")
    filter_glob: bpy.props.StringProperty(default="*.fbx", options={'HIDDEN'})

    def execute(self, context):
        written = self.export_to_file(context, (".fbx",), write_fbx, "FBX")
        if written is None:
            return {'CANCELLED'}
        props = state.settings(context)
        props.last_result = f"Export FBX: {written[1]}"
        self.report({'INFO'}, props.last_result)
        return {'FINISHED'}


CLASSES = (AMM_OT_export_gltf, AMM_OT_export_fbx)
