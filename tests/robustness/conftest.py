"""Shared helpers of the robustness suite: tiny demo inputs, one-line error checks, batch runners."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "demo"
DEMO_GLB = (DEMO / "horse.glb").read_bytes()
sys.path.insert(0, str(ROOT / "tests" / "io"))
from io_builder import join_glb, split_glb  # noqa: E402,F401 (GLB chunks for the glTF cases)

# a tiny but complete run: 64 px, few tracks and iterations, one torch thread
TINY_TOML = (ROOT / "tests" / "tiny.toml").read_text()

sys.modules.setdefault("robustness_kit", sys.modules[__name__])


@pytest.fixture()
def frames4(tmp_path) -> Path:
    """Four of the demo's frames in a folder of their own."""
    d = tmp_path / "frames4"
    d.mkdir()
    for p in sorted((DEMO / "frames").glob("*.png"))[:4]:
        shutil.copy(p, d / p.name)
    return d


def one_line(msg: str) -> str:
    """The message, asserted to be a single non-empty line without a traceback."""
    msg = str(msg).strip()
    assert msg and "\n" not in msg, f"not one line: {msg!r}"
    assert "Traceback" not in msg
    return msg


def tiny_config(**over):
    """The engine Config of TINY_TOML, with dotted overrides like stage1__iterations=3."""
    import tomllib

    from animamimic_addon import config as cfgmod

    data = tomllib.loads(TINY_TOML)
    for k, v in over.items():
        d = data
        parts = k.split("__")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = v
    return cfgmod.from_dict(data)


def demo_inputs(n_frames: int = 4):
    """(mesh, frames, camera) of the bundled demo, cut to the first n_frames."""
    from animamimic_addon.io import frames as frames_io
    from animamimic_addon.io import meshfile
    from animamimic_addon.records import Camera, Frames

    mesh = meshfile.load_mesh(str(DEMO / "horse.glb"))
    fr = frames_io.load_frames(str(DEMO / "frames"))
    fr = Frames(fr.images[:n_frames].copy(), fr.fps, list(fr.paths[:n_frames]))
    cam = Camera.from_dict(json.loads((DEMO / "camera.json").read_text()))
    return mesh, fr, cam


@pytest.fixture(scope="session")
def demo():
    return demo_inputs(4)


@pytest.fixture(scope="session")
def reference(demo):
    """The demo inputs perceived at the tiny config's working size."""
    from animamimic_addon import pipeline
    from animamimic_addon.perceive import reference as reference_mod

    mesh, fr, cam = demo
    cfg = tiny_config()
    fr2, cam2 = pipeline.working_frames(fr, cam, cfg.render.resolution)
    return reference_mod.process(fr2, mesh, cam2, cfg.perceive, None, None)


@pytest.fixture(scope="session")
def demo_rig(demo):
    from animamimic_addon.rig import make_rig

    mesh = demo[0]
    return make_rig(mesh, tiny_config().rig)


def batch_cmd(*args) -> list:
    return [sys.executable, str(ROOT / "batch.py"), *map(str, args)]


def run_batch(*args, timeout=300, env=None) -> subprocess.CompletedProcess:
    """batch.py in a fresh process (its own bpy), capturing text output."""
    e = dict(os.environ, **(env or {}))
    return subprocess.run(batch_cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=str(ROOT), env=e)


def have_bpy() -> bool:
    try:
        import bpy  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.fixture()
def tiny_toml(tmp_path) -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(TINY_TOML)
    return p


def write_png(path, img):
    import cv2

    a = (np.clip(img, 0, 1) * 255).astype(np.uint8)
    assert cv2.imwrite(str(path), cv2.cvtColor(a, cv2.COLOR_RGB2BGR))
