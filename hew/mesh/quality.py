"""Measurements of a result mesh: self-intersection, triangle quality against a template of the
same topology, landmark drift, and the CLIP score of rendered views against a prompt.

Shapes: ``vertices [V,3]`` real (numpy or torch; computed in float64), ``faces [F,3]`` integer,
``images [B,H,W,3]`` float in [0, 1]. Functions return numpy arrays or Python floats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hew.errors import HewError

__all__ = [
    "MetricsInputError",
    "SelfIntersections",
    "self_intersections",
    "self_intersecting_faces",
    "self_intersection_ratio",
    "near_vertex_faces",
    "face_areas",
    "aspect_ratios",
    "normal_cosines",
    "flipped_faces",
    "triangle_quality",
]


class MetricsInputError(HewError, ValueError):
    """Input a metric cannot measure (wrong shape, indices out of range, NaN, ...)."""


# --------------------------------------------------------------------------------------------
# Input checking


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor on any device
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _mesh_arrays(
    vertices: Any, faces: Any, what: str = "vertices"
) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V,3] float64 contiguous, faces [F,3] int32 contiguous)``, or a
    MetricsInputError that says what is wrong."""
    v = _numpy(vertices)
    f = _numpy(faces)
    if (
        v.ndim != 2
        or v.shape[1] != 3
        or not np.issubdtype(v.dtype, np.number)
        or np.iscomplexobj(v)
    ):
        raise MetricsInputError(f"{what} must be a real [V,3] array, got shape {v.shape} {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MetricsInputError(
            f"faces must be a [F,3] array of vertex indices, got shape {f.shape}; "
            "triangulate quads first"
        )
    if not np.issubdtype(f.dtype, np.integer):
        raise MetricsInputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    if len(f) == 0:
        raise MetricsInputError("the mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        bad = np.flatnonzero(np.any((f < 0) | (f >= len(v)), axis=1))
        raise MetricsInputError(
            f"{len(bad)} faces index vertices outside 0..{len(v) - 1} (first: face {bad[0]} = "
            f"{f[bad[0]].tolist()}); faces index vertices from 0"
        )
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        raise MetricsInputError(
            f"{len(bad)} {what} have NaN or infinite coordinates (first: {bad[0]})"
        )
    if len(v) >= 2**31:
        raise MetricsInputError("meshes of 2^31 or more vertices are not supported")
    return (
        np.ascontiguousarray(v, dtype=np.float64),
        np.ascontiguousarray(f, dtype=np.int32),
    )


def _same_topology(vertices: np.ndarray, template_vertices: Any) -> np.ndarray:
    t = _numpy(template_vertices)
    if t.shape != vertices.shape:
        raise MetricsInputError(
            f"template vertices have shape {t.shape} but the mesh has {vertices.shape}: "
            "comparing with a template needs the same vertices and faces (same topology)"
        )
    if not np.all(np.isfinite(t)):
        raise MetricsInputError("template vertices have NaN or infinite coordinates")
    return np.ascontiguousarray(t, dtype=np.float64)


def _warp_mesh(vertices: np.ndarray, faces: np.ndarray, device):
    import warp as wp

    from hew.device import resolve_device

    dev = resolve_device(device)
    points = wp.array(vertices, dtype=wp.vec3d, device=dev)
    tris = wp.array(faces, dtype=wp.vec3i, device=dev)
    return wp, dev, points, tris


# --------------------------------------------------------------------------------------------
# Self-intersection


@dataclass(frozen=True)
class SelfIntersections:
    """Faces of ``F`` that intersect another face other than where they are joined."""

    face_mask: np.ndarray  # [F] bool: face in at least one intersecting pair
    num_pairs: int  # intersecting face pairs (libigl's IF rows)
    num_degenerate: int  # collinear faces, left out of every pair (still counted in F)

    @property
    def ratio(self) -> float:
        return float(self.face_mask.mean())


def self_intersections(vertices: Any, faces: Any, device=None) -> SelfIntersections:
    """Find the faces [F,3] of ``vertices [V,3]`` that take part in a self-intersection.

    Pairs of faces joined at an edge or a corner only count where they meet elsewhere (see
    ``hew_kernels.quality``); the result equals libigl's
    ``igl.copyleft.cgal.remesh_self_intersections(V, F, detect_only=True)``: faces =
    ``unique(IF)``, pairs = ``len(IF)``. Candidate pairs come from a Warp BVH over face boxes;
    the few that float64 predicates cannot decide are settled exactly here.
    """
    from hew_kernels import quality

    v, f = _mesh_arrays(vertices, faces)
    wp, dev, points, tris = _warp_mesh(v, f, device)
    nf = len(f)
    used = v[np.unique(f)]
    # float32 boxes must contain the float64 triangles: grow them by well over float32 rounding.
    pad = float(np.abs(used).max()) * 1e-6 + 1e-30
    lowers = wp.empty(nf, dtype=wp.vec3, device=dev)
    uppers = wp.empty(nf, dtype=wp.vec3, device=dev)
    degenerate = wp.zeros(nf, dtype=wp.int32, device=dev)
    face_hit = wp.zeros(nf, dtype=wp.int32, device=dev)
    pair_count = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(
        quality.face_bounds, nf, inputs=[points, tris, pad], outputs=[lowers, uppers], device=dev
    )
    wp.launch(
        quality.degenerate_face_mask,
        nf,
        inputs=[points, tris],
        outputs=[degenerate],
        device=dev,
    )
    is_degenerate = degenerate.numpy()
    unsure = np.flatnonzero(is_degenerate == 2)
    if len(unsure):
        for i in unsure.tolist():
            is_degenerate[i] = int(_exact_collinear(*(_exact_point(v[j]) for j in f[i])))
        degenerate = wp.array(is_degenerate, dtype=wp.int32, device=dev)
    bvh = wp.Bvh(lowers, uppers)
    capacity = max(1024, nf // 8)
    while True:
        uncertain_pairs = wp.empty(capacity, dtype=wp.vec2i, device=dev)
        uncertain_count = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(
            quality.mark_self_intersections,
            nf,
            inputs=[bvh.id, points, tris, lowers, uppers, degenerate],
            outputs=[face_hit, pair_count, uncertain_pairs, uncertain_count],
            device=dev,
        )
        n_unsure = int(uncertain_count.numpy()[0])
        if n_unsure <= capacity:
            break
        capacity = n_unsure  # rare: re-run with room for every undecided pair
        face_hit.zero_()
        pair_count.zero_()
    mask = face_hit.numpy().astype(bool)
    num_pairs = int(pair_count.numpy()[0])
    if n_unsure:
        cache: dict[int, tuple] = {}
        for a, b in uncertain_pairs.numpy()[:n_unsure].tolist():
            if _exact_pair_intersects(v, f, a, b, cache):
                mask[a] = mask[b] = True
                num_pairs += 1
    return SelfIntersections(
        face_mask=mask, num_pairs=num_pairs, num_degenerate=int(is_degenerate.sum())
    )


# Exact fallback: the kernels' predicates (hew_kernels.quality) in rational arithmetic, for the
# pairs whose float64 signs were not certain. Same case analysis, so the same answer as CGAL.


def _exact_point(p: np.ndarray) -> tuple:
    from fractions import Fraction

    return tuple(Fraction(float(x)) for x in p)


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def _exact_orient3d(a, b, c, d) -> int:
    ad = [a[i] - d[i] for i in range(3)]
    bd = [b[i] - d[i] for i in range(3)]
    cd = [c[i] - d[i] for i in range(3)]
    return _sign(
        ad[2] * (bd[0] * cd[1] - cd[0] * bd[1])
        + bd[2] * (cd[0] * ad[1] - ad[0] * cd[1])
        + cd[2] * (ad[0] * bd[1] - bd[0] * ad[1])
    )


def _exact_orient2d(a, b, c) -> int:
    return _sign((a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0]))


def _project(p, axis: int) -> tuple:
    return (p[1], p[2]) if axis == 0 else (p[2], p[0]) if axis == 1 else (p[0], p[1])


def _exact_collinear(p0, p1, p2) -> bool:
    return all(
        _exact_orient2d(_project(p0, k), _project(p1, k), _project(p2, k)) == 0 for k in range(3)
    )


def _dominant_axis(a, b, c) -> int:
    # Any axis with a non-zero normal component projects the plane faithfully; take the largest.
    u = [b[i] - a[i] for i in range(3)]
    w = [c[i] - a[i] for i in range(3)]
    n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]]
    return max(range(3), key=lambda i: abs(n[i]))


