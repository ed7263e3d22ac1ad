"""The one configuration tree: dataclasses, shown in the panel, loadable from TOML.

Each stage owns its section (``rig/config.py``, ``render/config.py`` ...); this module
composes them and validates user input: an unknown key is an error that names the
closest valid key; every numeric key has a valid range (the ``RANGES`` table of its section),
checked wherever a config is loaded (TOML, ``--set``, presets, CLI flags) with the key named, and
NaN / infinity are refused.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from .errors import InputError
from .fit.config import LossWeights, Stage1Config
from .perceive.config import PerceiveConfig
from .physics.config import Stage2Config
from .render.config import RenderConfig
from .rig.config import RigConfig

__all__ = ["Config", "LossWeights", "Stage1Config", "Stage2Config", "PerceiveConfig", "RenderConfig",
           "RigConfig", "load_toml", "from_dict", "to_dict", "preset", "check_ranges", "key_range"]


@dataclass
class Config:
    """Everything the pipeline needs besides its inputs."""

    RANGES: ClassVar[dict] = {"threads": (0, 1024), "seed": (0, 2**63 - 1), "fps": (0.0, 1000.0),
                              "max_fit_faces": (4, 100_000_000)}

    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # CPU compute threads, 0 = the cores the machine's load leaves free (animamimic_addon/threads.py)
    seed: int = 0
    fps: float = 0.0  # 0 = the frames' own fps (or 24)
    cache_dir: str = ""  # "" = a folder next to the output
    max_fit_faces: int = 60000  # larger meshes: perception + stage 1 on a decimated proxy (motion is rig-level)
    rig: RigConfig = field(default_factory=RigConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    perceive: PerceiveConfig = field(default_factory=PerceiveConfig)
    stage1: Stage1Config = field(default_factory=Stage1Config)
    stage2: Stage2Config = field(default_factory=Stage2Config)


def to_dict(cfg) -> dict:
    """Plain nested dict of a config dataclass."""
    return dataclasses.asdict(cfg)


def _coerce(value, typ, where: str):
    origin = typing.get_origin(typ)
    if typ is bool:
        if isinstance(value, bool):
            return value
        raise InputError(where, f"expected true/false, got {value!r}")
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(where, f"expected an integer, got {value!r}")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(where, f"expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise InputError(where, f"expected a finite number, got {value!r}")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise InputError(where, f"expected a string, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise InputError(where, f"expected a list, got {value!r}")
        args = [a for a in typing.get_args(typ) if a is not Ellipsis]
        return [_coerce(v, args[0], where) for v in value] if len(args) == 1 else list(value)
    return value


# keys that were removed, with what to set instead (old TOML files get this, not "unknown key")
REMOVED_KEYS = {
    "perceive.max_size": "was merged into render.resolution, the one working image size (the pipeline scales the "
                         "camera and frames to it once); set render.resolution instead",
}


def _fill(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise InputError(where or "config", f"expected a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        path = f"{where}.{key}" if where else key
        if path in REMOVED_KEYS:
            raise InputError(f"config key {path!r}", REMOVED_KEYS[path])
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(names)}"
            raise InputError(f"config key {path!r}", f"unknown key{hint}")
        typ = hints[key]
        if dataclasses.is_dataclass(typ):
            kwargs[key] = _fill(typ, value, path)
        else:
            kwargs[key] = _coerce(value, typ, f"config key {path!r}")
            _check_range(cls, key, kwargs[key], path)
    return cls(**kwargs)


def key_range(cls, key: str):
    """(lo, hi) of a numeric key of a config section, or None."""
    return getattr(cls, "RANGES", {}).get(key)


def _check_range(cls, key: str, value, path: str) -> None:
    """``value`` (or each item of a list) within the key's range."""
    if isinstance(value, (list, tuple)):
        for v in value:
            _check_range(cls, key, v, path)
        return
    rng = key_range(cls, key)
    if rng is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    lo, hi = rng
    if not math.isfinite(value) or not lo <= value <= hi:
        raise InputError(f"config key {path!r}", f"{value!r} is outside its valid range [{lo:g}, {hi:g}]")


def check_ranges(cfg, where: str = "") -> None:
    """Raise InputError naming the first key of ``cfg`` (a config dataclass) outside its range or not finite."""
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        path = f"{where}.{f.name}" if where else f.name
        if dataclasses.is_dataclass(v):
            check_ranges(v, path)
        elif isinstance(v, float) and not math.isfinite(v):
            raise InputError(f"config key {path!r}", f"expected a finite number, got {v!r}")
        else:
            _check_range(type(cfg), f.name, v, path)


def from_dict(data: dict) -> Config:
    """Config from a nested dict; unknown keys raise InputError naming the closest key."""
    return _fill(Config, data, "")


def load_toml(path) -> Config:
    """Config from a TOML file (missing keys keep their defaults)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise InputError(str(p), f"cannot read config ({e.strerror or e})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(p), f"invalid TOML ({e})") from None
    return from_dict(data)


def with_settings(cfg: Config, items) -> Config:
    """``cfg`` with ``KEY=VALUE`` settings applied (TOML values: ``stage2.levels=2``, ``stage2.enabled=false``)."""
    data = to_dict(cfg)
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise InputError(f"setting {item!r}", "expected KEY=VALUE, e.g. stage2.levels=2")
        try:
            value = tomllib.loads(f"v = {value.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = value.strip()  # a bare word: a string
        *parents, leaf = key.strip().split(".")
        node = data
        for name in parents:
            if not isinstance(node.get(name), dict):
                raise InputError(f"setting {item!r}", f"{name!r} is not a section of the config")
            node = node[name]
        node[leaf] = value
    return from_dict(data)


def preset(name: str) -> Config:
    """Named quality presets: 'quick' (CPU, minutes), 'default', 'high'."""
    cfg = Config()
    if name == "quick":
        cfg.render.resolution = 160
        cfg.stage1.iterations = 120
        cfg.perceive.n_tracks = 300
        cfg.stage2.fit_iterations = 3
        cfg.stage2.levels = 1
        cfg.stage2.edge_length_fac = 0.12
        cfg.stage2.time_budget_s = 150.0
    elif name == "high":
        cfg.render.resolution = 512
        cfg.stage1.iterations = 1000
        cfg.perceive.n_tracks = 1500
        cfg.stage2.fit_iterations = 40
        cfg.stage2.levels = 3
    elif name != "default":
        raise InputError(f"preset {name!r}", "unknown preset; use quick, default or high")
    check_ranges(cfg)
    return cfg
