"""Conjugate-gradient kernels for ``L X = B`` with a scalar CSR matrix L (symmetric positive
definite after pinning) and three right-hand-side columns solved together (X, B are ``[n]``
arrays of 3-vectors; the three columns run as three independent CGs in lockstep, each with its
own step sizes).

Scalars live on the device in per-iteration history arrays (``rz[k]``, ``pap[k]``, ``rr[k]``,
all 3-vectors, one component per column), so an iteration never reads anything back to the host:
a fixed number of iterations can be captured in a CUDA graph. A column whose squared residual
``rr`` has fallen below ``tol2 * bb`` stops moving (its step is zero), so running extra
iterations is harmless.

With the dense inverse M of L (small meshes on a GPU) the solve is iterative refinement instead,
``x += M (b - L x)`` (``residual``, ``dense_symmetric_matvec``, ``add_correction``; residual and
correction summed in float64), and one step from a warm start is usually enough.

These kernels are not meant to be differentiated by the tape: the solve has an explicit adjoint
(a second solve with the incoming gradient; L is symmetric), see ``hew.geometry.deform``.

The pinning and component-mean kernels handle the Laplacian's null space (one constant per
connected component): one vertex per component is pinned to make L definite, then each
component's mean is moved to a prescribed centroid. Those two are differentiable on a tape.
"""

from typing import Any

import warp as wp


@wp.func
def _cw_div_guarded(a: Any, b: Any, active: Any):
    # Component-wise a / b where b != 0 and the column is still active, else 0.
    zero = type(a[0])(0.0)
    r = type(a)()
    for c in range(3):
        if b[c] != zero and active[c] != zero:
            r[c] = a[c] / b[c]
    return r


@wp.func
def block_atomic_add(dest: wp.array(dtype=Any), k: int, value: Any, lane: int):
    """dest[k] += the sum of ``value`` over the thread block: one atomic per block, not one per
    thread (atomics to one address serialise; n of them cost more than the kernel's own work).

    Every thread of the block must call it (threads past the end pass a zero value), so kernels
    that use it are launched with ``dim`` padded to a multiple of ``block_dim``; ``lane`` is
    ``wp.tid() % wp.block_dim()``. On the CPU a block is one thread, which reduces to the plain
    atomic."""
    s = wp.tile_sum(wp.tile(value, preserve_type=True))
    if lane == 0:
        wp.atomic_add(dest, k, s[0])


@wp.kernel
def csr_pin_rows_cols(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    pinned: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
):
    """Replace row and column p of each pinned vertex by the identity's (keeps L symmetric)."""
    i = wp.tid()
    for k in range(offsets[i], offsets[i + 1]):
        j = columns[k]
        if pinned[i] != 0 or pinned[j] != 0:
            if i == j:
                values[k] = type(values[k])(1.0)
            else:
                values[k] = type(values[k])(0.0)


@wp.kernel
def csr_diagonal_inverse(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    inv_diag: wp.array(dtype=Any),
):
    """Jacobi preconditioner: inv_diag[i] = 1 / L_ii."""
    i = wp.tid()
    for k in range(offsets[i], offsets[i + 1]):
        if columns[k] == i:
            inv_diag[i] = type(values[k])(1.0) / values[k]


@wp.kernel
def mask_pinned(b: wp.array(dtype=Any), pinned: wp.array(dtype=wp.int32), out: wp.array(dtype=Any)):
    """out = b with the pinned rows set to zero (their solution value is fixed at zero)."""
    i = wp.tid()
    if pinned[i] != 0:
        out[i] = type(b[i])()
    else:
        out[i] = b[i]


@wp.kernel
def component_sums(
    x: wp.array(dtype=Any), component: wp.array(dtype=wp.int32), sums: wp.array(dtype=Any)
):
    """sums[c] += x[i] over the vertices i of component c (sums must start at zero)."""
    i = wp.tid()
    wp.atomic_add(sums, component[i], x[i])


@wp.kernel
def shift_components(
    x: wp.array(dtype=Any),
    component: wp.array(dtype=wp.int32),
    sums: wp.array(dtype=Any),
    inv_count: wp.array(dtype=Any),
    centroids: wp.array(dtype=Any),
    out: wp.array(dtype=Any),
):
    """out[i] = x[i] - mean_c(x) + centroids[c]: component c's vertex mean becomes centroids[c]."""
    i = wp.tid()
    c = component[i]
    out[i] = x[i] - sums[c] * inv_count[c] + centroids[c]


