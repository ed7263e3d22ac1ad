"""Blender tests: load the repository root as the package ``animamimic`` (as Blender would load
``bl_ext.<repo>.animamimic``), so ops/ and panels/ resolve their relative imports
(``from ..animamimic_addon import records``).  Engine modules must then be used through the
alias, ``animamimic.animamimic_addon.*``, never as top-level ``animamimic_addon`` (that would
be a second copy of every module).  Batch scripts can copy ``load_package``.
"""
from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ALIAS = "animamimic"

try:
    import bpy  # noqa: F401
except ImportError:  # no Blender module: nothing here can run
    collect_ignore_glob = ["test_*.py"]
    bpy = None


def load_package(root: Path = ROOT, name: str = ALIAS):
    """Import the extension folder ``root`` as package ``name`` (idempotent)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, root / "__init__.py", submodule_search_locations=[str(root)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[name]
        raise
    return mod


if bpy is not None:
    load_package()


@pytest.fixture(scope="session")
def am():
    """The extension package loaded as ``animamimic``."""
    return load_package()


@pytest.fixture()
def empty_scene():
    """A fresh empty scene (factory settings: the bundled glTF/FBX add-ons are enabled)."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield bpy.context.scene


@pytest.fixture(scope="session")
def gltf_validator():
    """Path of the Khronos validator CLI (gltf-transform), or skip."""
    exe = ROOT / "node_modules" / ".bin" / "gltf-transform"
    if not exe.is_file() or not os.access(exe, os.X_OK):
        pytest.skip("gltf-transform not installed (npm @gltf-transform/cli)")
    return exe
