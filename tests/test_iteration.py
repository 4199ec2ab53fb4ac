"""The Model / State / Solver split and the one iteration object against independent
references: scipy's direct solve of the constrained Poisson system, central finite
differences, the current fit step (hew.fit.fit_views), and on CUDA graph replay against eager."""

import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
import trimesh
import warp as wp

from hew import fit
from hew.geometry.deform import DeformationState, deform, deform_backward, deform_recorded
from hew.geometry.model import DeformModel
from hew.geometry.solvers import (
    INVERSE_MAX_BYTES,
    SolverCG,
    SolverCholesky,
    choose_solver,
    make_solver,
)
from hew.iteration import (
    GeometryIteration,
    IterationError,
    fit_iteration,
    geometry_renderer,
    reference_terms,
)
from hew.templates import HeadTemplate, TemplateError, mirror_plane


def _multi(rng):
    # Two closed parts and an open patch: one centroid constraint each.
    s, e = trimesh.creation.icosphere(2), trimesh.creation.icosphere(1)
    n = 6
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    patch = np.stack([u.ravel(), v.ravel(), 0.1 * rng.standard_normal(n * n)], 1) + [0, 0, -2]
    idx = np.arange(n * n).reshape(n, n)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    pf = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    parts = [(s.vertices * rng.uniform(0.8, 1.3, 3), s.faces),
             (e.vertices * 0.2 + [0.4, 0.3, 1.1], e.faces), (patch, pf)]
    V, F, off = [], [], 0
    for vv, ff in parts:
        V.append(vv + 0.01 * rng.standard_normal(vv.shape))
        F.append(ff + off)
        off += len(vv)
    return np.concatenate(V), np.concatenate(F)


def _scipy_vertices(model, H, centroids):
    """argmin sum_f |f| ||∇_f X - H_f||² with each component's mean at its centroid: the KKT
    system of the weighted least squares, solved directly (float64)."""
    G = model.gradient_scipy()  # [3F, V], all x rows, then y, then z
    nv, nc = model.num_vertices, model.num_components
    A = sp.diags(np.tile(model.double_area.numpy().astype(np.float64), 3))
    h = np.concatenate([H[:, :, d] for d in range(3)])  # row d*F+f, column c: dX_c/dp_d
    K = (G.T @ A @ G).tocsr()
    C = sp.csr_matrix((1.0 / model.component_sizes[model.component_of_vertex],
                       (model.component_of_vertex, np.arange(nv))), shape=(nc, nv))
    kkt = sp.bmat([[K, C.T], [C, None]]).tocsc()
    rhs = np.concatenate([G.T @ (A @ h), centroids])
    return spla.spsolve(kkt, rhs)[:nv]


def _random_state(model, rng, mode="jw"):
    V = model.rest_vertices
    T = V * rng.uniform(0.8, 1.2, 3) + 0.05 * rng.standard_normal(V.shape)
    init = {"j": model.jacobians(T) + 0.05 * rng.standard_normal((model.num_faces, 3, 3)),
            "centroids": model.component_centroids(T)}
    if mode == "jw":
        init["w"] = rng.uniform(0.7, 1.3, (model.num_faces, 3))
    elif mode == "s":
        init["w"] = rng.uniform(0.7, 1.3, model.num_faces)
    return model.state(mode, **init)


@pytest.mark.parametrize("method", ["cholesky", "factor", "jacobi"])
@pytest.mark.parametrize("mode", ["jw", "s", "j"])
def test_deform_matches_scipy_direct_solve(rng, method, mode):
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float64", solver=None)
    solver = SolverCholesky(model) if method == "cholesky" else \
        SolverCG(model, preconditioner=method, tol=1e-13)
    state = _random_state(model, rng, mode)
    x = deform(model, solver, state)
    assert x is state.vertices
    H = state.vector_field()
    want = _scipy_vertices(model, H, state.centroids.numpy())
    assert np.abs(x.numpy() - want).max() <= 1e-8 * np.abs(want).max()


