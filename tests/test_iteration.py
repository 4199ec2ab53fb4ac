"""The Model / State / Solver split and the one iteration object against independent
references: scipy's direct solve of the constrained Poisson system, central finite
differences, the current fit step (hew.fit.fit_views), and on CUDA graph replay against eager."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
import trimesh
import warp as wp

from hew import fit
from hew.geometry.deform import deform, deform_backward, deform_recorded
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
    model = DeformModel(V, F, device="cpu", dtype="float64")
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
    model = DeformModel(V, F, device="cpu", dtype="float64")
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
    model = DeformModel(V, F, device="cpu", dtype="float64")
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
    """After the first step a GeometryIteration step (engine forward and backward, the torch
    term, the update) creates no Warp array at all (the old per-call path created a dozen:
    states, seeds, the adjoint's buffer)."""
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float32")
    solver = SolverCholesky(model) if method == "cholesky" else SolverCG(
        model, preconditioner="factor", max_iters=1, check_every=0)
    it = GeometryIteration(
        model, solver, model.state("jw"), render=lambda x, cams: {}, views=(None, None),
        terms={"r": lambda s: (s.vertices * R).sum()},
        optimizer=lambda p: torch.optim.SGD(list(p.values()), lr=1e-3))
    R = torch.as_tensor(rng.standard_normal((model.num_vertices, 3)), dtype=torch.float32)
    it.step()  # first call: modules, the adjoint buffer
    made = _count_warp_arrays(monkeypatch)
    for _ in range(3):
        it.step()  # the engine and the torch side of a step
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


class _Deform(torch.autograd.Function):
    """The test's own torch bridge: vertices of a DeformState's parameters (copied in), the
    gradients returned by value (torch accumulates them into the leaves)."""

    @staticmethod
    def forward(ctx, model, solver, state, j, w, c):
        for name, t in (("j", j), ("w", w), ("centroids", c)):
            wp.to_torch(getattr(state, name), requires_grad=False).copy_(t.detach())
        deform_recorded(model, solver, state)
        ctx.state = state
        return wp.to_torch(state.vertices, requires_grad=False).clone()

    @staticmethod
    def backward(ctx, grad_x):
        state = ctx.state
        wp.to_torch(state.vertices.grad, requires_grad=False).copy_(grad_x)
        deform_backward(state)
        return (None, None, None,
                *(wp.to_torch(a.grad, requires_grad=False).clone()
                  for a in (state.j, state.w, state.centroids)))


def _reference_fit(template, reference, cfg):
    """The fit step written out as one loop (the loop fit_views had before it ran on
    GeometryIteration): torch leaves, the test's bridge, hew.objectives' terms, Adam with the
    fit's rates, the view draw, the cosine decay, symmetrize. jw mode, the terms of
    ``test_fit_views_runs_the_reference_fit_step``'s config."""
    from hew import objectives as L

    v = template.vertices
    model = DeformModel(v, template.faces, device="cpu", dtype="float32")
    solver, state = make_solver(model), model.state("jw")
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    j = torch.as_tensor(model.jacobians(v), dtype=torch.float32).requires_grad_(True)
    w = torch.ones(model.num_faces, 3).requires_grad_(True)
    c = torch.as_tensor(model.centroids, dtype=torch.float32).requires_grad_(True)
    d = cfg.deformation
    opt = torch.optim.Adam([{"params": [j], "lr": d.lr_j},
                            {"params": [c], "lr": d.lr_centroid * diag},
                            {"params": [w], "lr": d.lr_w}])
    initial = [g["lr"] for g in opt.param_groups]
    faces = torch.as_tensor(template.faces, dtype=torch.int32)
    mirror = torch.as_tensor(template.mirror).long()
    center = float(np.mean(v[:, 0] + v[template.mirror, 0]) / 2.0)
    face_mirror = torch.as_tensor(L.mirror_faces(template.faces, template.mirror)).long()
    penetration = L.PenetrationTerm(v, template.faces, device="cpu")
    gen = torch.Generator().manual_seed(cfg.seed)
    k = min(cfg.views_per_step, len(reference))
    history = []
    for step in range(cfg.steps):
        frac = step / max(cfg.steps - 1, 1)
        if frac > cfg.decay_start:
            u = (frac - cfg.decay_start) / (1.0 - cfg.decay_start)
            for g, lr in zip(opt.param_groups, initial, strict=True):
                g["lr"] = lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * u)))
        opt.zero_grad(set_to_none=True)
        cams, ref = reference.select(torch.randperm(len(reference), generator=gen)[:k])
        x = _Deform.apply(model, solver, state, j, w, c)
        out = L.render_geometry(x, faces, cams, reference.resolution)
        terms = L.multiview_loss(out, ref, {"silhouette": cfg.reference.silhouette,
                                            "normal": cfg.reference.normal, "depth": 0.0})
        terms.pop("total")
        terms["symmetry"] = cfg.regularizers.symmetry * L.symmetry_loss(x, mirror, 0,
                                                                        center) / diag ** 2
        terms["penetration"] = cfg.regularizers.penetration * penetration(x, step)
        loss = sum(terms.values())
        loss.backward()
        opt.step()
        with torch.no_grad():
            L.symmetrize_deformation(SimpleNamespace(mode="jw", j=j, w=w, centroids=c,
                                                     offsets=None), face_mirror, 0, center)
        history.append({**{n: float(t.detach()) for n, t in terms.items()},
                        "total": float(loss.detach())})
    with torch.no_grad():
        x = _Deform.apply(model, solver, state, j, w, c)
    return x.double().numpy(), history


