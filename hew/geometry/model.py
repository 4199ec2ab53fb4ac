"""The static deformation model of a template mesh: topology, the per-face gradient operator,
the cotangent Laplacian, areas and connected components, built once (Newton-style ``Model``).

The per-step buffers are a ``DeformState`` (``state``) (``model.state()``); the Poisson solvers
are their own objects built from a model (``solvers.SolverCG``, ``SolverCholesky``,
``make_solver``); ``hew.geometry.deform.deform(model, solver, state)`` runs the map.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import warp as wp
import warp.sparse as wps

from hew.device import resolve_device
from hew.geometry.deform import deform, jacobians
from hew.geometry.solvers import INVERSE_MAX_BYTES, dtype_types, make_solver
from hew.geometry.state import DeformState
from hew_kernels import jacobian as jk
from hew_kernels import poisson as pk


class DeformModel:
    """Operators of a template mesh for Jacobian-field deformation.

    Args:
        vertices: ``[V, 3]`` template positions.
        faces: ``[F, 3]`` triangle corner indices (consistently wound; several connected
            components allowed, each solved with its own constraint).
        device: Warp device (default: CUDA when present, else CPU).
        dtype: "float64" or "float32" for every operator and the solve.

    The model holds no solver: build one from it (``hew.geometry.solvers.make_solver(model)``,
    "auto" being ``solvers.choose_solver``'s rule, or ``SolverCG(model, ...)`` /
    ``SolverCholesky(model)``).

    Attributes:
        face_grads: ``[F]`` mat33, rows = hat-function gradients of the face's corners.
        double_area: ``[F]`` twice the face areas.
        laplacian: the cotangent Laplacian ``L = ∇ᵀ A ∇`` as a Warp BSR matrix, unpinned
            (``-2 x igl.cotmatrix``).
        component_of_vertex: ``[V]`` int32 component id; ``num_components``; ``pinned_vertex``
            ``[C]`` (the lowest vertex of each component, pinned inside the solve).
        centroids: ``[C, 3]`` per-component vertex means of the template (numpy).
    """

    INVERSE_MAX_BYTES = INVERSE_MAX_BYTES  # hew.geometry.solvers's, read by choose_solver only

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        *,
        device=None,
        dtype: str = "float64",
    ):
        from hew.mesh.validate import validate_mesh

        vertices = np.asarray(vertices)
        faces = np.asarray(faces)
        report = validate_mesh(vertices, faces, allow_boundary=True)
        self.device = resolve_device(device)
        self.dtype = dtype
        self.scalar, self.vec3, self.mat33, self.np_dtype = dtype_types(dtype)
        self.num_vertices = int(vertices.shape[0])
        self.num_faces = int(faces.shape[0])
        self.rest_vertices = np.array(vertices, dtype=np.float64)
        self.faces_np = np.array(faces, dtype=np.int32)
        dev = self.device

        self.faces = wp.array(self.faces_np, dtype=wp.vec3i, device=dev)
        self.rest = wp.array(self.rest_vertices.astype(self.np_dtype), dtype=self.vec3, device=dev)
        self.face_grads = wp.zeros(self.num_faces, dtype=self.mat33, device=dev)
        self.double_area = wp.zeros(self.num_faces, dtype=self.scalar, device=dev)
        wp.launch(jk.face_hat_gradients, dim=self.num_faces, device=dev,
                  inputs=[self.rest, self.faces, self.face_grads, self.double_area])

        # Components as validation found them (scipy numbers them by their lowest vertex).
        count, comp = report.num_components, report.component_of_vertex.astype(np.int32)
        self.num_components = count
        self.component_of_vertex = comp
        first = np.full(count, self.num_vertices, dtype=np.int64)
        np.minimum.at(first, comp, np.arange(self.num_vertices))
        self.pinned_vertex = first.astype(np.int32)
        counts = np.bincount(comp, minlength=count).astype(np.float64)
        self.component_sizes = counts.astype(np.int64)
        sums = np.zeros((count, 3))
        np.add.at(sums, comp, self.rest_vertices)
        self.centroids = sums / counts[:, None]

        self.component = wp.array(comp, dtype=wp.int32, device=dev)
        self.inv_component_count = wp.array((1.0 / counts).astype(self.np_dtype),
                                            dtype=self.scalar, device=dev)
        pinned = np.zeros(self.num_vertices, dtype=np.int32)
        pinned[self.pinned_vertex] = 1
        self.pinned = wp.array(pinned, dtype=wp.int32, device=dev)

        self.laplacian = self._assemble_laplacian()
        self._pinned_system = self._pinned_csr()

    def state(self, mode: str = "jw", **initial) -> DeformState:
        """A ``DeformState`` with every buffer of ``mode`` preallocated (``initial``: ``j``,
        ``w``, ``centroids`` or ``offsets`` start values; default the template's)."""
        return DeformState(self, mode, **initial)

    def pinned_laplacian(self) -> tuple[wp.array, wp.array, wp.array]:
        """CSR ``(offsets [V+1], columns [nnz], values [nnz])`` of L with each component's
        pinned row and column replaced by the identity's: the solvers' system (shared, do not
        write)."""
        return self._pinned_system

    # -- operators ---------------------------------------------------------------------------

    def _assemble_laplacian(self) -> wps.BsrMatrix:
        n9 = 9 * self.num_faces
        dev = self.device
        rows = wp.zeros(n9, dtype=wp.int32, device=dev)
        cols = wp.zeros(n9, dtype=wp.int32, device=dev)
        vals = wp.zeros(n9, dtype=self.scalar, device=dev)
        wp.launch(jk.laplacian_triplets, dim=self.num_faces, device=dev,
                  inputs=[self.faces, self.face_grads, self.double_area, rows, cols, vals])
        n = self.num_vertices
        return wps.bsr_from_triplets(n, n, rows, cols, vals, prune_numerical_zeros=False)

    def _pinned_csr(self) -> tuple[wp.array, wp.array, wp.array]:
        lap = self.laplacian
        offsets = wp.clone(lap.offsets[: self.num_vertices + 1])
        nnz = self._nnz()
        columns = wp.clone(lap.columns[:nnz])
        values = wp.clone(lap.values[:nnz])
        wp.launch(pk.csr_pin_rows_cols, dim=self.num_vertices, device=self.device,
                  inputs=[offsets, columns, self.pinned, values])
        return offsets, columns, values

    def _nnz(self) -> int:
        # BsrMatrix.nnz is the triplet capacity; the merged count is the last row offset.
        return int(self.laplacian.offsets.numpy()[self.num_vertices])

    def laplacian_scipy(self) -> sp.csr_matrix:
        """The unpinned cotangent Laplacian ``L = ∇ᵀ A ∇`` as scipy CSR (``[V, V]``)."""
        lap = self.laplacian
        nnz = self._nnz()
        n = self.num_vertices
        return sp.csr_matrix(
            (lap.values.numpy()[:nnz].astype(np.float64), lap.columns.numpy()[:nnz],
             lap.offsets.numpy()[: n + 1]), shape=(n, n))

    def gradient_scipy(self) -> sp.csr_matrix:
        """The gradient operator ``∇`` as scipy CSR ``[3F, V]`` stacked like ``igl.grad``
        (all x rows, then y, then z)."""
        g = self.face_grads.numpy().astype(np.float64)  # [F, corner, coord]
        nf = self.num_faces
        rows, cols, vals = [], [], []
        for d in range(3):
            for k in range(3):
                rows.append(d * nf + np.arange(nf))
                cols.append(self.faces_np[:, k])
                vals.append(g[:, k, d])
        rows, cols, vals = map(np.concatenate, (rows, cols, vals))
        return sp.csr_matrix((vals, (rows, cols)), shape=(3 * nf, self.num_vertices))

    # -- numpy conveniences (one solve each; the optimisation path uses hew.geometry.deform) --

    def to_vec3(self, x: np.ndarray, requires_grad: bool = False) -> wp.array:
        return wp.array(np.asarray(x, dtype=self.np_dtype), dtype=self.vec3, device=self.device,
                        requires_grad=requires_grad)

    def to_mat33(self, m: np.ndarray, requires_grad: bool = False) -> wp.array:
        return wp.array(np.asarray(m, dtype=self.np_dtype), dtype=self.mat33, device=self.device,
                        requires_grad=requires_grad)

    def jacobians(self, vertices: np.ndarray) -> np.ndarray:
        """Per-face Jacobians ``J_f = ∇_f X`` of positions ``[V, 3]`` -> ``[F, 3, 3]``
        (``J[f, c, d] = dX_c / dp_d`` over the template's triangles)."""
        x = self.to_vec3(self._check_vertices(vertices))
        return jacobians(self, x).numpy().astype(np.float64)

    def component_centroids(self, vertices: np.ndarray) -> np.ndarray:
        """Per-component vertex means ``[C, 3]`` of positions ``[V, 3]``."""
        v = self._check_vertices(vertices)
        sums = np.zeros((self.num_components, 3))
        np.add.at(sums, self.component_of_vertex, v)
        return sums / self.component_sizes[:, None]

    def solve(self, H: np.ndarray, centroids: np.ndarray | None = None, solver=None
              ) -> np.ndarray:
        """Vertices ``[V, 3]`` minimising ``sum_f |f| ||∇_f X - H_f||²`` for ``H [F, 3, 3]``,
        each component's vertex mean placed at ``centroids [C, 3]`` (default: the template's),
        by ``solver`` (default: a fresh ``make_solver(model)``; pass one to solve repeatedly)."""
        H = np.asarray(H, dtype=np.float64)
        if H.shape != (self.num_faces, 3, 3) or not np.all(np.isfinite(H)):
            raise ValueError(f"H must be a finite [{self.num_faces}, 3, 3] array, got {H.shape}")
        c = self.centroids if centroids is None else np.asarray(centroids, dtype=np.float64)
        if c.shape != (self.num_components, 3):
            raise ValueError(f"centroids must be [{self.num_components}, 3] (one per connected "
                             f"component), got {c.shape}")
        state = self.state("j", j=H, centroids=c)
        deform(self, make_solver(self) if solver is None else solver, state)
        return state.vertices.numpy().astype(np.float64)

    def _check_vertices(self, vertices: np.ndarray) -> np.ndarray:
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (self.num_vertices, 3):
            raise ValueError(f"vertices must be [{self.num_vertices}, 3], got {v.shape}")
        if not np.all(np.isfinite(v)):
            bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))[:10]
            raise ValueError(f"vertices contain non-finite coordinates (rows {bad.tolist()})")
        return v
