"""Security: no code path unpickles user files (pickle, torch.load without weights_only=True,
np.load(allow_pickle=True), eval/exec, unsafe yaml), and nothing touches the network: importing
every engine module and running the pipeline with inet sockets blocked open no socket."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
import textwrap
from pathlib import Path

from robustness_kit import DEMO, ROOT, TINY_TOML

SOURCES = sorted([*(ROOT / "animamimic_addon").rglob("*.py"), *(ROOT / "ops").rglob("*.py"),
                  *(ROOT / "panels").rglob("*.py"), ROOT / "batch.py", ROOT / "__init__.py"])


def _dotted(node) -> str:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
    return ".".join(reversed(parts))


def _kw(call: ast.Call, name: str):
    for k in call.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_true(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is True


def unsafe_calls(path: Path) -> list:
    """'file:line what' for each unsafe deserialisation / dynamic-code call in a source file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    restricted = set()  # classes that subclass pickle.Unpickler and override find_class
    for n in ast.walk(tree):
        if isinstance(n, ast.ClassDef) and any(_dotted(b) == "pickle.Unpickler" for b in n.bases):
            if not any(isinstance(f, ast.FunctionDef) and f.name == "find_class" for f in n.body):
                restricted.add(("unrestricted", n.name))
            else:
                restricted.add(n.name)
    out = [f"{path.name}: Unpickler subclass {c[1]} without find_class" for c in restricted if isinstance(c, tuple)]
    for n in ast.walk(tree):
        if not isinstance(n, ast.Call):
            continue
        f = _dotted(n.func)
        where = f"{path.relative_to(ROOT)}:{n.lineno}"
        if f in ("pickle.load", "pickle.loads", "cPickle.load", "dill.load", "dill.loads", "joblib.load",
                 "pickle.Unpickler", "marshal.loads", "shelve.open", "pandas.read_pickle", "pd.read_pickle"):
            out.append(f"{where} {f}")
        elif isinstance(n.func, ast.Name) and f in ("eval", "exec", "compile", "__import__"):
            out.append(f"{where} {f}")
        elif f == "torch.load" and not _is_true(_kw(n, "weights_only")):
            out.append(f"{where} torch.load without weights_only=True")
        elif f in ("np.load", "numpy.load") and _kw(n, "allow_pickle") is not None and \
                not (isinstance(_kw(n, "allow_pickle"), ast.Constant) and _kw(n, "allow_pickle").value is False):
            out.append(f"{where} {f} with allow_pickle")
        elif f == "yaml.load" and "Safe" not in ast.unparse(_kw(n, "Loader") or ast.Constant(None)):
            out.append(f"{where} yaml.load without SafeLoader")
    return out


def test_sources_found():
    assert len(SOURCES) > 40 and any(p.name == "gltf.py" for p in SOURCES)


def test_no_unsafe_deserialisation():
    bad = [b for p in SOURCES for b in unsafe_calls(p)]
    assert not bad, "\n".join(bad)


def test_checker_catches_unsafe_code(tmp_path):
    """The checker itself flags each pattern (so the test above can fail)."""
    src = tmp_path / "x.py"
    src.write_text(textwrap.dedent("""
        import pickle, torch, numpy as np
        a = pickle.load(open('f', 'rb'))
        b = torch.load('w.pt')
        c = torch.load('w.pt', weights_only=False)
        d = np.load('a.npz', allow_pickle=True)
        e = eval('1')
        class U(pickle.Unpickler):
            pass
        ok1 = torch.load('w.pt', weights_only=True)
        ok2 = np.load('a.npz', allow_pickle=False)
    """))
    ROOT_ = ROOT
    import robustness_kit  # noqa: F401

    globals()["ROOT"] = tmp_path
    try:
        found = unsafe_calls(src)
    finally:
        globals()["ROOT"] = ROOT_
    assert len(found) == 6, found


