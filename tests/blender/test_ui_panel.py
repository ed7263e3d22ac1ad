"""The N-panel's draw() with a recording stand-in for ``self.layout``: which buttons appear,
which are enabled and which reason is shown, in each workflow state."""
import tempfile
import threading
import time
from types import SimpleNamespace

import pytest

bpy = pytest.importorskip("bpy")

from animamimic_blender_testkit import ops_support

S = ops_support()


ICONS = {i.identifier for i in bpy.types.UILayout.bl_rna.functions["prop"].parameters["icon"].enum_items}


def _check_icon(icon):
    assert icon in ICONS, f"unknown icon {icon!r}"


def _check_args(fn: str, kw: dict):
    """The keyword arguments exist on the real UILayout function (catches draw errors only the GUI would hit)."""
    params = {p.identifier for p in bpy.types.UILayout.bl_rna.functions[fn].parameters}
    assert set(kw) <= params, f"UILayout.{fn} has no argument(s) {sorted(set(kw) - params)}"


class OpProps:
    """What layout.operator() returns: only the operator's real properties can be set."""

    def __init__(self, idname):
        group, name = idname.split(".")
        object.__setattr__(self, "_names", set(getattr(getattr(bpy.ops, group), name).get_rna_type().properties.keys()))

    def __setattr__(self, key, value):
        assert key in self._names, f"operator has no property {key!r}"
        object.__setattr__(self, key, value)


class FakeLayout:
    """Records label / prop / operator calls; ``enabled`` is inherited from the parent layouts."""

    def __init__(self, log, parent=None, kind="layout"):
        self.log, self.parent, self.kind = log, parent, kind
        self.enabled = True
        self.active = True
        self.alert = False
        self.use_property_split = False
        self.use_property_decorate = False
        self.scale_y = 1.0

    def effective_enabled(self):
        node, ok = self, True
        while node is not None:
            ok = ok and node.enabled
            node = node.parent
        return ok

    def _child(self, kind):
        return FakeLayout(self.log, self, kind)

    def row(self, **kw):
        _check_args("row", kw)
        return self._child("row")

    def column(self, **kw):
        _check_args("column", kw)
        return self._child("column")

    def box(self):
        return self._child("box")

    def split(self, **kw):
        _check_args("split", kw)
        return self._child("split")

    def separator(self, **kw):
        pass

    def label(self, text="", icon='NONE', **kw):
        _check_icon(icon)
        _check_args("label", kw)
        self.log.append(SimpleNamespace(kind="label", text=text, icon=icon, layout=self))

    def prop(self, data, prop, **kw):
        assert hasattr(data, prop), f"panel draws unknown property {prop!r}"
        _check_icon(kw.get("icon", 'NONE'))
        _check_args("prop", kw)
        self.log.append(SimpleNamespace(kind="prop", prop=prop, data=data, layout=self, text=kw.get("text")))

    def operator(self, idname, text="", icon='NONE', **kw):
        _check_icon(icon)
        _check_args("operator", kw)
        group, name = idname.split(".")
        assert hasattr(getattr(bpy.ops, group), name), f"panel draws unknown operator {idname}"
        props = OpProps(idname)
        self.log.append(SimpleNamespace(kind="operator", idname=idname, text=text, layout=self, props=props))
        return props


PANELS = ("VIEW3D_PT_animamimic", "VIEW3D_PT_animamimic_canonical", "VIEW3D_PT_animamimic_rig",
          "VIEW3D_PT_animamimic_frames", "VIEW3D_PT_animamimic_animate", "VIEW3D_PT_animamimic_physics",
          "VIEW3D_PT_animamimic_export")


def draw_all():
    """Draw every AnimaMimic panel in order; returns the log."""
    log = []
    for name in PANELS:
        cls = getattr(bpy.types, name)
        cls.draw(SimpleNamespace(layout=FakeLayout(log)), bpy.context)
    return log


