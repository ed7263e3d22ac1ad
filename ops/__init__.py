"""Operators: register/unregister plumbing only.

Each module named in MODULES defines ``CLASSES`` (registered in order) and may define
``register()`` / ``unregister()`` hooks, called after its classes are registered and
before they are unregistered.  A listed module whose file does not exist yet is skipped.
``unregister()`` is symmetric and safe to call twice.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import bpy

MODULES = ["properties", "runner", "canonical_ops", "rig_ops", "animate_ops", "physics_ops", "export_ops",
           "preview"]
CLASSES: list = []  # classes registered directly by this package (none yet), after the modules' ones

_registered: list = []  # (module, [classes]) in registration order


def _modules(package: str, folder: Path, names):
    out = []
    for name in names:
        if (folder / f"{name}.py").is_file() or (folder / name / "__init__.py").is_file():
            out.append(importlib.import_module(f".{name}", package))
    return out


def register_modules(package: str, folder: Path, names, extra_classes, registered: list):
    """Register CLASSES and hooks of each module (then extra_classes); roll back on failure.  Nothing to do
    when ``registered`` already holds a registration (a second call is safe)."""
    if registered:
        return
    try:
        for mod in _modules(package, folder, names) + [None]:
            classes = list(getattr(mod, "CLASSES", ())) if mod is not None else list(extra_classes)
            done = []
            registered.append((mod, done))
            for cls in classes:
                bpy.utils.register_class(cls)
                done.append(cls)
            if mod is not None and callable(getattr(mod, "register", None)):
                mod.register()
    except BaseException:
        unregister_modules(registered)
        raise


def unregister_modules(registered: list):
    """Undo register_modules in reverse order; tolerant of partial registration and repeated calls."""
    while registered:
        mod, done = registered.pop()
        if mod is not None and callable(getattr(mod, "unregister", None)):
            try:
                mod.unregister()
            except Exception as e:  # keep unregistering the rest
                print(f"AnimaMimic: {mod.__name__}.unregister failed: {e}")
        for cls in reversed(done):
            try:
                bpy.utils.unregister_class(cls)
            except RuntimeError:  # already gone (e.g. Blender unregistered it)
                pass


def register():
    register_modules(__package__, Path(__file__).parent, MODULES, CLASSES, _registered)


def unregister():
    unregister_modules(_registered)
