"""Differentiable triangle rasterization kernels: visibility, interpolation, texture, antialias.

Conventions (shared with ``hew.render``, which documents them for users):

- Positions are clip-space ``vec4`` per vertex and view, ``pos[b, v]``; triangles ``vec3i``.
- Pixel ``(x, y)`` of a ``W x H`` image has its centre at normalised device coordinates
  ``x_ndc = (2x + 1) / W - 1`` and ``y_ndc = 1 - (2y + 1) / H``: row 0 is the TOP of the image
  (``y_ndc = +1``), unlike nvdiffrast/OpenGL whose row 0 is at ``y_ndc = -1``.
- Pixel space (antialias): ``X = (x_ndc + 1) W / 2``, ``Y = (1 - y_ndc) H / 2``; the centre of
  pixel ``(x, y)`` is ``(x + 0.5, y + 0.5)``.
- A fragment is kept when ``-1 <= z/w <= 1`` (near and far planes, as OpenGL) and in front of the
  eye; nearer means smaller ``z/w``.
- Edge rule: a pixel centre exactly on an edge belongs to the triangle that contains the point
  displaced infinitesimally towards ``+x_ndc`` (and, for an edge parallel to x, towards
  ``+y_ndc``, i.e. towards row 0). Edge functions are evaluated from a canonical vertex order so
  both triangles of a shared edge see bit-identical values: a watertight region is covered
  exactly once, with no holes and no double coverage.
- Depth ties (equal quantised depth) go to the lowest triangle index: the visibility key is
  ``uint64(quantised depth) << 32 | triangle`` reduced with ``atomic_min``, race-free and
  deterministic.
- Raster output ``rast[b, y, x] = (u, v, z/w, triangle + 1)``, 0 in all four for background;
  ``u, v`` are the perspective-correct barycentric weights of the triangle's vertices 0 and 1
  (vertex 2 has ``1 - u - v``).
"""

import warp as wp

BACKGROUND_KEY = wp.constant(wp.uint64(0xFFFFFFFFFFFFFFFF))
TRIANGLE_MASK = wp.constant(wp.uint64(0xFFFFFFFF))
# Largest float32 below 2^32: depth in [0, 1] maps into uint32 without overflow.
DEPTH_SCALE = wp.constant(4294967040.0)
# Antialias tolerates an edge crossing up to 1/16 pixel outside the pixel pair (as nvdiffrast).
AA_EPS = wp.constant(0.0625)

WRAP_CLAMP = wp.constant(0)
WRAP_REPEAT = wp.constant(1)


# --------------------------------------------------------------------------------------------
# Projection


@wp.kernel
def project_vertices(
    vertices: wp.array(dtype=wp.vec3),
    mvp: wp.array(dtype=wp.mat44),
    pos: wp.array2d(dtype=wp.vec4),
):
    """pos[b, v] = mvp[b] (vertices[v], 1): world to clip for every view. Launch dim (B, V)."""
    b, v = wp.tid()
    p = vertices[v]
    pos[b, v] = mvp[b] * wp.vec4(p[0], p[1], p[2], 1.0)


@wp.kernel
def project_vertices_batched(
    vertices: wp.array2d(dtype=wp.vec3),
    mvp: wp.array(dtype=wp.mat44),
    pos: wp.array2d(dtype=wp.vec4),
):
    """As project_vertices for per-view vertices[b, v]."""
    b, v = wp.tid()
    p = vertices[b, v]
    pos[b, v] = mvp[b] * wp.vec4(p[0], p[1], p[2], 1.0)


# --------------------------------------------------------------------------------------------
# Visibility


@wp.kernel(enable_backward=False)
def clear_keys(keys: wp.array3d(dtype=wp.uint64)):
    """keys[b, y, x] = background. Launch dim (B, H, W)."""
    b, y, x = wp.tid()
    keys[b, y, x] = BACKGROUND_KEY


@wp.func
def _lex_less(a: wp.vec3, b: wp.vec3) -> bool:
    if a[0] != b[0]:
        return a[0] < b[0]
    if a[1] != b[1]:
        return a[1] < b[1]
    return a[2] < b[2]


@wp.func
def _canonical_edge(a: wp.vec3, b: wp.vec3):
    """Edge-plane normal a x b computed from the lexicographically smaller endpoint first, and the
    sign that turns it back into a x b: both triangles of an edge get the same bits."""
    if _lex_less(b, a):
        return wp.cross(b, a), -1.0
    return wp.cross(a, b), 1.0


@wp.func
def _covers(e: float, m: float, n: wp.vec3) -> bool:
    """Inside test of one edge: m * e > 0, ties broken by the +x (then +y) displacement rule."""
    if e != 0.0:
        return m * e > 0.0
    if n[0] != 0.0:
        return m * n[0] > 0.0
    return m * n[1] > 0.0


@wp.func
def _outside_plane(a: float, b: float, c: float) -> bool:
    return a > 0.0 and b > 0.0 and c > 0.0