def _in_triangle_2d(p, a, b, c) -> bool:
    s = (_exact_orient2d(a, b, p), _exact_orient2d(b, c, p), _exact_orient2d(c, a, p))
    return not (min(s) < 0 < max(s))


def _within_box_2d(p, a, b) -> bool:
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def _segments_meet_2d(p1, p2, p3, p4) -> bool:
    d1, d2 = _exact_orient2d(p3, p4, p1), _exact_orient2d(p3, p4, p2)
    d3, d4 = _exact_orient2d(p1, p2, p3), _exact_orient2d(p1, p2, p4)
    if d1 * d2 < 0 and d3 * d4 < 0:
        return True
    return (
        (d1 == 0 and _within_box_2d(p1, p3, p4))
        or (d2 == 0 and _within_box_2d(p2, p3, p4))
        or (d3 == 0 and _within_box_2d(p3, p1, p2))
        or (d4 == 0 and _within_box_2d(p4, p1, p2))
    )


def _segment_meets_triangle(p, q, a, b, c) -> bool:
    sp, sq = _exact_orient3d(a, b, c, p), _exact_orient3d(a, b, c, q)
    if sp * sq > 0:
        return False
    if sp == 0 and sq == 0:
        k = _dominant_axis(a, b, c)
        p2, q2, a2, b2, c2 = (_project(x, k) for x in (p, q, a, b, c))
        if _in_triangle_2d(p2, a2, b2, c2) or _in_triangle_2d(q2, a2, b2, c2):
            return True
        return any(_segments_meet_2d(p2, q2, x, y) for x, y in ((a2, b2), (b2, c2), (c2, a2)))
    s = (_exact_orient3d(p, q, a, b), _exact_orient3d(p, q, b, c), _exact_orient3d(p, q, c, a))
    return not (min(s) < 0 < max(s))


