"""hew batch against the same fits one after another, side by side in one run.

    python bench/batch.py --fits 4 --workers 2 --steps 30 --resolution 64

Writes a template (an icosphere, 642 vertices) and ``--fits`` scans of it (stretched, moved),
then times (1) ``hew fit`` on each scan one after another, each its own process as a user runs
them, and (2) one ``hew batch`` process with a local Ray cluster of ``--workers`` CPUs running
the same jobs; and (3) Ray's start-up alone (``ray.init`` + ``ray.shutdown`` of a local cluster
of that size). Prints JSON; ``--json PATH`` also writes it there. Both use the environment as
given (thread counts: Ray gives each one-CPU task ``OMP_NUM_THREADS=1``).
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

import numpy as np
import trimesh


def _scene(folder: Path, fits: int, seed: int) -> tuple[str, list[str]]:
    rng = np.random.default_rng(seed)
    s = trimesh.creation.icosphere(3)
    v, f = np.asarray(s.vertices) * [1.0, 1.4, 0.8], np.asarray(s.faces)
    trimesh.Trimesh(v, f, process=False).export(folder / "template.obj")
    scans = []
    for i in range(fits):
        scan = folder / f"scan_{i}.ply"
        trimesh.Trimesh(v * rng.uniform(0.85, 1.15, 3) * 3 + rng.normal(size=3), f,
                        process=False).export(scan)
        scans.append(str(scan))
    return str(folder / "template.obj"), scans


def _timed(argv: list[str], checkout: str | None = None) -> float:
    """Seconds of one ``hew ARGV`` process, from ``checkout``'s hew where given (run from
    there, its hew first on the path; Ray's local workers inherit the environment)."""
    env, cwd = None, None
    if checkout is not None:
        cwd = os.path.abspath(checkout)
        env = dict(os.environ, PYTHONPATH=cwd + os.pathsep + os.environ.get("PYTHONPATH", ""))
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "hew", *argv], check=True, stdout=subprocess.DEVNULL,
                   env=env, cwd=cwd)
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--fits", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--resolution", type=int, default=64)
    p.add_argument("--json", help="also write the result here")
    p.add_argument("--checkout", action="append", default=[], metavar="DIR",
                   help="also time the batch from this checkout of hew (another commit), in "
                   "the same run")
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="hewbench") as tmp:
        folder = Path(tmp)
        template, scans = _scene(folder, a.fits, 0)
        options = ["--template", template, "--steps", str(a.steps), "--resolution",
                   str(a.resolution), "--no-turntable", "--no-detect-landmarks"]
        # one fit first so both sides find Warp's kernels compiled (on disk, ~/.cache/warp)
        _timed(["fit", "--target", scans[0], *options, "--out", str(folder / "warm"),
                "--quiet"])
        serial = [_timed(["fit", "--target", scan, *options, "--out", str(folder / f"one_{i}"),
                          "--quiet"]) for i, scan in enumerate(scans)]
        jobs = folder / "jobs.jsonl"
        jobs.write_text("".join(json.dumps({
            "kind": "fit", "name": f"fit_{i}", "target": scan, "template": template,
            "steps": a.steps, "resolution": a.resolution, "no_turntable": True,
            "no_detect_landmarks": True}) + "\n" for i, scan in enumerate(scans)))
        ray_tmp = tempfile.mkdtemp(prefix="hewray", dir="/tmp")
        batch = _timed(["batch", str(jobs), "--out", str(folder / "batch"), "--num-cpus",
                        str(a.workers), "--ray-temp-dir", ray_tmp, "--quiet"])
        rows = json.loads((folder / "batch" / "summary.json").read_text())
        others = {}
        for k, checkout in enumerate(a.checkout):  # the same batch from other checkouts
            seconds = _timed(["batch", str(jobs), "--out", str(folder / f"batch_{k}"),
                              "--num-cpus", str(a.workers), "--ray-temp-dir", ray_tmp],
                             checkout)
            others[checkout] = {"batch_total": round(seconds, 2),
                                "ratio": round(seconds / sum(serial), 3)}
        import ray

        start = time.perf_counter()
        ray.init(num_cpus=a.workers, include_dashboard=False, _node_ip_address="127.0.0.1",
                 _temp_dir=ray_tmp, logging_level="WARNING")
        ray.shutdown()
        startup = time.perf_counter() - start
        shutil.rmtree(ray_tmp, ignore_errors=True)
    result = {
        "fits": a.fits, "workers": a.workers, "steps": a.steps, "resolution": a.resolution,
        "template_vertices": 642,
        "one_after_another_seconds": [round(t, 2) for t in serial],
        "one_after_another_total": round(sum(serial), 2),
        "batch_total": round(batch, 2),
        "batch_job_seconds": [r["wall_seconds"] for r in rows],
        "ratio": round(batch / sum(serial), 3),
        "ray_start_and_shutdown_seconds": round(startup, 2),
    }
    if others:
        result["checkouts"] = others
    print(json.dumps(result, indent=2))
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
