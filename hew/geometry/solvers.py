"""Iterative solve of ``L X = B`` (three columns at once) with a tape-recorded adjoint:
Jacobi-preconditioned conjugate gradients, or iterative refinement with an exact
preconditioner: the dense inverse where it fits (small meshes on a GPU), or a prefactored
sparse LU applied by substitution (the CPU).

``_CSRSolverCG`` owns the pinned CSR Laplacian and the solver workspace. Its solution buffer
persists between calls, so each solve warm-starts from the previous one (the Jacobians change
little per optimisation step); the adjoint solve keeps its own warm start.

Two stopping modes:

* ``tol`` mode (``check_every > 0``): the host reads the residual every ``check_every``
  iterations and stops at ``rel_residual <= tol`` or ``max_iters``.
* fixed mode (``check_every == 0``): exactly ``max_iters`` iterations, no host
  synchronisation, so the solve can be captured in a CUDA graph. CG columns that reach ``tol``
  freeze on the device and refinement steps only refine, so extra iterations cost time but not
  accuracy.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
import warp as wp

from hew_kernels import arrays as ka
from hew_kernels import poisson as pk

# Threads per block of the kernels that sum over all rows (``block_atomic_add``): their launch
# is padded to a multiple of it.
REDUCE_BLOCK = 256

# The largest dense inverse that "auto" builds (the inverse is kept in float64: 8 V² bytes,
# so about 8.2k vertices). The one limit; ``choose_solver`` is the one place that reads it.
INVERSE_MAX_BYTES = 512 * 2**20

DTYPES = {
    "float32": (wp.float32, wp.vec3f, wp.mat33f, np.float32),
    "float64": (wp.float64, wp.vec3d, wp.mat33d, np.float64),
}


def dtype_types(dtype: str):
    """(scalar, vec3, mat33, numpy dtype) for "float32" or "float64"."""
    try:
        return DTYPES[str(dtype)]
    except KeyError:
        raise ValueError(f"dtype must be 'float32' or 'float64', got {dtype!r}") from None


def active_tape() -> wp.Tape | None:
    """The ``wp.Tape`` currently recording (inside ``with tape:``), or None.

    Warp keeps it on its private runtime object; read it in this one place."""
    from warp._src import context

    return getattr(context.runtime, "tape", None)


@dataclass
class SolveStats:
    """What the last solve did: iterations run and the worst column's ``||r|| / ||b||``."""

    iterations: int
    rel_residual: float


class _TapedSolve(ABC):
    """The tape adjoint shared by every solver: ``solve`` + a recorded backward solve."""

    n: int
    device: wp.Device

    values: wp.array
    columns: wp.array
    offsets: wp.array
    _last: dict

    @abstractmethod
    def solve(self, b: wp.array, out: wp.array, which: str = "forward") -> wp.array: ...

    def true_residual(self, which: str = "forward") -> float:
        """Worst column's ``||b - L x|| / ||b||`` of the last ``which`` solve, recomputed in
        float64 on the host (synchronises; for tests and benchmarks)."""
        import scipy.sparse as sp

        b, x = self._last[which]
        A = sp.csr_matrix((self.values.numpy().astype(np.float64), self.columns.numpy(),
                           self.offsets.numpy()), shape=(self.n, self.n))
        bn = b.numpy().astype(np.float64)
        r = np.linalg.norm(A @ x.numpy().astype(np.float64) - bn, axis=0)
        nb = np.linalg.norm(bn, axis=0)
        return float(np.max(np.where(nb > 0, r / np.where(nb > 0, nb, 1), r)))

    def solve_recorded(self, b: wp.array, out: wp.array, tape: wp.Tape | None = None) -> None:
        """``out = L⁻¹ b`` recorded on ``tape`` (default: the active tape, if any) with the
        adjoint ``b.grad += L⁻¹ out.grad`` (L is symmetric). Both arrays need ``requires_grad``."""
        self.solve(b, out, "forward")
        tape = tape if tape is not None else active_tape()
        if tape is None:
            return
        if b.grad is None or out.grad is None:
            raise ValueError("solve_recorded needs b and out created with requires_grad=True")

        lam = self.adjoint_buffer(out)

        def adjoint():
            self.solve(out.grad, lam, "adjoint")
            wp.launch(ka.accumulate, dim=self.n, inputs=[lam, b.grad], device=self.device,
                      record_tape=False)

        tape.record_func(adjoint, arrays=[b, out])

    def adjoint_buffer(self, like: wp.array) -> wp.array:
        """The adjoint solve's output ``[n]`` (like ``like``), allocated on first use and kept,
        so a recorded solve allocates nothing per call (a captured graph may not allocate)."""
        lam = getattr(self, "_lam", None)
        if lam is None or lam.dtype != like.dtype or lam.shape != like.shape:
            lam = self._lam = wp.zeros(like.shape, dtype=like.dtype, device=self.device)
        return lam

    @property
    def capturable(self) -> bool:
        """Whether a solve can run inside a CUDA graph: no host synchronisation (overridden)."""
        return False


