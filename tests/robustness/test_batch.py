"""batch.py on bad input (exit code 2, one stderr line naming the input, no traceback), atomic
outputs (a run failing mid-way leaves nothing partial in OUT) and resume after SIGKILL."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from robustness_kit import DEMO, ROOT, batch_cmd, have_bpy, one_line, run_batch

pytestmark = pytest.mark.skipif(not have_bpy(), reason="batch.py needs the bpy module")


def _glb_bytes():
    return (DEMO / "horse.glb").read_bytes()


def check_exit2(r: subprocess.CompletedProcess, names: str, pattern: str = "") -> str:
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    err = r.stderr.strip()
    one_line(err)
    assert err.startswith("error: "), err
    assert names in err, err
    assert pattern.lower() in err.lower(), err
    return err


# ------------------------------------------------------------------ in-process cases (fast)

def _inproc(capfd, *argv):
    import batch

    rc = batch.main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(argv, rc, out, err)


def _bad_cases(tmp: Path, frames: Path):
    """(name, extra argv, text the message must contain) for each bad input."""
    cut = tmp / "cut.glb"
    cut.write_bytes(_glb_bytes()[:5000])
    magic = tmp / "magic.glb"
    magic.write_bytes(b"XXXX" + _glb_bytes()[4:])
    outside = tmp / "sub" / "outside.gltf"
    outside.parent.mkdir()
    glb = _glb_bytes()
    n = int.from_bytes(glb[12:16], "little")
    j = json.loads(glb[20:20 + n])
    (tmp / "x.bin").write_bytes(glb[28 + n:])
    j["buffers"][0]["uri"] = "../x.bin"
    outside.write_text(json.dumps(j))
    texts = {"nofaces.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
             "nan.obj": "v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n",
             "m.stl3": "solid\n", "typo.toml": "[render]\nresolutoin = 64\n", "bad.toml": "[render\n",
             "camera.json": '{"K": 1}'}
    for name, text in texts.items():
        (tmp / name).write_text(text)
    nofaces, nan, odd, typo, badtoml, badcam = (tmp / name for name in texts)
    empty = tmp / "empty_frames"
    empty.mkdir()
    mixed = tmp / "mixed"
    shutil.copytree(frames, mixed)
    import cv2

    cv2.imwrite(str(mixed / "frame_9999.png"), np.zeros((10, 12, 3), np.uint8))
    broken = tmp / "broken"
    shutil.copytree(frames, broken)
    (broken / "frame_0001.png").write_bytes(b"not a png")
    horse = DEMO / "horse.glb"
    return [
        ("missing mesh", ["--mesh", tmp / "none.glb", "--frames", frames], str(tmp / "none.glb")),
        ("truncated glb", ["--mesh", cut, "--frames", frames], str(cut)),
        ("wrong magic", ["--mesh", magic, "--frames", frames], str(magic)),
        ("uri outside", ["--mesh", outside, "--frames", frames], str(outside)),
        ("0 faces", ["--mesh", nofaces, "--frames", frames], str(nofaces)),
        ("nan vertex", ["--mesh", nan, "--frames", frames], str(nan)),
        ("unknown format", ["--mesh", odd, "--frames", frames], str(odd)),
        ("config typo", ["--mesh", horse, "--frames", frames, "--config", typo], "did you mean 'resolution'"),
        ("bad toml", ["--mesh", horse, "--frames", frames, "--config", badtoml], str(badtoml)),
        ("bad camera", ["--mesh", horse, "--frames", frames, "--camera", badcam], str(badcam)),
        ("frames missing", ["--mesh", horse, "--frames", tmp / "nowhere"], str(tmp / "nowhere")),
        ("frames empty", ["--mesh", horse, "--frames", empty], str(empty)),
        ("frames mixed sizes", ["--mesh", horse, "--frames", mixed], "frame_9999.png"),
        ("frames unreadable", ["--mesh", horse, "--frames", broken], "frame_0001.png"),
        ("bad device", ["--mesh", horse, "--frames", frames, "--device", "tpu"], "tpu"),
        ("bad rig source", ["--mesh", horse, "--frames", frames, "--rig", "magic"], "magic"),
        ("object absent in scene", ["--object", "NoSuchObject", "--frames", frames], "NoSuchObject"),
    ]


def test_batch_bad_inputs_exit_2(tmp_path, frames4, capfd):
    failures = []
    for name, argv, needle in _bad_cases(tmp_path, frames4):
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        r = _inproc(capfd, *argv, "--out", out)
        try:
            check_exit2(r, needle)
            assert not out.exists(), sorted(p.name for p in out.iterdir())  # OUT not even created
            assert not list(tmp_path.glob(f".{out.name}.partial-*")), "temp folder left behind"
            assert not list(tmp_path.glob(f".{out.name}.lock")), "lock file left behind"
        except AssertionError as e:
            failures.append(f"{name}: {e}")
    assert not failures, "\n".join(failures)


# ------------------------------------------------------------------ real processes

def test_batch_subprocess_missing_mesh_and_typo(tmp_path, frames4):
    r = run_batch("--mesh", tmp_path / "none.glb", "--frames", frames4, "--out", tmp_path / "o1")
    check_exit2(r, str(tmp_path / "none.glb"), "not found")
    assert "Traceback" not in r.stdout + r.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text("[stage1]\niteratons = 3\n")
    r = run_batch("--demo", "--frames", frames4, "--config", typo, "--out", tmp_path / "o2")
    check_exit2(r, "stage1.iteratons", "did you mean 'iterations'")
    assert "Traceback" not in r.stdout + r.stderr


def test_batch_unwritable_output(tmp_path, frames4):
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder should be")
    out = blocker / "out"
    r = run_batch("--demo", "--frames", frames4, "--out", out)
    check_exit2(r, str(out), "not writable")
    if os.geteuid() != 0:  # root ignores permission bits
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            r = run_batch("--demo", "--frames", frames4, "--out", ro / "out")
            check_exit2(r, str(ro / "out"), "not writable")
        finally:
            ro.chmod(0o700)


# ------------------------------------------------------------------ atomic outputs

def test_failure_mid_way_leaves_nothing_partial(tmp_path, frames4, capfd, monkeypatch, tiny_toml):
    """Stages and the .blend done, then the exporter fails: OUT keeps only what was there (the resume
    cache lives beside it), the temp sibling is gone, rc 1 with a one-line message."""
    import batch

    out = tmp_path / "out"
    out.mkdir()
    (out / "old_result.txt").write_text("from an earlier run")

    def broken_export(objs, glb, fbx):
        Path(glb).write_bytes(b"half a file")
        raise RuntimeError("disk full (simulated)")

    batch.load_extension_package()
    from animamimic.ops import export_ops

    monkeypatch.setattr(export_ops, "export_objects", broken_export)
    r = _inproc(capfd, "--demo", "--frames", frames4, "--config", tiny_toml, "--iterations", 3, "--out", out)
    assert r.returncode == 1, r.stderr[-2000:]
    one_line(r.stderr.strip().splitlines()[-1])
    assert "disk full" in r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["old_result.txt"]
    assert (out / "old_result.txt").read_text() == "from an earlier run"
    assert not list(tmp_path.glob(".out.partial-*")) and not (tmp_path / ".out.lock").exists()
    assert list((tmp_path / ".out.cache" / "checkpoints").glob("rig-*.npz"))  # the next run resumes


# ------------------------------------------------------------------ resume after SIGKILL

def _motion_of(out: Path):
    from animamimic_addon import checkpoint

    (ck,) = sorted((out.parent / f".{out.name}.cache" / "checkpoints").glob("stage1-*.npz"))
    m, _ = checkpoint.load_motion(ck)
    return ck.name, m


def test_kill_and_resume_matches_uninterrupted(tmp_path, frames4, tiny_toml):
    args = ["--demo", "--frames", frames4, "--config", tiny_toml, "--iterations", 8, "--stage2", "off",
            "--no-export"]
    ref = tmp_path / "ref"
    r = run_batch(*args, "--out", ref)
    assert r.returncode == 0, r.stderr[-2000:]

    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen(batch_cmd(*args, "--out", out), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True, cwd=str(ROOT), env=env)
    seen, t0 = [], time.time()
    try:
        for line in p.stdout:
            seen.append(line)
            if line.startswith("[animamimic] stage1"):  # the rig checkpoint is on disk, stage 1 running
                break
            assert time.time() - t0 < 240, "no stage1 progress line"
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait(30)
    assert p.returncode == -signal.SIGKILL, "".join(seen)[-2000:]
    assert list((tmp_path / ".out.cache" / "checkpoints").glob("rig-*.npz"))
    assert not out.exists()  # the killed run left no result (OUT not even created)
    stale = list(tmp_path.glob(".out.partial-*"))  # a killed process cannot clean its temp sibling...
    assert stale

    r2 = run_batch(*args, "--out", out)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert not [q for q in stale if q.exists()]  # ...the next run into OUT removes it (and the lock file)
    assert not (tmp_path / ".out.lock").exists()
    rep = json.loads((out / "report.json").read_text())
    assert {"rig", "perceive"} <= set(rep["reports"].get("resumed", [])), rep["reports"].get("resumed")
    ref_rep = json.loads((ref / "report.json").read_text())
    assert "resumed" not in ref_rep["reports"]
    name_a, ma = _motion_of(ref)
    name_b, mb = _motion_of(out)
    assert name_a == name_b  # same inputs + settings -> same stage-1 key
    np.testing.assert_array_equal(ma.rotations, mb.rotations)
    np.testing.assert_array_equal(ma.translations, mb.translations)
    assert ref_rep["reports"]["stage1"]["loss"] == rep["reports"]["stage1"]["loss"]


def test_successful_run_writes_every_output(tmp_path, frames4, capfd, tiny_toml):
    """The demo with tiny settings: .blend, validated .glb, .fbx, report.json and the preview."""
    out = tmp_path / "ok"
    r = _inproc(capfd, "--demo", "--frames", frames4, "--config", tiny_toml, "--iterations", 3, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    names = {p.name for p in out.iterdir()}
    assert {"result.blend", "result.glb", "result.fbx", "report.json", "preview"} <= names
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "ok" and rep["n_frames"] == 4 and rep["joints"] >= 2
    if shutil.which(str(ROOT / "node_modules" / ".bin" / "gltf-transform")):
        assert rep["exports"]["glb_valid"], rep["exports"]
    assert len(list((out / "preview").glob("preview_*.png"))) == 4
    from animamimic_addon.io import gltf

    asset = gltf.load_asset(str(out / "result.glb"))
    assert asset.rig is not None and asset.clips and asset.mesh.n_vertices > 0
