"""Modal-operator machinery shared by every long AnimaMimic operator.

An operator builds a :class:`Plan` on the main thread (inputs read through the bridge),
the engine function runs in an engine :class:`~animamimic_addon.job.Job` (a worker
thread in the UI, synchronously headless), and ``plan.apply`` writes the result on the
main thread.  While the worker runs, a modal timer copies its progress into
``WindowManager.animamimic_status`` and Blender's progress widget; ESC or the panel's
Cancel cancels it.  A cancelled or failed job writes nothing, and a failure inside
``apply`` is rolled back with a :class:`Snapshot`, so the scene is never left half
written.  Headless (``bpy.app.background``, where modal timers never fire) ``invoke`` and
``execute`` both run the job synchronously and apply directly.
"""
from __future__ import annotations

import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import bpy

from ..animamimic_addon.errors import Cancelled, InputError
from ..animamimic_addon.job import Job, track

TIMER_INTERVAL = 0.2

_CURRENT: dict = {"run": None}


@dataclass
class Plan:
    """What a long operator does: ``fn(ctx, *args)`` in the worker, ``apply(context, result)`` after."""

    label: str
    fn: Callable[..., Any]
    args: tuple = ()
    apply: Optional[Callable[[Any, Any], str]] = None  # (context, result) -> one-line message
    targets: tuple = ()  # names of objects whose modifiers / groups / shape keys / action apply may change
    info: dict = field(default_factory=dict)


def headless(context) -> bool:
    """True when no modal timer will ever fire (background mode, or no window): run synchronously."""
    return bool(bpy.app.background) or getattr(context, "window", None) is None


def current_run() -> Optional["Run"]:
    run = _CURRENT["run"]
    return run if run is not None and not run.finished else None


def missing_dependencies() -> list:
    """Python packages the engine needs that cannot be imported now (see the add-on preferences)."""
    try:
        from .. import missing_modules
    except ImportError:  # loaded without the extension's entry point
        return []
    return list(missing_modules())


def dependency_reason() -> Optional[str]:
    missing = missing_dependencies()
    if not missing:
        return None
    return f"missing Python packages: {', '.join(missing)} (install them in the add-on's preferences)"


def busy_reason() -> Optional[str]:
    run = current_run()
    return f"{run.plan.label} is running: wait or press Cancel" if run is not None else None


def cancel_current() -> bool:
    run = current_run()
    if run is None:
        return False
    run.job.cancel()
    return True


def one_line(e: BaseException) -> str:
    if isinstance(e, InputError):
        return str(e)
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


# -- rollback --------------------------------------------------------------------------------------

_ID_COLLECTIONS = ("objects", "armatures", "actions", "cameras", "images", "meshes", "shape_keys")


class Snapshot:
    """What apply() may add to the file, recorded before it runs, so a failed apply can be undone."""

    def __init__(self, targets=()):
        self.ids = {c: {i.as_pointer() for i in getattr(bpy.data, c)} for c in _ID_COLLECTIONS}
        self.objects = []
        for obj in targets:
            if isinstance(obj, str):
                obj = bpy.data.objects.get(obj)
            if obj is None:
                continue
            keys = obj.data.shape_keys if obj.type == 'MESH' else None
            ad = obj.animation_data
            st = obj.animamimic
            self.objects.append(dict(
                name=obj.name,
                modifiers={m.name: m.show_viewport for m in obj.modifiers},
                groups={g.name for g in obj.vertex_groups} if obj.type == 'MESH' else set(),
                shape_keys=[k.name for k in keys.key_blocks] if keys is not None else None,
                action=ad.action if ad is not None else None,
                camera=st.camera, armature=st.armature, canonical_dir=st.canonical_dir,
            ))
        sc = bpy.context.scene
        self.frame_range = (sc.frame_start, sc.frame_end)
        self.scene_camera = sc.camera.name if sc.camera is not None else None
        self.field_camera = sc.animamimic.camera
        r = sc.render
        self.render = (r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y)

    def restore(self) -> None:
        """Remove what was added since the snapshot and put back what was changed."""
        sc = bpy.context.scene
        sc.frame_start, sc.frame_end = self.frame_range
        sc.camera = bpy.data.objects.get(self.scene_camera) if self.scene_camera else None
        sc.animamimic.camera = self.field_camera
        r = sc.render
        r.resolution_x, r.resolution_y, r.resolution_percentage, r.pixel_aspect_x, r.pixel_aspect_y = self.render
        for rec in self.objects:
            obj = bpy.data.objects.get(rec["name"])
            if obj is None:
                continue
            for m in list(obj.modifiers):
                if m.name not in rec["modifiers"]:
                    obj.modifiers.remove(m)
                else:
                    m.show_viewport = rec["modifiers"][m.name]
            if obj.type == 'MESH':
                for g in list(obj.vertex_groups):
                    if g.name not in rec["groups"]:
                        obj.vertex_groups.remove(g)
                keys = obj.data.shape_keys
                if keys is not None:
                    if rec["shape_keys"] is None:
                        obj.shape_key_clear()
                    else:
                        for kb in list(keys.key_blocks)[::-1]:
                            if kb.name not in rec["shape_keys"]:
                                obj.shape_key_remove(kb)
            if rec["action"] is not None or obj.animation_data is not None:
                if obj.animation_data is None:
                    obj.animation_data_create()
                obj.animation_data.action = rec["action"]
            st = obj.animamimic
            st.camera, st.armature, st.canonical_dir = rec["camera"], rec["armature"], rec["canonical_dir"]
        for c in _ID_COLLECTIONS:
            coll = getattr(bpy.data, c)
            for idb in [i for i in coll if i.as_pointer() not in self.ids[c]]:
                try:
                    coll.remove(idb)
                except (RuntimeError, ReferenceError):
                    pass
        bpy.context.view_layer.update()


