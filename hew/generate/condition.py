"""The ControlNet's condition for a view: the template's landmarks projected, depth-tested and
drawn, and UV region masks.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from hew import objectives as L
from hew.device import device_constant
from hew.generate.config import NUM_CONDITION_LANDMARKS, GenerateError

__all__ = [
    "project_landmarks",
    "landmark_condition",
    "uv_region_mask",
]


# --------------------------------------------------------------------------------------------
# The condition image and region masks


def project_landmarks(points: torch.Tensor, cameras, height: int, width: int
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates [B, L, 2] (``Cameras.project``'s convention) and the distance along
    each camera's viewing axis [B, L] of world points [L, 3]."""
    pixels = cameras.project(points, height, width)
    view = cameras.view.to(points.dtype)
    cam = torch.einsum("bij,lj->bli", view[:, :3, :3], points) + view[:, None, :3, 3]
    return pixels, -cam[..., 2]


def _linear_depth(rast: torch.Tensor, cameras) -> torch.Tensor:
    """Distance along the viewing axis [B, H, W] of the nearest surface from a raster's
    z/w (OpenGL perspective: d = P[2,3] / (z_ndc + P[2,2])); +inf on the background."""
    a = cameras.projection[:, 2, 2].view(-1, 1, 1)
    b = cameras.projection[:, 2, 3].view(-1, 1, 1)
    depth = b / (rast[..., 2] + a)
    return torch.where(rast[..., 3] > 0, depth, torch.full_like(depth, math.inf))


@torch.no_grad()
def landmark_condition(template, vertices: torch.Tensor, cameras, rast: torch.Tensor,
                       size: int, tolerance: float, landmark_ids=None, landmark_weights=None,
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The ControlNetMediaPipeFace condition of each view.

    template: a HeadTemplate with MediaPipe landmarks; vertices [V, 3] (the current mesh);
    cameras: B views; rast [B, H, W, 4] the mesh rendered at those cameras (for visibility);
    size: the condition's resolution (the guidance's); tolerance: how far behind the rendered
    surface a landmark may lie and still count as visible (world units).
    Returns ``(images [B, size, size, 3], pixels [B, 478, 2] at size, visible [B, 478])``:
    ids the template lacks are not visible.
    """
    from hew.guidance import draw_mediapipe_face, landmark_visibility_from_depth

    if landmark_ids is None:
        landmark_ids, landmark_weights = template.landmarks.vertex_weights(template.faces)
    dev = vertices.device
    ids = torch.as_tensor(landmark_ids, device=dev)
    wts = torch.as_tensor(landmark_weights, dtype=vertices.dtype, device=dev)
    points = L.landmark_points(vertices, ids, wts)
    h, w = rast.shape[1:3]
    px_render, depth = project_landmarks(points, cameras, h, w)
    visible_l = landmark_visibility_from_depth(px_render, depth, _linear_depth(rast, cameras),
                                               tolerance)
    px, _ = project_landmarks(points, cameras, size, size)
    batch = len(cameras)
    # which of the template's landmarks are MediaPipe's condition landmarks, and where they go
    # (index tensors made once per template and device: no copy or mask count per step)
    mp_ids = np.asarray(template.landmarks.ids, dtype=np.int64)
    keep = np.flatnonzero(mp_ids < NUM_CONDITION_LANDMARKS)
    src, rows = device_constant(("condition_rows", mp_ids.tobytes()), dev, lambda: (
        torch.from_numpy(keep).to(dev), torch.from_numpy(mp_ids[keep]).to(dev)))
    full = torch.zeros(batch, NUM_CONDITION_LANDMARKS, 2, device=dev)
    shown = torch.zeros(batch, NUM_CONDITION_LANDMARKS, dtype=torch.bool, device=dev)
    full[:, rows] = px.index_select(1, src).float()
    shown[:, rows] = visible_l.index_select(1, src)
    return draw_mediapipe_face(full, shown, size, size), full, shown


@torch.no_grad()
def uv_region_mask(template, faces: np.ndarray, size: int, device=None) -> torch.Tensor:
    """Texels [size, size, 1] float (1 inside) of the albedo map that a bilinear lookup
    anywhere in the UV triangles of ``faces`` (a bool [F] mask or face indices) reads, and no
    others: the texels whose centre lies within one texel (per axis) of a triangle.

    Texel centres covered by the triangles grown by a fixed number of texels would miss the
    taps of slivers that cover no centre (a seam of unpainted texels at the region's border)
    and, grown by 2, reach the UV centres of ~15 % of the other faces next to a small part."""
    if template.uv is None:
        raise GenerateError(f"template {template.name!r} has no UVs: it cannot be textured")
    faces = np.asarray(faces)
    sel = np.flatnonzero(faces) if faces.dtype == bool else faces.astype(np.int64)
    # texel (i, j) has its centre at uv ((j + .5) / W, 1 - (i + .5) / H) (v up, as
    # hew.render.texture samples): in texel units x = u W, y = (1 - v) H, centre (j + .5, i + .5)
    uv = np.asarray(template.uv, np.float64)[template.uv_faces[sel]]  # [P, 3, 2]
    tri = np.stack([uv[..., 0] * size, (1.0 - uv[..., 1]) * size], -1)
    # a lookup at x reads the columns j with |j + .5 - x| <= 1: candidates from each
    # triangle's bounding box grown by one texel
    lo = np.ceil(tri.min(1) - 1.5).astype(np.int64)
    hi = np.floor(tri.max(1) + 0.5).astype(np.int64)
    n = np.maximum(hi - lo + 1, 0)  # [P, 2] columns, rows
    count = n[:, 0] * n[:, 1]
    owner = np.repeat(np.arange(len(tri)), count)
    k = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    j = lo[owner, 0] + k % n[owner, 0]
    i = lo[owner, 1] + k // n[owner, 0]
    centre = np.stack([j + 0.5, i + 0.5], -1)
    # separating axes of a triangle and the square of half-side 1 around a centre: the two
    # axes hold by the candidates' choice; the three edge normals remain
    t = tri[owner]  # [N, 3, 2]
    touch = np.ones(len(owner), bool)
    for e in range(3):
        d = t[:, (e + 1) % 3] - t[:, e]
        normal = np.stack([-d[:, 1], d[:, 0]], -1)
        proj = np.einsum("nkd,nd->nk", t, normal)
        c = np.einsum("nd,nd->n", centre, normal)
        r = np.abs(normal).sum(-1) * (1.0 + 1e-6)  # a hair wider: the closed square, rounding
        touch &= (c - r <= proj.max(1)) & (c + r >= proj.min(1))
    mask = np.zeros((size, size, 1), np.float32)
    mask[i[touch] % size, j[touch] % size, 0] = 1.0  # taps past an edge wrap, as renders sample
    return torch.from_numpy(mask).to(device)


def part_faces_of(template, parts: list[str]) -> np.ndarray:
    """Faces [F] bool of ``parts`` on ``template``; an unknown part (TemplateError, naming the
    template's parts) or one without faces is refused. The commands call it before the models
    load, so a typo costs no minutes."""
    faces = template.part_mask(parts)
    if not faces.any():
        raise GenerateError(f"parts {parts} have no faces on {template.name!r}")
    return faces
