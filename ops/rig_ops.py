"""Operator "Rig": skeleton + skin weights on the selected mesh, as a native, editable Armature."""
from __future__ import annotations

import os

import bpy

from . import state, writeback
from .properties import config_from_props
from .runner import JobOperator, Plan


def depth_first_order(parents) -> list:
    """Joint indices in depth-first pre-order (children by index), the order Blender lists an armature's bones."""
    parents = [int(p) for p in parents]
    children = {j: [] for j in range(-1, len(parents))}
    for j, p in enumerate(parents):
        children[p].append(j)
    out, stack = [], list(reversed(children[-1]))
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(reversed(children[j]))
    return out


def reorder_rig(rig, order):
    """The same rig with joints renumbered to ``order`` (new joint i = old joint order[i]); skinning unchanged."""
    from dataclasses import replace

    import numpy as np

    order = np.asarray(order, np.int64)
    new_of_old = np.empty_like(order)
    new_of_old[order] = np.arange(len(order))
    parents = np.where(rig.parents[order] >= 0, new_of_old[np.maximum(rig.parents[order], 0)], -1)
    return replace(rig, names=[rig.names[i] for i in order], parents=parents, rest=rig.rest[order],
                   tails=None if rig.tails is None else rig.tails[order], skin_index=new_of_old[rig.skin_index])


def _make_rig_job(ctx, mesh, rig_cfg):
    from ..animamimic_addon.rig import make_rig

    ctx.progress("rig", 0, 0, message="building the skeleton", fraction=0.0)
    rig = make_rig(mesh, rig_cfg, ctx)
    rig.validate(mesh.n_vertices)
    # Blender stores bones depth first: number the joints that way so bone i is joint i
    rig = reorder_rig(rig, depth_first_order(rig.parents))
    rig.validate(mesh.n_vertices)
    ctx.progress("rig", 1, 1, message="rig done", fraction=1.0)
    return rig


def _check_rig_job(ctx, rig, n_vertices):
    rig.validate(n_vertices)
    return rig


class AMM_OT_rig(JobOperator, bpy.types.Operator):
    """Build a skeleton and skin weights for the selected mesh as a native Armature (editable before animating)"""

    bl_idname = "animamimic.rig"
    bl_label = "Rig"

    source: bpy.props.StringProperty(name="Rig source", default="", options={'SKIP_SAVE'},
                                     description="Rig source for this run (empty: the panel's Rig source)")

    @classmethod
    def reason_for(cls, context, mesh_obj):
        props = state.settings(context)
        if props.rig_source == "armature" and state.find_armature(mesh_obj) is None:
            return "rig source 'Existing Armature': the mesh has no Armature modifier or parent"
        if props.rig_source == "file" and not props.rig_path.strip():
            return "rig source 'Rig file': set the rig file"
        if props.rig_source in ("file", "unirig", "rignet") and props.rig_path.strip() \
                and not os.path.exists(bpy.path.abspath(props.rig_path)):
            return f"rig file not found: {bpy.path.abspath(props.rig_path)}"
        return None

    def plan_for(self, context) -> Plan:
        return self.build_plan(context, self.source)

    @classmethod
    def build_plan(cls, context, source: str = "") -> Plan:
        from . import bridge

        mesh_obj = state.active_mesh(context)
        props = state.settings(context)
        cfg = config_from_props(props)
        mesh = state.rest_mesh(mesh_obj)
        mesh_name = mesh_obj.name
        if (source or props.rig_source) == "armature":
            foreign = writeback.foreign_armatures(mesh_obj)
            arm = foreign[0] if (source and foreign) else state.find_armature(mesh_obj)
            if arm is None:
                from ..animamimic_addon.errors import InputError

                raise InputError(f"mesh {mesh_name!r}", "has no Armature (modifier or parent) to use")
            writeback.use_armature(mesh_obj, arm)
            rig = bridge.armature_to_rig(arm, mesh_obj)
            arm_name = arm.name

            def apply(context, rig):
                writeback.use_armature(bpy.data.objects[mesh_name], bpy.data.objects[arm_name])
                return f"using Armature {arm_name!r} ({rig.n_joints} bones)"

            return Plan("Rig", _check_rig_job, (rig, mesh.n_vertices), apply, targets=(mesh_name,))

        def apply(context, rig):
            obj = bpy.data.objects[mesh_name]
            arm, warnings = writeback.write_armature(rig, obj, f"{mesh_name}_rig")
            context.view_layer.objects.active = obj
            src = rig.meta.get("source", props.rig_source) if isinstance(rig.meta, dict) else props.rig_source
            plan.info.setdefault("warnings", []).extend(warnings)
            return f"{rig.n_joints} bones from {src} on {mesh_name!r}"

        plan = Plan("Rig", _make_rig_job, (mesh, cfg.rig), apply, targets=(mesh_name,))
        return plan


CLASSES = (AMM_OT_rig,)
