"""Mesh measurement kernels: self-intersection through a BVH, per-face triangle quality.

Self-intersection follows libigl's ``copyleft::cgal::remesh_self_intersections`` with
``detect_only=True`` case by case, so that the set of faces it reports is the same:

- degenerate (collinear) faces take part in no pair;
- two faces sharing three corners (duplicates) never intersect;
- two faces sharing an edge intersect only when they are coplanar and lie on the same side
  of the shared edge (a fold flat onto itself);
- two faces sharing one corner intersect when the edge opposite the shared corner in either
  face meets the other face (they always touch at the corner itself: that does not count);
- otherwise two closed triangles intersect when any edge of one meets the other (touching
  counts, as in CGAL's ``do_intersect``).

Corners are "shared" when they have the same index or exactly the same position (libigl
compares both). CGAL decides with exact predicates. Here every predicate is evaluated in
float64 and filtered with Shewchuk's static error bound: a sign outside the bound is certain.
Inside it (the exact value may be zero or tiny) a test whose answer depends on that sign says
UNKNOWN, and the pair (or the face's degeneracy) goes to an exact test on the host
(``hew.mesh.quality``, rational arithmetic). That is rare except on exactly degenerate input
(coplanar touching faces, highly regular meshes).

One case is not exact in libigl itself: its detect-only path uses CGAL's Epick kernel (exact
predicates, float64 constructions), and for faces sharing an edge it tests coplanarity against
a plane, and segments against lines, built in float64. An edge-sharing pair that may be
coplanar, and whose free corners are not certainly on opposite sides of the edge, therefore
goes to the host, which repeats those constructions operation for operation. Differences that
remain need near-degenerate slivers on non-dyadic coordinates (3 of 300 random soups on a grid
of thirds differed by one pair, none in faces).

Nothing here is differentiable (BVH queries never give gradients to vertices).
"""

import warp as wp

# Shewchuk, "Adaptive precision floating-point arithmetic and fast robust geometric
# predicates" (1997): ccwerrboundA = (3 + 16 eps) eps, o3derrboundA = (7 + 56 eps) eps with
# eps = 2^-53. A determinant whose magnitude is at most bound * permanent has no certain sign.
_ORIENT2D_BOUND = wp.constant(wp.float64(3.3306690738754716e-16))
_ORIENT3D_BOUND = wp.constant(wp.float64(7.771561172376103e-16))


# Three-valued answers: a test that depends on a sign float64 cannot certify says UNKNOWN.
NO = wp.constant(0)
YES = wp.constant(1)
UNKNOWN = wp.constant(2)


@wp.func
def orient3d(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d) -> wp.vec2i:
    """(sign, unsure) of det[a-d; b-d; c-d]: which side of plane (a, b, c) d lies on. The sign
    is certain unless ``unsure`` is 1 (then it reads 0: the exact value may be 0 or tiny)."""
    ad = a - d
    bd = b - d
    cd = c - d
    bdxcdy = bd[0] * cd[1]
    cdxbdy = cd[0] * bd[1]
    cdxady = cd[0] * ad[1]
    adxcdy = ad[0] * cd[1]
    adxbdy = ad[0] * bd[1]
    bdxady = bd[0] * ad[1]
    det = ad[2] * (bdxcdy - cdxbdy) + bd[2] * (cdxady - adxcdy) + cd[2] * (adxbdy - bdxady)
    permanent = (
        wp.abs(ad[2]) * (wp.abs(bdxcdy) + wp.abs(cdxbdy))
        + wp.abs(bd[2]) * (wp.abs(cdxady) + wp.abs(adxcdy))
        + wp.abs(cd[2]) * (wp.abs(adxbdy) + wp.abs(bdxady))
    )
    bound = _ORIENT3D_BOUND * permanent
    if det > bound:
        return wp.vec2i(1, 0)
    if det < -bound:
        return wp.vec2i(-1, 0)
    if permanent == wp.float64(0.0):
        return wp.vec2i(0, 0)  # every term is exactly zero
    return wp.vec2i(0, 1)


