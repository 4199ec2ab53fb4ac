"""The deformation core against independent references: libigl's operators, scipy's direct
solve of the same constrained system, finite differences and torch/warp gradient checks."""

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
import trimesh
import warp as wp
import warp.autograd

from hew.geometry.deform import deform, jacobians
from hew.geometry.model import DeformModel
from hew.geometry.solvers import SolverCG, SolverCholesky, make_solver
from hew.iteration import GeometryIteration
from hew.mesh.validate import MeshError
from hew_kernels import jacobian as jk


def _closed(rng):
    m = trimesh.creation.icosphere(2)
    V = m.vertices * rng.uniform(0.5, 1.5, 3) + 0.02 * rng.standard_normal(m.vertices.shape)
    return V, m.faces


def _open(rng):
    # A bumpy open patch: a grid with random heights (boundary on all four sides).
    n = 9
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    V = np.stack([u.ravel(), v.ravel(), 0.1 * rng.standard_normal(n * n)], 1)
    V[:, :2] += 0.01 * rng.standard_normal((n * n, 2))
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return V, F


def _multi(rng):
    # Head-and-eyeballs shaped: a big closed surface, two small closed ones, an open patch.
    s = trimesh.creation.icosphere(2)
    e = trimesh.creation.icosphere(1)
    Vo, Fo = _open(rng)
    parts = [(s.vertices * 1.2, s.faces), (e.vertices * 0.2 + [0.4, 0.3, 1.1], e.faces),
             (e.vertices * 0.2 + [-0.4, 0.3, 1.1], e.faces), (Vo + [0, 0, -2.0], Fo)]
    V, F, off = [], [], 0
    for v, f in parts:
        V.append(v + 0.01 * rng.standard_normal(v.shape))
        F.append(f + off)
        off += len(v)
    return np.concatenate(V), np.concatenate(F)


MESHES = {"closed": _closed, "open": _open, "multi": _multi}


