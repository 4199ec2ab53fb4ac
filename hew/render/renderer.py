"""Renderers that own their buffers: :class:`Renderer` (Warp, tape-recorded, CUDA-graph capturable)
and :class:`TorchRenderer` (project -> rasterize -> interpolate -> antialias as one torch autograd
function over a ``wp.Tape``, replayed from CUDA graphs on CUDA). The ops they chain are in
:mod:`hew.render.ops`.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch
import warp as wp

from hew.render.ops import (
    _WRAP_MODES,
    DEFAULT_AA_WALK,
    MAX_TRIANGLES,
    RenderInputError,
    _active_tape,
    _capturing,
    _launch_interpolate_backward,
    _launch_rasterize,
    _launch_resolve_backward,
    _resolution,
    default_raster_splits,
    edge_wings,
)
from hew_kernels import raster as K

__all__ = [
    "Renderer",
    "TorchRenderer",
]


# --------------------------------------------------------------------------------------------
# Warp-array API with reusable buffers


class Renderer:
    """Warp-array version of the four ops with preallocated, reusable outputs, for ``wp.Tape``
    users and CUDA-graph capture.

    triangles: int [T, 3] (numpy, torch or Warp vec3i), validated once here against
    ``num_vertices``; the antialias wings are computed once here. ``batch``, ``height``,
    ``width`` fix the image stack [B, H, W]. ``raster_splits`` threads share each triangle's
    visibility scan (interleaved rows; None: ``default_raster_splits``): raise it when
    triangles cover many pixels.
    ``antialias_walk`` is :func:`antialias`'s ``max_walk``.

    Each op writes into a buffer kept under ``name`` and returns it (a Warp array with
    ``requires_grad=True``): a later call with the same name overwrites it, so give results that
    must coexist on one tape distinct names. Launches are recorded on the active ``wp.Tape``
    (antialias through ``tape.record_func``); buffers are created on the first call, so run
    the chain once before capturing it. Nothing in the chain synchronises the host
    (``rasterize(..., validate=False)``, or any call while capturing).
    """

    def __init__(
        self,
        triangles,
        num_vertices: int,
        height: int,
        width: int,
        batch: int = 1,
        device: str | wp.Device | None = None,
        raster_splits: int | None = None,
        antialias_walk: int = DEFAULT_AA_WALK,
    ):
        from hew.device import resolve_device

        self.device = resolve_device(device)
        self.height, self.width = _resolution((height, width))
        if batch <= 0:
            raise RenderInputError(f"batch must be positive, got {batch}")
        if raster_splits is None:
            raster_splits = default_raster_splits(self.device)
        if raster_splits <= 0:
            raise RenderInputError(f"raster_splits must be positive, got {raster_splits}")
        self.raster_splits = int(raster_splits)
        if antialias_walk < 0:
            raise RenderInputError(f"antialias_walk must be >= 0, got {antialias_walk}")
        self.antialias_walk = int(antialias_walk)
        self.batch = int(batch)
        if isinstance(triangles, wp.array):
            tri_np = triangles.numpy().reshape(-1, 3)
        elif torch.is_tensor(triangles):
            tri_np = triangles.detach().cpu().numpy()
        else:
            tri_np = np.asarray(triangles)
        tri_np = np.asarray(tri_np)
        if tri_np.ndim != 2 or tri_np.shape[1] != 3 or not np.issubdtype(tri_np.dtype, np.integer):
            raise RenderInputError(
                f"triangles must be integer [T, 3], got {tri_np.dtype} {tri_np.shape}"
            )
        if tri_np.shape[0] == 0 or num_vertices <= 0:
            raise RenderInputError("empty mesh: need at least one triangle and one vertex")
        if tri_np.shape[0] >= MAX_TRIANGLES:
            raise RenderInputError(f"at most {MAX_TRIANGLES - 1} triangles, got {tri_np.shape[0]}")
        if tri_np.min() < 0 or tri_np.max() >= num_vertices:
            raise RenderInputError(
                f"triangle indices must lie in [0, {num_vertices}), found range "
                f"[{tri_np.min()}, {tri_np.max()}]"
            )
        self.num_vertices = int(num_vertices)
        self.num_triangles = tri_np.shape[0]
        self.tri = wp.array(tri_np.astype(np.int32), dtype=wp.vec3i, device=self.device)
        self.wings = wp.array(edge_wings(tri_np), dtype=wp.int32, device=self.device)
        self._buffers: dict[tuple, wp.array] = {}
        self._flag = wp.zeros(1, dtype=wp.int32, device=self.device)
        # Uploads ran on Warp's stream; later work may run on torch's: settle them once here.
        wp.synchronize_device(self.device)

    # buffers -------------------------------------------------------------------------------
    def _buffer(self, name: str, shape: tuple, dtype, requires_grad: bool = True) -> wp.array:
        key = (name, dtype)
        buf = self._buffers.get(key)
        if buf is None or tuple(buf.shape) != tuple(shape):
            buf = wp.zeros(shape, dtype=dtype, device=self.device, requires_grad=requires_grad)
            self._buffers[key] = buf
        return buf

    def _scratch_grad(self, a: wp.array, name: str) -> wp.array:
        """a.grad, or a scratch buffer of its shape when a carries no gradient."""
        if a.grad is not None:
            return a.grad
        return self._buffer("scratch/" + name, a.shape, a.dtype, requires_grad=False)

    def _check_pos(self, pos: wp.array, validate: bool) -> None:
        if pos.dtype != wp.vec4 or pos.ndim != 2:
            raise RenderInputError(
                f"pos must be a Warp array2d of vec4 [B, V], got {pos.dtype} ndim={pos.ndim}"
            )
        if tuple(pos.shape) != (self.batch, self.num_vertices):
            raise RenderInputError(
                f"pos has shape {tuple(pos.shape)}, expected ({self.batch}, {self.num_vertices})"
            )
        if pos.device != self.device:
            raise RenderInputError(f"pos is on {pos.device}, renderer on {self.device}")
        if validate and not self.device.is_capturing:
            self._flag.zero_()
            wp.launch(
                K.count_nonfinite_vec4,
                pos.shape,
                inputs=[pos, self._flag],
                device=self.device,
                record_tape=False,
            )
            n = int(self._flag.numpy()[0])
            if n:
                raise RenderInputError(f"pos has {n} vertices with non-finite coordinates")

    # ops -----------------------------------------------------------------------------------
    def project(self, vertices: wp.array, mvp: wp.array, name: str = "pos") -> wp.array:
        """World vertices array(vec3) [V] (or array2d(vec3) [B, V]) and world-to-clip matrices
        array(mat44) [B] (``Cameras.view_projection``) -> clip positions array2d(vec4) [B, V],
        differentiable with respect to both."""
        if vertices.dtype != wp.vec3 or vertices.ndim not in (1, 2):
            raise RenderInputError("vertices must be a Warp array of vec3, [V] or [B, V]")
        if vertices.shape[-1] != self.num_vertices:
            raise RenderInputError(
                f"vertices has {vertices.shape[-1]} entries, renderer has {self.num_vertices}"
            )
        if mvp.dtype != wp.mat44 or tuple(mvp.shape) != (self.batch,):
            raise RenderInputError(f"mvp must be a Warp array of {self.batch} mat44")
        pos = self._buffer(name, (self.batch, self.num_vertices), wp.vec4)
        kernel = K.project_vertices if vertices.ndim == 1 else K.project_vertices_batched
        wp.launch(kernel, pos.shape, inputs=[vertices, mvp], outputs=[pos], device=self.device)
        return pos

    def rasterize(self, pos: wp.array, validate: bool = True, name: str = "rast") -> wp.array:
        """pos: array2d(vec4) [B, V] clip space -> rast array3d(vec4) [B, H, W] of
        (u, v, z/w, triangle_id + 1). ``validate`` checks finiteness (reads back one int)."""
        self._check_pos(pos, validate)
        shape = (self.batch, self.height, self.width)
        keys = self._buffer(name + "/keys", shape, wp.uint64, requires_grad=False)
        rast = self._buffer(name, shape, wp.vec4)
        _launch_rasterize(pos, self.tri, keys, rast, self.device, splits=self.raster_splits)
        tape = _active_tape()
        if tape is not None and pos.grad is not None:
            tri, device = self.tri, self.device

            def backward():
                _launch_resolve_backward(pos, tri, rast, rast.grad, pos.grad, device)

            tape.record_func(backward, [pos, rast])
        return rast

    def interpolate(self, attr: wp.array, rast: wp.array, name: str = "interpolate") -> wp.array:
        """attr: array2d(float) [V, C] or array3d(float) [B, V, C] -> array4d(float)
        [B, H, W, C]."""
        if attr.dtype != wp.float32 or attr.ndim not in (2, 3):
            raise RenderInputError("attr must be a float32 Warp array [V, C] or [B, V, C]")
        if attr.shape[-2] != self.num_vertices or (attr.ndim == 3 and attr.shape[0] != self.batch):
            raise RenderInputError(
                f"attr has shape {tuple(attr.shape)} for {self.batch} views of "
                f"{self.num_vertices} vertices"
            )
        c = attr.shape[-1]
        out = self._buffer(name, (self.batch, self.height, self.width, c), wp.float32)
        kernel = K.interpolate_batched if attr.ndim == 3 else K.interpolate_shared
        wp.launch(
            kernel,
            out.shape,
            inputs=[attr, rast, self.tri],
            outputs=[out],
            device=self.device,
            record_tape=False,
        )
        tape = _active_tape()
        if tape is not None and (attr.grad is not None or rast.grad is not None):
            grad_attr, grad_rast = attr.grad, rast.grad  # None: not wanted, kernel skipped
            tri, device = self.tri, self.device

            def backward():
                _launch_interpolate_backward(
                    attr, rast, tri, out.grad, grad_attr, grad_rast, device
                )

            tape.record_func(backward, [a for a in (attr, rast, out) if a.grad is not None])
        return out

    def texture(
        self, tex: wp.array, uv: wp.array, mode: str = "wrap", name: str = "texture"
    ) -> wp.array:
        """tex: array3d(float) [Ht, Wt, C]; uv: array4d(float) [B, H, W, 2] -> [B, H, W, C]
        (UVs with v up from the image's bottom, as :func:`texture`)."""
        if mode not in _WRAP_MODES:
            raise RenderInputError(f"mode must be one of {sorted(_WRAP_MODES)}, got {mode!r}")
        if tex.ndim != 3 or uv.ndim != 4 or uv.shape[-1] != 2:
            raise RenderInputError(
                "tex must be [Ht, Wt, C] and uv [B, H, W, 2] float32 Warp arrays"
            )
        out = self._buffer(name, (*uv.shape[:3], tex.shape[2]), wp.float32)
        wp.launch(
            K.texture_bilinear,
            out.shape,
            inputs=[tex, uv, _WRAP_MODES[mode]],
            outputs=[out],
            device=self.device,
        )
        return out

    def antialias(
        self, color: wp.array, rast: wp.array, pos: wp.array, name: str = "antialias"
    ) -> wp.array:
        """color: array4d(float) [B, H, W, C] -> antialiased [B, H, W, C]; gradients reach
        ``color`` and ``pos`` (through ``tape.record_func``)."""
        if color.ndim != 4 or tuple(color.shape[:3]) != (self.batch, self.height, self.width):
            raise RenderInputError(
                f"color must be [B, H, W, C] = [{self.batch}, {self.height}, "
                f"{self.width}, C], got {tuple(color.shape)}"
            )
        out = self._buffer(name, color.shape, wp.float32)
        dim = color.shape[:3]
        alpha = self._buffer(name + "/alpha", (*dim, 2), wp.float32, requires_grad=False)
        edge_of = self._buffer(name + "/edge_of", (*dim, 2), wp.int32, requires_grad=False)
        wp.launch(
            K.antialias_pairs,
            dim,
            inputs=[rast, pos, self.tri, self.wings, self.antialias_walk],
            outputs=[alpha, edge_of],
            device=self.device,
            record_tape=False,
        )
        wp.launch(K.antialias_forward, dim, inputs=[color, alpha], outputs=[out],
                  device=self.device, record_tape=False)
        tape = _active_tape()
        if tape is not None:
            grad_color = self._scratch_grad(color, name + "/color")
            grad_pos = self._scratch_grad(pos, name + "/pos")
            device = self.device
            tri = self.tri

            def backward():
                wp.launch(
                    K.antialias_backward,
                    dim,
                    inputs=[color, alpha, edge_of, pos, tri, out.grad, grad_color, grad_pos],
                    device=device,
                )

            tape.record_func(backward, [a for a in (color, pos, out) if a.grad is not None])
        return out


# --------------------------------------------------------------------------------------------
# torch front end of a whole taped chain (CUDA graphs)


class _TapedChainFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, vertices, mvp, attr, owner):
        ctx.owner = owner
        return owner._forward(vertices, mvp, attr)

    @staticmethod
    def backward(ctx, grad_image, grad_rast):
        return (*ctx.owner._backward(grad_image), None)