def test_deform_gradients_match_finite_differences(rng):
    """deform_backward's gradients of <R, X> against central differences of the scipy solve
    along a random direction of (J, W, t)."""
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float64", solver=None)
    solver = SolverCG(model, preconditioner="factor", tol=1e-14)
    state = _random_state(model, rng)
    R = rng.standard_normal((model.num_vertices, 3))
    deform_recorded(model, solver, state)
    state.vertices.grad.assign(R)
    deform_backward(state)
    j, w, c = (state.j.numpy().copy(), state.w.numpy().copy(), state.centroids.numpy().copy())
    dj, dw, dc = (rng.standard_normal(a.shape) for a in (j, w, c))
    got = (np.sum(state.j.grad.numpy() * dj) + np.sum(state.w.grad.numpy() * dw)
           + np.sum(state.centroids.grad.numpy() * dc))

    def f(t):
        return np.sum(R * _scipy_vertices(model, (w + t * dw)[:, :, None] * (j + t * dj),
                                          c + t * dc))

    eps = 1e-5
    fd = (f(eps) - f(-eps)) / (2 * eps)
    assert abs(got - fd) <= 1e-6 * max(1.0, abs(fd))
    # A second backward (the seed is consumed: set it again) overwrites the parameters'
    # gradients instead of accumulating.
    state.vertices.grad.assign(R)
    deform_backward(state)
    assert np.isclose(np.sum(state.j.grad.numpy() * dj) + np.sum(state.w.grad.numpy() * dw)
                      + np.sum(state.centroids.grad.numpy() * dc), got, rtol=1e-10)


def test_deform_records_on_the_users_tape(rng):
    """Warp tape debugging: deform on the caller's tape gives the same gradients."""
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float64", solver=None)
    solver = make_solver(model)
    state = _random_state(model, rng)
    R = rng.standard_normal((model.num_vertices, 3))
    tape = wp.Tape()
    with tape:
        deform(model, solver, state)
    tape.backward(grads={state.vertices: wp.array(R, dtype=wp.vec3d)})
    mine = state.w.grad.numpy().copy()
    deform_recorded(model, solver, state)
    state.vertices.grad.assign(R)
    deform_backward(state)
    np.testing.assert_allclose(state.w.grad.numpy(), mine, rtol=1e-12, atol=1e-14)
    assert np.abs(mine).max() > 0


def _count_warp_arrays(monkeypatch) -> list:
    made = []
    init = wp.array.__init__

    def counting(self, *args, **kwargs):
        made.append(kwargs.get("shape"))
        init(self, *args, **kwargs)

    monkeypatch.setattr(wp.array, "__init__", counting)
    return made


@pytest.mark.parametrize("method", ["cholesky", "factor"])
def test_engine_step_allocates_no_warp_array(rng, monkeypatch, method):
    """After the first call the engine's forward and backward create no Warp array at all (the
    old per-call path created a dozen: states, seeds, the adjoint's buffer)."""
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float32", solver=None)
    solver = SolverCholesky(model) if method == "cholesky" else SolverCG(
        model, preconditioner="factor", max_iters=1, check_every=0)
    ds = DeformationState(model, "jw", solver=solver)
    for p in ds.parameters().values():
        p.requires_grad_(True)
    R = torch.as_tensor(rng.standard_normal((model.num_vertices, 3)), dtype=torch.float32)
    (ds.vertices() * R).sum().backward()  # first call: modules, the adjoint buffer
    seed = wp.from_torch(R, dtype=wp.vec3f)
    made = _count_warp_arrays(monkeypatch)
    for _ in range(3):
        deform_recorded(model, solver, ds.engine)
        wp.copy(ds.engine.vertices.grad, seed)
        deform_backward(ds.engine)
        (ds.vertices() * R).sum().backward()  # the torch bridge
    assert made == []


