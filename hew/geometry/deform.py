"""Deformation state and the map from (J, W) to vertices, in Warp and through torch.

The chain, for every mode:

    H = W J        (per face; ``mode`` picks W: anisotropic diag, isotropic scalar, or none)
    B = ∇ᵀ A H     (area-weighted divergence; hew_kernels.jacobian.face_divergence)
    X0 = L⁻¹ B     (pinned CG solve with its adjoint; hew.poisson)
    X = X0 - mean_c(X0) + t_c   (each component's vertex mean placed at its centroid t_c)

The displacement baseline (as TADA does) skips all of it: ``X = X_template + D``.

Warp users record ``deform_vertices`` on a ``wp.Tape``; torch users call
``DeformationState.vertices()`` (a ``torch.autograd.Function`` around the same tape).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import warp as wp

from hew.geometry.model import DeformModel
from hew_kernels import arrays as ka
from hew_kernels import jacobian as jk
from hew_kernels import poisson as pk

MODES = ("jw", "s", "j", "displacement")
"""``jw``: H = diag(w) J (the paper's full anisotropic W); ``s``: H = s J (isotropic scalar
field); ``j``: H = J (Jacobians only); ``displacement``: per-vertex offsets (baseline)."""


def jacobians(model: DeformModel, x: wp.array, out: wp.array | None = None) -> wp.array:
    """``J_f = ∇_f X`` for vertex positions ``x [V] vec3`` -> ``[F] mat33`` (tape-recorded)."""
    if out is None:
        out = wp.zeros(model.num_faces, dtype=model.mat33, device=model.device,
                       requires_grad=x.requires_grad)
    wp.launch(jk.face_jacobians, dim=model.num_faces, device=model.device,
              inputs=[x, model.faces, model.face_grads], outputs=[out])
    return out


def vector_field(model: DeformModel, j: wp.array, w: wp.array | None, mode: str) -> wp.array:
    """``H`` from ``j [F] mat33`` and the mode's scale ``w`` (``[F] vec3`` for "jw",
    ``[F]`` scalar for "s", None for "j"); tape-recorded."""
    if mode == "j":
        return j
    h = wp.zeros(model.num_faces, dtype=model.mat33, device=model.device, requires_grad=True)
    kernel = {"jw": jk.scale_rows_anisotropic, "s": jk.scale_isotropic}[mode]
    wp.launch(kernel, dim=model.num_faces, inputs=[j, w], outputs=[h], device=model.device)
    return h


def divergence(model: DeformModel, h: wp.array) -> wp.array:
    """``∇ᵀ A H`` for ``h [F] mat33`` -> ``[V] vec3`` (tape-recorded)."""
    b = wp.zeros(model.num_vertices, dtype=model.vec3, device=model.device, requires_grad=True)
    wp.launch(jk.face_divergence, dim=model.num_faces, device=model.device,
              inputs=[h, model.faces, model.face_grads, model.double_area], outputs=[b])
    return b


def poisson_vertices(model: DeformModel, h: wp.array, centroids: wp.array) -> wp.array:
    """Vertices ``[V] vec3`` solving ``L X = ∇ᵀ A H`` with each component's mean at
    ``centroids [C] vec3``. Recorded on the active tape (the solve with its adjoint)."""
    dev, n = model.device, model.num_vertices
    b = divergence(model, h)
    b_pinned = wp.zeros_like(b, requires_grad=True)
    wp.launch(pk.mask_pinned, dim=n, inputs=[b, model.pinned], outputs=[b_pinned], device=dev)
    x0 = wp.zeros_like(b, requires_grad=True)
    model.solver.solve_recorded(b_pinned, x0)
    sums = wp.zeros(model.num_components, dtype=model.vec3, device=dev, requires_grad=True)
    wp.launch(pk.component_sums, dim=n, inputs=[x0, model.component], outputs=[sums],
              device=dev)
    x = wp.zeros_like(b, requires_grad=True)
    wp.launch(pk.shift_components, dim=n, device=dev,
              inputs=[x0, model.component, sums, model.inv_component_count, centroids],
              outputs=[x])
    return x


def deform_vertices(
    model: DeformModel,
    j: wp.array,
    w: wp.array | None,
    centroids: wp.array,
    mode: str = "jw",
) -> wp.array:
    """The whole map (J, W, t) -> X in Warp, tape-recorded. For "displacement" pass the
    offsets ``[V] vec3`` as ``j`` (``w`` and ``centroids`` are ignored)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if mode == "displacement":
        x = wp.zeros(model.num_vertices, dtype=model.vec3, device=model.device, requires_grad=True)
        wp.launch(ka.add_arrays, dim=model.num_vertices, inputs=[model.rest, j], outputs=[x],
                  device=model.device)
        return x
    return poisson_vertices(model, vector_field(model, j, w, mode), centroids)


# -- torch bridge -----------------------------------------------------------------------------


