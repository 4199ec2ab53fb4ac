"""Differentiable rasterization: cameras in, images out.

Four ops with nvdiffrast's tensor contracts, written as Warp kernels (``hew_kernels.raster``) and
usable two ways:

- torch: :func:`rasterize`, :func:`interpolate`, :func:`texture`, :func:`antialias` take and
  return torch tensors ([B, H, W, C] float32) and are ``torch.autograd`` functions whose
  backward launches the Warp adjoint kernels. Tensors are shared with Warp zero-copy
  (``wp.from_torch``) and the kernels run on torch's current CUDA stream.
- Warp: :class:`Renderer` owns preallocated output buffers for one image size and batch and
  records its launches on the active ``wp.Tape``, so a whole iteration (forward and
  ``tape.backward``) can be captured in a CUDA graph (``wp.ScopedCapture``).
- torch over one tape: :class:`TorchRenderer` runs project -> rasterize -> interpolate ->
  antialias as one ``torch.autograd.Function`` around a ``wp.Tape``, with zero-copy torch
  outputs, and on CUDA replays the forward and the backward from two CUDA graphs (the fast
  path for a training loop).

No host synchronisation happens inside the op chain on CUDA once the input checks are off:
``validate=False`` (the checks read data back from the GPU; they are skipped automatically
while a CUDA graph is being captured) and, for :func:`antialias`, precomputed ``wings`` from
:func:`edge_wings`. Nothing is sized from data: all shapes come from the inputs' metadata.

Conventions:

- ``pos``: clip-space positions [B, V, 4] float32; ``tri``: int32 [T, 3] shared by all views.
- ``rast`` [B, H, W, 4] = (u, v, z/w, triangle_id + 1), all zero on background. ``u, v`` weigh
  the triangle's vertices 0 and 1 (vertex 2 gets 1 - u - v), perspective-correct.
- Pixel (x, y) has its centre at ndc ``((2x + 1)/W - 1, 1 - (2y + 1)/H)``: row 0 is the TOP
  of the image (``y_ndc = +1``), so images are upright; nvdiffrast's row 0 is ``y_ndc = -1``
  (flip rows to compare).
- Depth test: the smallest ``z/w`` in ``[-1, 1]`` wins; equal (quantised) depths go to the
  lowest triangle id. A pixel centre exactly on an edge belongs to the triangle on its ``+x``
  side (``+y`` side, towards row 0, for horizontal edges); shared edges are watertight.
- Texture coordinates: OBJ's convention, v up from the image's bottom (see :func:`texture`).
- All triangles are drawn (no back-face culling); antialias needs a welded mesh (duplicated
  vertices make every edge a silhouette). Triangles crossing the eye plane are handled by
  homogeneous rasterization (no geometric clipping) but scan the whole image.
- Texture filtering is bilinear only (no mip-maps; nvdiffrast's ``rast_db`` is not produced).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from hew.device import torch_stream_scope, warp_device_of, warp_view
from hew.errors import HewError
from hew_kernels import raster as K

__all__ = [
    "RenderInputError",
    "edge_wings",
    "rasterize",
    "interpolate",
    "texture",
    "antialias",
    "coverage",
]

MAX_TRIANGLES = 1 << 24  # triangle ids travel as float32 in rast[..., 3]


class RenderInputError(HewError, ValueError):
    """Bad input to a render op: wrong shape or dtype, empty mesh, out-of-range triangle index,
    non-finite positions or an empty image."""


# --------------------------------------------------------------------------------------------
# Input checks


def _resolution(resolution: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(resolution, int):
        resolution = (resolution, resolution)
    if len(resolution) != 2:
        raise RenderInputError(f"resolution must be (height, width), got {resolution!r}")
    h, w = (int(r) for r in resolution)
    if h <= 0 or w <= 0:
        raise RenderInputError(f"image size must be positive, got height={h}, width={w}")
    return h, w


def _capturing(t: torch.Tensor) -> bool:
    return t.is_cuda and torch.cuda.is_current_stream_capturing()


def _check_pos(pos: torch.Tensor, validate: bool) -> None:
    if not torch.is_tensor(pos) or pos.dtype != torch.float32:
        raise RenderInputError(f"pos must be a float32 tensor, got {getattr(pos, 'dtype', pos)}")
    if pos.ndim != 3 or pos.shape[-1] != 4:
        raise RenderInputError(
            f"pos must be clip-space positions [B, V, 4], got {tuple(pos.shape)}; "
            "use Cameras.clip_positions(vertices)"
        )
    if pos.shape[0] == 0 or pos.shape[1] == 0:
        raise RenderInputError(f"empty mesh or batch: pos has shape {tuple(pos.shape)}")
    if validate and not _capturing(pos) and not bool(torch.isfinite(pos).all()):
        bad = (~torch.isfinite(pos)).any(-1).nonzero()[:5].tolist()
        raise RenderInputError(f"pos has non-finite values (first [view, vertex]: {bad})")


def _check_tri(tri: torch.Tensor, num_vertices: int, device: torch.device, validate: bool) -> None:
    if not torch.is_tensor(tri) or tri.dtype != torch.int32:
        raise RenderInputError(
            f"tri must be an int32 tensor [T, 3], got {getattr(tri, 'dtype', tri)}"
        )
    if tri.ndim != 2 or tri.shape[1] != 3:
        raise RenderInputError(f"tri must have shape [T, 3], got {tuple(tri.shape)}")
    if tri.shape[0] == 0:
        raise RenderInputError("empty mesh: tri has no triangles")
    if tri.shape[0] >= MAX_TRIANGLES:
        raise RenderInputError(f"at most {MAX_TRIANGLES - 1} triangles, got {tri.shape[0]}")
    if tri.device != device:
        raise RenderInputError(f"tri is on {tri.device} but pos is on {device}")
    if validate and not _capturing(tri):
        lo, hi = int(tri.min()), int(tri.max())
        if lo < 0 or hi >= num_vertices:
            raise RenderInputError(
                f"triangle indices must lie in [0, {num_vertices}) for {num_vertices} vertices, "
                f"found range [{lo}, {hi}]"
            )


def _check_rast(rast: torch.Tensor, batch: int | None = None) -> None:
    if (
        not torch.is_tensor(rast)
        or rast.dtype != torch.float32
        or rast.ndim != 4
        or rast.shape[-1] != 4
    ):
        raise RenderInputError(
            f"rast must be the float32 [B, H, W, 4] output of rasterize, got "
            f"{getattr(rast, 'dtype', type(rast))} {tuple(getattr(rast, 'shape', ()))}"
        )
    if batch is not None and rast.shape[0] != batch:
        raise RenderInputError(f"rast has {rast.shape[0]} views, expected {batch}")


def _check_rast_ids(rast: torch.Tensor, tri: torch.Tensor, validate: bool) -> None:
    if validate and not _capturing(rast):
        top = int(rast[..., 3].max())
        if top > tri.shape[0]:
            raise RenderInputError(
                f"rast refers to triangle {top - 1} but tri has {tri.shape[0]} rows: "
                "pass the triangles that were rasterized"
            )


def _check_image(name: str, img: torch.Tensor, rast: torch.Tensor) -> None:
    if not torch.is_tensor(img) or img.dtype != torch.float32 or img.ndim != 4:
        raise RenderInputError(f"{name} must be a float32 tensor [B, H, W, C]")
    if img.shape[:3] != rast.shape[:3]:
        raise RenderInputError(
            f"{name} has shape {tuple(img.shape)}, expected [B, H, W, C] with [B, H, W] = "
            f"{tuple(rast.shape[:3])}"
        )
    if img.shape[3] == 0:
        raise RenderInputError(f"{name} has no channels")


# --------------------------------------------------------------------------------------------
# Topology for antialias


def edge_wings(tri: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Edge adjacency for antialias, int32 [T, 6] (nvdiffrast's topology hash, as a table).

    For edge k of triangle t (the edge opposite vertex k, from vertex k+1 to k+2):
    ``wings[t, k]`` is the opposite ("wing") vertex of the other triangle on that edge and
    ``wings[t, 3 + k]`` that triangle; both -1 for boundary and non-manifold edges (always
    silhouette candidates). tri: int [T, 3]. Returns torch on tri's device when given torch.
    Computed on the host once per topology; pass it to :func:`antialias`.
    """
    as_torch = torch.is_tensor(tri)
    device = tri.device if as_torch else None
    t = (tri.detach().cpu().numpy() if as_torch else np.asarray(tri)).astype(np.int64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise RenderInputError(f"tri must have shape [T, 3], got {t.shape}")
    n = t.shape[0]
    a = t[:, [1, 2, 0]].reshape(-1)
    b = t[:, [2, 0, 1]].reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    key = lo * (int(t.max(initial=0)) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # Runs of equal keys: an edge shared by exactly two triangles gets the other's vertex.
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    wing = np.full(3 * n, -1, np.int64)
    other = np.full(3 * n, -1, np.int64)
    pair = starts[counts == 2]
    e0, e1 = order[pair], order[pair + 1]
    opposite = t.reshape(-1)  # edge k of t is opposite vertex t[k]: same flat index
    wing[e0], wing[e1] = opposite[e1], opposite[e0]
    other[e0], other[e1] = e1 // 3, e0 // 3
    table = np.concatenate([wing.reshape(n, 3), other.reshape(n, 3)], 1).astype(np.int32)
    return torch.from_numpy(table).to(device) if as_torch else table


# --------------------------------------------------------------------------------------------
# torch <-> Warp bridge


def _active_tape() -> wp.Tape | None:
    """The wp.Tape being recorded, if any (Warp keeps it on its runtime; no public getter)."""
    runtime = getattr(wp._src.context, "runtime", None)
    return None if runtime is None else runtime.tape


_wp_device = warp_device_of
_scope = torch_stream_scope
_w = warp_view


def default_raster_splits(device) -> int:
    """Threads per triangle of the visibility pass: 4 on CUDA, where one thread per triangle
    leaves the GPU short of threads and serialises large triangles, 1 on the CPU (Warp runs a
    CPU launch on one core: more threads only repeat the set-up). Timings: docs/benchmarks.md."""
    return 4 if wp.get_device(device).is_cuda else 1


def _launch_rasterize(pos, tri, keys, rast, device, splits: int | None = None):
    splits = default_raster_splits(device) if splits is None else splits
    b, h, w = keys.shape
    wp.launch(K.clear_keys, (b, h, w), inputs=[keys], device=device, record_tape=False)
    wp.launch(
        K.rasterize_triangles,
        (b, tri.shape[0], splits),
        inputs=[pos, tri, keys, splits],
        device=device,
        record_tape=False,
    )
    wp.launch(
        K.resolve_pixels,
        (b, h, w),
        inputs=[pos, tri, keys],
        outputs=[rast],
        device=device,
        record_tape=False,
    )


# Pixels per thread in the backward kernels (see resolve_pixels_backward): long enough to span
# a triangle's row of pixels at 512-1024 px, short enough to keep every SM busy.
BACKWARD_RUN = 16


def _launch_resolve_backward(pos, tri, rast, grad_rast, grad_pos, device):
    """grad_pos += d loss / d pos of resolve_pixels (rasterize's differentiable part)."""
    b, h, w = rast.shape
    wp.launch(
        K.resolve_pixels_backward,
        (b, h, (w + BACKWARD_RUN - 1) // BACKWARD_RUN),
        inputs=[pos, tri, rast, grad_rast, BACKWARD_RUN, grad_pos],
        device=device,
        record_tape=False,
    )


def _as_batched(a: wp.array) -> wp.array:
    """A [V, C] attribute array (or its gradient) as a [1, V, C] view."""
    return a.reshape((1, *a.shape)) if a.ndim == 2 else a


def _launch_interpolate_backward(attr, rast, tri, grad_out, grad_attr, grad_rast, device):
    """grad_attr += d loss / d attr, grad_rast += d loss / d (u, v) of interpolate; either
    gradient may be None (not wanted: its kernel is skipped)."""
    b, h, w = rast.shape
    if grad_attr is not None:
        wp.launch(
            K.interpolate_backward_attr,
            (b, h, (w + BACKWARD_RUN - 1) // BACKWARD_RUN, attr.shape[-1]),
            inputs=[rast, tri, grad_out, BACKWARD_RUN],
            outputs=[_as_batched(grad_attr)],
            device=device,
            record_tape=False,
        )
    if grad_rast is not None:
        wp.launch(
            K.interpolate_backward_barycentrics,
            (b, h, w),
            inputs=[_as_batched(attr), rast, tri, grad_out],
            outputs=[grad_rast],
            device=device,
            record_tape=False,
        )


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pos, tri, height, width):
        b = pos.shape[0]
        rast = torch.empty((b, height, width, 4), dtype=torch.float32, device=pos.device)
        keys = torch.empty((b, height, width), dtype=torch.int64, device=pos.device)
        dev = _wp_device(pos)
        with _scope(pos):
            _launch_rasterize(
                _w(pos, wp.vec4),
                _w(tri, wp.vec3i),
                _w(keys, wp.uint64),
                _w(rast, wp.vec4),
                dev,
            )
        ctx.save_for_backward(pos, tri, keys, rast)
        ctx.mark_non_differentiable(keys)
        return rast

    @staticmethod
    def backward(ctx, grad_rast):
        pos, tri, keys, rast = ctx.saved_tensors
        grad_pos = torch.zeros_like(pos)
        with _scope(pos):
            _launch_resolve_backward(
                _w(pos, wp.vec4),
                _w(tri, wp.vec3i),
                _w(rast, wp.vec4),
                _w(grad_rast.contiguous(), wp.vec4),
                _w(grad_pos, wp.vec4),
                _wp_device(pos),
            )
        return grad_pos, None, None, None


def rasterize(
    pos: torch.Tensor, tri: torch.Tensor, resolution: int | Sequence[int], validate: bool = True
) -> torch.Tensor:
    """Visible triangle, barycentrics and depth at every pixel centre.

    pos: float32 [B, V, 4] clip space; tri: int32 [T, 3]; resolution: (H, W) or an int.
    Returns rast float32 [B, H, W, 4] = (u, v, z/w, triangle_id + 1), differentiable in u, v,
    z/w with respect to ``pos`` (silhouette gradients come from :func:`antialias`).
    ``validate`` checks index range and finiteness (a host synchronisation on CUDA).
    """
    height, width = _resolution(resolution)
    _check_pos(pos, validate)
    _check_tri(tri, pos.shape[1], pos.device, validate)
    return _RasterizeFn.apply(pos.contiguous(), tri.contiguous(), height, width)


class _InterpolateFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, attr, rast, tri):
        b, h, w, _ = rast.shape
        c = attr.shape[-1]
        out = torch.empty((b, h, w, c), dtype=torch.float32, device=attr.device)
        kernel = K.interpolate_batched if attr.ndim == 3 else K.interpolate_shared
        with _scope(attr):
            wp.launch(
                kernel,
                (b, h, w, c),
                inputs=[_w(attr), _w(rast, wp.vec4), _w(tri, wp.vec3i)],
                outputs=[_w(out)],
                device=_wp_device(attr),
                record_tape=False,
            )
        ctx.save_for_backward(attr, rast, tri, out)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        attr, rast, tri, out = ctx.saved_tensors
        want_attr, want_rast = ctx.needs_input_grad[:2]
        grad_attr = torch.zeros_like(attr) if want_attr else None
        grad_rast = torch.zeros_like(rast) if want_rast else None
        with _scope(attr):
            _launch_interpolate_backward(
                _w(attr),
                _w(rast, wp.vec4),
                _w(tri, wp.vec3i),
                _w(grad_out.contiguous()),
                None if grad_attr is None else _w(grad_attr),
                None if grad_rast is None else _w(grad_rast, wp.vec4),
                _wp_device(attr),
            )
        return grad_attr, grad_rast, None


def interpolate(
    attr: torch.Tensor, rast: torch.Tensor, tri: torch.Tensor, validate: bool = True
) -> torch.Tensor:
    """Interpolate vertex attributes to pixels: out = u a0 + v a1 + (1 - u - v) a2, zero on
    background.

    attr: float32 [V, C] (shared by all views) or [B, V, C]; rast: [B, H, W, 4]; tri: int32
    [T, 3] with one row per rasterized triangle (the one given to :func:`rasterize`, or a
    parallel index buffer such as UV faces). Returns float32 [B, H, W, C], differentiable with
    respect to ``attr`` and, through ``rast``, the vertex positions. ``validate`` checks that
    ``tri`` indexes ``attr`` and covers rast's triangle ids (a host synchronisation on CUDA).
    """
    _check_rast(rast)
    if not torch.is_tensor(attr) or attr.dtype != torch.float32 or attr.ndim not in (2, 3):
        raise RenderInputError(
            f"attr must be float32 [V, C] or [B, V, C], got {getattr(attr, 'dtype', type(attr))} "
            f"{tuple(getattr(attr, 'shape', ()))}"
        )
    if attr.ndim == 3 and attr.shape[0] != rast.shape[0]:
        raise RenderInputError(f"attr has batch {attr.shape[0]}, rast has {rast.shape[0]}")
    if attr.shape[-1] == 0 or attr.shape[-2] == 0:
        raise RenderInputError(f"attr is empty: shape {tuple(attr.shape)}")
    if tri.dtype != torch.int32 or tri.ndim != 2 or tri.shape[1] != 3:
        raise RenderInputError(f"tri must be int32 [T, 3], got {tri.dtype} {tuple(tri.shape)}")
    if attr.device != rast.device or tri.device != rast.device:
        raise RenderInputError("attr, rast and tri must be on one device")
    _check_tri(tri, attr.shape[-2], attr.device, validate)
    _check_rast_ids(rast, tri, validate)
    return _InterpolateFn.apply(attr.contiguous(), rast.contiguous(), tri.contiguous())


_WRAP_MODES = {"clamp": 0, "wrap": 1}


class _TextureFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, tex, uv, mode):
        b, h, w, _ = uv.shape
        c = tex.shape[2]
        out = torch.empty((b, h, w, c), dtype=torch.float32, device=tex.device)
        with _scope(tex):
            wp.launch(
                K.texture_bilinear,
                (b, h, w, c),
                inputs=[_w(tex), _w(uv), mode],
                outputs=[_w(out)],
                device=_wp_device(tex),
                record_tape=False,
            )
        ctx.mode = mode
        ctx.save_for_backward(tex, uv, out)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        tex, uv, out = ctx.saved_tensors
        b, h, w, c = out.shape
        grad_tex = torch.zeros_like(tex)
        grad_uv = torch.zeros_like(uv)
        with _scope(tex):
            wp.launch(
                K.texture_bilinear,
                (b, h, w, c),
                inputs=[_w(tex), _w(uv), ctx.mode],
                outputs=[_w(out)],
                adj_inputs=[_w(grad_tex), _w(grad_uv), 0],
                adj_outputs=[_w(grad_out.contiguous())],
                adjoint=True,
                device=_wp_device(tex),
            )
        return grad_tex, grad_uv, None


def texture(tex: torch.Tensor, uv: torch.Tensor, mode: str = "wrap") -> torch.Tensor:
    """Bilinear texture lookup with gradients to the texels and the coordinates.

    tex: float32 [Ht, Wt, C], row 0 the image's top (as the image file stores it); uv: float32
    [B, H, W, 2] in hew's one UV convention, OBJ's and Blender's: u to the right along the
    columns, v up from the image's bottom, so (0, 0) is the bottom-left corner, (0, 1) the
    top-left, and texel (i, j) is centred at ((j + 0.5) / Wt, 1 - (i + 0.5) / Ht). Templates,
    ``uv_region_mask``, renders and OBJ files keep UVs in it; only the GLB writer flips v
    (glTF's origin is the top-left). mode: "wrap" (periodic) or "clamp" (edge texels extend).
    Returns [B, H, W, C]. Every pixel is sampled, background included: multiply by a coverage
    mask.
    """
    if mode not in _WRAP_MODES:
        raise RenderInputError(f"mode must be one of {sorted(_WRAP_MODES)}, got {mode!r}")
    if not torch.is_tensor(tex) or tex.dtype != torch.float32 or tex.ndim != 3:
        raise RenderInputError("tex must be a float32 tensor [Ht, Wt, C]")
    if min(tex.shape) == 0:
        raise RenderInputError(f"tex is empty: shape {tuple(tex.shape)}")
    if not torch.is_tensor(uv) or uv.dtype != torch.float32 or uv.ndim != 4 or uv.shape[-1] != 2:
        raise RenderInputError(
            f"uv must be float32 [B, H, W, 2], got {tuple(getattr(uv, 'shape', ()))}"
        )
    if uv.device != tex.device:
        raise RenderInputError("tex and uv must be on one device")
    return _TextureFn.apply(tex.contiguous(), uv.contiguous(), _WRAP_MODES[mode])


class _AntialiasFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, color, rast, pos, tri, wings, max_walk):
        b, h, w, _ = color.shape
        out = torch.empty_like(color)
        alpha = torch.empty((b, h, w, 2), dtype=torch.float32, device=color.device)
        edge_of = torch.empty((b, h, w, 2), dtype=torch.int32, device=color.device)
        with _scope(color):
            device = _wp_device(color)
            wp.launch(
                K.antialias_pairs,
                (b, h, w),
                inputs=[_w(rast, wp.vec4), _w(pos, wp.vec4), _w(tri, wp.vec3i), _w(wings),
                        max_walk],
                outputs=[_w(alpha), _w(edge_of)],
                device=device,
                record_tape=False,
            )
            wp.launch(K.antialias_forward, (b, h, w), inputs=[_w(color), _w(alpha)],
                      outputs=[_w(out)], device=device, record_tape=False)
        ctx.save_for_backward(color, pos, tri, alpha, edge_of)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        color, pos, tri, alpha, edge_of = ctx.saved_tensors
        b, h, w, _ = color.shape
        grad_color = torch.zeros_like(color)
        grad_pos = torch.zeros_like(pos)
        with _scope(color):
            wp.launch(
                K.antialias_backward,
                (b, h, w),
                inputs=[
                    _w(color),
                    _w(alpha),
                    _w(edge_of),
                    _w(pos, wp.vec4),
                    _w(tri, wp.vec3i),
                    _w(grad_out.contiguous()),
                    _w(grad_color),
                    _w(grad_pos, wp.vec4),
                ],
                device=_wp_device(color),
                record_tape=False,
            )
        return grad_color, None, grad_pos, None, None, None