@wp.kernel(enable_backward=False)
def rasterize_triangles(
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    keys: wp.array3d(dtype=wp.uint64),
    splits: int,
):
    """Visibility pass, ``splits`` threads per (view, triangle), each scanning every
    ``splits``-th row of the triangle's pixel bounding box and atomic_min-ing the packed
    depth|triangle key of every covered pixel centre (more splits balance large triangles).

    Homogeneous (2D-projective) edge functions make triangles that cross the eye plane correct
    without geometric clipping; such triangles scan the whole image. Launch dim (B, T, splits).
    """
    b, t, s = wp.tid()
    height = keys.shape[1]
    width = keys.shape[2]
    idx = tri[t]
    p0 = pos[b, idx[0]]
    p1 = pos[b, idx[1]]
    p2 = pos[b, idx[2]]

    # Trivial frustum rejection (valid for any sign of w: the triangle is a convex combination).
    if _outside_plane(p0[0] - p0[3], p1[0] - p1[3], p2[0] - p2[3]):
        return
    if _outside_plane(-p0[0] - p0[3], -p1[0] - p1[3], -p2[0] - p2[3]):
        return
    if _outside_plane(p0[1] - p0[3], p1[1] - p1[3], p2[1] - p2[3]):
        return
    if _outside_plane(-p0[1] - p0[3], -p1[1] - p1[3], -p2[1] - p2[3]):
        return
    if _outside_plane(p0[2] - p0[3], p1[2] - p1[3], p2[2] - p2[3]):
        return
    if _outside_plane(-p0[2] - p0[3], -p1[2] - p1[3], -p2[2] - p2[3]):
        return
    if p0[3] <= 0.0 and p1[3] <= 0.0 and p2[3] <= 0.0:
        return

    h0 = wp.vec3(p0[0], p0[1], p0[3])
    h1 = wp.vec3(p1[0], p1[1], p1[3])
    h2 = wp.vec3(p2[0], p2[1], p2[3])
    det = wp.dot(h0, wp.cross(h1, h2))
    if det == 0.0 or not wp.isfinite(det):
        return
    sd = wp.sign(det)
    n0, s0 = _canonical_edge(h1, h2)
    n1, s1 = _canonical_edge(h2, h0)
    n2, s2 = _canonical_edge(h0, h1)
    m0 = s0 * sd
    m1 = s1 * sd
    m2 = s2 * sd

    fw = float(width)
    fh = float(height)
    x_lo = wp.int32(0)
    x_hi = width - 1
    y_lo = wp.int32(0)
    y_hi = height - 1
    if p0[3] > 0.0 and p1[3] > 0.0 and p2[3] > 0.0:
        # Pixel index whose centre is at ndc x: (x + 1) W / 2 - 0.5; one pixel of slack.
        X0 = (p0[0] / p0[3] + 1.0) * 0.5 * fw - 0.5
        X1 = (p1[0] / p1[3] + 1.0) * 0.5 * fw - 0.5
        X2 = (p2[0] / p2[3] + 1.0) * 0.5 * fw - 0.5
        Y0 = (1.0 - p0[1] / p0[3]) * 0.5 * fh - 0.5
        Y1 = (1.0 - p1[1] / p1[3]) * 0.5 * fh - 0.5
        Y2 = (1.0 - p2[1] / p2[3]) * 0.5 * fh - 0.5
        x_lo = wp.max(x_lo, int(wp.floor(wp.max(wp.min(wp.min(X0, X1), X2), -1.0))))
        x_hi = wp.min(x_hi, int(wp.ceil(wp.min(wp.max(wp.max(X0, X1), X2), fw))))
        y_lo = wp.max(y_lo, int(wp.floor(wp.max(wp.min(wp.min(Y0, Y1), Y2), -1.0))))
        y_hi = wp.min(y_hi, int(wp.ceil(wp.min(wp.max(wp.max(Y0, Y1), Y2), fh))))

    tid = wp.uint64(t)
    for y in range(y_lo + s, y_hi + 1, splits):
        yn = 1.0 - (2.0 * float(y) + 1.0) / fh
        for x in range(x_lo, x_hi + 1):
            xn = (2.0 * float(x) + 1.0) / fw - 1.0
            e0 = xn * n0[0] + yn * n0[1] + n0[2]
            e1 = xn * n1[0] + yn * n1[1] + n1[2]
            e2 = xn * n2[0] + yn * n2[1] + n2[2]
            if _covers(e0, m0, n0) and _covers(e1, m1, n1) and _covers(e2, m2, n2):
                # lambda_k = E_k / det with E_k = s_k e_k; z/w = sum lambda_k z_k.
                zw = (s0 * e0 * p0[2] + s1 * e1 * p1[2] + s2 * e2 * p2[2]) / det
                if zw >= -1.0 and zw <= 1.0:
                    q = wp.uint32((zw * 0.5 + 0.5) * DEPTH_SCALE)
                    key = (wp.uint64(q) << wp.uint64(32)) | tid
                    # Fire and forget: reading the key first to skip hidden fragments made
                    # this kernel 1.8x slower on an H100 (the thread then waits on the load).
                    wp.atomic_min(keys, b, y, x, key)


