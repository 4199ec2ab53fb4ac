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
CUDA graph (with a capturable solver). torch code drives them through
``hew.iteration.GeometryIteration`` (the vertices a zero-copy view of ``state.vertices``, the
parameters ``state.torch_parameters()``).

This module does not import ``hew.geometry.model`` (the model imports it).
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import warp as wp

from hew.geometry.state import MODES, DeformState
from hew_kernels import arrays as ka
from hew_kernels import jacobian as jk
from hew_kernels import poisson as pk

if TYPE_CHECKING:
    from hew.geometry.model import DeformModel

__all__ = ["MODES", "DeformState", "deform", "deform_backward", "deform_divergence",
           "deform_field", "deform_recorded", "deform_solve", "divergence", "jacobians",
           "torch_stream_scope", "vector_field"]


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
    ``solvers.SolverCG`` / ``SolverCholesky`` of this model (unused for "displacement").
    It is the three stages ``deform_field``, ``deform_divergence``, ``deform_solve`` in turn
    (``hew bench`` times them one by one)."""
    if state.model is not model:
        raise ValueError("deform: the state was made by another DeformModel (use model.state())")
    if state.mode == "displacement":
        wp.launch(ka.add_arrays, dim=model.num_vertices, inputs=[model.rest, state.offsets],
                  outputs=[state.vertices], device=model.device)
        return state.vertices
    deform_field(model, state)
    deform_divergence(model, state)
    return deform_solve(model, solver, state)


def deform_field(model: DeformModel, state: DeformState) -> None:
    """``state.h = W J`` per face (nothing for "j", where ``h`` is ``j``)."""
    if state.mode in ("jw", "s"):
        kernel = jk.scale_rows_anisotropic if state.mode == "jw" else jk.scale_isotropic
        wp.launch(kernel, dim=model.num_faces, inputs=[state.j, state.w], outputs=[state.h],
                  device=model.device)


def deform_divergence(model: DeformModel, state: DeformState) -> None:
    """``state.rhs = ∇ᵀ A H`` (``state.h``)."""
    state.rhs.zero_()  # the divergence accumulates
    wp.launch(jk.face_divergence, dim=model.num_faces, device=model.device,
              inputs=[state.h, model.faces, model.face_grads, model.double_area],
              outputs=[state.rhs])


def deform_solve(model: DeformModel, solver, state: DeformState) -> wp.array:
    """``state.vertices``: the pinned solve of ``state.rhs`` (with its recorded adjoint), each
    component's vertex mean placed at its centroid."""
    dev, n = model.device, model.num_vertices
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


# -- torch bridge -----------------------------------------------------------------------------


def torch_stream_scope(device: wp.Device):
    """Run Warp launches on torch's current stream (CUDA), so they order with torch's work."""
    if device.is_cuda:
        return wp.ScopedStream(wp.stream_from_torch(wp.device_to_torch(device)), sync_enter=False)
    return contextlib.nullcontext()
