"""AnimaMimic: a Blender 4.2+ extension (entry point; the engine is ``animamimic_addon/``).

Getting the Python dependencies into Blender
--------------------------------------------
AnimaMimic needs torch, warp-lang, pytetwild, trimesh, opencv-contrib-python-headless,
scipy and a few small packages next to the numpy Blender already bundles.  Blender's own
mechanism, wheels listed in ``blender_manifest.toml`` and shipped inside the extension
zip, is not used: a CUDA build of torch alone is over 2.5 GB of wheels (per platform and
Python version), far past what an extension archive or the extensions platform can carry,
and warp/torch wheels are platform specific.  Instead the add-on offers two ways, both
in *Edit > Preferences > Add-ons > AnimaMimic*, neither of which runs on its own:

1. **Install Dependencies** runs Blender's own Python (``sys.executable -m pip install
   --target <extension user folder>/site-packages -r <the extension's requirements.txt,
   minus bpy/numpy/pytest>``) in a background process, showing pip's log as it goes.  It
   runs only when you click it (it downloads from PyPI: network use is your choice there);
   nothing is installed or downloaded at import or register time.
2. **Dependencies folder**: point it at the ``site-packages`` folder of an existing Python
   3.11 virtual environment that already has the packages (for example the one made by
   ``pip install -r requirements.txt``); it is added to ``sys.path`` on register when it
   exists.

Both folders are appended to ``sys.path`` (after Blender's own paths, so Blender's numpy
stays in charge) when the add-on is enabled, and removed again when it is disabled.
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

try:
    import bpy
    from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty
    _Preferences, _Operator = bpy.types.AddonPreferences, bpy.types.Operator
except ImportError:  # plain Python (engine-only machine; pytest importing the repo root): nothing to register
    bpy = None
    BoolProperty = EnumProperty = IntProperty = StringProperty = (lambda **kw: None)
    _Preferences = _Operator = object

ROOT = Path(__file__).resolve().parent
PACKAGE = __package__ or __name__
SKIP_REQUIREMENTS = {"bpy", "numpy", "pytest"}  # Blender provides bpy and numpy; tests are not needed


# ----------------------------------------------------------------------------- dependencies

def requirement_lines(path: Path | None = None) -> list[str]:
    """Requirement specifiers from requirements.txt that Blender's Python needs (bpy, numpy, pytest left out)."""
    path = path or ROOT / "requirements.txt"
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        spec = line.split("#", 1)[0].strip()
        if not spec:
            continue
        name = spec.replace(">", "=").replace("<", "=").replace("~", "=").replace("!", "=").split("=", 1)[0]
        if name.split("[", 1)[0].strip().lower() not in SKIP_REQUIREMENTS:
            out.append(spec)
    return out


def user_site_packages(create: bool = False) -> str:
    """<extension user folder>/site-packages ('' outside an installed extension)."""
    try:
        return bpy.utils.extension_path_user(PACKAGE, path="site-packages", create=create)
    except (ValueError, AttributeError, RuntimeError):
        return ""


