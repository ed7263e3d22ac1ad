"""batch.py's promise: exit 0 / 2 (bad input or environment, one line) / 1 (internal error) / 3 (cancelled),
nothing partial: OUT is not even created by a run that fails, stale temp folders of killed runs are removed
by the next run, a user's own files in OUT are never deleted, two runs into one OUT refuse to overlap."""
from __future__ import annotations

import errno
import fcntl
import importlib
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from robustness_kit import ROOT, batch_cmd, have_bpy, one_line

from animamimic_addon.errors import InputError

pytestmark = pytest.mark.skipif(not have_bpy(), reason="batch.py needs the bpy module")


def _inproc(capfd, *argv):
    import batch

    rc = batch.main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess(argv, rc, out, err)


def _exit2(r, needle=""):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = one_line(r.stderr)
    assert err.startswith("error: ") and needle in err, err
    return err


def SAFE(tiny_toml):
    """--demo with tiny settings: a case that should fail early cannot fall through into a long run."""
    return ["--demo", "--config", tiny_toml, "--iterations", 1, "--stage2", "off", "--no-export"]


def _leftovers(parent: Path, name: str) -> list:
    """Everything of ours beside OUT except the documented resume cache."""
    return sorted(p.name for p in parent.glob(f".{name}.*") if not p.name.endswith(".cache"))


# ------------------------------------------------------------------------------------------------ folders

def test_out_is_a_file_exit_2(tmp_path, frames4, capfd, tiny_toml):
    f = tmp_path / "out"
    f.write_text("mine")
    _exit2(_inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", f), "not a folder")
    assert f.read_text() == "mine" and not _leftovers(tmp_path, "out")


def test_stale_partials_of_killed_runs_are_removed(tmp_path, frames4, capfd, tiny_toml):
    for pid in (4242, os.getpid() + 100000):
        d = tmp_path / f".out.partial-{pid}"
        d.mkdir()
        (d / "result.blend").write_bytes(b"half")
    _exit2(_inproc(capfd, *SAFE(tiny_toml), "--frames", tmp_path / "nowhere", "--out", tmp_path / "out"), "nowhere")
    assert not _leftovers(tmp_path, "out") and not (tmp_path / "out").exists()


def test_users_own_preview_folder_is_never_deleted(tmp_path, frames4, capfd, tiny_toml):
    out = tmp_path / "out"
    (out / "preview").mkdir(parents=True)
    (out / "preview" / "my_sketch.png").write_bytes(b"precious")
    (out / "result.blend").write_bytes(b"my own blend")
    err = _exit2(_inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", out), "did not write")
    assert "preview/" in err and "result.blend" in err
    assert (out / "preview" / "my_sketch.png").read_bytes() == b"precious"
    assert (out / "result.blend").read_bytes() == b"my own blend"


def test_finish_replaces_only_what_an_earlier_run_wrote(tmp_path):
    from animamimic_addon import outdir

    out = tmp_path / "out"
    for k in range(2):
        with outdir.OutDir(out) as od:
            (od.tmp / "preview").mkdir()
            for i in range(3 - k):
                (od.tmp / "preview" / f"preview_{i:04d}.png").write_bytes(b"x")
            (od.tmp / "report.json").write_text("{}")
            od.finish()
    assert sorted(p.name for p in (out / "preview").iterdir()) == ["preview_0000.png", "preview_0001.png"]
    (out / "preview" / "mine.txt").write_text("user")
    with pytest.raises(InputError, match="did not write"):
        with outdir.OutDir(out):
            pass
    assert (out / "preview" / "mine.txt").exists() and not _leftovers(tmp_path, "out")


def test_second_run_into_a_locked_out_refuses(tmp_path, frames4, capfd, tiny_toml):
    from animamimic_addon import outdir

    out = tmp_path / "out"
    with outdir.OutDir(out):  # another run holds OUT
        _exit2(_inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", out), "another AnimaMimic run")
        fd = os.open(tmp_path / ".out.lock", os.O_RDWR)
        with pytest.raises(BlockingIOError):  # ...and its lock survived the refused run
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(fd)
    assert not _leftovers(tmp_path, "out")


def test_unwritable_disk_leaves_no_write_test_file(tmp_path, frames4, capfd, monkeypatch, tiny_toml):
    real_open = os.open

    def full(path, *a, **k):
        if str(path).endswith(".out.lock"):
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(os, "open", full)
    r = _inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", tmp_path / "deep" / "out")
    _exit2(r, "No space left")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames4", "tiny.toml"]  # not even the parents it made


def _writeback(batch):
    """The module batch.py writes its results with (the preview is its last write before the move into OUT)."""
    batch.load_extension_package()
    return importlib.import_module("animamimic.ops.writeback")


def test_full_disk_while_writing_is_exit_2(tmp_path, frames4, capfd, monkeypatch, tiny_toml):
    """Blender reports a full disk as some other error (ENOENT on its temp file): judged by the free space."""
    import batch

    def misleading(*a, **k):
        raise RuntimeError("Error: Cannot open file for writing: No such file or directory")

    monkeypatch.setattr(_writeback(batch), "write_preview", misleading)
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1 << 20))
    monkeypatch.setattr(importlib.import_module("animamimic.animamimic_addon.estimate"), "check", lambda *a, **k: None)
    r = _inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", tmp_path / "out")
    _exit2(r, "disk is full")
    assert not (tmp_path / "out").exists() and not _leftovers(tmp_path, "out")


def test_no_space_error_is_exit_2(tmp_path, frames4, capfd, monkeypatch, tiny_toml):
    import batch

    def enospc(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_writeback(batch), "write_preview", enospc)
    r = _inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", tmp_path / "out")
    _exit2(r, "No space left on device")
    assert not (tmp_path / "out").exists() and not _leftovers(tmp_path, "out")


# ------------------------------------------------------------------------------------------------ signals

@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_cancels_exit_3_nothing_partial(tmp_path, frames4, tiny_toml, sig):
    out = tmp_path / "out"
    args = ["--demo", "--frames", frames4, "--config", tiny_toml, "--iterations", 100000, "--stage2", "off",
            "--no-export", "--out", out]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen(batch_cmd(*args), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=str(ROOT),
                         env=env)
    t0 = time.time()
    try:
        for line in p.stdout:
            if line.startswith("[animamimic] stage1"):
                break
            assert time.time() - t0 < 240, "no stage1 progress line"
        p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 3, (p.returncode, err[-2000:])
    assert one_line(err) == "cancelled"
    assert not out.exists() and not _leftovers(tmp_path, "out")


# ------------------------------------------------------------------------------------------------ caps

def test_preflight_estimate_is_printed(tmp_path, frames4, capfd, tiny_toml):
    r = _inproc(capfd, "--demo", "--frames", frames4, "--config", tiny_toml, "--iterations", 1, "--stage2", "off",
                "--no-export", "--out", tmp_path / "out")
    assert r.returncode == 0, r.stderr[-2000:]
    line = [x for x in r.stdout.splitlines() if "estimate:" in x]
    assert line and "4 frames at 64 px" in line[0] and "GiB memory" in line[0], r.stdout[-2000:]
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["status"] == "ok"


def test_memory_estimate_over_the_machine_refused(tmp_path, frames4, capfd, monkeypatch, tiny_toml):
    import batch

    est = batch.load_extension_package().animamimic_addon.estimate
    monkeypatch.setattr(est, "available_memory", lambda: 1 << 20)
    _exit2(_inproc(capfd, *SAFE(tiny_toml), "--frames", frames4, "--out", tmp_path / "out"), "GiB of memory")
    assert not (tmp_path / "out").exists()
