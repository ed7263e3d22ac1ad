"""batch.py --manifest: parsing and its errors, sharding, resume records, per-job processes with a time limit,
and whole runs of three tiny jobs (one broken) in this process and on a local Ray instance (loopback)."""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "demo"
sys.path.insert(0, str(ROOT))

import batch  # noqa: E402
from animamimic_addon import manifest as mf  # noqa: E402
from animamimic_addon.errors import InputError  # noqa: E402

OPTIONS = mf.job_options(batch.build_parser())
TINY = (ROOT / "tests" / "tiny.toml").read_text()  # the tiny run of the robustness suite


def have(mod: str) -> bool:
    try:
        __import__(mod)
    except ImportError:
        return False
    return True


def write_manifest(path: Path, *jobs) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(j) + "\n" for j in jobs))
    return path


def parse(tmp_path, *jobs, check=None):
    return mf.parse_manifest(write_manifest(tmp_path / "jobs.jsonl", *jobs), OPTIONS, check)


# ------------------------------------------------------------------ parsing (no bpy)

def test_every_batch_option_is_a_key_but_the_run_wide_ones():
    for key in ("mesh", "object", "scene", "frames", "camera", "rig", "rig-file", "preset", "stage2", "config", "set",
                "no-export", "iterations", "demo"):
        assert key in OPTIONS, key
    assert OPTIONS["set"] == "list" and OPTIONS["no-export"] == "flag" and OPTIONS["frames"] == "value"
    for key in ("out", "manifest", "shard", "ray", "workers", "job-threads", "job-timeout", "help"):
        assert key not in OPTIONS, key


def test_unknown_key_names_the_closest_valid_one(tmp_path):
    with pytest.raises(InputError) as e:
        parse(tmp_path, {"name": "a", "mesh": "m.glb", "frames": "f"},
              {"name": "b", "mesh": "m.glb", "frame": "f"})
    msg = str(e.value)
    assert "jobs.jsonl line 2" in msg and "'frame'" in msg and "did you mean 'frames'" in msg, msg
    with pytest.raises(InputError, match="did you mean 'rig_file'"):
        parse(tmp_path, {"mesh": "m.glb", "frames": "f", "rigfile": "r.glb"})
    with pytest.raises(InputError, match="belongs to the whole run"):
        parse(tmp_path, {"mesh": "m.glb", "frames": "f", "out": "elsewhere"})


