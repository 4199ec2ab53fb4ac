"""hew batch: jobs files read and checked against the single commands' options, and a local Ray
cluster of 2 CPUs running tiny fits and a tiny-model generate whose run folders equal the single
command's (a fit's worker killed mid-job, the generate resumed from an interrupted run), a bad
mesh reported at the end with a non-zero exit, and a rerun skipping the finished jobs."""

import csv
import json
import os
import shutil
import signal
import tempfile
import threading
import time

import numpy as np
import pytest
import trimesh

from hew import batch
from hew.cli import main
from hew.mesh.io import read_image, read_obj

pytest.importorskip("ray", reason="hew batch needs the batch extra (pip install -e .[batch])")

FIT = {"steps": 3, "resolution": 24, "views_per_step": 2, "no_turntable": True,
       "no_detect_landmarks": True}


def _scene(tmp_path, rng):
    """A small template and two scans of it, moved and stretched (random, seeded per test)."""
    s = trimesh.creation.icosphere(1)
    v, f = np.asarray(s.vertices) * [1.0, 1.4, 0.8], np.asarray(s.faces)
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "template.obj")
    scans = []
    for i in range(2):
        scan = tmp_path / f"scan_{i}.ply"
        moved = v * rng.uniform(0.85, 1.15, 3) * rng.uniform(2, 4) + rng.normal(size=3)
        trimesh.Trimesh(moved, f, process=False).export(scan)
        scans.append(str(scan))
    trimesh.PointCloud(v).export(tmp_path / "cloud.ply")  # not a mesh: the failing job
    return str(tmp_path / "template.obj"), scans, str(tmp_path / "cloud.ply")


def _fit_argv(options: dict) -> list[str]:
    argv = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        argv += [flag] if value is True else [flag, str(value)]
    return argv


def _comparable(run) -> dict:
    m = json.loads((run / "metrics.json").read_text())
    m.pop("timings")
    return m


@pytest.fixture
def ray_temp():
    # Ray's unix sockets must fit in 107 bytes: a short folder of this test's own
    path = tempfile.mkdtemp(prefix="hewray", dir="/tmp")
    yield path
    import ray

    assert not ray.is_initialized()
    shutil.rmtree(path, ignore_errors=True)


def _descendants(pid: int) -> list[int]:
    """Live (not zombie) processes below ``pid``: the local Ray cluster's, while it runs."""
    parent = {}
    for entry in filter(str.isdigit, os.listdir("/proc")):
        try:
            stat = open(f"/proc/{entry}/stat").read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if stat[0] != "Z":
            parent[int(entry)] = int(stat[1])
    found, frontier = [], {pid}
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier}
        found += sorted(frontier)
    return found