def _cgal_plane(p, q, r) -> tuple:
    """CGAL's ``plane_from_pointsC3`` in float64, operation for operation (libigl's detect-only
    path builds ``Triangle_3::supporting_plane()`` this way, with inexact constructions)."""
    p, q, r = (tuple(float(x) for x in t) for t in (p, q, r))
    rpx, rpy, rpz = p[0] - r[0], p[1] - r[1], p[2] - r[2]
    rqx, rqy, rqz = q[0] - r[0], q[1] - r[1], q[2] - r[2]
    pa = rpy * rqz - rqy * rpz
    pb = rpz * rqx - rqz * rpx
    pc = rpx * rqy - rqx * rpy
    pd = -pa * r[0] - pb * r[1] - pc * r[2]
    return pa, pb, pc, pd


def _coplanar_orientation(p, q, r) -> int:
    """CGAL's ``coplanar_orientation(p, q, r)``: orientation in the xy, else yz, else xz plane."""
    for i, j in ((0, 1), (1, 2), (0, 2)):
        o = _sign((q[i] - p[i]) * (r[j] - p[j]) - (r[i] - p[i]) * (q[j] - p[j]))
        if o != 0:
            return o
    return 0


def _point_in_triangle_3d(p, a, b, c) -> bool:
    if _exact_orient3d(a, b, c, p) != 0:
        return False
    k = _dominant_axis(a, b, c)
    return _in_triangle_2d(*(_project(x, k) for x in (p, a, b, c)))


