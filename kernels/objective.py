"""Kernels of one geometry iteration's objective, all on Warp arrays so the whole iteration can
be recorded on a ``wp.Tape`` and captured in a CUDA graph (``hew.bench``):

- vertex normals of the deformed mesh as a render attribute ``(n, 1)`` (the ones channel
  interpolates and antialiases into the opacity);
- the landmark and symmetry regularizers (per landmark / per mirror pair, atomically summed);
- the image terms: a fixed guidance gradient dotted with the normal image (a stand-in for the
  score-distillation gradient) and the opacity loss, reduced with block tiles (one atomic per
  block: a million per-pixel atomics on one address would serialise), with a hand-written
  adjoint kernel (per pixel, no atomics).

Conventions: images are ``[B, H, W, 4]`` float32 (normal xyz, opacity), ``terms`` is a float32
array of named loss terms (indices below) summed into the scalar loss by ``sum_terms``.
"""

import warp as wp

TERM_GUIDANCE = wp.constant(0)
TERM_OPACITY = wp.constant(1)
TERM_LANDMARK = wp.constant(2)
TERM_SYMMETRY = wp.constant(3)
NUM_TERMS = 4


# --------------------------------------------------------------------------------------------
# Vertex normals


@wp.kernel
def accumulate_face_normals(
    x: wp.array(dtype=wp.vec3),
    faces: wp.array(dtype=wp.vec3i),
    normal_sums: wp.array(dtype=wp.vec3),
):
    """normal_sums[v] += (x1 - x0) x (x2 - x0) over the faces at v (length = twice the area:
    area weighting). normal_sums must start at zero. Launch dim F."""
    f = wp.tid()
    idx = faces[f]
    a = x[idx[0]]
    n = wp.cross(x[idx[1]] - a, x[idx[2]] - a)
    wp.atomic_add(normal_sums, idx[0], n)
    wp.atomic_add(normal_sums, idx[1], n)
    wp.atomic_add(normal_sums, idx[2], n)


@wp.kernel
def normal_attributes(
    normal_sums: wp.array(dtype=wp.vec3),
    attr: wp.array2d(dtype=float),
):
    """attr[v] = (n / max(|n|, 1e-20), 1): unit normal and a ones channel [V, 4]. Launch dim V."""
    v = wp.tid()
    n = normal_sums[v]
    s = 1.0 / wp.max(wp.length(n), 1.0e-20)
    attr[v, 0] = n[0] * s
    attr[v, 1] = n[1] * s
    attr[v, 2] = n[2] * s
    attr[v, 3] = 1.0


# --------------------------------------------------------------------------------------------
# Regularizers on vertices


@wp.kernel
def landmark_points(
    x: wp.array(dtype=wp.vec3),
    vertex_ids: wp.array2d(dtype=wp.int32),
    weights: wp.array2d(dtype=float),
    points: wp.array(dtype=wp.vec3),
):
    """points[l] += weights[l, k] x[vertex_ids[l, k]]: landmarks as fixed vertex combinations
    (points must start at zero). Launch dim (L, K)."""
    lm, k = wp.tid()
    wp.atomic_add(points, lm, weights[lm, k] * x[vertex_ids[lm, k]])


@wp.kernel
def landmark_term(
    points: wp.array(dtype=wp.vec3),
    reference: wp.array(dtype=wp.vec3),
    scale: float,
    terms: wp.array(dtype=float),
):
    """terms[LANDMARK] += scale |points[l] - reference[l]|² (scale = λ / L). Launch dim L."""
    lm = wp.tid()
    d = points[lm] - reference[lm]
    wp.atomic_add(terms, TERM_LANDMARK, scale * wp.dot(d, d))