class TorchRenderer:
    """torch front end of one fixed chain, project -> rasterize -> interpolate -> antialias,
    recorded on a single ``wp.Tape``: world vertices [V, 3], world-to-clip matrices [B, 4, 4]
    (``Cameras.view_projection``) and vertex attributes [V, C] in, the antialiased attribute
    image [B, H, W, C] and rast [B, H, W, 4] out, differentiable with respect to the vertices
    and the attributes (and the matrices with ``mvp_grad=True``).

    On CUDA with ``graphs=True`` the first call runs eagerly and captures the forward and the
    backward as two CUDA graphs, which later calls replay on torch's current stream: one graph
    launch each way and no host synchronisation (with ``validate=False``). Inputs are copied
    into persistent Warp buffers (a few hundred kB); the outputs are zero-copy views
    (``wp.to_torch``) of the renderer's buffers, overwritten by the next call: clone them to
    keep them longer. Append a column of ones to ``attr`` for an antialiased opacity channel.
    """

    def __init__(
        self,
        triangles,
        num_vertices: int,
        height: int,
        width: int,
        batch: int,
        channels: int,
        device: str | wp.Device | None = None,
        graphs: bool = True,
        validate: bool = True,
        mvp_grad: bool = False,
        raster_splits: int | None = None,
        antialias_walk: int = DEFAULT_AA_WALK,
    ):
        r = Renderer(
            triangles, num_vertices, height, width, batch, device, raster_splits, antialias_walk
        )
        if channels <= 0:
            raise RenderInputError(f"channels must be positive, got {channels}")
        self.renderer = r
        self.channels = int(channels)
        self.validate = validate
        dev = r.device
        self.vertices = wp.zeros(r.num_vertices, dtype=wp.vec3, device=dev, requires_grad=True)
        # Camera gradients are opt-in: every vertex adds into its view's 16 matrix entries.
        self.mvp = wp.zeros(r.batch, dtype=wp.mat44, device=dev, requires_grad=mvp_grad)
        self.attr = wp.zeros(
            (r.num_vertices, channels), dtype=float, device=dev, requires_grad=True
        )
        self.seed = wp.zeros((r.batch, r.height, r.width, channels), dtype=float, device=dev)
        self._vertices_t = wp.to_torch(self.vertices, requires_grad=False)
        self._mvp_t = wp.to_torch(self.mvp, requires_grad=False)
        self._attr_t = wp.to_torch(self.attr, requires_grad=False)
        self._seed_t = wp.to_torch(self.seed, requires_grad=False)
        self.tape = wp.Tape()
        self.use_graphs = bool(graphs) and dev.is_cuda
        self._graphs: dict[str, object] = {}
        self._out = None
        self._rast = None
        wp.synchronize_device(dev)  # the zero-fills ran on Warp's stream, the calls use torch's

    def __call__(
        self, vertices: torch.Tensor, mvp: torch.Tensor, attr: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """vertices [V, 3], mvp [B, 4, 4], attr [V, C] float32 on the renderer's device ->
        (image [B, H, W, C], rast [B, H, W, 4])."""
        r = self.renderer
        expect = {
            "vertices": (vertices, (r.num_vertices, 3)),
            "mvp": (mvp, (r.batch, 4, 4)),
            "attr": (attr, (r.num_vertices, self.channels)),
        }
        for name, (t, shape) in expect.items():
            if not torch.is_tensor(t) or t.dtype != torch.float32 or tuple(t.shape) != shape:
                raise RenderInputError(
                    f"{name} must be a float32 tensor of shape {shape}, got "
                    f"{getattr(t, 'dtype', type(t))} {tuple(getattr(t, 'shape', ()))}"
                )
            if t.device != self._vertices_t.device:
                raise RenderInputError(f"{name} is on {t.device}, renderer on {r.device}")
            if self.validate and not _capturing(t) and not bool(torch.isfinite(t).all()):
                raise RenderInputError(f"{name} has non-finite values")
        return _TapedChainFn.apply(vertices, mvp, attr, self)

    def _scope(self):
        if self.renderer.device.is_cuda:
            return wp.ScopedStream(wp.stream_from_torch(self._vertices_t.device), sync_enter=False)
        return contextlib.nullcontext()

    def _chain(self):
        r = self.renderer
        pos = r.project(self.vertices, self.mvp)
        rast = r.rasterize(pos, validate=False)
        return r.antialias(r.interpolate(self.attr, rast), rast, pos), rast

    def _back_chain(self):
        self.tape.zero()
        self._out.grad.assign(self.seed)
        self.tape.backward()

    def _replay_or_run(self, name: str, run) -> None:
        graph = self._graphs.get(name)
        if graph is not None:
            wp.capture_launch(graph, stream=wp.stream_from_torch(self._vertices_t.device))
            return
        with self._scope():
            run(eager=True)
        if self.use_graphs:
            # Capture on Warp's own stream (torch's default stream cannot be captured); the
            # replays above go to torch's stream.
            with wp.ScopedCapture(device=self.renderer.device) as capture:
                run(eager=False)
            self._graphs[name] = capture.graph

    def _forward(self, vertices, mvp, attr):
        self._vertices_t.copy_(vertices.detach())
        self._mvp_t.copy_(mvp.detach())
        self._attr_t.copy_(attr.detach())

        def run(eager: bool):
            if eager:  # record the tape once; graph replays reuse its buffers
                self.tape.reset()
                with self.tape:
                    self._out, self._rast = self._chain()
            else:
                self._chain()

        self._replay_or_run("forward", run)
        return wp.to_torch(self._out, requires_grad=False), wp.to_torch(
            self._rast, requires_grad=False
        )

    def _backward(self, grad_image):
        self._seed_t.copy_(grad_image)
        self._replay_or_run("backward", lambda eager: self._back_chain())
        grads = (self.vertices.grad, self.mvp.grad, self.attr.grad)
        # Clone: torch may keep a returned tensor as a leaf's .grad, and ours get zeroed.
        return tuple(
            None if g is None else wp.to_torch(g, requires_grad=False).clone() for g in grads
        )
