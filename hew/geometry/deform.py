"""The map from (J, W, t) to vertices, in Warp and through torch.

The chain, for every mode:

    H = W J        (per face; ``mode`` picks W: anisotropic diag, isotropic scalar, or none)
    B = ∇ᵀ A H     (area-weighted divergence; hew_kernels.jacobian.face_divergence)
    X0 = L⁻¹ B     (pinned solve with its adjoint; hew.geometry.solvers's solvers)
    X = X0 - mean_c(X0) + t_c   (each component's vertex mean placed at its centroid t_c)

The displacement baseline (as TADA does) skips all of it: ``X = X_template + D``.

``deform(model, solver, state)`` writes the chain into a preallocated ``DeformState`` (``state``)
and is recorded on the active ``wp.Tape`` (Warp's tape gradient debugging works on it);
``deform_backward`` runs the state's tape back. Neither allocates, so both can be captured in a
CUDA graph (with a capturable solver). torch users call ``DeformationState.vertices()`` (a
``torch.autograd.Function`` around the same two calls).

This module does not import ``hew.geometry.model`` (the model imports it).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
import warp as wp

from hew.geometry.state import MODES, DeformState, check_mode
from hew_kernels import arrays as ka
from hew_kernels import jacobian as jk
from hew_kernels import poisson as pk

if TYPE_CHECKING:
    from hew.geometry.model import DeformModel

__all__ = ["MODES", "DeformState", "DeformationState", "deform", "deform_backward",
           "deform_recorded", "deform_vertices", "deform_vertices_torch", "divergence",
           "jacobians", "poisson_vertices", "vector_field"]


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


def deform(model: DeformModel, solver, state: DeformState) -> wp.array:
    """Run (J, W, t) -> X into ``state``'s buffers and return ``state.vertices [V] vec3``.

    Every launch is recorded on the active tape (the solve with its adjoint, through
    ``solver.solve_recorded``); nothing is allocated and nothing read back (with a fixed-mode
    ``SolverCG``), so it can run inside a CUDA graph capture. ``solver`` is a
    ``solvers.SolverCG`` / ``SolverCholesky`` of this model (unused for "displacement")."""
    if state.model is not model:
        raise ValueError("deform: the state was made by another DeformModel (use model.state())")
    dev, n, nf = model.device, model.num_vertices, model.num_faces
    if state.mode == "displacement":
        wp.launch(ka.add_arrays, dim=n, inputs=[model.rest, state.offsets],
                  outputs=[state.vertices], device=dev)
        return state.vertices
    if state.mode != "j":
        kernel = jk.scale_rows_anisotropic if state.mode == "jw" else jk.scale_isotropic
        wp.launch(kernel, dim=nf, inputs=[state.j, state.w], outputs=[state.h], device=dev)
    state.rhs.zero_()  # the divergence accumulates
    wp.launch(jk.face_divergence, dim=nf, device=dev,
              inputs=[state.h, model.faces, model.face_grads, model.double_area],
              outputs=[state.rhs])
    wp.launch(pk.mask_pinned, dim=n, inputs=[state.rhs, model.pinned],
              outputs=[state.rhs_pinned], device=dev)
    solver.solve_recorded(state.rhs_pinned, state.x0)
    state.sums.zero_()
    wp.launch(pk.component_sums, dim=n, inputs=[state.x0, model.component],
              outputs=[state.sums], device=dev)
    wp.launch(pk.shift_components, dim=n, device=dev,
              inputs=[state.x0, model.component, state.sums, model.inv_component_count,
                      state.centroids], outputs=[state.vertices])
    return state.vertices


def deform_recorded(model: DeformModel, solver, state: DeformState) -> wp.array:
    """``deform`` recorded afresh on ``state.tape`` (for ``deform_backward``)."""
    state.tape.reset()
    with state.tape:
        return deform(model, solver, state)


def deform_backward(state: DeformState) -> None:
    """Gradients of the last ``deform_recorded`` from ``state.vertices.grad`` (set it first):
    every other gradient of the state is zeroed, then overwritten (not accumulated). Allocates
    nothing."""
    seed = state.vertices.grad
    for g in state.gradient_buffers():
        if g is not seed:
            g.zero_()
    state.tape.backward()


# -- the functional Warp API (stage 2 of issue 17 removes it: use model.state() + deform) ----


def poisson_vertices(model: DeformModel, h: wp.array, centroids: wp.array) -> wp.array:
    """Vertices ``[V] vec3`` solving ``L X = ∇ᵀ A H`` with each component's mean at
    ``centroids [C] vec3`` by ``model.solver``, recorded on the active tape. Allocates a state
    per call: a wrapper of ``deform`` kept for old callers."""
    return deform(model, model.solver, model.state("j", j=h, centroids=centroids))


def deform_vertices(
    model: DeformModel,
    j: wp.array,
    w: wp.array | None,
    centroids: wp.array,
    mode: str = "jw",
) -> wp.array:
    """The whole map (J, W, t) -> X in Warp by ``model.solver``, tape-recorded, into a state
    allocated per call around the given arrays (their ``.grad`` receive the gradients). For
    "displacement" pass the offsets ``[V] vec3`` as ``j`` (``w`` and ``centroids`` are
    ignored). A wrapper of ``deform`` kept for old callers."""
    check_mode(mode)
    if mode == "displacement":
        return deform(model, None, model.state(mode, offsets=j))
    init = {"j": j, "centroids": centroids}
    if mode in ("jw", "s"):
        init["w"] = w
    return deform(model, model.solver, model.state(mode, **init))


# -- torch bridge -----------------------------------------------------------------------------


def torch_stream_scope(device: wp.Device):
    """Run Warp launches on torch's current stream (CUDA), so they order with torch's work."""
    if device.is_cuda:
        return wp.ScopedStream(wp.stream_from_torch(wp.device_to_torch(device)), sync_enter=False)
    return contextlib.nullcontext()


def _load(state: DeformState, name: str, t: torch.Tensor) -> None:
    """Make ``state.<name>`` hold ``t``: nothing when ``t`` is already its storage (the
    ``DeformationState`` case), else one device copy."""
    buffer = getattr(state, name)
    if t.data_ptr() != buffer.ptr:
        wp.to_torch(buffer, requires_grad=False).copy_(t.detach().reshape(buffer.shape[0],
                                                                           *t.shape[1:]))


class _DeformFunction(torch.autograd.Function):
    """torch autograd around ``deform_recorded`` / ``deform_backward`` on a ``DeformState``."""

    @staticmethod
    def forward(ctx, state: DeformState, solver, j, w, centroids):
        with torch_stream_scope(state.model.device):
            _load(state, "j", j)
            if w is not None:
                _load(state, "w", w)
            _load(state, "centroids", centroids)
            deform_recorded(state.model, solver, state)
        ctx.state = state
        # A copy: the buffer is overwritten by the next call, torch may keep this longer.
        return wp.to_torch(state.vertices, requires_grad=False).clone()

    @staticmethod
    def backward(ctx, grad_x):
        state = ctx.state
        with torch_stream_scope(state.model.device):
            wp.to_torch(state.vertices.grad, requires_grad=False).copy_(grad_x)
            deform_backward(state)

        # Copies: torch may keep a returned tensor as a leaf's .grad; ours are overwritten.
        def grad(a):
            return None if a is None else wp.to_torch(a.grad, requires_grad=False).clone()

        return None, None, grad(state.j), grad(state.w), grad(state.centroids)


def _check_dtypes(model, **tensors) -> None:
    want = torch.float64 if model.dtype == "float64" else torch.float32
    for name, t in tensors.items():
        if t is not None and t.dtype != want:
            raise ValueError(f"{name} must be {want} to match the model's dtype, got {t.dtype}")


def deform_vertices_torch(
    model: DeformModel,
    j: torch.Tensor,
    w: torch.Tensor | None,
    centroids: torch.Tensor,
    mode: str = "jw",
) -> torch.Tensor:
    """torch version of ``deform_vertices``: ``j [F,3,3]`` (or ``[V,3]`` offsets for
    "displacement"), ``w [F,3]`` ("jw") / ``[F]`` ("s") / None, ``centroids [C,3]`` ->
    vertices ``[V,3]``, differentiable with respect to j, w and centroids, by ``model.solver``.
    Tensors must be on the model's device and of its dtype. Allocates a state per call (a
    wrapper kept for old callers; stage 2 of issue 17 removes it: use ``DeformationState``)."""
    check_mode(mode)
    _check_dtypes(model, j=j, w=w, centroids=centroids)
    if mode == "displacement":
        rest = torch.as_tensor(model.rest_vertices, dtype=j.dtype, device=j.device)
        return rest + j
    state = model.state(mode)
    return _DeformFunction.apply(state, model.solver, j, w if mode in ("jw", "s") else None,
                                 centroids)


@dataclass
class DeformationState:
    """Learnable deformation of a template for torch optimisers: the torch face of a
    ``DeformState``.

    ``j [F,3,3]`` starts at the template's Jacobians, ``w`` at ones (``[F,3]`` for "jw",
    ``[F]`` for "s", None for "j"), ``centroids [C,3]`` at the template's component means
    (learnable too, for fitting); "displacement" uses ``offsets [V,3]`` instead. The tensors
    are zero-copy views of ``engine``'s buffers (given values are copied in), so
    ``vertices()`` allocates nothing in Warp; ``solver`` defaults to ``model.solver``.
    """

    model: DeformModel
    mode: str = "jw"
    j: torch.Tensor | None = None
    w: torch.Tensor | None = None
    centroids: torch.Tensor | None = None
    offsets: torch.Tensor | None = None
    solver: object = None
    torch_device: torch.device = field(init=False)
    engine: DeformState = field(init=False, repr=False)

    def __post_init__(self):
        check_mode(self.mode)
        m = self.model
        self.torch_device = wp.device_to_torch(m.device)
        if self.solver is None and self.mode != "displacement":
            self.solver = m.solver
        given = {k: getattr(self, k) for k in ("j", "w", "centroids", "offsets")
                 if getattr(self, k) is not None}
        self.engine = m.state(self.mode, **given)
        for name, a in self.engine.parameters().items():
            # A plain leaf (no .grad attached): torch accumulates what backward returns.
            setattr(self, name, wp.to_torch(a, requires_grad=False))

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
        _check_dtypes(self.model, j=self.j, w=self.w, centroids=self.centroids)
        return _DeformFunction.apply(self.engine, self.solver, self.j, self.w, self.centroids)

    def vector_field(self) -> np.ndarray:
        """``H [F,3,3]`` as numpy (for export and inspection)."""
        j = self.j.detach().cpu().numpy()
        if self.mode == "jw":
            return self.w.detach().cpu().numpy()[:, :, None] * j
        if self.mode == "s":
            return self.w.detach().cpu().numpy()[:, None, None] * j
        return j