@wp.kernel
def symmetry_term(
    x: wp.array(dtype=wp.vec3),
    vertex: wp.array(dtype=wp.int32),
    mirror: wp.array(dtype=wp.int32),
    sign: wp.vec3,
    shift: wp.vec3,
    scale: float,
    terms: wp.array(dtype=float),
):
    """terms[SYMMETRY] += scale |x[v] - (sign * x[mirror(v)] + shift)|² over the mirror pairs
    (sign and shift reflect across a coordinate plane; scale = λ / pairs). Launch dim pairs."""
    i = wp.tid()
    y = wp.cw_mul(sign, x[mirror[i]]) + shift
    d = x[vertex[i]] - y
    wp.atomic_add(terms, TERM_SYMMETRY, scale * wp.dot(d, d))


# --------------------------------------------------------------------------------------------
# Image terms (value by block reduction, adjoint by hand)


@wp.kernel(enable_backward=False)
def image_terms(
    image: wp.array4d(dtype=float),
    guidance: wp.array4d(dtype=float),
    reference_opacity: wp.array3d(dtype=float),
    opacity_scale: float,
    pixels_per_thread: int,
    lanes: int,
    terms: wp.array(dtype=float),
):
    """terms[GUIDANCE] += sum guidance[b, y, x, c] image[b, y, x, c] (c < 3) and
    terms[OPACITY] += opacity_scale sum (image[b, y, x, 3] - reference_opacity[b, y, x])².

    Launch with ``wp.launch_tiled(dim=[blocks], block_dim=lanes)`` (``lanes`` = the block width
    the device really uses: 1 on CPU); thread ``lane`` of block ``i`` reads pixels
    ``(i * pixels_per_thread + k) * lanes + lane`` (coalesced) and the block adds one sum."""
    i, lane = wp.tid()
    h = image.shape[1]
    w = image.shape[2]
    n = image.shape[0] * h * w
    g = wp.float32(0.0)
    o = wp.float32(0.0)
    for k in range(pixels_per_thread):
        p = (i * pixels_per_thread + k) * lanes + lane
        if p < n:
            b = p // (h * w)
            r = p - b * h * w
            y = r // w
            xx = r - y * w
            g += (
                guidance[b, y, xx, 0] * image[b, y, xx, 0]
                + guidance[b, y, xx, 1] * image[b, y, xx, 1]
                + guidance[b, y, xx, 2] * image[b, y, xx, 2]
            )
            d = image[b, y, xx, 3] - reference_opacity[b, y, xx]
            o += d * d
    gs = wp.tile_sum(wp.tile(g))
    osum = wp.tile_sum(wp.tile(o * opacity_scale))
    wp.tile_atomic_add(terms, gs, offset=TERM_GUIDANCE)
    wp.tile_atomic_add(terms, osum, offset=TERM_OPACITY)


@wp.kernel(enable_backward=False)
def image_terms_adjoint(
    image: wp.array4d(dtype=float),
    guidance: wp.array4d(dtype=float),
    reference_opacity: wp.array3d(dtype=float),
    opacity_scale: float,
    terms_grad: wp.array(dtype=float),
    image_grad: wp.array4d(dtype=float),
):
    """image_grad += d(terms)/d(image) weighted by terms_grad. Launch dim (B, H, W)."""
    b, y, x = wp.tid()
    gg = terms_grad[TERM_GUIDANCE]
    go = terms_grad[TERM_OPACITY]
    image_grad[b, y, x, 0] += gg * guidance[b, y, x, 0]
    image_grad[b, y, x, 1] += gg * guidance[b, y, x, 1]
    image_grad[b, y, x, 2] += gg * guidance[b, y, x, 2]
    d = image[b, y, x, 3] - reference_opacity[b, y, x]
    image_grad[b, y, x, 3] += go * 2.0 * opacity_scale * d


@wp.kernel
def sum_terms(terms: wp.array(dtype=float), loss: wp.array(dtype=float)):
    """loss[0] = the sum of the NUM_TERMS terms. Launch dim 1."""
    loss[0] = terms[0] + terms[1] + terms[2] + terms[3]