def test_unknown_key_exits_2_with_one_line(tmp_path, capsys):
    m = write_manifest(tmp_path / "jobs.jsonl", {"name": "a", "mesh": "m.glb", "frames": "f", "presett": "quick"})
    rc = batch.main(["--manifest", str(m), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and err.startswith("error: "), err
    assert "did you mean 'preset'" in err and "line 1" in err, err
    assert not (tmp_path / "out").exists()


def test_relative_paths_are_relative_to_the_manifest_folder(tmp_path):
    sub = tmp_path / "deep" / "er"
    absolute = str(tmp_path / "abs" / "frames")
    (job,) = mf.parse_manifest(write_manifest(sub / "jobs.jsonl", {
        "name": "n1", "mesh": "assets/m.glb", "frames": absolute, "camera": "../cam.json", "rig_file": "r.glb",
        "config": "c.toml", "set": ["stage1.iterations=3", "seed=2"], "no_export": True, "debug": False,
        "iterations": 5, "preset": "quick"}), OPTIONS)
    a = list(job.argv)
    val = {a[i]: a[i + 1] for i in range(len(a) - 1) if a[i].startswith("--")}
    assert val["--mesh"] == str(sub.resolve() / "assets/m.glb")
    assert val["--camera"] == str(sub.resolve() / "../cam.json")
    assert val["--rig-file"] == str(sub.resolve() / "r.glb") and val["--config"] == str(sub.resolve() / "c.toml")
    assert val["--frames"] == absolute
    assert a[a.index("--set") + 1:a.index("--set") + 3] == ["stage1.iterations=3", "seed=2"]
    assert "--no-export" in a and "--debug" not in a and val["--iterations"] == "5" and val["--preset"] == "quick"
    assert job.name == "n1" and job.line == 1
    args = batch.parse_args(mf.full_argv(job, tmp_path / "out"))  # batch.py's parser takes it as it is
    assert args.mesh == val["--mesh"] and args.set == ["stage1.iterations=3", "seed=2"] and args.no_export
    assert args.out == str(tmp_path / "out" / "n1")


@pytest.mark.parametrize("job, pattern", [
    ({"mesh": "m.glb", "frames": "f", "set": "seed=2"}, "list of strings"),
    ({"mesh": "m.glb", "frames": "f", "no_export": "yes"}, "switch"),
    ({"mesh": "m.glb", "frames": ["f"]}, "string or a number"),
    ({"name": "../up", "mesh": "m.glb", "frames": "f"}, "plain folder name"),
    ({"name": ".hidden", "mesh": "m.glb", "frames": "f"}, "plain folder name"),
    ({"object": "Cube", "frames": "f"}, "needs 'scene'"),
    ({"mesh": "m.glb", "frames": "f", "preset": "fastest"}, "invalid choice"),
    ({"mesh": "m.glb"}, "--frames is required"),
    ({"mesh": "m.glb", "object": "Cube", "scene": "s.blend", "frames": "f"}, "not allowed with"),
])
def test_bad_jobs_are_one_line_errors_naming_the_line(tmp_path, job, pattern):
    check = mf._check_with(batch.build_parser(), batch.parse_args)
    with pytest.raises(InputError) as e:
        parse(tmp_path, {"name": "ok", "mesh": "m.glb", "frames": "f"}, job, check=check)
    msg = str(e.value)
    assert "line 2" in msg and pattern in msg and "\n" not in msg, msg


def test_manifest_level_errors(tmp_path):
    with pytest.raises(InputError, match="line 2"):
        parse(tmp_path, {"name": "a", "mesh": "m.glb", "frames": "f"}, {"name": "a", "mesh": "n.glb", "frames": "f"})
    (tmp_path / "bad.jsonl").write_text('{"mesh": "m.glb", "frames": "f"}\n[1, 2]\n')
    with pytest.raises(InputError, match="line 2: expected a JSON object"):
        mf.parse_manifest(tmp_path / "bad.jsonl", OPTIONS)
    (tmp_path / "bad.jsonl").write_text('{"mesh": "m.glb",\n')
    with pytest.raises(InputError, match="line 1: not a JSON object"):
        mf.parse_manifest(tmp_path / "bad.jsonl", OPTIONS)
    (tmp_path / "empty.jsonl").write_text("\n# nothing\n")
    with pytest.raises(InputError, match="no jobs"):
        mf.parse_manifest(tmp_path / "empty.jsonl", OPTIONS)
    with pytest.raises(InputError, match="not found"):
        mf.parse_manifest(tmp_path / "missing.jsonl", OPTIONS)


def test_default_names_are_unique_and_comments_skip(tmp_path):
    (tmp_path / "j.jsonl").write_text('# creatures\n{"mesh": "a/wolf.glb", "frames": "f"}\n\n'
                                      '{"mesh": "b/wolf.glb", "frames": "g"}\n')
    jobs = mf.parse_manifest(tmp_path / "j.jsonl", OPTIONS)
    assert [j.name for j in jobs] == ["0001_wolf", "0002_wolf"] and [j.line for j in jobs] == [2, 4]


def test_shard_partition_covers_every_job_exactly_once(tmp_path):
    jobs = parse(tmp_path, *({"name": f"j{k}", "mesh": "m.glb", "frames": "f"} for k in range(11)))
    again = parse(tmp_path, *({"name": f"j{k}", "mesh": "m.glb", "frames": "f"} for k in range(11)))
    for n in range(1, 6):
        parts = [[j.name for j in mf.shard(jobs, i, n)] for i in range(1, n + 1)]
        flat = [x for p in parts for x in p]
        assert sorted(flat) == sorted(j.name for j in jobs) and len(flat) == len(set(flat)) == 11, (n, parts)
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
        assert parts == [[j.name for j in mf.shard(again, i, n)] for i in range(1, n + 1)]  # deterministic
    assert mf.parse_shard("2/3") == (2, 3) and mf.parse_shard(" 1 / 1 ") == (1, 1)
    for bad in ("0/2", "3/2", "1", "a/b", "1/0"):
        with pytest.raises(InputError, match="I/N"):
            mf.parse_shard(bad)


def test_run_wide_options_need_a_manifest(capsys):
    with pytest.raises(SystemExit) as e:
        batch.parse_args(["--mesh", "m.glb", "--frames", "f", "--out", "o", "--shard", "1/2"])
    assert e.value.code == 2 and "need --manifest" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        batch.parse_args(["--manifest", "j.jsonl", "--frames", "f", "--out", "o"])
    assert e.value.code == 2 and "set --frames there" in capsys.readouterr().err


def test_finished_means_an_ok_report_from_the_same_arguments(tmp_path):
    job = mf.ManifestJob("a", 1, ("--mesh", "m.glb", "--frames", "f"))
    assert not mf.is_finished(tmp_path, job)
    mf.start_record(tmp_path, job)
    assert not mf.is_finished(tmp_path, job)  # interrupted: no report yet, so it runs again (and resumes)
    (tmp_path / "a" / "report.json").write_text(json.dumps({"status": "ok"}))
    assert mf.is_finished(tmp_path, job)
    changed = mf.ManifestJob("a", 1, ("--mesh", "m.glb", "--frames", "g"))
    assert not mf.is_finished(tmp_path, changed)  # its arguments changed: run it again
    mf.finish_record(tmp_path, job, mf.JobResult("a", "failed", 1.0, "frames: not found", 2))
    assert (tmp_path / "a" / "error.txt").read_text() == "frames: not found\n"
    mf.start_record(tmp_path, job)
    assert not (tmp_path / "a" / "error.txt").exists()


def test_threads_go_first_in_the_set_list():
    assert mf.with_threads(["--mesh", "m"], 2) == ["--mesh", "m", "--set", "threads=2"]
    assert mf.with_threads(["--set", "threads=4", "--mesh", "m"], 1) == ["--set", "threads=1", "threads=4",
                                                                          "--mesh", "m"]


def test_resources_one_gpu_per_job_or_fixed_cpu_threads():
    cpu = mf.plan_resources(16, 0, None, None)
    assert cpu == {"slots": 16, "threads": 1, "task": {"num_gpus": 0, "num_cpus": 1}}
    assert mf.plan_resources(16, 0, None, 4)["slots"] == 4 and mf.plan_resources(2, 0, 2, 1)["slots"] == 2
    gpu = mf.plan_resources(16, 2, None, None)
    assert gpu == {"slots": 2, "threads": 8, "task": {"num_gpus": 1, "num_cpus": 8}}
    assert mf.plan_resources(16, 4, 8, None)["slots"] == 4  # never more jobs than cards
    init = mf.local_ray_init(mf.plan_resources(2, 0, 2, 1), 0)
    assert init["num_cpus"] == 2 and init["_node_ip_address"] == "127.0.0.1" and not init["include_dashboard"]
    assert init["address"] == "local"


def test_own_process_time_limit_kills_the_job(tmp_path):
    log = tmp_path / "log.txt"
    t0 = time.time()
    r = mf.run_subprocess([sys.executable, "-c", "import time; print('started', flush=True); time.sleep(60)"],
                          str(log), timeout=1.0, threads=1)
    assert r["rc"] == 124 and "timed out after 1 s" in r["error"] and time.time() - t0 < 20
    assert "started" in log.read_text()
    r = mf.run_subprocess([sys.executable, "-c", "import os, sys; print('x'); print(os.environ['OMP_NUM_THREADS']);"
                           "print('error: m.glb: mesh file not found', file=sys.stderr); sys.exit(2)"],
                          str(log), timeout=30, threads=3)
    assert r == {"rc": 2, "error": "m.glb: mesh file not found", "seconds": r["seconds"]}
    assert log.read_text().splitlines()[1] == "3"
    r = mf.run_subprocess([sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGSEGV)"],
                          str(log), timeout=30, threads=1)
    assert r["rc"] < 0 and r["error"] == "killed by signal SIGSEGV"


def test_job_process_dies_with_the_worker_that_started_it(tmp_path):
    """A Ray worker killed (shutdown, lost node) takes its job process with it: no orphaned batch runs."""
    import signal
    import subprocess

    pidfile = tmp_path / "child.pid"
    child = f"import os, time; open({str(pidfile)!r}, 'w').write(str(os.getpid())); time.sleep(120)"
    parent = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); from animamimic_addon import manifest as mf; "
              f"mf.run_subprocess([sys.executable, '-c', {child!r}], {str(tmp_path / 'log.txt')!r}, 300, 1)")
    p = subprocess.Popen([sys.executable, "-c", parent])
    t0 = time.time()
    while not (pidfile.exists() and pidfile.read_text()) and time.time() - t0 < 60:
        time.sleep(0.1)
    pid = int(pidfile.read_text())
    p.send_signal(signal.SIGKILL)
    p.wait()

    def alive():
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        try:  # a zombie not yet reaped by init counts as gone
            return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
        except OSError:
            return False

    t0 = time.time()
    while alive() and time.time() - t0 < 10:
        time.sleep(0.1)
    dead = not alive()
    if not dead:
        os.kill(pid, signal.SIGKILL)
    assert dead