@wp.kernel
def squared_norms(b: wp.array(dtype=Any), bb: wp.array(dtype=Any)):
    """bb[0] += b·b per column (bb must start at zero). Padded launch (block_atomic_add)."""
    i = wp.tid()
    bi = type(b[0])()
    if i < b.shape[0]:
        bi = b[i]
    block_atomic_add(bb, 0, wp.cw_mul(bi, bi), i % wp.block_dim())


@wp.func
def _nonzero_columns(norms: Any, like: Any):
    """1 in each column whose squared norm (``norms``, a 3-vector) is nonzero, else 0, as a
    3-vector of ``like``'s type: the mask that zeroes the columns with b = 0."""
    keep = type(like)()
    for c in range(3):
        if norms[c] != type(norms[0])(0.0):
            keep[c] = type(like[0])(1.0)
    return keep


@wp.func
def _warm_residual(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    b: wp.array(dtype=Any),
    bb: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    i: int,
    acc: Any,
):
    """Row i of r = b - L x, summed in the type of ``acc`` (a zero 3-vector), returned in x's.

    Columns with b = 0 (bb from ``squared_norms``) have the exact solution 0: their x is
    zeroed, so a stale warm start cannot leak through (the adjoint of a zero gradient is zero).
    Reading x[j] masked makes the write to x[i] race-free (every reader sees the same value)."""
    keep = _nonzero_columns(bb[0], x[i])
    ax = acc
    for e in range(offsets[i], offsets[i + 1]):
        ax += type(acc[0])(values[e]) * type(acc)(wp.cw_mul(keep, x[columns[e]]))
    x[i] = wp.cw_mul(keep, x[i])
    return type(x[i])(type(acc)(b[i]) - ax)


@wp.kernel
def cg_init(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    inv_diag: wp.array(dtype=Any),
    b: wp.array(dtype=Any),
    bb: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    r: wp.array(dtype=Any),
    z: wp.array(dtype=Any),
    p: wp.array(dtype=Any),
    rz: wp.array(dtype=Any),
    rr: wp.array(dtype=Any),
):
    """r = b - L x (x is the warm start; see _warm_residual), z = D⁻¹ r (Jacobi), p = z;
    rz[0] = r·z, rr[0] = r·r. Padded launch (block_atomic_add)."""
    i = wp.tid()
    ri = type(x[0])()
    zi = type(x[0])()
    if i < x.shape[0]:
        ri = _warm_residual(offsets, columns, values, b, bb, x, i, type(x[0])())
        r[i] = ri
        zi = inv_diag[i] * ri
        z[i] = zi
        p[i] = zi
    lane = i % wp.block_dim()
    block_atomic_add(rr, 0, wp.cw_mul(ri, ri), lane)
    block_atomic_add(rz, 0, wp.cw_mul(ri, zi), lane)


@wp.kernel
def cg_matvec(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    p: wp.array(dtype=Any),
    ap: wp.array(dtype=Any),
    pap: wp.array(dtype=Any),
    k: int,
):
    """ap = L p; pap[k] += p·ap. Padded launch (block_atomic_add)."""
    i = wp.tid()
    s = type(p[0])()
    pi = type(p[0])()
    if i < p.shape[0]:
        pi = p[i]
        for e in range(offsets[i], offsets[i + 1]):
            s += values[e] * p[columns[e]]
        ap[i] = s
    block_atomic_add(pap, k, wp.cw_mul(pi, s), i % wp.block_dim())