DEFAULT_AA_WALK = 8


def antialias(
    color: torch.Tensor,
    rast: torch.Tensor,
    pos: torch.Tensor,
    tri: torch.Tensor,
    wings: torch.Tensor | None = None,
    validate: bool = True,
    max_walk: int = DEFAULT_AA_WALK,
) -> torch.Tensor:
    """Analytic silhouette antialiasing (nvdiffrast's): where neighbouring pixels show
    different triangles, the silhouette edge that crosses the segment between the two pixel
    centres at fraction d blends one pixel towards the other by |0.5 - d|, which sends coverage
    gradients to the edge's two vertices.

    nvdiffrast only tests the edges of the nearer pixel's own triangle; here the segment is
    followed into neighbouring triangles (up to ``max_walk`` of them) until it leaves the
    surface, so silhouettes made of triangles that cover no pixel centre (small, or
    foreshortened at the limb of a smooth closed mesh) are found too. ``max_walk=0``
    reproduces nvdiffrast.

    color: float32 [B, H, W, C]; rast: [B, H, W, 4] from :func:`rasterize`; pos: [B, V, 4] and
    tri: int32 [T, 3] as rasterized; wings: int32 [T, 6] from :func:`edge_wings` (computed on
    the host here when None, which synchronises; precompute it once per topology). Returns
    float32 [B, H, W, C], differentiable with respect to ``color`` and ``pos``.
    """
    _check_rast(rast, pos.shape[0] if torch.is_tensor(pos) and pos.ndim == 3 else None)
    _check_image("color", color, rast)
    _check_pos(pos, validate)
    _check_tri(tri, pos.shape[1], pos.device, validate)
    _check_rast_ids(rast, tri, validate)
    if wings is None:
        wings = edge_wings(tri)
    if wings.dtype != torch.int32 or tuple(wings.shape) != (tri.shape[0], 6):
        raise RenderInputError(f"wings must be int32 [{tri.shape[0]}, 6] from edge_wings(tri)")
    if max_walk < 0:
        raise RenderInputError(f"max_walk must be >= 0, got {max_walk}")
    if color.device != pos.device or rast.device != pos.device or wings.device != pos.device:
        raise RenderInputError("color, rast, pos, tri and wings must be on one device")
    return _AntialiasFn.apply(
        color.contiguous(),
        rast.contiguous(),
        pos.contiguous(),
        tri.contiguous(),
        wings.contiguous(),
        int(max_walk),
    )


def coverage(rast: torch.Tensor) -> torch.Tensor:
    """Hard coverage mask [B, H, W, 1] (1 where a triangle is visible). Antialias it for an
    opacity with gradients: ``antialias(coverage(rast), rast, pos, tri, wings)``."""
    return (rast[..., 3:4] > 0).to(torch.float32)
