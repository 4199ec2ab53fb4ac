"""Where the fit step's time goes, this tree beside another commit, in numbers that a loaded
machine does not change: per step, the Python calls (cProfile counts), the torch operators
(``torch.profiler`` counts), the Warp launches by kernel and the Warp arrays created; then the
per-step wall and main-thread CPU time of two warm processes (one per tree) that take turns
block by block, so both see the same load (``bench/iteration.py`` gives the headline numbers).

    python bench/fit_step_profile.py --checkout 9e0ca90 [--steps 10] [--blocks 6] [--threads N]

The step is ``bench/iteration.py``'s: ``hew.fit.fit_views`` of the built-in MakeHuman head on
the demo character, the fit's defaults, 4 views of 128² per step, on the CPU. Counts are those
of a ``5 + steps``-step fit less those of a 5-step fit (set-up cancels; both contain the same
penetration refreshes), divided by ``steps``. ``--threads N`` sets torch's intra-op threads in
both workers (1 takes the other core's contention out of the CPU times).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setup(threads: int | None):
    """The fit's template, reference views and config (bench/iteration.py's problem)."""
    import dataclasses

    import torch
    from iteration import demo_fit_problem

    from hew import fit

    if threads:
        torch.set_num_threads(threads)
    template, reference, cfg = demo_fit_problem(steps=2)

    def run(steps: int, **kwargs):
        return fit.fit_views(template, reference, dataclasses.replace(cfg, steps=steps),
                             progress=False, **kwargs)

    return run


def _counts(run, steps: int) -> dict:
    """Everything counted in a ``steps``-step fit: Python calls per function, torch operators,
    Warp launches per kernel, Warp arrays created."""
    import cProfile
    import pstats

    import warp as wp
    from torch.profiler import ProfilerActivity, profile

    launches: collections.Counter = collections.Counter()
    arrays = [0]
    launch, init = wp.launch, wp.array.__init__

    def counting_launch(kernel, *args, **kwargs):
        launches[getattr(kernel, "key", str(kernel))] += 1
        return launch(kernel, *args, **kwargs)

    def counting_init(self, *args, **kwargs):
        arrays[0] += 1
        init(self, *args, **kwargs)

    wp.launch, wp.array.__init__ = counting_launch, counting_init
    prof = cProfile.Profile()
    try:
        with profile(activities=[ProfilerActivity.CPU]) as ops:
            prof.enable()
            run(steps)
            prof.disable()
    finally:
        wp.launch, wp.array.__init__ = launch, init
    calls: dict[str, int] = {}
    here = (os.getcwd(), str(ROOT))
    for (file, _line, name), (_, ncalls, *_rest) in pstats.Stats(prof).stats.items():
        # the same function under the same name in both trees: paths relative to the tree,
        # no object addresses
        for top in here:
            file = os.path.relpath(file, top) if file.startswith(top + os.sep) else file
        where = file.split("site-packages/")[-1]
        key = re.sub(r" at 0x[0-9a-f]+", "", f"{where}:{name}")
        calls[key] = calls.get(key, 0) + ncalls
    return {"calls": calls, "ops": {e.key: e.count for e in ops.key_averages()},
            "launches": dict(launches), "arrays": arrays[0]}


def _worker(args: argparse.Namespace) -> int:
    """In the tree at the working directory: answers "count" and "time" lines on stdin with
    one JSON line each."""
    sys.path.insert(0, os.getcwd())
    import hew
    import hew_kernels

    run = _setup(args.threads)
    print(json.dumps({"imported": [str(Path(next(iter(m.__path__))).resolve())
                                   for m in (hew, hew_kernels)]}), flush=True)
    for line in sys.stdin:
        if line.strip() == "count":
            a, b = _counts(run, 5), _counts(run, 5 + args.steps)

            def per_step(x: dict, y: dict) -> dict:
                keys = set(x) | set(y)
                d = {k: (y.get(k, 0) - x.get(k, 0)) / args.steps for k in keys}
                return {k: v for k, v in d.items() if v}

            out = {k: per_step(a[k], b[k]) for k in ("calls", "ops", "launches")}
            out["arrays"] = (b["arrays"] - a["arrays"]) / args.steps
        else:
            # gradient_hook runs once per step at the same point: the step times between calls
            stamps: list[tuple[float, float]] = []

            def stamp(step: int, params: dict, stamps: list = stamps) -> None:
                stamps.append((time.perf_counter(), time.thread_time()))

            run(args.steps + 1, gradient_hook=stamp)
            out = {"wall": [1e3 * (q[0] - p[0]) for p, q in zip(stamps, stamps[1:], strict=False)],
                   "cpu": [1e3 * (q[1] - p[1]) for p, q in zip(stamps, stamps[1:], strict=False)]}
        print(json.dumps(out), flush=True)
    return 0


def _differences(name_a: str, a: dict, name_b: str, b: dict, limit: int) -> list[str]:
    rows = [(b.get(k, 0) - a.get(k, 0), k) for k in set(a) | set(b)
            if abs(b.get(k, 0) - a.get(k, 0)) > 1e-9]
    rows.sort(key=lambda r: (-abs(r[0]), r[1]))
    lines = [f"    {a.get(k, 0):8.1f} {b.get(k, 0):8.1f}  {k}" for _, k in rows[:limit]]
    if len(rows) > limit:
        lines.append(f"    ... {len(rows) - limit} more")
    return lines


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkout", default="main", help="the commit to compare with (main)")
    p.add_argument("--steps", type=int, default=10, help="steps per count and per timed block")
    p.add_argument("--blocks", type=int, default=6, help="timed blocks of each tree (0: none)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--limit", type=int, default=25, help="differing rows listed per table")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return _worker(args)

    sys.path.insert(0, str(Path(__file__).parent))
    from iteration import _tree  # bench/iteration.py's extraction of a commit

    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", args.checkout],
                            check=True, capture_output=True, text=True).stdout.strip()
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                          check=True, capture_output=True, text=True).stdout.strip()
    with tempfile.TemporaryDirectory(prefix="hew_fit_step_profile_") as tmp:
        trees = {f"this tree ({head})": ROOT, f"{args.checkout} ({commit})":
                 _tree(args.checkout, Path(tmp) / "tree")}
        worker = [sys.executable, str(Path(__file__).resolve()), "--worker", "--steps",
                  str(args.steps)] + ([] if args.threads is None else
                                      ["--threads", str(args.threads)])
        procs = {}
        for name, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": os.pathsep.join(
                p for p in (str(tree), os.environ.get("PYTHONPATH")) if p)}
            procs[name] = subprocess.Popen(worker, cwd=tree, env=env, text=True,
                                           stdin=subprocess.PIPE, stdout=subprocess.PIPE)

        def ask(name: str, what: str) -> dict:
            proc = procs[name]
            proc.stdin.write(what + "\n")
            proc.stdin.flush()
            line = proc.stdout.readline()
            if not line:
                raise SystemExit(f"the worker of {name} ended (its stderr is above)")
            return json.loads(line)

        for name, proc in procs.items():
            line = proc.stdout.readline()
            if not line:
                raise SystemExit(f"the worker of {name} did not start (its stderr is above)")
            for folder in json.loads(line)["imported"]:  # the tree's own code runs
                if not Path(folder).is_relative_to(trees[name].resolve()):
                    raise SystemExit(f"{name} imported {folder}, not its own tree")
        (here, there) = trees
        counts = {name: ask(name, "count") for name in trees}
        timed = {name: {"wall": [], "cpu": []} for name in trees}
        for k in range(args.blocks):  # ABBA: neither tree always goes first
            for name in (here, there) if k % 2 == 0 else (there, here):
                row = ask(name, "time")
                timed[name]["wall"] += row["wall"]
                timed[name]["cpu"] += row["cpu"]
        for proc in procs.values():
            proc.stdin.close()
            proc.wait()

    a, b = counts[there], counts[here]
    print(f"fit step per step, {there} | {here} (counts over {args.steps} steps)")
    print(f"  Python calls {sum(a['calls'].values()):.1f} | {sum(b['calls'].values()):.1f}; "
          f"torch operators {sum(a['ops'].values()):.1f} | {sum(b['ops'].values()):.1f}; "
          f"Warp launches {sum(a['launches'].values()):.1f} | "
          f"{sum(b['launches'].values()):.1f}; Warp arrays created {a['arrays']:.1f} | "
          f"{b['arrays']:.1f}")
    for title, key in (("Warp launches by kernel", "launches"), ("torch operators", "ops"),
                       ("Python calls", "calls")):
        lines = _differences(there, a[key], here, b[key], args.limit)
        print(f"  {title} that differ:" + ("" if lines else " none"))
        for line in lines:
            print(line)
    if args.blocks:
        print(f"timed: {args.blocks} blocks of {args.steps} steps per tree, alternating; "
              f"torch threads {args.threads or 'default'}; load average "
              f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        for name, t in timed.items():
            print(f"  {name:24s} wall median {statistics.median(t['wall']):7.1f}, fastest "
                  f"{min(t['wall']):7.1f} ms; main-thread CPU median "
                  f"{statistics.median(t['cpu']):6.1f}, least {min(t['cpu']):6.1f} ms "
                  f"(of {len(t['wall'])} steps)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