class Installer:
    """One pip run in a background process; the log is collected by a reader thread (no bpy there)."""

    def __init__(self):
        self.proc = None
        self.thread = None
        self.log: list[str] = []
        self.returncode = None
        self.started = 0.0

    @property
    def running(self) -> bool:
        return self.proc is not None and self.returncode is None

    def command(self, target: str, requirements: list[str], extra: list[str] = ()) -> list[str]:
        return [sys.executable, "-m", "pip", "install", "--upgrade", "--no-input", "--disable-pip-version-check",
                "--no-warn-script-location", "--target", target, *extra, *requirements]

    def start(self, target: str, requirements: list[str], extra: list[str] = ()):
        if self.running:
            raise RuntimeError("an installation is already running")
        os.makedirs(target, exist_ok=True)
        self.log, self.returncode, self.started = [], None, time.time()
        cmd = self.command(target, requirements, list(extra))
        self.log.append("$ " + " ".join(cmd))
        env = dict(os.environ, PYTHONNOUSERSITE="1")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.thread = threading.Thread(target=self._read, name="animamimic-pip", daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stdout:
            self.log.append(line.rstrip())
        self.returncode = self.proc.wait()
        self.log.append(f"pip finished with exit code {self.returncode}")

    def wait(self, timeout: float) -> int:
        """Block until pip ends (killing it after timeout seconds); returns its exit code."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.log.append(f"pip killed after {timeout:.0f} s")
        self.thread.join(timeout=10)
        return self.proc.returncode if self.returncode is None else self.returncode

    def stop(self):
        if self.running:
            self.proc.kill()
        if self.thread is not None:
            self.thread.join(timeout=10)


INSTALLER = Installer()
_added_paths: list[str] = []


def add_dependency_paths(prefs=None) -> list[str]:
    """Append the extension's site-packages and the preferences' deps folder to sys.path (if they exist)."""
    candidates = [user_site_packages()]
    if prefs is not None and prefs.deps_dir:
        candidates.append(bpy.path.abspath(prefs.deps_dir))
    for p in candidates:
        if p and os.path.isdir(p) and p not in sys.path:
            sys.path.append(p)
            _added_paths.append(p)
    return list(_added_paths)


def remove_dependency_paths():
    while _added_paths:
        p = _added_paths.pop()
        if p in sys.path:
            sys.path.remove(p)


def missing_modules() -> list[str]:
    """Import names of the engine's dependencies that Python cannot find right now."""
    import importlib.util

    names = ("torch", "warp", "pytetwild", "trimesh", "cv2", "scipy")
    return [n for n in names if importlib.util.find_spec(n) is None]


# ----------------------------------------------------------------------------- preferences

def preferences(context=None):
    """The add-on preferences, or None when the add-on is not enabled (e.g. loaded as a plain package)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(PACKAGE)
    return addon.preferences if addon is not None else None


def _deps_dir_changed(self, context):
    add_dependency_paths(self)


class AnimaMimicPreferences(_Preferences):
    bl_idname = PACKAGE

    device: EnumProperty(
        name="Compute device",
        items=(("auto", "Auto", "CUDA when torch sees a GPU, else CPU"),
               ("cpu", "CPU", "Always compute on the CPU"),
               ("cuda", "CUDA", "Compute on the NVIDIA GPU (fails with a message when none is available)")),
        default="auto")
    threads: IntProperty(name="CPU threads",
                         description="CPU compute threads (0 = the cores the machine's load leaves free)",
                         default=0, min=0, max=256)
    cache_dir: StringProperty(name="Cache folder", subtype="DIR_PATH",
                              description="Where intermediate results are cached (empty: next to the output)")
    deps_dir: StringProperty(name="Dependencies folder", subtype="DIR_PATH", update=_deps_dir_changed,
                             description="site-packages of an existing Python 3.11 environment with the "
                                         "dependencies (added to sys.path when it exists)")
    debug: BoolProperty(name="Debug", default=False,
                        description="Show full tracebacks in error reports and the console")

    def draw(self, context):
        layout = self.layout
        col = layout.column()
        col.prop(self, "device")
        col.prop(self, "threads")
        col.prop(self, "cache_dir")
        col.prop(self, "debug")
        box = layout.box()
        box.label(text="Python dependencies", icon="SCRIPT")
        missing = missing_modules()
        box.label(text="All found" if not missing else "Missing: " + ", ".join(missing),
                  icon="CHECKMARK" if not missing else "ERROR")
        box.prop(self, "deps_dir")
        row = box.row()
        row.enabled = not INSTALLER.running
        row.operator(ANIMAMIMIC_OT_install_dependencies.bl_idname, icon="IMPORT")
        box.label(text=f"Install folder: {user_site_packages() or '(extension not installed)'}")
        if INSTALLER.log:
            sub = box.column(align=True)
            for line in INSTALLER.log[-8:]:
                sub.label(text=line[:160])


class ANIMAMIMIC_OT_install_dependencies(_Operator):
    """Download and install AnimaMimic's Python dependencies into the extension's own folder with pip"""

    bl_idname = "animamimic.install_dependencies"
    bl_label = "Install Dependencies"
    bl_options = {"REGISTER"}

    timeout: IntProperty(name="Time limit (s)", default=3600, min=10, options={"SKIP_SAVE"})

    def _start(self):
        target = user_site_packages(create=True)
        if not target:
            self.report({"ERROR"}, "AnimaMimic: install folder: the extension is not installed as an extension")
            return False
        try:
            INSTALLER.start(target, requirement_lines())
        except (OSError, RuntimeError) as e:
            self.report({"ERROR"}, f"AnimaMimic: dependency install: {e}")
            return False
        return True

    def _finish(self, context):
        if INSTALLER.returncode == 0:
            add_dependency_paths(preferences(context))
            self.report({"INFO"}, "AnimaMimic: dependencies installed")
            return {"FINISHED"}
        tail = next((ln for ln in reversed(INSTALLER.log) if ln.strip()), "")
        self.report({"ERROR"}, f"AnimaMimic: pip failed (exit {INSTALLER.returncode}): {tail[:200]}")
        return {"CANCELLED"}

    def execute(self, context):  # background mode: no event loop, so wait here (with a time limit)
        if not self._start():
            return {"CANCELLED"}
        INSTALLER.wait(self.timeout)
        return self._finish(context)

    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        if not self._start():
            return {"CANCELLED"}
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        for area in context.screen.areas if context.screen else ():
            if area.type == "PREFERENCES":
                area.tag_redraw()
        if INSTALLER.running and time.time() - INSTALLER.started > self.timeout:
            INSTALLER.stop()
        if INSTALLER.running:
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        return self._finish(context)


CLASSES = (AnimaMimicPreferences, ANIMAMIMIC_OT_install_dependencies)
_state = {"classes": [], "ops": False, "panels": False}


def _set_warp_cache():
    """Warp compiles its kernels into the extension's own user folder (unless the user set a folder)."""
    try:
        path = bpy.utils.extension_path_user(__package__, path="warp-cache", create=True)
    except (ValueError, AttributeError, OSError):  # not installed as an extension (tests, batch)
        return
    os.environ.setdefault("ANIMAMIMIC_WARP_CACHE", path)


def register():
    """Preferences first, then the dependency paths, then ops and panels."""
    if bpy is None:
        raise ImportError("AnimaMimic's add-on part needs Blender (bpy); the engine animamimic_addon/ does not")
    if _state["classes"]:
        return
    try:
        for cls in CLASSES:
            bpy.utils.register_class(cls)
            _state["classes"].append(cls)
        add_dependency_paths(preferences())
        _set_warp_cache()
        from .animamimic_addon import threads

        threads.prepare_env()  # passive OpenMP wait etc., before torch is first imported
        from . import ops, panels

        ops.register()
        _state["ops"] = True
        panels.register()
        _state["panels"] = True
    except BaseException:
        unregister()
        raise


def unregister():
    """Reverse of register(); safe to call twice."""
    if bpy is None:
        return
    if _state["panels"]:
        from . import panels

        panels.unregister()
        _state["panels"] = False
    if _state["ops"]:
        from . import ops

        ops.unregister()
        _state["ops"] = False
    INSTALLER.stop()
    while _state["classes"]:
        cls = _state["classes"].pop()
        try:
            bpy.utils.unregister_class(cls)
        except RuntimeError:
            pass
    remove_dependency_paths()