@wp.func
def _pixel_barycentrics(
    x: int, y: int, fw: float, fh: float, p0: wp.vec4, p1: wp.vec4, p2: wp.vec4
):
    """Perspective-correct barycentrics at the centre of pixel (x, y) of a fw x fh image.

    Returns (pc, h0, h1, h2, b, inv): the pixel's ray pc = (x_ndc, y_ndc, 1), the 2D-homogeneous
    vertices h_k = (x, y, w)_k, b_k = e_k / sum(e) with e_k = pc · (h_{k+1} x h_{k+2}) (the
    determinant cancels), and inv = 1 / sum(e)."""
    pc = wp.vec3((2.0 * float(x) + 1.0) / fw - 1.0, 1.0 - (2.0 * float(y) + 1.0) / fh, 1.0)
    h0 = wp.vec3(p0[0], p0[1], p0[3])
    h1 = wp.vec3(p1[0], p1[1], p1[3])
    h2 = wp.vec3(p2[0], p2[1], p2[3])
    e = wp.vec3(
        wp.dot(pc, wp.cross(h1, h2)), wp.dot(pc, wp.cross(h2, h0)), wp.dot(pc, wp.cross(h0, h1))
    )
    inv = 1.0 / (e[0] + e[1] + e[2])
    return pc, h0, h1, h2, e * inv, inv


@wp.kernel
def resolve_pixels(
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    keys: wp.array3d(dtype=wp.uint64),
    rast: wp.array3d(dtype=wp.vec4),
):
    """rast[b, y, x] = (u, v, z/w, triangle + 1) of the visible triangle, perspective-correct,
    zero for background. Differentiable with respect to ``pos``. Launch dim (B, H, W)."""
    b, y, x = wp.tid()
    key = keys[b, y, x]
    out = wp.vec4(0.0)
    if key != BACKGROUND_KEY:
        t = wp.int32(key & TRIANGLE_MASK)
        idx = tri[t]
        p0 = pos[b, idx[0]]
        p1 = pos[b, idx[1]]
        p2 = pos[b, idx[2]]
        pc, h0, h1, h2, bc, inv = _pixel_barycentrics(
            x, y, float(rast.shape[2]), float(rast.shape[1]), p0, p1, p2
        )
        b0 = bc[0]
        b1 = bc[1]
        b2 = bc[2]
        zw = (b0 * p0[2] + b1 * p1[2] + b2 * p2[2]) / (b0 * p0[3] + b1 * p1[3] + b2 * p2[3])
        out = wp.vec4(b0, b1, zw, float(t + 1))
    rast[b, y, x] = out


@wp.func
def _resolve_adjoint(
    x: int, y: int, fw: float, fh: float, p0: wp.vec4, p1: wp.vec4, p2: wp.vec4, g: wp.vec4
):
    """Gradients of resolve_pixels' (u, v, z/w) at pixel (x, y) with respect to the clip
    positions of the triangle's vertices, given the incoming gradient g (the id, g[3], has
    none). With b, e from _pixel_barycentrics, z/w = sum b_k z_k / sum b_k w_k."""
    pc, h0, h1, h2, bc, inv = _pixel_barycentrics(x, y, fw, fh, p0, p1, p2)
    b0 = bc[0]
    b1 = bc[1]
    b2 = bc[2]
    inv_d = 1.0 / (b0 * p0[3] + b1 * p1[3] + b2 * p2[3])
    zw = (b0 * p0[2] + b1 * p1[2] + b2 * p2[2]) * inv_d
    gz = g[2] * inv_d
    gb0 = g[0] + gz * (p0[2] - zw * p0[3])
    gb1 = g[1] + gz * (p1[2] - zw * p1[3])
    gb2 = gz * (p2[2] - zw * p2[3])
    mean = gb0 * b0 + gb1 * b1 + gb2 * b2
    ge0 = (gb0 - mean) * inv
    ge1 = (gb1 - mean) * inv
    ge2 = (gb2 - mean) * inv
    gh0 = ge1 * wp.cross(pc, h2) + ge2 * wp.cross(h1, pc)
    gh1 = ge0 * wp.cross(h2, pc) + ge2 * wp.cross(pc, h0)
    gh2 = ge0 * wp.cross(pc, h1) + ge1 * wp.cross(h0, pc)
    # z/w also depends on z_k and w_k directly.
    q0 = wp.vec4(gh0[0], gh0[1], gz * b0, gh0[2] - gz * zw * b0)
    q1 = wp.vec4(gh1[0], gh1[1], gz * b1, gh1[2] - gz * zw * b1)
    q2 = wp.vec4(gh2[0], gh2[1], gz * b2, gh2[2] - gz * zw * b2)
    return q0, q1, q2


@wp.func
def _flush_vertex_grads(
    grad_pos: wp.array2d(dtype=wp.vec4), b: int, idx: wp.vec3i, g0: wp.vec4, g1: wp.vec4,
    g2: wp.vec4
):
    wp.atomic_add(grad_pos, b, idx[0], g0)
    wp.atomic_add(grad_pos, b, idx[1], g1)
    wp.atomic_add(grad_pos, b, idx[2], g2)