def test_progress_counts_and_eta():
    import io

    buf = io.StringIO()

    def last():
        return buf.getvalue().splitlines()[-1]

    p = mf.Progress(5, slots=2, stream=buf)
    p.skipped = 1
    p.started(4)
    assert "2 running" in last() and "ETA ?" in last()
    p.finished(mf.JobResult("a", "ok", 60.0))
    assert last().endswith("2/5 finished: 1 done, 0 failed, 1 skipped, 2 running, ETA 2m00s"), last()
    p.finished(mf.JobResult("b", "failed", 60.0, "boom", 1))
    assert "b failed: boom" in buf.getvalue() and "1 failed" in last() and "ETA 1m00s" in last(), last()
    p.finished(mf.JobResult("c", "ok", 30.0))
    assert "1 running" in last()


def test_summary_table():
    res = [mf.JobResult("horse", "ok", 12.34), mf.JobResult("x", "failed", 0.5, "frames: not found", 2),
           mf.JobResult("fox", "skipped")]
    s = mf.summary(res, 13.0, "jobs.jsonl", (1, 2))
    assert s["counts"] == {"ok": 1, "failed": 1, "skipped": 1} and s["failed"] == ["x"] and s["shard"] == [1, 2]
    t = mf.table(res).splitlines()
    assert t[0].split() == ["job", "status", "seconds", "error"] and t[1].split() == ["horse", "ok", "12.3"]
    assert t[2].split()[:3] == ["x", "failed", "0.5"] and t[2].endswith("frames: not found")
    assert mf.summary_path(Path("o"), (1, 2)).name == "summary-shard-1-of-2.json"