@pytest.mark.parametrize("kind", MESHES)
def test_operators_equal_libigl(device, rng, kind):
    V, F = MESHES[kind](rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    G_ref = igl.grad(V, F)
    G = model.gradient_scipy()
    assert abs(G - G_ref).max() <= 1e-10 * abs(G_ref).max()
    C = igl.cotmatrix(V, F)
    L = model.laplacian_scipy()
    assert abs(L + 2 * C).max() <= 1e-10 * abs(C).max()
    da = model.double_area.numpy()
    np.testing.assert_allclose(da, igl.doublearea(V, F), rtol=1e-12)
    # J = ∇X equals igl.grad applied to the coordinates (J[f, c, d] = dX_c/dp_d).
    X = rng.standard_normal(V.shape)
    J = model.jacobians(X)
    GX = (G_ref @ X).reshape(3, len(F), 3)  # [d, f, c]
    np.testing.assert_allclose(J, GX.transpose(1, 2, 0), atol=1e-10 * abs(GX).max())
    # Divergence: ∇ᵀ A H for random H.
    H = rng.standard_normal((len(F), 3, 3))
    h = model.to_mat33(H)
    b = wp.zeros(len(V), dtype=wp.vec3d, device=model.device)
    wp.launch(jk.face_divergence, dim=len(F), inputs=[h, model.faces, model.face_grads,
              model.double_area, b], device=model.device)
    M = sp.diags(np.tile(igl.doublearea(V, F), 3))
    ref = G_ref.T @ M @ H.transpose(2, 0, 1).reshape(3 * len(F), 3)
    np.testing.assert_allclose(b.numpy(), ref, atol=1e-10 * abs(ref).max())


SOLVERS = ["cg", "cg-inverse", "cg-factor", "cholesky"]


def _solver(model, solver: str, **cg):
    """The solver named in SOLVERS ("cg" is Jacobi CG; ``cg`` options go to SolverCG)."""
    if solver == "cholesky":
        return SolverCholesky(model)
    return SolverCG(model, preconditioner=solver[3:] if solver.startswith("cg-") else "jacobi",
                    **cg)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("kind", MESHES)
@pytest.mark.parametrize("dtype,tol", [("float64", 1e-8), ("float32", 1e-4)])
def test_target_jacobians_reproduce_target(device, rng, kind, dtype, tol, solver):
    V, F = MESHES[kind](rng)
    model = DeformModel(V, F, device=device, dtype=dtype)
    s = _solver(model, solver)
    # A target of the same topology: scaled, rotated, moved per component, plus noise.
    R = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    T = (V * rng.uniform(0.7, 1.6, 3)) @ R.T + rng.standard_normal(3)
    T = T + 0.03 * rng.standard_normal(V.shape)
    T = T + 0.5 * rng.standard_normal((model.num_components, 3))[model.component_of_vertex]
    X = model.solve(model.jacobians(T), model.component_centroids(T), s)
    assert np.linalg.norm(X - T) / np.linalg.norm(T) <= tol
    assert s.stats().rel_residual <= (1e-10 if dtype == "float64" else 1e-4)


@pytest.mark.parametrize("preconditioner", ["inverse", "factor"])
def test_float32_refinement_reaches_rounding_level_in_one_step(device, rng, preconditioner):
    """One refinement step from zero with a float64 exact preconditioner (residual and
    correction summed in float64) leaves a float32 solution as good as the exact solution
    rounded to float32."""
    from hew.geometry.deform import divergence

    m = trimesh.creation.icosphere(3)
    V = m.vertices * rng.uniform(0.8, 1.3, 3) + 0.01 * rng.standard_normal(m.vertices.shape)
    model = DeformModel(V, m.faces, device=device, dtype="float32")
    s = SolverCG(model, preconditioner=preconditioner)
    s.set_iterations(max_iters=1, check_every=0)
    H = model.jacobians(V) + 0.1 * rng.standard_normal((len(m.faces), 3, 3))
    b = divergence(model, model.to_mat33(H))
    x = wp.zeros_like(b)
    s.reset_warm_start()
    s.solve(b, x)
    A = sp.csr_matrix((s.values.numpy().astype(np.float64), s.columns.numpy(), s.offsets.numpy()),
                      shape=(s.n, s.n))
    bn = b.numpy().astype(np.float64)
    exact32 = spla.spsolve(A.tocsc(), bn).astype(np.float32).astype(np.float64)
    floor = np.max(np.linalg.norm(A @ exact32 - bn, axis=0) / np.linalg.norm(bn, axis=0))
    assert s.true_residual() <= 2.0 * floor, (s.true_residual(), floor)
    # Fixed mode leaves the result's residual out of the solve; stats() computes it on demand,
    # per solve: an adjoint solve in between must not change the forward's.
    y = wp.zeros_like(b)
    g = wp.array(rng.standard_normal((s.n, 3)), dtype=wp.vec3f, device=s.device)
    s.solve(g, y, "adjoint")
    for which in ("forward", "adjoint"):
        stats = s.stats(which)
        assert stats.iterations == 1
        assert np.isclose(stats.rel_residual, s.true_residual(which), rtol=0.05, atol=1e-7), (
            which, stats.rel_residual, s.true_residual(which))


def _scipy_constrained_solve(V, F, H, comp, centroids):
    """The same system solved directly: min sum_f |f| ||∇_f X - H_f||² subject to each
    component's vertex mean = centroid, via the bordered (KKT) system."""
    G = igl.grad(V, F)
    M = sp.diags(np.tile(igl.doublearea(V, F), 3))
    L = (G.T @ M @ G).tocsc()
    rhs = G.T @ M @ H.transpose(2, 0, 1).reshape(3 * len(F), 3)
    nc = comp.max() + 1
    counts = np.bincount(comp)
    C = sp.csr_matrix((1.0 / counts[comp], (np.arange(len(V)), comp)), shape=(len(V), nc))
    K = sp.bmat([[L, C], [C.T, None]]).tocsc()
    sol = spla.spsolve(K, np.vstack([rhs, centroids]))
    return sol[: len(V)]


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("kind", ["closed", "multi"])
def test_solve_equals_scipy_direct(device, rng, kind, solver):
    V, F = MESHES[kind](rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    H = model.jacobians(V) + 0.3 * rng.standard_normal((len(F), 3, 3))  # not a gradient field
    c = rng.standard_normal((model.num_components, 3))
    X = model.solve(H, c, _solver(model, solver, tol=1e-12))
    ref = _scipy_constrained_solve(V, F, H, model.component_of_vertex, c)
    assert np.linalg.norm(X - ref) / np.linalg.norm(ref) <= 1e-8


def test_factor_refinement_modes_agree_and_keep_zero_columns_zero(device, rng):
    """The sparse-factor preconditioner: fixed mode (one substitution from zero, no read-back)
    and tol mode (residual-checked refinement from a warm start) give the scipy solution; a
    zero right-hand-side column gives exactly zero, whatever the warm start held."""
    V, F = _multi(rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    s = SolverCG(model, preconditioner="factor", tol=1e-12)
    A = sp.csr_matrix((s.values.numpy(), s.columns.numpy(), s.offsets.numpy()), shape=(s.n, s.n))
    bn = rng.standard_normal((s.n, 3))
    ref = spla.spsolve(A.tocsc(), bn)
    b = wp.array(bn, dtype=wp.vec3d, device=s.device)
    x = wp.zeros_like(b)
    s.solve(b, x)  # tol mode, from zero
    np.testing.assert_allclose(x.numpy(), ref, atol=1e-10 * abs(ref).max())
    s.solve(wp.array(bn * 1.01, dtype=wp.vec3d, device=s.device), x)  # warm
    assert s.last_stats["forward"].iterations == 1
    np.testing.assert_allclose(x.numpy(), 1.01 * ref, atol=1e-10 * abs(ref).max())
    assert s.stats().rel_residual <= 1e-12
    s.set_iterations(max_iters=1, check_every=0)
    bz = bn.copy()
    bz[:, 1] = 0.0
    s.solve(wp.array(bz, dtype=wp.vec3d, device=s.device), x)
    assert s.last_stats["forward"] is None or s.last_stats["forward"].iterations == 1
    out = x.numpy()
    assert np.all(out[:, 1] == 0.0)
    np.testing.assert_allclose(out[:, [0, 2]], ref[:, [0, 2]], atol=1e-10 * abs(ref).max())
    assert s.stats().rel_residual <= 1e-12
    assert np.isclose(s.stats().rel_residual, s.true_residual(), rtol=0.05, atol=1e-14)


def test_warm_start_cuts_iterations(device, rng):
    V, F = _closed(rng)
    # An optimisation step changes H a little: the previous solution is a good start.
    model = DeformModel(V, F, device=device, dtype="float64")
    s = SolverCG(model, preconditioner="jacobi", tol=1e-6)
    H = model.jacobians(V) * rng.uniform(0.8, 1.2, (len(F), 3, 1))
    model.solve(H, solver=s)
    cold = s.last_stats["forward"].iterations
    model.solve(H * (1 + 1e-5 * rng.standard_normal((len(F), 3, 1))), solver=s)
    warm = s.last_stats["forward"].iterations
    assert warm <= 0.7 * cold


def test_fixed_iteration_mode_matches_tolerance_mode(device, rng):
    V, F = _closed(rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    tol_mode = SolverCG(model, preconditioner="jacobi")
    H = model.jacobians(V) + 0.2 * rng.standard_normal((len(F), 3, 3))
    ref = model.solve(H, solver=tol_mode)
    iters = tol_mode.last_stats["forward"].iterations
    fixed = SolverCG(model, preconditioner="jacobi", check_every=0, max_iters=iters + 50)
    X = model.solve(H, solver=fixed)
    assert fixed.last_stats["forward"] is None  # nothing was read back
    assert fixed.stats().rel_residual <= 1e-10  # extra iterations froze harmlessly
    np.testing.assert_allclose(X, ref, atol=1e-8 * abs(ref).max())


# -- gradients ------------------------------------------------------------------------------


def test_kernel_gradients_warp_gradcheck(device, rng):
    V, F = _open(rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    dev = model.device
    x = wp.array(rng.standard_normal(V.shape), dtype=wp.vec3d, device=dev, requires_grad=True)
    j = wp.zeros(len(F), dtype=wp.mat33d, device=dev, requires_grad=True)
    kw = {"eps": 1e-6, "atol": 1e-6, "rtol": 1e-6, "device": dev, "show_summary": False}
    assert warp.autograd.gradcheck(jk.face_jacobians, dim=len(F), inputs=[x, model.faces,
                                   model.face_grads], outputs=[j], **kw)
    h = wp.array(rng.standard_normal((len(F), 3, 3)), dtype=wp.mat33d, device=dev,
                 requires_grad=True)
    w = wp.array(rng.uniform(0.5, 2, (len(F), 3)), dtype=wp.vec3d, device=dev,
                 requires_grad=True)
    out = wp.zeros_like(h, requires_grad=True)
    assert warp.autograd.gradcheck(jk.scale_rows_anisotropic, dim=len(F), inputs=[h, w],
                                   outputs=[out], **kw)
    b = wp.zeros(len(V), dtype=wp.vec3d, device=dev, requires_grad=True)
    assert warp.autograd.gradcheck(jk.face_divergence, dim=len(F), inputs=[h, model.faces,
                                   model.face_grads, model.double_area], outputs=[b], **kw)


@pytest.mark.parametrize("solver", SOLVERS)
def test_tape_gradient_of_loss_wrt_w_matches_finite_differences(device, rng, solver):
    V, F = _multi(rng)
    model = DeformModel(V, F, device=device, dtype="float64")
    sol = _solver(model, solver, tol=1e-13)
    dev = model.device
    J = model.jacobians(V)
    W = rng.uniform(0.7, 1.3, (len(F), 3))
    target = rng.standard_normal(V.shape)
    c = model.centroids

    def loss_np(Wn):
        X = model.solve(Wn[:, :, None] * J, c, sol)
        return 0.5 * np.sum((X - target) ** 2 * np.arange(len(V))[:, None] / len(V))

    state = model.state("jw", j=J, w=W, centroids=c)
    w, t = state.w, state.centroids
    tape = wp.Tape()
    with tape:
        x = deform(model, sol, state)
    seed = (x.numpy() - target) * np.arange(len(V))[:, None] / len(V)
    tape.backward(grads={x: wp.array(seed, dtype=wp.vec3d, device=dev)})
    gw = w.grad.numpy()
    for f, d in zip(rng.choice(len(F), 6, replace=False), rng.integers(0, 3, 6), strict=True):
        e = np.zeros_like(W)
        e[f, d] = 1e-6
        fd = (loss_np(W + e) - loss_np(W - e)) / 2e-6
        assert abs(gw[f, d] - fd) <= 1e-6 + 1e-5 * abs(fd)
    # The loss does not change under a common shift of X within a component, but it does
    # depend on the centroids: their gradient is the per-component sum of dL/dX.
    expect = np.zeros_like(c)
    np.add.at(expect, model.component_of_vertex, seed)
    np.testing.assert_allclose(t.grad.numpy(), expect, atol=1e-9)


def test_state_modes_and_optimiser_step(device, rng):
    """Every mode through hew.iteration.GeometryIteration (the torch front of the engine):
    identity at the start, finite gradients on every parameter, a falling loss."""
    V, F = _closed(rng)
    model = DeformModel(V, F, device=device, dtype="float32")
    tdev = wp.device_to_torch(model.device)
    target = torch.tensor(V * rng.uniform(0.8, 1.2, 3), dtype=torch.float32, device=tdev)
    for mode in ("jw", "s", "j", "displacement"):
        solver = None if mode == "displacement" else make_solver(model)
        it = GeometryIteration(
            model, solver, model.state(mode), render=lambda x, cams: {}, views=(None, None),
            terms={"fit": lambda s: ((s.vertices - target) ** 2).mean()},
            optimizer=lambda p: torch.optim.Adam(list(p.values()), lr=0.01))
        np.testing.assert_allclose(it.current_vertices().cpu().numpy(), V, atol=1e-4)
        losses = [float(it.step()["total"]) for _ in range(5)]
        assert losses[-1] < losses[0], mode
        for name, p in it.parameters.items():
            assert torch.isfinite(p.grad).all() and float(p.grad.abs().max()) > 0, (mode, name)


def test_jacobians_warp_api_matches_numpy(device, rng):
    V, F = _open(rng)
    model = DeformModel(V, F, device=device, dtype="float32")
    X = rng.standard_normal(V.shape)
    j = jacobians(model, model.to_vec3(X)).numpy()
    np.testing.assert_allclose(j, model.jacobians(X), rtol=1e-6)


# -- bad input ------------------------------------------------------------------------------


def test_bad_meshes_raise_clear_errors(rng):
    V, F = _closed(rng)
    bad = V.copy()
    bad[7] = np.nan
    with pytest.raises(MeshError, match=r"non-finite|NaN"):
        DeformModel(bad, F, device="cpu")
    with pytest.raises(MeshError, match="outside"):
        DeformModel(V, np.vstack([F, [0, 1, len(V) + 3]]), device="cpu")
    deg = np.vstack([V, V[F[0, 0]]])  # a new vertex on top of an old one -> zero-area face
    with pytest.raises(MeshError, match="degenerate"):
        DeformModel(deg, np.vstack([F, [F[0, 0], F[0, 1], len(V)]]), device="cpu")
    # Three faces on one edge: a fin glued to edge (F[0,0], F[0,1]).
    fin_v = np.vstack([V, V[F[0, 0]] + [0.0, 0.0, 0.5]])
    with pytest.raises(MeshError, match="non-manifold"):
        DeformModel(fin_v, np.vstack([F, [F[0, 0], F[0, 1], len(V)]]), device="cpu")


def test_bad_solver_arguments(rng):
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu")
    with pytest.raises(ValueError, match="one per connected"):
        model.solve(model.jacobians(V), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="mode"):
        model.state("bogus")
    with pytest.raises(ValueError, match="dtype"):
        DeformModel(V, F, device="cpu", dtype="float16")
    with pytest.raises(ValueError, match="solver"):
        make_solver(model, "lu")


def test_inverse_too_big_for_memory_is_refused_before_allocating(rng, monkeypatch):
    """An explicit dense inverse that cannot fit is refused with what it needs and what to use
    instead (at 100k vertices it would be 240 GB), not an out-of-memory crash half-way."""
    import hew.geometry.solvers

    V, F = _closed(rng)
    n = len(V)
    model = DeformModel(V, F, device="cpu")
    monkeypatch.setattr(hew.geometry.solvers, "_free_memory_bytes",
                        lambda device: 3 * n * n * 8 - 1)
    with pytest.raises(ValueError, match=r"dense .* inverse.*preconditioner='jacobi'"):
        SolverCG(model, preconditioner="inverse")
    monkeypatch.setattr(hew.geometry.solvers, "_free_memory_bytes", lambda device: 3 * n * n * 8)
    SolverCG(model, preconditioner="inverse")