def buttons(log):
    """{operator idname: (enabled, reason label drawn right after it or None)}."""
    out = {}
    for i, e in enumerate(log):
        if e.kind != "operator":
            continue
        reason = None
        nxt = log[i + 1] if i + 1 < len(log) else None
        if nxt is not None and nxt.kind == "label" and nxt.icon == 'INFO' and nxt.layout.parent is e.layout.parent:
            reason = nxt.text
        out.setdefault(e.idname, (e.layout.effective_enabled(), reason))
    return out


def labels(log):
    return [e.text for e in log if e.kind == "label"]


@pytest.fixture(autouse=True)
def scene():
    yield from S.operator_scene()


JOB_BUTTONS = ("animamimic.render_canonical", "animamimic.rig", "animamimic.animate", "animamimic.refine_physics",
               "animamimic.write_preview", "animamimic.export_gltf", "animamimic.export_fbx")


def _check_consistent_with_poll(b):
    for idname in JOB_BUTTONS:
        group, name = idname.split(".")
        assert b[idname][0] == getattr(getattr(bpy.ops, group), name).poll(), idname


def test_panel_sections_in_pipeline_order():
    for name in PANELS[1:]:
        cls = getattr(bpy.types, name)
        assert cls.bl_parent_id == "VIEW3D_PT_animamimic" and cls.bl_category == "AnimaMimic"
        assert cls.bl_space_type == 'VIEW_3D' and cls.bl_region_type == 'UI'
    titles = [getattr(bpy.types, n).bl_label for n in PANELS[1:]]
    assert titles == ["1. Canonical view", "2. Rig", "3. Reference frames", "4. Animate", "5. Physics", "6. Export"]
    order = [e.idname for e in draw_all() if e.kind == "operator" and e.idname in JOB_BUTTONS]
    assert order == ["animamimic.render_canonical", "animamimic.rig", "animamimic.animate",
                     "animamimic.write_preview", "animamimic.refine_physics", "animamimic.export_gltf",
                     "animamimic.export_fbx"]


def test_nothing_selected_everything_disabled_with_reason():
    S.select_only(None)
    log = draw_all()
    b = buttons(log)
    for idname in JOB_BUTTONS:
        assert b[idname] == (False, "select a mesh object"), idname
    assert "Select a mesh object" in labels(log)
    _check_consistent_with_poll(b)


def test_mesh_selected_canonical_and_rig_enabled():
    S.column_mesh("Bar")
    b = buttons(draw_all())
    assert b["animamimic.render_canonical"] == (True, None)
    assert b["animamimic.rig"] == (True, None)
    assert b["animamimic.animate"] == (False, "no rig yet: press Rig first")
    assert b["animamimic.refine_physics"][0] is False
    assert b["animamimic.export_gltf"] == (False, "no rig yet: press Rig first")
    _check_consistent_with_poll(b)


def test_rig_source_armature_needs_an_armature(scene):
    S.column_mesh("Bar")
    scene.animamimic.rig_source = "armature"
    b = buttons(draw_all())
    assert b["animamimic.rig"][0] is False and "no Armature" in b["animamimic.rig"][1]
    scene.animamimic.rig_source = "file"
    log = draw_all()
    assert buttons(log)["animamimic.rig"] == (False, "rig source 'Rig file': set the rig file")
    assert any(e.kind == "prop" and e.prop == "rig_path" for e in log)


def test_rigged_then_clip_then_camera(scene):
    obj = S.column_mesh("Bar")
    S.rig_by_hand(obj)
    b = buttons(draw_all())
    assert b["animamimic.animate"] == (False, "no frames folder: add a reference clip")
    assert b["animamimic.export_gltf"] == (True, None) and b["animamimic.export_fbx"] == (True, None)
    assert b["animamimic.refine_physics"] == (False, "not animated yet: press Animate first")
    frames = tempfile.mkdtemp(prefix="amm-frames-")
    bpy.ops.animamimic.clip_add(path=frames, name="Walk")
    log = draw_all()
    assert buttons(log)["animamimic.animate"] == (False,
                                                  "no camera: render the canonical view first (or pick a camera)")
    assert any(e.kind == "prop" and e.prop == "path" for e in log)  # the clip row is drawn
    S.add_camera()
    b = buttons(draw_all())
    assert b["animamimic.animate"] == (True, None)
    assert b["animamimic.write_preview"] == (False, "not animated yet: press Animate first")
    _check_consistent_with_poll(b)
    scene.animamimic.clips[0].enabled = False
    assert buttons(draw_all())["animamimic.animate"][1] == "no frames folder: add a reference clip"


