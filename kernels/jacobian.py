"""Per-face gradient operator of a triangle mesh and its area-weighted transpose.

Notation (libigl / NJF): for face f with corners (i0, i1, i2), ``g_k`` is the gradient of the
piecewise-linear hat function of corner k on f (a vector in the face's plane), ``dA_f`` twice the
face area. Then

* the Jacobian of vertex positions X over the face is ``J_f = sum_k X[i_k] g_k^T`` (3x3,
  ``J[c, d] = dX_c / dp_d``; at rest ``J_f = I - n n^T``), and
* the divergence (the Poisson right-hand side ``∇ᵀ A H`` with ``A = diag(dA)``) accumulates
  ``dA_f H_f g_k`` into vertex ``i_k``.

The per-face hat gradients are stored as the rows of a 3x3 matrix ``G_f`` so that
``J_f = X_fᵀ G_f`` where ``X_f`` stacks the three corner positions as rows.

All kernels are generic over float32/float64 (``vec3f``/``vec3d``, ``mat33f``/``mat33d``) and
differentiable on a ``wp.Tape`` with respect to their vertex or per-face matrix inputs.
"""

from typing import Any

import warp as wp


@wp.kernel
def face_hat_gradients(
    x: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    grads: wp.array(dtype=Any),
    double_area: wp.array(dtype=Any),
):
    """grads[f] rows = hat-function gradients g0, g1, g2; double_area[f] = |(p1-p0) x (p2-p0)|."""
    f = wp.tid()
    idx = faces[f]
    p0 = x[idx[0]]
    p1 = x[idx[1]]
    p2 = x[idx[2]]
    n = wp.cross(p1 - p0, p2 - p0)
    da = wp.length(n)
    # g_k = (n̂ x e_k) / dA with e_k the edge opposite corner k, oriented along the winding.
    s = n / (da * da)
    g0 = wp.cross(s, p2 - p1)
    g1 = wp.cross(s, p0 - p2)
    g2 = wp.cross(s, p1 - p0)
    grads[f] = type(grads[f])(g0[0], g0[1], g0[2], g1[0], g1[1], g1[2], g2[0], g2[1], g2[2])
    double_area[f] = da


@wp.kernel
def face_jacobians(
    x: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    grads: wp.array(dtype=Any),
    jacobians: wp.array(dtype=Any),
):
    """jacobians[f] = sum_k x[i_k] g_k^T  (3x3 per face)."""
    f = wp.tid()
    idx = faces[f]
    g = grads[f]
    jacobians[f] = (
        wp.outer(x[idx[0]], g[0]) + wp.outer(x[idx[1]], g[1]) + wp.outer(x[idx[2]], g[2])
    )


@wp.kernel
def face_divergence(
    h: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    grads: wp.array(dtype=Any),
    double_area: wp.array(dtype=Any),
    rhs: wp.array(dtype=Any),
):
    """rhs[i_k] += dA_f H_f g_k: the Poisson right-hand side ∇ᵀ A H (rhs must start at zero)."""
    f = wp.tid()
    idx = faces[f]
    g = grads[f]
    ah = double_area[f] * h[f]
    wp.atomic_add(rhs, idx[0], ah * g[0])
    wp.atomic_add(rhs, idx[1], ah * g[1])
    wp.atomic_add(rhs, idx[2], ah * g[2])


@wp.kernel
def scale_rows_anisotropic(
    j: wp.array(dtype=Any),
    w: wp.array(dtype=Any),
    h: wp.array(dtype=Any),
):
    """h[f] = diag(w[f]) j[f]: the paper's vector field H = W J (w[f] a 3-vector)."""
    f = wp.tid()
    m = j[f]
    s = w[f]
    h[f] = type(m)(
        s[0] * m[0, 0], s[0] * m[0, 1], s[0] * m[0, 2],
        s[1] * m[1, 0], s[1] * m[1, 1], s[1] * m[1, 2],
        s[2] * m[2, 0], s[2] * m[2, 1], s[2] * m[2, 2],
    )


@wp.kernel
def scale_isotropic(
    j: wp.array(dtype=Any),
    s: wp.array(dtype=Any),
    h: wp.array(dtype=Any),
):
    """h[f] = s[f] j[f]: the isotropic scalar field S (one scale per face)."""
    f = wp.tid()
    h[f] = s[f] * j[f]


@wp.kernel
def laplacian_triplets(
    faces: wp.array(dtype=wp.vec3i),
    grads: wp.array(dtype=Any),
    double_area: wp.array(dtype=Any),
    rows: wp.array(dtype=wp.int32),
    cols: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
):
    """The 9 entries face f adds to L = ∇ᵀ A ∇ (= -2 x libigl's cotmatrix): dA_f g_a · g_b."""
    f = wp.tid()
    idx = faces[f]
    g = grads[f]
    da = double_area[f]
    for a in range(3):
        for b in range(3):
            k = f * 9 + a * 3 + b
            rows[k] = idx[a]
            cols[k] = idx[b]
            values[k] = da * wp.dot(g[a], g[b])
