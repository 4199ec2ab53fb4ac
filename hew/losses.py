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

from collections.abc import Sequence

import numpy as np
import torch

__all__ = [
    "LossInputError",
    "landmark_points",
    "landmark_loss",
    "LandmarkRegularizer",
    "opacity_loss",
    "EvolvingContour",
    "reflect",
    "symmetry_loss",
    "mirror_faces",
    "symmetrize_deformation",
    "penetration_energy",
    "PenetrationTerm",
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


class LossInputError(ValueError):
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
# Landmarks


def landmark_points(
    vertices: torch.Tensor, vertex_ids: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Landmarks as fixed vertex combinations: ``p_l = sum_k weights[l, k] vertices[ids[l, k]]``.

    vertices [V, 3] (or [B, V, 3]); vertex_ids int [L, K]; weights [L, K] (from
    ``hew.templates.Landmarks.vertex_weights``). Returns [L, 3] (or [B, L, 3])."""
    if vertex_ids.shape != weights.shape or vertex_ids.ndim != 2:
        raise LossInputError(f"vertex_ids {tuple(vertex_ids.shape)} and weights "
                             f"{tuple(weights.shape)} must both be [L, K]")
    ids = vertex_ids.long()
    # index_select: its backward is an index_add (see hew.render.vertex_normals)
    gathered = vertices.index_select(-2, ids.reshape(-1)).unflatten(-2, ids.shape)  # [..., L, K, 3]
    return (gathered * weights.to(vertices.dtype)[..., None]).sum(-2)


def landmark_loss(
    vertices: torch.Tensor,
    vertex_ids: torch.Tensor,
    weights: torch.Tensor,
    reference: torch.Tensor,
) -> torch.Tensor:
    """``L_lmk = 1/N sum_i ||k_i - k'_i||²`` between the landmarks of ``vertices`` [V, 3] and
    ``reference`` [N, 3] (the template's landmarks, or a target's)."""
    points = landmark_points(vertices, vertex_ids, weights)
    if reference.shape != points.shape:
        raise LossInputError(f"reference landmarks must be {tuple(points.shape)}, got "
                             f"{tuple(reference.shape)}")
    if points.shape[-2] == 0:
        raise LossInputError("no landmarks to compare")
    return (points - reference.to(points.dtype)).square().sum(-1).mean()


class LandmarkRegularizer:
    """The paper's landmark regularization for a template: ``__call__(vertices)`` is
    ``L_lmk`` against the template's own landmark positions (or ``reference`` [L, 3], e.g. a
    target's landmarks in the template's frame; ``rows`` [L] selects which landmarks take part,
    default all)."""

    def __init__(self, template, reference: np.ndarray | None = None,
                 rows: np.ndarray | None = None, device=None, dtype=torch.float32):
        if template.landmarks is None or len(template.landmarks) == 0:
            raise LossInputError(f"template {template.name!r} has no landmarks to regularize")
        ids, w = template.landmarks.vertex_weights(template.faces)
        ref = template.landmark_positions() if reference is None else np.asarray(reference)
        if rows is not None:
            rows = np.asarray(rows, dtype=np.int64)
            ids, w = ids[rows], w[rows]
            if reference is None:
                ref = ref[rows]
        if ref.shape != (len(ids), 3) or not np.all(np.isfinite(ref)):
            raise LossInputError(f"reference landmarks must be a finite [{len(ids)}, 3] array, "
                                 f"got {ref.shape}")
        self.vertex_ids = torch.as_tensor(ids, device=device)
        self.weights = torch.as_tensor(w, dtype=dtype, device=device)
        self.reference = torch.as_tensor(ref, dtype=dtype, device=device)

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        return landmark_loss(vertices, self.vertex_ids, self.weights, self.reference)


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


class EvolvingContour:
    """The evolving contour regularizer: opacity against a reference mesh that is replaced by
    the current mesh every ``refresh_every`` steps (SEEAvatar's schedule; the paper uses 300).

    ``reference_vertices`` [V, 3] start as the template; ``faces`` int [F, 3]. Call
    ``loss(opacity, cameras, resolution, step, current_vertices)`` once per step with the
    avatar's antialiased opacity [B, H, W, 1] rendered at ``cameras``.
    """

    def __init__(self, reference_vertices: torch.Tensor, faces: torch.Tensor,
                 refresh_every: int = 300):
        if refresh_every <= 0:
            raise LossInputError(f"refresh_every must be positive, got {refresh_every}")
        self.reference = reference_vertices.detach().float().clone()
        self.faces = faces.to(torch.int32)
        self.refresh_every = int(refresh_every)
        self.refreshed_at = 0
        from hew.render import edge_wings

        self.wings = edge_wings(self.faces)

    def maybe_refresh(self, step: int, current_vertices: torch.Tensor) -> bool:
        """Replace the reference by ``current_vertices`` when ``refresh_every`` steps have passed
        since the last refresh; returns whether it did."""
        if step - self.refreshed_at >= self.refresh_every:
            self.reference = current_vertices.detach().float().clone()
            self.refreshed_at = step
            return True
        return False

    def reference_opacity(self, cameras, resolution) -> torch.Tensor:
        """The reference mesh's antialiased opacity [B, H, W, 1] at ``cameras`` (no gradient)."""
        with torch.no_grad():
            # the reference is a copy of a mesh that passed the step's finiteness check
            return render_geometry(self.reference, self.faces, cameras, resolution,
                                   wings=self.wings, validate=False)["mask"]

    def loss(self, opacity: torch.Tensor, cameras, resolution, step: int,
             current_vertices: torch.Tensor) -> torch.Tensor:
        self.maybe_refresh(step, current_vertices)
        return opacity_loss(opacity, self.reference_opacity(cameras, resolution))


# --------------------------------------------------------------------------------------------
# Symmetry


def reflect(points: torch.Tensor, axis: int = 0, center: float = 0.0) -> torch.Tensor:
    """Reflect points [..., 3] across the plane ``x_axis = center``."""
    if axis not in (0, 1, 2):
        raise LossInputError(f"axis must be 0, 1 or 2, got {axis}")
    # from the coordinates themselves: no per-call constant to copy to the device
    coords = list(points.unbind(-1))
    coords[axis] = 2.0 * center - coords[axis]
    return torch.stack(coords, dim=-1)


def symmetry_loss(vertices: torch.Tensor, mirror: torch.Tensor | np.ndarray, axis: int = 0,
                  center: float = 0.0) -> torch.Tensor:
    """Mean squared distance between each vertex and the reflection of its mirror vertex:
    ``1/|M| sum_{v in M} ||x_v - reflect(x_{mirror[v]})||²`` over the vertices with a known
    mirror (``mirror`` int [V], -1 where unknown; the template's mirror map)."""
    m = torch.as_tensor(np.asarray(mirror) if not torch.is_tensor(mirror) else mirror,
                        device=vertices.device).long()
    if vertices.ndim != 2 or vertices.shape[1] != 3 or m.shape != (vertices.shape[0],):
        raise LossInputError(f"vertices must be [V, 3] and mirror [V], got "
                             f"{tuple(vertices.shape)} and {tuple(m.shape)}")
    known = m >= 0
    if not bool(known.any()):
        raise LossInputError("the mirror map has no known pairs")
    x = vertices[known]
    y = reflect(vertices[m[known]], axis, center)
    return (x - y).square().sum(-1).mean()


def mirror_faces(faces: np.ndarray, mirror: np.ndarray) -> np.ndarray:
    """The mirror face of each face [F] int64 under a vertex mirror map [V] (-1 where the
    mirrored corners are not a face of the mesh, or a corner has no mirror)."""
    faces = np.asarray(faces, dtype=np.int64)
    mirror = np.asarray(mirror, dtype=np.int64)
    key = {tuple(sorted(f)): i for i, f in enumerate(faces.tolist())}
    mapped = mirror[faces]
    out = np.full(len(faces), -1, dtype=np.int64)
    for i, f in enumerate(mapped.tolist()):
        if min(f) >= 0:
            out[i] = key.get(tuple(sorted(f)), -1)
    return out


@torch.no_grad()
def symmetrize_deformation(state, face_mirror: np.ndarray | torch.Tensor, axis: int = 0,
                           center: float = 0.0, component_mirror: Sequence[int] | None = None
                           ) -> None:
    """Project a ``hew.deform.DeformationState`` onto its mirror-symmetric part, in place (the
    paper enforces symmetry every iteration).

    With ``M`` the reflection (``diag`` with -1 on ``axis``), a mirrored mesh has Jacobians
    ``M J_{m(f)} M`` and the mirrored face's scales (``M`` commutes with a diagonal ``W``), so
    ``J_f <- (J_f + M J_{m(f)} M) / 2``, ``w_f <- (w_f + w_{m(f)}) / 2``; each component's
    centroid is averaged with the reflection of its mirror component's (``component_mirror``,
    default: every component is its own mirror, e.g. one head). Faces without a mirror
    (``face_mirror`` -1) are left alone. For the displacement baseline pass the vertex mirror
    map as ``face_mirror``: offsets are averaged the same way."""
    # Everything stays on the device with no read-back: the map is moved once per device, the
    # reflection flips signs in place, masks select with where (boolean indexing would wait
    # for the GPU to count the mask).
    target = state.offsets if state.mode == "displacement" else state.j
    fm = _mirror_on(face_mirror, target.device)
    if fm.shape != (target.shape[0],):
        raise LossInputError(f"face_mirror must be [{target.shape[0]}], got {tuple(fm.shape)}")
    ok = fm >= 0
    src = fm.clamp_min(0)
    if state.mode == "displacement":
        d = state.offsets
        mirrored = d[src]
        mirrored[:, axis] = -mirrored[:, axis]
        d.copy_(torch.where(ok[:, None], 0.5 * (d + mirrored), d))
        return
    j = state.j
    mirrored = j[src]  # M J M with M = diag(sign): rows and columns of ``axis`` negated
    mirrored[:, axis, :] = -mirrored[:, axis, :]
    mirrored[:, :, axis] = -mirrored[:, :, axis]
    j.copy_(torch.where(ok[:, None, None], 0.5 * (j + mirrored), j))
    if state.w is not None:
        w = state.w
        keep = ok.view(-1, *([1] * (w.ndim - 1)))  # w is [F, 3] or (mode "s") [F]
        w.copy_(torch.where(keep, 0.5 * (w + w[src]), w))
    c = state.centroids
    mirror_c = c
    if component_mirror is not None:
        mirror_c = c[_mirror_on(np.asarray(list(component_mirror), dtype=np.int64), c.device)]
    c.copy_(0.5 * (c + reflect(mirror_c, axis, center)))


def _mirror_on(mirror, device) -> torch.Tensor:
    """An index map (numpy or torch) as a long tensor on ``device``, moved once per map."""
    if torch.is_tensor(mirror) and mirror.device == torch.device(device):
        return mirror.long()
    from hew.device import device_constant

    host = np.ascontiguousarray(mirror.cpu().numpy() if torch.is_tensor(mirror) else mirror,
                                dtype=np.int64)
    key = ("mirror_map", host.shape, host.tobytes())  # exact: the map's own bytes
    return device_constant(key, device, lambda: torch.from_numpy(host).to(device))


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
    pos = cameras.clip_positions(v)
    rast = render.rasterize(pos, tri, resolution, validate=validate)
    cov = render.coverage(rast)
    mask = render.antialias(cov, rast, pos, tri, wings, validate=False)
    n = render.interpolate(render.vertex_normals(v, tri).contiguous(), rast, tri,
                           validate=validate)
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
    (libigl's ``point_mesh_squared_distance``)."""
    import igl

    d2, face, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64))
    return np.sqrt(np.maximum(d2, 0.0)), np.asarray(face, dtype=np.int64)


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


# --------------------------------------------------------------------------------------------
# Penetration


def penetration_energy(vertices: torch.Tensor, faces: torch.Tensor, pairs: torch.Tensor,
                       side: torch.Tensor, margin: torch.Tensor,
                       scale: torch.Tensor | None = None) -> torch.Tensor:
    """``sum_p (relu(margin_p - side_p d_p) / scale_p)²`` over vertex-face pairs [P, 2]
    (vertex, face): ``d_p`` is the signed distance of the vertex to the plane of the face
    (normal ``(b - a) x (c - a)``) in ``vertices`` [V, 3]; ``side`` [P] (+1 or -1) is the side
    the vertex must stay on, ``margin`` [P] how far from the plane, ``scale`` [P] a length
    (default 1). A pair counts only while the vertex projects inside the face (beside it the
    plane says nothing about crossing)."""
    if pairs.numel() == 0:
        return vertices.sum() * 0.0
    tri = faces.long()[pairs[:, 1]]
    a, b, c = vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]]
    p = vertices[pairs[:, 0]]
    n = torch.linalg.cross(b - a, c - a)
    nn = (n * n).sum(-1)
    d = ((p - a) * n).sum(-1) / nn.clamp_min(1e-30).sqrt()
    # The projection is inside when p sees every edge turn the way the face's normal does.
    with torch.no_grad():
        inside = ((torch.linalg.cross(b - p, c - p) * n).sum(-1) >= 0) & (
            (torch.linalg.cross(c - p, a - p) * n).sum(-1) >= 0) & (
            (torch.linalg.cross(a - p, b - p) * n).sum(-1) >= 0) & (nn > 0)
    depth = torch.relu(margin.to(d.dtype) - side.to(d.dtype) * d) * inside
    if scale is not None:
        depth = depth / scale.to(d.dtype)
    return depth.square().sum()


