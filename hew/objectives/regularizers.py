"""Regularizers on the deformed mesh: landmark and contour terms, symmetry, penetration."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hew.objectives.reference import LossInputError, opacity_loss, render_geometry

__all__ = [
    "landmark_points",
    "landmark_loss",
    "LandmarkRegularizer",
    "EvolvingContour",
    "reflect",
    "symmetry_loss",
    "mirror_faces",
    "symmetrize_deformation",
    "penetration_energy",
    "PenetrationTerm",
]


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
    landmark_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """``L_lmk = 1/N sum_i ||k_i - k'_i||²`` between the landmarks of ``vertices`` [V, 3] and
    ``reference`` [N, 3] (the template's landmarks, or a target's); with ``landmark_weights``
    [N] (positive) the weighted mean ``sum_i c_i ||k_i - k'_i||² / sum_i c_i``."""
    points = landmark_points(vertices, vertex_ids, weights)
    if reference.shape != points.shape:
        raise LossInputError(f"reference landmarks must be {tuple(points.shape)}, got "
                             f"{tuple(reference.shape)}")
    if points.shape[-2] == 0:
        raise LossInputError("no landmarks to compare")
    d2 = (points - reference.to(points.dtype)).square().sum(-1)
    if landmark_weights is None:
        return d2.mean()
    if landmark_weights.shape != points.shape[-2:-1]:
        raise LossInputError(f"landmark_weights must be [{points.shape[-2]}], got "
                             f"{tuple(landmark_weights.shape)}")
    c = landmark_weights.to(points.dtype)
    return (d2 * c).sum(-1) / c.sum()


class LandmarkRegularizer:
    """The paper's landmark regularization for a template: ``__call__(vertices)`` is
    ``L_lmk`` against the template's own landmark positions (or ``reference`` [L, 3], e.g. a
    target's landmarks in the template's frame; ``rows`` [L] selects which landmarks take part,
    default all; ``landmark_weights`` [L] positive weights of the landmarks in the mean, e.g.
    a detection's confidence in each, default equal)."""

    def __init__(self, template, reference: np.ndarray | None = None,
                 rows: np.ndarray | None = None, device=None, dtype=torch.float32,
                 landmark_weights: np.ndarray | None = None):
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
        self.landmark_weights = None
        if landmark_weights is not None:
            c = np.asarray(landmark_weights, np.float64)
            if c.shape != (len(ids),) or not np.all(np.isfinite(c)) or not np.all(c > 0):
                raise LossInputError(f"landmark_weights must be {len(ids)} finite positive "
                                     f"numbers (one per landmark), got shape {c.shape}")
            self.landmark_weights = torch.as_tensor(c, dtype=dtype, device=device)

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        return landmark_loss(vertices, self.vertex_ids, self.weights, self.reference,
                             self.landmark_weights)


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
        from hew.render.ops import edge_wings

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
    """Project a deformation onto its mirror-symmetric part, in place (the paper enforces
    symmetry every iteration). ``state`` has ``mode`` and torch tensors ``j``, ``w``,
    ``centroids``, ``offsets`` (None where the mode has none): ``hew.iteration.TorchStateView``
    of a ``DeformState``.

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
    (``hew.mesh.quality.near_vertex_faces``) every ``refresh`` steps; pairs within ``rings`` rings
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
        from hew.mesh.quality import near_vertex_faces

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
