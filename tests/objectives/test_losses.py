"""hew.objectives against hand-computed values, brute force and finite differences."""

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from hew import objectives as L


def _mirror_map(vertices: np.ndarray, axis: int = 0) -> np.ndarray:
    reflected = vertices.copy()
    reflected[:, axis] *= -1
    d, idx = cKDTree(vertices).query(reflected)
    assert d.max() < 1e-9
    return idx


def _sphere(subdivisions: int = 2):
    s = trimesh.creation.icosphere(subdivisions)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def test_landmark_loss_matches_hand_computation_and_gradcheck(rng):
    v = rng.normal(size=(12, 3))
    ids = rng.integers(0, 12, size=(5, 3))
    w = rng.random((5, 3))
    w /= w.sum(1, keepdims=True)
    ref = rng.normal(size=(5, 3))
    points = (v[ids] * w[..., None]).sum(1)
    expected = np.mean(np.sum((points - ref) ** 2, axis=1))
    vt = torch.tensor(v, requires_grad=True)
    got = L.landmark_loss(vt, torch.tensor(ids), torch.tensor(w), torch.tensor(ref))
    assert float(got.detach()) == pytest.approx(expected, rel=1e-12)
    assert torch.autograd.gradcheck(
        lambda x: L.landmark_loss(x, torch.tensor(ids), torch.tensor(w), torch.tensor(ref)),
        (vt,))


def test_weighted_landmark_loss_pulls_each_landmark_by_its_weight(rng):
    """With landmark_weights c [N]: sum c_i d_i² / sum c_i, so the gradient on a landmark's
    vertices scales with its weight (a detection the views disagree on pulls less); equal
    weights give the plain mean."""
    v = rng.normal(size=(12, 3))
    ids = np.arange(10).reshape(5, 2)  # landmarks on disjoint vertices
    w = rng.random((5, 2))
    w /= w.sum(1, keepdims=True)
    ref = rng.normal(size=(5, 3))
    c = rng.uniform(0.1, 5.0, size=5)
    points = (v[ids] * w[..., None]).sum(1)
    d2 = np.sum((points - ref) ** 2, axis=1)
    vt = torch.tensor(v, requires_grad=True)
    args = (torch.tensor(ids), torch.tensor(w), torch.tensor(ref))
    got = L.landmark_loss(vt, *args, torch.tensor(c))
    assert float(got.detach()) == pytest.approx(float((c * d2).sum() / c.sum()), rel=1e-12)
    got.backward()
    g_weighted = vt.grad[ids].norm(dim=-1).sum(-1).numpy()
    vt.grad = None
    L.landmark_loss(vt, *args).backward()
    g_equal = vt.grad[ids].norm(dim=-1).sum(-1).numpy()
    np.testing.assert_allclose(g_weighted / g_equal, c / c.mean(), rtol=1e-10)
    same = L.landmark_loss(vt, *args, torch.full((5,), float(rng.uniform(0.5, 2.0))))
    assert float(same.detach()) == pytest.approx(float(d2.mean()), rel=1e-12)
    with pytest.raises(L.LossInputError, match="landmark_weights"):
        L.landmark_loss(vt, *args, torch.ones(4, dtype=torch.float64))


def test_landmark_loss_rejects_mismatched_reference(rng):
    v = torch.tensor(rng.normal(size=(6, 3)))
    with pytest.raises(L.LossInputError):
        L.landmark_loss(v, torch.zeros(4, 3, dtype=torch.long), torch.ones(4, 3),
                        torch.zeros(3, 3))


def test_opacity_loss_hand_value_and_gradient(rng):
    o = rng.random((2, 4, 5, 1))
    r = rng.random((2, 4, 5, 1))
    ot = torch.tensor(o, requires_grad=True)
    loss = L.opacity_loss(ot, torch.tensor(r))
    assert float(loss) == pytest.approx(np.mean((o - r) ** 2), rel=1e-12)
    loss.backward()
    np.testing.assert_allclose(ot.grad.numpy(), 2 * (o - r) / o.size, rtol=1e-12)
    with pytest.raises(L.LossInputError):
        L.opacity_loss(ot, torch.zeros(2, 4, 4, 1))
    with pytest.raises(L.LossInputError):
        L.opacity_loss(torch.zeros(2, 4, 5, 3), torch.zeros(2, 4, 5, 3))


