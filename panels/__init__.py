"""N-panel: register/unregister plumbing only (same pattern as ops/__init__.py)."""
from __future__ import annotations

from pathlib import Path

from ..ops import register_modules, unregister_modules

MODULES = ["main_panel"]
CLASSES: list = []

_registered: list = []


def register():
    register_modules(__package__, Path(__file__).parent, MODULES, CLASSES, _registered)


def unregister():
    unregister_modules(_registered)