@wp.kernel(enable_backward=False)
def resolve_pixels_backward(
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    rast: wp.array3d(dtype=wp.vec4),
    grad_rast: wp.array3d(dtype=wp.vec4),
    run: int,
    grad_pos: wp.array2d(dtype=wp.vec4),
):
    """grad_pos += d loss / d pos of resolve_pixels, given grad_rast.

    Thread (b, y, s) walks pixels [s run, (s + 1) run) of row y and sums the gradients of
    consecutive pixels that show the same triangle before adding them to its vertices: one
    atomic add per vertex per run of a triangle instead of one per pixel. Per-pixel atomics
    pile up on the few vertices of a head that thousands of pixels share and serialise; this
    divides that traffic by about the number of pixels a triangle spans in a row.
    Launch dim (B, H, ceil(W / run)).
    """
    b, y, s = wp.tid()
    height = rast.shape[1]
    width = rast.shape[2]
    fw = float(width)
    fh = float(height)
    cur = wp.int32(-1)
    g0 = wp.vec4(0.0)
    g1 = wp.vec4(0.0)
    g2 = wp.vec4(0.0)
    for x in range(s * run, wp.min(s * run + run, width)):
        r = rast[b, y, x]
        t = int(r[3]) - 1
        if t != cur:
            if cur >= 0:
                _flush_vertex_grads(grad_pos, b, tri[cur], g0, g1, g2)
            cur = t
            g0 = wp.vec4(0.0)
            g1 = wp.vec4(0.0)
            g2 = wp.vec4(0.0)
        g = grad_rast[b, y, x]
        if t >= 0 and (g[0] != 0.0 or g[1] != 0.0 or g[2] != 0.0):
            idx = tri[t]
            q0, q1, q2 = _resolve_adjoint(
                x, y, fw, fh, pos[b, idx[0]], pos[b, idx[1]], pos[b, idx[2]], g
            )
            g0 += q0
            g1 += q1
            g2 += q2
    if cur >= 0:
        _flush_vertex_grads(grad_pos, b, tri[cur], g0, g1, g2)


# --------------------------------------------------------------------------------------------
# Interpolation


@wp.kernel
def interpolate_batched(
    attr: wp.array3d(dtype=float),
    rast: wp.array3d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    out: wp.array4d(dtype=float),
):
    """out[b, y, x, c] = u a0 + v a1 + (1 - u - v) a2 for per-view attributes attr[b, v, c];
    zero for background. Launch dim (B, H, W, C)."""
    b, y, x, c = wp.tid()
    r = rast[b, y, x]
    t = int(r[3]) - 1
    value = wp.float32(0.0)
    if t >= 0:
        idx = tri[t]
        value = (
            r[0] * attr[b, idx[0], c]
            + r[1] * attr[b, idx[1], c]
            + (1.0 - r[0] - r[1]) * attr[b, idx[2], c]
        )
    out[b, y, x, c] = value


@wp.kernel
def interpolate_shared(
    attr: wp.array2d(dtype=float),
    rast: wp.array3d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    out: wp.array4d(dtype=float),
):
    """As interpolate_batched for attributes attr[v, c] shared by all views."""
    b, y, x, c = wp.tid()
    r = rast[b, y, x]
    t = int(r[3]) - 1
    value = wp.float32(0.0)
    if t >= 0:
        idx = tri[t]
        value = (
            r[0] * attr[idx[0], c] + r[1] * attr[idx[1], c] + (1.0 - r[0] - r[1]) * attr[idx[2], c]
        )
    out[b, y, x, c] = value


@wp.func
def _flush_attr_grads(
    grad_attr: wp.array3d(dtype=float), b: int, idx: wp.vec3i, c: int, a0: float, a1: float,
    a2: float
):
    wp.atomic_add(grad_attr, b, idx[0], c, a0)
    wp.atomic_add(grad_attr, b, idx[1], c, a1)
    wp.atomic_add(grad_attr, b, idx[2], c, a2)


@wp.kernel(enable_backward=False)
def interpolate_backward_attr(
    rast: wp.array3d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    grad_out: wp.array4d(dtype=float),
    run: int,
    grad_attr: wp.array3d(dtype=float),
):
    """grad_attr += d loss / d attr of interpolate_batched (attr [B, V, C]) or of
    interpolate_shared (pass its gradient [V, C] as a [1, V, C] view).

    As resolve_pixels_backward, thread (b, y, s, c) walks a run of ``run`` pixels of row y and
    adds each triangle's summed attribute gradient to its vertices once per run (the per-pixel
    atomics of an automatic adjoint serialise on shared vertices: on attributes shared by all
    views, every view's pixels add to the same few entries). Launch dim
    (B, H, ceil(W / run), C).
    """
    b, y, s, c = wp.tid()
    width = rast.shape[2]
    ab = wp.min(b, grad_attr.shape[0] - 1)
    cur = wp.int32(-1)
    a0 = wp.float32(0.0)
    a1 = wp.float32(0.0)
    a2 = wp.float32(0.0)
    for x in range(s * run, wp.min(s * run + run, width)):
        r = rast[b, y, x]
        t = int(r[3]) - 1
        if t != cur:
            if cur >= 0:
                _flush_attr_grads(grad_attr, ab, tri[cur], c, a0, a1, a2)
            cur = t
            a0 = wp.float32(0.0)
            a1 = wp.float32(0.0)
            a2 = wp.float32(0.0)
        go = grad_out[b, y, x, c]
        if t >= 0:
            a0 += r[0] * go
            a1 += r[1] * go
            a2 += (1.0 - r[0] - r[1]) * go
    if cur >= 0:
        _flush_attr_grads(grad_attr, ab, tri[cur], c, a0, a1, a2)


