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
    # only the pure-numpy math tests can run
    collect_ignore = [p.name for p in Path(__file__).parent.glob("test_*.py") if p.name != "test_bridge_math.py"]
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
    import numpy as np
    import torch
    from animamimic.animamimic_addon import kinematics, records
    from animamimic.animamimic_addon.io import blender_math as bm

# test modules import the helpers below from this stable name (pytest runs with --import-mode=importlib)
sys.modules.setdefault("animamimic_blender_testkit", sys.modules[__name__])


def ops_support():
    """test_ops_support.py as one module shared by the operator and panel tests (its scene helpers and state)."""
    name = "animamimic_tests_ops_support"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("test_ops_support.py"))
        m = importlib.util.module_from_spec(spec)
        sys.modules[name] = m
        spec.loader.exec_module(m)
    return sys.modules[name]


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


def gltf_errors(exe, path) -> list:
    """Errors (severity 0) the Khronos validator reports for a glTF/GLB file, as 'CODE message pointer'."""
    import csv
    import io
    import subprocess

    r = subprocess.run([str(exe), "validate", str(path), "--format", "csv"], capture_output=True, text=True,
                       timeout=120)
    rows = [row for row in csv.reader(io.StringIO(r.stdout)) if len(row) == 4 and row[0] != "code"]
    errors = [f"{c} {m} {p}" for c, m, s, p in rows if s.strip() == "0"]
    if "Validation detected errors" in (r.stdout + r.stderr) and not errors:
        errors.append("validator reported errors that could not be parsed: " + (r.stdout + r.stderr)[-300:])
    return errors


# ----------------------------------------------------------------------------- shared scene helpers

def lbs(rig, motion, rest_vertices, idx=None):
    """Engine posed vertices (float64) for the frames idx of motion."""
    R, t = motion.rotations, motion.translations
    if idx is not None:
        R, t = R[idx], t[idx]
    return kinematics.pose_vertices(rig, torch.as_tensor(R, dtype=torch.float64),
                                    torch.as_tensor(t, dtype=torch.float64),
                                    torch.as_tensor(rest_vertices, dtype=torch.float64)).numpy()


def cylinder(scene, rings=12, seg=10, height=3.0, radius=0.3):
    z = np.linspace(0, height, rings)
    a = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    v = np.stack(np.broadcast_arrays(radius * np.cos(a)[None], radius * np.sin(a)[None], z[:, None]), -1).reshape(-1, 3)
    f = []
    for r in range(rings - 1):
        for s in range(seg):
            i0, i1 = r * seg + s, r * seg + (s + 1) % seg
            f += [(i0, i1, i1 + seg), (i0, i1 + seg, i0 + seg)]
    me = bpy.data.meshes.new("cyl")
    me.vertices.add(len(v))
    me.vertices.foreach_set("co", v.astype(np.float32).ravel())
    F = len(f)
    me.loops.add(3 * F)
    me.loops.foreach_set("vertex_index", np.array(f, np.int32).ravel())
    me.polygons.add(F)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * F, 3, dtype=np.int32))
    me.polygons.foreach_set("loop_total", np.full(F, 3, np.int32))
    me.update(calc_edges=True)
    obj = bpy.data.objects.new("cyl", me)
    scene.collection.objects.link(obj)
    obj.location = (0.5, -1.0, 0.2)
    obj.rotation_euler = (0.4, 0.1, -0.7)
    bpy.context.view_layer.update()
    return obj


def random_rotation(rng, n):
    from animamimic_addon.kinematics import quaternion_to_matrix

    return quaternion_to_matrix(rng.normal(size=(n, 4)))


def cylinder_rig(obj, rng, odd_frames=True):
    """A 3-joint chain along the cylinder's axis (world space), rest frames in arbitrary orientations."""
    M = np.array(obj.matrix_world)
    axis_pts = bm.transform_points(M, np.array([[0, 0, 0], [0, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0]]))
    rest = np.tile(np.eye(4), (3, 1, 1))
    rest[:, :3, :3] = random_rotation(rng, 3) if odd_frames else M[:3, :3]
    rest[:, :3, 3] = axis_pts[:3]
    h = np.array([v.co.z for v in obj.data.vertices])
    w = np.stack([np.clip(1.0 - np.abs(h - c), 0, None) for c in (0.0, 1.5, 3.0)], 1) + 1e-3
    k = np.argsort(-w, 1)[:, :2]
    ww = np.take_along_axis(w, k, 1)
    ww /= ww.sum(1, keepdims=True)
    return records.Rig(["root", "mid", "tip"], [-1, 0, 1], rest, k, ww, tails=axis_pts[1:])


def random_motion(rng, T, J, fps=24.0, names=None, amount=0.6):
    aa = rng.normal(size=(T, J, 3)) * amount
    R = kinematics.axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    t = rng.normal(size=(T, J, 3)) * 0.1
    return records.Motion(fps, R, t, names=names)