class _CSRSolverCG(_TapedSolve):
    """CG for ``L X = B`` with L a symmetric positive-definite CSR matrix (a Laplacian with one
    pinned vertex per connected component); ``SolverCG`` builds it from a ``DeformModel``.

    Args:
        offsets, columns, values: the CSR matrix ``[n+1]``, ``[nnz]``, ``[nnz]`` (Warp arrays on
            the solver's device; ``values`` of the solver's scalar type).
        tol: relative residual ``||r|| / ||b||`` per column at which a column stops.
        max_iters: iteration cap (tol mode) or exact count (fixed mode).
        check_every: host check interval; 0 selects fixed mode (no host synchronisation);
            None: 10 with Jacobi, 1 with the inverse preconditioner.
        warm_start: start each solve from the previous solution (else from zero).
        preconditioner: "jacobi" (CG with the diagonal), "inverse" (the exact dense inverse,
            precomputed in float64, applied as iterative refinement ``x += L⁻¹ (b - L x)``: one
            step from a warm start; ``n² x 4/8`` bytes of memory, so only for meshes up to
            ~8k vertices on a GPU), "factor" (a sparse LU of L, factorised once on the host
            by SuperLU with a fill-reducing symmetric ordering, applied by forward and backward
            substitution in one sequential Warp thread, as refinement like "inverse": for the
            CPU, where it runs about as fast as CHOLMOD's solve; on a GPU one thread is slow),
            or "auto" (``choose_solver``: "inverse" on CUDA when it takes at most
            ``inverse_max_bytes`` (default ``INVERSE_MAX_BYTES``), else
            "jacobi"; "factor" on the CPU).
        inverse_dtype: storage of the dense inverse. "float64" (default) even for float32
            solves: a float32 inverse limits refinement to about 1e-4 relative residual on a 5k
            vertex Laplacian (its rounding times cond(L)); in float64 one step reaches float32's
            own rounding level, at twice the memory and bandwidth. "float32" halves both.
    """

    def __init__(
        self,
        offsets: wp.array,
        columns: wp.array,
        values: wp.array,
        *,
        dtype: str = "float64",
        tol: float = 1e-8,
        max_iters: int = 2000,
        check_every: int | None = None,
        warm_start: bool = True,
        preconditioner: str = "jacobi",
        inverse_max_bytes: int | None = None,
        inverse_dtype: str = "float64",
    ):
        self.scalar, self.vec3, _, _ = dtype_types(dtype)
        self.dtype = dtype
        self.device = offsets.device
        self.n = offsets.shape[0] - 1
        self.offsets, self.columns, self.values = offsets, columns, values
        self.tol = float(tol)
        self.max_iters = int(max_iters)
        self.warm_start = bool(warm_start)
        n, dev = self.n, self.device
        self.inv_diag = wp.zeros(n, dtype=self.scalar, device=dev)
        wp.launch(pk.csr_diagonal_inverse, dim=n, inputs=[offsets, columns, values, self.inv_diag],
                  device=dev, record_tape=False)
        dtype_types(inverse_dtype)
        self.inverse_dtype = inverse_dtype
        itemsize = 8 if inverse_dtype == "float64" else 4
        _, preconditioner = choose_solver(dev, n, "cg", preconditioner,
                                          inverse_bytes=n * n * itemsize,
                                          max_bytes=inverse_max_bytes)
        self.preconditioner = preconditioner
        self._minv = self._dense_inverse() if preconditioner == "inverse" else None
        self._factor = self._sparse_factor() if preconditioner == "factor" else None
        # Refinement with an exact preconditioner instead of CG.
        self._refines = preconditioner in ("inverse", "factor")
        # With an exact preconditioner one or two steps suffice: check after each.
        if check_every is None:
            check_every = 1 if self._refines else 10
        self.check_every = int(check_every)
        # Rows of M per thread of dense_symmetric_matvec (tuned on an H100: bench/poisson.py).
        self.dense_chunk = 64
        self._r = wp.zeros(n, dtype=self.vec3, device=dev)
        self._z = wp.zeros(n, dtype=self.vec3, device=dev)
        self._zd = wp.zeros(n if self._minv is not None else 0, dtype=wp.vec3d, device=dev)
        self._yd = wp.zeros(n if self._factor is not None else 0, dtype=wp.vec3d, device=dev)
        self._factor_launches: dict = {}
        self._p = wp.zeros(n, dtype=self.vec3, device=dev)
        self._ap = wp.zeros(n, dtype=self.vec3, device=dev)
        self._bb = wp.zeros(1, dtype=self.vec3, device=dev)
        self._alloc_history()
        # Persistent solutions: forward and adjoint keep separate warm starts.
        self._x = {"forward": wp.zeros(n, dtype=self.vec3, device=dev),
                   "adjoint": wp.zeros(n, dtype=self.vec3, device=dev)}
        self.last_stats: dict[str, SolveStats | None] = {"forward": None, "adjoint": None}
        self._last_k = {"forward": 0, "adjoint": 0}
        self._last = {}
        self._pending = {"forward": False, "adjoint": False}  # residual left to stats()

    def _dense_inverse(self) -> wp.array:
        """L⁻¹ computed in float64 by a Cholesky factorisation on the solver's device (torch),
        stored in ``inverse_dtype`` as ``[n, ceil(n / 4)]`` 4-vectors (row-major, the last
        entry of each row zero-padded) for ``dense_symmetric_matvec``."""
        import torch

        tdev = wp.device_to_torch(self.device)
        n = self.n
        # The matrix, its factor and the inverse are n x n float64 at once: refuse before
        # allocating rather than fail (or swap) half-way.
        need = 3 * n * n * 8
        free = _free_memory_bytes(tdev)
        if free is not None and need > free:
            raise ValueError(
                f"preconditioner='inverse' needs a dense {n} x {n} inverse: about "
                f"{need / 2**30:.1f} GiB to build, {free / 2**30:.1f} GiB free on {tdev}; use "
                f"preconditioner='jacobi' (or 'auto', which builds the inverse only where it "
                f"fits) for a mesh of this size")
        off = wp.to_torch(self.offsets).long()
        rows = torch.repeat_interleave(torch.arange(n, device=tdev), off[1:] - off[:-1])
        dense = torch.zeros(n, n, dtype=torch.float64, device=tdev)
        dense[rows, wp.to_torch(self.columns).long()] = wp.to_torch(self.values).double()
        inv = torch.cholesky_inverse(torch.linalg.cholesky(dense))
        del dense
        n4 = (n + 3) // 4
        tdt = torch.float64 if self.inverse_dtype == "float64" else torch.float32
        padded = torch.zeros(n, 4 * n4, dtype=tdt, device=tdev)
        padded[:, :n] = inv
        del inv
        vec4 = wp.vec4d if self.inverse_dtype == "float64" else wp.vec4f
        return wp.from_torch(padded.reshape(n, n4, 4).contiguous(), dtype=vec4)

    def _sparse_factor(self) -> list[wp.array]:
        """``Pr L Pc = Lo Up`` by SuperLU (scipy) in float64 with a symmetric minimum-degree
        ordering and no pivoting (L is symmetric positive definite, so the diagonal is a
        stable pivot and the fill is a Cholesky factor's), as the inputs of
        ``lu_refinement_step`` after b and x: perm_r, perm_c, the strictly-lower CSR of Lo, the
        strictly-upper CSR of Up, the inverse of Up's diagonal, L's values in float64 and an
        x workspace."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spl

        n, dev = self.n, self.device
        a = sp.csr_matrix((self.values.numpy().astype(np.float64), self.columns.numpy(),
                           self.offsets.numpy()), shape=(n, n)).tocsc()
        try:
            lu = spl.splu(a, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                          options={"SymmetricMode": True})
        except RuntimeError as exc:  # "Factor is exactly singular"
            raise ValueError(f"preconditioner='factor': the pinned Laplacian could not be "
                             f"factorised ({exc}); check the mesh with hew.mesh.validate") from exc
        lower = sp.tril(lu.L, k=-1, format="csr")
        upper = sp.triu(lu.U, k=1, format="csr")
        diagonal = lu.U.diagonal()

        def arr(x, dtype):
            return wp.array(np.ascontiguousarray(x), dtype=dtype, device=dev)

        def csr(m):
            m.sort_indices()
            return [arr(m.indptr.astype(np.int32), wp.int32),
                    arr(m.indices.astype(np.int32), wp.int32),
                    arr(m.data.astype(np.float64), wp.float64)]

        return [arr(lu.perm_r.astype(np.int32), wp.int32),
                arr(lu.perm_c.astype(np.int32), wp.int32),
                *csr(lower), *csr(upper), arr(1.0 / diagonal, wp.float64),
                arr(self.values.numpy().astype(np.float64), wp.float64),
                wp.zeros(n, dtype=wp.vec3d, device=dev)]

    def _alloc_history(self) -> None:
        m = self.max_iters + 1
        self._rz = wp.zeros(m, dtype=self.vec3, device=self.device)
        self._pap = wp.zeros(m, dtype=self.vec3, device=self.device)
        self._rr = wp.zeros(m, dtype=self.vec3, device=self.device)

    def set_iterations(self, max_iters: int | None = None, check_every: int | None = None,
                       tol: float | None = None) -> None:
        """Change the stopping rule (reallocates the device history when max_iters grows)."""
        if tol is not None:
            self.tol = float(tol)
        if check_every is not None:
            self.check_every = int(check_every)
        if max_iters is not None and int(max_iters) != self.max_iters:
            self.max_iters = int(max_iters)
            self._alloc_history()

    def reset_warm_start(self) -> None:
        for x in self._x.values():
            x.zero_()

    @property
    def capturable(self) -> bool:
        """CUDA and fixed mode (no read-back) with the Jacobi or dense-inverse steps; the
        factor's one-thread substitution is the CPU's preconditioner."""
        return self.device.is_cuda and self.check_every <= 0 and self._factor is None

    # -- the solve ---------------------------------------------------------------------------

    def _launch_reduced(self, kernel, inputs: list) -> None:
        """Launch a kernel that sums over rows with ``block_atomic_add``: one thread per row,
        the grid padded to whole blocks (the spare threads add zero)."""
        dim = -(-self.n // REDUCE_BLOCK) * REDUCE_BLOCK
        wp.launch(kernel, dim=dim, inputs=inputs, device=self.device, block_dim=REDUCE_BLOCK,
                  record_tape=False)

    def _run(self, b: wp.array, x: wp.array) -> int:
        """Solve on the device from the current contents of ``x``; returns the iterations run
        (``rr[k]`` then holds the squared residual of the result, except after a fixed-mode
        refinement, which leaves it to ``stats``)."""
        if self._factor is not None:
            return self._run_factor(b, x)  # sets bb and rr itself
        self._rr.zero_()
        self._bb.zero_()
        self._launch_reduced(pk.squared_norms, [b, self._bb])
        if self._minv is not None:
            return self._run_refinement(b, x)
        return self._run_cg(b, x)

    def _skips_final_residual(self, k: int) -> bool:
        """Whether a refinement that has run k steps stops without its result's residual:
        in fixed mode nothing reads it (a diagnostic only), so its kernel stays out of the hot
        path and stats() computes it on demand."""
        return self._refines and self.check_every <= 0 and k > 0 and k == self.max_iters

    def _factor_step(self, b: wp.array, x: wp.array, k: int, mode: int) -> None:
        """One ``lu_refinement_step`` launch (mode 0: residual, 1: residual and correction,
        2: solve from zero). Its launch is recorded once per (b, x, k, mode) and replayed:
        packing its 21 arguments costs a tenth of a 5k-vertex solve on the CPU."""
        key = (b.ptr, x.ptr, k, mode)
        entry = self._factor_launches.get(key)
        if entry is None:
            if len(self._factor_launches) >= 16:  # b or x changing every call: do not hoard
                self._factor_launches.clear()
            cmd = wp.launch(pk.lu_refinement_step, dim=1, device=self.device,
                            record_tape=False, record_cmd=True,
                            inputs=[self.offsets, self.columns, self.values, b, x,
                                    *self._factor, self._yd, self._bb, self._rr, k, mode])
            # the recorded launch holds raw pointers: keep b and x alive with it
            entry = self._factor_launches[key] = (cmd, b, x)
        entry[0].launch()

    def _run_factor(self, b: wp.array, x: wp.array) -> int:
        """Iterative refinement with the sparse factor, one launch per step (see
        ``_run_refinement``). Fixed mode starts from zero, where the first step is the plain
        substitution ``A⁻¹ b`` (an exact factor gains nothing from a warm start, and its
        residual would cost a fifth of the solve); tol mode measures each residual before it
        corrects."""
        if self.check_every <= 0:
            if self.max_iters == 0:
                self._factor_step(b, x, 0, 0)
            for k in range(self.max_iters):
                self._factor_step(b, x, k, 2 if k == 0 else 1)
            return self.max_iters
        previous = np.inf
        k = 0
        while True:
            self._factor_step(b, x, k, 0)
            if k == self.max_iters or self._converged(k):
                return k
            rel = self._rel_residual(k)
            if rel > 0.5 * previous:  # rounding-limited: see _run_refinement
                return k
            previous = rel
            self._factor_step(b, x, k, 1)
            k += 1

    def _run_refinement(self, b: wp.array, x: wp.array) -> int:
        """Iterative refinement with the dense inverse M: ``x += M (b - L x)``. Each step
        multiplies the error by ``I - M L``, whose size is the rounding of M (about
        ``cond(L) eps``): one step from a warm start, a few from zero."""
        dev, n = self.device, self.n
        csr = [self.offsets, self.columns, self.values]
        grid = ((n + self.dense_chunk - 1) // self.dense_chunk, self._minv.shape[1])
        k = 0
        previous = np.inf
        while True:
            if self._skips_final_residual(k):
                return k
            self._launch_reduced(pk.residual, [*csr, b, self._bb, x, self._r, self._rr, k])
            if k == self.max_iters:
                return k
            if self.check_every > 0:
                if self._converged(k):
                    return k
                # Stop where rounding (float32: about cond(L) eps) keeps the residual from
                # halving: further steps cannot reach a tolerance below that level.
                rel = self._rel_residual(k)
                if rel > 0.5 * previous:
                    return k
                previous = rel
            # The correction is summed in float64 in its own buffer: the chunks' partial sums
            # cancel heavily, and adding them to x directly would round each at |x|'s scale.
            self._zd.zero_()
            wp.launch(pk.dense_symmetric_matvec, dim=grid, device=dev, record_tape=False,
                      inputs=[self._minv, self._r, self.dense_chunk, self._zd])
            wp.launch(pk.add_correction, dim=n, device=dev, record_tape=False,
                      inputs=[self._zd, x])
            k += 1

    def _run_cg(self, b: wp.array, x: wp.array) -> int:
        """Jacobi-preconditioned CG from the current contents of ``x``."""
        dev, n = self.device, self.n
        csr = [self.offsets, self.columns, self.values]
        tol2 = self.scalar(self.tol * self.tol)
        self._rz.zero_()
        self._pap.zero_()
        self._launch_reduced(pk.cg_init, [*csr, self.inv_diag, b, self._bb, x, self._r,
                                          self._z, self._p, self._rz, self._rr])
        k = 0
        if self.check_every > 0 and self._converged(0):
            return 0  # the warm start already meets the tolerance
        while k < self.max_iters:
            self._launch_reduced(pk.cg_matvec, [*csr, self._p, self._ap, self._pap, k])
            self._launch_reduced(pk.cg_update, [self.inv_diag, self._p, self._ap, x, self._r,
                                                self._z, self._rz, self._pap, self._rr,
                                                self._bb, tol2, k])
            wp.launch(pk.cg_direction, dim=n, device=dev, record_tape=False,
                      inputs=[self._z, self._rz, self._p, k])
            k += 1
            if self.check_every > 0 and (k % self.check_every == 0 or k == self.max_iters):
                if self._converged(k):
                    break
        return k

    def _converged(self, k: int) -> bool:
        rr = self._rr.numpy()[k]
        bb = self._bb.numpy()[0]
        return bool(np.all(rr <= (self.tol**2) * bb))

    def _rel_residual(self, k: int) -> float:
        rr = self._rr.numpy()[k].astype(np.float64)
        bb = self._bb.numpy()[0].astype(np.float64)
        rel = np.sqrt(rr / np.where(bb > 0, bb, 1.0))
        return float(np.max(np.where(bb > 0, rel, np.sqrt(rr))))

    def solve(self, b: wp.array, out: wp.array, which: str = "forward") -> wp.array:
        """Solve ``L out = b`` (``[n]`` vec3 arrays), not taped (``solve_recorded`` is).

        In tol mode the residual is read back and kept in ``last_stats[which]``; in fixed mode
        nothing is read back (call ``stats(which)`` to read it on demand).
        """
        x = self._x[which]
        if not self.warm_start:
            x.zero_()
        k = self._run(b, x)
        self._pending[which] = self._skips_final_residual(k)
        self._last_k[which] = k
        self._last[which] = (b, out)
        wp.copy(out, x)
        if self.check_every > 0:
            self.last_stats[which] = SolveStats(k, self._rel_residual(k))
        return out

    def stats(self, which: str = "forward") -> SolveStats:
        """Iterations and relative residual of the last ``which`` solve (synchronises)."""
        k = self._last_k[which]
        if not self._pending.get(which, False):
            return SolveStats(k, self._rel_residual(k))
        # the fixed-mode refinement skipped it: b - L x of that solve's b and x, now
        b, _ = self._last[which]
        csr = [self.offsets, self.columns, self.values]
        self._rr.zero_()
        self._bb.zero_()
        self._launch_reduced(pk.squared_norms, [b, self._bb])
        self._launch_reduced(pk.residual, [*csr, b, self._bb, self._x[which], self._r,
                                           self._rr, 0])
        return SolveStats(k, self._rel_residual(0))


class _CSRSolverCholesky(_TapedSolve):
    """Prefactored sparse Cholesky (CHOLMOD through ``cholespy``) of the same pinned matrix,
    with the same interface as ``_CSRSolverCG``. The factorisation happens once; each solve is
    two triangular solves. On the CPU it is much faster than CG (see bench/poisson.py); on CUDA
    it synchronises, so it cannot be captured in a CUDA graph.
    """

    def __init__(self, offsets: wp.array, columns: wp.array, values: wp.array, *,
                 dtype: str = "float64"):
        import torch
        from cholespy import CholeskySolverD, CholeskySolverF, MatrixType

        self.scalar, self.vec3, _, _ = dtype_types(dtype)
        self.dtype = dtype
        self.device = offsets.device
        self.n = offsets.shape[0] - 1
        self.offsets, self.columns, self.values = offsets, columns, values
        tdev = wp.device_to_torch(self.device)
        off = wp.to_torch(offsets).long()
        rows = torch.repeat_interleave(torch.arange(self.n, device=tdev), off[1:] - off[:-1])
        cls = CholeskySolverD if dtype == "float64" else CholeskySolverF
        self._factor = cls(self.n, rows.int(), wp.to_torch(columns), wp.to_torch(values),
                           MatrixType.COO)
        self.last_stats: dict[str, SolveStats | None] = {"forward": None, "adjoint": None}
        self._last = {}

    def solve(self, b: wp.array, out: wp.array, which: str = "forward") -> wp.array:
        """Solve ``L out = b`` (``[n]`` vec3 arrays), not taped (``solve_recorded`` is)."""
        import torch

        bt = wp.to_torch(b, requires_grad=False)
        xt = wp.to_torch(out, requires_grad=False)
        with torch.no_grad():
            self._factor.solve(bt.detach(), xt.detach())
        self._last[which] = (b, out)
        self.last_stats[which] = SolveStats(0, float("nan"))
        return out

    def stats(self, which: str = "forward") -> SolveStats:
        """Relative residual of the last ``which`` solve (host, float64; synchronises)."""
        return SolveStats(0, self.true_residual(which))


def _free_memory_bytes(device) -> int | None:
    """Free memory of a torch device in bytes (CUDA: the driver's count; CPU: available
    physical memory), or None where it cannot be told."""
    import os

    import torch

    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


# --------------------------------------------------------------------------------------------
# Solvers built from a DeformModel, and the one rule for "auto"

SOLVERS = ("auto", "cg", "cholesky")
PRECONDITIONERS = ("auto", "jacobi", "inverse", "factor")


def choose_solver(device: wp.Device, num_vertices: int, solver: str = "auto",
                  preconditioner: str = "auto", *, inverse_bytes: int | None = None,
                  max_bytes: int | None = None) -> tuple[str, str | None]:
    """The one rule for "auto": ``(solver, preconditioner)`` with both resolved.

    On CUDA, CG with the dense exact inverse (one refinement step from a warm start, CUDA-graph
    capturable) where the inverse takes at most ``max_bytes`` (``inverse_bytes``, default
    ``8 V²``: kept in float64), else Jacobi CG when CG was asked for and the prefactored
    Cholesky when "auto" was (Jacobi CG needs hundreds of iterations on these systems). On the
    CPU the prefactored Cholesky, or for CG the sparse factor applied in Warp. The
    preconditioner of the Cholesky solver is None.
    """
    if solver not in SOLVERS:
        raise ValueError(f"solver must be 'auto', 'cg' or 'cholesky', got {solver!r}")
    if preconditioner not in PRECONDITIONERS:
        raise ValueError(f"preconditioner must be 'jacobi', 'inverse', 'factor' or 'auto', "
                         f"got {preconditioner!r}")
    need = 8 * num_vertices**2 if inverse_bytes is None else int(inverse_bytes)
    fits = need <= (INVERSE_MAX_BYTES if max_bytes is None else max_bytes)
    if solver == "auto":
        solver = "cg" if device.is_cuda and fits else "cholesky"
    if solver == "cholesky":
        return solver, None
    if preconditioner == "auto":
        preconditioner = ("inverse" if fits else "jacobi") if device.is_cuda else "factor"
    return solver, preconditioner


class SolverCG(_CSRSolverCG):
    """The pinned Poisson system of a ``DeformModel`` solved by CG or refinement (see
    ``_CSRSolverCG`` for the modes and the stopping rule). Owns its workspace, the adjoint's
    output and the forward and adjoint warm starts.

    Args:
        model: the ``DeformModel`` (its pinned Laplacian, device and dtype).
        preconditioner: "jacobi", "inverse", "factor" or "auto" (``choose_solver``).
        tol: per-column relative residual (default 1e-10 in float64, 1e-6 in float32).
        max_iters, check_every: as ``_CSRSolverCG``; ``check_every=0`` is the fixed mode a
            CUDA graph can capture.
    """

    def __init__(self, model, *, preconditioner: str = "auto", tol: float | None = None,
                 max_iters: int = 5000, check_every: int | None = None,
                 warm_start: bool = True, inverse_dtype: str = "float64"):
        if tol is None:
            tol = 1e-10 if model.dtype == "float64" else 1e-6
        offsets, columns, values = model.pinned_laplacian()
        super().__init__(offsets, columns, values, dtype=model.dtype, tol=tol,
                         max_iters=max_iters, check_every=check_every, warm_start=warm_start,
                         preconditioner=preconditioner, inverse_dtype=inverse_dtype)
        self.method = "cg"


class SolverCholesky(_CSRSolverCholesky):
    """The pinned Poisson system of a ``DeformModel`` prefactored by CHOLMOD (cholespy): exact,
    the CPU's fastest; on CUDA it synchronises, so it is not capturable."""

    def __init__(self, model):
        offsets, columns, values = model.pinned_laplacian()
        super().__init__(offsets, columns, values, dtype=model.dtype)
        self.method = "cholesky"
        self.preconditioner = None


def make_solver(model, solver: str = "auto", preconditioner: str = "auto",
                **cg_options) -> SolverCG | SolverCholesky:
    """The solver ``choose_solver`` picks for ``model`` (``cg_options``: ``tol``,
    ``max_iters``, ``check_every``, ... of ``SolverCG``; ignored by the Cholesky solver)."""
    method, preconditioner = choose_solver(model.device, model.num_vertices, solver,
                                           preconditioner)
    if method == "cholesky":
        return SolverCholesky(model)
    return SolverCG(model, preconditioner=preconditioner, **cg_options)


def use_one_refinement_step(solver) -> bool:
    """Where ``solver`` refines with an exact preconditioner (the dense inverse or the sparse
    factor), make every solve one step with no stopping test: that step reaches float32
    rounding (tests/geometry/test_deform.py), and the test reads the residual back from the
    device, stalling the step twice per solve (and keeping it out of a CUDA graph). Returns
    whether it changed the solver (Jacobi CG and Cholesky are left as they are)."""
    if getattr(solver, "preconditioner", None) not in ("inverse", "factor"):
        return False
    solver.set_iterations(max_iters=1, check_every=0)
    return True