@wp.func
def orient2d(a: wp.vec2d, b: wp.vec2d, c: wp.vec2d) -> wp.vec2i:
    """(sign, unsure) of the signed area of the 2D triangle (a, b, c), as ``orient3d``."""
    left = (a[0] - c[0]) * (b[1] - c[1])
    right = (a[1] - c[1]) * (b[0] - c[0])
    det = left - right
    bound = _ORIENT2D_BOUND * (wp.abs(left) + wp.abs(right))
    if det > bound:
        return wp.vec2i(1, 0)
    if det < -bound:
        return wp.vec2i(-1, 0)
    if left == wp.float64(0.0) and right == wp.float64(0.0):
        return wp.vec2i(0, 0)
    return wp.vec2i(0, 1)


@wp.func
def either(x: int, y: int) -> int:
    """Three-valued OR."""
    if x == YES or y == YES:
        return YES
    if x == UNKNOWN or y == UNKNOWN:
        return UNKNOWN
    return NO


@wp.func
def signs_disagree(s1: wp.vec2i, s2: wp.vec2i, s3: wp.vec2i) -> bool:
    """Whether two of three signs are certainly opposite (+ and -)."""
    pos = (s1[0] > 0) or (s2[0] > 0) or (s3[0] > 0)
    neg = (s1[0] < 0) or (s2[0] < 0) or (s3[0] < 0)
    return pos and neg


@wp.func
def any_unsure(s1: wp.vec2i, s2: wp.vec2i, s3: wp.vec2i) -> bool:
    return s1[1] != 0 or s2[1] != 0 or s3[1] != 0


