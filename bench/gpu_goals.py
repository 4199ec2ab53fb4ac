"""Issue 17's GPU goals, all measured in one call, into one JSON.

    python bench/gpu_goals.py --out bench/results/gpu_goals_h100.json [--device cuda]
    python bench/gpu_goals.py --quick --device cpu --out /tmp/goals.json   # tiny: does it run

Parts (each in its own try/except: a failure is recorded under its "error" and the others go
on; the JSON is rewritten after every part, so a run cut short keeps what it finished):

  fit_step   one step of ``hew fit`` (``hew.fit.fit_step_iteration``'s GeometryIteration, the
             fit's default terms) at 4 views x 128², captured on CUDA: ms per step
             (synchronised). Goal: <= 1.5 ms.
  fit        ``hew fit --target`` on the demo's target (written as an OBJ first) end to end
             at 300 steps: set-up (everything before the first step: template, target,
             alignment, reference renders, kernels), the steps, and what follows them
             (export, metrics, previews, turntable), seconds each. Goal: the steps take less
             than set-up and export.
  generate   the text-to-avatar geometry step at the defaults (512², one view) with a
             full-size SD 1.5-architecture UNet + MediaPipe ControlNet + VAE built from
             configs with random weights (nothing is downloaded; fp16, the product's guidance
             settings): the guidance's GPU busy time alone (SDS forward and backward to the
             image), the pipelined geometry step (``step_async`` as ``run`` issues it), the
             mixed second half (geometry and texture alternating), the GPU busy time of a
             pipelined geometry step, the engine's host time per step (``hew bench``'s
             headline at one view of 512²: the time to issue one step), and 20,000
             iterations extrapolated from the pipelined rates at the default schedule.
             Goals: pipelined step within 1 ms of the guidance's GPU time; host time <= 1.5
             ms; 20,000 iterations <= 6.5 minutes.
  bench      ``hew bench`` on the device (its whole report).

``--quick``: tiny sizes (tiny random diffusion models, 32² renders, a few steps), meant for the
CPU in seconds; its numbers mean nothing. Every timing in milliseconds unless named _s/_min.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

GOALS = {"fit_step_ms_max": 1.5, "geometry_step_over_guidance_ms_max": 1.0,
         "host_ms_max": 1.5, "minutes_20k_max": 6.5}


def _commit() -> str | None:
    try:
        return subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                              check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None  # a copy of the tree without .git: pass --commit


def fit_step(args, device) -> dict:
    """(a) hew fit's step at 4 views x 128² (hew.bench.report.time_fit_step)."""
    from hew.bench import BenchConfig
    from hew.bench.report import time_fit_step
    from hew.templates import get_template

    cfg = BenchConfig(views=4, resolution=32 if args.quick else 128,
                      repeats=1 if args.quick else 100, warmup=0 if args.quick else 10)
    row = time_fit_step(get_template("makehuman"), cfg, device)
    row["goal_met"] = row["ms"] <= GOALS["fit_step_ms_max"] if device.type == "cuda" else None
    return row


def fit_end_to_end(args, device, work: Path) -> dict:
    """(b) ``hew fit --target`` on the demo's target (``hew.run.demo.demo_character``, written
    as an OBJ first and not timed), 300 steps, timed in this process: set-up is the wall time
    less the steps and what follows them (from the run's metrics.json). ``--quick``: the
    template stretched by 10 % as the target, not aligned, 2 steps at 32²."""
    import numpy as np
    import trimesh

    from hew.cli import main as hew_main
    from hew.templates import get_template

    template = get_template("makehuman")
    t0 = time.perf_counter()
    if args.quick:
        vertices, faces = np.asarray(template.vertices) * [1.0, 1.1, 1.0], template.faces
    else:
        from hew.run.demo import demo_character

        character = demo_character(template)
        vertices, faces = character["vertices"], character["faces"]
    target = work / "demo_target.obj"
    trimesh.Trimesh(vertices, faces, process=False).export(target)
    target_s = time.perf_counter() - t0
    out = work / "fit"
    steps = 2 if args.quick else 300
    argv = ["fit", "--target", str(target), "--out", str(out), "--steps", str(steps),
            "--quiet", "--device", str(device)]
    if args.quick:
        argv += ["--resolution", "32", "--no-align", "--no-detect-landmarks", "--no-turntable"]
    t0 = time.perf_counter()
    code = hew_main(argv)
    wall = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"hew {' '.join(argv)} exited with {code}")
    t = json.loads((out / "metrics.json").read_text())["timings"]
    after = t["export_seconds"] + t["metrics_seconds"] + t["preview_seconds"]
    setup = wall - t["fit_seconds"] - after
    shown = {str(target): "TARGET.obj", str(out): "OUT"}
    return {"command": "hew " + " ".join(shown.get(a, a) for a in argv),
            "target_vertices": len(vertices), "target_build_s": target_s, "steps": steps,
            "wall_s": wall, "setup_s": setup, "steps_s": t["fit_seconds"],
            "ms_per_step": 1e3 * t["fit_seconds"] / steps, "export_s": t["export_seconds"],
            "metrics_s": t["metrics_seconds"], "preview_s": t["preview_seconds"],
            "after_steps_s": after,
            "goal_met": t["fit_seconds"] < setup + after if device.type == "cuda" else None}