# -- status ----------------------------------------------------------------------------------------

def status(context=None):
    wm = (context or bpy.context).window_manager
    return getattr(wm, "animamimic_status", None)


def publish(context, label: str, prog, running: bool = True) -> None:
    """Copy a job's Progress into the window-manager status (main thread only)."""
    st = status(context)
    if st is None:
        return
    st.running, st.operator = running, label
    st.stage, st.iteration, st.total = prog.stage, int(prog.iteration), int(prog.total)
    st.has_loss = prog.loss is not None
    st.loss = float(prog.loss) if prog.loss is not None else 0.0
    st.fraction = max(0.0, min(1.0, float(prog.fraction)))
    st.message = prog.message
    st.terms = format_losses(prog.losses or {})
    st.timing = prog.timing()


def clear_status(context) -> None:
    st = status(context)
    if st is not None:
        st.running, st.fraction, st.message = False, 0.0, ""


def _redraw(context) -> None:
    screen = getattr(context, "screen", None)
    if screen is None:
        return
    for area in screen.areas:
        if area.type == 'VIEW_3D':
            area.tag_redraw()


def format_losses(losses: dict, n: int = 7) -> str:
    """'rgb 0.012, mask 0.034, ...' for the first n finite named loss terms."""
    import math

    items = [(k, float(v)) for k, v in losses.items() if isinstance(v, (int, float)) and math.isfinite(float(v))]
    return ", ".join(f"{k} {v:.3g}" for k, v in items[:n])


# -- one run ---------------------------------------------------------------------------------------

class Run:
    """A plan's job plus its finishing step (shared by the modal and the synchronous path)."""

    def __init__(self, plan: Plan):
        self.plan = plan
        self.job = Job(plan.fn, *plan.args, name=plan.label.lower().replace(" ", "-"))
        self.finished = False
        self.result_state: Optional[set] = None

    def start(self) -> "Run":
        self.job.start()
        track(self.job)
        _CURRENT["run"] = self
        return self

    def run_sync(self) -> "Run":
        _CURRENT["run"] = self
        try:
            self.job.run()
        except BaseException:  # noqa: BLE001 - kept on the job, reported by finish()
            pass
        return self

    def wait(self, timeout: float = 60.0) -> bool:
        return self.job.join(timeout)

    def finish(self, context, report: Callable[[set, str], None]) -> set:
        """Apply (or discard) the finished job's result on the main thread; returns the operator state."""
        job, plan = self.job, self.plan
        props = context.scene.animamimic
        self.finished = True
        clear_status(context)
        if _CURRENT["run"] is self:
            _CURRENT["run"] = None
        if job.error is not None:
            if isinstance(job.error, Cancelled):
                msg = f"{plan.label}: cancelled; scene unchanged"
                report({'WARNING'}, msg)
            else:
                if not isinstance(job.error, InputError):
                    print(job.error_traceback)
                msg = f"{plan.label} failed: {one_line(job.error)}"
                report({'ERROR'}, msg)
            props.last_result = msg
            self.result_state = {'CANCELLED'}
            return self.result_state
        snap = Snapshot(plan.targets)
        try:
            msg = plan.apply(context, job.result()) if plan.apply is not None else "done"
        except Exception as e:  # noqa: BLE001 - rolled back and reported in one line
            traceback.print_exc()
            snap.restore()
            msg = f"{plan.label} failed while writing: {one_line(e)}; scene unchanged"
            report({'ERROR'}, msg)
            props.last_result = msg
            self.result_state = {'CANCELLED'}
            return self.result_state
        warnings = list(job.warnings) + list(plan.info.get("warnings", []))
        props.last_result = f"{plan.label}: {msg} ({job.seconds:.1f} s)"
        props.last_warnings = "; ".join(dict.fromkeys(warnings))[:1000]
        if warnings:
            report({'WARNING'}, f"{props.last_result}; {len(warnings)} warning(s): {warnings[0]}")
        else:
            report({'INFO'}, props.last_result)
        self.result_state = {'FINISHED'}
        return self.result_state


