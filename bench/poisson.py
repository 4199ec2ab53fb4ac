"""Poisson solve benchmark: hew's CG (cold, warm-started, fixed-iteration, CUDA-graph-captured)
against a prefactored Cholesky (cholespy/CHOLMOD; on CUDA cholespy's GPU solve), on sphere
meshes of about 5k, 20k and 100k vertices with random right-hand sides ``∇ᵀ A H``.

    python bench/poisson.py [--device cpu|cuda] [--sizes 5000 20000 100000] [--json out.json]

"warm" emulates an optimisation step: the right-hand side comes from H perturbed by 1e-3
(relative) and the solve starts from the previous step's solution. Times are medians over
``--repeats`` runs in milliseconds; "fwd+adj" is a forward and an adjoint solve (the adjoint
warm-starts from its own previous solution).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hew.bench.timing import median_ms  # noqa: E402
from hew.geometry.deform import divergence  # noqa: E402
from hew.geometry.model import DeformModel  # noqa: E402
from hew.geometry.solvers import SolverCG  # noqa: E402


def sphere(num_vertices: int, rng) -> tuple[np.ndarray, np.ndarray]:
    n = int(round(np.sqrt(num_vertices / 2)))  # uv_sphere has about 2 n² vertices
    m = trimesh.creation.uv_sphere(radius=1.0, count=[n, n])
    v = m.vertices * [0.9, 1.2, 1.0]
    v = v + 0.002 * rng.standard_normal(v.shape)
    return v, m.faces


def timed(fn, repeats: int, sync) -> float:
    return median_ms(fn, sync, repeats, warmup=1)


def bench_size(nv: int, device: str, dtype: str, tol: float, repeats: int, rng,
               preconditioners: list[str], dense_chunks: list[int] | None = None) -> list[dict]:
    V, F = sphere(nv, rng)
    rows = []
    model = DeformModel(V, F, device=device, dtype=dtype)
    for pre in preconditioners:
        try:
            solver = SolverCG(model, preconditioner=pre, tol=tol, max_iters=20000)
        except ValueError as exc:  # a dense inverse that does not fit: say so, go on
            print(f"{len(V)} vertices, {pre}: skipped ({exc})", file=sys.stderr)
            continue
        if pre == "inverse" and dense_chunks:
            for chunk in dense_chunks:
                solver.dense_chunk = chunk
                solver.reset_warm_start()
                rows.extend(bench_cg(model, solver, V, F, repeats, rng,
                                     f"{pre}, chunk {chunk}"))
            continue
        rows.extend(bench_cg(model, solver, V, F, repeats, rng, pre))
    b0, b1 = _rhs(model, V, F, np.random.default_rng(1))
    rows.extend(cholesky_rows(model, b0, b1, repeats, model.device))
    return rows


def _rhs(model, V, F, rng):
    J = model.jacobians(V)
    H0 = J + 0.1 * rng.standard_normal(J.shape)
    H1 = H0 * (1 + 1e-3 * rng.standard_normal((len(F), 3, 1)))
    return divergence(model, model.to_mat33(H0)), divergence(model, model.to_mat33(H1))


def bench_cg(model, s, V, F, repeats: int, rng, pre: str) -> list[dict]:
    dev = model.device
    sync = wp.synchronize_device if dev.is_cuda else (lambda *a: None)
    b0, b1 = _rhs(model, V, F, np.random.default_rng(1))
    out = wp.zeros_like(b0)
    out_adj = wp.zeros_like(b0)  # separate, so each solve's residual can be checked after
    rows = []

    def row(name, ms, iters, res=None, extra=None):
        # The true residual ||b - L x|| / ||b|| in float64, worst of forward and adjoint.
        if res is None:
            res = max(s.true_residual(w) for w in ("forward", "adjoint") if w in s._last)
        r = {"vertices": len(V), "faces": len(F), "device": str(dev), "dtype": model.dtype,
             "method": f"{name} [{pre}]", "ms": ms, "iterations": iters, "rel_residual": res}
        r.update(extra or {})
        rows.append(r)

    # Cold: from zero, tolerance mode.
    def cold():
        s.reset_warm_start()
        s.solve(b0, out)

    ms = timed(cold, repeats, sync)
    st = s.last_stats["forward"]
    row("cg cold", ms, st.iterations, s.true_residual())

    # Warm: alternate between two nearby right-hand sides, each solve starting from the other's
    # solution (what an optimisation step sees).
    state = {"flip": False}

    def warm():
        state["flip"] = not state["flip"]
        s.solve(b1 if state["flip"] else b0, out)

    ms = timed(warm, repeats, sync)
    st = s.last_stats["forward"]
    warm_iters = st.iterations
    row("cg warm", ms, warm_iters, s.true_residual())

    def warm_fwd_adj():
        state["flip"] = not state["flip"]
        s.solve(b1 if state["flip"] else b0, out, "forward")
        s.solve(b0 if state["flip"] else b1, out_adj, "adjoint")

    ms = timed(warm_fwd_adj, repeats, sync)
    row("cg warm fwd+adj", ms, s.last_stats["forward"].iterations)

    # Fixed iterations, no host synchronisation (CG: the count the warm solve needed).
    # (Refinement needs one step from a warm start; tol mode's extra step only detects that
    # the residual stopped halving.)
    fixed = 1 if pre.startswith(("inverse", "factor")) else max(1, warm_iters)
    s.set_iterations(max_iters=fixed, check_every=0)
    ms = timed(warm, repeats, sync)
    row("cg fixed", ms, fixed, s.true_residual())
    ms = timed(warm_fwd_adj, repeats, sync)
    row("cg fixed fwd+adj", ms, fixed)

    if dev.is_cuda:
        # One graph with the forward and the adjoint solve of the fixed mode.
        with wp.ScopedCapture(device=dev) as cap_f:
            s.solve(b1, out, "forward")
        with wp.ScopedCapture(device=dev) as cap_fa:
            s.solve(b1, out, "forward")
            s.solve(b0, out_adj, "adjoint")
        ms = timed(lambda: wp.capture_launch(cap_f.graph), repeats, sync)
        row("cg fixed graph", ms, fixed, s.true_residual())
        ms = timed(lambda: wp.capture_launch(cap_fa.graph), repeats, sync)
        row("cg fixed graph fwd+adj", ms, fixed)
    s.set_iterations(max_iters=20000, check_every=10)
    return rows


def cholesky_rows(model: DeformModel, b0, b1, repeats: int, dev) -> list[dict]:
    try:
        import scipy.sparse as sp
        import torch
        from cholespy import CholeskySolverD, CholeskySolverF, MatrixType
    except ImportError as exc:
        print(f"  (no prefactored Cholesky: {exc}; pip install cholespy)")
        return []
    n = model.num_vertices
    offsets, columns, values = model.pinned_laplacian()
    rows_ = np.repeat(np.arange(n), np.diff(offsets.numpy()))
    cols = columns.numpy()
    vals = values.numpy().astype(np.float64)
    tdev = "cuda" if dev.is_cuda else "cpu"
    dt = torch.float64 if model.dtype == "float64" else torch.float32
    cls = CholeskySolverD if model.dtype == "float64" else CholeskySolverF
    t0 = time.perf_counter()
    solver = cls(n, torch.tensor(rows_, device=tdev), torch.tensor(cols, device=tdev),
                 torch.tensor(vals, device=tdev, dtype=dt), MatrixType.COO)
    factor_ms = (time.perf_counter() - t0) * 1e3
    bt0 = wp.to_torch(b0).detach().reshape(n, 3).to(tdev)
    bt1 = wp.to_torch(b1).detach().reshape(n, 3).to(tdev)
    x = torch.zeros_like(bt0)
    sync = torch.cuda.synchronize if dev.is_cuda else (lambda: None)

    def fwd():
        solver.solve(bt0, x)

    def fwd_adj():
        solver.solve(bt0, x)
        solver.solve(bt1, x)

    ms = timed(fwd, repeats, sync)
    ms2 = timed(fwd_adj, repeats, sync)
    A = sp.csr_matrix((vals, cols, offsets.numpy()), shape=(n, n))
    solver.solve(bt0, x)
    bn, xn = bt0.double().cpu().numpy(), x.double().cpu().numpy()
    res = float(np.max(np.linalg.norm(A @ xn - bn, axis=0) / np.linalg.norm(bn, axis=0)))
    base = {"vertices": n, "faces": model.num_faces, "device": str(dev), "dtype": model.dtype,
            "iterations": 0, "rel_residual": res, "factor_ms": factor_ms}
    return [{**base, "method": "cholesky (cholespy)", "ms": ms},
            {**base, "method": "cholesky fwd+adj", "ms": ms2}]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000, 100000])
    p.add_argument("--tol", type=float, default=1e-6)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--preconditioners", nargs="+", default=None,
                   help="default: jacobi, plus inverse on CUDA for meshes up to 20k vertices, "
                        "factor on the CPU")
    p.add_argument("--dense-chunks", type=int, nargs="+",
                   help="rows of the dense inverse per thread to try (SolverCG.dense_chunk)")
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    rows = []
    for nv in args.sizes:
        pre = args.preconditioners
        if pre is None:
            if args.device.startswith("cuda"):
                pre = ["jacobi"] + (["inverse"] if nv <= 20000 else [])
            else:
                pre = ["jacobi", "factor"]
        rows.extend(bench_size(nv, args.device, args.dtype, args.tol, args.repeats, rng, pre,
                               args.dense_chunks))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print(f"\n{'V':>7} {'method':<34} {'ms':>9} {'iters':>6} {'rel.res':>9}  "
          f"device={rows[0]['device']} dtype={args.dtype} tol={args.tol}")
    for r in rows:
        print(f"{r['vertices']:>7} {r['method']:<34} {r['ms']:>9.3f} {r['iterations']:>6} "
              f"{r['rel_residual']:>9.1e}")
    # Each preconditioner's best warm forward+adjoint against the prefactored Cholesky's.
    for nv in sorted({r["vertices"] for r in rows}):
        at = [r for r in rows if r["vertices"] == nv]
        chol = [r["ms"] for r in at if r["method"] == "cholesky fwd+adj"]
        if not chol:
            continue
        for pre in dict.fromkeys(r["method"].split("[")[-1][:-1] for r in at if "[" in r["method"]):
            best = min(r["ms"] for r in at if r["method"].endswith(f"fwd+adj [{pre}]"))
            print(f"{nv:>7} {pre}: best warm fwd+adj {best:.3f} ms = {best / chol[0]:.2f}x "
                  f"the Cholesky's {chol[0]:.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
