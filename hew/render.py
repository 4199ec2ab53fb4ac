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

import contextlib
from collections.abc import Sequence

import numpy as np
import torch
import warp as wp

from hew.device import to_device, torch_stream_scope, warp_device_of, warp_view
from hew_kernels import raster as K

__all__ = [
    "RenderInputError",
    "edge_wings",
    "rasterize",
    "interpolate",
    "texture",
    "antialias",
    "coverage",
    "Renderer",
    "TorchRenderer",
    "vertex_normals",
    "normal_image",
    "lambertian",
    "random_light_directions",
    "composite",
    "shade",
]

MAX_TRIANGLES = 1 << 24  # triangle ids travel as float32 in rast[..., 3]


class RenderInputError(ValueError):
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
    leaves the GPU short of threads and serialises large triangles (4 x 1024², 9,600
    triangles on an H100: the pass took 1.26 ms with 1, 0.8 ms with 4), 1 on the CPU (Warp
    runs a CPU launch on one core: more threads only repeat the set-up, 5 % slower)."""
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


# --------------------------------------------------------------------------------------------
# Shading helpers (torch)


def vertex_normals(vertices: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals, differentiable. vertices [V, 3] or [B, V, 3]; tri int
    [T, 3] (counter-clockwise front faces). Returns the shape of ``vertices``."""
    batched = vertices.ndim == 3
    v = vertices if batched else vertices[None]
    t = tri.long()
    # index_select, not v[:, t[:, k]]: its backward is an index_add (atomics on CUDA), where
    # advanced indexing's sorts the indices (0.7 ms each in a generate step on an H100).
    a, b, c = (v.index_select(1, t[:, k]) for k in range(3))
    face = torch.cross(b - a, c - a, dim=-1)  # length = twice the area: area weighting
    n = torch.zeros_like(v)
    for k in range(3):
        n = n.index_add(1, t[:, k], face)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    return n if batched else n[0]


def normal_image(
    normals: torch.Tensor,
    mask: torch.Tensor,
    view: torch.Tensor | None = None,
    background: float | Sequence[float] | torch.Tensor = 0.0,
) -> torch.Tensor:
    """Normal map colours (n + 1) / 2 from interpolated normals [B, H, W, 3], renormalised; in
    camera space (x right, y up, z towards the viewer) when ``view`` [B, 4, 4] is given, else in
    world space. ``mask`` [B, H, W, 1] (e.g. antialiased coverage) composites ``background``."""
    n = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    if view is not None:
        n = torch.einsum("bij,bhwj->bhwi", view[:, :3, :3].to(n.dtype), n)
    return composite(n * 0.5 + 0.5, mask, background)