# ------------------------------------------------------------------ the Ray runner with a small stand-in job program

needs_ray = pytest.mark.skipif(not have("ray"), reason="Ray is not installed (pip install ray==2.61.0: the ray extra)")

# stands in for batch.py: same arguments, same report/exit-code contract; frames 'bad' -> exit 2, 'hang' -> sleeps
JOB_PROGRAM = """
import json, os, sys, time
a = sys.argv[1:]
out, frames = a[a.index("--out") + 1], a[a.index("--frames") + 1]
os.makedirs(out, exist_ok=True)
open(os.path.join(out, "start.txt"), "w").write(repr(time.time()))
if frames.endswith("hang"):
    time.sleep(600)
if frames.endswith("bad"):
    print("error: " + frames + ": not found", file=sys.stderr)
    sys.exit(2)
time.sleep(3)
rep = {"status": "ok", "threads": os.environ["OMP_NUM_THREADS"], "argv": a, "pid": os.getpid()}
json.dump(rep, open(os.path.join(out, "report.json"), "w"))
"""


@needs_ray
def test_ray_runner_parallel_jobs_time_limit_and_errors(tmp_path):
    prog = tmp_path / "job_program.py"
    prog.write_text(JOB_PROGRAM)
    m = write_manifest(tmp_path / "jobs.jsonl", *({"name": n, "mesh": "m.glb", "frames": n} for n in
                                                  ("a", "hang", "bad", "b")))
    out = tmp_path / "out"
    log = __import__("io").StringIO()
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    rc, s = mf.run_manifest(m, out, OPTIONS, worker_command=[sys.executable, str(prog)], ray="auto", workers=2,
                            threads=1, timeout=12, stream=log)
    text = log.getvalue()
    assert rc == 1 and s["counts"] == {"ok": 2, "failed": 2, "skipped": 0} and s["failed"] == ["hang", "bad"], text
    jobs = {j["name"]: j for j in s["jobs"]}
    assert jobs["hang"]["error"] == "timed out after 12 s (job killed)" and jobs["hang"]["rc"] == 124
    assert jobs["bad"]["error"].endswith("bad: not found") and jobs["bad"]["rc"] == 2
    reps = {n: json.loads((out / n / "report.json").read_text()) for n in ("a", "b")}
    assert reps["a"]["pid"] != reps["b"]["pid"] and {r["threads"] for r in reps.values()} == {"1"}
    assert all("threads=1" in r["argv"] for r in reps.values())
    # two at a time: the others ran while 'hang' waited out its limit
    start = {n: float((out / n / "start.txt").read_text()) for n in jobs}
    span = [(start[n], start[n] + jobs[n]["seconds"]) for n in jobs]
    overlap = max(min(e1, e2) - max(s1, s2) for i, (s1, e1) in enumerate(span) for (s2, e2) in span[i + 1:])
    assert overlap > 2.0, (span, text)
    assert (out / "hang" / "error.txt").read_text().startswith("timed out") and "2 running" in text
    # rerun without Ray, each job in its own process under the limit: the two finished ones are skipped
    stamps = {n: (out / n / "report.json").stat().st_mtime_ns for n in ("a", "b")}
    (out / "hang").joinpath("start.txt").unlink()
    rc, s = mf.run_manifest(m, out, OPTIONS, worker_command=[sys.executable, str(prog)], timeout=5, stream=log)
    assert rc == 1 and s["counts"] == {"ok": 0, "failed": 2, "skipped": 2}, log.getvalue()
    assert {n: (out / n / "report.json").stat().st_mtime_ns for n in ("a", "b")} == stamps
    assert (out / "hang" / "start.txt").exists() and s["jobs"][1]["error"] == "timed out after 5 s (job killed)"


