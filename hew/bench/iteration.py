"""The benchmarked problem and iterations: the geometry iteration (:class:`HewIteration`) and the
TextDeformer-style reference beside it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import warp as wp

from hew.bench.config import FORWARD_STAGES, BenchConfig, BenchError

# --------------------------------------------------------------------------------------------
# The shared problem


@dataclass
class BenchProblem:
    """Inputs both implementations take (numpy, float32 unless said otherwise).

    vertices [V, 3] float64, faces [F, 3] int32; jacobians [F, 3, 3] (the template's, from
    ``igl.grad``: ``J[f, c, d] = dx_c / dp_d``); w [F, 3]; component [V] int64 (connected
    components, numbered by lowest vertex) and centroids [C, 3] (their template means);
    view_projection [B, 4, 4]; guidance [B, H, W, 3]; reference_opacity [B, H, W];
    landmark_ids [L, K] int32 / landmark_weights [L, K] / landmark_reference [L, 3];
    mirror_vertex / mirror_of [M] int32 (pairs v -> mirror(v)), reflected across
    ``x[mirror_axis] = mirror_center``; the three regularizer weights.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    jacobians: np.ndarray
    w: np.ndarray
    component: np.ndarray
    centroids: np.ndarray
    view_projection: np.ndarray
    resolution: int
    guidance: np.ndarray
    reference_opacity: np.ndarray
    landmark_ids: np.ndarray
    landmark_weights: np.ndarray
    landmark_reference: np.ndarray
    mirror_vertex: np.ndarray
    mirror_of: np.ndarray
    mirror_axis: int
    mirror_center: float
    landmark_weight: float
    opacity_weight: float
    symmetry_weight: float

    @property
    def num_views(self) -> int:
        return int(self.view_projection.shape[0])


def template_jacobians(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``J_f = ∇_f X`` of a mesh [F, 3, 3] from libigl's gradient operator (stacked x, y, z
    rows): ``J[f, c, d] = (G X)[d F + f, c]``."""
    import igl

    g = igl.grad(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    nf = len(faces)
    gx = np.asarray(g @ vertices)  # [3F, 3]
    return np.ascontiguousarray(gx.reshape(3, nf, 3).transpose(1, 2, 0))


def build_problem(template, cfg: BenchConfig, torch_device: torch.device) -> BenchProblem:
    """The mesh, cameras and inputs of the benchmark for a ``HeadTemplate``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from hew import render
    from hew.run.outputs import framing_cameras

    rng = np.random.default_rng(cfg.seed)
    v = np.asarray(template.vertices, np.float64)
    f = np.asarray(template.faces, np.int32)
    nv, nf = len(v), len(f)
    if template.landmarks is None or len(template.landmarks) == 0:
        raise BenchError(f"template {template.name!r} has no landmarks (L_lmk needs them)")
    if template.mirror is None or not np.any(np.asarray(template.mirror) >= 0):
        raise BenchError(f"template {template.name!r} has no mirror map (symmetry needs it)")

    j = template_jacobians(v, f)
    w = 1.0 + cfg.w_noise * rng.standard_normal((nf, 3))
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(nv, nv))
    count, labels = connected_components(adj, directed=False)
    first = np.full(count, nv)
    np.minimum.at(first, labels, np.arange(nv))
    rank = np.empty(count, np.int64)
    rank[np.argsort(first)] = np.arange(count)
    component = rank[labels]
    sizes = np.bincount(component, minlength=count).astype(np.float64)
    centroids = np.zeros((count, 3))
    np.add.at(centroids, component, v)
    centroids /= sizes[:, None]

    azimuths = np.linspace(0.0, 360.0, cfg.views, endpoint=False)
    cams = framing_cameras(v, azimuths, elevation=10.0, fov=30.0, device=torch_device)
    res = int(cfg.resolution)
    with torch.no_grad():
        vt = torch.as_tensor(v, dtype=torch.float32, device=torch_device)
        tri = torch.as_tensor(f, dtype=torch.int32, device=torch_device)
        pos = cams.clip_positions(vt)
        rast = render.rasterize(pos, tri, res)
        cov = render.coverage(rast)
        opacity = render.antialias(cov, rast, pos, tri, render.edge_wings(tri))[..., 0]
    if float(opacity.mean()) < 1e-3:
        raise BenchError("the template covers no pixels at these views")
    pixels = cfg.views * res * res
    # d(SDS)/d(image) stand-in: unit normal noise per pixel, summed: scale 1 / pixels.
    guidance = rng.standard_normal((cfg.views, res, res, 3)) / pixels

    ids, lw = template.landmarks.vertex_weights(template.faces)
    mirror = np.asarray(template.mirror, np.int64)
    known = np.flatnonzero(mirror >= 0)
    return BenchProblem(
        name=str(template.name),
        vertices=v,
        faces=f,
        jacobians=j.astype(np.float32),
        w=w.astype(np.float32),
        component=component.astype(np.int64),
        centroids=centroids.astype(np.float32),
        view_projection=cams.view_projection.cpu().numpy().astype(np.float32),
        resolution=res,
        guidance=guidance.astype(np.float32),
        reference_opacity=opacity.cpu().numpy().astype(np.float32),
        landmark_ids=ids.astype(np.int32),
        landmark_weights=lw.astype(np.float32),
        landmark_reference=template.landmarks.positions(v, f).astype(np.float32),
        mirror_vertex=known.astype(np.int32),
        mirror_of=mirror[known].astype(np.int32),
        mirror_axis=0,
        mirror_center=0.0,
        landmark_weight=float(cfg.landmark_weight),
        opacity_weight=float(cfg.opacity_weight),
        symmetry_weight=float(cfg.symmetry_weight),
    )