class JobOperator:
    """Mixin for long operators: subclasses define ``reason_for(context, mesh_obj)`` and ``build_plan(context)``."""

    bl_options = {'REGISTER', 'UNDO'}
    needs_rig = False  # the selected mesh must have its Armature already (press Rig first)
    needs_camera = False  # and a camera to see it through (asked after the operator's own reasons)

    @classmethod
    def reason(cls, context) -> Optional[str]:
        """Why the operator cannot run now, or None: a mesh is selected (and rigged where ``needs_rig``), the
        operator's own ``reason_for``, then a camera where ``needs_camera``."""
        from . import state

        mesh_obj = state.active_mesh(context)
        if mesh_obj is None:
            return "select a mesh object"
        if cls.needs_rig and state.find_armature(mesh_obj) is None:
            return "no rig yet: press Rig first"
        why = cls.reason_for(context, mesh_obj)
        if why is None and cls.needs_camera and state.camera_for(context, mesh_obj) is None:
            return "no camera: render the canonical view first (or pick a camera)"
        return why

    @classmethod
    def reason_for(cls, context, mesh_obj) -> Optional[str]:
        """The operator's own reason not to run on the selected ``mesh_obj``, or None."""
        return None

    @classmethod
    def disabled_reason(cls, context) -> Optional[str]:
        return busy_reason() or dependency_reason() or cls.reason(context)

    @classmethod
    def poll(cls, context):
        why = cls.disabled_reason(context)
        if why:
            cls.poll_message_set(why)
            return False
        return True

    @classmethod
    def build_plan(cls, context) -> Plan:  # pragma: no cover - overridden
        raise InputError(cls.bl_label, "nothing to do")

    def plan_for(self, context) -> Plan:
        """The plan for this operator instance (override to pass operator properties on)."""
        return self.build_plan(context)

    def _plan_or_report(self, context) -> Optional[Plan]:
        try:
            return self.plan_for(context)
        except InputError as e:
            self.report({'ERROR'}, str(e))
        except Exception as e:  # noqa: BLE001
            traceback.print_exc()
            self.report({'ERROR'}, f"{self.bl_label} failed: {one_line(e)}")
        context.scene.animamimic.last_result = f"{self.bl_label}: not started"
        return None

    def execute(self, context):
        plan = self._plan_or_report(context)
        if plan is None:
            return {'CANCELLED'}
        run = Run(plan)
        run.job.on_progress = None
        return run.run_sync().finish(context, self.report)

    def invoke(self, context, event):
        if headless(context):
            return self.execute(context)
        plan = self._plan_or_report(context)
        if plan is None:
            return {'CANCELLED'}
        self._run = Run(plan).start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_INTERVAL, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, 100)
        publish(context, plan.label, self._run.job.progress)
        return {'RUNNING_MODAL'}

    def _end_modal(self, context) -> None:
        wm = context.window_manager
        if getattr(self, "_timer", None) is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()

    def modal(self, context, event):
        run = self._run
        if event.type == 'ESC' and event.value == 'PRESS':
            run.job.cancel()
            return {'RUNNING_MODAL'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        prog = run.job.progress
        publish(context, run.plan.label, prog)
        context.window_manager.progress_update(int(round(100 * prog.fraction)))
        context.workspace.status_text_set(f"AnimaMimic {run.plan.label}: {prog.line()} (ESC cancels)")
        _redraw(context)
        if not run.job.done:
            return {'RUNNING_MODAL'}
        self._end_modal(context)
        context.workspace.status_text_set(None)
        state = run.finish(context, self.report)
        _redraw(context)
        return state

    def cancel(self, context):
        """Blender calls this when the modal is torn down (file load, window close)."""
        run = getattr(self, "_run", None)
        if run is not None and not run.finished:
            run.job.cancel()
            run.job.join(30.0)
            run.finished = True
            if _CURRENT["run"] is run:
                _CURRENT["run"] = None
            clear_status(context)
        self._end_modal(context)


class AMM_OT_cancel(bpy.types.Operator):
    """Cancel the running AnimaMimic job (the scene stays as it was)"""

    bl_idname = "animamimic.cancel"
    bl_label = "Cancel"
    bl_options = {'REGISTER'}

    @classmethod
    def poll(cls, context):
        if current_run() is None:
            cls.poll_message_set("no AnimaMimic job is running")
            return False
        return True

    def execute(self, context):
        cancel_current()
        self.report({'INFO'}, "AnimaMimic: cancelling...")
        return {'FINISHED'}


CLASSES = (AMM_OT_cancel,)


@bpy.app.handlers.persistent
def _stop_before_load(*_args):
    """A file is about to be loaded: cancel and join the running job so it never writes into the new file."""
    run = current_run()
    if run is not None:
        run.job.cancel()
        run.job.join(30.0)
        run.finished = True
        _CURRENT["run"] = None


def register():
    if _stop_before_load not in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.append(_stop_before_load)


def unregister():
    from ..animamimic_addon.job import stop_all

    if _stop_before_load in bpy.app.handlers.load_pre:
        bpy.app.handlers.load_pre.remove(_stop_before_load)
    cancel_current()
    stop_all(timeout=30.0)
    _CURRENT["run"] = None