GUARD = r'''
import json, socket, sys
ATTEMPTS = []
_Base = socket.socket
class Blocked(_Base):
    def __init__(self, family=-1, type=-1, proto=-1, fileno=None):
        fam = socket.AF_INET if family == -1 else family
        if fileno is None and fam in (socket.AF_INET, socket.AF_INET6):
            ATTEMPTS.append(f"socket({fam})")
            raise OSError("network access blocked by the AnimaMimic robustness test")
        super().__init__(family, type, proto, fileno)
def _refuse(name):
    def f(*a, **k):
        ATTEMPTS.append(name)
        raise OSError(f"network access blocked ({name})")
    return f
socket.socket = Blocked
socket.create_connection = _refuse("create_connection")
socket.getaddrinfo = _refuse("getaddrinfo")
socket.gethostbyname = _refuse("gethostbyname")
'''

IMPORT_ALL = GUARD + r'''
import importlib, pkgutil
sys.path.insert(0, ROOT)
import animamimic_addon
names = ["animamimic_addon"] + [m.name for m in pkgutil.walk_packages(animamimic_addon.__path__, "animamimic_addon.")]
failed = {}
for n in names:
    try:
        importlib.import_module(n)
    except Exception as e:
        failed[n] = f"{type(e).__name__}: {e}"
print("RESULT " + json.dumps({"modules": names, "failed": failed, "attempts": ATTEMPTS}))
'''

RUN_PIPELINE = GUARD + r'''
sys.path.insert(0, ROOT)
import numpy as np, tomllib
from pathlib import Path
from animamimic_addon import config as cfgmod, pipeline
from animamimic_addon.io import frames as frames_io, meshfile
from animamimic_addon.records import Camera, Frames
cfg = cfgmod.from_dict(tomllib.loads(TOML))
cfg.stage2.enabled = STAGE2
cfg.stage2.levels, cfg.stage2.fit_iterations, cfg.stage2.edge_length_fac = 1, 1, 0.2
mesh = meshfile.load_mesh(DEMO + "/horse.glb")
fr = frames_io.load_frames(DEMO + "/frames")
fr = Frames(fr.images[:3], fr.fps, fr.paths[:3])
cam = Camera.from_dict(json.loads(Path(DEMO + "/camera.json").read_text()))
res = pipeline.run_pipeline(mesh, fr, cfg, camera=cam, cache_dir=CACHE, stage2_policy="always" if STAGE2 else "never")
print("RESULT " + json.dumps({"attempts": ATTEMPTS, "frames": res.motion.n_frames,
      "finite": bool(np.isfinite(res.motion.rotations).all()), "stage2": res.vertex_motion is not None}))
'''


def _run(code: str, timeout=600) -> dict:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=str(ROOT))
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert r.returncode == 0 and lines, (r.returncode, r.stdout[-1500:], r.stderr[-3000:])
    return json.loads(lines[-1][7:])


def test_guard_blocks_sockets():
    res = _run(GUARD + "\ntry:\n    socket.create_connection(('127.0.0.1', 9))\nexcept OSError:\n    pass\n"
               "try:\n    socket.socket()\nexcept OSError:\n    pass\nprint('RESULT ' + json.dumps(ATTEMPTS))\n")
    assert res == ["create_connection", f"socket({2})"] or len(res) == 2


def test_importing_every_engine_module_opens_no_socket():
    res = _run(f"ROOT = {str(ROOT)!r}\n" + IMPORT_ALL)
    assert len(res["modules"]) > 30
    assert not res["failed"], res["failed"]
    assert res["attempts"] == []


def _pipeline(tmp_path, stage2: bool):
    code = (f"ROOT = {str(ROOT)!r}\nDEMO = {str(DEMO)!r}\nTOML = {TINY_TOML!r}\nCACHE = {str(tmp_path)!r}\n"
            f"STAGE2 = {stage2!r}\n" + RUN_PIPELINE)
    return _run(code)


def test_pipeline_with_stage2_runs_with_network_blocked(tmp_path):
    """rig -> perceive -> stage 1 -> stage 2 (Warp) end to end, no socket opened."""
    res = _pipeline(tmp_path, stage2=True)
    assert res["attempts"] == [] and res["finite"] and res["stage2"] and res["frames"] == 3