@wp.kernel(enable_backward=False)
def interpolate_backward_barycentrics(
    attr: wp.array3d(dtype=float),
    rast: wp.array3d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    grad_out: wp.array4d(dtype=float),
    grad_rast: wp.array3d(dtype=wp.vec4),
):
    """grad_rast[..., :2] += d loss / d (u, v) of interpolate (attr [B, V, C], or a shared
    [V, C] as a [1, V, C] view), summed over the channels in one thread per pixel.

    Each pixel has one writer, so the add is a plain read-modify-write: a thread per channel
    would need an atomic per channel and pixel, which at 4 x 1024² was most of the
    interpolation adjoint's time on an H100. Launch dim (B, H, W).
    """
    b, y, x = wp.tid()
    r = rast[b, y, x]
    t = int(r[3]) - 1
    if t >= 0:
        ab = wp.min(b, attr.shape[0] - 1)
        idx = tri[t]
        du = wp.float32(0.0)
        dv = wp.float32(0.0)
        for c in range(attr.shape[2]):
            go = grad_out[b, y, x, c]
            v2 = attr[ab, idx[2], c]
            du += go * (attr[ab, idx[0], c] - v2)
            dv += go * (attr[ab, idx[1], c] - v2)
        grad_rast[b, y, x] = grad_rast[b, y, x] + wp.vec4(du, dv, 0.0, 0.0)


# --------------------------------------------------------------------------------------------
# Texture


@wp.func
def _texel_index(i: int, n: int, mode: int) -> int:
    if mode == WRAP_REPEAT:
        return ((i % n) + n) % n
    return wp.clamp(i, 0, n - 1)


@wp.kernel
def texture_bilinear(
    tex: wp.array3d(dtype=float),
    uv: wp.array4d(dtype=float),
    mode: int,
    out: wp.array4d(dtype=float),
):
    """Bilinear lookup of a texture tex[row, col, c] (row 0 = the image's top) at uv[b, y, x,
    0:2] in the OBJ / Blender convention: u runs along columns, v up from the image's bottom
    (v = 0 at the last row), so texel (i, j) is centred at ((j + 0.5) / W, 1 - (i + 0.5) / H).
    ``mode``: WRAP_CLAMP (edge texels extend outwards) or WRAP_REPEAT (periodic).
    Differentiable with respect to the texels and to uv. Launch dim (B, H, W, C)."""
    b, y, x, c = wp.tid()
    th = tex.shape[0]
    tw = tex.shape[1]
    u = uv[b, y, x, 0]
    v = uv[b, y, x, 1]
    if mode == WRAP_REPEAT:
        u = u - wp.floor(u)
        v = v - wp.floor(v)
    # Clamping the coordinate keeps the integer conversion defined; outside [-1, n] both taps
    # land on the edge texel under clamp mode, so the value (and its gradient) is unchanged.
    fx = wp.clamp(u * float(tw) - 0.5, -1.0, float(tw))
    fy = wp.clamp((1.0 - v) * float(th) - 0.5, -1.0, float(th))  # v up, rows down
    x0f = wp.floor(fx)
    y0f = wp.floor(fy)
    ax = fx - x0f
    ay = fy - y0f
    ix = int(x0f)
    iy = int(y0f)
    c0 = _texel_index(ix, tw, mode)
    c1 = _texel_index(ix + 1, tw, mode)
    r0 = _texel_index(iy, th, mode)
    r1 = _texel_index(iy + 1, th, mode)
    top = (1.0 - ax) * tex[r0, c0, c] + ax * tex[r0, c1, c]
    bottom = (1.0 - ax) * tex[r1, c0, c] + ax * tex[r1, c1, c]
    out[b, y, x, c] = (1.0 - ay) * top + ay * bottom


# --------------------------------------------------------------------------------------------
# Antialias


@wp.func
def _pixel_xy(p: wp.vec4, fw: float, fh: float) -> wp.vec2:
    return wp.vec2((p[0] / p[3] + 1.0) * 0.5 * fw, (1.0 - p[1] / p[3]) * 0.5 * fh)


@wp.func
def _signed_area(a: wp.vec2, b: wp.vec2, c: wp.vec2) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])


@wp.func
def _same_sign(a: float, b: float) -> bool:
    return (a < 0.0) == (b < 0.0)