def test_choose_solver_is_the_one_auto_rule(monkeypatch):
    import hew.geometry.solvers as P

    class Cuda:
        is_cuda = True

    cpu = wp.get_device("cpu")
    n = int(math.isqrt(INVERSE_MAX_BYTES // 8))  # the largest mesh whose inverse fits
    assert choose_solver(Cuda(), n) == ("cg", "inverse")
    assert choose_solver(Cuda(), n + 1) == ("cholesky", None)
    assert choose_solver(Cuda(), n + 1, "cg") == ("cg", "jacobi")
    assert choose_solver(cpu, 10) == ("cholesky", None)
    assert choose_solver(cpu, 10, "cg") == ("cg", "factor")
    # The limit is read in one place: moving it moves every "auto".
    monkeypatch.setattr(P, "INVERSE_MAX_BYTES", 8 * 99)
    assert choose_solver(Cuda(), 100, "cg") == ("cg", "jacobi")
    with pytest.raises(ValueError, match="solver must be"):
        choose_solver(cpu, 10, "lu")
    with pytest.raises(ValueError, match="preconditioner must be"):
        choose_solver(cpu, 10, "cg", "ilu")


# -- the iteration against the current fit step -------------------------------------------------


def _lumpy_template(rng):
    s = trimesh.creation.icosphere(2)
    base = np.asarray(s.vertices)
    v = base * [1.0, 1.4, 0.8]
    for centre, height in (([0.6, 0.8, 0.3], 0.35), ([-0.5, -0.2, 0.7], 0.2)):
        c = np.asarray(centre) / np.linalg.norm(centre)
        v = v + height * np.exp(-8 * np.sum((base - c) ** 2, 1))[:, None] * c
    reflected = base * [-1, 1, 1]
    mirror = np.argmin(((reflected[:, None] - base[None]) ** 2).sum(-1), axis=1)
    return HeadTemplate("lumpy", v, np.asarray(s.faces, np.int64), mirror=mirror)


def test_iteration_equals_the_fit_step(rng):
    """Four steps of hew.iteration.fit_iteration (silhouette, normal, symmetry, symmetrize;
    Adam with the fit's groups, view draw and decay) land on the vertices and the loss terms
    of hew.fit.fit_views."""
    template = _lumpy_template(rng)
    v = template.vertices
    target = v * rng.uniform(0.9, 1.1, 3) + 0.02 * rng.standard_normal(v.shape)
    cams = fit.head_cameras(v, 6, rng, device="cpu")
    reference = fit.render_reference_views(target, template.faces, cams, 32)
    cfg = fit.FitConfig(steps=4, views_per_step=3, resolution=32, symmetry=0.5,
                        symmetrize=True, seed=3, lr_j=0.01, lr_w=0.02)
    want = fit.fit_views(template, reference, cfg, progress=False)
    model = DeformModel(v, template.faces, device="cpu", dtype="float32", solver=None)
    it = fit_iteration(template, reference, cfg, model=model, solver=make_solver(model))
    history = [it.step() for _ in range(cfg.steps)]
    got = it.current_vertices().double().numpy()
    moved = np.abs(want.vertices - v).max()
    assert moved > 1e-3  # the fit did move: the comparison means something
    assert np.abs(got - want.vertices).max() <= 1e-4 * moved
    for mine, theirs in zip(history, want.history, strict=True):
        assert set(mine) == set(theirs)
        for name, value in theirs.items():
            assert float(mine[name]) == pytest.approx(value, rel=1e-4, abs=1e-7)


def test_iteration_refuses_bad_input(rng):
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float32", solver=None)
    other = DeformModel(V, F, device="cpu", dtype="float32", solver=None)
    kw = {"render": lambda x, c: {}, "views": (None, None),
          "terms": {"t": lambda x: x.vertices.sum()},
          "optimizer": lambda p: torch.optim.SGD(list(p.values()), lr=0.1)}
    with pytest.raises(IterationError, match="model.state"):
        GeometryIteration(model, make_solver(model), other.state("jw"), **kw)
    with pytest.raises(IterationError, match="needs a solver"):
        GeometryIteration(model, None, model.state("jw"), **kw)
    it = GeometryIteration(model, make_solver(model), model.state("jw"), **kw)
    with pytest.raises(IterationError, match="CUDA"):
        it.capture()


# -- CUDA: graph replay == eager ----------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available() or wp.get_cuda_device_count() == 0,
                    reason="needs a CUDA device (graph capture)")
def test_captured_iteration_replays_the_eager_steps(rng):
    """Two identical iterations on CUDA, one captured (two CUDA graphs for the engine), one
    eager: after five steps the vertices, the parameters and the loss terms agree."""
    template = _lumpy_template(rng)
    v = template.vertices
    cams = fit.head_cameras(v, 4, rng, device="cuda")
    target = v * rng.uniform(0.9, 1.1, 3)
    reference = fit.render_reference_views(target, template.faces, cams, 32)
    faces = torch.as_tensor(template.faces, dtype=torch.int32, device="cuda")
    runs = []
    for captured in (False, True):
        model = DeformModel(v, template.faces, device="cuda:0", dtype="float32", solver=None)
        solver = SolverCG(model, preconditioner="inverse", max_iters=1, check_every=0)
        it = GeometryIteration(
            model, solver, model.state("jw"), render=geometry_renderer(faces, 32,
                                                                       validate=False),
            views=(cams, {"mask": reference.mask, "normals": reference.normals}),
            terms={"reference": reference_terms({"silhouette": 1.0, "normal": 0.5})},
            optimizer=lambda p: torch.optim.Adam(list(p.values()), lr=0.01))
        if captured:
            it.capture()
            assert it.captured
        history = [it.step() for _ in range(5)]
        torch.cuda.synchronize()
        runs.append((it.current_vertices().cpu().numpy(),
                     {k: t.detach().cpu().numpy() for k, t in it.parameters.items()},
                     [{k: float(t) for k, t in h.items()} for h in history]))
    (x0, p0, h0), (x1, p1, h1) = runs
    assert np.abs(x0 - v).max() > 1e-3
    np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-5)
    for k in p0:
        np.testing.assert_allclose(p1[k], p0[k], rtol=0, atol=1e-5)
    for a, b in zip(h0, h1, strict=True):
        assert a == pytest.approx(b, rel=1e-4)