def test_normal_and_depth_losses_are_masked_means(rng):
    n = torch.tensor(rng.normal(size=(1, 3, 3, 3)))
    t = torch.tensor(rng.normal(size=(1, 3, 3, 3)))
    mask = torch.zeros(1, 3, 3, 1, dtype=torch.float64)
    mask[0, 1, 2] = 1.0
    mask[0, 0, 0] = 1.0
    nu = n / n.norm(dim=-1, keepdim=True)
    tu = t / t.norm(dim=-1, keepdim=True)
    cos = (nu * tu).sum(-1)
    expected = float(((1 - cos[0, 1, 2]) + (1 - cos[0, 0, 0])) / 2)
    assert float(L.normal_loss(n, t, mask)) == pytest.approx(expected, rel=1e-12)
    d = torch.tensor(rng.random((1, 3, 3, 1)))
    e = torch.tensor(rng.random((1, 3, 3, 1)))
    want = float(((d - e) ** 2)[0, 1, 2, 0] + ((d - e) ** 2)[0, 0, 0, 0]) / 2
    assert float(L.depth_loss(d, e, mask)) == pytest.approx(want, rel=1e-12)
    # no overlap: nothing to compare, zero (not NaN)
    assert float(L.normal_loss(n, t, torch.zeros_like(mask))) == 0.0
    x = n.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: L.normal_loss(y, t, mask), (x,))


def test_symmetry_loss_hand_value_zero_on_mirror_and_gradcheck(rng):
    v, _ = _sphere(1)
    mirror = _mirror_map(v)
    assert float(L.symmetry_loss(torch.tensor(v), mirror)) == pytest.approx(0.0, abs=1e-20)
    p = v + 0.05 * rng.normal(size=v.shape)
    q = p[mirror].copy()
    q[:, 0] = 2 * 0.1 - q[:, 0]
    expected = np.mean(np.sum((p - q) ** 2, axis=1))
    pt = torch.tensor(p, requires_grad=True)
    assert float(L.symmetry_loss(pt, mirror, 0, 0.1)) == pytest.approx(expected, rel=1e-12)
    assert torch.autograd.gradcheck(lambda x: L.symmetry_loss(x, mirror, 0, 0.1), (pt,))


def test_mirror_faces_and_symmetrize_deformation_make_a_symmetric_mesh(rng):
    from hew.geometry.deform import deform
    from hew.geometry.model import DeformModel
    from hew.geometry.solvers import make_solver
    from hew.iteration import TorchStateView

    v, f = _sphere(2)
    mirror = _mirror_map(v)
    fm = L.mirror_faces(f, mirror)
    assert np.all(fm >= 0)
    assert np.array_equal(fm[fm], np.arange(len(f)))
    model = DeformModel(v, f, device="cpu")
    solver = make_solver(model)

    def vertices(state):
        return torch.as_tensor(deform(model, solver, state).numpy())

    for mode in ("jw", "j", "s", "displacement"):
        state = model.state(mode)
        view = TorchStateView(state)
        for name in ("j", "w", "centroids", "offsets"):
            t = getattr(view, name)
            if t is not None:
                t.add_(torch.as_tensor(0.1 * rng.normal(size=tuple(t.shape)), dtype=t.dtype))
        before = float(L.symmetry_loss(vertices(state), mirror))
        assert before > 1e-5
        L.symmetrize_deformation(view, mirror if mode == "displacement" else fm)
        after = float(L.symmetry_loss(vertices(state), mirror))
        assert after < 1e-12 * max(before, 1.0) + 1e-18, mode
        # a symmetric state is left as it is
        snapshot = {k: a.numpy().copy() for k, a in state.parameters().items()}
        L.symmetrize_deformation(view, mirror if mode == "displacement" else fm)
        for k, a in state.parameters().items():
            np.testing.assert_allclose(a.numpy(), snapshot[k], rtol=0, atol=1e-12)