@wp.func
def _swap_xy(p: wp.vec2, d: int) -> wp.vec2:
    if d == 1:
        return wp.vec2(p[1], p[0])
    return p


@wp.func
def _tri_frame(
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    b: int,
    t: int,
    org: wp.vec2,
    fw: float,
    fh: float,
    d: int,
):
    """Pixel-space vertices of triangle t relative to ``org``, x/y swapped for vertical pairs
    (so the pair's segment runs along +x); ok is False when a vertex is not in front of the eye."""
    idx = tri[t]
    q0 = pos[b, idx[0]]
    q1 = pos[b, idx[1]]
    q2 = pos[b, idx[2]]
    ok = q0[3] > 0.0 and q1[3] > 0.0 and q2[3] > 0.0
    v0 = _swap_xy(_pixel_xy(q0, fw, fh) - org, d)
    v1 = _swap_xy(_pixel_xy(q1, fw, fh) - org, d)
    v2 = _swap_xy(_pixel_xy(q2, fw, fh) - org, d)
    return v0, v1, v2, ok


@wp.func
def _edge_ends(v0: wp.vec2, v1: wp.vec2, v2: wp.vec2, k: int):
    """Endpoints of edge k (opposite vertex k: from vertex k+1 to vertex k+2)."""
    if k == 1:
        return v2, v0
    if k == 2:
        return v0, v1
    return v1, v2


@wp.func
def _exit_edge(v0: wp.vec2, v1: wp.vec2, v2: wp.vec2, ds: float, skip: int):
    """The edge where the ray from the origin along ds * x leaves the triangle: of the edges
    crossing the x axis (other than ``skip``), the one with the farthest crossing ``ds * x_c``.
    Returns (edge, crossing); edge -1 if none crosses."""
    best = wp.float32(-1.0e30)
    best_k = wp.int32(-1)
    for k in range(3):
        if k != skip:
            a, c = _edge_ends(v0, v1, v2, k)
            if (a[1] < 0.0) != (c[1] < 0.0):
                dc = ds * (a[0] * c[1] - a[1] * c[0]) / (c[1] - a[1])
                if dc > best:
                    best = dc
                    best_k = k
    return best_k, best


@wp.func
def _is_silhouette(
    pos: wp.array2d(dtype=wp.vec4),
    wings: wp.array2d(dtype=wp.int32),
    b: int,
    t: int,
    k: int,
    v0: wp.vec2,
    v1: wp.vec2,
    v2: wp.vec2,
    org: wp.vec2,
    fw: float,
    fh: float,
    d: int,
) -> bool:
    """Edge k of t is a silhouette edge when it has no wing (boundary or non-manifold) or the
    wing vertex lies on the same side of the edge as vertex k (the neighbour folds back)."""
    o = wings[t, k]
    if o < 0:
        return True
    w = _swap_xy(_pixel_xy(pos[b, o], fw, fh) - org, d)
    bb = _signed_area(v0, v1, v2)
    if k == 0:
        return _same_sign(_signed_area(w, v1, v2), bb)
    if k == 1:
        return _same_sign(_signed_area(v0, w, v2), bb)
    return _same_sign(_signed_area(v0, v1, w), bb)