def test_symmetry_plane_leaves_out_unknown_mirror_entries(rng):
    """A template whose mirror map has -1 entries (FLAME's reflection match leaves them): the
    symmetry plane is the known pairs' midplane, so a symmetric template has zero symmetry
    loss. Indexing with the -1 entries would read the last vertex, set far off the plane."""
    s = trimesh.creation.icosphere(2)
    base = np.asarray(s.vertices)
    v = base * rng.uniform(0.8, 1.2, 3) + [rng.uniform(-0.3, 0.3), 0.0, 0.0]
    reflected = base * [-1, 1, 1]
    mirror = np.argmin(((reflected[:, None] - base[None]) ** 2).sum(-1), axis=1)
    unknown = rng.choice(np.flatnonzero(mirror != np.arange(len(mirror))), 6, replace=False)
    unknown = np.unique(np.r_[unknown, mirror[unknown], len(v) - 1, mirror[len(v) - 1]])
    mirror[unknown] = -1
    v[-1, 0] += 3.0  # an unpaired vertex far out on one side
    template = HeadTemplate("half-known", v, np.asarray(s.faces, np.int64), mirror=mirror)
    cams = fit.head_cameras(v, 4, rng, device="cpu")
    reference = fit.render_reference_views(v, template.faces, cams, 24)
    cfg = fit.FitConfig(steps=2, views_per_step=2, resolution=24, symmetry=1.0, seed=1)
    model = DeformModel(v, template.faces, device="cpu", dtype="float32", solver=None)
    it = fit_iteration(template, reference, cfg, model=model, solver=make_solver(model))
    _, terms, _ = it.forward(0)
    assert float(terms["symmetry"]) < 1e-9
    known = mirror >= 0
    assert mirror_plane(v, mirror) == pytest.approx(float(np.mean(v[known, 0])), abs=1e-12)
    with pytest.raises(TemplateError, match="no known pairs"):
        mirror_plane(v, np.full(len(v), -1))
