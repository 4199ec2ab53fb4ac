"""``hew bench``: the product's geometry step timed, the step ``hew generate`` runs (the
``hew.iteration.GeometryIteration`` that ``hew.generate.AvatarPipeline`` builds), with the fit's
step (``hew.fit.fit_step_iteration``) as a second row, and beside them the same objective built
the way TextDeformer-style code builds it, on the same mesh, views and inputs.

The step (``hew.bench.iteration.generate_step``; both sides compute its objective):

    H = W J, B = ∇ᵀ A H, X = L⁻¹ B, component means at the centroids   the deformation
    the camera-space normal render of X over the background (B views)    render.shade
    the ControlNet condition drawn from X's landmarks at 512²             (hew only)
    loss = <g, image>            g a fixed random d(SDS)/d(image): no diffusion model runs
         + λ_lmk mean |landmarks(X) - landmarks(template)|²
         + λ_op mean (opacity - O_ref)²   (O_ref: the template's opacity, the contour reference)
    the backward to W (and J), Adam, the symmetry projection            (update: hew only)

hew: ``AvatarPipeline`` (geometry only) with :class:`hew.bench.iteration.FixedGuidance` in place
of ``SDSGuidance``, so the code timed is the product's own (``_geometry_iteration``); on CUDA
its engine part is captured as CUDA graphs and ``step()`` replays them, on the CPU the same
step runs eagerly. Reported: ``step_ms`` (synchronised before and after each step),
``host_ms`` (the time to issue one step, the device idle at its start and not waited for:
the CUDA goal is at most 1.5 ms), ``throughput_ms`` (steps issued back to back, synchronised
once) and on CUDA ``busy_ms`` (the GPU's busy time per step).

reference (``ReferenceIteration``): eager torch, sparse matrix products with ``igl.grad`` for
the divergence, a prefactored Cholesky solve (cholespy; on the GPU on CUDA) in a
``torch.autograd.Function`` for the solve and its adjoint, and nvdiffrast when it is importable
(CUDA only), else hew's torch raster ops (the report says which); one ``loss.backward()``, no
update.

Both start from the same J (the template's), w (ones plus noise) and centroids, so the first
step's vertices, ``d loss / d w`` and loss terms must agree (``report["comparison"]``): a
cross-check of the product's step, not only a timing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import warp as wp

from hew.bench.config import GOAL_HOST_MS, SCHEMA, BenchConfig
from hew.bench.iteration import ReferenceIteration, build_problem, generate_step
from hew.bench.timing import device_busy_ms, device_sync, median_ms, throughput_ms
from hew.run.outputs import json_safe


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b|| / ||b|| (0 when both are zero)."""
    nb = float(np.linalg.norm(b))
    diff = float(np.linalg.norm(a - b))
    return diff / nb if nb > 0 else diff


def _solver_name(solver) -> str:
    if solver.method == "cg":
        return f"cg [{solver.preconditioner}], {solver.max_iters} fixed iteration(s)"
    return "prefactored Cholesky (cholespy)"


