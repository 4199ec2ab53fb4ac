"""The benchmarked problem and iterations: the product's geometry step (the ``GeometryIteration``
that ``hew generate`` builds, :func:`generate_step`) and the TextDeformer-style reference
(:class:`ReferenceIteration`) beside it, on the same mesh, views, inputs and loss.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from hew.bench.config import BenchConfig, BenchError

# SD 1.5's input size (UNet sample 64 x VAE scale 8): SDSGuidance.resolution, the size the
# generate step draws its ControlNet condition at.
GUIDANCE_RESOLUTION = 512

# --------------------------------------------------------------------------------------------
# The shared problem


@dataclass
class BenchProblem:
    """Inputs both implementations take (numpy, float32 unless said otherwise).

    vertices [V, 3] float64, faces [F, 3] int32; jacobians [F, 3, 3] (the template's, from
    ``igl.grad``: ``J[f, c, d] = dx_c / dp_d``); w [F, 3]; component [V] int64 (connected
    components, numbered by lowest vertex) and centroids [C, 3] (their template means);
    cameras (``hew.render.Cameras``, B views, on the benchmark's device) with their
    view_projection and view [B, 4, 4]; guidance [B, H, W, 3], the fixed d(SDS)/d(image) that
    stands in for the diffusion model's; reference_opacity [B, H, W] (the template's: the
    contour reference); landmark_ids [L, K] int32 / landmark_weights [L, K] /
    landmark_reference [L, 3] (the template's landmarks); the generate step's background and
    its landmark and contour weights.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    jacobians: np.ndarray
    w: np.ndarray
    component: np.ndarray
    centroids: np.ndarray
    cameras: object
    view_projection: np.ndarray
    view: np.ndarray
    resolution: int
    guidance: np.ndarray
    reference_opacity: np.ndarray
    landmark_ids: np.ndarray
    landmark_weights: np.ndarray
    landmark_reference: np.ndarray
    background: float
    landmark_weight: float
    contour_weight: float

    @property
    def num_views(self) -> int:
        return int(self.view_projection.shape[0])


def generate_config(cfg: BenchConfig, torch_device: torch.device):
    """The ``GenerateConfig`` of the benchmarked step: ``hew generate``'s defaults (weights,
    learning rates, symmetry, background) with ``cfg.views`` views of ``cfg.resolution``² per
    step; geometry only (the texture stage is not the engine's)."""
    from hew.generate.config import GenerateConfig

    return GenerateConfig(resolution=cfg.resolution, views_per_step=cfg.views, seed=cfg.seed,
                          texture_from=1.0, turntable=False, device=str(torch_device))


def template_jacobians(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``J_f = ∇_f X`` of a mesh [F, 3, 3] from libigl's gradient operator (stacked x, y, z
    rows): ``J[f, c, d] = (G X)[d F + f, c]``."""
    import igl

    g = igl.grad(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))
    nf = len(faces)
    gx = np.asarray(g @ vertices)  # [3F, 3]
    return np.ascontiguousarray(gx.reshape(3, nf, 3).transpose(1, 2, 0))


def build_problem(template, cfg: BenchConfig, torch_device: torch.device) -> BenchProblem:
    """The mesh, cameras and inputs of the benchmark for a ``HeadTemplate`` (it needs
    MediaPipe landmarks, for the condition and L_lmk, and a mirror map, for the symmetry)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from hew import render
    from hew.run.outputs import framing_cameras

    gen = generate_config(cfg, torch_device)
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
    return BenchProblem(
        name=str(template.name),
        vertices=v,
        faces=f,
        jacobians=j.astype(np.float32),
        w=w.astype(np.float32),
        component=component.astype(np.int64),
        centroids=centroids.astype(np.float32),
        cameras=cams,
        view_projection=cams.view_projection.cpu().numpy().astype(np.float32),
        view=cams.view.cpu().numpy().astype(np.float32),
        resolution=res,
        guidance=guidance.astype(np.float32),
        reference_opacity=opacity.cpu().numpy().astype(np.float32),
        landmark_ids=ids.astype(np.int32),
        landmark_weights=lw.astype(np.float32),
        landmark_reference=template.landmarks.positions(v, f).astype(np.float32),
        background=float(gen.background),
        landmark_weight=float(gen.regularizers.landmark),
        contour_weight=float(gen.regularizers.contour),
    )


# --------------------------------------------------------------------------------------------
# hew: the product's geometry step


class FixedGuidance:
    """Stands in for ``hew.guidance.SDSGuidance`` in the benchmarked step (same call and
    ``resolution``): the "SDS" value is ``<g, images>``, so the gradient that reaches the
    renders is the problem's fixed ``g`` [B, H, W, 3] and no diffusion model is needed. The
    generate step around it (the condition drawn for it, the pull-back through the engine) is
    the product's."""

    def __init__(self, gradient: torch.Tensor, resolution: int = GUIDANCE_RESOLUTION):
        self.gradient = gradient
        self.resolution = int(resolution)

    def __call__(self, images: torch.Tensor, condition: torch.Tensor, azimuth, elevation,
                 step: int, steps: int) -> tuple[torch.Tensor, dict]:
        if images.shape != self.gradient.shape:
            raise BenchError(f"the benchmark's guidance gradient is {tuple(self.gradient.shape)}"
                             f", the step rendered {tuple(images.shape)}")
        return (images * self.gradient).sum(), {}


def generate_step(template, problem: BenchProblem, cfg: BenchConfig,
                  torch_device: torch.device):
    """The geometry step ``hew generate`` runs, for the benchmark problem: an
    ``hew.generate.AvatarPipeline`` (geometry only) built by the product's own code with
    :class:`FixedGuidance`, started from the problem's J, W and centroids, its landmark and
    contour references the template's, its views the problem's cameras with the normal render.
    Returns the pipeline; ``pipeline.iteration`` is the step's ``GeometryIteration`` (built by
    ``AvatarPipeline._geometry_iteration``; captured on CUDA)."""
    from hew.generate.loop import AvatarPipeline

    kw = {"device": torch_device, "dtype": torch.float32}
    start = {"j": torch.as_tensor(problem.jacobians, **kw),
             "w": torch.as_tensor(problem.w, **kw),
             "centroids": torch.as_tensor(problem.centroids, **kw)}
    guidance = FixedGuidance(torch.as_tensor(problem.guidance, **kw))
    pipe = AvatarPipeline(template, guidance, generate_config(cfg, torch_device), start=start)
    if pipe.model.num_components != len(problem.centroids):
        raise BenchError(f"hew finds {pipe.model.num_components} connected components, the "
                         f"problem {len(problem.centroids)}")
    # The references of a run that has moved from its start: the template's landmarks and
    # opacity (the pipeline takes both from the start shape).
    pipe.landmarks.reference = torch.as_tensor(problem.landmark_reference, **kw)
    pipe.contour.reference = torch.as_tensor(problem.vertices, **kw)
    # The step's views as AvatarPipeline._draw_views leaves them: cameras, light, the render.
    from hew.device import to_device
    from hew.render import random_light_directions

    cams = problem.cameras
    light = random_light_directions(cams, np.random.default_rng(cfg.seed),
                                    pipe.config.light_angle)
    pipe._views = (cams, {"light": to_device(light, torch_device), "normal": True})
    return pipe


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
    """The forward and backward of the generate step's objective as TextDeformer-style code
    writes it (eager torch, float32): H = W J, the divergence as a sparse product with
    ``igl.grad``, a prefactored Cholesky solve (cholespy) with its adjoint, the camera-space
    normal render over the background, and the terms ``sds`` = <g, image>,
    ``landmark`` = λ_lmk L_lmk, ``contour`` = λ_op mean (opacity - O_ref)²."""

    def __init__(self, problem: BenchProblem, torch_device: torch.device,
                 use_nvdiffrast: bool = True):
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
        self.view_rotation = torch.as_tensor(p.view[:, :3, :3], **kw)
        self.guidance = torch.as_tensor(p.guidance, **kw)
        self.reference_opacity = torch.as_tensor(p.reference_opacity, **kw)[..., None]
        self.lm_ids = torch.as_tensor(p.landmark_ids.astype(np.int64), device=dev)
        self.lm_weights = torch.as_tensor(p.landmark_weights, **kw)
        self.lm_reference = torch.as_tensor(p.landmark_reference, **kw)
        self.res = p.resolution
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

    def _raster(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The normal render of ``render.shade(..., "normal_camera")``: ``(image [B, H, W, 3]
        over the background, opacity [B, H, W, 1])``."""
        from hew import render

        normals = render.vertex_normals(x, self.tri)
        homog = torch.cat([x, torch.ones_like(x[:, :1])], -1)
        pos = torch.einsum("vj,bij->bvi", homog, self.mvp).contiguous()
        res = (self.res, self.res)
        if self._dr is not None:
            dr = self._dr
            pos = (pos * self._flip).contiguous()
            rast, _ = dr.rasterize(self._glctx, pos, self.tri, res)
            n_img, _ = dr.interpolate(normals.contiguous(), rast, self.tri)
        else:
            rast = render.rasterize(pos, self.tri, res, validate=False)
            n_img = render.interpolate(normals.contiguous(), rast, self.tri, validate=False)
        cov = (rast[..., 3:4] > 0).to(torch.float32)
        n = n_img / n_img.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        color = torch.einsum("bij,bhwj->bhwi", self.view_rotation, n) * 0.5 + 0.5
        both = torch.cat([color * cov, cov], -1).contiguous()
        if self._dr is not None:
            both = self._dr.antialias(both, rast, pos, self.tri, topology_hash=self._topology)
        else:
            both = render.antialias(both, rast, pos, self.tri, self.wings, validate=False)
        color, mask = both[..., :3], both[..., 3:]
        return color + (1.0 - mask) * self.problem.background, mask

    def _regularizers(self, image: torch.Tensor, mask: torch.Tensor,
                      x: torch.Tensor) -> dict[str, torch.Tensor]:
        from hew import objectives as L

        p = self.problem
        terms = {
            "sds": (self.guidance * image).sum(),
            "landmark": p.landmark_weight * L.landmark_loss(x, self.lm_ids, self.lm_weights,
                                                            self.lm_reference),
            "contour": p.contour_weight * L.opacity_loss(mask, self.reference_opacity),
        }
        terms["total"] = terms["sds"] + terms["landmark"] + terms["contour"]
        return terms

    # running -----------------------------------------------------------------------------------
    def iteration(self) -> None:
        """Forward and ``loss.backward()`` as one eager autograd graph."""
        self.w.grad = None
        x = self._poisson(self._divergence(self._jacobians()))
        image, mask = self._raster(x)
        terms = self._regularizers(image, mask, x)
        terms["total"].backward()
        self.x, self.terms = x, terms

    def vertices(self) -> np.ndarray:
        return self.x.detach().cpu().numpy().astype(np.float64)

    def grad_w(self) -> np.ndarray:
        return self.w.grad.detach().cpu().numpy().astype(np.float64)

    def loss_terms(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in self.terms.items()}
