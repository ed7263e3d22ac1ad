"""Benchmark: throughput of a manifest of quick demo jobs, one after another in one process vs on local Ray.

    python benchmarks/manifest.py --jobs 4 --workers 2 --job-threads 1 --frames 12 --out manifest.json

Both runs use the same manifest (the bundled demo, ``--preset quick --stage2 off --no-export``, a different seed per
job, the first ``--frames`` frames of its clip) into fresh folders, in one invocation, so the ratio compares like with
like on the same machine state.
The sequential run is today's batch (one process, torch's default threads); the Ray run starts a local
instance with ``--workers`` jobs at once, each in its own process with ``--job-threads`` threads.
Extra batch options for every job: ``--set stage1.iterations=50`` etc.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from animamimic_addon.bench.report import emit, machine  # noqa: E402


def run(cmd: list, log: Path) -> tuple:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=str(ROOT))
    return rc, time.perf_counter() - t0


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--job-threads", type=int, default=1)
    p.add_argument("--preset", default="quick")
    p.add_argument("--frames", type=int, default=0, help="use the demo clip's first N frames (0: all 49)")
    p.add_argument("--set", nargs="*", default=[], help="config settings for every job")
    p.add_argument("--work", default="", help="folder for the runs (default: a temp folder, removed after)")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)

    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="animamimic-manifest-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    demo = ROOT / "demo"
    frames = demo / "frames"
    if args.frames:
        frames = work / "frames"
        shutil.rmtree(frames, ignore_errors=True)
        frames.mkdir()
        for f in sorted((demo / "frames").glob("*.png"))[:args.frames]:
            shutil.copy(f, frames / f.name)
    jobs = [{"name": f"q{k + 1}", "mesh": str(demo / "horse.glb"), "frames": str(frames),
             "camera": str(demo / "camera.json"), "preset": args.preset, "stage2": "off", "no_export": True,
             "set": [f"seed={k + 1}", *args.set]} for k in range(args.jobs)]
    mpath = work / "jobs.jsonl"
    mpath.write_text("".join(json.dumps(j) + "\n" for j in jobs))
    batch = [sys.executable, str(ROOT / "batch.py"), "--manifest", str(mpath)]
    load_before = os.getloadavg()
    runs = {}
    for label, extra in (("sequential", []),
                         ("ray", ["--ray", "auto", "--workers", str(args.workers),
                                  "--job-threads", str(args.job_threads)])):
        out = work / label
        shutil.rmtree(out, ignore_errors=True)
        la = os.getloadavg()
        rc, wall = run([*batch, "--out", str(out), *extra], work / f"{label}.log")
        s = json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
        runs[label] = {"rc": rc, "wall_s": round(wall, 2), "jobs_per_hour": round(3600 * args.jobs / wall, 2),
                       "counts": s.get("counts"), "job_seconds": [round(j["seconds"], 2) for j in s.get("jobs", [])],
                       "loadavg_before": la, "loadavg_after": os.getloadavg()}
    try:
        import ray

        ray_version = ray.__version__
    except ImportError:
        ray_version = None
    result = {"benchmark": "manifest", "jobs": args.jobs, "workers": args.workers, "job_threads": args.job_threads,
              "preset": args.preset, "frames": args.frames or 49, "set": args.set, "ray": ray_version,
              "machine": machine("cpu", loadavg_start=load_before), "runs": runs,
              "speedup_ray_over_sequential": round(runs["sequential"]["wall_s"] / runs["ray"]["wall_s"], 3)}
    if not args.work:
        shutil.rmtree(work, ignore_errors=True)
    return emit(result, args.out)


if __name__ == "__main__":
    main()
    sys.stdout.flush()
    os._exit(0)