def generate(args, device) -> dict:
    """(c) the text-to-avatar step with full-size random-weight models (see the module notes)."""
    import torch
    from generate import time_pipelined, time_steps  # bench/generate.py
    from generate_guidance import build_models, random_landmarks

    from hew.bench import BenchConfig
    from hew.bench.iteration import build_problem, generate_step
    from hew.bench.report import time_step
    from hew.bench.timing import device_busy_ms, device_sync
    from hew.generate.config import GenerateConfig
    from hew.generate.loop import AvatarPipeline
    from hew.guidance import SDSConfig, SDSGuidance, draw_mediapipe_face
    from hew.guidance.weights import _import_diffusion_libraries
    from hew.templates import get_template

    cuda = device.type == "cuda"
    dtype = torch.float16 if cuda else torch.float32
    diffusers, _ = _import_diffusion_libraries()
    diffusers.utils.logging.set_verbosity_error()  # no fp16-cast notices for random weights
    template = get_template("makehuman")
    row: dict = {}
    t0 = time.perf_counter()
    unet, controlnet, vae, scheduler, dim = build_models("tiny" if args.quick else "full",
                                                         device, dtype)
    row["models"] = "tiny" if args.quick else "SD 1.5 architecture, random weights"
    row["build_s"] = time.perf_counter() - t0
    guidance = SDSGuidance(unet, vae, scheduler, controlnet,
                           config=SDSConfig(dtype=str(dtype).removeprefix("torch.")),
                           device=device)
    gen = torch.Generator().manual_seed(1)
    guidance.set_text_embeddings(torch.randn(4, 77, dim, generator=gen),
                                 torch.randn(1, 77, dim, generator=gen))
    cfg = GenerateConfig(prompt="a goblin", device=str(device),
                         **({"resolution": 32, "texture_size": 32} if args.quick else {}))
    row.update(resolution=cfg.resolution, views=cfg.views_per_step, steps=cfg.steps,
               dtype=str(dtype), guidance_config={
                   k: getattr(guidance.config, k) for k in
                   ("compile", "compile_vae", "cuda_graphs", "channels_last")})
    pipe = AvatarPipeline(template, guidance, cfg)
    n_warm, n = (1, 1) if args.quick else (args.warmup, args.steps)
    t0 = time.perf_counter()
    time_steps(pipe, 0, 1, n_warm, device, False)  # geometry steps (compiles)
    time_steps(pipe, 10001, 2, n_warm, device, False)  # texture steps (odd, second half)
    row["warmup_s"] = time.perf_counter() - t0
    sync = device_sync(device)

    # The guidance alone: SDS forward and backward to a render-sized image.
    res = guidance.resolution
    image = torch.rand(1, cfg.resolution, cfg.resolution, 3, device=device,
                       requires_grad=True)
    condition = draw_mediapipe_face(random_landmarks(1, res, device), None, res, res)
    azimuth, elevation = torch.zeros(1), torch.zeros(1)

    def guide():
        loss, _ = guidance(image, condition, azimuth, elevation, 500, cfg.steps)
        loss.backward()
        image.grad = None

    for _ in range(n_warm):
        guide()
    sync()
    row["guidance_busy_ms"] = device_busy_ms(guide, n) if cuda else None
    t0 = time.perf_counter()
    for _ in range(n):
        guide()
    sync()
    row["guidance_ms"] = 1e3 * (time.perf_counter() - t0) / n

    # As run() issues them: geometry only (the first half), then geometry and texture.
    row["geometry_pipelined_ms"] = time_pipelined(pipe, 300, n, device)
    row["mixed_pipelined_ms"] = time_pipelined(pipe, 14000, 2 * n, device)
    pipe.step_index = 400
    row["geometry_busy_ms"] = device_busy_ms(pipe.step_async, n) if cuda else None
    pipe.flush()
    first = cfg.steps * cfg.texture_from
    row["minutes_20k"] = (first * row["geometry_pipelined_ms"]
                          + (cfg.steps - first) * row["mixed_pipelined_ms"]) / 6e4

    # The engine's host time: hew bench's headline (the product's geometry step with a fixed
    # image gradient for the SDS one) at these defaults.
    bcfg = BenchConfig(views=cfg.views_per_step, resolution=cfg.resolution,
                       repeats=n, warmup=n_warm)
    headline = generate_step(template, build_problem(template, bcfg, device), bcfg, device)
    it = headline.iteration
    it.step()
    row["engine"] = {"captured": it.captured, **time_step(it, bcfg, sync)}
    row["host_ms"] = row["engine"]["host_ms"]
    if cuda:
        over = row["geometry_pipelined_ms"] - row["guidance_busy_ms"]
        row["geometry_step_over_guidance_ms"] = over
        row["goals_met"] = {
            "geometry_step_within_1ms_of_guidance": over <= GOALS[
                "geometry_step_over_guidance_ms_max"],
            "host_ms": row["host_ms"] <= GOALS["host_ms_max"],
            "minutes_20k": row["minutes_20k"] <= GOALS["minutes_20k_max"]}
    if cuda:
        row["peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return row


def bench(args, device) -> dict:
    """(d) ``hew bench`` on the device (defaults; quick sizes with --quick)."""
    from hew.bench import bench_command

    settings = {"resolution": 32, "repeats": 1, "warmup": 0} if args.quick else {}
    return bench_command(str(device), settings, quick=args.quick,
                         log=lambda line: print(f"  bench: {line}", flush=True))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="the JSON to write")
    ap.add_argument("--device", default=None, help="cuda (default when present) or cpu")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a check that it runs)")
    ap.add_argument("--parts", nargs="+", default=["fit_step", "fit", "bench", "generate"],
                    choices=["fit_step", "fit", "bench", "generate"])
    ap.add_argument("--steps", type=int, default=20, help="timed generate steps per column")
    ap.add_argument("--warmup", type=int, default=3, help="generate warm-up steps (compiles)")
    ap.add_argument("--commit", default=None, help="the commit measured (default: git's HEAD)")
    args = ap.parse_args(argv)

    import torch
    import warp as wp

    from hew.run.outputs import json_safe

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda:0")
    report: dict = {
        "schema": "hew.bench.gpu_goals/1",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": args.commit or _commit(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__, "warp": wp.__version__, "quick": args.quick,
        "goals": GOALS, "seconds": {},
    }
    parts = {"fit_step": lambda: fit_step(args, device),
             "fit": lambda: fit_end_to_end(args, device, work),
             "bench": lambda: bench(args, device),
             "generate": lambda: generate(args, device)}
    started = time.perf_counter()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hew_gpu_goals_") as tmp:
        work = Path(tmp)
        for name in args.parts:
            print(f"[{time.perf_counter() - started:6.1f} s] {name} ...", flush=True)
            t0 = time.perf_counter()
            try:
                report[name] = parts[name]()
            except Exception as exc:  # noqa: BLE001 - record it, measure the other parts
                traceback.print_exc()
                report[name] = {"error": f"{type(exc).__name__}: {exc}"[:2000]}
            report["seconds"][name] = time.perf_counter() - t0
            args.out.write_text(json.dumps(json_safe(report), indent=2) + "\n")
            print(f"[{time.perf_counter() - started:6.1f} s] {name}: "
                  f"{json.dumps(json_safe(_summary(report[name])))}", flush=True)
    report["seconds"]["total"] = time.perf_counter() - started
    args.out.write_text(json.dumps(json_safe(report), indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


def _summary(part: dict) -> dict:
    """The scalar entries of a part's result (the progress line)."""
    if "schema" in part:  # hew bench's report: its headline
        h = part["hew"]
        return {k: h[k] for k in ("step_ms", "host_ms", "throughput_ms", "busy_ms")}
    return {k: v for k, v in part.items() if isinstance(v, (int, float, str, bool))}


if __name__ == "__main__":
    raise SystemExit(main())