def _exact_collinear_3d(p, q, r) -> bool:
    u = [q[i] - p[i] for i in range(3)]
    w = [r[i] - p[i] for i in range(3)]
    return u[1] * w[2] == u[2] * w[1] and u[2] * w[0] == u[0] * w[2] and u[0] * w[1] == u[1] * w[0]


def _ordered_along_line(p, q, r) -> bool:
    """CGAL's ``collinear_are_ordered_along_line``: q between p and r (collinear points)."""
    for i in range(3):
        if p[i] != r[i]:
            return p[i] <= q[i] <= r[i] or r[i] <= q[i] <= p[i]
    return q == p


def _cgal_segments_meet_3d(s0, s1, t0, t1) -> bool:
    """CGAL's ``do_intersect(Segment_3, Segment_3)`` with the Epick kernel: the supporting lines
    are built in float64 (a point and the rounded vector to the other end), and the test for
    coplanar lines adds those rounded vectors up in float64 before an exact predicate."""
    from fractions import Fraction

    def rounded_vector(a, b):
        return tuple(float(b[i]) - float(a[i]) for i in range(3))

    v1, v2 = rounded_vector(s0, s1), rounded_vector(t0, t1)
    f1 = tuple(Fraction(x) for x in v1)
    f2 = tuple(Fraction(x) for x in v2)
    on_line = _exact_collinear_3d(s0, tuple(s0[i] + f1[i] for i in range(3)), t0)
    if not on_line:
        parallel = _exact_collinear_3d((0, 0, 0), f1, f2)
        if parallel:
            return False
        p2 = tuple(float(s0[i]) + v1[i] for i in range(3))
        p4 = tuple(p2[i] + v2[i] for i in range(3))
        if _exact_orient3d(s0, _exact_point(p2), t0, _exact_point(p4)) != 0:
            return False
    or1 = _coplanar_orientation(s0, s1, t0)
    or2 = _coplanar_orientation(s0, s1, t1)
    if or1 == 0 and or2 == 0:
        return (
            _ordered_along_line(s0, t0, s1)
            or _ordered_along_line(s0, t1, s1)
            or _ordered_along_line(t0, s0, t1)
        )
    if or1 != or2:
        or1 = _coplanar_orientation(t0, t1, s0)
        return or1 == 0 or or1 != _coplanar_orientation(t0, t1, s1)
    return False


def _exact_edge_pair(a_float, b_float, A, B, shared) -> bool:
    """libigl's ``double_shared_vertex`` with its Epick kernel: exact predicates, but the
    coplanarity test is against a plane constructed in float64."""
    from fractions import Fraction

    (sa0, sb0), (sa1, sb1) = shared
    a2, b2 = 3 - sa0 - sa1, 3 - sb0 - sb1
    pa, pb, pc, pd = (Fraction(x) for x in _cgal_plane(*b_float))
    x = A[a2]
    if pa * x[0] + pb * x[1] + pc * x[2] + pd != 0:
        return False
    side_a = _coplanar_orientation(A[sa0], A[sa1], A[a2])
    side_b = _coplanar_orientation(B[sb0], B[sb1], B[b2])
    if side_a * side_b < 0:
        return False
    if _point_in_triangle_3d(A[a2], *B) or _point_in_triangle_3d(B[b2], *A):
        return True
    return _cgal_segments_meet_3d(
        A[(sa0 + 1) % 3], A[(sa0 + 2) % 3], B[(sb1 + 1) % 3], B[(sb1 + 2) % 3]
    ) or _cgal_segments_meet_3d(
        A[(sa1 + 1) % 3], A[(sa1 + 2) % 3], B[(sb0 + 1) % 3], B[(sb0 + 2) % 3]
    )


