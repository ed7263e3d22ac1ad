"""Rigging: the heuristic rigger (no weights), rig importers and rigger plug-ins.

``make_rig(mesh, cfg, ctx)`` dispatches on ``cfg.source``: a rig file -- file (a rigged .glb/.gltf, or a
UniRig .npz / RigNet .txt by extension) | rignet (a ``*_rig.txt``) -- or a rigger plug-in (animamimic_addon/plugins.py):
heuristic (built-in) | unirig (``cfg.path`` an .npz to import, or a local UniRig checkout to run).
'armature' (an Armature already in the Blender scene) is read by the Blender bridge, not here.
"""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..records import Mesh, Rig
from .config import RigConfig

__all__ = ["RigConfig", "make_rig", "heuristic_rig"]


def heuristic_rig(mesh: Mesh, cfg: RigConfig = RigConfig(), ctx=None) -> Rig:
    """See :func:`animamimic_addon.rig.heuristic.heuristic_rig`."""
    from .heuristic import heuristic_rig as _h

    return _h(mesh, cfg, ctx)


def _need_file(cfg: RigConfig, kinds: str) -> Path:
    if not cfg.path:
        raise InputError("rig.path", f"rig source {cfg.source!r} needs a file ({kinds})")
    p = Path(cfg.path).expanduser()
    if not p.exists():
        raise InputError(str(p), "rig file does not exist")
    return p


def make_rig(mesh: Mesh, cfg: RigConfig | None = None, ctx=None) -> Rig:
    """A validated Rig for ``mesh`` from the source ``cfg.source`` names."""
    from . import importers

    cfg = cfg or RigConfig()
    src = cfg.source
    if src == "armature":
        raise InputError("rig.source 'armature'", "an Armature in the scene is read by the Blender bridge, "
                                                  "not by the engine; pick it in Blender or export it as .glb")
    elif src == "file":
        p = _need_file(cfg, ".glb/.gltf, UniRig .npz or RigNet .txt")
        ext = p.suffix.lower()
        if ext in (".glb", ".gltf"):
            rig = importers.rig_from_gltf(p, mesh, cfg)
        elif ext == ".npz":
            rig = importers.rig_from_unirig(p, mesh, cfg)
        elif ext == ".txt":
            rig = importers.rig_from_rignet(p, mesh, cfg)
        elif ext == ".fbx":
            raise InputError(str(p), "FBX rigs are imported in Blender (rig source 'armature') or convert to .glb")
        else:
            raise InputError(str(p), f"unknown rig file type {ext!r}; use .glb, .gltf, .npz or .txt")
    elif src == "rignet":
        rig = importers.rig_from_rignet(_need_file(cfg, "RigNet *_rig.txt"), mesh, cfg)
    else:  # a rigger plug-in (heuristic, unirig or one registered with plugins.register("rigger", ...))
        from .. import plugins

        if src not in plugins.names("rigger"):
            raise InputError(f"rig.source {src!r}",
                             f"unknown; use {', '.join(plugins.names('rigger') + ['armature', 'file', 'rignet'])}")
        rig = plugins.get("rigger", src, cfg).rig(mesh, cfg, ctx)
    rig.validate(mesh.n_vertices)
    return rig
