"""Shading on top of the raster ops: vertex normals, normal images, lights, Lambertian shading,
compositing over a background, and :func:`shade` (a mesh and cameras to shaded images).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hew.device import to_device
from hew.render.ops import (
    RenderInputError,
    antialias,
    coverage,
    edge_wings,
    interpolate,
    rasterize,
    texture,
)

__all__ = [
    "vertex_normals",
    "normal_image",
    "lambertian",
    "random_light_directions",
    "composite",
    "raster_normals",
    "shade",
]


# --------------------------------------------------------------------------------------------
# Shading helpers (torch)


def vertex_normals(vertices: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Area-weighted unit vertex normals, differentiable. vertices [V, 3] or [B, V, 3]; tri int
    [T, 3] (counter-clockwise front faces). Returns the shape of ``vertices``."""
    batched = vertices.ndim == 3
    v = vertices if batched else vertices[None]
    t = tri.long()
    # index_select, not v[:, t[:, k]]: its backward is an index_add (atomics on CUDA), where
    # advanced indexing's sorts the indices (slower; docs/benchmarks.md).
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


def raster_normals(
    vertices: torch.Tensor,
    tri: torch.Tensor,
    cameras,
    resolution: int | Sequence[int],
    normals: torch.Tensor | None = None,
    validate: bool = True,
) -> dict[str, torch.Tensor]:
    """The geometry pass every shading shares (:func:`shade`, the fit's reference renders,
    the landmark detector's grey renders): clip positions "pos" [B, V, 4], "rast" [B, H, W, 4],
    hard "coverage" [B, H, W, 1] and "normals" [B, H, W, 3], the interpolated world vertex
    normals (``normals`` [V, 3] or [B, V, 3], default :func:`vertex_normals`; not
    renormalised: callers that need unit normals divide). Differentiable in ``vertices``
    (world [V, 3] or [B, V, 3]); ``tri`` int32 [T, 3]."""
    pos = cameras.clip_positions(vertices)
    rast = rasterize(pos, tri, resolution, validate=validate)
    if normals is None:
        normals = vertex_normals(vertices, tri)
    n_img = interpolate(normals.contiguous(), rast, tri, validate=validate)
    return {"pos": pos, "rast": rast, "coverage": coverage(rast), "normals": n_img}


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

    vertices: world [V, 3] or [B, V, 3]; tri: int32 [T, 3]; cameras: ``hew.render.cameras.Cameras``
    (B views). mode: "normal_world", "normal_camera", "lambertian" (uniform ``albedo``, the
    geometry stage) or "textured" (``tex`` [Ht, Wt, 3] sampled at ``uv`` [Vt, 2] through
    ``uv_tri`` [T, 3], default ``tri``, times Lambertian light). ``light_dir`` [B, 3] defaults
    to :func:`random_light_directions`. Returns "image" [B, H, W, 3], "mask" [B, H, W, 1]
    (antialiased opacity), "rast" and "normals" (interpolated world normals [B, H, W, 3]).
    """
    g = raster_normals(vertices, tri, cameras, resolution, normals=normals, validate=validate)
    pos, rast, n_img = g["pos"], g["rast"], g["normals"]
    if wings is None:
        wings = edge_wings(tri)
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
    cov = g["coverage"]
    both = antialias(torch.cat([color * cov, cov], -1), rast, pos, tri, wings, validate=False)
    color, mask = both[..., :-1], both[..., -1:]
    image = color + (1.0 - mask) * _background(background, color, rng)
    return {"image": image, "mask": mask, "rast": rast, "normals": n_img}


def _background(background, like: torch.Tensor, rng) -> torch.Tensor:
    zero = torch.zeros_like(like[..., :1])
    return composite(zero.expand_as(like), zero, background, rng)
