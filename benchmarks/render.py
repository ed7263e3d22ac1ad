"""Renderer benchmark: forward+backward seconds and peak memory for a batch of frames.

Cases: 49 frames at 256 and 512 px, icospheres with bumps (~5k and ~20k faces), silhouette
only and silhouette+RGB+depth.  Each frame's mesh is rotated a little (a real batch), the
loss is an MSE against images of a shifted mesh.  Plain Python (no bpy, no warp).

    python benchmarks/render.py --device cpu --quick --out render_cpu.json
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from animamimic_addon.bench.report import emit, machine, sync  # noqa: E402
from animamimic_addon.camera import frame_object  # noqa: E402
from animamimic_addon.render import RenderConfig, render, render_preview  # noqa: E402


class PeakRSS:
    """Peak resident-set growth (bytes) of this process while the block runs (sampled every 2 ms)."""

    def __enter__(self):
        self.base = self.peak = self._rss()
        self._stop = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _rss(self):
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            return 0

    def _run(self):
        while not self._stop:
            self.peak = max(self.peak, self._rss())
            time.sleep(0.002)

    def __exit__(self, *a):
        self._stop = True
        self._t.join()
        self.peak = max(self.peak, self._rss())

    @property
    def delta(self):
        return self.peak - self.base


def bumpy_sphere(subdiv: int):
    """Icosphere (subdiv 4: 5,120 faces; 5: 20,480) with low-frequency bumps (self-occlusion, inner contours)."""
    m = trimesh.creation.icosphere(subdiv)
    v = m.vertices * (1 + 0.2 * np.sin(3 * m.vertices[:, :1]) * np.cos(2 * m.vertices[:, 2:3]))
    return v.astype(np.float32), m.faces.astype(np.int64)


def frames(v: np.ndarray, n: int, offset=(0.0, 0.0, 0.0)):
    """(n, V, 3) copies rotated by up to +-20 degrees about Z, plus an offset."""
    out = []
    for i in range(n):
        a = math.radians(-20 + 40 * i / max(n - 1, 1))
        R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        out.append(v @ R.T + np.asarray(offset))
    return np.stack(out).astype(np.float32)


def run_case(device, n_frames, res, subdiv, outputs, repeats):
    v, f = bumpy_sphere(subdiv)
    cam = frame_object(v, res, res, margin=1.3)
    faces = torch.as_tensor(f, device=device)
    vb = torch.as_tensor(frames(v, n_frames), device=device)
    tgt = render_preview(torch.as_tensor(frames(v, n_frames, (0.03, 0, 0.02)), device=device), faces, cam,
                         outputs=outputs)
    cfg = RenderConfig()
    times_f, times_b, peaks, cpu = [], [], [], []
    stats = {}
    for it in range(repeats + 1):
        x = vb.clone().requires_grad_(True)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
            base = torch.cuda.memory_allocated(device)
        sync(device)
        with PeakRSS() as pk:
            t0 = time.perf_counter()
            c0 = time.process_time()
            o = render(x, faces, cam, outputs=outputs, cfg=cfg)
            loss = sum(((o[k] - tgt[k]) ** 2).mean() for k in outputs)
            sync(device)
            t1 = time.perf_counter()
            loss.backward()
            sync(device)
            t2 = time.perf_counter()
            c2 = time.process_time()
        peaks.append(torch.cuda.max_memory_allocated(device) - base if device.type == "cuda" else pk.delta)
        if it == 0:  # warm-up (its memory growth counts: later iterations reuse the allocator's pages)
            with torch.no_grad():
                stats["alpha_mean"] = float(o["alpha"].mean())
                stats["grad_finite"] = bool(torch.isfinite(x.grad).all())
                stats["grad_nonzero_verts"] = int((x.grad.abs().sum(-1) > 0).sum())
            continue  # warm-up
        times_f.append(t1 - t0)
        times_b.append(t2 - t1)
        cpu.append(c2 - c0)
    t_prev = time.perf_counter()
    with torch.no_grad():
        render_preview(vb, faces, cam, outputs=outputs, cfg=cfg)
    sync(device)
    t_prev = time.perf_counter() - t_prev
    tot = [a + b for a, b in zip(times_f, times_b)]
    return {
        "frames": n_frames, "res": res, "faces": int(f.shape[0]), "outputs": list(outputs),
        "forward_s": statistics.median(times_f), "backward_s": statistics.median(times_b),
        "fwd_bwd_s": statistics.median(tot), "fwd_bwd_min_s": min(tot),
        "fwd_bwd_process_cpu_s": statistics.median(cpu), "preview_s": t_prev,
        "peak_mem_mib": max(peaks) / 2 ** 20, "peak_kind": "cuda_allocated" if device.type == "cuda" else "rss_delta",
        "repeats": repeats, **stats,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--quick", action="store_true", help="only 49 x 256 px x 5k faces, 2 repeats")
    ap.add_argument("--frames", type=int, default=49)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    ap.add_argument("--out", default="")
    ap.add_argument("--one", default="", help=argparse.SUPPRESS)  # RES:SUBDIV:MODE, run in a fresh process
    ap.add_argument("--in-process", action="store_true", help="run all cases in this process (peak memory is then "
                                                              "polluted by earlier cases)")
    a = ap.parse_args(argv)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("CUDA not available", file=sys.stderr)
        return 2
    sil, full = ("alpha",), ("alpha", "rgb", "depth")
    if a.one:
        res, sub, mode = a.one.split(":")
        print(json.dumps(run_case(device, a.frames, int(res), int(sub), sil if mode == "sil" else full, a.repeats)))
        return 0
    if a.quick:
        cases = [(256, 4, sil), (256, 4, full)]
        repeats = min(a.repeats, 2)
    else:
        cases = [(res, sub, o) for res in (256, 512) for sub in (4, 5) for o in (sil, full)]
        repeats = a.repeats
    results = []
    for res, sub, outs in cases:
        if a.in_process:
            r = run_case(device, a.frames, res, sub, outs, repeats)
        else:  # a fresh process per case: clean peak-memory figures
            cmd = [sys.executable, __file__, "--device", a.device, "--frames", str(a.frames), "--repeats",
                   str(repeats), "--threads", str(a.threads),
                   "--one", f"{res}:{sub}:{'sil' if outs == sil else 'full'}"]
            p = subprocess.run(cmd, capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr[-2000:], file=sys.stderr)
                return p.returncode
            r = json.loads(p.stdout.strip().splitlines()[-1])
        results.append(r)
        print(f"{r['frames']} x {res}px x {r['faces']} faces {'+'.join(outs):16s} fwd {r['forward_s']:.3f}s "
              f"bwd {r['backward_s']:.3f}s total {r['fwd_bwd_s']:.3f}s (cpu {r['fwd_bwd_process_cpu_s']:.2f}s) "
              f"peak {r['peak_mem_mib']:.0f} MiB",
              file=sys.stderr, flush=True)
    doc = {"benchmark": "render", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(device), "results": results,
           "targets": {"cpu_49x256x5k_sil_rgb_fwd_bwd_s": 3.0, "cuda_49x512x20k_fwd_bwd_s": 0.05}}
    emit(doc, a.out, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
