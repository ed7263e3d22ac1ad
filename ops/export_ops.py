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


def gltf_transform_exe() -> str | None:
    """The Khronos validator CLI (gltf-transform) when installed next to the add-on or on PATH."""
    for p in (ADDON_ROOT / "node_modules" / ".bin" / "gltf-transform",):
        if p.is_file() and os.access(p, os.X_OK):
            return str(p)
    return shutil.which("gltf-transform")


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


def write_gltf(path: str) -> None:
    """Blender's glTF exporter on the selection, keeping the Armature, every Action and shape keys."""
    fmt = "GLB" if path.lower().endswith(".glb") else "GLTF_SEPARATE"
    bpy.ops.export_scene.gltf(
        filepath=path, export_format=fmt, use_selection=True, export_yup=True, export_apply=False,
        export_skins=True, export_animations=True, export_animation_mode='ACTIONS',
        export_morph=True, export_morph_animation=True, export_def_bones=False,
        export_force_sampling=True)


def write_fbx(path: str) -> None:
    """Blender's FBX exporter on the selection: Armature, every Action as a take, shape keys."""
    bpy.ops.export_scene.fbx(
        filepath=path, use_selection=True, object_types={'ARMATURE', 'MESH'},
        use_mesh_modifiers=False, add_leaf_bones=False, use_armature_deform_only=False,
        bake_anim=True, bake_anim_use_all_actions=True, bake_anim_use_nla_strips=False,
        bake_anim_use_all_bones=True, bake_anim_force_startend_keying=True,
        bake_anim_simplify_factor=0.0)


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
    """Shared poll (with its reason) and file-browser invoke of the two export operators."""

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


class AMM_OT_export_gltf(_ExportOperator, bpy.types.Operator):
    """Export the mesh, its Armature, every Action and the shape keys to glTF (.glb), then validate the file"""

    bl_idname = "animamimic.export_gltf"
    bl_label = "Export glTF"
    bl_options = {'REGISTER'}

    filepath: bpy.props.StringProperty(subtype='FILE_PATH', default="")
    filter_glob: bpy.props.StringProperty(default="*.glb;*.gltf", options={'HIDDEN'})
    validate: bpy.props.BoolProperty(name="Validate", default=True)


    def execute(self, context):
        path = bpy.path.abspath(self.filepath or _default_path(context, ".glb"))
        if not path.lower().endswith((".glb", ".gltf")):
            path += ".glb"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        objs = _export_objects(context)
        try:
            with _Selection(context, objs):
                write_gltf(path)
        except RuntimeError as e:
            self.report({'ERROR'}, f"glTF export failed: {str(e).strip().splitlines()[-1]}")
            return {'CANCELLED'}
        msg = f"exported {os.path.basename(path)} ({os.path.getsize(path) // 1024} KiB)"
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
        path = bpy.path.abspath(self.filepath or _default_path(context, ".fbx"))
        if not path.lower().endswith(".fbx"):
            path += ".fbx"
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        objs = _export_objects(context)
        try:
            with _Selection(context, objs):
                write_fbx(path)
        except RuntimeError as e:
            self.report({'ERROR'}, f"FBX export failed: {str(e).strip().splitlines()[-1]}")
            return {'CANCELLED'}
        props = state.settings(context)
        props.last_result = f"Export FBX: exported {os.path.basename(path)} ({os.path.getsize(path) // 1024} KiB)"
        self.report({'INFO'}, props.last_result)
        return {'FINISHED'}


CLASSES = (AMM_OT_export_gltf, AMM_OT_export_fbx)
