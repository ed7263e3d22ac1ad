"""Command-line choice of benchmark cases, shared by the diagnosis scripts (benchmarks/novel_diag.py,
limb_diag.py, energy_diag.py): which assets, clip, camera azimuth, frames and settings, as the harness takes them."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_case_arguments(p: argparse.ArgumentParser) -> None:
    """--assets, --only, --clip, --azimuth, --quick, --frames, --fps, --res, --set (the harness's meanings)."""
    p.add_argument("--assets", required=True)
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--clip", default="auto")
    p.add_argument("--azimuth", type=float, default=60.0)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--frames", type=int, default=49)
    p.add_argument("--fps", type=float, default=24.0)
    p.add_argument("--res", type=int, default=256)
    p.add_argument("--set", nargs="*", default=[])


def case_config(args):
    """The configuration of the chosen cases (``--quick``: the quick preset, at most 24 frames and 160 px; ``--set``
    on top, every key's range checked), rendering at ``--res``; ``args.frames`` and ``args.res`` capped in place."""
    from ..config import Config, preset, with_settings

    cfg = with_settings(preset("quick") if args.quick else Config(), args.set)
    if args.quick:
        args.frames, args.res = min(args.frames, 24), min(args.res, 160)
    cfg.render.resolution = args.res
    return cfg


def case_assets(args) -> list:
    """The glTF assets in ``--assets`` (those named by ``--only``), sorted."""
    return [a for a in sorted(Path(args.assets).glob("*.gl[bt]*")) if not args.only or a.stem in args.only]


def case_setup(args) -> tuple:
    """(config, device, assets) of a diagnosis run over harness cases: :func:`case_config`, torch set up by it
    (pipeline.setup_torch), :func:`case_assets`; the harness options the diagnoses fix (no loop, skinning truth, no
    debug output, frames at the fit's size) set on ``args``."""
    from ..pipeline import setup_torch

    args.loop, args.truth, args.debug, args.frame_res = False, "lbs", False, None
    cfg = case_config(args)
    return cfg, setup_torch(cfg), case_assets(args)
