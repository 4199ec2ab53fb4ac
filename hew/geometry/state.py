"""The per-step state of a Jacobian-field deformation (Newton-style ``State``): every buffer the
map (J, W, t) -> X writes, allocated once by ``DeformModel.state()`` so that
``deform.deform(model, solver, state)`` and its backward allocate nothing (and so can be
captured in a CUDA graph).

Buffers (Warp arrays on the model's device, of its dtype; all but ``mode`` and ``tape`` have
``.grad`` buffers of their own):

* ``j [F] mat33``: the learnable Jacobians (the template's at first); ``w``: the learnable
  scale, ``[F] vec3`` for "jw", ``[F]`` scalar for "s", None for "j"; ``centroids [C] vec3``:
  each component's vertex mean (the template's at first).
* ``h [F] mat33``: ``H = W J`` (``j`` itself for "j"); ``rhs [V] vec3``: the divergence
  ``∇ᵀ A H``; ``rhs_pinned``: the same with the pinned rows zeroed (the solve's right-hand side);
  ``x0``: the pinned solve; ``sums [C]``: its per-component sums; ``vertices [V] vec3``: X.
* "displacement" (the TADA-style baseline) has ``offsets [V] vec3`` and ``vertices`` only.

``tape`` is the state's own ``wp.Tape``, which the torch bridge and ``hew.iteration`` record
the forward on; ``torch_parameters()`` gives zero-copy torch views of the learnable buffers
whose ``.grad`` are the Warp gradients, so a torch optimiser updates the state in place.
"""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

MODES = ("jw", "s", "j", "displacement")
"""``jw``: H = diag(w) J (the paper's full anisotropic W); ``s``: H = s J (isotropic scalar
field); ``j``: H = J (Jacobians only); ``displacement``: per-vertex offsets (baseline)."""


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


class DeformState:
    """Preallocated buffers of one deformation of ``model`` (make it with ``model.state()``).

    Args:
        model: the ``DeformModel``.
        mode: one of ``MODES``.
        j, w, centroids, offsets: optional initial values (numpy or torch, copied; or a Warp
            array of the buffer's type, adopted without a copy), shaped as the buffers; default:
            the template's Jacobians, ones, the template's centroids, zeros.
    """

    def __init__(self, model, mode: str = "jw", *, j=None, w=None, centroids=None,
                 offsets=None):
        self.model = model
        self.mode = check_mode(mode)
        m, dev = model, model.device
        nf, nv, nc = m.num_faces, m.num_vertices, m.num_components

        def buffer(n, dtype, init=None, what=""):
            if init is None:
                return wp.zeros(n, dtype=dtype, device=dev, requires_grad=True)
            if isinstance(init, wp.array):  # adopted as it is (the Warp functional API)
                if init.dtype != dtype or init.shape != (n,) or init.device != dev:
                    raise ValueError(f"DeformState {what} must be a [{n}] {dtype.__name__} "
                                     f"Warp array on {dev}, got [{init.shape}] "
                                     f"{init.dtype.__name__} on {init.device}")
                return init
            a = np.asarray(init.detach().cpu() if torch.is_tensor(init) else init,
                           dtype=m.np_dtype)
            want = (n, *getattr(dtype, "_shape_", ()))  # vec3 (3,), mat33 (3, 3), scalar ()
            if a.shape != want or not np.all(np.isfinite(a)):
                raise ValueError(f"DeformState {what} must be a finite {list(want)} array, got "
                                 f"shape {list(a.shape)}")
            return wp.array(a, dtype=dtype, device=dev, requires_grad=True)

        self.j = self.w = self.h = self.rhs = self.rhs_pinned = self.x0 = self.sums = None
        self.centroids = self.offsets = None
        if self.mode == "displacement":
            self.offsets = buffer(nv, m.vec3, offsets, "offsets")
        else:
            self.j = buffer(nf, m.mat33, m.jacobians(m.rest_vertices) if j is None else j, "j")
            if self.mode == "jw":
                self.w = buffer(nf, m.vec3, np.ones((nf, 3)) if w is None else w, "w")
            elif self.mode == "s":
                self.w = buffer(nf, m.scalar, np.ones(nf) if w is None else w, "w")
            self.centroids = buffer(nc, m.vec3, m.centroids if centroids is None else centroids,
                                    "centroids")
            self.h = self.j if self.mode == "j" else buffer(nf, m.mat33)
            self.rhs = buffer(nv, m.vec3)
            self.rhs_pinned = buffer(nv, m.vec3)
            self.x0 = buffer(nv, m.vec3)
            self.sums = buffer(nc, m.vec3)
        self.vertices = buffer(nv, m.vec3)
        self.tape = wp.Tape()
        self._torch: dict[str, torch.Tensor] | None = None

    def parameters(self) -> dict[str, wp.array]:
        """The learnable Warp buffers by name ("j", "w", "centroids"; or "offsets")."""
        if self.mode == "displacement":
            return {"offsets": self.offsets}
        p = {"j": self.j, "centroids": self.centroids}
        if self.w is not None:
            p["w"] = self.w
        return p

    def torch_parameters(self) -> dict[str, torch.Tensor]:
        """Zero-copy torch views of ``parameters()`` (``j [F,3,3]``, ``w [F,3]`` / ``[F]``,
        ``centroids [C,3]``; or ``offsets [V,3]``), leaves with ``requires_grad`` whose
        ``.grad`` is the Warp gradient buffer: an optimiser stepping them moves the state, and a
        backward of the state's tape fills their gradients. Made once; call
        ``attach_gradients()`` again after ``zero_grad(set_to_none=True)``."""
        if self._torch is None:
            self._torch = {k: wp.to_torch(a) for k, a in self.parameters().items()}
        self.attach_gradients()
        return self._torch

    def attach_gradients(self) -> None:
        """Point each torch view's ``.grad`` back at its Warp gradient buffer."""
        if self._torch is None:
            return
        for k, a in self.parameters().items():
            t = self._torch[k]
            if t.grad is None or t.grad.data_ptr() != a.grad.ptr:
                t.grad = wp.to_torch(a.grad, requires_grad=False)

    def vertices_torch(self) -> torch.Tensor:
        """Zero-copy torch view ``[V, 3]`` of ``vertices`` (overwritten by the next deform)."""
        return wp.to_torch(self.vertices, requires_grad=False)

    def gradient_buffers(self) -> list[wp.array]:
        """Every ``.grad`` of the state, once each (what a backward writes)."""
        seen, out = set(), []
        for a in (self.j, self.w, self.centroids, self.offsets, self.h, self.rhs,
                  self.rhs_pinned, self.x0, self.sums, self.vertices):
            if a is not None and a.grad is not None and a.grad.ptr not in seen:
                seen.add(a.grad.ptr)
                out.append(a.grad)
        return out

    def vector_field(self) -> np.ndarray:
        """``H = W J [F,3,3]`` as numpy, from the current parameters (for export)."""
        j = self.j.numpy().astype(np.float64)
        if self.mode == "jw":
            return self.w.numpy().astype(np.float64)[:, :, None] * j
        if self.mode == "s":
            return self.w.numpy().astype(np.float64)[:, None, None] * j
        return j
