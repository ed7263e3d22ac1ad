"""Many batch jobs from one manifest: parsing, sharding, resuming, sequential and Ray runners, summary.

A manifest is a JSONL file, one job per line: an object whose keys are batch.py's long options without the
dashes (``mesh`` or ``scene`` + ``object``, ``frames``, ``camera``, ``rig``, ``rig_file``, ``preset``, ``stage2``,
``config``, ``set`` as a list of ``key=value`` ...) plus ``name``, the job's folder under OUT.  Relative paths are
relative to the manifest's folder.  Every job becomes a batch.py argument list checked by batch.py's own parser,
so any batch option is a manifest key.  No bpy here: batch.py hands in how to run one job.

Layout of OUT: ``OUT/NAME/`` is the job's batch output (result.*, report.json, preview/, .cache/ checkpoints),
plus ``job.json`` (the job's arguments), ``error.txt`` (a failed job's one-line error) and ``log.txt`` (a job run
in its own process); ``OUT/summary.json`` (``summary-shard-I-of-N.json`` with --shard).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import difflib
import io
import json
import os
import re
import signal
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from .errors import InputError
from .io.atomic import atomic_write_json, atomic_write_text

#: batch options that belong to the whole manifest run, not to one job
RUN_KEYS = ("out", "manifest", "shard", "ray", "workers", "job-threads", "job-timeout", "help")
#: option values that are paths (relative ones are relative to the manifest's folder)
PATH_KEYS = ("mesh", "scene", "frames", "camera", "rig-file", "config")
NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+-]{0,127}$")


@dataclasses.dataclass(frozen=True)
class ManifestJob:
    """One job: its folder name, manifest line and batch.py arguments (without --out)."""

    name: str
    line: int
    argv: tuple


@dataclasses.dataclass
class JobResult:
    name: str
    status: str  # ok | failed | skipped
    seconds: float = 0.0
    error: str = ""
    rc: int = 0


# ------------------------------------------------------------------ options and parsing

def job_options(parser: argparse.ArgumentParser) -> dict:
    """{key: 'flag' | 'list' | 'value'} for every long option a job may set (dashes as in the option)."""
    opts = {}
    for act in parser._actions:  # argparse has no public list of its actions
        for s in act.option_strings:
            if s.startswith("--") and s[2:] not in RUN_KEYS:
                kind = "flag" if act.nargs == 0 else "list" if act.nargs in ("*", "+") else "value"
                opts[s[2:]] = kind
    return opts


def _suggest(key: str, valid) -> str:
    close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(sorted(valid))}"


def job_argv(obj: dict, options: dict, base: Path, where: str) -> tuple:
    """batch.py arguments of one manifest object (``name`` excluded); errors name the key and the closest one."""
    argv = []
    shown = sorted({k.replace("-", "_") for k in options} | {"name"})
    for key, value in obj.items():
        if key == "name":
            continue
        opt = str(key).replace("_", "-")
        if opt in RUN_KEYS:
            raise InputError(where, f"key {key!r} belongs to the whole run, not to a job (the job's folder is 'name')")
        if opt not in options:
            raise InputError(where, f"unknown key {key!r}{_suggest(str(key), shown)}")
        kind = options[opt]
        if kind == "flag":
            if not isinstance(value, bool):
                raise InputError(where, f"key {key!r} is a switch: true or false, got {value!r}")
            if value:
                argv.append(f"--{opt}")
            continue
        if kind == "list":
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise InputError(where, f"key {key!r} takes a list of strings, e.g. [\"stage2.levels=2\"]")
            argv += [f"--{opt}", *value]
            continue
        if isinstance(value, bool) or not isinstance(value, (str, int, float)):
            raise InputError(where, f"key {key!r} takes a string or a number, got {value!r}")
        value = str(value)
        if opt in PATH_KEYS and value and not Path(value).expanduser().is_absolute():
            value = str(base / value)
        elif opt in PATH_KEYS:
            value = str(Path(value).expanduser())
        argv += [f"--{opt}", value]
    return tuple(argv)


def default_name(obj: dict, index: int) -> str:
    stem = Path(str(obj.get("mesh") or obj.get("object") or "job")).stem
    stem = re.sub(r"[^A-Za-z0-9_.+-]", "_", stem).lstrip(".") or "job"
    return f"{index + 1:04d}_{stem}"


def parse_manifest(path, options: dict, check: Optional[Callable] = None) -> list:
    """The manifest's jobs, in file order.  ``check(argv)`` returns None or a one-line problem with the arguments.

    Blank lines and lines starting with ``#`` are skipped.  Names must be unique plain folder names.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(str(path), "manifest file not found")
    base = path.resolve().parent
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(str(path), f"cannot read the manifest ({e})") from None
    jobs, seen = [], {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{path.name} line {lineno}"
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(where, f"not a JSON object ({e.msg} at column {e.colno})") from None
        if not isinstance(obj, dict):
            raise InputError(where, f"expected a JSON object, got {type(obj).__name__}")
        name = obj.get("name", default_name(obj, len(jobs)))
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise InputError(where, f"name {name!r} must be a plain folder name (letters, digits, _ . + -)")
        if name in seen:
            raise InputError(where, f"name {name!r} is also the name of line {seen[name]}")
        argv = job_argv(obj, options, base, where)
        if "--object" in argv and "--scene" not in argv:
            raise InputError(where, "'object' needs 'scene' in a manifest (the .blend that holds it)")
        if check is not None:
            problem = check(argv)
            if problem:
                raise InputError(where, problem)
        seen[name] = lineno
        jobs.append(ManifestJob(name, lineno, argv))
    if not jobs:
        raise InputError(str(path), "the manifest has no jobs")
    return jobs


def parse_shard(text: str) -> tuple:
    """'I/N' -> (I, N) with 1 <= I <= N."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m or not 1 <= int(m.group(1)) <= int(m.group(2)):
        raise InputError(f"--shard {text}", "expected I/N with 1 <= I <= N, e.g. 1/4")
    return int(m.group(1)), int(m.group(2))


def shard(jobs: list, i: int, n: int) -> list:
    """Shard i of n (1-based): every n-th job by manifest position, so shards 1..n cover each job exactly once."""
    return [j for k, j in enumerate(jobs) if k % n == i - 1]


# ------------------------------------------------------------------ job folders: done, resume, records

def job_dir(out: Path, job: ManifestJob) -> Path:
    return Path(out) / job.name


def full_argv(job: ManifestJob, out: Path) -> list:
    return [*job.argv, "--out", str(job_dir(out, job))]


def is_finished(out: Path, job: ManifestJob) -> bool:
    """The job's folder holds an ok report made with these same arguments."""
    d = job_dir(out, job)
    try:
        rep = json.loads((d / "report.json").read_text())
        rec = json.loads((d / "job.json").read_text())
    except (OSError, ValueError):
        return False
    return rep.get("status") == "ok" and rec.get("argv") == list(job.argv)


def start_record(out: Path, job: ManifestJob) -> None:
    d = job_dir(out, job)
    d.mkdir(parents=True, exist_ok=True)
    atomic_write_json(d / "job.json", {"name": job.name, "line": job.line, "argv": list(job.argv)})
    if (d / "error.txt").exists():
        (d / "error.txt").unlink()


def finish_record(out: Path, job: ManifestJob, res: JobResult) -> None:
    if res.status == "failed":
        atomic_write_text(job_dir(out, job) / "error.txt", res.error + "\n")


def error_line(text: str, rc: int) -> str:
    """A failed job's one-line error: batch.py's last 'error: ...' (or 'cancelled') line, else the exit code."""
    for line in reversed(text.splitlines()):
        line = line.strip()
        if line.startswith("error: "):
            return line[len("error: "):]
        if line == "cancelled":
            return line
    if rc < 0:
        try:
            return f"killed by signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


def with_threads(argv, threads: Optional[int]) -> list:
    """``argv`` with ``threads=N`` first in its --set list (a job's own threads setting still wins); None: as is."""
    argv = list(argv)
    if threads is None:
        return argv
    if "--set" in argv:
        k = argv.index("--set")
        return argv[:k + 1] + [f"threads={threads}"] + argv[k + 1:]
    return argv + ["--set", f"threads={threads}"]


# ------------------------------------------------------------------ progress

def _hms(s: float) -> str:
    s = int(round(max(0.0, s)))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class Progress:
    """Counts and an ETA from the mean time of the jobs run so far, shown as one line per change."""

    def __init__(self, total: int, slots: int = 1, stream=None):
        self.total, self.slots, self.stream = total, max(1, slots), stream or sys.stdout
        self.done = self.failed = self.skipped = self.queued = 0
        self.times = []

    @property
    def running(self) -> int:
        return min(self.slots, self.queued)

    def eta(self) -> Optional[float]:
        left = self.total - self.done - self.failed - self.skipped
        if not self.times or left <= 0:
            return None if left > 0 else 0.0
        return sum(self.times) / len(self.times) * -(-left // self.slots)

    def line(self) -> str:
        finished = self.done + self.failed + self.skipped
        eta = self.eta()
        return (f"[manifest] {finished}/{self.total} finished: {self.done} done, {self.failed} failed, "
                f"{self.skipped} skipped, {self.running} running, ETA {'?' if eta is None else _hms(eta)}")

    def show(self):
        print(self.line(), file=self.stream, flush=True)

    def started(self, n: int = 1):
        self.queued += n
        self.show()

    def finished(self, res: JobResult):
        self.queued -= 1
        self.times.append(res.seconds)
        if res.status == "ok":
            self.done += 1
        else:
            self.failed += 1
            print(f"[manifest] {res.name} failed: {res.error}", file=self.stream, flush=True)
        self.show()


# ------------------------------------------------------------------ runners

class _Tee(io.TextIOBase):
    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()


def run_inprocess(run_one: Callable, argv: list) -> tuple:
    """(rc, one-line error) of ``run_one(argv)`` in this process, its stderr shown and kept."""
    buf = io.StringIO()
    with contextlib.redirect_stderr(_Tee(sys.stderr, buf)):
        try:
            rc = int(run_one(argv))
        except SystemExit as e:  # the parser's own exit
            rc = e.code if isinstance(e.code, int) else 2
    return rc, ("" if rc == 0 else error_line(buf.getvalue(), rc))


def _die_with_parent():
    """A pre-exec hook (Linux) that SIGKILLs the child when its parent dies (a Ray worker shut down), or None.

    Resolved here, before the fork, so the child only makes one C call (no imports, no locks).
    """
    import ctypes
    import signal as _signal
    import sys as _sys

    if not _sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    sig = int(_signal.SIGKILL)
    return lambda: prctl(1, sig)  # PR_SET_PDEATHSIG


def run_subprocess(cmd: list, log: str, timeout: Optional[float], threads: Optional[int]) -> dict:
    """One job in its own process group with a time limit; output into ``log``.  Stdlib only (runs on Ray workers).

    ``threads`` sets the OpenMP/BLAS thread counts (None: inherited).  Returns {'rc', 'error', 'seconds'};
    a timed-out job's whole process group is killed.
    """
    import os as _os
    import signal as _signal
    import subprocess as _sp
    import time as _time

    env = dict(_os.environ)
    if threads is not None:
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
            env[var] = str(threads)
    pre = _die_with_parent()
    t0 = _time.time()
    with open(log, "w") as f:
        p = _sp.Popen(cmd, stdout=f, stderr=_sp.STDOUT, stdin=_sp.DEVNULL, env=env, start_new_session=True,
                      preexec_fn=pre)
        try:
            rc = p.wait(timeout=timeout)
            timed_out = False
        except _sp.TimeoutExpired:
            timed_out = True
            try:
                _os.killpg(p.pid, _signal.SIGKILL)
            except ProcessLookupError:
                pass
            rc = p.wait()
    seconds = _time.time() - t0
    if timed_out:
        return {"rc": 124, "error": f"timed out after {timeout:g} s (job killed)", "seconds": seconds}
    if rc == 0:
        return {"rc": 0, "error": "", "seconds": seconds}
    try:
        with open(log, errors="replace") as f:
            tail = f.read()[-20000:]
    except OSError:
        tail = ""
    return {"rc": rc, "error": error_line(tail, rc), "seconds": seconds}


def _result(job: ManifestJob, rc: int, error: str, seconds: float) -> JobResult:
    return JobResult(job.name, "ok" if rc == 0 else "failed", seconds, "" if rc == 0 else (error or f"exit code {rc}"),
                     rc)


def run_sequential(jobs: list, out: Path, run_one: Optional[Callable] = None, worker_command: Optional[list] = None,
                   timeout: Optional[float] = None, threads: Optional[int] = None,
                   progress: Optional[Progress] = None) -> list:
    """Jobs one after another: in this process (``run_one``) or each in its own process (``worker_command``)."""
    results = []
    for job in jobs:
        start_record(out, job)
        if progress:
            progress.started()
        argv = full_argv(job, out)
        if worker_command is None:
            t0 = time.time()
            rc, err = run_inprocess(run_one, with_threads(argv, threads))
            res = _result(job, rc, err, time.time() - t0)
        else:
            r = run_subprocess([*worker_command, *with_threads(argv, threads)], str(job_dir(out, job) / "log.txt"),
                               timeout, threads)
            res = _result(job, r["rc"], r["error"], r["seconds"])
        finish_record(out, job, res)
        if progress:
            progress.finished(res)
        results.append(res)
    return results


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _local_gpus() -> int:
    with contextlib.suppress(Exception):
        import torch

        return int(torch.cuda.device_count())
    return 0


def plan_resources(cpus: float, gpus: float, workers: Optional[int], threads: Optional[int]) -> dict:
    """Jobs at once ('slots'), threads per job and each Ray task's ask, for ``cpus`` cores and ``gpus`` cards.

    With GPUs: one card per job and the cores shared among the cards' jobs; without: ``threads`` cores per job
    (default 1), as many jobs as fit.
    """
    cpus, gpus = max(1, int(cpus)), int(gpus)
    if gpus:
        slots = max(1, min(workers or gpus, gpus))
        threads = threads or max(1, cpus // slots)
        return {"slots": slots, "threads": threads, "task": {"num_gpus": 1, "num_cpus": min(threads, cpus)}}
    threads = threads or 1
    slots = workers or max(1, cpus // threads)
    return {"slots": slots, "threads": threads, "task": {"num_gpus": 0, "num_cpus": threads}}


def local_ray_init(plan: dict, gpus: int) -> dict:
    """ray.init arguments of a local, loopback-only instance holding exactly the plan's slots."""
    return {"address": "local", "num_cpus": plan["slots"] * plan["task"]["num_cpus"], "num_gpus": gpus,
            "include_dashboard": False, "_node_ip_address": "127.0.0.1", "object_store_memory": 100 * 1024 * 1024}


def run_ray(jobs: list, out: Path, address: str, worker_command: list, workers: Optional[int] = None,
            threads: Optional[int] = None, timeout: Optional[float] = None,
            progress: Optional[Progress] = None) -> list:
    """Each job a Ray task that runs batch.py in its own process (a crash or a hang costs only that job)."""
    try:
        import ray
    except ImportError:
        raise InputError("--ray", "Ray is not installed; pip install ray==2.61.0 (the 'ray' extra)") from None
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    started_here = not ray.is_initialized()
    if address == "auto":
        gpus = _local_gpus()
        plan = plan_resources(_cores(), gpus, workers, threads)
        init = local_ray_init(plan, gpus)
    else:
        plan, init = None, {"address": address}
    if started_here:
        try:
            ray.init(**init, log_to_driver=False, logging_level="warning")
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise InputError(f"--ray {address}", f"cannot start or reach Ray ({str(e).strip().splitlines()[0]})") \
                from None
    try:
        if plan is None:  # an existing cluster: one GPU per job where it has any
            res = ray.cluster_resources()
            n_gpu = int(res.get("GPU", 0))
            plan = plan_resources(res.get("CPU", 1), n_gpu, workers, threads)
        task, slots, threads = plan["task"], plan["slots"], plan["threads"]
        if progress:
            progress.slots = slots
        print(f"[manifest] Ray: {slots} jobs at once, {threads} threads each"
              f"{', one GPU each' if task['num_gpus'] else ''}", file=progress.stream if progress else sys.stdout,
              flush=True)
        # shipped by value: Ray's workers need not import this package (run_subprocess uses the stdlib only)
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
        remote = ray.remote(max_retries=0, **task)(run_subprocess)
        pending, queue, results = {}, list(jobs), {}

        def submit():  # at most `slots` tasks in flight, so --workers holds on a cluster too
            while queue and len(pending) < slots:
                job = queue.pop(0)
                start_record(out, job)
                cmd = [*worker_command, *with_threads(full_argv(job, out), threads)]
                pending[remote.remote(cmd, str(job_dir(out, job) / "log.txt"), timeout, threads)] = job
                if progress:
                    progress.started()

        submit()
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            job = pending.pop(ref)
            try:
                r = ray.get(ref)
                res = _result(job, r["rc"], r["error"], r["seconds"])
            except Exception as e:  # noqa: BLE001 - the task itself died (worker lost): that job failed
                res = JobResult(job.name, "failed", 0.0, f"Ray task failed: {type(e).__name__}: "
                                f"{str(e).strip().splitlines()[0] if str(e).strip() else ''}", 1)
            finish_record(out, job, res)
            if progress:
                progress.finished(res)
            results[job.name] = res
            submit()
        return [results[j.name] for j in jobs]
    finally:
        if started_here:
            ray.shutdown()


# ------------------------------------------------------------------ summary and the entry point

def summary(results: list, wall: float, manifest: str, shard_of: Optional[tuple]) -> dict:
    counts = {k: sum(r.status == k for r in results) for k in ("ok", "failed", "skipped")}
    return {"version": 1, "manifest": str(manifest), "shard": None if shard_of is None else list(shard_of),
            "counts": counts, "failed": [r.name for r in results if r.status == "failed"], "wall_seconds": wall,
            "jobs": [dataclasses.asdict(r) for r in results]}


def table(results: list) -> str:
    w = max([len("job")] + [len(r.name) for r in results])
    rows = [f"{'job':<{w}}  {'status':<7}  {'seconds':>8}  error"]
    for r in results:
        sec = "" if r.status == "skipped" else f"{r.seconds:8.1f}"
        rows.append(f"{r.name:<{w}}  {r.status:<7}  {sec:>8}  {r.error}".rstrip())
    return "\n".join(rows)


def summary_path(out: Path, shard_of: Optional[tuple]) -> Path:
    return Path(out) / ("summary.json" if shard_of is None else f"summary-shard-{shard_of[0]}-of-{shard_of[1]}.json")


def _check_with(parser: argparse.ArgumentParser, parse_args: Optional[Callable]):
    """check(argv) -> the parser's one-line complaint about a job's arguments, or None."""
    def check(argv):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stderr(buf):
                (parse_args or parser.parse_args)([*argv, "--out", "x"])
        except SystemExit as e:
            if e.code:
                lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
                msg = lines[-1] if lines else "bad arguments"
                return re.sub(r"^[\w.]+: error: ", "", msg)
        return None

    return check


def run_manifest(manifest, out, options: dict, *, check=None, run_one=None, worker_command=None, shard_of=None,
                 ray=None, workers=None, threads=None, timeout=None, stream=None) -> tuple:
    """Run (or resume) a manifest; returns (exit code, summary dict).  Raises InputError on a bad manifest."""
    t0 = time.time()
    stream = stream or sys.stdout
    jobs = parse_manifest(manifest, options, check)
    if shard_of is not None:
        jobs = shard(jobs, *shard_of)
    if threads is not None and threads < 1:
        raise InputError("--job-threads", f"must be at least 1, got {threads}")
    if workers is not None and workers < 1:
        raise InputError("--workers", f"must be at least 1, got {workers}")
    if timeout is not None and timeout <= 0:
        raise InputError("--job-timeout", f"must be positive, got {timeout}")
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    todo, results = [], {}
    for j in jobs:
        if is_finished(out, j):
            results[j.name] = JobResult(j.name, "skipped")
        else:
            todo.append(j)
    progress = Progress(len(jobs), stream=stream)
    progress.skipped = len(jobs) - len(todo)
    where = "" if shard_of is None else f" (shard {shard_of[0]}/{shard_of[1]})"
    print(f"[manifest] {len(jobs)} jobs{where}: {len(todo)} to run, {progress.skipped} finished before -> {out}",
          file=stream, flush=True)
    if todo:
        if ray:
            ran = run_ray(todo, out, ray, worker_command() if callable(worker_command) else worker_command,
                          workers, threads, timeout, progress)
        elif timeout is not None:
            ran = run_sequential(todo, out, worker_command=worker_command() if callable(worker_command)
                                 else worker_command, timeout=timeout, threads=threads, progress=progress)
        else:
            ran = run_sequential(todo, out, run_one=run_one, threads=threads, progress=progress)
        results.update({r.name: r for r in ran})
    ordered = [results[j.name] for j in jobs]
    summ = summary(ordered, time.time() - t0, str(manifest), shard_of)
    path = summary_path(out, shard_of)
    atomic_write_json(path, summ)
    print(table(ordered), file=stream)
    c = summ["counts"]
    print(f"[manifest] {c['ok']} ok, {c['failed']} failed, {c['skipped']} skipped in {_hms(summ['wall_seconds'])}"
          f" -> {path}" + (f"; failed: {', '.join(summ['failed'])}" if c["failed"] else ""), file=stream, flush=True)
    return (1 if c["failed"] else 0), summ


def main(args, parser: argparse.ArgumentParser, run_one: Callable, worker_command: Callable,
         parse_args: Optional[Callable] = None) -> int:
    """batch.py --manifest: exit 0 when every job is ok, 1 when any failed, 2 on a bad manifest or option."""
    try:
        shard_of = parse_shard(args.shard) if args.shard else None
        rc, _ = run_manifest(args.manifest, args.out, job_options(parser), check=_check_with(parser, parse_args),
                             run_one=run_one, worker_command=worker_command, shard_of=shard_of, ray=args.ray,
                             workers=args.workers, threads=args.job_threads, timeout=args.job_timeout)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return rc


__all__ = ["ManifestJob", "JobResult", "job_options", "job_argv", "parse_manifest", "parse_shard", "shard",
           "is_finished", "run_sequential", "run_ray", "run_manifest", "summary", "table", "main"]