@wp.func
def dominant_axis(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> int:
    """Axis of the largest normal component of triangle (a, b, c): dropping it projects the
    triangle's plane onto a coordinate plane without collapsing it."""
    n = wp.cross(b - a, c - a)
    nx = wp.abs(n[0])
    ny = wp.abs(n[1])
    nz = wp.abs(n[2])
    if nx >= ny and nx >= nz:
        return 0
    if ny >= nz:
        return 1
    return 2


@wp.func
def project(p: wp.vec3d, axis: int) -> wp.vec2d:
    """Drop coordinate ``axis`` (keeping cyclic order, so orientation follows the normal)."""
    if axis == 0:
        return wp.vec2d(p[1], p[2])
    if axis == 1:
        return wp.vec2d(p[2], p[0])
    return wp.vec2d(p[0], p[1])


@wp.func
def point_in_triangle_2d(p: wp.vec2d, a: wp.vec2d, b: wp.vec2d, c: wp.vec2d) -> int:
    """Closed point-in-triangle test (either winding), three-valued."""
    s1 = orient2d(a, b, p)
    s2 = orient2d(b, c, p)
    s3 = orient2d(c, a, p)
    if signs_disagree(s1, s2, s3):
        return NO
    if any_unsure(s1, s2, s3):
        return UNKNOWN
    return YES


@wp.func
def within_box_2d(p: wp.vec2d, a: wp.vec2d, b: wp.vec2d) -> bool:
    """Whether p lies in the bounding box of a and b (for p collinear with a, b: on the segment)."""
    return (
        p[0] >= wp.min(a[0], b[0])
        and p[0] <= wp.max(a[0], b[0])
        and p[1] >= wp.min(a[1], b[1])
        and p[1] <= wp.max(a[1], b[1])
    )


@wp.func
def segments_intersect_2d(p1: wp.vec2d, p2: wp.vec2d, p3: wp.vec2d, p4: wp.vec2d) -> int:
    """Closed segment-segment test in 2D (touching and collinear overlap count), three-valued."""
    d1 = orient2d(p3, p4, p1)
    d2 = orient2d(p3, p4, p2)
    d3 = orient2d(p1, p2, p3)
    d4 = orient2d(p1, p2, p4)
    if d1[0] * d2[0] > 0 or d3[0] * d4[0] > 0:
        return NO  # both ends certainly on one side of the other segment's line
    if d1[1] != 0 or d2[1] != 0 or d3[1] != 0 or d4[1] != 0:
        return UNKNOWN
    if d1[0] * d2[0] < 0 and d3[0] * d4[0] < 0:
        return YES
    if d1[0] == 0 and within_box_2d(p1, p3, p4):
        return YES
    if d2[0] == 0 and within_box_2d(p2, p3, p4):
        return YES
    if d3[0] == 0 and within_box_2d(p3, p1, p2):
        return YES
    if d4[0] == 0 and within_box_2d(p4, p1, p2):
        return YES
    return NO


@wp.func
def segment_meets_triangle(p: wp.vec3d, q: wp.vec3d, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d) -> int:
    """Whether the closed segment pq meets the closed, non-degenerate triangle abc."""
    sp = orient3d(a, b, c, p)
    sq = orient3d(a, b, c, q)
    if sp[0] * sq[0] > 0:
        return NO  # both ends strictly on one side of the plane
    # The segment may reach the plane; its line passes through the closed triangle when it
    # turns the same way (or not at all) around all three edges. Two certainly opposite turns
    # mean the line misses, whatever the ends' uncertain signs were.
    s1 = orient3d(p, q, a, b)
    s2 = orient3d(p, q, b, c)
    s3 = orient3d(p, q, c, a)
    if signs_disagree(s1, s2, s3):
        return NO
    if sp[1] != 0 or sq[1] != 0:
        return UNKNOWN
    if sp[0] == 0 and sq[0] == 0:
        # Coplanar: an end inside the triangle, or the segment crosses one of its edges.
        axis = dominant_axis(a, b, c)
        p2 = project(p, axis)
        q2 = project(q, axis)
        a2 = project(a, axis)
        b2 = project(b, axis)
        c2 = project(c, axis)
        r = either(point_in_triangle_2d(p2, a2, b2, c2), point_in_triangle_2d(q2, a2, b2, c2))
        r = either(r, segments_intersect_2d(p2, q2, a2, b2))
        r = either(r, segments_intersect_2d(p2, q2, b2, c2))
        return either(r, segments_intersect_2d(p2, q2, c2, a2))
    if any_unsure(s1, s2, s3):
        return UNKNOWN
    return YES


@wp.func
def triangles_intersect(
    a0: wp.vec3d, a1: wp.vec3d, a2: wp.vec3d, b0: wp.vec3d, b1: wp.vec3d, b2: wp.vec3d
) -> int:
    """Closed triangle-triangle test: two triangles meet iff an edge of one meets the other
    (the intersection is convex and its extreme points lie on edges; coplanar too)."""
    r = segment_meets_triangle(a0, a1, b0, b1, b2)
    if r == YES:
        return YES
    r = either(r, segment_meets_triangle(a1, a2, b0, b1, b2))
    r = either(r, segment_meets_triangle(a2, a0, b0, b1, b2))
    if r == YES:
        return YES
    r = either(r, segment_meets_triangle(b0, b1, a0, a1, a2))
    r = either(r, segment_meets_triangle(b1, b2, a0, a1, a2))
    return either(r, segment_meets_triangle(b2, b0, a0, a1, a2))


@wp.func
def corner(points: wp.array(dtype=wp.vec3d), face: wp.vec3i, i: int) -> wp.vec3d:
    return points[face[i]]


@wp.func
def same_position(p: wp.vec3d, q: wp.vec3d) -> bool:
    return p[0] == q[0] and p[1] == q[1] and p[2] == q[2]


@wp.func
def coplanar_orientation(p: wp.vec3d, q: wp.vec3d, r: wp.vec3d) -> wp.vec2i:
    """CGAL's ``coplanar_orientation(p, q, r)``: the orientation of (p, q, r) seen in the xy
    plane, or in yz where that is collinear, else in xz; (sign, unsure)."""
    o = orient2d(wp.vec2d(p[0], p[1]), wp.vec2d(q[0], q[1]), wp.vec2d(r[0], r[1]))
    if o[0] != 0 or o[1] != 0:
        return o
    o = orient2d(wp.vec2d(p[1], p[2]), wp.vec2d(q[1], q[2]), wp.vec2d(r[1], r[2]))
    if o[0] != 0 or o[1] != 0:
        return o
    return orient2d(wp.vec2d(p[0], p[2]), wp.vec2d(q[0], q[2]), wp.vec2d(r[0], r[2]))


@wp.func
def edge_sharing_pair_intersects(
    points: wp.array(dtype=wp.vec3d),
    fa: wp.vec3i,
    fb: wp.vec3i,
    sa0: int,
    sb0: int,
    sa1: int,
    sb1: int,
) -> int:
    """Faces sharing corners (sa0 of A = sb0 of B) and (sa1 = sb1): libigl's
    ``double_shared_vertex``. They can only intersect when coplanar and on the same side of the
    shared edge (folded flat onto each other). libigl decides coplanarity against B's plane
    built in rounded float64 arithmetic (its detect-only kernel has inexact constructions),
    which only the host reproduces bit for bit: a possibly coplanar pair whose free corners are
    not certainly on opposite sides of the edge is UNKNOWN."""
    a2 = 3 - sa0 - sa1
    b2 = 3 - sb0 - sb1
    pa2 = corner(points, fa, a2)
    o = orient3d(corner(points, fb, 0), corner(points, fb, 1), corner(points, fb, 2), pa2)
    if o[0] != 0:
        return NO
    side_a = coplanar_orientation(corner(points, fa, sa0), corner(points, fa, sa1), pa2)
    side_b = coplanar_orientation(
        corner(points, fb, sb0), corner(points, fb, sb1), corner(points, fb, b2)
    )
    if side_a[0] * side_b[0] < 0:
        return NO  # opposite sides: no intersection, whatever libigl's plane test says
    return UNKNOWN


@wp.func
def face_pair_intersects(
    points: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i), f: int, g: int
) -> int:
    """Whether non-degenerate faces f and g intersect other than where they are joined:
    YES, NO or UNKNOWN (float64 cannot tell; the host decides exactly)."""
    fa = faces[f]
    fb = faces[g]
    shared = int(0)  # noqa: UP018 (Warp: a typed, mutable local)
    sa0 = int(-1)  # noqa: UP018 (Warp: a typed, mutable local)
    sb0 = int(-1)  # noqa: UP018 (Warp: a typed, mutable local)
    sa1 = int(-1)  # noqa: UP018 (Warp: a typed, mutable local)
    sb1 = int(-1)  # noqa: UP018 (Warp: a typed, mutable local)
    for ea in range(3):
        for eb in range(3):
            if fa[ea] == fb[eb] or same_position(corner(points, fa, ea), corner(points, fb, eb)):
                if shared == 0:
                    sa0 = ea
                    sb0 = eb
                elif shared == 1:
                    sa1 = ea
                    sb1 = eb
                shared += 1
    if shared >= 3:
        return NO  # duplicate faces (combinatorial or geometric)
    if shared == 2:
        return edge_sharing_pair_intersects(points, fa, fb, sa0, sb0, sa1, sb1)
    pa0 = corner(points, fa, 0)
    pa1 = corner(points, fa, 1)
    pa2 = corner(points, fa, 2)
    pb0 = corner(points, fb, 0)
    pb1 = corner(points, fb, 1)
    pb2 = corner(points, fb, 2)
    if shared == 1:
        # They touch at the shared corner; anything else is met by an opposite edge.
        ea_p = corner(points, fa, (sa0 + 1) % 3)
        ea_q = corner(points, fa, (sa0 + 2) % 3)
        r = segment_meets_triangle(ea_p, ea_q, pb0, pb1, pb2)
        if r == YES:
            return YES
        eb_p = corner(points, fb, (sb0 + 1) % 3)
        eb_q = corner(points, fb, (sb0 + 2) % 3)
        return either(r, segment_meets_triangle(eb_p, eb_q, pa0, pa1, pa2))
    return triangles_intersect(pa0, pa1, pa2, pb0, pb1, pb2)