def test_animated_state_enables_physics_preview_export(scene):
    obj = S.column_mesh("Bar")
    arm = S.rig_by_hand(obj)
    S.add_camera()
    act = S.animate_by_hand(arm)
    frames = tempfile.mkdtemp(prefix="amm-frames-")
    act.animamimic_source = frames
    log = draw_all()
    b = buttons(log)
    for idname in ("animamimic.refine_physics", "animamimic.write_preview", "animamimic.export_gltf",
                   "animamimic.export_fbx", "animamimic.rig", "animamimic.render_canonical"):
        assert b[idname] == (True, None), idname
    assert any(t.startswith("Action: HandAction") for t in labels(log))
    assert any(t.startswith("Armature: Bar_arm (2 bones)") for t in labels(log))
    _check_consistent_with_poll(b)
    scene.animamimic.stage2_enabled = False
    log = draw_all()
    assert buttons(log)["animamimic.refine_physics"] == (False, "physics refinement is switched off")
    shape_mode = [e for e in log if e.kind == "prop" and e.prop == "shape_mode"][0]
    assert shape_mode.layout.effective_enabled() is False


def test_advanced_fold_shows_loss_weights(scene):
    props = [e.prop for e in draw_all() if e.kind == "prop"]
    assert "mask" not in props and "show_advanced" in props
    scene.animamimic.show_advanced = True
    log = draw_all()
    weights = [e.prop for e in log if e.kind == "prop" and e.data == scene.animamimic.weights]
    assert weights == ["rgb", "mask", "track", "depth", "cover", "smooth1", "smooth2", "reg"]
    assert "depth_prior" in [e.prop for e in log if e.kind == "prop" and e.data == scene.animamimic]


def test_running_job_shows_progress_and_cancel_and_disables_buttons(scene):
    R = S.ops("runner")
    obj = S.column_mesh("Bar")
    S.rig_by_hand(obj)

    def job(ctx):
        for i in range(100000):
            time.sleep(0.002)
            ctx.progress("stage1", i + 1, 100000, loss=0.5, fraction=0.3, losses={"mask": 0.25, "track": 0.125})

    run = R.Run(R.Plan("Animate", job, ())).start()
    try:
        t0 = time.time()
        while run.job.progress.iteration < 2 and time.time() - t0 < 20:
            time.sleep(0.01)
        R.publish(bpy.context, "Animate", run.job.progress)  # what the modal timer does
        log = draw_all()
        b = buttons(log)
        for idname in ("animamimic.render_canonical", "animamimic.rig", "animamimic.animate"):
            assert b[idname] == (False, "Animate is running: wait or press Cancel"), idname
        assert b["animamimic.cancel"] == (True, None)
        text = " | ".join(labels(log))
        assert "Animate: stage1" in text and "loss 0.5" in text and "iteration" in text
        assert "mask 0.25, track 0.125" in text
        assert any(e.kind == "prop" and e.prop == "fraction" for e in log)
    finally:
        R.cancel_current()
        assert run.wait(20)
    assert run.finish(bpy.context, lambda k, m: None) == {'CANCELLED'}
    assert not [t for t in threading.enumerate() if t.name.startswith("animamimic-") and t.is_alive()]
    log = draw_all()
    assert "animamimic.cancel" not in buttons(log)
    assert any("cancelled" in t for t in labels(log))  # the status line keeps the last result