def _exact_pair_intersects(v: np.ndarray, f: np.ndarray, a: int, b: int, cache: dict) -> bool:
    for i in (a, b):
        if i not in cache:
            cache[i] = tuple(_exact_point(v[j]) for j in f[i])
    A, B = cache[a], cache[b]
    shared = [(i, j) for i in range(3) for j in range(3) if f[a, i] == f[b, j] or A[i] == B[j]]
    if len(shared) >= 3:
        return False
    if len(shared) == 2:
        return _exact_edge_pair(v[f[a]], v[f[b]], A, B, shared)
    if len(shared) == 1:
        ((sa, sb),) = shared
        return _segment_meets_triangle(A[(sa + 1) % 3], A[(sa + 2) % 3], *B) or (
            _segment_meets_triangle(B[(sb + 1) % 3], B[(sb + 2) % 3], *A)
        )
    edges_a = ((A[0], A[1]), (A[1], A[2]), (A[2], A[0]))
    edges_b = ((B[0], B[1]), (B[1], B[2]), (B[2], B[0]))
    return any(_segment_meets_triangle(p, q, *B) for p, q in edges_a) or any(
        _segment_meets_triangle(p, q, *A) for p, q in edges_b
    )


def self_intersecting_faces(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """[F] bool: face in at least one intersecting pair (see ``self_intersections``)."""
    return self_intersections(vertices, faces, device).face_mask


def self_intersection_ratio(vertices: Any, faces: Any, device=None) -> float:
    """Faces in any intersecting pair over all faces (the paper's self-intersection ratio; 0 for
    an embedded surface). Equals ``len(unique(IF)) / len(F)`` with libigl's ``IF``."""
    return self_intersections(vertices, faces, device).ratio


def near_vertex_faces(vertices: Any, faces: Any, radius: Any, device=None) -> np.ndarray:
    """Pairs [P, 2] (vertex, face) of ``vertices [V,3]`` and ``faces [F,3]``: the face does not
    use the vertex and its closest point lies within ``radius`` (a number, or [V] per vertex)
    of it (a Warp BVH query, ``hew_kernels.contact``). Sorted by vertex, then face."""
    from hew_kernels import contact, quality

    v, f = _mesh_arrays(vertices, faces)
    wp, dev, points, tris = _warp_mesh(v, f, device)
    nf = len(f)
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, np.float64), (len(v),)))
    if not np.all(np.isfinite(r)) or np.any(r < 0):
        raise MetricsInputError("radius must be finite and >= 0")
    lowers = wp.empty(nf, dtype=wp.vec3, device=dev)
    uppers = wp.empty(nf, dtype=wp.vec3, device=dev)
    # float32 boxes must hold the float64 triangles: grow them by well over float32 rounding.
    pad = float(np.abs(v).max()) * 1e-6 + 1e-30
    wp.launch(quality.face_bounds, nf, inputs=[points, tris, pad], outputs=[lowers, uppers],
              device=dev)
    bvh = wp.Bvh(lowers, uppers)
    capacity = max(1024, 16 * len(v))
    while True:
        pairs = wp.empty(capacity, dtype=wp.vec2i, device=dev)
        count = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(contact.near_vertex_faces, len(v),
                  inputs=[bvh.id, points, tris, wp.array(r, dtype=wp.float64, device=dev)],
                  outputs=[pairs, count],
                  device=dev)
        n = int(count.numpy()[0])
        if n <= capacity:
            break
        capacity = n  # rare: re-run with room for every pair
    out = pairs.numpy()[:n].astype(np.int64).reshape(-1, 2)
    return out[np.lexsort((out[:, 1], out[:, 0]))]


# --------------------------------------------------------------------------------------------
# Per-face quality against a template