# --------------------------------------------------------------------------------------------
# hew: Warp arrays, tapes, one CUDA graph


class HewIteration:
    """The engine's iteration on preallocated Warp arrays (float32): the deformation is the
    product's (a ``DeformState`` through ``hew.geometry.deform``'s stages and the solver's
    recorded adjoint, as ``GeometryIteration`` runs it), the render and the terms Warp kernels.

    ``run_staged(timer)`` records each forward stage on its own ``wp.Tape`` and runs the
    backward stage by stage; ``iteration()`` records everything on one tape and runs its
    backward (what ``capture()`` puts into one CUDA graph; ``replay()`` launches it). Nothing
    in either allocates or reads back to the host after the first call.
    """

    def __init__(self, problem: BenchProblem, device, solver: str = "auto",
                 cg_iterations: int = 1, preconditioner: str = "auto", antialias_walk: int = 8):
        from hew.geometry.model import DeformModel
        from hew.geometry.solvers import make_solver
        from hew.render.renderer import Renderer

        self.device = dev = device
        self.problem = p = problem
        self.model = m = DeformModel(p.vertices, p.faces, device=dev, dtype="float32")
        self.solver = make_solver(m, solver, preconditioner, max_iters=cg_iterations,
                                  check_every=0)
        self.solver_name = "prefactored Cholesky (cholespy; the CPU default)"
        if self.solver.method == "cg":
            self.solver_name = (f"cg, {cg_iterations} fixed iterations "
                                f"[{self.solver.preconditioner}]")
        if m.num_components != len(p.centroids):
            raise BenchError(f"hew finds {m.num_components} connected components, the problem "
                             f"{len(p.centroids)}")
        nv = m.num_vertices
        b, res = p.num_views, p.resolution

        def zeros(shape, dtype, grad=True):
            return wp.zeros(shape, dtype=dtype, device=dev, requires_grad=grad)

        def array(values, dtype, grad=False):
            return wp.array(np.ascontiguousarray(values), dtype=dtype, device=dev,
                            requires_grad=grad)

        self.state = st = m.state("jw", j=p.jacobians, w=p.w, centroids=p.centroids)
        self.j, self.w, self.centroids, self.x = st.j, st.w, st.centroids, st.vertices
        self.normal_sums = zeros(nv, wp.vec3)
        self.attr = zeros((nv, 4), wp.float32)
        self.mvp = array(p.view_projection, wp.mat44)
        self.guidance = array(p.guidance, wp.float32)
        self.reference_opacity = array(p.reference_opacity, wp.float32)
        self.lm_ids = array(p.landmark_ids, wp.int32)
        self.lm_weights = array(p.landmark_weights, wp.float32)
        self.lm_reference = array(p.landmark_reference, wp.vec3)
        self.lm_points = zeros(len(p.landmark_ids), wp.vec3)
        self.sym_vertex = array(p.mirror_vertex, wp.int32)
        self.sym_mirror = array(p.mirror_of, wp.int32)
        self.terms = zeros(4, wp.float32)
        self.loss = zeros(1, wp.float32)
        self.renderer = Renderer(p.faces, nv, res, res, batch=b, device=dev,
                                 antialias_walk=antialias_walk)
        sign = np.ones(3, np.float32)
        sign[p.mirror_axis] = -1.0
        shift = np.zeros(3, np.float32)
        shift[p.mirror_axis] = 2.0 * p.mirror_center
        self._sym = (wp.vec3(*sign), wp.vec3(*shift))
        self._lanes = 256 if dev.is_cuda else 1  # CPU tiles are one thread wide
        self._pixels_per_thread = 8
        pixels = b * res * res
        self._blocks = -(-pixels // (self._lanes * self._pixels_per_thread))
        self._opacity_scale = p.opacity_weight / pixels
        self.image = None  # the renderer's antialias buffer, known after the first call
        self._render_buffers: list[wp.array] = []
        self._stage_fns: dict[str, Callable[[wp.Tape], None]] = {
            "jacobians": self._jacobians,
            "divergence": self._divergence,
            "poisson_forward": self._poisson,
            "raster": self._raster,
            "regularizers": self._regularizers,
        }
        self._tapes = {name: wp.Tape() for name in FORWARD_STAGES}
        self._tape = wp.Tape()
        self._graph = None
        wp.synchronize_device(dev)

    # forward stages (the deformation's are hew.geometry.deform's, in order) -------------------
    def _jacobians(self, tape: wp.Tape) -> None:
        from hew.geometry.deform import deform_field

        deform_field(self.model, self.state)

    def _divergence(self, tape: wp.Tape) -> None:
        from hew.geometry.deform import deform_divergence

        deform_divergence(self.model, self.state)

    def _poisson(self, tape: wp.Tape) -> None:
        from hew.geometry.deform import deform_solve

        # the solve with the solver's recorded adjoint (its buffer kept: no allocation)
        deform_solve(self.model, self.solver, self.state)

    def _raster(self, tape: wp.Tape) -> None:
        from hew_kernels import objective as ko

        m, r, dev = self.model, self.renderer, self.device
        self.normal_sums.zero_()
        wp.launch(ko.accumulate_face_normals, dim=m.num_faces, device=dev,
                  inputs=[self.x, m.faces], outputs=[self.normal_sums])
        wp.launch(ko.normal_attributes, dim=m.num_vertices, device=dev,
                  inputs=[self.normal_sums], outputs=[self.attr])
        pos = r.project(self.x, self.mvp)
        rast = r.rasterize(pos, validate=False)
        color = r.interpolate(self.attr, rast)
        self.image = r.antialias(color, rast, pos)
        if not self._render_buffers:
            self._render_buffers = [pos, rast, color, self.image]

    def _regularizers(self, tape: wp.Tape) -> None:
        from hew_kernels import objective as ko

        p, dev = self.problem, self.device
        image, guidance, ref = self.image, self.guidance, self.reference_opacity
        terms, scale = self.terms, self._opacity_scale
        terms.zero_()
        wp.launch_tiled(ko.image_terms, dim=[self._blocks], block_dim=self._lanes, device=dev,
                        inputs=[image, guidance, ref, scale, self._pixels_per_thread,
                                self._lanes], outputs=[terms], record_tape=False)

        def image_adjoint():
            wp.launch(ko.image_terms_adjoint, dim=image.shape[:3], device=dev,
                      inputs=[image, guidance, ref, scale, terms.grad], outputs=[image.grad])

        tape.record_func(image_adjoint, arrays=[image, terms])
        self.lm_points.zero_()
        wp.launch(ko.landmark_points, dim=self.lm_ids.shape, device=dev,
                  inputs=[self.x, self.lm_ids, self.lm_weights], outputs=[self.lm_points])
        wp.launch(ko.landmark_term, dim=self.lm_points.shape[0], device=dev,
                  inputs=[self.lm_points, self.lm_reference,
                          p.landmark_weight / self.lm_points.shape[0]], outputs=[terms])
        sign, shift = self._sym
        wp.launch(ko.symmetry_term, dim=self.sym_vertex.shape[0], device=dev,
                  inputs=[self.x, self.sym_vertex, self.sym_mirror, sign, shift,
                          p.symmetry_weight / self.sym_vertex.shape[0]], outputs=[terms])
        wp.launch(ko.sum_terms, dim=1, device=dev, inputs=[terms], outputs=[self.loss])

    # running ---------------------------------------------------------------------------------
    def _gradients(self) -> list[wp.array]:
        arrays = [self.normal_sums, self.attr, self.lm_points, self.terms, self.loss,
                  *self._render_buffers]
        return self.state.gradient_buffers() + [a.grad for a in arrays if a.grad is not None]

    def _zero_gradients(self) -> None:
        for g in self._gradients():
            g.zero_()

    def _sync(self) -> None:
        wp.synchronize_device(self.device)

    def run_staged(self, timer: dict[str, list[float]] | None = None) -> None:
        """One iteration, each stage on its own tape; with ``timer``, the milliseconds of each
        stage (synchronised before and after) are appended to ``timer[stage]``."""

        def timed(name: str, fn: Callable[[], None]) -> None:
            if timer is None:
                fn()
                return
            self._sync()
            t0 = time.perf_counter()
            fn()
            self._sync()
            timer.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)

        for name in FORWARD_STAGES:
            tape = self._tapes[name]
            tape.reset()

            def forward(tape=tape, name=name):
                with tape:
                    self._stage_fns[name](tape)

            timed(name, forward)
        self._zero_gradients()
        t = self._tapes
        timed("regularizers_backward", lambda: t["regularizers"].backward(loss=self.loss))
        timed("raster_backward", lambda: t["raster"].backward())
        timed("poisson_adjoint", lambda: t["poisson_forward"].backward())
        timed("divergence_backward", lambda: t["divergence"].backward())
        timed("jacobians_backward", lambda: t["jacobians"].backward())

    def iteration(self) -> None:
        """Forward and backward of the whole iteration on one tape (no host synchronisation)."""
        tape = self._tape
        tape.reset()
        with tape:
            for name in FORWARD_STAGES:
                self._stage_fns[name](tape)
        self._zero_gradients()
        tape.backward(loss=self.loss)

    @property
    def capturable(self) -> bool:
        """A CUDA device and the CG solver (cholespy's solve synchronises the host)."""
        return self.device.is_cuda and self.solver.capturable

    def capture(self) -> None:
        """Capture ``iteration()`` as one CUDA graph (run it once first: buffers, modules)."""
        if not self.capturable:
            raise BenchError("a CUDA graph needs a CUDA device and the CG solver")
        self._sync()
        with wp.ScopedCapture(device=self.device) as capture:
            self.iteration()
        self._graph = capture.graph

    def replay(self) -> None:
        wp.capture_launch(self._graph)

    # results ---------------------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        return self.x.numpy().astype(np.float64)

    def grad_w(self) -> np.ndarray:
        return self.w.grad.numpy().astype(np.float64)

    def loss_terms(self) -> dict[str, float]:
        t = self.terms.numpy().astype(np.float64)
        return {"guidance": t[0], "opacity": t[1], "landmark": t[2], "symmetry": t[3],
                "total": float(self.loss.numpy()[0])}

    def poisson_residual(self) -> float:
        return float(self.solver.true_residual("forward"))


