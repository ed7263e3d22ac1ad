"""Before a run starts: about how long it takes, how much memory and disk it needs (and refusing what cannot fit).

The figures are deliberately rough (a factor of two either way): seconds per frame, pixel and
iteration taken from the measured CPU figures in benchmarks/RESULTS.md (stage 1 at 49 frames x 256 px
x 300 iterations: 92-211 s on a 2-core CPU, about 3x faster on an H100; perception 3.5 s; stage 2 about
2 s per simulated frame at 10k tets, capped by ``stage2.time_budget_s``).  ``check`` refuses a run whose
memory estimate exceeds what the machine has available, or whose outputs cannot fit on the output's
disk, with a one-line InputError naming the settings that shrink it.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from .errors import InputError

__all__ = ["RunEstimate", "estimate_run", "available_memory"]

S1_SECONDS_PER_PIXEL_ITER = 1.5e-7  # per frame, per render pixel, per stage-1 iteration (CPU)
S1_PRE_FRACTION = 0.1  # a tracks-only pre-iteration costs about this much of a rendered one
PERCEIVE_SECONDS_PER_FRAME = 0.08
S2_SECONDS_PER_SIM_FRAME = 2.0
GPU_SPEEDUP = 3.0
BASE_BYTES = 1536 << 20  # Python, torch, bpy and the mesh
OUTPUT_FACTOR = 3  # .blend, .glb and .fbx each hold the mesh (and the shape keys)


@dataclass
class RunEstimate:
    seconds: float
    memory_bytes: int
    disk_bytes: int
    n_frames: int
    resolution: int

    def line(self) -> str:
        m = self.seconds / 60
        t = f"{self.seconds:.0f} s" if self.seconds < 120 else f"{m:.0f} min" if m < 120 else f"{m / 60:.1f} h"
        return (f"estimate: {self.n_frames} frames at {self.resolution} px, about {t}, "
                f"{self.memory_bytes / 2**30:.1f} GiB memory, {self.disk_bytes / 2**20:.0f} MiB disk")


def estimate_run(n_vertices: int, n_faces: int, n_frames: int, frame_wh: tuple, cfg, gpu: bool = False) -> RunEstimate:
    """RunEstimate of a pipeline run on ``n_frames`` frames of ``frame_wh`` with config ``cfg``."""
    from .io.frames import frames_bytes

    w, h = int(frame_wh[0]), int(frame_wh[1])
    res = int(cfg.render.resolution)
    s = min(1.0, res / max(w, h))
    rw, rh = max(8, int(w * s)), max(8, int(h * s))
    T = int(n_frames)
    px = rw * rh
    s1 = cfg.stage1
    t1 = T * px * S1_SECONDS_PER_PIXEL_ITER * (s1.iterations + S1_PRE_FRACTION * s1.pre_iterations)
    tp = T * PERCEIVE_SECONDS_PER_FRAME * max(1.0, (max(rw, rh) / 640.0) ** 2)  # perception runs at the working size
    t2 = 0.0
    s2 = cfg.stage2
    if s2.enabled and T >= 2:
        sims = s2.global_search + 2 * s2.fit_iterations * s2.levels
        t2 = sims * T * S2_SECONDS_PER_SIM_FRAME
        if s2.time_budget_s > 0:
            t2 = min(t2, float(s2.time_budget_s) * 1.1)
    seconds = (t1 + t2) / (GPU_SPEEDUP if gpu else 1.0) + tp
    mem = (BASE_BYTES + frames_bytes(T, w, h) + T * px * 4 * 24 + int(cfg.render.max_pairs) * 40
           + n_vertices * T * 12 * (4 if s2.enabled else 1))
    per_frame_mesh = n_vertices * 12 if s2.enabled else 0
    disk = (OUTPUT_FACTOR * (n_vertices * 64 + n_faces * 12 + T * per_frame_mesh)
            + T * 2 * px * 3 // 3  # previews (PNG)
            + T * px * 4 * 3)  # perception cache (masks, depth) and checkpoints
    return RunEstimate(seconds, int(mem), int(disk + (64 << 20)), T, max(rw, rh))


def available_memory() -> int:
    """Bytes of memory the kernel says are available (MemAvailable + SwapFree), or 0 when unknown."""
    try:
        info = dict(line.split(":", 1) for line in Path("/proc/meminfo").read_text().splitlines() if ":" in line)
        return (int(info["MemAvailable"].split()[0]) + int(info.get("SwapFree", "0 kB").split()[0])) * 1024
    except (OSError, KeyError, ValueError):
        return 0


def check(est: RunEstimate, out_folder, what: str = "run") -> None:
    """Refuse a run that cannot fit in memory or on the output's disk (one-line InputError)."""
    avail = available_memory()
    if avail and est.memory_bytes > avail:
        raise InputError(what, f"needs about {est.memory_bytes / 2**30:.1f} GiB of memory, {avail / 2**30:.1f} GiB "
                               "available; lower render.resolution or render.max_pairs, or pass fewer or smaller "
                               "frames (--fps, perceive.max_frames)")
    try:
        free = shutil.disk_usage(out_folder).free
    except OSError:
        return
    if est.disk_bytes > free:
        raise InputError(str(out_folder), f"only {free >> 20} MiB free on its disk, the results need about "
                                          f"{est.disk_bytes >> 20} MiB; free space or pick another --out")