@wp.func
def _aa_pair(
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    wings: wp.array2d(dtype=wp.int32),
    rast: wp.array3d(dtype=wp.vec4),
    b: int,
    x: int,
    y: int,
    d: int,
    max_walk: int,
):
    """Analyse the pixel pair (x, y) - (x + 1 - d, y + d) (d = 0: right neighbour, 1: below).

    Returns (alpha, triangle, edge): the pair's pixel 0 gets ``alpha (c1 - c0)`` added when
    alpha > 0, pixel 1 gets it when alpha < 0; alpha = 0 means no silhouette edge crosses the
    segment between the two centres. ``edge`` k is the edge opposite vertex k of ``triangle``.

    As nvdiffrast: the nearer of the two pixels' triangles is followed from its pixel centre
    towards the other centre; where it is left through a silhouette edge (nearly perpendicular
    to the segment, |dy| >= |dx|), alpha = +-(0.5 - crossing). Beyond nvdiffrast, when it is
    left through an interior edge the walk continues into the neighbouring triangle, up to
    ``max_walk`` triangles, so silhouettes of triangles that cover no pixel centre (small or
    foreshortened at the limb) still blend and receive gradients; max_walk = 0 is nvdiffrast.
    """
    height = rast.shape[1]
    width = rast.shape[2]
    x1 = x + 1 - d
    y1 = y + d
    alpha = wp.float32(0.0)
    tsel = wp.int32(-1)
    edge = wp.int32(-1)
    if x1 < width and y1 < height:
        r0 = rast[b, y, x]
        r1 = rast[b, y1, x1]
        t0 = int(r0[3]) - 1
        t1 = int(r1[3]) - 1
        if t0 != t1:
            # The nearer triangle (or the only one) owns the silhouette edge.
            cur = t0
            if t0 < 0 or (t1 >= 0 and r1[2] < r0[2]):
                cur = t1
            ds = 1.0
            org = wp.vec2(float(x) + 0.5, float(y) + 0.5)
            if cur == t1:
                ds = -1.0
                org = wp.vec2(float(x1) + 0.5, float(y1) + 0.5)
            fw = float(width)
            fh = float(height)
            far = t1  # the triangle seen at the segment's other end
            if cur == t1:
                far = t0
            v0, v1, v2, ok = _tri_frame(pos, tri, b, cur, org, fw, fh, d)
            k, dc = _exit_edge(v0, v1, v2, ds, -1)
            step = wp.int32(0)
            while ok and k >= 0 and dc < 1.0 + AA_EPS:
                # Leaving into the far pixel's own triangle: the edge is shared by two visible
                # triangles and is no silhouette (a folded-back neighbour lies wholly on this
                # side of the edge, so it could not cover the far centre beyond it), and any
                # edge of the far triangle beyond its centre belongs to the next pair (walking
                # on, AA_EPS let such an edge blend here too: twice in all). Most pairs that
                # see two triangles end here, unwalked.
                if far >= 0 and wings[cur, 3 + k] == far:
                    break
                if _is_silhouette(pos, wings, b, cur, k, v0, v1, v2, org, fw, fh, d):
                    a, c = _edge_ends(v0, v1, v2, k)
                    # Edges nearer parallel to the segment are handled by the other pair.
                    if wp.abs(c[1] - a[1]) >= wp.abs(c[0] - a[0]) and dc > -AA_EPS:
                        alpha = ds * (0.5 - wp.clamp(dc, 0.0, 1.0))
                        tsel = cur
                        edge = k
                    break
                nb = wings[cur, 3 + k]
                if nb < 0 or step >= max_walk:
                    break
                skip = wp.int32(-1)
                for j in range(3):
                    if wings[nb, 3 + j] == cur:
                        skip = j
                cur = nb
                v0, v1, v2, ok = _tri_frame(pos, tri, b, cur, org, fw, fh, d)
                k, dc = _exit_edge(v0, v1, v2, ds, skip)
                step += 1
    return alpha, tsel, edge


@wp.kernel(enable_backward=False)
def antialias_pairs(
    rast: wp.array3d(dtype=wp.vec4),
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    wings: wp.array2d(dtype=wp.int32),
    max_walk: int,
    alpha: wp.array4d(dtype=float),
    edge_of: wp.array4d(dtype=wp.int32),
):
    """Analyse every pixel pair once (``_aa_pair``): pair d of pixel (x, y) joins it to its right
    (d = 0) or lower (d = 1) neighbour. alpha [B, H, W, 2] as ``_aa_pair``'s; edge_of [B, H, W, 2]
    = 4 * triangle + edge of the silhouette edge where alpha != 0, else -1. wings[t] = (wing
    vertex of edges 0-2, neighbour triangle across edges 0-2), -1 where none.

    The blend and its adjoint read these instead of re-analysing: each pair is walked once per
    forward and backward (a pixel belongs to four pairs). Launch dim (B, H, W)."""
    b, y, x = wp.tid()
    for d in range(2):
        a, tsel, edge = _aa_pair(pos, tri, wings, rast, b, x, y, d, max_walk)
        alpha[b, y, x, d] = a
        code = wp.int32(-1)
        if a != 0.0:
            code = 4 * tsel + edge
        edge_of[b, y, x, d] = code


@wp.kernel(enable_backward=False)
def antialias_forward(
    color: wp.array4d(dtype=float),
    alpha: wp.array4d(dtype=float),
    out: wp.array4d(dtype=float),
):
    """out = color blended across silhouette edges (nvdiffrast's analytic antialias, with the
    walk across neighbouring triangles of ``_aa_pair``), from the pair analysis of
    ``antialias_pairs``: a pair's pixel 0 gets ``alpha (c1 - c0)`` added when alpha > 0, its
    pixel 1 when alpha < 0.

    Each pixel gathers the contributions of the four pairs it belongs to, so the result is
    deterministic and needs no atomics. Launch dim (B, H, W); backward: antialias_backward.
    """
    b, y, x = wp.tid()
    height = color.shape[1]
    width = color.shape[2]
    channels = color.shape[3]
    for c in range(channels):
        out[b, y, x, c] = color[b, y, x, c]
    for j in range(4):
        d = j % 2
        px = x
        py = y
        if j >= 2:  # the pair in which this pixel is pixel 1
            px = x - 1 + d
            py = y - d
        if px >= 0 and py >= 0 and px < width and py < height:
            a = alpha[b, py, px, d]
            if (a > 0.0 and j < 2) or (a < 0.0 and j >= 2):
                qx = px + 1 - d
                qy = py + d
                for c in range(channels):
                    out[b, y, x, c] = out[b, y, x, c] + a * (
                        color[b, qy, qx, c] - color[b, py, px, c]
                    )


