"""``hew bench``: one iteration of the geometry engine timed per stage, the whole iteration as
one CUDA graph, and the same iteration built the way TextDeformer-style code builds it, side by
side on the same mesh, views, inputs and loss.

The iteration (both implementations compute exactly this):

    H = W J                         per face, W = diag(w_f)               "jacobians"
    B = ∇ᵀ A H                      area-weighted divergence              "divergence"
    X = L⁻¹ B, component means      pinned Poisson solve                  "poisson_forward"
        placed at the centroids
    n = vertex normals of X; clip positions for B views; rasterize;       "raster"
        interpolate (n, 1); antialias -> image [B, H, W, 4] (normals, opacity)
    loss = <g, normals image>       g a fixed random "guidance" gradient  "regularizers"
         + λ_op mean (opacity - O_ref)²      (O_ref: the template's opacity)
         + λ_lmk mean |landmarks(X) - landmarks(template)|²
         + λ_sym mean |x_v - reflect(x_mirror(v))|²
    d loss / d w, backwards through the same stages ("*_backward", "poisson_adjoint").

``g`` stands in for the score-distillation gradient that reaches the render in a real step
(the diffusion model is not part of the engine and not timed here).

hew: Warp kernels on preallocated arrays (``HewIteration``), the fixed-iteration CG solve of
``hew.geometry.model.DeformModel`` (no host synchronisation) with its tape adjoint,
``hew.render.Renderer`` (``validate=False``), the objective of ``hew_kernels.objective``; per
stage one ``wp.Tape`` (timed with a synchronisation between stages), and the whole iteration
(forward and backward of one tape) captured as one CUDA graph on GPU.

reference (``ReferenceIteration``): eager torch, sparse matrix products with ``igl.grad`` for
the divergence, a prefactored Cholesky solve (cholespy; on the GPU on CUDA) in a
``torch.autograd.Function`` for the solve and its adjoint, and nvdiffrast when it is importable
(CUDA only), else hew's torch raster ops (``hew.render.rasterize``/``interpolate``/``antialias``;
the report says which). Its stages are timed by cutting the autograd graph at the stage
boundaries; its iteration is one plain ``loss.backward()``.

Both start from the same J (the template's), w (ones plus noise) and centroids, so the
vertices and ``d loss / d w`` must agree (``report["comparison"]``): a cross-check of the
engine, not only a timing.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import warp as wp

from hew.bench.config import (
    GOAL_GRAPH_MS,
    GOAL_SPEEDUP,
    SCHEMA,
    STAGE_LABELS,
    STAGES,
    BenchConfig,
)
from hew.bench.iteration import HewIteration, ReferenceIteration, build_problem
from hew.bench.timing import (
    _median_ms,
    _staged_medians,
    device_sync,
    kernel_times_us,
    median_ms,
)
from hew.run.outputs import json_safe


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    """||a - b|| / ||b|| (0 when both are zero)."""
    nb = float(np.linalg.norm(b))
    diff = float(np.linalg.norm(a - b))
    return diff / nb if nb > 0 else diff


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

    say("hew: set-up (operators, solver, renderer)")
    t0 = time.perf_counter()
    hew = HewIteration(problem, dev, cfg.solver, cfg.cg_iterations, cfg.preconditioner,
                       cfg.antialias_walk)
    setup_ms = (time.perf_counter() - t0) * 1e3
    hew.run_staged()  # compiles modules, allocates the renderer's buffers
    hew.iteration()
    hew._sync()
    # The cross-check reads the state of one iteration from the common inputs (the CG warm
    # start has converged further after more, which only brings it closer).
    hew_x, hew_grad, hew_loss = hew.vertices(), hew.grad_w(), hew.loss_terms()
    residual = hew.poisson_residual()
    for _ in range(cfg.warmup):
        hew.iteration()
    sync = hew._sync
    say(f"hew: {cfg.repeats} staged iterations")
    hew_stages = _staged_medians(hew.run_staged, cfg.repeats)
    say(f"hew: {cfg.repeats} whole iterations (one tape)")
    hew_iteration = _median_ms(hew.iteration, sync, cfg.repeats)
    kernels_us = kernel_times_us(hew.iteration, cfg.repeats) if dev.is_cuda else None
    graph_ms = graph_throughput_ms = None
    if hew.capturable:
        say("hew: capturing the iteration as one CUDA graph")
        hew.capture()
        for _ in range(max(cfg.warmup, 1)):
            hew.replay()
        graph_ms = _median_ms(hew.replay, sync, cfg.repeats)
        n = max(cfg.repeats, 20)
        sync()
        t0 = time.perf_counter()
        for _ in range(n):
            hew.replay()
        sync()
        graph_throughput_ms = (time.perf_counter() - t0) * 1e3 / n
        graph_x, graph_grad = hew.vertices(), hew.grad_w()
    say(f"fit step: {cfg.repeats} steps of hew.fit's GeometryIteration")
    fit_step = time_fit_step(template, cfg, tdev)
    hew_best = graph_ms if graph_ms is not None else hew_iteration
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
        "stages": list(STAGES),
        "hew": {
            "solver": hew.solver_name,
            "setup_ms": setup_ms,
            "stages_ms": hew_stages,
            "stages_total_ms": float(sum(hew_stages.values())),
            "iteration_ms": hew_iteration,
            "graph_ms": graph_ms,
            "graph_throughput_ms": graph_throughput_ms,
            "kernels_us": kernels_us,
            "poisson_rel_residual": residual,
            "loss": hew_loss,
        },
        "fit_step": fit_step,
        "reference": None,
        "comparison": None,
        "goals": {"graph_ms_max": GOAL_GRAPH_MS, "speedup_min": GOAL_SPEEDUP,
                  "graph_ms_met": None if graph_ms is None else bool(graph_ms <= GOAL_GRAPH_MS),
                  "speedup_met": None},
    }
    if graph_ms is not None:
        report["hew"]["graph_matches_eager"] = {
            "vertices_rel_diff": _relative(graph_x, hew_x),
            "grad_w_rel_diff": _relative(graph_grad, hew_grad),
        }
    if not cfg.reference:
        return json_safe(report)

    say("reference: set-up (igl.grad, Cholesky factorisation)")
    t0 = time.perf_counter()
    ref = ReferenceIteration(problem, tdev, cfg.antialias_walk, cfg.nvdiffrast)
    ref_setup = (time.perf_counter() - t0) * 1e3
    ref.iteration()
    ref._sync()
    ref_x, ref_grad, ref_loss = ref.vertices(), ref.grad_w(), ref.loss_terms()
    for _ in range(cfg.warmup):
        ref.iteration()
    say(f"reference: {cfg.repeats} staged iterations")
    ref_stages = _staged_medians(ref.run_staged, cfg.repeats)
    say(f"reference: {cfg.repeats} whole iterations")
    ref_iteration = _median_ms(ref.iteration, ref._sync, cfg.repeats)
    report["reference"] = {
        "rasterizer": ref.rasterizer,
        "rasterizer_note": ref.rasterizer_note,
        "solver": ref.solver,
        "setup_ms": ref_setup,
        "factor_ms": ref.factor_ms,
        "stages_ms": ref_stages,
        "stages_total_ms": float(sum(ref_stages.values())),
        "iteration_ms": ref_iteration,
        "loss": ref_loss,
    }
    speedup = ref_iteration / hew_best if hew_best > 0 else None
    scale = float(np.ptp(problem.vertices, axis=0).max())
    report["comparison"] = {
        "hew_timing": "graph_ms" if graph_ms is not None else "iteration_ms",
        "speedup": speedup,
        "vertices_max_abs_diff": float(np.abs(hew_x - ref_x).max()),
        "vertices_max_rel_diff": float(np.abs(hew_x - ref_x).max() / scale),
        "grad_w_rel_diff": _relative(hew_grad, ref_grad),
        "loss_rel_diff": abs(hew_loss["total"] - ref_loss["total"])
        / max(abs(ref_loss["total"]), 1e-30),
        "same_rasterizer": ref._dr is None,
    }
    report["goals"]["speedup_met"] = None if speedup is None else bool(speedup >= GOAL_SPEEDUP)
    return json_safe(report)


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
        f"hew: Warp, {h['solver']}"
        + ("" if r is None else f"; reference: torch + {r['solver']} + {r['rasterizer']}"),
    ]
    if r is not None and r["rasterizer_note"]:
        lines.append(f"note: {r['rasterizer_note']}")
    lines.append(f"{'stage':<36}{'hew':>10}{'reference':>10}")
    for name in report["stages"]:
        ref_v = None if r is None else r["stages_ms"][name]
        lines.append(f"{STAGE_LABELS[name]:<36}{ms(h['stages_ms'][name])}{ms(ref_v)}")
    lines.append(f"{'sum of stages (synchronised)':<36}{ms(h['stages_total_ms'])}"
                 f"{ms(None if r is None else r['stages_total_ms'])}")
    lines.append(f"{'iteration (hew: one tape)':<36}{ms(h['iteration_ms'])}"
                 f"{ms(None if r is None else r['iteration_ms'])}")
    if h["graph_ms"] is not None:
        lines.append(f"{'iteration as one CUDA graph':<36}{ms(h['graph_ms'])}")
        lines.append(f"{'  back-to-back graph replays':<36}{ms(h['graph_throughput_ms'])}")
    cmp = report["comparison"]
    if cmp is not None:
        sp = cmp["speedup"]
        lines.append(f"speedup (reference iteration / hew {cmp['hew_timing']}): "
                     + ("n/a" if sp is None else f"{sp:.2f}x"))
        lines.append(
            f"cross-check: vertices max |Δ| {cmp['vertices_max_abs_diff']:.2e} "
            f"({cmp['vertices_max_rel_diff']:.1e} of the size), d loss/d W rel. diff "
            f"{cmp['grad_w_rel_diff']:.1e}, loss rel. diff {cmp['loss_rel_diff']:.1e}"
            + ("" if cmp["same_rasterizer"] else " (different rasterizers)")
        )
        if not cmp["same_rasterizer"] and c.get("antialias_walk", 0) != 0:
            # Measured: hew with --antialias-walk 0 gives nvdiffrast's loss to 0.3 %.
            lines.append("  nvdiffrast's antialias is hew's with --antialias-walk 0 (no walk "
                         "across triangles that cover no pixel centre): the opacity term "
                         "differs by design")
    f = report.get("fit_step")
    if f is not None:
        lines.append(f"{'fit step (hew fit: GeometryIteration)':<36}{ms(f['ms'])}  "
                     f"({f['views']} views x {f['resolution']}², {f['solver']}, "
                     f"{'CUDA graphs' if f['captured'] else 'eager'})")
    lines.append(f"Poisson relative residual (hew): {h['poisson_rel_residual']:.1e}")
    g = report["goals"]

    def verdict(v):
        return "n/a" if v is None else ("met" if v else "NOT met")

    lines.append(f"goals: graph iteration <= {g['graph_ms_max']} ms {verdict(g['graph_ms_met'])}"
                 f"; >= {g['speedup_min']}x the reference {verdict(g['speedup_met'])}")
    return "\n".join(lines)