def random_light_directions(
    cameras,
    rng: np.random.Generator | int | None = None,
    max_angle: float = 60.0,
) -> torch.Tensor:
    """Unit directions towards a light per view [B, 3] (world space): the direction to the
    camera tilted by a random angle up to ``max_angle`` degrees, uniform over that cap (a light
    near the viewer, as in DreamFusion-style shading)."""
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    eye = cameras.eye.detach().cpu().numpy().astype(np.float64)
    target_dir = -cameras.view[:, 2, :3].detach().cpu().numpy().astype(np.float64)  # forward
    to_cam = -target_dir / np.linalg.norm(target_dir, axis=-1, keepdims=True)
    del eye
    b = to_cam.shape[0]
    cos_max = np.cos(np.deg2rad(max_angle))
    cos_t = gen.uniform(cos_max, 1.0, b)
    phi = gen.uniform(0.0, 2.0 * np.pi, b)
    sin_t = np.sqrt(1.0 - cos_t**2)
    # Orthonormal frame around the direction to the camera.
    helper = np.where(np.abs(to_cam[:, 1:2]) < 0.9, [[0.0, 1.0, 0.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(to_cam, helper)
    e1 /= np.linalg.norm(e1, axis=-1, keepdims=True)
    e2 = np.cross(to_cam, e1)
    d = cos_t[:, None] * to_cam + sin_t[:, None] * (
        np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    )
    return torch.as_tensor(d, dtype=torch.float32, device=cameras.device)


def lambertian(
    normals: torch.Tensor,
    light_dir: torch.Tensor,
    albedo: float | Sequence[float] | torch.Tensor = 1.0,
    ambient: float | torch.Tensor = 0.3,
    diffuse: float | torch.Tensor = 0.7,
) -> torch.Tensor:
    """Lambertian shading albedo * (ambient + diffuse * max(0, n . l)).

    normals: [B, H, W, 3] (renormalised here); light_dir: [B, 3] unit directions towards the
    light; albedo: a scalar, [3] (uniform, as in the geometry stage) or an image [B, H, W, 3]
    (textured shading); ambient, diffuse: scalars or [B]. Returns [B, H, W, 3]."""
    n = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos = torch.einsum("bhwi,bi->bhw", n, light_dir.to(n.dtype)).clamp_min(0.0)[..., None]
    amb = _per_view(ambient, n)
    dif = _per_view(diffuse, n)
    if isinstance(albedo, (int, float)):
        return float(albedo) * (amb + dif * cos).expand(*cos.shape[:-1], 3)
    alb = to_device(albedo, n.device, n.dtype)
    if alb.ndim == 0:
        alb = alb.expand(3)
    if alb.ndim == 1:
        alb = alb.reshape(1, 1, 1, -1)
    return alb * (amb + dif * cos)


def _per_view(value, like: torch.Tensor):
    """A scalar stays a Python number (no tensor to copy to the device); a per-view [B] value
    becomes [B, 1, 1, 1] on ``like``'s device."""
    if isinstance(value, (int, float)):
        return float(value)
    return to_device(value, like.device, like.dtype).reshape(-1, 1, 1, 1)


def composite(
    foreground: torch.Tensor,
    mask: torch.Tensor,
    background: str | float | Sequence[float] | torch.Tensor = 0.0,
    rng: np.random.Generator | int | None = None,
) -> torch.Tensor:
    """mask * foreground + (1 - mask) * background.

    foreground [B, H, W, C]; mask [B, H, W, 1] in [0, 1]; background: a scalar, a colour [C],
    an image [B, H, W, C] or [H, W, C], "white", "black", or "random" (one uniform colour per
    view from ``rng``)."""
    if isinstance(background, str):
        if background == "white":
            background = 1.0
        elif background == "black":
            background = 0.0
        elif background == "random":
            gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
            b, c = foreground.shape[0], foreground.shape[-1]
            background = to_device(gen.uniform(0, 1, (b, 1, 1, c)), foreground.device,
                                   foreground.dtype)
        else:
            raise RenderInputError(
                f"background must be 'white', 'black', 'random', a colour or an "
                f"image, got {background!r}"
            )
    if isinstance(background, (int, float)):
        return mask * foreground + (1.0 - mask) * float(background)
    bg = to_device(background, foreground.device, foreground.dtype)
    if bg.ndim == 1:
        bg = bg.reshape(1, 1, 1, -1)
    return mask * foreground + (1.0 - mask) * bg


def shade(
    vertices: torch.Tensor,
    tri: torch.Tensor,
    cameras,
    resolution: int | Sequence[int],
    mode: str = "lambertian",
    wings: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    albedo: float | Sequence[float] | torch.Tensor = 0.8,
    uv: torch.Tensor | None = None,
    uv_tri: torch.Tensor | None = None,
    tex: torch.Tensor | None = None,
    light_dir: torch.Tensor | None = None,
    ambient: float = 0.3,
    background: str | float | Sequence[float] | torch.Tensor = 1.0,
    rng: np.random.Generator | int | None = None,
    validate: bool = True,
) -> dict[str, torch.Tensor]:
    """Render a mesh from a batch of cameras; everything differentiable with respect to
    ``vertices`` (and ``tex``).

    vertices: world [V, 3] or [B, V, 3]; tri: int32 [T, 3]; cameras: ``hew.cameras.Cameras``
    (B views). mode: "normal_world", "normal_camera", "lambertian" (uniform ``albedo``, the
    geometry stage) or "textured" (``tex`` [Ht, Wt, 3] sampled at ``uv`` [Vt, 2] through
    ``uv_tri`` [T, 3], default ``tri``, times Lambertian light). ``light_dir`` [B, 3] defaults
    to :func:`random_light_directions`. Returns "image" [B, H, W, 3], "mask" [B, H, W, 1]
    (antialiased opacity), "rast" and "normals" (interpolated world normals [B, H, W, 3]).
    """
    pos = cameras.clip_positions(vertices)
    rast = rasterize(pos, tri, resolution, validate=validate)
    if wings is None:
        wings = edge_wings(tri)
    if normals is None:
        normals = vertex_normals(vertices, tri)
    n_img = interpolate(normals.contiguous(), rast, tri, validate=validate)
    if mode in ("normal_world", "normal_camera"):
        view = cameras.view if mode == "normal_camera" else None
        nrm = n_img / n_img.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        if view is not None:
            nrm = torch.einsum("bij,bhwj->bhwi", view[:, :3, :3], nrm)
        color = nrm * 0.5 + 0.5
    elif mode in ("lambertian", "textured"):
        if light_dir is None:
            light_dir = random_light_directions(cameras, rng)
        alb = albedo
        if mode == "textured":
            if tex is None or uv is None:
                raise RenderInputError("mode 'textured' needs tex [Ht, Wt, 3] and uv [Vt, 2]")
            uv_img = interpolate(
                uv.contiguous(), rast, tri if uv_tri is None else uv_tri, validate=validate
            )
            alb = texture(tex, uv_img, mode="wrap")
        color = lambertian(n_img, light_dir, alb, ambient, 1.0 - ambient)
    else:
        raise RenderInputError(f"unknown shading mode {mode!r}")
    # Antialias the premultiplied colour and the coverage together (one pass) so silhouettes
    # carry coverage gradients, then composite over the background.
    cov = coverage(rast)
    both = antialias(torch.cat([color * cov, cov], -1), rast, pos, tri, wings, validate=False)
    color, mask = both[..., :-1], both[..., -1:]
    image = color + (1.0 - mask) * _background(background, color, rng)
    return {"image": image, "mask": mask, "rast": rast, "normals": n_img}


def _background(background, like: torch.Tensor, rng) -> torch.Tensor:
    zero = torch.zeros_like(like[..., :1])
    return composite(zero.expand_as(like), zero, background, rng)