# ------------------------------------------------------------------ whole runs (bpy)

needs_bpy = pytest.mark.skipif(not have("bpy"), reason="batch.py needs the bpy module")


@pytest.fixture()
def three_jobs(tmp_path):
    """A manifest of three tiny jobs with relative paths: a mesh file, a .blend + object, and a broken one."""
    d = tmp_path / "in"
    (d / "frames").mkdir(parents=True)
    for p in sorted((DEMO / "frames").glob("*.png"))[:4]:
        shutil.copy(p, d / "frames" / p.name)
    shutil.copy(DEMO / "horse.glb", d / "horse.glb")
    shutil.copy(DEMO / "camera.json", d / "camera.json")
    (d / "tiny.toml").write_text(TINY)
    import bpy

    batch.load_extension_package()
    mesh_obj, _ = batch.import_mesh(bpy, str(d / "horse.glb"), False, InputError)
    mesh_obj.name = "Creature"
    bpy.ops.wm.save_as_mainfile(filepath=str(d / "scene.blend"), check_existing=False)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    common = {"frames": "frames", "camera": "camera.json", "config": "tiny.toml", "stage2": "off", "no_export": True}
    return write_manifest(d / "jobs.jsonl", {"name": "horse", "mesh": "horse.glb", **common},
                          {"name": "broken", "mesh": "horse.glb", **dict(common, frames="no_such_frames")},
                          {"name": "creature", "scene": "scene.blend", "object": "Creature", **common})