@wp.kernel
def face_bounds(
    points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    pad: wp.float32,
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
):
    """Per-face float32 bounding boxes [F], grown by ``pad`` so that rounding from float64
    never drops a touching pair (the exact test decides afterwards)."""
    f = wp.tid()
    face = faces[f]
    p0 = points[face[0]]
    p1 = points[face[1]]
    p2 = points[face[2]]
    lo = wp.min(wp.min(p0, p1), p2)
    hi = wp.max(wp.max(p0, p1), p2)
    grow = wp.vec3(pad, pad, pad)
    lowers[f] = wp.vec3(wp.float32(lo[0]), wp.float32(lo[1]), wp.float32(lo[2])) - grow
    uppers[f] = wp.vec3(wp.float32(hi[0]), wp.float32(hi[1]), wp.float32(hi[2])) + grow


@wp.kernel
def degenerate_face_mask(
    points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    degenerate: wp.array(dtype=wp.int32),
):
    """degenerate[f] = 1 when face f's corners are collinear (CGAL's ``is_degenerate``):
    collinear in 3D iff collinear in all three coordinate-plane projections. 2 where float64
    cannot tell (an exact test on the host decides)."""
    f = wp.tid()
    face = faces[f]
    p0 = points[face[0]]
    p1 = points[face[1]]
    p2 = points[face[2]]
    flat = int(1)  # noqa: UP018 (Warp: a typed, mutable local)
    for axis in range(3):
        o = orient2d(project(p0, axis), project(p1, axis), project(p2, axis))
        if o[0] != 0:
            flat = 0
        elif o[1] != 0 and flat == 1:
            flat = 2
    degenerate[f] = wp.int32(flat)