def _wp(t: torch.Tensor, dtype, requires_grad: bool = True) -> wp.array:
    """Zero-copy Warp view of a contiguous torch tensor, with its own gradient buffer (Warp
    would otherwise adopt a seed buffer; see engineering notes, section 3)."""
    a = wp.from_torch(t.detach().contiguous(), dtype=dtype, requires_grad=requires_grad)
    return a


class _DeformFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, model: DeformModel, mode: str, j, w, centroids):
        tape = wp.Tape()
        jw = _wp(j, model.mat33 if mode != "displacement" else model.vec3)
        ww = None
        if mode == "jw":
            ww = _wp(w, model.vec3)
        elif mode == "s":
            ww = _wp(w, model.scalar)
        tw = _wp(centroids, model.vec3)
        with tape:
            x = deform_vertices(model, jw, ww, tw, mode)
        ctx.tape, ctx.arrays, ctx.model = tape, (jw, ww, tw, x), model
        ctx.has_w = w is not None
        return wp.to_torch(x).clone()

    @staticmethod
    def backward(ctx, grad_x):
        jw, ww, tw, x = ctx.arrays
        seed = wp.from_torch(grad_x.contiguous(), dtype=ctx.model.vec3)
        ctx.tape.backward(grads={x: seed})
        gj = wp.to_torch(jw.grad).clone()
        gw = wp.to_torch(ww.grad).clone() if ww is not None else None
        gt = wp.to_torch(tw.grad).clone()
        # Zero, not reset: torch may run backward on the same graph again (retain_graph).
        ctx.tape.zero()
        return None, None, gj, gw, gt


def deform_vertices_torch(
    model: DeformModel,
    j: torch.Tensor,
    w: torch.Tensor | None,
    centroids: torch.Tensor,
    mode: str = "jw",
) -> torch.Tensor:
    """torch version of ``deform_vertices``: ``j [F,3,3]`` (or ``[V,3]`` offsets for
    "displacement"), ``w [F,3]`` ("jw") / ``[F]`` ("s") / None, ``centroids [C,3]`` ->
    vertices ``[V,3]``, differentiable with respect to j, w and centroids. Tensors must be on
    the model's device and of its dtype."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    want = torch.float64 if model.dtype == "float64" else torch.float32
    for name, t in (("j", j), ("w", w), ("centroids", centroids)):
        if t is not None and t.dtype != want:
            raise ValueError(f"{name} must be {want} to match the model's dtype, got {t.dtype}")
    return _DeformFunction.apply(model, mode, j, w, centroids)


@dataclass
class DeformationState:
    """Learnable deformation of a template: the per-step ``State`` of the engine.

    ``j [F,3,3]`` starts at the template's Jacobians, ``w`` at ones (``[F,3]`` for "jw",
    ``[F]`` for "s", None for "j"), ``centroids [C,3]`` at the template's component means
    (learnable too, for fitting); "displacement" uses ``offsets [V,3]`` instead.
    """

    model: DeformModel
    mode: str = "jw"
    j: torch.Tensor | None = None
    w: torch.Tensor | None = None
    centroids: torch.Tensor | None = None
    offsets: torch.Tensor | None = None
    torch_device: torch.device = field(init=False)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        m = self.model
        self.torch_device = wp.device_to_torch(m.device)
        dt = torch.float64 if m.dtype == "float64" else torch.float32
        kw = {"device": self.torch_device, "dtype": dt}
        if self.mode == "displacement":
            if self.offsets is None:
                self.offsets = torch.zeros(m.num_vertices, 3, **kw)
        elif self.j is None:
            self.j = torch.as_tensor(m.jacobians(m.rest_vertices), **kw)
        if self.mode == "jw" and self.w is None:
            self.w = torch.ones(m.num_faces, 3, **kw)
        if self.mode == "s" and self.w is None:
            self.w = torch.ones(m.num_faces, **kw)
        if self.centroids is None:
            self.centroids = torch.as_tensor(m.centroids, **kw)

    def parameters(self) -> dict[str, torch.Tensor]:
        """The tensors an optimiser may drive (set ``requires_grad_`` on those you learn)."""
        if self.mode == "displacement":
            return {"offsets": self.offsets}
        p = {"j": self.j, "centroids": self.centroids}
        if self.w is not None:
            p["w"] = self.w
        return p

    def vertices(self) -> torch.Tensor:
        """Current vertices ``[V, 3]`` (differentiable with respect to the parameters)."""
        if self.mode == "displacement":
            return torch.as_tensor(self.model.rest_vertices, dtype=self.offsets.dtype,
                                   device=self.torch_device) + self.offsets
        return deform_vertices_torch(self.model, self.j, self.w, self.centroids, self.mode)

    def vector_field(self) -> np.ndarray:
        """``H [F,3,3]`` as numpy (for export and inspection)."""
        j = self.j.detach().cpu().numpy()
        if self.mode == "jw":
            return self.w.detach().cpu().numpy()[:, :, None] * j
        if self.mode == "s":
            return self.w.detach().cpu().numpy()[:, None, None] * j
        return j