def test_fit_views_runs_the_reference_fit_step(rng):
    """Four steps of hew.fit.fit_views (now GeometryIteration.step through fit_iteration:
    silhouette, normal, symmetry, penetration, symmetrize; Adam with the fit's groups, view
    draw and decay) land on the vertices and the loss terms of the fit step written out as
    one loop (_reference_fit)."""
    template = _lumpy_template(rng)
    v = template.vertices
    target = v * rng.uniform(0.9, 1.1, 3) + 0.02 * rng.standard_normal(v.shape)
    cams = fit.head_cameras(v, 6, rng, device="cpu")
    reference = fit.render_reference_views(target, template.faces, cams, 32)
    cfg = fit.FitConfig.from_dict({
        "steps": 4, "views_per_step": 3, "resolution": 32, "regularizers.symmetry": 0.5,
        "deformation": {"symmetrize": True, "lr_j": 0.01, "lr_w": 0.02}, "seed": 3,
        "decay_start": 0.5})
    got = fit.fit_views(template, reference, cfg, progress=False)
    want, history = _reference_fit(template, reference, cfg)
    moved = np.abs(want - v).max()
    assert moved > 1e-3  # the fit did move: the comparison means something
    assert np.abs(got.vertices - want).max() <= 1e-4 * moved
    for mine, theirs in zip(got.history, history, strict=True):
        assert set(mine) == set(theirs)
        for name, value in theirs.items():
            assert mine[name] == pytest.approx(value, rel=1e-4, abs=1e-7)


def test_fit_views_steps_are_geometry_iteration_steps(rng, monkeypatch):
    """Every step of fit_views is a GeometryIteration.step (the one fit step); its
    gradient_hook sees the parameters' gradients before the update (zeroing them leaves the
    parameters where they were) and extra_loss is the "extra" term."""
    calls = []
    step = GeometryIteration.step
    monkeypatch.setattr(GeometryIteration, "step",
                        lambda self: calls.append(self.step_index) or step(self))
    template = _lumpy_template(rng)
    v = template.vertices
    cams = fit.head_cameras(v, 4, rng, device="cpu")
    reference = fit.render_reference_views(v * rng.uniform(0.9, 1.1, 3), template.faces,
                                           cams, 24)
    cfg = fit.FitConfig.from_dict({"steps": 2, "views_per_step": 2, "resolution": 24,
                                   "regularizers.penetration": 0.0, "seed": 1})
    seen = []

    def hook(step, params):
        seen.append(float(params["w"].grad.abs().sum()))
        for p in params.values():
            p.grad.zero_()

    weight = float(rng.uniform(0.5, 2.0))
    result = fit.fit_views(template, reference, cfg, progress=False, gradient_hook=hook,
                           extra_loss=lambda step, out, cams: weight * out["mask"].mean())
    assert calls == [0, 1]
    assert len(seen) == 2 and min(seen) > 0
    np.testing.assert_allclose(result.vertices, v, atol=1e-4)  # Adam on zero gradients
    assert all(h["extra"] > 0 for h in result.history)


def test_iteration_refuses_bad_input(rng):
    V, F = _multi(rng)
    model = DeformModel(V, F, device="cpu", dtype="float32")
    other = DeformModel(V, F, device="cpu", dtype="float32")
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
        model = DeformModel(v, template.faces, device="cuda:0", dtype="float32")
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
    cfg = fit.FitConfig.from_dict({"steps": 2, "views_per_step": 2, "resolution": 24,
                                   "regularizers.symmetry": 1.0, "seed": 1})
    model = DeformModel(v, template.faces, device="cpu", dtype="float32")
    it = fit_iteration(template, reference, cfg, model=model, solver=make_solver(model))
    _, terms, _ = it.forward(0)
    assert float(terms["symmetry"]) < 1e-9
    known = mirror >= 0
    assert mirror_plane(v, mirror) == pytest.approx(float(np.mean(v[known, 0])), abs=1e-12)
    with pytest.raises(TemplateError, match="no known pairs"):
        mirror_plane(v, np.full(len(v), -1))
