"""Losses and regularizers shared by reference-guided fitting (``hew.fit``) and text-guided
generation: the paper's landmark and evolving-contour regularizers, symmetry through a mirror
map, multi-view reference losses (silhouette, normals, depth) and chamfer distances.

Conventions: torch tensors; images are ``[B, H, W, C]`` (``hew.render``), opacities and masks
``[B, H, W, 1]`` in [0, 1]; vertices ``[V, 3]``. Every loss returns a 0-d tensor and is
differentiable with respect to its first argument(s); references are treated as constants.

The paper's regularizers (HeadEvolver, section 3.2):

- ``L_lmk = 1/N sum_i ||k_i - k'_i||²``: template landmarks ``k_i`` against the deformed ones
  ``k'_i`` (:func:`landmark_loss`, :class:`LandmarkRegularizer`);
- ``L_op = 1/(hw) sum_{h,w} (O - O')²``: the avatar's opacity against a reference opacity
  rendered from a reference mesh that is replaced by the current mesh every 300 steps
  (:func:`opacity_loss`, :class:`EvolvingContour`);
- symmetry every iteration: :func:`symmetry_loss` (soft, any parameterisation) or
  :func:`symmetrize_deformation` (a projection of J, W and the centroids onto their mirror
  symmetric part, through a face mirror map from :func:`mirror_faces`).
"""

from __future__ import annotations

import numpy as np
import torch

from hew.errors import HewError

__all__ = [
    "LossInputError",
    "opacity_loss",
    "silhouette_loss",
    "normal_loss",
    "depth_loss",
    "render_geometry",
    "multiview_loss",
    "sample_surface",
    "surface_points",
    "nearest_squared_distances",
    "chamfer_loss",
    "chamfer_distance",
    "point_to_surface_distances",
]


class LossInputError(HewError, ValueError):
    """A loss got inputs it cannot use: wrong shape, mismatched batch, empty or non-finite."""


def _check_image(name: str, x: torch.Tensor, channels: int | None = None) -> None:
    if not torch.is_tensor(x) or x.ndim != 4:
        raise LossInputError(f"{name} must be a [B, H, W, C] tensor, got "
                             f"{tuple(getattr(x, 'shape', ()))}")
    if channels is not None and x.shape[-1] != channels:
        raise LossInputError(f"{name} must have {channels} channel(s), got shape {tuple(x.shape)}")
    if x.numel() == 0:
        raise LossInputError(f"{name} is empty: shape {tuple(x.shape)}")


def _same_shape(a_name: str, a: torch.Tensor, b_name: str, b: torch.Tensor) -> None:
    if a.shape != b.shape:
        raise LossInputError(f"{a_name} {tuple(a.shape)} and {b_name} {tuple(b.shape)} must have "
                             "the same shape (render the reference at the same cameras and size)")


