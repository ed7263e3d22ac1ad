"""Benchmark: glTF loading and clip sampling (io.gltf) on the shared assets; plain Python, no bpy.

    python benchmarks/io_load.py --assets /work/shared/assets --device cpu --out io_load.json
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench.report import emit, machine  # noqa: E402


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--assets", default=str(ROOT.parent / "shared" / "assets"))
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--fps", type=float, default=24.0)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--out", default="")
    args = p.parse_args(argv)

    from animamimic_addon.io import gltf

    files = sorted(Path(args.assets).glob("*.gl*"))
    rows = []
    for f in files:
        best = float("inf")
        for _ in range(args.repeat):
            t = time.perf_counter()
            a = gltf.load_asset(str(f))
            best = min(best, time.perf_counter() - t)
        t = time.perf_counter()
        n_frames = sum(gltf.sample_clip(a, c.name, args.fps).n_frames for c in a.clips)
        t_sample = time.perf_counter() - t
        t = time.perf_counter()
        amounts = {c.name: round(gltf.clip_motion_amount(a, c.name, args.fps), 4) for c in a.clips}
        t_amount = time.perf_counter() - t
        rows.append({"asset": f.stem, "vertices": a.mesh.n_vertices, "faces": a.mesh.n_faces,
                     "joints": a.rig.n_joints if a.rig else 0, "clips": len(a.clips), "frames": n_frames,
                     "load_s": round(best, 4), "sample_all_clips_s": round(t_sample, 4),
                     "motion_amount_all_clips_s": round(t_amount, 4),
                     "most_moving_clip": max(amounts, key=amounts.get) if amounts else None})
    out = {"benchmark": "io_load", "fps": args.fps, "machine": machine(args.device), "assets": rows,
           "total_load_s": round(sum(r["load_s"] for r in rows), 4),
           "total_sample_s": round(sum(r["sample_all_clips_s"] for r in rows), 4)}
    return emit(out, args.out)


if __name__ == "__main__":
    main()