def run_bench(cfg: BenchConfig | None = None, device=None, template=None,
              log: Callable[[str], None] | None = None) -> dict:
    """Run the benchmark and return the report (keys: ``hew.cli.BENCH_JSON_DOC``, ``hew bench -h``).

    ``template``: a ``HeadTemplate`` (default: ``get_template(cfg.template)``); ``log``: called
    with a line per phase (progress on stderr in the CLI).
    """
    from hew.device import resolve_device, torch_device

    cfg = cfg or BenchConfig()
    cfg.check()
    say = log or (lambda _msg: None)
    dev = resolve_device(device)
    tdev = torch_device(dev)
    if template is None:
        from hew.templates import get_template

        template = get_template(cfg.template)
    say(f"problem: {template.name}, {cfg.views} views at {cfg.resolution}²")
    problem = build_problem(template, cfg, tdev)
    sync = device_sync(tdev)

    say("hew: set-up (hew generate's AvatarPipeline, geometry only; its step captured on CUDA)")
    t0 = time.perf_counter()
    pipe = generate_step(template, problem, cfg, tdev)
    it = pipe.iteration
    sync()
    setup_ms = (time.perf_counter() - t0) * 1e3
    # The cross-check reads the first step, from the common inputs.
    terms = it.step()
    sync()
    hew_x = it.vertices.detach().cpu().numpy().astype(np.float64)
    hew_grad = it.parameters["w"].grad.detach().cpu().numpy().astype(np.float64)
    hew_loss = {k: float(v) for k, v in terms.items()}
    residual = float(it.solver.true_residual("forward"))
    say(f"hew: {cfg.repeats} steps synchronised, {cfg.repeats} issued only, "
        f"{max(cfg.repeats, 20)} back to back")
    timed = time_step(it, cfg, sync)
    host_ms = timed["host_ms"]
    say(f"fit step: {cfg.repeats} steps of hew.fit's GeometryIteration")
    fit_step = time_fit_step(template, cfg, tdev)
    report: dict = {
        "schema": SCHEMA,
        "device": {
            "name": dev.name,
            "alias": dev.alias,
            "warp": wp.__version__,
            "torch": torch.__version__,
        },
        "mesh": {"template": problem.name, "vertices": len(problem.vertices),
                 "faces": len(problem.faces), "components": len(problem.centroids)},
        "config": asdict(cfg),
        "hew": {
            "iteration": "hew.generate.AvatarPipeline geometry step (GeometryIteration)",
            "solver": _solver_name(it.solver),
            "captured": it.captured,
            "setup_ms": setup_ms,
            **timed,
            "poisson_rel_residual": residual,
            "loss": hew_loss,
        },
        "fit_step": fit_step,
        "reference": None,
        "comparison": None,
        "goals": {"host_ms_max": GOAL_HOST_MS,
                  "host_ms_met": bool(host_ms <= GOAL_HOST_MS) if dev.is_cuda else None},
    }
    if not cfg.reference:
        return json_safe(report)

    say("reference: set-up (igl.grad, Cholesky factorisation)")
    t0 = time.perf_counter()
    ref = ReferenceIteration(problem, tdev, cfg.nvdiffrast)
    ref_setup = (time.perf_counter() - t0) * 1e3
    ref.iteration()
    ref._sync()
    ref_x, ref_grad, ref_loss = ref.vertices(), ref.grad_w(), ref.loss_terms()
    say(f"reference: {cfg.repeats} iterations")
    ref_iteration = median_ms(ref.iteration, ref._sync, cfg.repeats, warmup=cfg.warmup)
    report["reference"] = {
        "rasterizer": ref.rasterizer,
        "rasterizer_note": ref.rasterizer_note,
        "solver": ref.solver,
        "setup_ms": ref_setup,
        "factor_ms": ref.factor_ms,
        "iteration_ms": ref_iteration,
        "loss": ref_loss,
    }
    scale = float(np.ptp(problem.vertices, axis=0).max())
    report["comparison"] = {
        "speedup": ref_iteration / timed["step_ms"] if timed["step_ms"] > 0 else None,
        "vertices_max_abs_diff": float(np.abs(hew_x - ref_x).max()),
        "vertices_max_rel_diff": float(np.abs(hew_x - ref_x).max() / scale),
        "grad_w_rel_diff": _relative(hew_grad, ref_grad),
        # over the terms' magnitudes: <g, image> is signed and may cancel the others
        "loss_rel_diff": abs(hew_loss["total"] - ref_loss["total"])
        / max(sum(abs(v) for k, v in ref_loss.items() if k != "total"), 1e-30),
        "same_rasterizer": ref._dr is None,
    }
    return json_safe(report)


def time_step(it, cfg: BenchConfig, sync: Callable[[], None]) -> dict:
    """The timings of a ``GeometryIteration``'s ``step()`` (its state moves on): "step_ms"
    (median of ``cfg.repeats``, each synchronised before and after, after ``cfg.warmup``),
    "host_ms" (median time to issue one step, the device idle at its start and not waited
    for), "throughput_ms" (at least 20 steps back to back, synchronised once) and on CUDA
    "busy_ms" (the GPU's busy time per step; else None)."""
    return {
        "step_ms": median_ms(it.step, sync, cfg.repeats, warmup=cfg.warmup),
        "host_ms": median_ms(it.step, sync, cfg.repeats, host=True),
        "throughput_ms": throughput_ms(it.step, sync, max(cfg.repeats, 20)),
        "busy_ms": device_busy_ms(it.step, cfg.repeats) if it.device.is_cuda else None,
    }