@wp.kernel
def mark_self_intersections(
    bvh: wp.uint64,
    points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
    degenerate: wp.array(dtype=wp.int32),
    face_hit: wp.array(dtype=wp.int32),
    pair_count: wp.array(dtype=wp.int32),
    uncertain_pairs: wp.array(dtype=wp.vec2i),
    uncertain_count: wp.array(dtype=wp.int32),
):
    """One thread per face f: test f against every face g > f whose box overlaps f's; mark
    both faces of an intersecting pair in ``face_hit`` [F] (zeroed by the caller) and count
    the pair in ``pair_count[0]``. Pairs that float64 cannot decide are not marked but listed
    in ``uncertain_pairs`` (``uncertain_count[0]`` of them, which may exceed its length: then
    run again with more room) for an exact test. ``degenerate`` must hold only 0 and 1."""
    f = wp.tid()
    if degenerate[f] != 0:
        return
    query = wp.bvh_query_aabb(bvh, lowers[f], uppers[f])
    g = int(0)  # noqa: UP018 (Warp: a typed, mutable local)
    while wp.bvh_query_next(query, g):
        if g > f and degenerate[g] == 0:
            r = face_pair_intersects(points, faces, f, g)
            if r == UNKNOWN:
                k = wp.atomic_add(uncertain_count, 0, 1)
                if k < uncertain_pairs.shape[0]:
                    uncertain_pairs[k] = wp.vec2i(f, g)
            elif r == YES:
                # Every writer stores the same 1: the race is benign.
                face_hit[f] = 1
                face_hit[g] = 1
                wp.atomic_add(pair_count, 0, 1)


@wp.kernel
def triangle_quality(
    points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    area: wp.array(dtype=wp.float64),
    aspect_ratio: wp.array(dtype=wp.float64),
):
    """Per-face area [F] and aspect ratio [F] = R / (2 r) (circumradius over twice the
    inradius) = a b c (a + b + c) / (16 A^2): 1 for an equilateral triangle, growing without
    bound as it flattens; +inf for a zero-area face."""
    f = wp.tid()
    face = faces[f]
    p0 = points[face[0]]
    p1 = points[face[1]]
    p2 = points[face[2]]
    a = wp.length(p1 - p2)
    b = wp.length(p2 - p0)
    c = wp.length(p0 - p1)
    double_area = wp.length(wp.cross(p1 - p0, p2 - p0))
    area[f] = wp.float64(0.5) * double_area
    if double_area > wp.float64(0.0):
        # 16 A^2 = 4 (2A)^2
        aspect_ratio[f] = a * b * c * (a + b + c) / (wp.float64(4.0) * double_area * double_area)
    else:
        aspect_ratio[f] = wp.float64(wp.inf)


@wp.kernel
def normal_agreement(
    points: wp.array(dtype=wp.vec3d),
    reference_points: wp.array(dtype=wp.vec3d),
    faces: wp.array(dtype=wp.vec3i),
    cosine: wp.array(dtype=wp.float64),
):
    """Per-face cosine [F] between the face normal on ``points`` and on ``reference_points``
    (same faces): -1 for a face turned over, 0 where either face has zero area."""
    f = wp.tid()
    face = faces[f]
    n = wp.cross(points[face[1]] - points[face[0]], points[face[2]] - points[face[0]])
    m = wp.cross(
        reference_points[face[1]] - reference_points[face[0]],
        reference_points[face[2]] - reference_points[face[0]],
    )
    ln = wp.length(n)
    lm = wp.length(m)
    if ln > wp.float64(0.0) and lm > wp.float64(0.0):
        cosine[f] = wp.dot(n, m) / (ln * lm)
    else:
        cosine[f] = wp.float64(0.0)