class PenetrationTerm:
    """Keeps surfaces that lie near each other at rest on the side they started on: the
    closed lips, the mouth cavity and the rolled-in lip surfaces behind them, eyelids and
    sockets. Image terms pull the visible lip seam out to a target whose seam is shallower
    (decimated characters, scans with closed mouths); without this the rolled-in surfaces
    behind it, a fraction of an edge apart and seen by no camera, are pressed through each
    other.

    Lengths are in units of each vertex's mean edge length h_v at rest (the template is finer
    at the lips and eyes than on the scalp). Pairs (vertex, face) within ``radius`` h_v of
    each other on the current surface come from a Warp BVH query
    (``hew.metrics.near_vertex_faces``) every ``refresh`` steps; pairs within ``rings`` rings
    of each other on the template (neighbours that bend, not surfaces that meet) are left
    out, and so are pairs whose vertex lies within ``min_gap`` h_v of the face's plane at rest
    (no side to keep). Each pair keeps the side of the plane it had at rest, with a margin of
    ``margin`` times the rest gap (at most ``margin`` h_v). ``__call__(vertices [V, 3], step)`` is
    :func:`penetration_energy` with ``scale = h_v``."""

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, radius: float = 1.0,
                 rings: int = 2, refresh: int = 5, min_gap: float = 0.05, margin: float = 0.25,
                 device=None):
        import scipy.sparse as sp

        self.rest = np.asarray(rest_vertices, np.float64)
        self.faces_np = np.asarray(faces, np.int64)
        f = self.faces_np
        nv, nf = len(self.rest), len(f)
        edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        length = np.linalg.norm(self.rest[edges[:, 0]] - self.rest[edges[:, 1]], axis=1)
        count = np.bincount(edges.ravel(), minlength=nv)
        total = np.bincount(edges.ravel(), np.repeat(length, 2), minlength=nv)
        self.h = total / np.maximum(count, 1)  # [V] mean incident edge length
        self.radius = radius * self.h
        self.min_gap = min_gap
        self.margin_fraction = margin
        self.refresh = int(refresh)
        vf = sp.csr_matrix((np.ones(3 * nf), (f.ravel(), np.repeat(np.arange(nf), 3))),
                           shape=(nv, nf))
        vv = ((vf @ vf.T) > 0).astype(np.float64).tocsr()  # vertex and its 1-ring
        reach = sp.identity(nv, format="csr")
        for _ in range(max(int(rings) - 1, 0)):
            reach = ((reach @ vv) > 0).astype(np.float64).tocsr()
        self.excluded = ((reach @ vf) > 0).tocsr()  # faces within `rings` rings of a vertex
        self.faces = torch.as_tensor(f, device=device)
        self.device = device
        self.find_pairs(self.rest)

    def find_pairs(self, vertices: np.ndarray) -> None:
        """Re-select the pairs on ``vertices`` [V, 3] (the current surface)."""
        from hew.metrics import near_vertex_faces

        pairs = near_vertex_faces(vertices, self.faces_np, self.radius)
        if len(pairs):
            far = ~np.asarray(self.excluded[pairs[:, 0], pairs[:, 1]]).ravel().astype(bool)
            pairs = pairs[far]
        tri = self.rest[self.faces_np[pairs[:, 1]]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        d0 = ((self.rest[pairs[:, 0]] - tri[:, 0]) * n).sum(1)
        h = self.h[pairs[:, 0]]
        keep = np.abs(d0) > self.min_gap * h
        pairs, d0, h = pairs[keep], d0[keep], h[keep]
        dev = self.device
        self.pairs = torch.as_tensor(pairs, dtype=torch.long, device=dev)
        self.side = torch.as_tensor(np.sign(d0), dtype=torch.float32, device=dev)
        self.margin = torch.as_tensor(self.margin_fraction * np.minimum(np.abs(d0), h),
                                      dtype=torch.float32,
                                      device=dev)
        self.scale = torch.as_tensor(h, dtype=torch.float32, device=dev)

    def __call__(self, vertices: torch.Tensor, step: int) -> torch.Tensor:
        if step % self.refresh == 0:
            self.find_pairs(vertices.detach().double().cpu().numpy())
        return penetration_energy(vertices, self.faces, self.pairs, self.side, self.margin,
                                  self.scale)