def time_fit_step(template, cfg: BenchConfig, tdev: torch.device) -> dict:
    """The product's fit step timed: ``hew.fit.fit_step_iteration``'s GeometryIteration (what
    ``hew fit`` runs; its engine captured as CUDA graphs on CUDA) on ``template`` against
    ``cfg.views`` renders of it stretched by 10 % in height, the fit's default terms, at
    ``cfg.resolution``; median ms of ``cfg.repeats`` steps after ``cfg.warmup`` (at least 1)."""
    from hew import fit

    v = np.asarray(template.vertices, np.float64)
    steps = max(cfg.warmup, 1) + cfg.repeats
    fcfg = fit.FitConfig(steps=steps, views=cfg.views, views_per_step=cfg.views,
                         resolution=cfg.resolution, seed=cfg.seed, detect_landmarks=False)
    cams = fit.head_cameras(v, cfg.views, cfg.seed, device=tdev)
    reference = fit.render_reference_views(v * [1.0, 1.1, 1.0], template.faces, cams,
                                           cfg.resolution)
    it = fit.fit_step_iteration(template, reference, fcfg)
    ms = median_ms(it.step, device_sync(tdev), cfg.repeats, warmup=max(cfg.warmup, 1))
    return {"ms": ms, "captured": it.captured, "views": cfg.views,
            "resolution": cfg.resolution, "solver": it.solver.method}


def bench_command(device=None, settings: dict | None = None, *, quick: bool = False,
                  out: str | Path | None = None,
                  log: Callable[[str], None] | None = None) -> dict:
    """``hew bench`` as one function: ``settings`` (BenchConfig fields; None values are left
    at their defaults) on ``device``, the quick sizes with ``quick`` or on the CPU; the report
    is written as JSON to ``out`` when given. Returns the report (:func:`run_bench`)."""
    import json

    from hew.device import resolve_device

    dev = resolve_device(device)
    flags = {k: v for k, v in (settings or {}).items() if v is not None}
    cfg = BenchConfig.quick(**flags) if quick or dev.is_cpu else BenchConfig(**flags)
    report = run_bench(cfg, dev, log=log)
    if out:
        Path(out).write_text(json.dumps(report, indent=2) + "\n")
    return report


def format_table(report: dict) -> str:
    """The human-readable table of a ``run_bench`` report."""

    def ms(v):
        return f"{v:10.3f}" if isinstance(v, (int, float)) else f"{'-':>10}"

    m, c, d = report["mesh"], report["config"], report["device"]
    h, r = report["hew"], report["reference"]
    lines = [
        f"hew bench: {m['template']} ({m['vertices']} vertices, {m['faces']} triangles), "
        f"{c['views']} views x {c['resolution']}², {d['alias']} ({d['name']}), "
        f"medians of {c['repeats']} (ms)",
        f"hew: {h['iteration']}, {h['solver']}, "
        f"{'CUDA graphs' if h['captured'] else 'eager'}",
    ]
    if r is not None:
        lines.append(f"reference: torch + {r['solver']} + {r['rasterizer']}")
        if r["rasterizer_note"]:
            lines.append(f"note: {r['rasterizer_note']}")
    lines.append(f"{'':<44}{'hew':>10}{'reference':>10}")
    lines.append(f"{'step, synchronised':<44}{ms(h['step_ms'])}"
                 f"{ms(None if r is None else r['iteration_ms'])}")
    lines.append(f"{'  host time to issue one step':<44}{ms(h['host_ms'])}")
    lines.append(f"{'  steps back to back':<44}{ms(h['throughput_ms'])}")
    if h["busy_ms"] is not None:
        lines.append(f"{'  GPU busy time per step':<44}{ms(h['busy_ms'])}")
    f = report.get("fit_step")
    if f is not None:
        lines.append(f"{'fit step (hew fit: GeometryIteration)':<44}{ms(f['ms'])}  "
                     f"({f['views']} views x {f['resolution']}², {f['solver']}, "
                     f"{'CUDA graphs' if f['captured'] else 'eager'})")
    cmp = report["comparison"]
    if cmp is not None:
        sp = cmp["speedup"]
        lines.append("speedup (reference iteration / hew step): "
                     + ("n/a" if sp is None else f"{sp:.2f}x"))
        lines.append(
            f"cross-check (first step): vertices max |Δ| {cmp['vertices_max_abs_diff']:.2e} "
            f"({cmp['vertices_max_rel_diff']:.1e} of the size), d loss/d W rel. diff "
            f"{cmp['grad_w_rel_diff']:.1e}, loss rel. diff {cmp['loss_rel_diff']:.1e}"
            + ("" if cmp["same_rasterizer"] else " (different rasterizers)")
        )
        if not cmp["same_rasterizer"]:
            lines.append("  nvdiffrast's antialias is hew's with max_walk 0 (no walk across "
                         "triangles that cover no pixel centre): the contour term differs by "
                         "design")
    lines.append(f"Poisson relative residual (hew): {h['poisson_rel_residual']:.1e}")
    g = report["goals"]
    verdict = "n/a (CUDA only)" if g["host_ms_met"] is None else (
        "met" if g["host_ms_met"] else "NOT met")
    lines.append(f"goal: host time per step <= {g['host_ms_max']} ms {verdict}")
    return "\n".join(lines)
