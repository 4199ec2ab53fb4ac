"""The fit step of this tree side by side with another commit's, in one run: ``hew.fit.fit_views``
(``GeometryIteration.step`` through ``hew.iteration.fit_iteration``) on the built-in MakeHuman
head against the demo character (the fit's defaults without target landmarks: silhouette,
normal, penetration), 4 views of 128² per step, and ``hew bench`` of each tree (its headline:
from schema hew.bench/2 on, hew generate's geometry step, ``step_ms``; before it, the
Warp-only ``HewIteration``; and its fit-step row, the same in both).

    python bench/iteration.py --checkout main [--device cpu] [--steps 20] [--repeats 3]
        [--no-hew-bench]

``--checkout REF`` is extracted with ``git archive`` into a temporary folder (the Warp kernels
are its own ``kernels/``); every measurement runs in a fresh process of its tree, the two trees
alternating ``--repeats`` times. Prints the median milliseconds per fit step (the optimisation
loop only: ``FitResult.seconds``; the step count includes none of the set-up) and fit steps per
second of each, the median and fastest single step (timed between ``gradient_hook`` calls),
the largest difference between the two trees' fitted vertices, and with
``hew bench`` the median of each tree's headline and fit step (ms).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def demo_fit_problem(steps: int, resolution: int = 128, views_per_step: int = 4,
                     device: str = "cpu"):
    """In the tree on ``sys.path[0]``: the built-in head, the demo character's reference views
    and the fit's config, after a warm-up fit of 2 steps (kernel modules, caches). Reads the
    config through names every compared tree has (flat before the component configs, nested
    after). Returns (template, reference, config)."""
    import dataclasses

    import numpy as np
    import warp as wp

    from hew import fit
    from hew.device import torch_device
    from hew.run.demo import demo_character
    from hew.templates import get_template

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    template = get_template("makehuman")
    character = demo_character(template)
    tv, tf = fit.check_target_mesh(character["vertices"], character["faces"])
    alignment, _ = fit.align_similarity(template.vertices, template.faces, tv, tf, rng=0)
    aligned = alignment.apply(tv)
    cfg = fit.FitConfig(steps=steps, resolution=resolution, views_per_step=views_per_step,
                        device=device)
    cameras = getattr(cfg, "cameras", cfg)  # the camera settings, nested or flat
    cams = fit.head_cameras(np.concatenate([template.vertices, aligned]), cfg.views, 0,
                            cameras.elevation_range, cameras.azimuth_range, cameras.fov,
                            device=torch_device(device))
    reference = fit.render_reference_views(aligned, tf, cams, cfg.resolution)
    fit.fit_views(template, reference, dataclasses.replace(cfg, steps=2), progress=False)
    return template, reference, cfg


def _fit_worker(args: argparse.Namespace) -> int:
    """In the tree on ``sys.path[0]``: ``--steps`` fit steps (after a warm-up fit of 2), their
    ms per step as JSON on stdout, the vertices to ``--vertices-out``."""
    import numpy as np

    from hew import fit

    template, reference, cfg = demo_fit_problem(args.steps, args.resolution,
                                                args.views_per_step, args.device)
    # gradient_hook runs once per step at the same point: the times between its calls are
    # the steps' own (a contended machine's bursts show in a few, not in all)
    stamps: list[float] = []
    result = fit.fit_views(template, reference, cfg, progress=False,
                           gradient_hook=lambda step, params: stamps.append(time.perf_counter()))
    np.save(args.vertices_out, result.vertices)
    import hew
    import hew_kernels

    print(json.dumps({"ms_per_step": result.seconds * 1e3 / args.steps,
                      "step_ms": np.diff(1e3 * np.asarray(stamps)).tolist(),
                      "vertices": len(template.vertices), "faces": len(template.faces),
                      "imported": [str(Path(next(iter(m.__path__))).resolve())
                                   for m in (hew, hew_kernels)]}))
    return 0


def _headline(report: dict) -> tuple[str, float]:
    """What a tree's ``hew bench`` report times as its headline, and its ms."""
    h = report["hew"]
    if report["schema"] == "hew.bench/1":  # before hew generate's step was the headline
        key = "graph_ms" if h.get("graph_ms") else "iteration_ms"
        return f"HewIteration {key}", h[key]
    return f"hew generate's geometry step step_ms, {h['solver']}", h["step_ms"]


