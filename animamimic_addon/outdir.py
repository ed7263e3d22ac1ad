"""The output folder's life cycle for headless runs: lock, temp sibling, atomic finish, cleanup, signals.

``OutDir(out)`` is used as a context manager around a whole run:

* refuses an ``--out`` that is a file, or whose folder cannot be written (one-line InputError, with
  ENOSPC / EROFS / EACCES named, never a leftover write-test file);
* takes an exclusive lock (``.<name>.lock`` beside OUT, ``flock``: released by the kernel even after
  SIGKILL), so two runs into one OUT refuse instead of overwriting each other;
* removes stale ``.<name>.partial-*`` temp folders that killed runs left (safe: the lock says no other
  run of this OUT is alive) and makes a fresh one for this run's files;
* the resume cache lives beside OUT (``.<name>.cache``, or ``cache_dir`` when configured), so a failed
  run leaves OUT as it was (not even created) and the next run still resumes;
* ``finish()`` moves the temp folder's files into OUT, replacing only what an earlier run wrote
  (listed in OUT's ``.animamimic-outputs.json``); a user's own file or folder of the same name is
  refused before any work starts (``check_outputs``) and never deleted;
* on leaving, the temp folder, the lock file and every folder this run created but did not fill are
  removed.

``cancel_on_signals(job_ref)`` maps SIGINT and SIGTERM to the engine's cooperative cancel (the job
stops at its next progress call and the run exits 3, "cancelled"); a second signal cancels at once.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import signal
import threading
from pathlib import Path

from .errors import Cancelled, InputError

__all__ = ["OutDir", "OUTPUT_NAMES", "MANIFEST", "cancel_on_signals", "disk_error", "DISK_ERRNOS"]

OUTPUT_NAMES = ("result.blend", "result.glb", "result.fbx", "report.json", "preview")
MANIFEST = ".animamimic-outputs.json"
DISK_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)  # (a denied read of an input stays an internal error)
LOW_SPACE_BYTES = 64 << 20  # a failure with less free than this is reported as a full disk


def _why(e: OSError) -> str:
    return e.strerror or str(e)


def disk_error(e: BaseException, folder: Path) -> str:
    """A one-line reason when ``e`` is a disk problem (full, over quota, read-only) at ``folder``, else ''."""
    if isinstance(e, OSError) and e.errno in DISK_ERRNOS:
        return _why(e)
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return ""
    if free < LOW_SPACE_BYTES:
        return f"its disk is full ({free >> 20} MiB free; {type(e).__name__}: {str(e).strip().splitlines()[-1:]})"
    return ""


class OutDir:
    def __init__(self, out, cache_dir: str = ""):
        self.out = Path(os.path.abspath(os.fspath(out)))
        self.parent, self.name = self.out.parent, self.out.name
        self.tmp = self.parent / f".{self.name}.partial-{os.getpid()}"
        self.cache = Path(cache_dir).expanduser().absolute() if cache_dir else self.parent / f".{self.name}.cache"
        self.lock_path = self.parent / f".{self.name}.lock"
        self._lock_fd = None
        self._created: list = []
        self.finished = False

    # -- entering ------------------------------------------------------------------------
    def open(self) -> "OutDir":
        """Lock OUT, clean stale temp folders, make this run's; InputError (nothing left) when it cannot."""
        try:
            self._open()
        except BaseException:
            self.close()
            raise
        return self

    __enter__ = open

    def _fail(self, problem: str):
        raise InputError(str(self.out), problem)

    def _open(self) -> None:
        if self.out.exists() and not self.out.is_dir():
            self._fail("exists and is not a folder")
        if not self.name or self.name in (".", ".."):
            self._fail("not a usable folder name")
        missing = []
        p = self.parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        if not p.is_dir():
            self._fail(f"{p} is a file, so the folder cannot be made (not writable)")
        try:
            for d in reversed(missing):
                d.mkdir()
                self._created.append(d)
            self._lock()
            self._remove_stale()
            self.tmp.mkdir()
        except OSError as e:
            self._fail(f"output folder is not writable ({_why(e)})")
        self.check_outputs(OUTPUT_NAMES)

    def _lock(self) -> None:
        import fcntl

        while True:
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                self._fail("another AnimaMimic run is writing to this folder (lock "
                           f"{self.lock_path.name}); wait for it to end or pick another --out")
            try:  # the file may have been unlinked by a run that just ended: lock the current one
                same = os.fstat(fd).st_ino == os.stat(self.lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._lock_fd = fd
                return
            os.close(fd)

    def _remove_stale(self) -> None:
        for p in self.parent.glob(f".{self.name}.partial-*"):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)

    def _manifest(self) -> set:
        try:
            data = json.loads((self.out / MANIFEST).read_text())
            return {str(x) for x in data.get("written", [])}
        except (OSError, ValueError, AttributeError):
            return set()

    def check_outputs(self, names) -> None:
        """Refuse when OUT holds a file or folder named like one of ours that no earlier run wrote."""
        if not self.out.is_dir():
            return
        ours = self._manifest()
        foreign = []
        for n in names:
            dest = self.out / n
            if not os.path.lexists(dest):
                continue
            if dest.is_dir() and not dest.is_symlink():
                inside = [str(p.relative_to(self.out)) for p in dest.rglob("*") if not p.is_dir()]
                if n not in ours or any(x not in ours for x in inside):
                    foreign.append(f"{n}/")
            elif n not in ours:
                foreign.append(n)
        if foreign:
            self._fail(f"holds {', '.join(foreign)} that AnimaMimic did not write; move it away or pick "
                       "another --out (nothing of yours is replaced)")

    # -- finishing -----------------------------------------------------------------------
    def finish(self) -> None:
        """Move the temp folder's files into OUT (replacing only our earlier outputs)."""
        names = sorted(p.name for p in self.tmp.iterdir())
        self.check_outputs(names)
        written = sorted(str(p.relative_to(self.tmp)) for p in self.tmp.rglob("*") if not p.is_dir()) + names
        made = not self.out.exists()
        self.out.mkdir(exist_ok=True)
        if made:
            self._created.append(self.out)
        mf = self.tmp / MANIFEST
        mf.write_text(json.dumps({"written": sorted(set(written))}, indent=1))
        for name in names + [MANIFEST]:
            dest = self.out / name
            if dest.is_dir() and not dest.is_symlink():
                shutil.rmtree(dest)
            elif os.path.lexists(dest):
                dest.unlink()
            os.replace(self.tmp / name, dest)
        self.tmp.rmdir()
        self.finished = True

    # -- leaving -------------------------------------------------------------------------
    def __exit__(self, et, ev, tb) -> None:
        self.close()

    def close(self) -> None:
        """Remove the temp folder, the lock and the folders made for a run that did not finish."""
        if self.tmp.exists():
            shutil.rmtree(self.tmp, ignore_errors=True)
        if not self.finished:  # folders made for this run and left empty (OUT itself never holds partial files)
            for d in reversed(self._created):
                with contextlib.suppress(OSError):
                    d.rmdir()
        if self._lock_fd is not None:
            with contextlib.suppress(OSError):
                os.unlink(self.lock_path)
            os.close(self._lock_fd)
            self._lock_fd = None


@contextlib.contextmanager
def cancel_on_signals(job_ref: list):
    """SIGINT / SIGTERM cancel the job in ``job_ref[0]`` (cooperatively), or raise Cancelled when none runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    seen = [0]

    def handler(signum, frame):
        seen[0] += 1
        job = job_ref[0] if job_ref else None
        if job is not None and not job.done and seen[0] == 1:
            job.cancel()  # raises Cancelled at the job's next progress call
            return
        raise Cancelled(f"cancelled by {signal.Signals(signum).name}")

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