def test_nearest_squared_distances_match_brute_force_with_gradients(rng):
    a = torch.tensor(rng.normal(size=(40, 3)), requires_grad=True)
    b = torch.tensor(rng.normal(size=(30, 3)), requires_grad=True)
    got = L.chamfer_loss(a, b)
    d = torch.cdist(a, b) ** 2
    want = d.min(1).values.mean() + d.min(0).values.mean()
    assert float(got) == pytest.approx(float(want), rel=1e-12)
    ga, gb = torch.autograd.grad(got, (a, b))
    wa, wb = torch.autograd.grad(want, (a, b))
    torch.testing.assert_close(ga, wa)
    torch.testing.assert_close(gb, wb)
    with pytest.raises(L.LossInputError):
        L.chamfer_loss(a, b[:0])


def test_point_to_surface_and_chamfer_distance(rng):
    tri_v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    tri_f = np.array([[0, 1, 2]])
    pts = np.array([[0.2, 0.2, 0.5], [2.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
    d, face = L.point_to_surface_distances(pts, tri_v, tri_f)
    np.testing.assert_allclose(d, [0.5, 1.0, np.sqrt(2.0)], rtol=1e-12)
    assert np.all(face == 0)
    v, f = _sphere(4)
    same = L.chamfer_distance(v, f, v, f, samples=2000, rng=rng)
    assert same["chamfer"] < 1e-9 and same["normal_consistency"] > 0.999999
    bigger = L.chamfer_distance(v, f, 1.1 * v, f, samples=4000, rng=rng)
    # concentric spheres of radius ~1 and ~1.1: every point is ~0.1 from the other surface
    assert bigger["chamfer"] == pytest.approx(0.1, rel=0.02)
    assert bigger["normal_consistency"] > 0.99


def test_sample_surface_is_area_uniform(rng):
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [3, 0, 0], [3, 0.1, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3], [1, 4, 5]])  # the third triangle is small
    fid, bary = L.sample_surface(v, f, 20000, rng)
    assert np.all(bary >= 0) and np.allclose(bary.sum(1), 1)
    area = np.array([0.5, 0.5, 0.5 * 2 * 0.1])
    np.testing.assert_allclose(np.bincount(fid, minlength=3) / 20000, area / area.sum(), atol=0.01)
    p = L.surface_points(v, f, fid[fid < 2], bary[fid < 2])
    np.testing.assert_allclose(p.mean(0), [0.5, 0.5, 0.0], atol=0.01)
    with pytest.raises(L.LossInputError):
        L.sample_surface(v, f[:0], 10)
    with pytest.raises(L.LossInputError):
        L.sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 10)


