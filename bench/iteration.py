"""The fit step two ways, side by side in one run: ``hew.fit.fit_views``'s loop (the per-op torch
path through ``DeformationState.vertices()``) and ``hew.iteration.fit_iteration``'s
``GeometryIteration.step()`` (the preallocated engine), same template (the built-in MakeHuman
head), same target (the demo character), same terms (the fit's defaults without target
landmarks: silhouette and normal), 4 views of 128² per step.

    python bench/iteration.py [--device cpu] [--steps 20] [--repeats 3]

Prints the median milliseconds per step of each over ``--repeats`` interleaved runs of
``--steps`` steps (after a warm-up of each), and the largest vertex difference between the two
after the same steps.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--resolution", type=int, default=128)
    p.add_argument("--views-per-step", type=int, default=4)
    args = p.parse_args(argv)

    import warp as wp

    from hew import fit
    from hew.device import torch_device
    from hew.geometry.model import DeformModel
    from hew.geometry.solvers import make_solver
    from hew.iteration import fit_iteration
    from hew.run.demo import demo_character
    from hew.templates import get_template

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    template = get_template("makehuman")
    character = demo_character(template)
    tv, tf = fit.check_target_mesh(character["vertices"], character["faces"])
    alignment, _ = fit.align_similarity(template.vertices, template.faces, tv, tf, rng=0)
    aligned = alignment.apply(tv)
    dev = torch_device(args.device)
    cfg = fit.FitConfig(steps=args.steps, resolution=args.resolution,
                        views_per_step=args.views_per_step, device=args.device)
    cams = fit.head_cameras(np.concatenate([template.vertices, aligned]), cfg.views, 0,
                            cfg.elevation_range, cfg.azimuth_range, cfg.fov, device=dev)
    reference = fit.render_reference_views(aligned, tf, cams, cfg.resolution)
    wp_dev = "cpu" if dev.type == "cpu" else f"cuda:{dev.index or 0}"

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    def old(steps: int) -> tuple[float, np.ndarray]:
        model = DeformModel(template.vertices, template.faces, device=wp_dev, dtype="float32")
        c = fit.FitConfig(**{**cfg.to_json(), "steps": steps})
        r = fit.fit_views(template, reference, c, model=model, progress=False)
        return r.seconds * 1e3 / steps, r.vertices

    def new(steps: int) -> tuple[float, np.ndarray]:
        model = DeformModel(template.vertices, template.faces, device=wp_dev, dtype="float32",
                            solver=None)
        c = fit.FitConfig(**{**cfg.to_json(), "steps": steps})
        it = fit_iteration(template, reference, c, model=model, solver=make_solver(model))
        sync()
        t0 = time.perf_counter()
        for _ in range(steps):
            it.step()
        sync()
        ms = (time.perf_counter() - t0) * 1e3 / steps
        return ms, it.current_vertices().double().cpu().numpy()

    old(2)
    new(2)  # warm-up: kernel modules, caches
    times: dict[str, list[float]] = {"fit_views step": [], "GeometryIteration.step": []}
    diff = 0.0
    for _ in range(args.repeats):
        ms_old, v_old = old(args.steps)
        ms_new, v_new = new(args.steps)
        times["fit_views step"].append(ms_old)
        times["GeometryIteration.step"].append(ms_new)
        diff = max(diff, float(np.abs(v_old - v_new).max()))
    size = float(np.ptp(template.vertices, axis=0).max())
    print(f"template makehuman: {len(template.vertices)} vertices, {len(template.faces)} faces; "
          f"{args.views_per_step} views x {args.resolution}^2 per step, {args.steps} steps, "
          f"{args.repeats} repeats, device {args.device}, torch threads "
          f"{torch.get_num_threads()}")
    for name, ts in times.items():
        print(f"{name:24s} {statistics.median(ts):8.1f} ms/step  (runs: "
              f"{', '.join(f'{t:.1f}' for t in ts)})")
    print(f"largest vertex difference after {args.steps} steps: {diff:.2e} "
          f"({diff / size:.1e} of the head's size)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