def _quality_arrays(v: np.ndarray, f: np.ndarray, device) -> tuple[np.ndarray, np.ndarray]:
    from hew_kernels import quality

    wp, dev, points, tris = _warp_mesh(v, f, device)
    area = wp.empty(len(f), dtype=wp.float64, device=dev)
    aspect = wp.empty(len(f), dtype=wp.float64, device=dev)
    wp.launch(
        quality.triangle_quality, len(f), inputs=[points, tris], outputs=[area, aspect], device=dev
    )
    return area.numpy(), aspect.numpy()


def face_areas(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """Per-face area [F] of the triangles ``faces [F,3]`` on ``vertices [V,3]``."""
    v, f = _mesh_arrays(vertices, faces)
    return _quality_arrays(v, f, device)[0]


def aspect_ratios(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """Per-face aspect ratio [F] = circumradius / (2 inradius): 1 for an equilateral triangle,
    larger for worse shapes, +inf for zero area."""
    v, f = _mesh_arrays(vertices, faces)
    return _quality_arrays(v, f, device)[1]


def normal_cosines(vertices: Any, faces: Any, template_vertices: Any, device=None) -> np.ndarray:
    """Per-face cosine [F] between the normals of each face on ``vertices`` and on
    ``template_vertices`` (same faces); 0 where either face has zero area."""
    from hew_kernels import quality

    v, f = _mesh_arrays(vertices, faces)
    t = _same_topology(v, template_vertices)
    wp, dev, points, tris = _warp_mesh(v, f, device)
    reference = wp.array(t, dtype=wp.vec3d, device=dev)
    cosine = wp.empty(len(f), dtype=wp.float64, device=dev)
    wp.launch(
        quality.normal_agreement,
        len(f),
        inputs=[points, reference, tris],
        outputs=[cosine],
        device=dev,
    )
    return cosine.numpy()


def flipped_faces(vertices: Any, faces: Any, template_vertices: Any, device=None) -> np.ndarray:
    """[F] bool: faces whose normal points against their template normal (cosine < 0)."""
    return normal_cosines(vertices, faces, template_vertices, device) < 0.0


def _summary(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    finite = x[np.isfinite(x)]
    if len(finite) == 0:
        return {k: math.inf for k in ("min", "p05", "median", "mean", "p95", "max")}
    return {
        "min": float(finite.min()),
        "p05": float(np.percentile(finite, 5)),
        "median": float(np.median(finite)),
        "mean": float(finite.mean()),
        "p95": float(np.percentile(finite, 95)),
        "max": float(x.max()),  # +inf when a face has zero area
    }


def triangle_quality(
    vertices: Any, faces: Any, template_vertices: Any | None = None, device=None
) -> dict[str, Any]:
    """Triangle quality statistics of the mesh ``vertices [V,3]``, ``faces [F,3]``.

    Returns a dict (the keys are part of ``hew eval --json``, see ``hew.cli``):

    - ``aspect_ratio``: min/p05/median/mean/p95/max of per-face R / (2 r) (finite values;
      ``max`` is inf when a face has zero area);
    - ``degenerate_faces``: faces of zero area;
    - with a template: ``template_aspect_ratio`` (same statistics on the template),
      ``area_ratio`` (statistics of area / template area, faces of zero template area left
      out), ``flipped_faces`` and ``flipped_ratio`` (normal against the template's).
    """
    v, f = _mesh_arrays(vertices, faces)
    area, aspect = _quality_arrays(v, f, device)
    out: dict[str, Any] = {
        "aspect_ratio": _summary(aspect),
        "degenerate_faces": int(np.count_nonzero(area == 0.0)),
    }
    if template_vertices is not None:
        t = _same_topology(v, template_vertices)
        t_area, t_aspect = _quality_arrays(t, f, device)
        out["template_aspect_ratio"] = _summary(t_aspect)
        ok = t_area > 0.0
        out["area_ratio"] = _summary(area[ok] / t_area[ok])
        flipped = flipped_faces(v, f, t, device)
        out["flipped_faces"] = int(flipped.sum())
        out["flipped_ratio"] = float(flipped.mean())
    return out
