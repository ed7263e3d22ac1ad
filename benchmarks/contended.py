"""The demo on a busy machine: ``batch.py --demo`` alone and beside CPU-bound processes, this tree and a baseline.

    python benchmarks/contended.py --out contended.json [--baseline /tmp/am_main] [--spinners 2]

Runs ``batch.py --demo`` (bundled horse, quick preset, every stage and the exports) in a
fresh process "idle" (nothing of ours beside it) and "busy" (beside ``--spinners``
processes running ``python -c 'while True: pass'``), for this tree and, with
``--baseline DIR``, for another checkout of the project (e.g. ``git worktree add --detach
/tmp/am_main main``), interleaved (this idle, baseline idle, this busy, baseline busy) so
the machine's own load drifts alike for both.  Writes wall and per-stage seconds (from
each run's report.json), the load average before and after each run, the threads each run
chose, and the ratios busy / idle per tree and this / baseline per mode.  Compare ratios
within one run only: on a shared machine absolute times move with the other users' load.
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
SPIN = "while True: pass"


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def run_demo(tree: Path, python: str, timeout: float, extra: list) -> dict:
    """One ``batch.py --demo`` run of ``tree`` in a fresh process: wall seconds, stage seconds, threads."""
    out = Path(tempfile.mkdtemp(prefix="am-contended-")) / "demo"
    cmd = [python, str(tree / "batch.py"), "--demo", "--out", str(out)] + list(extra)
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY",
                                                             "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    rec = {"tree": str(tree), "load_before": os.getloadavg(), "uptime_before": uptime()}
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=str(tree), env=env, capture_output=True, text=True, timeout=timeout)
        rec["rc"], rec["timed_out"] = p.returncode, False
        if p.returncode != 0:
            rec["stderr_tail"] = p.stderr[-2000:]
    except subprocess.TimeoutExpired:
        rec["rc"], rec["timed_out"] = None, True
    rec["wall"] = time.perf_counter() - t0
    rec["load_after"], rec["uptime_after"] = os.getloadavg(), uptime()
    rep = out / "report.json"
    if rep.is_file():
        r = json.loads(rep.read_text())
        rec["seconds"] = {k: round(float(v), 2) for k, v in r.get("seconds", {}).items()}
        rec["threads"] = r.get("reports", {}).get("threads")
        rec["stage2_used"] = r.get("stage2_used")
        rec["warnings"] = [w for w in r.get("warnings", []) if "budget" in w or "stopped" in w]
    shutil.rmtree(out.parent, ignore_errors=True)
    return rec


def ratio(a, b):
    return round(a / b, 3) if a and b else None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="")
    ap.add_argument("--baseline", default="", help="another checkout of the project to time the same way")
    ap.add_argument("--spinners", type=int, default=2)
    ap.add_argument("--timeout", type=float, default=1500.0, help="seconds before a demo run is stopped")
    ap.add_argument("--python", default=sys.executable)
    ap.add_argument("--modes", default="idle,busy")
    ap.add_argument("batch_args", nargs="*", help="extra batch.py arguments (after --)")
    a = ap.parse_args(argv)
    trees = {"this": ROOT}
    if a.baseline:
        trees["baseline"] = Path(a.baseline).resolve()
    runs: dict = {}
    for mode in a.modes.split(","):
        spinners = []
        if mode == "busy":
            spinners = [subprocess.Popen([a.python, "-c", SPIN]) for _ in range(a.spinners)]
            time.sleep(2.0)
        try:
            for name, tree in trees.items():
                rec = run_demo(tree, a.python, a.timeout, a.batch_args)
                runs[f"{name}_{mode}"] = rec
                print(f"{name} {mode}: {rec['wall']:.1f} s, stages {rec.get('seconds')}, threads {rec.get('threads')}",
                      flush=True)
        finally:
            for p in spinners:
                p.kill()
                p.wait()
    res = {"command": "python benchmarks/contended.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "spinners": a.spinners, "cpu_count": os.cpu_count(), "runs": runs, "ratios": {}}
    for name in trees:
        i, b = runs.get(f"{name}_idle", {}), runs.get(f"{name}_busy", {})
        res["ratios"][f"{name}_busy_over_idle"] = ratio(b.get("wall"), i.get("wall"))
        for st in ("stage1", "stage2"):
            res["ratios"][f"{name}_{st}_busy_over_idle"] = ratio(b.get("seconds", {}).get(st),
                                                                 i.get("seconds", {}).get(st))
    if "baseline" in trees:
        for mode in a.modes.split(","):
            t, b = runs.get(f"this_{mode}", {}), runs.get(f"baseline_{mode}", {})
            res["ratios"][f"this_over_baseline_{mode}"] = ratio(t.get("wall"), b.get("wall"))
            for st in ("stage1", "stage2"):
                res["ratios"][f"this_over_baseline_{mode}_{st}"] = ratio(t.get("seconds", {}).get(st),
                                                                         b.get("seconds", {}).get(st))
    text = json.dumps(res, indent=2)
    print(text)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)


if __name__ == "__main__":
    main()