@wp.kernel
def cg_update(
    inv_diag: wp.array(dtype=Any),
    p: wp.array(dtype=Any),
    ap: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    r: wp.array(dtype=Any),
    z: wp.array(dtype=Any),
    rz: wp.array(dtype=Any),
    pap: wp.array(dtype=Any),
    rr: wp.array(dtype=Any),
    bb: wp.array(dtype=Any),
    tol2: Any,
    k: int,
):
    """alpha = rz[k] / pap[k] per active column; x += alpha p; r -= alpha ap; z = D⁻¹ r;
    rz[k+1] = r·z, rr[k+1] = r·r. A column is active while rr[k] > tol2 * bb. Padded launch
    (block_atomic_add)."""
    i = wp.tid()
    one = type(tol2)(1.0)
    zero = type(tol2)(0.0)
    res = rr[k]
    ref = bb[0]
    active = type(res)()
    for c in range(3):
        if res[c] > tol2 * ref[c]:
            active[c] = one
        else:
            active[c] = zero
    alpha = _cw_div_guarded(rz[k], pap[k], active)
    ri = type(res)()
    zi = type(res)()
    if i < x.shape[0]:
        x[i] = x[i] + wp.cw_mul(alpha, p[i])
        ri = r[i] - wp.cw_mul(alpha, ap[i])
        r[i] = ri
        zi = inv_diag[i] * ri
        z[i] = zi
    lane = i % wp.block_dim()
    block_atomic_add(rr, k + 1, wp.cw_mul(ri, ri), lane)
    block_atomic_add(rz, k + 1, wp.cw_mul(ri, zi), lane)


@wp.kernel
def cg_direction(
    z: wp.array(dtype=Any),
    rz: wp.array(dtype=Any),
    p: wp.array(dtype=Any),
    k: int,
):
    """p = z + beta p with beta = rz[k+1] / rz[k] per column."""
    i = wp.tid()
    old = rz[k]
    new = rz[k + 1]
    beta = type(old)()
    zero = type(old[0])(0.0)
    for c in range(3):
        if old[c] != zero:
            beta[c] = new[c] / old[c]
    p[i] = z[i] + wp.cw_mul(beta, p[i])



@wp.kernel
def residual(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    b: wp.array(dtype=Any),
    bb: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    r: wp.array(dtype=Any),
    rr: wp.array(dtype=Any),
    k: int,
):
    """r = b - L x (as cg_init, zero columns dropped); rr[k] += r·r per column (rr[k] must
    start at zero). Padded launch (block_atomic_add)."""
    i = wp.tid()
    # Summed in float64 whatever the solver's dtype: in float32 the sum's cancellation (b is
    # small against |L| |x|) would otherwise set the refinement's accuracy.
    ri = type(r[0])()
    if i < x.shape[0]:
        ri = _warm_residual(offsets, columns, values, b, bb, x, i, wp.vec3d())
        r[i] = ri
    block_atomic_add(rr, k, wp.cw_mul(ri, ri), i % wp.block_dim())


@wp.kernel
def dense_symmetric_matvec(
    m: wp.array2d(dtype=Any),
    r: wp.array(dtype=Any),
    chunk: int,
    z: wp.array(dtype=Any),
):
    """z += M r for a symmetric ``[n, n]`` matrix M stored as ``[n, ceil(n / 4)]`` 4-vectors
    (row j holds M[j, 4g : 4g + 4] in entry g, zero-padded), summed in float64.

    Thread (c, g) sums M[j, 4g + q] r[j] over the rows j of chunk c (M symmetric, so this is
    row 4g + q of M r) and adds the four results to z with atomics. g varies fastest across
    threads, so a warp reads 32 consecutive 4-vectors of one row: coalesced, four values per
    load. Launch dim (ceil(n / chunk), ceil(n / 4))."""
    c, g = wp.tid()
    n = r.shape[0]
    j0 = c * chunk
    j1 = wp.min(j0 + chunk, n)
    s0 = wp.vec3d()
    s1 = wp.vec3d()
    s2 = wp.vec3d()
    s3 = wp.vec3d()
    for j in range(j0, j1):
        w = m[j, g]
        rj = wp.vec3d(r[j])
        s0 += wp.float64(w[0]) * rj
        s1 += wp.float64(w[1]) * rj
        s2 += wp.float64(w[2]) * rj
        s3 += wp.float64(w[3]) * rj
    i = 4 * g
    wp.atomic_add(z, i, type(z[0])(s0))
    if i + 1 < n:
        wp.atomic_add(z, i + 1, type(z[0])(s1))
    if i + 2 < n:
        wp.atomic_add(z, i + 2, type(z[0])(s2))
    if i + 3 < n:
        wp.atomic_add(z, i + 3, type(z[0])(s3))


