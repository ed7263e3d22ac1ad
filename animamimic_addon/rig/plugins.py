"""Rigger plug-ins (the contract and registry: animamimic_addon/plugins.py): the built-in heuristic rigger and a
UniRig adapter.

A rigger has two separate steps so they can be mixed (e.g. UniRig skeleton + bone-heat skin):
``skeleton(mesh, cfg) -> Rig`` with joints/parents/rest/tails and *empty* weights
(``meta['skinned'] is False``; such a rig does not pass ``validate(n_vertices)``), and
``skin(mesh, rig, cfg) -> Rig`` which adds the weights; ``rig(mesh, cfg, ctx)`` does both.  ``available()`` only
looks at local files and imports; it never downloads anything.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError, MissingWeights
from ..records import Mesh, Rig
from .config import RigConfig


@runtime_checkable
class Rigger(Protocol):
    name: str

    def available(self) -> tuple[bool, str]: ...

    def skeleton(self, mesh: Mesh, cfg: RigConfig) -> Rig: ...

    def skin(self, mesh: Mesh, rig: Rig, cfg: RigConfig) -> Rig: ...

    def rig(self, mesh: Mesh, cfg: RigConfig, ctx=None) -> Rig: ...


class HeuristicRigger:
    """Winding-number voxels + TEASAR + joint rules + bone heat (no weights, always available)."""

    name = "heuristic"

    def __init__(self, cfg: RigConfig | None = None):
        self.cfg = cfg or RigConfig()

    @classmethod
    def from_config(cls, cfg: RigConfig, device: str = "cpu") -> "HeuristicRigger":
        return cls(cfg)

    def rig(self, mesh: Mesh, cfg: RigConfig | None = None, ctx=None) -> Rig:
        from .heuristic import heuristic_rig

        return heuristic_rig(mesh, cfg or self.cfg, ctx)

    def available(self) -> tuple[bool, str]:
        return True, "built in"

    def skeleton(self, mesh: Mesh, cfg: RigConfig | None = None) -> Rig:
        from .heuristic import heuristic_skeleton

        return heuristic_skeleton(mesh, cfg or self.cfg)

    def skin(self, mesh: Mesh, rig: Rig, cfg: RigConfig | None = None) -> Rig:
        from .heuristic import heat_skin

        out = heat_skin(mesh, rig, cfg or self.cfg)
        out.validate(mesh.n_vertices)
        return out


# UniRig checkout layout (github.com/VAST-AI-Research/UniRig, README "Usage"): the launch scripts
# and the checkpoints its inference task configs point at (``resume_from_checkpoint``).
UNIRIG_SCRIPTS = ("launch/inference/generate_skeleton.sh", "launch/inference/generate_skin.sh", "run.py")
UNIRIG_CHECKPOINTS = ("experiments/skeleton/articulation-xl_quantization_256/model.ckpt",
                      "experiments/skin/articulation-xl/model.ckpt")
UNIRIG_PACKAGES = ("torch", "lightning", "transformers", "flash_attn", "spconv", "torch_scatter", "torch_cluster",
                   "bpy", "open3d")


class UniRigRigger:
    """Runs a local UniRig checkout (skeleton and/or skin) as a subprocess; never downloads.

    ``cfg.path`` is the checkout folder with the two checkpoints under ``experiments/`` (copy them
    there from the UniRig model page yourself); ``cfg.unirig_python`` the Python of UniRig's own
    environment (default: this interpreter).  Untested here (no checkpoint, no CUDA): only the
    ``available()`` report and the MissingWeights path are covered by tests.
    """

    name = "unirig"

    def __init__(self, cfg: RigConfig | None = None):
        self.cfg = cfg or RigConfig(source="unirig")

    @classmethod
    def from_config(cls, cfg: RigConfig, device: str = "cpu") -> "UniRigRigger":
        return cls(cfg)

    def rig(self, mesh: Mesh, cfg: RigConfig | None = None, ctx=None) -> Rig:
        """A UniRig .npz in ``rig.path`` is imported; otherwise the checkout runs (skeleton, then skin)."""
        from .importers import rig_from_unirig

        cfg = cfg or self.cfg
        if cfg.path and Path(cfg.path).suffix.lower() == ".npz":
            p = Path(cfg.path).expanduser()
            if not p.exists():
                raise InputError(str(p), "rig file does not exist")
            return rig_from_unirig(p, mesh, cfg)
        if ctx is not None:
            ctx.progress("rig", 0, 2, message="UniRig skeleton")
        return self.skin(mesh, self.skeleton(mesh, cfg), cfg)

    def _root(self) -> Path | None:
        return Path(self.cfg.path).expanduser() if self.cfg.path else None

    def missing(self, probe: bool = False) -> list:
        """Everything UniRig needs that is not here, as plain phrases.

        Only files are looked at unless ``probe``: then, and only once the checkout with its
        scripts and checkpoints is verified, the configured ``rig.unirig_python`` is run to list
        its packages (a program named by config runs only when UniRig itself was asked for).
        """
        root = self._root()
        if root is None:
            return ["rig.path: the folder of a local UniRig checkout (git clone of VAST-AI-Research/UniRig)"]
        if not root.is_dir():
            return [f"UniRig checkout folder {root}"]
        out = [f"{root / s}" for s in UNIRIG_SCRIPTS if not (root / s).is_file()]
        out += [f"checkpoint file {root / c}" for c in UNIRIG_CHECKPOINTS if not (root / c).is_file()]
        py = self.cfg.unirig_python
        if py:
            if not Path(py).is_file():
                out.append(f"UniRig Python interpreter {py}")
            elif probe and not out:
                out += self._probe(py)
        else:
            out += [f"Python package {p}" for p in UNIRIG_PACKAGES if importlib.util.find_spec(p) is None]
            if importlib.util.find_spec("torch") is not None:
                import torch

                if not torch.cuda.is_available():
                    out.append("CUDA (torch.cuda.is_available() is False; UniRig needs a GPU)")
        return out

    @staticmethod
    def _probe(py: str) -> list:
        probe = ("import importlib.util as u, sys\n"
                 f"m=[p for p in {UNIRIG_PACKAGES!r} if u.find_spec(p) is None]\n"
                 "import torch\n"
                 "m += [] if torch.cuda.is_available() else ['CUDA (torch.cuda.is_available() is False)']\n"
                 "print(';'.join(m))")
        out = []
        try:
            r = subprocess.run([py, "-c", probe], capture_output=True, text=True, timeout=120)
            got = r.stdout.strip()
            out += [f"Python package {p}" if not p.startswith("CUDA") else p for p in got.split(";") if got]
            if r.returncode:
                out.append(f"a working torch in {py} ({r.stderr.strip().splitlines()[-1:]})")
        except (OSError, subprocess.TimeoutExpired) as e:
            out.append(f"a runnable UniRig Python ({e})")
        return out

    def available(self) -> tuple[bool, str]:
        m = self.missing()
        return (not m, "ready" if not m else "missing: " + "; ".join(m))

    def _require(self):
        m = self.missing(probe=True)
        if m:
            raise MissingWeights("UniRig rigger", "needs " + "; ".join(m) + " (nothing is downloaded)")

    def _run(self, script: str, args: list, timeout: float) -> None:
        root = self._root()
        env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
        if self.cfg.unirig_python:
            env["PATH"] = str(Path(self.cfg.unirig_python).parent) + os.pathsep + env.get("PATH", "")
        try:
            r = subprocess.run(["bash", script] + args, cwd=root, env=env, capture_output=True, text=True,
                               timeout=timeout)
        except subprocess.TimeoutExpired:
            raise InputError("UniRig rigger", f"{script} passed the time budget of {timeout:.0f} s") from None
        if r.returncode:
            tail = (r.stderr or r.stdout).strip().splitlines()[-3:]
            raise InputError("UniRig rigger", f"{script} failed: {' | '.join(tail)[:300]}")

    @staticmethod
    def _write_input(mesh: Mesh, folder: Path) -> Path:
        import trimesh

        V = mesh.vertices.astype(np.float64) @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]).T  # Z-up -> Y-up
        p = folder / "input.glb"
        trimesh.Trimesh(V, mesh.faces, process=False).export(p)
        return p

    def _find(self, folder: Path, name: str, since: float) -> Path:
        """The newest ``name`` written since ``since`` under the work folder or the checkout
        (UniRig's README documents only --input/--output, not where its npz files go)."""
        hits = [p for base in (folder, self._root()) for p in base.rglob(name) if p.stat().st_mtime >= since - 1]
        if not hits:
            raise InputError("UniRig rigger", f"no {name} was written under {folder} or {self._root()}")
        return max(hits, key=lambda p: p.stat().st_mtime)

    def _skeleton_fbx(self, mesh: Mesh, td: Path, budget: float) -> float:
        """Run UniRig's skeleton stage on the mesh; returns the start time."""
        t0 = time.time()
        inp = self._write_input(mesh, td)
        self._run(UNIRIG_SCRIPTS[0], ["--input", str(inp), "--output", str(td / "skeleton.fbx")], budget)
        return t0

    def skeleton(self, mesh: Mesh, cfg: RigConfig | None = None) -> Rig:
        from .importers import rig_from_unirig

        cfg = cfg or self.cfg
        self._require()
        with tempfile.TemporaryDirectory(prefix="animamimic-unirig-") as td:
            td = Path(td)
            t0 = self._skeleton_fbx(mesh, td, cfg.time_budget_s)
            rig = rig_from_unirig(self._find(td, "predict_skeleton.npz", t0), mesh, cfg)
        rig.meta["source"] = "unirig"
        return rig

    def skin(self, mesh: Mesh, rig: Rig, cfg: RigConfig | None = None) -> Rig:
        """UniRig's skin network needs its own skeleton FBX; for any other skeleton use bone heat."""
        from .heuristic import heat_skin

        cfg = cfg or self.cfg
        if rig.meta.get("source") != "unirig":
            out = heat_skin(mesh, rig, cfg)
            out.validate(mesh.n_vertices)
            return out
        self._require()
        from .importers import rig_from_unirig

        with tempfile.TemporaryDirectory(prefix="animamimic-unirig-") as td:
            td = Path(td)
            t0 = self._skeleton_fbx(mesh, td, cfg.time_budget_s)
            self._run(UNIRIG_SCRIPTS[1], ["--input", str(td / "skeleton.fbx"), "--output", str(td / "skin.fbx")],
                      cfg.time_budget_s)
            out = rig_from_unirig(self._find(td, "predict_skin.npz", t0), mesh, cfg)
        out.meta["source"] = "unirig"
        return out