def _masked_mean(values: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """sum(w v) / sum(w), 0 when the weight is empty (no overlap: nothing to compare)."""
    total = weight.sum()
    return (values * weight).sum() / total.clamp_min(1e-12)


# --------------------------------------------------------------------------------------------
# Opacity / contour


def opacity_loss(opacity: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """``L_op = 1/(B h w) sum (O - O')²`` for opacities [B, H, W, 1] (the reference is a
    constant)."""
    _check_image("opacity", opacity, 1)
    _same_shape("opacity", opacity, "reference", reference)
    return (opacity - reference.detach().to(opacity.dtype)).square().mean()


silhouette_loss = opacity_loss
"""The silhouette loss of fitting: the same per-pixel squared difference, against a target
mask [B, H, W, 1]."""


# --------------------------------------------------------------------------------------------
# Multi-view reference losses


def normal_loss(normals: torch.Tensor, target_normals: torch.Tensor,
                weight: torch.Tensor) -> torch.Tensor:
    """Mean ``1 - cos`` between normal images [B, H, W, 3] (renormalised here) over the pixels
    weighted by ``weight`` [B, H, W, 1] (e.g. both masks); 0 where nothing overlaps."""
    _check_image("normals", normals, 3)
    _same_shape("normals", normals, "target_normals", target_normals)
    n = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    t = target_normals.detach().to(n.dtype)
    t = t / t.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos = (n * t).sum(-1, keepdim=True)
    return _masked_mean(1.0 - cos, weight.detach().to(n.dtype))


def depth_loss(depth: torch.Tensor, target_depth: torch.Tensor,
               weight: torch.Tensor) -> torch.Tensor:
    """Mean squared depth difference [B, H, W, 1] over the pixels weighted by ``weight``."""
    _check_image("depth", depth, 1)
    _same_shape("depth", depth, "target_depth", target_depth)
    diff = (depth - target_depth.detach().to(depth.dtype)).square()
    return _masked_mean(diff, weight.detach().to(depth.dtype))


def render_geometry(vertices: torch.Tensor, faces: torch.Tensor, cameras, resolution,
                    wings: torch.Tensor | None = None, depth: bool = False,
                    validate: bool = True) -> dict:
    """Render what the reference losses compare: "mask" [B, H, W, 1] (antialiased opacity with
    silhouette gradients), "coverage" [B, H, W, 1] (hard), "normals" [B, H, W, 3] (unit world
    normals, zero on background) and with ``depth`` "depth" [B, H, W, 1] (distance along each
    camera's viewing axis, zero on background). Differentiable with respect to ``vertices``
    [V, 3]; ``faces`` int32 [F, 3]. ``validate=False`` skips the rasterizer's data checks
    (finite positions, index range), each a read-back from the GPU: for hot loops over
    inputs already checked."""
    from hew import render

    v = vertices.float()
    tri = faces.to(torch.int32)
    if wings is None:
        wings = render.edge_wings(tri)
    g = render.raster_normals(v, tri, cameras, resolution, validate=validate)
    pos, rast, cov = g["pos"], g["rast"], g["coverage"]
    mask = render.antialias(cov, rast, pos, tri, wings, validate=False)
    n = g["normals"]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12) * cov
    out = {"mask": mask, "coverage": cov, "normals": n, "rast": rast}
    if depth:
        view = cameras.view.to(v.dtype)
        z = -(torch.einsum("bij,vj->bvi", view[:, :3, :3], v) + view[:, None, :3, 3])[..., 2:3]
        out["depth"] = render.interpolate(z.contiguous(), rast, tri, validate=validate)
    return out


def multiview_loss(rendered: dict, reference: dict, weights: dict) -> dict[str, torch.Tensor]:
    """The fitting terms between a render (:func:`render_geometry`) and reference views with the
    same cameras: "silhouette" (:func:`silhouette_loss` on the masks), "normal"
    (:func:`normal_loss` where both are covered), "depth" (:func:`depth_loss` where both are
    covered and the reference depth is positive: 0 marks no data). ``reference`` holds "mask"
    and optionally "normals" and "depth"; ``weights`` maps term names to multipliers (terms
    with weight 0 or no reference data are skipped). Returns the weighted terms and their sum
    under "total"."""
    terms: dict[str, torch.Tensor] = {}
    both = rendered["coverage"] * (reference["mask"] > 0.5).to(rendered["coverage"].dtype)
    if weights.get("silhouette", 0.0):
        terms["silhouette"] = weights["silhouette"] * silhouette_loss(rendered["mask"],
                                                                      reference["mask"])
    if weights.get("normal", 0.0) and reference.get("normals") is not None:
        terms["normal"] = weights["normal"] * normal_loss(rendered["normals"],
                                                          reference["normals"], both)
    if weights.get("depth", 0.0) and reference.get("depth") is not None:
        if "depth" not in rendered:
            raise LossInputError("a depth term needs render_geometry(..., depth=True)")
        # depth 0 is "no data" (a depth map's holes), not a surface at the camera
        has_depth = (reference["depth"] > 0).to(both.dtype)
        terms["depth"] = weights["depth"] * depth_loss(rendered["depth"], reference["depth"],
                                                       both * has_depth)
    if not terms:
        raise LossInputError("no multi-view term is active: give a positive weight to "
                             "'silhouette', 'normal' or 'depth' with matching reference data")
    terms["total"] = sum(terms.values())
    return terms


# --------------------------------------------------------------------------------------------
# Surface samples and chamfer distances


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int,
                   rng: np.random.Generator | int | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform over the surface area: ``(face_ids [N] int64,
    barycentric [N, 3])``; evaluate them on any vertex positions with :func:`surface_points`
    (differentiable there)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if count <= 0:
        raise LossInputError(f"count must be positive, got {count}")
    if len(f) == 0:
        raise LossInputError("cannot sample an empty mesh")
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    total = area.sum()
    if not np.isfinite(total) or total <= 0:
        raise LossInputError("the mesh has no area to sample (all faces degenerate)")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    ids = gen.choice(len(f), size=count, p=area / total)
    r1, r2 = gen.random(count), gen.random(count)
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return ids, bary


def surface_points(vertices, faces, face_ids, barycentric):
    """Points ``sum_k b[n, k] vertices[faces[face_ids[n], k]]`` [N, 3] (torch or numpy, the type
    of ``vertices``)."""
    if torch.is_tensor(vertices):
        f = torch.as_tensor(np.asarray(faces), device=vertices.device).long()
        fid = torch.as_tensor(np.asarray(face_ids), device=vertices.device).long()
        b = torch.as_tensor(np.asarray(barycentric), dtype=vertices.dtype, device=vertices.device)
        return (vertices[f[fid]] * b[..., None]).sum(1)
    v = np.asarray(vertices)
    return np.einsum("nk,nkd->nd", barycentric, v[np.asarray(faces)[face_ids]])


def nearest_squared_distances(points: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Squared distance [N] from each of ``points`` [N, 3] to its nearest ``reference`` [M, 3]
    point. The nearest neighbours are found on the host (a k-d tree) and the distances are
    computed in torch, so gradients reach both point sets (the neighbour choice is piecewise
    constant)."""
    from scipy.spatial import cKDTree

    if points.ndim != 2 or reference.ndim != 2 or points.shape[1] != 3 or reference.shape[1] != 3:
        raise LossInputError(f"points and reference must be [N, 3] and [M, 3], got "
                             f"{tuple(points.shape)} and {tuple(reference.shape)}")
    if len(points) == 0 or len(reference) == 0:
        raise LossInputError("chamfer needs two non-empty point sets")
    tree = cKDTree(reference.detach().cpu().double().numpy())
    _, idx = tree.query(points.detach().cpu().double().numpy())
    nearest = reference[torch.as_tensor(idx, device=reference.device)]
    return (points - nearest.to(points.dtype)).square().sum(-1)


def chamfer_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric squared chamfer ``mean_a min_b ||a - b||² + mean_b min_a ||a - b||²``."""
    return nearest_squared_distances(a, b).mean() + nearest_squared_distances(b, a).mean()


def point_to_surface_distances(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Exact distance [N] from each point [N, 3] to the triangle mesh and the closest face [N]
    (``hew.mesh.query.closest_points``)."""
    from hew.mesh.query import closest_points

    distance, face, _ = closest_points(points, vertices, faces)
    return distance, face


def chamfer_distance(vertices_a: np.ndarray, faces_a: np.ndarray, vertices_b: np.ndarray,
                     faces_b: np.ndarray, samples: int = 20000,
                     rng: np.random.Generator | int | None = 0) -> dict[str, float]:
    """Symmetric chamfer distance between two triangle meshes (numpy, for metrics): ``samples``
    area-uniform points on each surface, their exact distances to the other surface,
    ``chamfer = (mean d(A->B) + mean d(B->A)) / 2``. Also returns both directions
    (``a_to_b``, ``b_to_a``), the 95th percentile and the maximum of either direction, and the
    normal consistency: the mean absolute cosine between each sample's face normal and the
    normal of the closest face on the other mesh, averaged over both directions (1 = agree)."""
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    va, fa = np.asarray(vertices_a, np.float64), np.asarray(faces_a, np.int64)
    vb, fb = np.asarray(vertices_b, np.float64), np.asarray(faces_b, np.int64)

    def normals(v, f):
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    na, nb = normals(va, fa), normals(vb, fb)
    out = {}
    cos = []
    for name, (v1, f1, n1, v2, f2, n2) in {
        "a_to_b": (va, fa, na, vb, fb, nb), "b_to_a": (vb, fb, nb, va, fa, na)}.items():
        fid, bary = sample_surface(v1, f1, samples, gen)
        d, closest = point_to_surface_distances(surface_points(v1, f1, fid, bary), v2, f2)
        out[name] = float(d.mean())
        out[name + "_p95"] = float(np.percentile(d, 95))
        out[name + "_max"] = float(d.max())
        cos.append(float(np.abs((n1[fid] * n2[closest]).sum(1)).mean()))
    out["chamfer"] = 0.5 * (out["a_to_b"] + out["b_to_a"])
    out["normal_consistency"] = 0.5 * (cos[0] + cos[1])
    return out
