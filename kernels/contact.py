"""Near vertex-face pairs of a deforming surface, the candidates of a penetration term.

Notation: points [V] vec3d, faces [F] vec3i, a search radius r_v per vertex, a BVH over the
face boxes (``hew_kernels.quality.face_bounds``, grown by float32 rounding). A pair
(v, f) is a vertex v and a face f that does not use v, with the closest point of the closed
triangle f within r_v of v.

Nothing here is differentiable: which pairs are near is a discrete choice. The penalty on
their signed distances (``hew.objectives.PenetrationTerm``) carries the gradient.
"""

import warp as wp


@wp.func
def closest_point_triangle(p: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> wp.vec3d:
    """Closest point to p of the closed triangle abc (Ericson, Real-Time Collision Detection,
    5.1.5: the Voronoi region of p among corners, edges and the interior)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= wp.float64(0.0) and d2 <= wp.float64(0.0):
        return a
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= wp.float64(0.0) and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= wp.float64(0.0) and d1 >= wp.float64(0.0) and d3 <= wp.float64(0.0):
        return a + ab * (d1 / (d1 - d3))
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= wp.float64(0.0) and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= wp.float64(0.0) and d2 >= wp.float64(0.0) and d6 <= wp.float64(0.0):
        return a + ac * (d2 / (d2 - d6))
    va = d3 * d6 - d5 * d4
    if va <= wp.float64(0.0) and (d4 - d3) >= wp.float64(0.0) and (d5 - d6) >= wp.float64(0.0):
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6)))
    denom = wp.float64(1.0) / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom)


@wp.kernel
def near_vertex_faces(
    bvh: wp.uint64,
    points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    radius: wp.array(dtype=wp.float64),
    pairs: wp.array(dtype=wp.vec2i),
    count: wp.array(dtype=wp.int32),
):
    """One thread per vertex v: every face f not using v whose closest point lies within
    ``radius[v]`` of v goes into ``pairs`` as (v, f); ``count[0]`` (zeroed by the caller) counts
    them all and may exceed ``pairs``' length: then run again with more room. ``bvh`` holds
    the face boxes, each containing its float64 triangle. Pair order depends on thread
    timing."""
    v = wp.tid()
    p = points[v]
    r = radius[v]
    # The box of the ball around p, rounded outwards by float32 rounding of p and r.
    grow = wp.float32(r) * wp.float32(1.00001) + wp.float32(1e-30)
    centre = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
    reach = wp.vec3(grow, grow, grow) + wp.abs(centre) * wp.float32(1e-6)
    query = wp.bvh_query_aabb(bvh, centre - reach, centre + reach)
    f = int(0)  # noqa: UP018 (Warp: a typed, mutable local)
    while wp.bvh_query_next(query, f):
        tri = faces[f]
        if tri[0] == v or tri[1] == v or tri[2] == v:
            continue
        q = closest_point_triangle(p, points[tri[0]], points[tri[1]], points[tri[2]])
        if wp.length(p - q) <= r:
            k = wp.atomic_add(count, 0, 1)
            if k < pairs.shape[0]:
                pairs[k] = wp.vec2i(v, f)