@wp.func
def _pixel_to_clip_grad(p: wp.vec4, g: wp.vec2, fw: float, fh: float) -> wp.vec4:
    """Chain a pixel-space gradient (dX, dY) to clip space (x, y, z, w)."""
    iw = 1.0 / p[3]
    gx = g[0] * 0.5 * fw * iw
    gy = -g[1] * 0.5 * fh * iw
    return wp.vec4(gx, gy, 0.0, -(gx * p[0] + gy * p[1]) * iw)


@wp.func
def _pair_target(px: int, py: int, d: int, a: float):
    """The pixel a pair (px, py)-(px + 1 - d, py + d) with alpha ``a`` blends into: its pixel 0
    when a > 0, pixel 1 when a < 0 (``_aa_pair``)."""
    if a < 0.0:
        return px + 1 - d, py + d
    return px, py


@wp.kernel(enable_backward=False)
def antialias_backward(
    color: wp.array4d(dtype=float),
    alpha: wp.array4d(dtype=float),
    edge_of: wp.array4d(dtype=wp.int32),
    pos: wp.array2d(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    grad_out: wp.array4d(dtype=float),
    grad_color: wp.array4d(dtype=float),
    grad_pos: wp.array2d(dtype=wp.vec4),
):
    """Accumulate d loss / d color and d loss / d pos of antialias_forward. Launch dim (B, H, W).

    d loss / d color is gathered per pixel from its four pairs (plain adds, no atomics); each
    pair's edge gradient is computed by the pair's pixel 0. The crossing point of edge (a, c)
    with the pair's axis is x_c = (a_x c_y - a_y c_x) / (c_y - a_y) in the swapped frame,
    alpha = ds / 2 - x_c; the gradient is zero where alpha saturated.
    """
    b, y, x = wp.tid()
    height = color.shape[1]
    width = color.shape[2]
    channels = color.shape[3]
    # d/d color: out[t] += a (color[q] - color[p]) with t the pair's target pixel (p when a > 0,
    # q when a < 0), so color[q] gets a g[t] and color[p] gets -a g[t]. Only this thread
    # writes this pixel's entries: plain adds.
    for c in range(channels):
        grad_color[b, y, x, c] = grad_color[b, y, x, c] + grad_out[b, y, x, c]
    for j in range(4):
        d = j % 2
        px = x
        py = y
        if j >= 2:
            px = x - 1 + d
            py = y - d
        if px >= 0 and py >= 0 and px < width and py < height:
            a = alpha[b, py, px, d]
            if a != 0.0:
                tx, ty = _pair_target(px, py, d, a)
                w = a  # this pixel is the pair's q
                if j < 2:
                    w = -a  # this pixel is the pair's p
                for c in range(channels):
                    grad_color[b, y, x, c] = grad_color[b, y, x, c] + w * grad_out[b, ty, tx, c]
    fw = float(width)
    fh = float(height)
    for d in range(2):
        a = alpha[b, y, x, d]
        if a != 0.0 and wp.abs(a) < 0.5:
            qx = x + 1 - d
            qy = y + d
            tx, ty = _pair_target(x, y, d, a)
            dd = wp.float32(0.0)
            for c in range(channels):
                dd += grad_out[b, ty, tx, c] * (color[b, qy, qx, c] - color[b, y, x, c])
            if dd != 0.0:
                code = edge_of[b, y, x, d]
                idx = tri[code // 4]
                edge = code % 4
                # Edge k runs from vertex k+1 to k+2 (branches keep idx out of local memory).
                ia = idx[1]
                ic = idx[2]
                if edge == 1:
                    ia = idx[2]
                    ic = idx[0]
                elif edge == 2:
                    ia = idx[0]
                    ic = idx[1]
                pa = pos[b, ia]
                pc = pos[b, ic]
                # Both centres lie on the frame's axis, so either may serve as the origin.
                org = wp.vec2(float(x) + 0.5, float(y) + 0.5)
                aa = _swap_xy(_pixel_xy(pa, fw, fh) - org, d)
                c2 = _swap_xy(_pixel_xy(pc, fw, fh) - org, d)
                dy = c2[1] - aa[1]
                xc = (aa[0] * c2[1] - aa[1] * c2[0]) / dy
                # d loss / d x_c = -dd; derivatives of x_c in the swapped frame.
                gs = -dd / dy
                ga = _swap_xy(wp.vec2(gs * c2[1], gs * (xc - c2[0])), d)
                gc = _swap_xy(wp.vec2(-gs * aa[1], gs * (aa[0] - xc)), d)
                wp.atomic_add(grad_pos, b, ia, _pixel_to_clip_grad(pa, ga, fw, fh))
                wp.atomic_add(grad_pos, b, ic, _pixel_to_clip_grad(pc, gc, fw, fh))


# --------------------------------------------------------------------------------------------
# Validation


@wp.kernel(enable_backward=False)
def count_nonfinite_vec4(values: wp.array2d(dtype=wp.vec4), count: wp.array(dtype=wp.int32)):
    """count[0] += number of entries with a non-finite component. Launch dim values.shape."""
    i, j = wp.tid()
    p = values[i, j]
    if not (wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2]) and wp.isfinite(p[3])):
        wp.atomic_add(count, 0, 1)