# --------------------------------------------------------------------------------------------
# The reference: eager torch, igl.grad, cholespy, nvdiffrast


class _CholeskySolve(torch.autograd.Function):
    """x = L⁻¹ b through a prefactored cholespy factor; the adjoint is the same solve."""

    @staticmethod
    def forward(ctx, factor, b):
        x = torch.empty_like(b)
        factor.solve(b.detach().contiguous(), x)
        ctx.factor = factor
        return x

    @staticmethod
    def backward(ctx, grad_x):
        grad_b = torch.empty_like(grad_x)
        ctx.factor.solve(grad_x.contiguous(), grad_b)
        return None, grad_b


class ReferenceIteration:
    """The same iteration as TextDeformer-style code writes it (eager torch, float32)."""

    def __init__(self, problem: BenchProblem, torch_device: torch.device,
                 antialias_walk: int = 8, use_nvdiffrast: bool = True):
        import igl
        import scipy.sparse as sp
        from cholespy import CholeskySolverF, MatrixType

        from hew import render

        self.problem = p = problem
        self.tdev = dev = torch_device
        v, f = p.vertices, p.faces
        nv, nf = len(v), len(f)
        kw = {"device": dev, "dtype": torch.float32}
        g = igl.grad(v, f.astype(np.int64)).tocsr()  # [3F, V], rows x..., y..., z...
        mass = np.tile(igl.doublearea(v, f.astype(np.int64)), 3)
        gtm = (g.T @ sp.diags(mass)).tocoo()  # ∇ᵀ A: [V, 3F]
        self.gtm = torch.sparse_coo_tensor(
            torch.as_tensor(np.vstack([gtm.row, gtm.col]), dtype=torch.long),
            torch.as_tensor(gtm.data, dtype=torch.float32), gtm.shape, check_invariants=True,
        ).coalesce().to(dev)
        lap = (g.T @ sp.diags(mass) @ g).tocsr()  # L = ∇ᵀ A ∇ (= -2 cotmatrix)
        comp = p.component
        pinned = np.zeros(nv, bool)
        for c in range(len(p.centroids)):
            pinned[np.flatnonzero(comp == c)[0]] = True  # TextDeformer pins vertex 0
        free = np.flatnonzero(~pinned)
        lff = lap[free][:, free].tocoo()
        t0 = time.perf_counter()
        self.factor = CholeskySolverF(
            len(free),
            torch.as_tensor(lff.row, dtype=torch.int32, device=dev),
            torch.as_tensor(lff.col, dtype=torch.int32, device=dev),
            torch.as_tensor(lff.data, dtype=torch.float64, device=dev),
            MatrixType.COO,
        )
        self.factor_ms = (time.perf_counter() - t0) * 1e3
        self.free = torch.as_tensor(free, device=dev)
        self.num_vertices, self.num_faces = nv, nf
        self.comp = torch.as_tensor(comp, device=dev)
        counts = np.bincount(comp, minlength=len(p.centroids)).astype(np.float32)
        self.inv_counts = torch.as_tensor(1.0 / counts, **kw)[:, None]
        self.centroids = torch.as_tensor(p.centroids, **kw)
        self.J = torch.as_tensor(p.jacobians, **kw).contiguous()
        self.w = torch.as_tensor(p.w, **kw).requires_grad_(True)
        # nvdiffrast requires contiguous int32 triangles (f may be a strided view)
        self.tri = torch.as_tensor(f, dtype=torch.int32, device=dev).contiguous()
        self.mvp = torch.as_tensor(p.view_projection, **kw)
        self.guidance = torch.as_tensor(p.guidance, **kw)
        self.reference_opacity = torch.as_tensor(p.reference_opacity, **kw)[..., None]
        self.lm_ids = torch.as_tensor(p.landmark_ids.astype(np.int64), device=dev)
        self.lm_weights = torch.as_tensor(p.landmark_weights, **kw)
        self.lm_reference = torch.as_tensor(p.landmark_reference, **kw)
        self.sym_vertex = torch.as_tensor(p.mirror_vertex.astype(np.int64), device=dev)
        self.sym_mirror = torch.as_tensor(p.mirror_of.astype(np.int64), device=dev)
        self.res = p.resolution
        self.walk = antialias_walk
        self.wings = render.edge_wings(self.tri)
        self.rasterizer, self.rasterizer_note = "hew.render torch ops", None
        self._dr = None
        if use_nvdiffrast and dev.type == "cuda":
            try:
                import nvdiffrast.torch as dr

                self._glctx = dr.RasterizeCudaContext(device=dev)
                self._topology = dr.antialias_construct_topology_hash(self.tri)
                self._dr = dr
                self.rasterizer = f"nvdiffrast {getattr(dr, '__version__', '')}".strip()
            except Exception as exc:  # not installed, or no CUDA rasterizer on this GPU
                self.rasterizer_note = f"nvdiffrast not usable ({exc}); hew's torch raster ops"
        elif use_nvdiffrast:
            self.rasterizer_note = "nvdiffrast needs CUDA; hew's torch raster ops"
        else:
            self.rasterizer_note = "nvdiffrast not requested; hew's torch raster ops"
        # nvdiffrast's row 0 is y_ndc = -1, hew's +1: flipping clip y gives hew's image rows.
        self._flip = torch.tensor([1.0, -1.0, 1.0, 1.0], **kw)
        self.solver = f"cholespy CHOLMOD ({'GPU' if dev.type == 'cuda' else 'CPU'} solve)"
        self.x = self.terms = None

    def _sync(self) -> None:
        if self.tdev.type == "cuda":
            torch.cuda.synchronize(self.tdev)

    # stages ------------------------------------------------------------------------------------
    def _jacobians(self) -> torch.Tensor:
        return self.w[:, :, None] * self.J

    def _divergence(self, h: torch.Tensor) -> torch.Tensor:
        stacked = h.permute(2, 0, 1).reshape(3 * self.num_faces, 3)  # rows like igl.grad
        return torch.sparse.mm(self.gtm, stacked)

    def _poisson(self, rhs: torch.Tensor) -> torch.Tensor:
        x_free = _CholeskySolve.apply(self.factor, rhs.index_select(0, self.free))
        x0 = torch.zeros_like(rhs).index_copy(0, self.free, x_free)
        sums = torch.zeros_like(self.centroids).index_add(0, self.comp, x0)
        return x0 + (self.centroids - sums * self.inv_counts)[self.comp]

    def _raster(self, x: torch.Tensor) -> torch.Tensor:
        from hew import render

        normals = render.vertex_normals(x, self.tri)
        attr = torch.cat([normals, torch.ones_like(normals[:, :1])], -1).contiguous()
        homog = torch.cat([x, torch.ones_like(x[:, :1])], -1)
        pos = torch.einsum("vj,bij->bvi", homog, self.mvp).contiguous()
        res = (self.res, self.res)
        if self._dr is not None:
            dr = self._dr
            pos = (pos * self._flip).contiguous()
            rast, _ = dr.rasterize(self._glctx, pos, self.tri, res)
            img, _ = dr.interpolate(attr, rast, self.tri)
            return dr.antialias(img, rast, pos, self.tri, topology_hash=self._topology)
        rast = render.rasterize(pos, self.tri, res, validate=False)
        img = render.interpolate(attr, rast, self.tri, validate=False)
        return render.antialias(img, rast, pos, self.tri, self.wings, validate=False,
                                max_walk=self.walk)

    def _regularizers(self, image: torch.Tensor, x: torch.Tensor) -> dict[str, torch.Tensor]:
        from hew import objectives as L

        p = self.problem
        terms = {
            "guidance": (self.guidance * image[..., :3]).sum(),
            "opacity": p.opacity_weight * L.opacity_loss(image[..., 3:], self.reference_opacity),
            "landmark": p.landmark_weight * L.landmark_loss(x, self.lm_ids, self.lm_weights,
                                                            self.lm_reference),
            "symmetry": p.symmetry_weight * (
                x[self.sym_vertex]
                - L.reflect(x[self.sym_mirror], p.mirror_axis, p.mirror_center)
            ).square().sum(-1).mean(),
        }
        terms["total"] = terms["guidance"] + terms["opacity"] + terms["landmark"] + terms[
            "symmetry"]
        return terms

    # running -----------------------------------------------------------------------------------
    def iteration(self) -> None:
        """Forward and ``loss.backward()`` as one eager autograd graph."""
        self.w.grad = None
        x = self._poisson(self._divergence(self._jacobians()))
        terms = self._regularizers(self._raster(x), x)
        terms["total"].backward()
        self.x, self.terms = x, terms

    def run_staged(self, timer: dict[str, list[float]] | None = None) -> None:
        """One iteration with the autograd graph cut at every stage boundary, so each stage's
        forward and backward can be timed on its own (synchronised before and after)."""

        def timed(name, fn):
            if timer is None:
                return fn()
            self._sync()
            t0 = time.perf_counter()
            out = fn()
            self._sync()
            timer.setdefault(name, []).append((time.perf_counter() - t0) * 1e3)
            return out

        def cut(t):
            return t.detach().requires_grad_(True)

        self.w.grad = None
        h = timed("jacobians", self._jacobians)
        h_in = cut(h)
        rhs = timed("divergence", lambda: self._divergence(h_in))
        rhs_in = cut(rhs)
        x = timed("poisson_forward", lambda: self._poisson(rhs_in))
        x_in = cut(x)
        image = timed("raster", lambda: self._raster(x_in))
        image_in = cut(image)
        terms = timed("regularizers", lambda: self._regularizers(image_in, x_in))
        timed("regularizers_backward", lambda: terms["total"].backward())
        timed("raster_backward", lambda: image.backward(image_in.grad))
        timed("poisson_adjoint", lambda: x.backward(x_in.grad))
        timed("divergence_backward", lambda: rhs.backward(rhs_in.grad))
        timed("jacobians_backward", lambda: h.backward(h_in.grad))
        self.x, self.terms = x, terms

    def vertices(self) -> np.ndarray:
        return self.x.detach().cpu().numpy().astype(np.float64)

    def grad_w(self) -> np.ndarray:
        return self.w.grad.detach().cpu().numpy().astype(np.float64)

    def loss_terms(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in self.terms.items()}