def _tree(ref: str, into: Path) -> Path:
    """``git archive ref`` of this repository extracted into ``into`` (kernels linked as
    ``hew_kernels``, as the working tree has them)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True,
                             capture_output=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    link = into / "hew_kernels"
    if not link.exists():
        link.symlink_to("kernels")
    return into


def _run(tree: Path, argv: list[str]) -> str:
    """``argv`` in a fresh Python process whose imports (hew, hew_kernels) come from
    ``tree``."""
    path = os.pathsep.join(p for p in (str(tree), os.environ.get("PYTHONPATH")) if p)
    out = subprocess.run([sys.executable, *argv], cwd=tree, env={**os.environ,
                         "PYTHONPATH": path}, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed in {tree}:\n{out.stderr[-3000:]}")
    return out.stdout


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkout", default="main", help="the commit to compare with (main)")
    p.add_argument("--tree", default=None,
                   help="time this commit instead of the working tree (e.g. HEAD: edits made "
                        "while it runs then change nothing)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--views-per-step", type=int, default=4)
    p.add_argument("--no-hew-bench", action="store_true", help="time the fit steps only")
    p.add_argument("--fit-worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--vertices-out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.fit_worker:
        sys.path.insert(0, os.getcwd())
        return _fit_worker(args)

    import numpy as np

    def short(ref: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", ref],
                              check=True, capture_output=True, text=True).stdout.strip()

    commit, head = short(args.checkout), short("HEAD")
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked=no"],
                           check=True, capture_output=True, text=True).stdout.strip()
    here = f"this tree ({head}{', modified' if dirty else ''})"
    if args.tree is not None:
        here = f"{args.tree} ({short(args.tree)})"
    there = f"{args.checkout} ({commit})"
    worker = ["bench/iteration.py", "--fit-worker", "--device", args.device, "--steps",
              str(args.steps), "--resolution", str(args.resolution), "--views-per-step",
              str(args.views_per_step)]
    with tempfile.TemporaryDirectory(prefix="hew_bench_iteration_") as tmp:
        trees = {here: ROOT if args.tree is None else _tree(args.tree, Path(tmp) / "here"),
                 there: _tree(args.checkout, Path(tmp) / "tree")}
        # the worker is this file's, whatever the extracted trees' bench/iteration.py is
        for tree in trees.values():
            if tree != ROOT:
                (tree / "bench" / "iteration.py").write_text(Path(__file__).read_text())
        fit_ms: dict[str, list[float]] = {name: [] for name in trees}
        step_ms: dict[str, list[float]] = {name: [] for name in trees}
        bench_ms: dict[str, list[float]] = {name: [] for name in trees}
        bench_fit_ms: dict[str, list[float]] = {name: [] for name in trees}
        bench_what: dict[str, str] = {}
        last: dict[str, np.ndarray] = {}
        info: dict = {}
        for _ in range(args.repeats):
            for name, tree in trees.items():
                out = Path(tmp) / "vertices.npy"
                row = json.loads(_run(tree, [*worker, "--vertices-out", str(out)])
                                 .strip().splitlines()[-1])
                for folder in row["imported"]:  # the tree's own code ran
                    if not Path(folder).is_relative_to(tree.resolve()):
                        raise SystemExit(f"{name} imported {folder}, not its own tree")
                fit_ms[name].append(row["ms_per_step"])
                step_ms[name] += row["step_ms"]
                info = row
                last[name] = np.load(out)
                if not args.no_hew_bench:
                    report = json.loads(_run(tree, ["-m", "hew.cli", "bench", "--device",
                                                    args.device, "--json"]))
                    what, ms = _headline(report)
                    bench_what[name] = what
                    bench_ms[name].append(ms)
                    bench_fit_ms[name].append(report["fit_step"]["ms"])
    print(f"fit: makehuman {info['vertices']} vertices, {info['faces']} faces; "
          f"{args.views_per_step} views x {args.resolution}^2 per step, {args.steps} steps, "
          f"{args.repeats} runs of each tree alternating, device {args.device}")
    for name, ts in fit_ms.items():
        med = statistics.median(ts)
        each = step_ms[name]
        print(f"  {name:34s} {med:8.1f} ms/step = {1e3 / med:6.2f} steps/s  (runs: "
              f"{', '.join(f'{t:.1f}' for t in ts)}); single steps: median "
              f"{statistics.median(each):.1f}, fastest {min(each):.1f} ms of {len(each)}")
    diff = float(np.abs(last[here] - last[there]).max())
    print(f"  largest fitted-vertex difference between the trees: {diff:.2e}")
    if not args.no_hew_bench:
        print(f"hew bench --device {args.device} (medians of {args.repeats} runs, ms):")
        for name, ts in bench_ms.items():
            print(f"  {name:34s} headline {statistics.median(ts):8.2f}  (runs: "
                  f"{', '.join(f'{t:.2f}' for t in ts)}; {bench_what[name]})")
            fs = bench_fit_ms[name]
            print(f"  {'':34s} fit step {statistics.median(fs):8.2f}  (runs: "
                  f"{', '.join(f'{t:.2f}' for t in fs)})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