def test_render_geometry_depth_and_multiview_terms():
    from hew.render.cameras import orbit_cameras

    # A square in the plane z = 0 seen head-on from z = 2: depth 2 where covered.
    v = torch.tensor([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]], dtype=torch.int32)
    cams = orbit_cameras(0.0, 0.0, 2.0, 60.0)
    out = L.render_geometry(v, f, cams, 32, depth=True)
    cov = out["coverage"][..., 0] > 0
    assert cov.any() and not cov.all()
    torch.testing.assert_close(out["depth"][..., 0][cov], torch.full_like(
        out["depth"][..., 0][cov], 2.0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["normals"][cov], torch.tensor([0.0, 0, 1]).expand(
        int(cov.sum()), 3), atol=1e-6, rtol=0)
    ref = {"mask": out["mask"].detach(), "normals": out["normals"].detach(),
           "depth": out["depth"].detach()}
    terms = L.multiview_loss(out, ref, {"silhouette": 1.0, "normal": 1.0, "depth": 1.0})
    assert float(terms["total"]) == pytest.approx(0.0, abs=1e-10)
    with pytest.raises(L.LossInputError):
        L.multiview_loss(out, ref, {"silhouette": 0.0})


def test_evolving_contour_refreshes_its_reference_every_n_steps():
    from hew.render.cameras import orbit_cameras

    v, f = _sphere(2)
    vt = torch.tensor(v, dtype=torch.float32)
    ft = torch.tensor(f, dtype=torch.int32)
    contour = L.EvolvingContour(vt, ft, refresh_every=3)
    cams = orbit_cameras([0.0, 90.0], 0.0, 4.0, 40.0)
    grown = 1.2 * vt
    mask = L.render_geometry(grown, ft, cams, 32)["mask"]
    first = float(contour.loss(mask, cams, 32, 1, grown))
    assert first > 1e-3  # the reference is still the template
    assert float(contour.loss(mask, cams, 32, 2, grown)) == pytest.approx(first)
    assert float(contour.loss(mask, cams, 32, 3, grown)) == pytest.approx(0.0, abs=1e-7)
    assert contour.refreshed_at == 3


def _sheets(rng, n=6, gap=0.3):
    """Two jittered n x n grids, one ``gap`` above the other, both facing +z: a closed mouth's
    lips in miniature."""
    g = np.stack(np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij"), -1)
    g = g.reshape(-1, 2) + rng.uniform(-0.03, 0.03, size=(n * n, 2))
    quads = np.array([[i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1]
                      for i in range(n - 1) for j in range(n - 1)])
    tri = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    lower = np.c_[g, rng.uniform(-0.02, 0.02, n * n)]
    upper = np.c_[g, gap + rng.uniform(-0.02, 0.02, n * n)]
    return np.concatenate([lower, upper]), np.concatenate([tri, tri + n * n])


def _penetration_reference(V, F, pairs, side, margin, scale):
    total = 0.0
    for (v, f), s, m, h in zip(pairs, side, margin, scale, strict=True):
        a, b, c = V[F[f]]
        n = np.cross(b - a, c - a)
        p = V[v]
        bary = [np.dot(np.cross(y - p, z - p), n) for y, z in ((b, c), (c, a), (a, b))]
        if min(bary) >= 0:
            total += (max(m - s * np.dot(p - a, n) / np.linalg.norm(n), 0.0) / h) ** 2
    return total


def test_penetration_energy_matches_reference_and_gradcheck(rng):
    V, F = _sheets(rng)
    nv = len(V) // 2
    V[nv:, 2] -= rng.uniform(0.2, 0.45, size=nv)  # the upper sheet pushed partly through
    pairs = np.array([(v, f) for v in range(nv, len(V)) for f in range(len(F) // 2)])
    side = np.ones(len(pairs))
    margin = rng.uniform(0.01, 0.05, len(pairs))
    scale = rng.uniform(0.5, 2.0, len(pairs))
    expected = _penetration_reference(V, F, pairs, side, margin, scale)
    x = torch.tensor(V, dtype=torch.float64, requires_grad=True)
    args = (torch.as_tensor(F), torch.as_tensor(pairs), torch.as_tensor(side),
            torch.as_tensor(margin), torch.as_tensor(scale))
    got = L.penetration_energy(x, *args)
    assert expected > 0.05
    assert float(got.detach()) == pytest.approx(expected, rel=1e-10)
    assert torch.autograd.gradcheck(lambda y: L.penetration_energy(y, *args), (x,))


def test_penetration_term_keeps_sheets_apart(rng):
    V, F = _sheets(rng)
    nv = len(V) // 2
    # Gap 0.3 against edges of about 0.2: the sheets are near pairs; grid neighbours are not.
    term = L.PenetrationTerm(V, F, radius=2.0, refresh=1)
    x = torch.tensor(V, dtype=torch.float32, requires_grad=True)
    assert float(term(x, 0).detach()) == 0.0
    across = (term.pairs[:, 0] < nv) != (term.pairs[:, 1] < len(F) // 2)
    assert set(term.pairs[across, 0].tolist()) == set(range(len(V)))  # each sees the other sheet
    pushed = V.copy()
    pushed[nv:, 2] -= 0.35  # through the lower sheet
    y = torch.tensor(pushed, dtype=torch.float32, requires_grad=True)
    energy = term(y, 0)
    energy.backward()
    assert float(energy.detach()) > 1.0
    # The gradient pushes the upper sheet back up (descent raises it) and the lower one down.
    assert float(y.grad[nv:, 2].sum()) < 0 and float(y.grad[:nv, 2].sum()) > 0
