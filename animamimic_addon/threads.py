"""CPU thread settings, in one place: how many compute threads, chosen from the cores we may use and the load.

On a machine that other processes keep busy, a parallel region of N threads waits for its
slowest thread, and every thread beyond the cores left free waits for a time slice; with
OpenMP's default active wait the waiting threads also spin, taking cycles from the ones
that work.  On a 2-core machine that other processes kept busy (load average 8-12), the demo
with torch's default 2 threads and active wait took 10x as long as with this module's choice
(1 thread, passive wait; benchmarks/contended.py, results/contended_demo_short.json).  So:

* ``choose_threads``: ``cfg.threads`` when set, else the cores this process may run on
  (``os.sched_getaffinity``) minus the 1-minute load average of the others (the load less
  this process's own busy threads since the last look), at least 1;
* ``prepare_env`` (before torch / numpy / cv2 are imported: batch.py, the add-on's register)
  sets ``OMP_WAIT_POLICY=PASSIVE`` (threads sleep instead of spinning at barriers) and the
  BLAS / OpenMP pool sizes, each only where the user has not set it;
* ``apply`` (pipeline.setup_torch, at the start of every run) sets torch's intra-op threads
  and OpenCV's threads and returns what it chose for the report;
* ``reuse_freed_memory`` (headless runs: batch.py, the benchmark) keeps glibc's freed large blocks for reuse
  instead of page-faulting fresh ones in every iteration.

Warp's CPU kernels run on the calling thread, so they need no setting here.
"""
from __future__ import annotations

import math
import os
import time

ENV_POOLS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def usable_cores() -> int:
    """CPUs this process may run on (affinity mask; os.cpu_count() where unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def load_average() -> float:
    """1-minute load average (runnable processes), 0 where the platform has none."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):
        return 0.0


CHOSEN: dict = {}  # what the last apply() chose (reports)
_LAST = [time.monotonic(), time.process_time()]  # (wall, this process's CPU time) at the last look


def own_load() -> float:
    """This process's average busy threads since the last call (or the import): its own part of the load average."""
    wall, cpu = time.monotonic(), time.process_time()
    dw, dc = wall - _LAST[0], cpu - _LAST[1]
    _LAST[:] = [wall, cpu]
    return max(0.0, dc / dw) if dw > 1e-3 else 0.0


def choose_threads(requested: int, cores: int, load: float, own: float = 0.0) -> int:
    """Compute threads: ``requested`` when > 0, else the cores the other processes leave free (at least 1).

    ``load`` is the load average and ``own`` this process's share of it (its busy threads), so a
    loaded machine gets fewer threads than cores: with cores - others < 1.5, one thread.
    """
    if requested < 0:
        from .errors import InputError

        raise InputError("config key 'threads'", f"expected 0 (auto) or a positive count, got {requested}")
    if requested > 0:
        return int(requested)
    others = max(0.0, float(load) - max(0.0, float(own)))
    return int(max(1, min(int(cores), math.floor(cores - others + 0.5))))


def prepare_env(requested: int = 0, environ=None) -> dict:
    """Set the thread environment before the numeric libraries load; returns the variables it set.

    Only unset variables are touched (a user's own OMP_NUM_THREADS etc. win).  Calling it after
    torch was imported is harmless but too late for the wait policy.
    """
    env = os.environ if environ is None else environ
    n = choose_threads(requested, usable_cores(), load_average())
    want = {"OMP_WAIT_POLICY": "PASSIVE", **{k: str(n) for k in ENV_POOLS}}
    done = {}
    for k, v in want.items():
        if not env.get(k):
            env[k] = v
            done[k] = v
    return done


HEAP_MMAP_THRESHOLD = 256 << 20  # blocks up to this size come from the reusable heap, not fresh mmaps
HEAP_TRIM_THRESHOLD = 1 << 30  # up to this much freed memory stays at the heap's top for the next allocation


def reuse_freed_memory() -> bool:
    """Headless runs (batch.py, the benchmark): let glibc's malloc keep freed blocks for reuse; True when set.

    By default glibc serves large blocks (its threshold adapts, up to 32 MiB) with fresh ``mmap`` pages and returns
    them on ``free``; each stage-1 iteration allocates and frees tens of MB of temporaries, so every iteration
    page-faults them in again (a soft render forward and backward took 0.75x the CPU time with this setting on the
    2-core machine).  Skipped where the user set glibc's own ``MALLOC_MMAP_THRESHOLD_`` / ``MALLOC_TRIM_THRESHOLD_``,
    where the C library is not glibc, and inside Blender (a long-lived process keeps the memory it freed).
    """
    import ctypes
    import ctypes.util

    if os.environ.get("MALLOC_MMAP_THRESHOLD_") or os.environ.get("MALLOC_TRIM_THRESHOLD_"):
        return False
    name = ctypes.util.find_library("c")
    if not name or not name.startswith("libc.so"):
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameter numbers (malloc.h)
        return bool(libc.mallopt(m_mmap_threshold, HEAP_MMAP_THRESHOLD)) and \
            bool(libc.mallopt(m_trim_threshold, HEAP_TRIM_THRESHOLD))
    except (OSError, AttributeError):
        return False


def apply(requested: int = 0) -> dict:
    """Set torch's (and OpenCV's) CPU threads from ``requested`` (0 = auto) and the load; returns what was chosen."""
    import torch

    cores, load, own = usable_cores(), load_average(), own_load()
    n = choose_threads(requested, cores, load, own)
    torch.set_num_threads(n)
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:  # perception's OpenCV is optional for stage-only runs
        pass
    CHOSEN.clear()
    CHOSEN.update(threads=n, requested=int(requested), cores=cores, load_average=round(load, 2), own_load=round(own, 2),
                  wait_policy=os.environ.get("OMP_WAIT_POLICY", ""))
    return dict(CHOSEN)
