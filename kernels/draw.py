"""Drawing kernels for the ControlNet condition image: thick line segments (capsules) and
squares into a label buffer.

Every shape has a drawing order; a covered pixel takes the largest order that reaches it
(``atomic_max``), so the result is what drawing the shapes one after the other gives, whatever
order the threads run in, on any device.
"""

import warp as wp


@wp.kernel(enable_backward=False)
def draw_capsules(
    ends: wp.array3d(dtype=wp.int32),
    shown: wp.array2d(dtype=wp.int32),
    edges: wp.array(dtype=wp.vec2i),
    reach2: wp.float64,
    grow: int,
    best: wp.array3d(dtype=wp.int32),
):
    """best[b, r, c] = max(best[b, r, c], s) for every pixel whose centre lies within the radius
    of segment s, which joins the centres of the pixels of its end points (a capsule: round
    caps, like cv2's thick lines).

    ends [B, N, 2] the (column, row) pixel of each point; shown [B, N] nonzero where a point is
    drawn (a segment needs both ends); edges [S] point index pairs; reach2 the radius squared in
    doubled pixel units, i.e. thickness²; grow = ceil(radius) pixels around the segment's box;
    best [B, H, W] (-1 where nothing is drawn yet). Doubled coordinates make every pixel centre
    an odd integer, so the test is exact (no float ties on the line's edge). Launch dim (B, S).
    """
    b, s = wp.tid()
    e = edges[s]
    if shown[b, e[0]] == 0 or shown[b, e[1]] == 0:
        return
    height = best.shape[1]
    width = best.shape[2]
    ax = ends[b, e[0], 0]
    ay = ends[b, e[0], 1]
    bx = ends[b, e[1], 0]
    by = ends[b, e[1], 1]
    x0 = wp.max(wp.min(ax, bx) - grow, 0)
    x1 = wp.min(wp.max(ax, bx) + grow, width - 1)
    y0 = wp.max(wp.min(ay, by) - grow, 0)
    y1 = wp.min(wp.max(ay, by) + grow, height - 1)
    dx = wp.int64(2 * (bx - ax))
    dy = wp.int64(2 * (by - ay))
    length2 = dx * dx + dy * dy
    for row in range(y0, y1 + 1):
        py = wp.int64(2 * (row - ay))
        for col in range(x0, x1 + 1):
            px = wp.int64(2 * (col - ax))
            dot = px * dx + py * dy
            inside = False
            if dot <= wp.int64(0):
                inside = wp.float64(px * px + py * py) <= reach2
            elif dot >= length2:
                qx = px - dx
                qy = py - dy
                inside = wp.float64(qx * qx + qy * qy) <= reach2
            else:
                cross = wp.float64(px * dy - py * dx)
                inside = cross * cross <= reach2 * wp.float64(length2)
            if inside:
                wp.atomic_max(best, b, row, col, s)


@wp.kernel(enable_backward=False)
def draw_squares(
    corner: wp.array3d(dtype=wp.int32),
    shown: wp.array2d(dtype=wp.int32),
    start: int,
    size: int,
    first_order: int,
    best: wp.array3d(dtype=wp.int32),
):
    """Square k of view b covers rows corner[b, k, 1] + start ... + start + size - 1 and the same
    columns around corner[b, k, 0]; its pixels get best = max(best, first_order + k). shown [B, K]
    nonzero where drawn. Launch dim (B, K)."""
    b, k = wp.tid()
    if shown[b, k] == 0:
        return
    height = best.shape[1]
    width = best.shape[2]
    r0 = wp.max(corner[b, k, 1] + start, 0)
    r1 = wp.min(corner[b, k, 1] + start + size, height)
    c0 = wp.max(corner[b, k, 0] + start, 0)
    c1 = wp.min(corner[b, k, 0] + start + size, width)
    for row in range(r0, r1):
        for col in range(c0, c1):
            wp.atomic_max(best, b, row, col, first_order + k)
