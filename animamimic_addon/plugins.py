"""One plug-in contract for riggers, maskers, trackers and depth estimators, and their registry.

A plug-in is a class with a ``name``, ``from_config(cfg, device)`` (cheap: it only reads settings and
resolves paths, it loads no model) and ``available() -> (ok, message)``, which looks only at local files
and imports (the message says in plain words what is missing, e.g. which checkpoint file to put where;
nothing is ever downloaded).  What it computes depends on its kind:

========  ======================  =============================================================
kind      chosen by config key    call
========  ======================  =============================================================
rigger    ``rig.source``          ``rig(mesh, cfg, ctx) -> Rig`` (also ``skeleton`` and ``skin``)
mask      ``perceive.mask``       ``__call__(images, background, init_mask, ctx) -> (T, H, W)``
tracks    ``perceive.tracks``     ``__call__(images, masks, queries, ctx) -> (xy, visibility)``
depth     ``perceive.depth``      ``__call__(images, ctx) -> (T, H, W)`` (``none``: depth off)
========  ======================  =============================================================

Built-ins are listed by import path and imported on first use, so listing them (the panel's enums,
``--set`` error messages) loads no model code.  ``register(kind, name, cls)`` adds a plug-in; it is then
selectable with ``--set perceive.tracks=<name>`` (or the kind's key) like a built-in.
"""
from __future__ import annotations

import importlib
from typing import Protocol, runtime_checkable

from .errors import InputError

__all__ = ["Plugin", "KINDS", "register", "get", "names", "available", "enum_items"]

KINDS = {"rigger": "rig.source", "mask": "perceive.mask", "tracks": "perceive.tracks", "depth": "perceive.depth"}


@runtime_checkable
class Plugin(Protocol):
    name: str

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "Plugin": ...

    def available(self) -> tuple[bool, str]: ...


# name -> "module:Class" (imported on use), a class, or None (the kind switched off)
_REGISTRY: dict = {
    "rigger": {"heuristic": "animamimic_addon.rig.plugins:HeuristicRigger",
               "unirig": "animamimic_addon.rig.plugins:UniRigRigger"},
    "mask": {"key": "animamimic_addon.perceive.masks:KeyMasker",
             "sam2": "animamimic_addon.perceive.masks:Sam2Masker"},
    "tracks": {"flow": "animamimic_addon.perceive.tracks:FlowTracker",
               "lk": "animamimic_addon.perceive.tracks:LKTracker",
               "cotracker3": "animamimic_addon.perceive.tracks:CoTracker3Tracker",
               "alltracker": "animamimic_addon.perceive.tracks:AllTrackerTracker"},
    "depth": {"none": None,
              "depth_anything_v2": "animamimic_addon.perceive.depth:DepthAnythingV2",
              "vggt": "animamimic_addon.perceive.depth:VGGTDepth"},
}


def _kind(kind: str) -> dict:
    if kind not in _REGISTRY:
        raise InputError(f"plug-in kind {kind!r}", f"unknown; use one of {', '.join(KINDS)}")
    return _REGISTRY[kind]


def register(kind: str, name: str, cls) -> None:
    """Add (or replace) the plug-in class ``cls`` (or a "module:Class" path) as ``name`` of ``kind``."""
    if not isinstance(name, str) or not name.strip():
        raise InputError(f"{kind} plug-in name", "must be a non-empty string")
    _kind(kind)[name] = cls


def names(kind: str) -> list:
    """Registered names of ``kind``, built-ins first, in registration order."""
    return list(_kind(kind))


def _class(kind: str, name: str):
    reg = _kind(kind)
    if name not in reg:
        raise InputError(f"{KINDS[kind]} {name!r}", f"unknown {kind} plug-in; use one of {', '.join(reg)}")
    cls = reg[name]
    if isinstance(cls, str):
        module, _, attr = cls.partition(":")
        if module.startswith("animamimic_addon."):  # the engine may be imported under a package alias
            module = __name__.rpartition(".")[0] + module[len("animamimic_addon"):]
        cls = getattr(importlib.import_module(module), attr)
    return cls


def get(kind: str, name: str, cfg, device: str = "cpu"):
    """The plug-in ``name`` of ``kind`` set up from its config section ``cfg`` (None for a switched-off kind).

    An unknown name is an InputError naming the config key and the registered names.
    """
    cls = _class(kind, name)
    return None if cls is None else cls.from_config(cfg, device)


def available(kind: str, name: str, cfg=None) -> tuple[bool, str]:
    """(ok, plain message) for the plug-in ``name``: whether it can run here, else what is missing."""
    try:
        cls = _class(kind, name)
    except InputError as e:
        return False, str(e)
    if cls is None:
        return True, "off"
    if cfg is None:
        from .config import Config

        c = Config()
        cfg = c.rig if kind == "rigger" else c.perceive
    return cls.from_config(cfg).available()


# what the panel shows for the built-ins (listing them imports nothing: a plug-in's module may need torch)
_DESCRIPTIONS = {
    ("rigger", "heuristic"): "Build a skeleton and skin weights from the mesh (no model weights needed)",
    ("rigger", "unirig"): "Run a local UniRig checkout (its checkpoints and a GPU), or import its .npz",
    ("mask", "key"): "Background keying + GrabCut (no model weights needed)",
    ("mask", "sam2"): "SAM 2 video segmentation from a local checkpoint",
    ("tracks", "flow"): "Chained DIS optical flow (no model weights needed)",
    ("tracks", "lk"): "Pyramidal Lucas-Kanade (no model weights needed)",
    ("tracks", "cotracker3"): "CoTracker3 from a local checkpoint",
    ("tracks", "alltracker"): "AllTracker from a local checkpoint and code folder",
    ("depth", "none"): "No depth term",
    ("depth", "depth_anything_v2"): "Depth Anything V2 from a local checkpoint",
    ("depth", "vggt"): "VGGT from a local checkpoint",
}


def enum_items(kind: str) -> list:
    """[(name, label, description)] of ``kind``'s plug-ins, for a Blender EnumProperty; imports no plug-in module."""
    out = []
    for name, cls in _kind(kind).items():
        desc = _DESCRIPTIONS.get((kind, name))
        if desc is None:  # a registered class: the first line of its docstring
            desc = ((getattr(cls, "__doc__", None) or "").strip().splitlines() or [name])[0]
        out.append((name, name.replace("_", " ").title() if name != "lk" else "LK", desc))
    return out
