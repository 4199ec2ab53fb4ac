"""One geometry iteration, the object fit, generate and bench run: deform -> render -> terms ->
backward -> optimiser update, on a ``DeformModel``, a solver and a ``DeformState``.

The engine part (the deformation forward, and after the torch backward of the terms the
deformation's backward) runs on preallocated buffers with no allocation, no read-back and no
branching on device values. On CUDA ``capture()`` records it once as two CUDA graphs (forward
and backward) that every later ``step()`` replays on torch's current stream; on the CPU, or
before ``capture()``, ``step()`` runs the very same functions eagerly (Newton's pattern:
``capture()`` wraps the ``simulate()`` the examples call). The renderer and the terms are
torch code and keep their own acceleration (``TorchRenderer`` captures its own graphs).

The vertices the terms see are a zero-copy torch view of ``state.vertices`` whose ``.grad`` is
the Warp gradient buffer, so the terms' backward writes straight into the engine; the learnable
parameters are ``state.torch_parameters()`` (views of the Warp buffers, their ``.grad`` the
Warp gradients), so the optimiser updates the state in place.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
import warp as wp

from hew.errors import HewError
from hew.geometry.deform import deform_backward, deform_recorded, torch_stream_scope
from hew.geometry.state import DeformState


class IterationError(HewError, ValueError):
    """A GeometryIteration was given something it cannot run (the message says what to do)."""


@dataclass
class StepInputs:
    """What a term sees: the step index, the vertices ``[V, 3]`` (model dtype, differentiable),
    the render's dict, the step's cameras and reference (whatever ``views`` returned)."""

    step: int
    vertices: torch.Tensor
    rendered: dict
    cameras: object
    reference: object


Term = Callable[[StepInputs], "torch.Tensor | Mapping[str, torch.Tensor]"]
"""A weighted objective term: a scalar tensor, or a dict of named scalars (several terms)."""


class GeometryIteration:
    """render -> terms -> backward -> update around the deformation engine.

    Args:
        model: the ``DeformModel``.
        solver: its solver (``solvers.SolverCG`` / ``SolverCholesky`` / ``make_solver``;
            unused in "displacement" mode). Capture needs ``solver.capturable``.
        state: ``model.state(mode)``, the learnable buffers and every intermediate.
        render: ``render(vertices [V, 3], cameras) -> dict`` of torch tensors (e.g.
            ``geometry_renderer``, or a closure around a ``hew.render.TorchRenderer``).
        views: ``views(step) -> (cameras, reference)``, or a fixed ``(cameras, reference)``.
        terms: name -> ``Term``; the loss is the sum of everything they return.
        optimizer: a torch optimiser over ``state.torch_parameters()`` values, or a factory
            ``optimizer(parameters: dict[str, Tensor]) -> torch.optim.Optimizer``.
        before_update: ``before_update(step, parameters)`` after the backward, before the
            optimiser (gradient hooks); after_update: ``after_update(step)`` after it (e.g.
            ``hew.objectives.symmetrize_deformation``, on the parameters' views).
        check_finite: raise ``IterationError`` on a non-finite loss before the backward (one
            read-back per step; off for the GPU's hot loop).
    """

    def __init__(
        self,
        model,
        solver,
        state: DeformState,
        *,
        render: Callable[[torch.Tensor, object], dict],
        views: Callable[[int], tuple[object, object]] | tuple[object, object],
        terms: Mapping[str, Term],
        optimizer: torch.optim.Optimizer | Callable[[dict], torch.optim.Optimizer],
        before_update: Callable[[int, dict], None] | None = None,
        after_update: Callable[[int], None] | None = None,
        check_finite: bool = False,
    ):
        if state.model is not model:
            raise IterationError("the state was made by another DeformModel: pass "
                                 "model.state(mode)")
        if state.mode != "displacement" and solver is None:
            raise IterationError(f"mode {state.mode!r} needs a solver: pass "
                                 f"hew.geometry.solvers.make_solver(model)")
        if not terms:
            raise IterationError("no objective terms: pass at least one in terms={name: term}")
        self.model, self.solver, self.state = model, solver, state
        self.device: wp.Device = model.device
        self.render = render
        self.views = views if callable(views) else (lambda step, fixed=tuple(views): fixed)
        self.terms = dict(terms)
        self.parameters = state.torch_parameters()
        self.optimizer = optimizer if isinstance(optimizer, torch.optim.Optimizer) \
            else optimizer(self.parameters)
        self.before_update, self.after_update = before_update, after_update
        self.check_finite = bool(check_finite)
        # The terms' vertices: a leaf aliasing state.vertices, .grad aliasing its Warp grad.
        self.vertices = wp.to_torch(state.vertices)
        self.step_index = 0
        self._graphs: dict[str, object] = {}

    # -- the engine part (what capture() records) ---------------------------------------------

    def engine_forward(self) -> None:
        """Deform into ``state`` (recorded on ``state.tape``) and clear the vertices' gradient
        for the terms' backward to fill."""
        deform_recorded(self.model, self.solver, self.state)
        self.state.vertices.grad.zero_()

    def engine_backward(self) -> None:
        """The deformation's backward from ``state.vertices.grad`` into the parameters'."""
        deform_backward(self.state)

    def _run(self, name: str, fn: Callable[[], None]) -> None:
        graph = self._graphs.get(name)
        if graph is not None:
            wp.capture_launch(graph, stream=wp.stream_from_torch(self.vertices.device))
            return
        with torch_stream_scope(self.device):
            fn()

    @property
    def capturable(self) -> bool:
        """CUDA with a solver that never reads back (fixed-mode CG) or no solve at all."""
        if not self.device.is_cuda:
            return False
        return self.state.mode == "displacement" or bool(getattr(self.solver, "capturable",
                                                                 False))

    @property
    def captured(self) -> bool:
        return bool(self._graphs)

    def capture(self) -> None:
        """Record ``engine_forward`` and ``engine_backward`` as two CUDA graphs, replayed by
        every later ``step()``. Runs both once eagerly first (module loads, the solver's adjoint
        buffer), which leaves the parameters as they were (no update)."""
        if not self.capturable:
            raise IterationError(
                "capture() needs a CUDA device and a solver without host synchronisation: "
                "SolverCG(model, check_every=0, max_iters=N) (the Cholesky solver and CG in "
                "tol mode read back); on the CPU call step() without capture()")
        with torch_stream_scope(self.device):
            self.engine_forward()
            self.engine_backward()
        torch.cuda.synchronize(self.vertices.device)
        # Capture on Warp's own stream (torch's legacy default stream cannot be captured);
        # the replays go to torch's current stream.
        for name, fn in (("forward", self.engine_forward), ("backward", self.engine_backward)):
            with wp.ScopedCapture(device=self.device) as capture:
                fn()
            self._graphs[name] = capture.graph
        wp.synchronize_device(self.device)

    # -- one step -----------------------------------------------------------------------------

    def forward(self, step: int | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor],
                                                        StepInputs]:
        """Engine forward, render and terms (no backward): ``(loss, terms, inputs)``."""
        k = self.step_index if step is None else int(step)
        cameras, reference = self.views(k)
        self._run("forward", self.engine_forward)
        rendered = self.render(self.vertices, cameras)
        inputs = StepInputs(k, self.vertices, rendered, cameras, reference)
        terms: dict[str, torch.Tensor] = {}
        for name, term in self.terms.items():
            value = term(inputs)
            if isinstance(value, Mapping):
                terms.update(value)
            else:
                terms[name] = value
        if not terms:
            raise IterationError("the objective terms returned nothing at step "
                                 f"{k}: give at least one a positive weight")
        loss = sum(terms.values())
        return loss, terms, inputs

    def step(self) -> dict[str, torch.Tensor]:
        """One iteration; returns the (detached, still on the device) terms and "total"."""
        k = self.step_index
        loss, terms, _ = self.forward(k)
        if self.check_finite and not bool(torch.isfinite(loss)):
            raise IterationError(f"the loss became non-finite at step {k} "
                                 f"({ {n: float(v) for n, v in terms.items()} }); lower the "
                                 "learning rates")
        loss.backward()
        self._run("backward", self.engine_backward)
        self.state.attach_gradients()  # in case someone set them to None
        if self.before_update is not None:
            self.before_update(k, self.parameters)
        self.optimizer.step()
        if self.after_update is not None:
            self.after_update(k)
        self.step_index += 1
        out = {n: v.detach() for n, v in terms.items()}
        out["total"] = loss.detach()
        return out

    def current_vertices(self) -> torch.Tensor:
        """The vertices ``[V, 3]`` of the current parameters (one engine forward, a copy)."""
        self._run("forward", self.engine_forward)
        return self.vertices.detach().clone()


# -- building blocks from hew.objectives (as fit_views uses them) --


def geometry_renderer(faces: torch.Tensor, resolution, *, wings: torch.Tensor | None = None,
                      depth: bool = False, validate: bool = True
                      ) -> Callable[[torch.Tensor, object], dict]:
    """``render(vertices, cameras)`` of ``hew.objectives.render_geometry`` (what the reference
    terms compare: mask, coverage, normals, depth)."""
    from hew import objectives as L
    from hew import render as R

    tri = faces.to(torch.int32)
    wings = R.edge_wings(tri) if wings is None else wings

    def render(vertices: torch.Tensor, cameras) -> dict:
        return L.render_geometry(vertices.float(), tri, cameras, resolution, wings=wings,
                                 depth=depth, validate=validate)

    return render


def reference_terms(weights: Mapping[str, float]) -> Term:
    """The fit's multi-view terms (``hew.objectives.multiview_loss``: silhouette, normal, depth)
    against the step's reference dict."""
    from hew import objectives as L

    weights = dict(weights)

    def term(x: StepInputs) -> dict[str, torch.Tensor]:
        out = L.multiview_loss(x.rendered, x.reference, weights)
        out.pop("total")
        return out

    return term


def landmark_term(regularizer, weight: float) -> Term:
    """``weight * hew.objectives.LandmarkRegularizer(vertices)``."""
    return lambda x: weight * regularizer(x.vertices.float())


def contour_term(contour, weight: float, resolution) -> Term:
    """``weight * hew.objectives.EvolvingContour.loss`` on the rendered mask."""
    return lambda x: weight * contour.loss(x.rendered["mask"], x.cameras, resolution, x.step,
                                           x.vertices.float())


def symmetry_term(mirror: torch.Tensor, weight: float, center: float, scale: float = 1.0,
                  axis: int = 0) -> Term:
    """``weight * hew.objectives.symmetry_loss / scale`` (the fit divides by its diagonal²)."""
    from hew import objectives as L

    return lambda x: weight * L.symmetry_loss(x.vertices.float(), mirror, axis, center) / scale


def adam_groups(parameters: Mapping[str, torch.Tensor], *, lr_j: float, lr_w: float,
                lr_centroid: float, lr_offsets: float, diag: float) -> list[dict]:
    """The Adam parameter groups of a deformation, for fit and generate alike: ``j`` at
    ``lr_j``, ``w`` at ``lr_w``, ``centroids`` at ``lr_centroid * diag`` and ``offsets`` at
    ``lr_offsets * diag`` (positions move in units of the template's bounding-box diagonal
    ``diag``), in that order (the order of a checkpoint's optimiser state), for the names
    present in ``parameters`` (``state.torch_parameters()``, less those not learned). Each
    group keeps its ``initial_lr`` for a schedule."""
    rates = {"j": lr_j, "w": lr_w, "centroids": lr_centroid * diag, "offsets": lr_offsets * diag}
    groups = [{"params": [parameters[name]], "lr": lr, "initial_lr": lr}
              for name, lr in rates.items() if name in parameters]
    if not groups:
        raise IterationError("adam_groups: no deformation parameter given (expected j, w, "
                             f"centroids or offsets, got {sorted(parameters)})")
    return groups


def fit_iteration(template, reference, config, *, model, solver, target_landmarks=None,
                  landmark_rows=None, landmark_weights=None, target_points=None,
                  gradient_hook: Callable[[int, dict], None] | None = None,
                  extra_loss: Callable[[int, dict, object], torch.Tensor] | None = None,
                  vertex_loss: Callable[[int, torch.Tensor], torch.Tensor] | None = None
                  ) -> GeometryIteration:
    """The step of ``hew.fit.fit_views`` (``config`` a ``FitConfig``) as a GeometryIteration:
    its reference terms (silhouette, normal, depth), landmark, contour, symmetry, chamfer
    (``target_points [N, 3]``) and penetration terms (``landmark_weights`` [L]: L_lmk's weight
    per landmark, default equal), Adam with its parameter groups, its view
    draw and learning-rate decay, and ``symmetrize``; ``gradient_hook(step, parameters)`` runs
    after the backward, before the update, ``extra_loss(step, rendered, cameras)`` is the
    "extra" term and ``vertex_loss(step, vertices)`` the "landmark_2d" term (an image target's
    2D landmarks). The depth weight multiplies the mean squared depth error over the template's
    bounding-box diagonal squared (independent of the units). Raises ``hew.fit.FitError`` for
    what the fit cannot do."""
    import math

    import numpy as np

    from hew import objectives as L
    from hew.fit.align import FitError
    from hew.templates.base import mirror_plane

    cfg = config
    d, r, ref = cfg.deformation, cfg.regularizers, cfg.reference
    dev = reference.mask.device
    state = model.state(d.mode)
    v = np.asarray(template.vertices)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    faces = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    gen = torch.Generator().manual_seed(cfg.seed)
    k = min(cfg.views_per_step, len(reference))

    def views(step: int):
        return reference.select(torch.randperm(len(reference), generator=gen)[:k])

    def optimizer(p: dict) -> torch.optim.Optimizer:
        return torch.optim.Adam(adam_groups(p, lr_j=d.lr_j, lr_w=d.lr_w,
                                            lr_centroid=d.lr_centroid,
                                            lr_offsets=d.lr_offsets, diag=diag))

    # depth errors in the template's units: over its size squared, as symmetry and chamfer
    terms: dict[str, Term] = {"reference": reference_terms(
        {"silhouette": ref.silhouette, "normal": ref.normal, "depth": ref.depth / (diag * diag)})}
    landmark_weight = cfg.landmark_weight(target_landmarks is not None)
    if landmark_weight > 0:
        terms["landmark"] = landmark_term(L.LandmarkRegularizer(
            template, reference=target_landmarks, rows=landmark_rows, device=dev,
            landmark_weights=landmark_weights),
            landmark_weight)
    if r.contour > 0:
        contour = L.EvolvingContour(torch.as_tensor(v, device=dev), faces, r.contour_refresh)
        terms["contour"] = contour_term(contour, r.contour, reference.resolution)
    center, face_mirror = 0.0, None
    if r.symmetry > 0 or d.symmetrize:
        if template.mirror is None:
            raise FitError(f"template {template.name!r} has no mirror map: symmetry is not "
                           "available; drop --symmetry/--symmetrize")
        center = mirror_plane(v, template.mirror)
        if r.symmetry > 0:
            terms["symmetry"] = symmetry_term(torch.as_tensor(template.mirror, device=dev).long(),
                                              r.symmetry, center, diag * diag)
        face_mirror = torch.as_tensor(
            template.mirror if d.mode == "displacement"
            else L.mirror_faces(template.faces, template.mirror), device=dev).long()

    if ref.chamfer > 0:
        if target_points is None:
            raise FitError("the chamfer term needs a target mesh (it is not available for "
                           "image targets): set reference.chamfer=0")
        target = torch.as_tensor(target_points, dtype=torch.float32, device=dev)
        sample_faces, sample_bary = L.sample_surface(v, template.faces, ref.chamfer_samples,
                                                     cfg.seed)
        terms["chamfer"] = lambda x: ref.chamfer * L.chamfer_loss(
            L.surface_points(x.vertices.float(), template.faces, sample_faces, sample_bary),
            target) / (diag * diag)
    if r.penetration > 0:
        penetration = L.PenetrationTerm(v, template.faces, device=dev)
        terms["penetration"] = lambda x: r.penetration * penetration(x.vertices.float(),
                                                                        x.step)
    if extra_loss is not None:
        terms["extra"] = lambda x: extra_loss(x.step, x.rendered, x.cameras)
    if vertex_loss is not None:
        terms["landmark_2d"] = lambda x: vertex_loss(x.step, x.vertices.float())

    it: GeometryIteration

    def decay(step: int, params: dict) -> None:
        # Cosine decay of every learning rate over the last part of the run (as fit_views).
        frac = step / max(cfg.steps - 1, 1)
        if frac > cfg.decay_start:
            u = (frac - cfg.decay_start) / max(1.0 - cfg.decay_start, 1e-9)
            factor = 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * u))
            for g in it.optimizer.param_groups:
                g["lr"] = g["initial_lr"] * factor
        if gradient_hook is not None:
            gradient_hook(step, params)

    symmetrize = None
    if face_mirror is not None and d.symmetrize:
        view = TorchStateView(state)

        def symmetrize(step: int) -> None:
            L.symmetrize_deformation(view, face_mirror, 0, center)

    it = GeometryIteration(model, solver, state,
                           render=geometry_renderer(faces, reference.resolution,
                                                    depth=ref.depth > 0
                                                    and reference.depth is not None),
                           views=views, terms=terms, optimizer=optimizer, before_update=decay,
                           after_update=symmetrize, check_finite=True)
    return it


class TorchStateView:
    """``mode``, ``j``, ``w``, ``centroids``, ``offsets`` as torch views of a DeformState, no
    gradient attached (what ``hew.objectives.symmetrize_deformation`` edits in place)."""

    def __init__(self, state: DeformState):
        p = {k: wp.to_torch(a, requires_grad=False) for k, a in state.parameters().items()}
        self.mode = state.mode
        self.j, self.w = p.get("j"), p.get("w")
        self.centroids, self.offsets = p.get("centroids"), p.get("offsets")