def _kill_the_worker_writing(log: str, out, killed: list) -> None:
    """SIGKILL the Ray worker that holds ``log`` open (its job under way), once; records
    (pid, whether the job's run folder existed then, its command line)."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not killed:
        for pid in _descendants(os.getpid()):
            try:
                fds = os.listdir(f"/proc/{pid}/fd")
                if any(os.readlink(f"/proc/{pid}/fd/{fd}") == log for fd in fds):
                    done = out.exists()
                    title = open(f"/proc/{pid}/cmdline", "rb").read()
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, done, title))
                    return
            except OSError:
                continue
        time.sleep(0.02)


def _interrupted_generate(argv: list[str]) -> None:
    """``hew generate ARGV`` stopped by Ctrl-C after step 2: a checkpoint in <out>.partial."""
    from hew import generate as P
    from hew.cli import _generate_config, build_parser

    args = build_parser().parse_args(argv)

    def stop(step, record, pipe):
        if step == 2:
            raise KeyboardInterrupt

    cfg = _generate_config(args, "paper", args.out, prompt=args.prompt)
    with pytest.raises(KeyboardInterrupt):
        P.generate(args.prompt, args.out, cfg, progress=False, callback=stop)


def test_batch_equals_the_single_commands_resumes_and_reports_a_bad_mesh(
        tmp_path, rng, capsys, ray_temp):
    from tiny_models import build_tiny_models

    template, scans, cloud = _scene(tmp_path, rng)
    models = build_tiny_models(tmp_path / "tiny")
    goblin = {"prompt": "a goblin", "sd_model": models["base"], "vae": models["vae"],
              "controlnet": models["controlnet"], "steps": 4, "resolution": 48,
              "texture_size": 32, "device": "cpu", "checkpoint_every": 2,
              "seed": int(rng.integers(0, 1000)), "no_turntable": True,
              "set": ["preview_resolution=32", "turntable_resolution=32"]}
    goblin_job = batch.Job("goblin", "generate", goblin, "test")
    assert main(batch.job_argv(goblin_job, tmp_path / "single_goblin")) == 0
    seeds = [int(s) for s in rng.integers(0, 1000, 2)]
    singles = []
    for i, scan in enumerate(scans):
        single = tmp_path / f"single_{i}"
        argv = ["fit", "--target", scan, "--template", template, "--seed", str(seeds[i]),
                *_fit_argv(FIT), "--out", str(single), "--quiet"]
        assert main(argv) == 0
        singles.append(single)
    jobs = tmp_path / "jobs.jsonl"
    lines = [{"kind": "fit", "name": f"scan_{i}", "target": scan, "template": template,
              "seed": seeds[i], **FIT} for i, scan in enumerate(scans)]
    lines.insert(1, {"kind": "fit", "name": "cloud", "target": cloud, "template": template,
                     **FIT})
    lines.append({"kind": "generate", "name": "goblin", **goblin})
    jobs.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    out = tmp_path / "batch"
    # the generate job was interrupted in an earlier batch: this one resumes it
    _interrupted_generate(batch.job_argv(goblin_job, out / "goblin"))
    assert (out / "goblin.partial" / "checkpoints").is_dir()
    args = ["batch", str(jobs), "--out", str(out), "--num-cpus", "2", "--ray-temp-dir",
            ray_temp]
    capsys.readouterr()
    # the worker running scan_0 is killed mid-job: the job is retried and loses nothing
    killed: list = []
    killer = threading.Thread(target=_kill_the_worker_writing,
                              args=(str(out / "logs" / "scan_0.log"), out / "scan_0", killed))
    killer.start()
    assert main(args) == 1  # the point cloud fails; the two fits finish all the same
    killer.join()
    assert killed and killed[0][1] is False, killed  # killed before its run was finished
    # hew.run.outputs knows a live writer of a run folder by "hew" in its command line
    assert b"hew" in killed[0][2], killed
    captured = capsys.readouterr()
    assert "cloud: failed:" in captured.out and "is a point cloud" in captured.out
    assert "1 job(s) failed: cloud" in captured.err and "Traceback" not in captured.err
    summary = {r["job"]: r for r in json.loads((out / "summary.json").read_text())}
    assert [summary[n]["status"] for n in ("scan_0", "cloud", "scan_1")] == \
        ["finished", "failed", "finished"]
    assert "is a point cloud" in summary["cloud"]["error"]
    assert summary["cloud"]["attempts"] == 1  # a bad input is not retried
    assert summary["scan_0"]["attempts"] == 2 and "scan_0: crashed" in captured.out
    for i, single in enumerate(singles):
        run = out / f"scan_{i}"
        assert (run / "hew_run.json").is_file() and not (out / f"scan_{i}.partial").exists()
        assert sorted(p.name for p in run.iterdir()) == sorted(p.name for p in single.iterdir())
        assert _comparable(run) == _comparable(single)
        np.testing.assert_array_equal(read_obj(run / "avatar.obj")["vertices"],
                                      read_obj(single / "avatar.obj")["vertices"])
        assert summary[f"scan_{i}"]["chamfer_relative"] == \
            _comparable(single)["chamfer"]["relative"]
        assert summary[f"scan_{i}"]["device"].endswith(":cpu")
    assert not (out / "cloud").exists()
    assert "goblin: resumed" in captured.out and summary["goblin"]["status"] == "finished"
    assert _comparable(out / "goblin") == _comparable(tmp_path / "single_goblin")
    np.testing.assert_array_equal(read_obj(out / "goblin" / "avatar.obj")["vertices"],
                                  read_obj(tmp_path / "single_goblin" / "avatar.obj")["vertices"])
    np.testing.assert_array_equal(read_image(out / "goblin" / "albedo.png"),
                                  read_image(tmp_path / "single_goblin" / "albedo.png"))
    assert _descendants(os.getpid()) == []  # Ray's processes ended with the batch

    # a rerun skips the finished runs (untouched) and tries the failing one again
    mtime = (out / "scan_0" / "hew_run.json").stat().st_mtime_ns
    assert main(args) == 1
    text = capsys.readouterr().out
    assert "scan_0: skipped" in text and "scan_1: skipped" in text and "cloud: failed" in text
    assert "goblin: skipped" in text
    assert (out / "scan_0" / "hew_run.json").stat().st_mtime_ns == mtime
    with open(out / "summary.csv", newline="") as fh:
        rows = {r["job"]: r for r in csv.DictReader(fh)}
    assert [rows[n]["status"] for n in ("scan_0", "cloud", "scan_1")] == \
        ["skipped", "failed", "skipped"]
    assert float(rows["scan_1"]["chamfer_relative"]) == \
        pytest.approx(_comparable(singles[1])["chamfer"]["relative"])
    assert _descendants(os.getpid()) == []  # Ray's processes ended with the batch


def test_jobs_files_in_yaml_csv_and_jsonl_read_alike(tmp_path, rng):
    steps, seed = (int(x) for x in rng.integers(1, 500, 2))
    (tmp_path / "jobs.yaml").write_text(
        f"- {{kind: fit, name: a, target: scan.ply, steps: {steps}, seed: {seed}, "
        "no_turntable: true}\n- {kind: generate, prompt: a goblin, set: [lr_j=0.02, "
        "sds_config.guidance_scale=50]}\n")
    (tmp_path / "jobs.csv").write_text(
        f"kind,name,target,steps,seed,no-turntable,prompt,set\nfit,a,scan.ply,{steps},{seed},"
        "true,,\ngenerate,,,,,,a goblin,\"[lr_j=0.02, sds_config.guidance_scale=50]\"\n")
    (tmp_path / "jobs.jsonl").write_text(
        json.dumps({"kind": "fit", "name": "a", "target": "scan.ply", "steps": steps,
                    "seed": seed, "no_turntable": True}) + "\n\n"
        + json.dumps({"kind": "generate", "prompt": "a goblin",
                      "set": ["lr_j=0.02", "sds_config.guidance_scale=50"]}) + "\n")
    read = {s: batch.read_jobs(tmp_path / f"jobs.{s}") for s in ("yaml", "csv", "jsonl")}
    argvs = {s: [batch.job_argv(j, tmp_path / "o" / j.name) for j in jobs]
             for s, jobs in read.items()}
    assert argvs["yaml"] == argvs["csv"] == argvs["jsonl"]
    assert [j.name for j in read["yaml"]] == ["a", "job_002"]
    assert "--name" not in argvs["yaml"][0]  # the name is the run folder, not an option
    assert argvs["yaml"][0][argvs["yaml"][0].index("--steps") + 1] == str(steps)
    assert argvs["yaml"][1][:2] == ["generate", "a goblin"]
    assert argvs["yaml"][1].count("--set") == 2


@pytest.mark.parametrize("case,line,words", [
    ("kind", {"kind": "paint"}, "give one of generate, fit, edit, texture"),
    ("option", {"kind": "fit", "target": "x.ply", "stepz": 3}, "unrecognized arguments"),
    ("value", {"kind": "fit", "target": "x.ply", "steps": "many"}, "invalid int value"),
    ("reserved", {"kind": "fit", "target": "x.ply", "out": "elsewhere"}, "set by hew batch"),
    ("name", {"kind": "fit", "target": "x.ply", "name": "../up"}, "not a plain folder name"),
    ("row", ["fit"], "a job must be a mapping"),
    ("set_flat", {"kind": "generate", "prompt": "x", "set": ["lr_jj=0.1"]},
     "unknown setting lr_jj; valid settings: prompt, "),
    ("set_dotted", {"kind": "generate", "prompt": "x", "set": ["deformation.lr_jj=0.1"]},
     "unknown setting deformation.lr_jj; valid settings: prompt, "),
])
def test_bad_jobs_are_refused_before_ray_starts(tmp_path, case, line, words):
    jobs = tmp_path / "jobs.jsonl"
    jobs.write_text(json.dumps({"kind": "fit", "target": "y.ply"}) + "\n" + json.dumps(line))
    with pytest.raises(batch.BatchError, match="jobs.jsonl, line 2") as info:
        batch.read_jobs(jobs)
    assert words in str(info.value)


def test_duplicate_names_and_empty_files_are_refused(tmp_path):
    jobs = tmp_path / "jobs.yaml"
    jobs.write_text("- {kind: fit, name: a, target: x.ply}\n- {kind: fit, name: a, "
                    "target: y.ply}\n")
    with pytest.raises(batch.BatchError, match="job 2: name 'a' is used by an earlier job"):
        batch.read_jobs(jobs)
    jobs.write_text("[]\n")
    with pytest.raises(batch.BatchError, match="holds no jobs"):
        batch.read_jobs(jobs)


def test_cli_refuses_a_bad_jobs_file_or_out_before_ray_starts(tmp_path, capsys, rng):
    import ray

    jobs = tmp_path / "jobs.csv"
    steps = int(rng.integers(2, 50))
    jobs.write_text(f"kind,target,steps\nfit,x.ply,{steps}\nfit,y.ply,{steps},extra\n")
    out = tmp_path / "out"
    assert main(["batch", str(jobs), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "jobs.csv, line 3: more cells than the header has columns" in err, err
    assert "Traceback" not in err and not out.exists() and not ray.is_initialized()
    jobs.write_text(f"kind,target,steps\nfit,x.ply,{steps}\n")
    out.write_text("a file")
    assert main(["batch", str(jobs), "--out", str(out)]) == 1
    assert "is a file: give the folder" in capsys.readouterr().err
    assert not ray.is_initialized()


def test_generate_jobs_on_one_worker_load_the_guidance_once(tmp_path, rng, capsys, ray_temp):
    """Three tiny-model generate jobs on a cluster of one CPU: one worker runs them all, loads
    the weights once, and each run equals its single command (other prompt, other seed)."""
    from tiny_models import build_tiny_models

    models = build_tiny_models(tmp_path / "tiny")
    prompts = ["a goblin", "an elf", "the ogre"]
    seeds = [int(s) for s in rng.choice(1000, 3, replace=False)]
    jobs = []
    for i, (prompt, seed) in enumerate(zip(prompts, seeds, strict=True)):
        options = {"prompt": prompt, "sd_model": models["base"], "vae": models["vae"],
                   "controlnet": models["controlnet"], "steps": 2, "resolution": 32,
                   "texture_size": 16, "device": "cpu", "seed": seed, "no_turntable": True,
                   "set": ["preview_resolution=16", "turntable_resolution=16"]}
        jobs.append({"kind": "generate", "name": f"head_{i}", **options})
        single = batch.job_argv(batch.Job(f"head_{i}", "generate", options, "test"),
                                tmp_path / f"single_{i}")
        assert main(single) == 0
    path = tmp_path / "jobs.jsonl"
    path.write_text("".join(json.dumps(job) + "\n" for job in jobs))
    out = tmp_path / "batch"
    capsys.readouterr()
    assert main(["batch", str(path), "--out", str(out), "--num-cpus", "1", "--ray-temp-dir",
                 ray_temp]) == 0
    captured = capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert [r["status"] for r in summary] == ["finished"] * 3
    assert len({r["worker"] for r in summary}) == 1, summary  # one worker ran all three
    # the worker's count of loads from disk after each job: the first loaded, the rest reused
    assert [r["guidance_loads"] for r in summary] == [1, 1, 1], summary
    assert "hew batch: 100%" in captured.err and "3/3" in captured.err  # the batch's bar
    for i in range(3):
        run, single = out / f"head_{i}", tmp_path / f"single_{i}"
        assert _comparable(run) == _comparable(single)
        np.testing.assert_array_equal(read_obj(run / "avatar.obj")["vertices"],
                                      read_obj(single / "avatar.obj")["vertices"])
        np.testing.assert_array_equal(read_image(run / "albedo.png"),
                                      read_image(single / "albedo.png"))
    # differing seeds and prompts made differing heads: the equality above is not vacuous
    assert not np.array_equal(read_image(out / "head_0" / "albedo.png"),
                              read_image(out / "head_1" / "albedo.png"))
    assert _descendants(os.getpid()) == []