def check_first_run(out: Path, rc: int, text: str):
    assert rc == 1, text[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["counts"] == {"ok": 2, "failed": 1, "skipped": 0} and s["failed"] == ["broken"], s
    for name in ("horse", "creature"):
        rep = json.loads((out / name / "report.json").read_text())
        assert rep["status"] == "ok" and (out / name / "result.blend").is_file() and (out / name / "preview").is_dir()
        assert rep["n_frames"] == 4
    err = (out / "broken" / "error.txt").read_text()
    assert err.count("\n") == 1 and "no_such_frames" in err and "not found" in err, err
    assert not (out / "broken" / "report.json").exists()
    assert "broken failed:" in text and "ETA" in text and "2 ok, 1 failed, 0 skipped" in text
    assert json.loads((out / "creature" / "report.json").read_text())["mesh"] == "Creature"


def check_rerun(out: Path, rc: int, text: str, stamps: dict):
    assert rc == 1, text[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["counts"] == {"ok": 0, "failed": 1, "skipped": 2}, s
    assert {n: (out / n / "report.json").stat().st_mtime_ns for n in stamps} == stamps  # not run again
    assert "0 ok, 1 failed, 2 skipped" in text


def stamps_of(out: Path) -> dict:
    return {n: (out / n / "report.json").stat().st_mtime_ns for n in ("horse", "creature")}


@needs_bpy
def test_sequential_three_jobs_one_broken_then_rerun_skips(three_jobs, tmp_path, capfd):
    out = tmp_path / "out"
    rc = batch.main(["--manifest", str(three_jobs), "--out", str(out)])
    o, e = capfd.readouterr()
    check_first_run(out, rc, o + e)
    assert not (out / "horse" / "log.txt").exists()  # ran in this process
    stamps = stamps_of(out)
    rc = batch.main(["--manifest", str(three_jobs), "--out", str(out)])
    o, e = capfd.readouterr()
    check_rerun(out, rc, o + e, stamps)
    # shard 2/2 of the same manifest is only 'broken'
    rc = batch.main(["--manifest", str(three_jobs), "--out", str(out), "--shard", "2/2"])
    o, e = capfd.readouterr()
    s = json.loads((out / "summary-shard-2-of-2.json").read_text())
    assert rc == 1 and [j["name"] for j in s["jobs"]] == ["broken"] and s["shard"] == [2, 2], o + e
    # an interrupted job (its checkpoints there, no report yet) runs again and resumes; shard 1/2 has no failure
    (out / "horse" / "report.json").unlink()
    rc = batch.main(["--manifest", str(three_jobs), "--out", str(out), "--shard", "1/2"])
    o, e = capfd.readouterr()
    s = json.loads((out / "summary-shard-1-of-2.json").read_text())
    assert rc == 0 and [(j["name"], j["status"]) for j in s["jobs"]] == [("horse", "ok"), ("creature", "skipped")]
    assert "rig" in json.loads((out / "horse" / "report.json").read_text())["reports"].get("resumed", []), o + e


@needs_bpy
@needs_ray
@pytest.mark.slow  # about 1 min on an idle 2-core machine, 3 under load (two Ray starts, five batch processes)
def test_ray_three_jobs_one_broken_then_rerun_skips(three_jobs, tmp_path):
    out = tmp_path / "out"
    cmd = ["--manifest", str(three_jobs), "--out", str(out), "--ray", "auto", "--workers", "2", "--job-threads", "1",
           "--job-timeout", "400"]
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    import subprocess

    r = subprocess.run([sys.executable, str(ROOT / "batch.py"), *cmd], capture_output=True, text=True, timeout=900,
                       cwd=str(ROOT), env=env)
    check_first_run(out, r.returncode, r.stdout + r.stderr)
    for name in ("horse", "creature", "broken"):  # each in its own process, its output in its own log
        assert (out / name / "log.txt").is_file()
    assert "2 running" in r.stdout, r.stdout
    stamps = stamps_of(out)
    r = subprocess.run([sys.executable, str(ROOT / "batch.py"), *cmd], capture_output=True, text=True, timeout=900,
                       cwd=str(ROOT), env=env)
    check_rerun(out, r.returncode, r.stdout + r.stderr, stamps)
