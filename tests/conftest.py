"""Test-suite setup: temp Blender user dirs, CPU determinism, slow marker, clean exit.

bpy 4.5 hangs (and 4.2 segfaults) at interpreter exit once torch is imported and a glTF
export ran; we leave with os._exit after pytest has printed its summary, keeping its
exit status, and after joining every worker thread.
"""
import os
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT.parent / "shared" / "assets"
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="animamimic-blender-"))
os.environ.setdefault("ANIMAMIMIC_WARP_CACHE", str(Path(tempfile.gettempdir()) / "animamimic-warp-cache"))
os.environ.setdefault("ANIMAMIMIC_TET_CACHE", str(Path(tempfile.gettempdir()) / "animamimic-tet-cache"))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

_exit_code = 0


def pytest_configure(config):
    try:
        import torch

        torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    except ImportError:
        pass


def pytest_collection_modifyitems(config, items):
    if os.environ.get("ANIMAMIMIC_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow: set ANIMAMIMIC_SLOW=1 to run")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def assets_dir():
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


def pytest_sessionfinish(session, exitstatus):
    global _exit_code
    _exit_code = int(exitstatus)


def pytest_unconfigure(config):
    try:
        from animamimic_addon import job

        job.stop_all(timeout=30)
    except Exception:
        pass
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_exit_code)