@wp.kernel
def add_correction(z: wp.array(dtype=wp.vec3d), x: wp.array(dtype=Any)):
    """x += z (z in float64, x in the solver's dtype)."""
    i = wp.tid()
    x[i] = x[i] + type(x[i])(z[i])


@wp.kernel
def lu_refinement_step(
    offsets: wp.array(dtype=wp.int32),
    columns: wp.array(dtype=wp.int32),
    values: wp.array(dtype=Any),
    b: wp.array(dtype=Any),
    x: wp.array(dtype=Any),
    perm_r: wp.array(dtype=wp.int32),
    perm_c: wp.array(dtype=wp.int32),
    l_offsets: wp.array(dtype=wp.int32),
    l_columns: wp.array(dtype=wp.int32),
    l_values: wp.array(dtype=wp.float64),
    u_offsets: wp.array(dtype=wp.int32),
    u_columns: wp.array(dtype=wp.int32),
    u_values: wp.array(dtype=wp.float64),
    u_inv_diagonal: wp.array(dtype=wp.float64),
    values64: wp.array(dtype=wp.float64),
    xd: wp.array(dtype=wp.vec3d),
    y: wp.array(dtype=wp.vec3d),
    bb: wp.array(dtype=Any),
    rr: wp.array(dtype=Any),
    k: int,
    mode: int,
):
    """One step of iterative refinement ``x += A⁻¹ (b - A x)`` with a sparse factorisation
    ``Pr A Pc = L U`` (SuperLU's), for the three columns at once, in one thread: launch with
    dim 1.

    ``mode`` 0 and 1 set bb[0] = b·b and rr[k] = r·r per column for r = b - A x (columns with
    b = 0 get x = 0, as in ``_warm_residual``); mode 1 then solves ``L U w = Pr r``: forward
    substitution with the unit lower triangle (its strictly-lower CSR), backward substitution
    with U (its strictly-upper CSR and inverse diagonal), and adds ``Pc w`` to x. Mode 2 is
    the step from x = 0, where r = b: it only substitutes (x = A⁻¹ b; bb and rr untouched),
    which is the whole solve with an exact factor.
    Sums in float64 whatever the solver's dtype: ``values64`` is A's values in float64, xd and
    y are ``[n]`` float64 workspaces.

    Substitution is sequential. This is the CPU's solver: Warp runs a CPU launch on one core
    anyway, and one launch costs less there than the several of a parallel step. On a GPU one
    thread walking the factor is far slower than CG."""
    # The loops walk the CSR arrays with one running index (while, not range per row): about
    # 1.4x faster on the CPU than per-row ranges over scalar components (5k-vertex factor).
    n = b.shape[0]
    if mode == 2:
        for i in range(n):
            y[perm_r[i]] = wp.vec3d(b[i])
            xd[i] = wp.vec3d()
    else:
        b2 = wp.vec3d()
        for i in range(n):
            bi = wp.vec3d(b[i])
            b2 += wp.cw_mul(bi, bi)
        keep = _nonzero_columns(b2, b2)
        bb[0] = type(bb[0])(b2)
        for i in range(n):
            xd[i] = wp.cw_mul(keep, wp.vec3d(x[i]))
        r2 = wp.vec3d()
        e = wp.int32(0)
        for i in range(n):
            ri = wp.vec3d(b[i])
            e1 = offsets[i + 1]
            while e < e1:
                ri -= values64[e] * xd[columns[e]]
                e += 1
            r2 += wp.cw_mul(ri, ri)
            y[perm_r[i]] = ri
        rr[k] = type(rr[0])(r2)
        if mode == 0:
            for i in range(n):
                x[i] = type(x[0])(xd[i])
            return
    e = wp.int32(0)
    for i in range(n):
        s = y[i]
        e1 = l_offsets[i + 1]
        while e < e1:
            s -= l_values[e] * y[l_columns[e]]
            e += 1
        y[i] = s
    e = u_offsets[n] - 1
    row = n - 1
    while row >= 0:
        s = y[row]
        e0 = u_offsets[row]
        while e >= e0:
            s -= u_values[e] * y[u_columns[e]]
            e -= 1
        y[row] = u_inv_diagonal[row] * s
        row -= 1
    for i in range(n):
        x[i] = type(x[0])(xd[i] + y[perm_c[i]])
