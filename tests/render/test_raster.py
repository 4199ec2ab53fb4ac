"""The rasterizer against independent references: a brute-force float64 ray cast, analytic
planes and spheres, a numpy bilinear sampler, finite differences, supersampled coverage, and a
small inverse-rendering problem."""

import numpy as np
import pytest
import torch
import trimesh
import warp as wp

from hew import render as R
from hew.render import ops
from hew.render.cameras import Cameras, look_at, orbit_cameras, perspective


def _t(x, device, dtype=torch.float32):
    return torch.as_tensor(np.array(x), dtype=dtype, device=torch.device(device))


def _ray_cast(mvp, verts, faces, height, width):
    """Nearest hit per pixel centre in float64 (Moller-Trumbore), rays from the near to the far
    plane (parameter s in [0, 1], which is exactly -1 <= z/w <= 1).

    Returns tri [H, W] (-1 background), weights [H, W, 3] of the hit triangle's vertices, z/w
    [H, W], the hit parameters of every triangle [H, W, T] (inf on miss) and their weights."""
    inv = np.linalg.inv(mvp.astype(np.float64))
    xs = (2.0 * np.arange(width) + 1.0) / width - 1.0
    ys = 1.0 - (2.0 * np.arange(height) + 1.0) / height
    yn, xn = np.meshgrid(ys, xs, indexing="ij")

    def unproject(z):
        p = np.stack([xn, yn, np.full_like(xn, z), np.ones_like(xn)], -1) @ inv.T
        return p[..., :3] / p[..., 3:]

    o = unproject(-1.0)
    d = unproject(1.0) - o
    a, b, c = (verts[faces[:, k]].astype(np.float64) for k in range(3))
    e1, e2 = b - a, c - a
    pv = np.cross(d[:, :, None, :], e2[None, None])
    det = np.einsum("hwtk,tk->hwt", pv, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        tv = o[:, :, None, :] - a[None, None]
        bu = np.einsum("hwtk,hwtk->hwt", tv, pv) * inv_det
        qv = np.cross(tv, e1[None, None])
        bv = np.einsum("hwk,hwtk->hwt", d, qv) * inv_det
        s = np.einsum("tk,hwtk->hwt", e2, qv) * inv_det
    weights = np.stack([1.0 - bu - bv, bu, bv], -1)
    hit = (np.abs(det) > 1e-14) & (weights.min(-1) >= 0) & (s >= 0) & (s <= 1)
    s = np.where(hit, s, np.inf)
    tri = np.where(np.isfinite(s.min(-1)), s.argmin(-1), -1)
    point = o + s.min(-1, initial=np.inf)[..., None].clip(max=1e9) * d
    clip = np.concatenate([point, np.ones_like(point[..., :1])], -1) @ mvp.astype(np.float64).T
    zw = clip[..., 2] / clip[..., 3]
    w_hit = np.take_along_axis(weights, np.maximum(tri, 0)[..., None, None], 2)[:, :, 0]
    return tri, w_hit, zw, s, weights


def _camera(rng, radius=4.0, aspect=1.0, near=1.0, far=10.0):
    return orbit_cameras(
        rng.uniform(-180, 180),
        rng.uniform(-40, 40),
        radius,
        rng.uniform(35, 55),
        aspect=aspect,
        near=near,
        far=far,
    )


# --------------------------------------------------------------------------------------------
# Visibility


@pytest.mark.parametrize("trial", range(3))
def test_visibility_matches_ray_cast(device, rng, trial):
    h, w = 36, 44
    n_tri = 16
    verts = rng.uniform(-1, 1, (3 * n_tri, 3))
    # Triangles of varied size around the origin, some interpenetrating.
    centres = rng.uniform(-0.7, 0.7, (n_tri, 1, 3))
    verts = (centres + rng.uniform(0.5, 1.2, (n_tri, 1, 1)) * verts.reshape(n_tri, 3, 3)).reshape(
        -1, 3
    )
    faces = np.arange(3 * n_tri).reshape(n_tri, 3)
    cam = _camera(rng, radius=3.5, aspect=w / h)
    pos = cam.clip_positions(_t(verts, "cpu")).to(device)
    rast = R.rasterize(pos, _t(faces, device, torch.int32), (h, w)).cpu().numpy()[0]
    tri_ref, w_ref, zw_ref, s_all, w_all = _ray_cast(
        cam.view_projection[0].numpy(), verts, faces, h, w
    )

    tri_k = rast[..., 3].astype(int) - 1
    # Several threads per triangle (interleaved rows) give the same visibility.
    rend = R.Renderer(faces, len(verts), h, w, device=device, raster_splits=trial + 2)
    split = rend.rasterize(wp.from_torch(pos.contiguous(), dtype=wp.vec4)).numpy()[0]
    np.testing.assert_array_equal(split, rast)
    mismatch = np.argwhere(tri_k != tri_ref)
    for y, x in mismatch:
        # Only float-level ties may differ: a pixel centre within 1e-5 (barycentric) of an
        # edge of either triangle, or two hits at equal depth.
        near_edge = [
            abs(w_all[y, x, t].min()) < 1e-5 for t in (tri_k[y, x], tri_ref[y, x]) if t >= 0
        ]
        depth_tie = (
            tri_k[y, x] >= 0
            and tri_ref[y, x] >= 0
            and abs(s_all[y, x, tri_k[y, x]] - s_all[y, x, tri_ref[y, x]]) < 1e-5
        )
        assert any(near_edge) or depth_tie, (
            f"pixel ({x}, {y}): kernel {tri_k[y, x]}, ray cast {tri_ref[y, x]}"
        )
    assert len(mismatch) <= 3
    covered = (tri_k == tri_ref) & (tri_ref >= 0)
    assert covered.sum() > 0.1 * h * w  # the scene is actually in view
    np.testing.assert_allclose(rast[..., 0][covered], w_ref[..., 0][covered], atol=2e-4)
    np.testing.assert_allclose(rast[..., 1][covered], w_ref[..., 1][covered], atol=2e-4)
    np.testing.assert_allclose(rast[..., 2][covered], zw_ref[covered], atol=2e-5)
    assert np.all(rast[tri_k < 0] == 0)


def test_near_plane_and_behind_eye(device, rng):
    """Triangles crossing the near plane and the eye plane are clipped per pixel."""
    h, w = 32, 32
    view = look_at(torch.tensor([[0.0, 0.0, 2.0]]), torch.zeros(1, 3))
    proj = perspective(60.0, 1.0, near=1.0, far=10.0)
    cam = Cameras(view, proj, torch.tensor([[0.0, 0.0, 2.0]]))
    verts = np.array(
        [
            [-3.0, -1.0, -3.0],
            [3.0, -1.1, -3.0],
            [0.3, -0.6, 5.0],  # reaches behind the eye
            [-1.0, 0.2, 1.5],
            [1.5, 1.0, 0.5],
            [0.5, -1.0, 1.2],  # crosses the near plane
        ]
    ) + 0.01 * rng.standard_normal((6, 3))
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    pos = cam.clip_positions(_t(verts, "cpu")).to(device)
    rast = R.rasterize(pos, _t(faces, device, torch.int32), (h, w)).cpu().numpy()[0]
    tri_ref, _, zw_ref, s_all, w_all = _ray_cast(cam.view_projection[0].numpy(), verts, faces, h, w)
    tri_k = rast[..., 3].astype(int) - 1
    bad = tri_k != tri_ref
    assert (tri_ref == 0).sum() > 50 and (tri_ref == 1).sum() > 20 and (tri_ref < 0).sum() > 20
    for y, x in np.argwhere(bad):
        assert any(abs(w_all[y, x, t].min()) < 1e-5 for t in (0, 1)) or abs(zw_ref[y, x]) > 0.9999
    assert bad.sum() <= 2


def _grid_mesh(rng, n=4, lo=-7, step=4, scale=16.0):
    """Clip-space quads split along random diagonals, random winding; vertex coordinates are
    multiples of 1/16 placed so that edges and vertices fall exactly on pixel centres of a
    16 x 16 image."""
    coords = (lo + step * np.arange(n + 1)) / scale
    gx, gy = np.meshgrid(coords, coords)
    verts = np.stack([gx.ravel(), gy.ravel()], -1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    faces = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j], idx[i + 1, j + 1]
            pair = [[a, b, d], [a, d, c]] if rng.random() < 0.5 else [[a, b, c], [b, d, c]]
            for f in pair:
                faces.append(f[::-1] if rng.random() < 0.5 else f)
    return verts, np.array(faces)


def _coverage_count_exact(verts2d, faces, h, w):
    """Number of triangles covering each pixel centre under the documented edge rule, exact in
    float64 for these dyadic inputs: inside where every barycentric is > 0, or = 0 on an edge
    whose inside lies towards +x (towards +y for edges parallel to x)."""
    xs = (2.0 * np.arange(w) + 1.0) / w - 1.0
    ys = 1.0 - (2.0 * np.arange(h) + 1.0) / h
    yn, xn = np.meshgrid(ys, xs, indexing="ij")
    count = np.zeros((h, w), int)
    owner = np.full((h, w), -1)
    for t, f in enumerate(faces):
        p = verts2d[f]
        d1, d2 = p[1] - p[0], p[2] - p[0]
        area = d1[0] * d2[1] - d1[1] * d2[0]
        inside = np.ones((h, w), bool)
        for k in range(3):
            a, b = p[(k + 1) % 3], p[(k + 2) % 3]
            e = ((b[0] - a[0]) * (yn - a[1]) - (b[1] - a[1]) * (xn - a[0])) * np.sign(area)
            # Gradient of the (positive-inside) edge function: points into the triangle.
            gx, gy = -(b[1] - a[1]) * np.sign(area), (b[0] - a[0]) * np.sign(area)
            tie = gx > 0 or (gx == 0 and gy > 0)
            inside &= (e > 0) | ((e == 0) & tie)
        count += inside
        owner[inside] = t
    return count, owner


def test_shared_edges_watertight(device, rng):
    h = w = 16
    verts, faces = _grid_mesh(rng)
    count, owner = _coverage_count_exact(verts, faces, h, w)
    xs = (2.0 * np.arange(w) + 1.0) / w - 1.0
    lo, hi = verts.min(), verts.max()
    centre_in = (
        (xs[None, :] >= lo)
        & (xs[None, :] <= hi)
        & (xs[::-1][:, None] >= lo)
        & (xs[::-1][:, None] <= hi)
    )
    on_lines = np.abs(((xs * 16 + 7) / 4) % 1) < 1e-12  # centres exactly on grid lines
    assert on_lines.sum() >= 4  # the construction does put centres on edges
    # The rule itself covers every interior pixel exactly once; boundary ownership follows it.
    interior = centre_in & (xs[None, :] < hi) & (xs[::-1][:, None] < hi)
    assert np.all(count[interior] == 1)
    assert np.all(count <= 1)
    for order in (1.0, -1.0):  # depth increasing, then decreasing with the triangle id
        z = order * np.linspace(-0.5, 0.5, len(faces))
        # Per-face vertices so each triangle gets its own depth (the edges stay identical).
        fv = verts[faces.reshape(-1)]
        pos = np.concatenate([fv, np.repeat(z, 3)[:, None], np.ones((len(fv), 1))], 1)
        rast = (
            R.rasterize(
                _t(pos[None], device),
                _t(np.arange(len(fv)).reshape(-1, 3), device, torch.int32),
                (h, w),
            )
            .cpu()
            .numpy()[0]
        )
        np.testing.assert_array_equal(rast[..., 3].astype(int) - 1, owner)


# --------------------------------------------------------------------------------------------
# Interpolation


def test_interpolate_plane_is_perspective_correct(device, rng):
    h, w = 40, 48
    # A random plane through the origin facing the camera side (within ~35° of +z), so that it
    # fills most of the image from any of the orbit cameras below.
    n = np.array([*rng.uniform(-0.5, 0.5, 2), 1.0])
    n /= np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    verts = np.array([-3 * e1 - 3 * e2, 3 * e1 - 3 * e2, 3 * e1 + 3 * e2, -3 * e1 + 3 * e2])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    cam = orbit_cameras(
        rng.uniform(-30, 30), rng.uniform(-30, 30), 5.0, 40.0, aspect=w / h, near=1.0, far=20.0
    )
    pos = cam.clip_positions(_t(verts, "cpu")).to(device)
    tri = _t(faces, device, torch.int32)
    rast = R.rasterize(pos, tri, (h, w))
    xyz = R.interpolate(_t(verts, device), rast, tri).cpu().numpy()[0]
    covered = rast[0, ..., 3].cpu().numpy() > 0
    # Analytic: the ray through each pixel centre meets the plane n . x = 0.
    mvp = cam.view_projection[0].numpy().astype(np.float64)
    inv = np.linalg.inv(mvp)
    xs = (2.0 * np.arange(w) + 1.0) / w - 1.0
    ys = 1.0 - (2.0 * np.arange(h) + 1.0) / h
    yn, xn = np.meshgrid(ys, xs, indexing="ij")
    a = np.stack([xn, yn, -np.ones_like(xn), np.ones_like(xn)], -1) @ inv.T
    b = np.stack([xn, yn, np.ones_like(xn), np.ones_like(xn)], -1) @ inv.T
    a, b = a[..., :3] / a[..., 3:], b[..., :3] / b[..., 3:]
    s = -(a @ n) / ((b - a) @ n)
    hit = a + s[..., None] * (b - a)
    assert covered.mean() > 0.5
    np.testing.assert_allclose(xyz[covered], hit[covered], atol=2e-4)
    clip = np.concatenate([hit, np.ones_like(hit[..., :1])], -1) @ mvp.T
    np.testing.assert_allclose(
        rast[0, ..., 2].cpu().numpy()[covered], (clip[..., 2] / clip[..., 3])[covered], atol=1e-5
    )


def test_interpolate_sphere_normals(device, rng):
    h = w = 48
    sphere = trimesh.creation.icosphere(subdivisions=4)
    centre = rng.uniform(-0.2, 0.2, 3)
    verts = sphere.vertices + centre
    cam = orbit_cameras(rng.uniform(-180, 180), rng.uniform(-30, 30), 4.0, 40.0, target=centre)
    pos = cam.clip_positions(_t(verts, "cpu")).to(device)
    tri = _t(sphere.faces, device, torch.int32)
    rast = R.rasterize(pos, tri, (h, w))
    # Shared [V, C] and per-view [B, V, C] attributes give the same images.
    nrm = R.interpolate(_t(sphere.vertex_normals, device), rast, tri)
    nrm_b = R.interpolate(_t(sphere.vertex_normals[None], device), rast, tri)
    torch.testing.assert_close(nrm, nrm_b)
    origins, dirs = cam.pixel_rays(h, w)
    o = origins[0].numpy().astype(np.float64) - centre
    d = dirs[0].numpy().astype(np.float64)
    bq = (o * d).sum(-1)
    disc = bq**2 - ((o * o).sum(-1) - 1.0)
    covered = rast[0, ..., 3].cpu().numpy() > 0
    assert np.all(disc[covered] > -1e-3)  # the inscribed polyhedron lies inside the sphere
    t_hit = -bq - np.sqrt(np.maximum(disc, 0))
    n_ref = o + t_hit[..., None] * d
    n_k = nrm[0].cpu().numpy()
    n_k /= np.linalg.norm(n_k, axis=-1, keepdims=True).clip(1e-12)
    cos = (n_k * n_ref).sum(-1)[covered & (disc > 0.05)]
    assert cos.min() > 0.998
    # Background pixels miss the sphere.
    assert np.all(disc[~covered] < 0.05)


# --------------------------------------------------------------------------------------------
# Gradients


def _fd(f, x, idx, eps):
    x0 = x.clone()
    xp, xm = x0.clone(), x0.clone()
    xp.view(-1)[idx] += eps
    xm.view(-1)[idx] -= eps
    return (f(xp) - f(xm)) / (2 * eps)


def _patch(rng, n=4):
    """A bumpy grid mesh in clip space spanning beyond the image, so every pixel is interior."""
    g = np.linspace(-1.4, 1.4, n + 1)
    gx, gy = np.meshgrid(g, g)
    v = np.stack([gx.ravel(), gy.ravel()], -1) + 0.08 * rng.standard_normal(((n + 1) ** 2, 2))
    wgt = rng.uniform(1.5, 2.5, (n + 1) ** 2)
    z = rng.uniform(-0.5, 0.5, (n + 1) ** 2)
    pos = np.concatenate([v * wgt[:, None], (z * wgt)[:, None], wgt[:, None]], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
    )
    return pos, np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def test_interpolate_gradients_match_finite_differences(device, rng):
    h, w = 20, 24
    pos_np, faces = _patch(rng)
    tri = _t(faces, device, torch.int32)
    attr = _t(rng.standard_normal((len(pos_np), 3)), device)
    wts = _t(rng.standard_normal((1, h, w, 3)), device)
    wz = _t(rng.standard_normal((1, h, w)), device)

    def loss(p, a):
        rast = R.rasterize(p, tri, (h, w))
        out = R.interpolate(a, rast, tri)
        return (out.double() * wts).sum() + (rast[..., 2].double() * wz).sum()

    pos = _t(pos_np[None], device).requires_grad_(True)
    a = attr.clone().requires_grad_(True)
    loss(pos, a).backward()
    ids0 = R.rasterize(pos.detach(), tri, (h, w))[..., 3]
    checked = 0
    for idx in rng.permutation(pos.numel()):
        # Attributes are continuous across shared edges but kinked: compare only where no
        # pixel centre changes triangle within the step.
        eps = 1e-3
        p_pm = [pos.detach().clone() for _ in range(2)]
        p_pm[0].view(-1)[idx] += eps
        p_pm[1].view(-1)[idx] -= eps
        if any(not torch.equal(R.rasterize(q, tri, (h, w))[..., 3], ids0) for q in p_pm):
            continue
        fd = _fd(lambda p: loss(p, attr), pos.detach(), int(idx), eps).item()
        g = pos.grad.view(-1)[idx].item()
        assert abs(fd - g) < 1e-2 * max(1.0, abs(fd)), (idx, fd, g)
        checked += 1
        if checked == 10:
            break
    assert checked == 10
    for idx in rng.choice(a.numel(), 6, replace=False):
        fd = _fd(lambda x: loss(pos.detach(), x), attr, int(idx), 1e-1).item()
        assert abs(fd - a.grad.view(-1)[idx].item()) < 1e-3 * max(1.0, abs(fd))
    # Only one input wanting a gradient (its kernel alone runs): the same gradient.
    pos_only = pos.detach().clone().requires_grad_(True)
    loss(pos_only, attr).backward()
    torch.testing.assert_close(pos_only.grad, pos.grad)
    a_only = attr.clone().requires_grad_(True)
    loss(pos.detach(), a_only).backward()
    torch.testing.assert_close(a_only.grad, a.grad)


@pytest.mark.parametrize("batched", [False, True])
def test_run_aggregated_adjoints_match_warp_autodiff(device, rng, batched):
    """The hand-written backward kernels (resolve_pixels_backward, interpolate_backward_attr:
    runs of pixels summed before the atomics; interpolate_backward_barycentrics) equal Warp's
    automatic adjoints of the forward kernels on random meshes, views, attributes and incoming
    gradients, added to what the gradient arrays already hold."""
    from hew_kernels import raster as K

    b, h, w, c = 2, 23, 37, 3  # W not a multiple of the run length
    sphere, pos_t, tri_t = _sphere_clip(rng, device, h, w, subdiv=2, batch=b)
    dev = ops._wp_device(pos_t)
    rast_t = R.rasterize(pos_t, tri_t, (h, w))
    nv = pos_t.shape[1]
    attr_np = rng.standard_normal((b, nv, c) if batched else (nv, c))
    attr_t = _t(attr_np, device)
    g_rast = _t(rng.standard_normal((b, h, w, 4)), device)
    g_out = _t(rng.standard_normal((b, h, w, c)), device)
    keys = wp.empty((b, h, w), dtype=wp.uint64, device=dev)
    with ops._scope(pos_t):
        wpos = ops._w(pos_t, wp.vec4)
        wtri = ops._w(tri_t, wp.vec3i)
        wrast = ops._w(rast_t, wp.vec4)
        wp.launch(K.clear_keys, (b, h, w), inputs=[keys], device=dev)
        wp.launch(K.rasterize_triangles, (b, tri_t.shape[0], 1), inputs=[wpos, wtri, keys, 1],
                  device=dev)
        # Reference: Warp's generated adjoints (one atomic per pixel).
        ref_pos = torch.zeros_like(pos_t)
        wp.launch(K.resolve_pixels, (b, h, w), inputs=[wpos, wtri, keys],
                  outputs=[wp.zeros_like(wrast)], adj_inputs=[ops._w(ref_pos, wp.vec4), None, None],
                  adj_outputs=[ops._w(g_rast, wp.vec4)], adjoint=True, device=dev)
        ref_attr = torch.zeros_like(attr_t)
        ref_rast = torch.zeros_like(rast_t)
        kernel = K.interpolate_batched if batched else K.interpolate_shared
        wp.launch(kernel, (b, h, w, c), inputs=[ops._w(attr_t), wrast, wtri],
                  outputs=[wp.zeros((b, h, w, c), dtype=float, device=dev)],
                  adj_inputs=[ops._w(ref_attr), ops._w(ref_rast, wp.vec4), None],
                  adj_outputs=[ops._w(g_out)], adjoint=True, device=dev)
        new_pos = torch.zeros_like(pos_t)
        ops._launch_resolve_backward(wpos, wtri, wrast, ops._w(g_rast, wp.vec4),
                                   ops._w(new_pos, wp.vec4), dev)
        # the kernels add to what the gradients hold: start from random values
        prior_attr = _t(rng.standard_normal(tuple(attr_t.shape)), device)
        prior_rast = _t(rng.standard_normal(tuple(rast_t.shape)), device)
        new_attr, new_rast = prior_attr.clone(), prior_rast.clone()
        ops._launch_interpolate_backward(ops._w(attr_t), wrast, wtri, ops._w(g_out),
                                         ops._w(new_attr), ops._w(new_rast, wp.vec4), dev)
        new_attr -= prior_attr
        new_rast -= prior_rast
    wp.synchronize_device(dev)
    assert (rast_t[..., 3] > 0).float().mean() > 0.2  # the sphere covers the image
    for new, ref in ((new_pos, ref_pos), (new_attr, ref_attr), (new_rast, ref_rast)):
        assert ref.abs().max() > 0
        torch.testing.assert_close(new, ref, rtol=2e-4, atol=2e-4 * ref.abs().max().item())


def _bilinear_ref(tex, uv, mode):
    th, tw, _ = tex.shape
    u, v = uv[..., 0].astype(np.float64), uv[..., 1].astype(np.float64)
    x, y = u * tw - 0.5, (1 - v) * th - 0.5  # v up from the image's bottom row
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]

    def fix(i, n):
        return np.mod(i, n) if mode == "wrap" else np.clip(i, 0, n - 1)

    c0, c1, r0, r1 = fix(x0, tw), fix(x0 + 1, tw), fix(y0, th), fix(y0 + 1, th)
    return (1 - ay) * ((1 - ax) * tex[r0, c0] + ax * tex[r0, c1]) + ay * (
        (1 - ax) * tex[r1, c0] + ax * tex[r1, c1]
    )


def test_template_albedo_lands_on_its_faces(device):
    """The built-in head rendered with its own albedo through texture() and its UVs as given
    (hew's one UV convention, v up, is the template's and OBJ's): the lips' red lands on the
    lips' faces, not on the chin."""
    from hew.templates import get_template

    t = get_template("makehuman")
    lips = t.part_mask("lips")
    verts = _t(t.vertices, device)
    centre = t.vertices[t.faces[lips]].reshape(-1, 3).mean(0)
    cams = orbit_cameras(0.0, 0.0, 0.25, 30.0, target=centre.astype(np.float32), near=0.01,
                         far=1.0, device=device)
    rast = R.rasterize(cams.clip_positions(verts), _t(t.faces, device, torch.int32), 64)
    uv = R.interpolate(_t(t.uv, device), rast, _t(t.uv_faces, device, torch.int32))
    albedo = R.texture(_t(t.material.texture / 255.0, device), uv, "clamp")[0].cpu().numpy()
    face = rast[0, ..., 3].long().cpu().numpy() - 1
    on_lips = (face >= 0) & lips[np.maximum(face, 0)]
    elsewhere = (face >= 0) & ~on_lips
    assert on_lips.sum() > 100 and elsewhere.sum() > 1000  # the view shows lips, chin, cheeks
    lip_coloured = albedo[..., 1] < 0.5  # green 0.38 on the lips, 0.62 on the skin
    assert lip_coloured[on_lips].mean() > 0.95
    assert lip_coloured[elsewhere].mean() < 0.01


@pytest.mark.parametrize("mode", ["wrap", "clamp"])
def test_texture_matches_reference_and_gradients(device, rng, mode):
    th, tw = 6, 8
    tex = _t(rng.uniform(0, 1, (th, tw, 3)), device)
    # Keep samples away from texel-centre kinks so finite differences are smooth.
    cells = rng.integers(-tw, 2 * tw, (1, 5, 4, 2))
    frac = rng.uniform(0.15, 0.85, (1, 5, 4, 2))
    uv_np = (cells + 0.5 + frac) / np.array([tw, th])
    uv = _t(uv_np, device)
    out = R.texture(tex, uv, mode)
    expect = _bilinear_ref(tex.cpu().numpy(), uv_np, mode)
    np.testing.assert_allclose(out.cpu().numpy(), expect, atol=2e-5)
    if mode == "wrap":
        torch.testing.assert_close(R.texture(tex, uv + 1.0, mode), out, atol=2e-5, rtol=0)
    wts = _t(rng.standard_normal(out.shape), device)
    t_ = tex.clone().requires_grad_(True)
    u_ = uv.clone().requires_grad_(True)
    (R.texture(t_, u_, mode) * wts).sum().backward()

    def loss(tt, uu):
        return (R.texture(tt, uu, mode).double() * wts).sum()

    for idx in rng.choice(uv.numel(), 8, replace=False):
        fd = _fd(lambda x: loss(tex, x), uv, int(idx), 1e-4).item()
        assert abs(fd - u_.grad.view(-1)[idx].item()) < 2e-2 * max(1.0, abs(fd))
    for idx in rng.choice(tex.numel(), 8, replace=False):
        fd = _fd(lambda x: loss(x, uv), tex, int(idx), 1e-1).item()
        assert abs(fd - t_.grad.view(-1)[idx].item()) < 1e-3 * max(1.0, abs(fd))


def _sphere_clip(rng, device, h, w, subdiv=2, batch=1):
    sphere = trimesh.creation.icosphere(subdivisions=subdiv)
    cam = orbit_cameras(
        rng.uniform(-180, 180, batch), rng.uniform(-30, 30, batch), 3.2, 40.0, aspect=w / h
    )
    pos = cam.clip_positions(_t(sphere.vertices, "cpu")).to(device)
    return sphere, pos, _t(sphere.faces, device, torch.int32)


def test_antialias_gradients_match_finite_differences(device, rng):
    h, w = 24, 28
    sphere, pos0, tri = _sphere_clip(rng, device, h, w, subdiv=1)
    wings = R.edge_wings(tri)
    colors = _t(rng.uniform(0, 1, (len(sphere.vertices), 3)), device)
    wts = _t(rng.standard_normal((1, h, w, 3)), device)

    def forward(p, c):
        rast = R.rasterize(p, tri, (h, w))
        img = R.interpolate(c, rast, tri)
        return R.antialias(img, rast, p, tri, wings), rast

    pos = pos0.clone().requires_grad_(True)
    col = colors.clone().requires_grad_(True)
    out, _ = forward(pos, col)
    (out * wts).sum().backward()
    # Silhouette vertices: the gradient is nonzero in x or y.
    g = pos.grad[0].cpu().numpy()
    assert np.abs(g[:, :2]).max() > 0
    # eps 3e-4: the image is float32, so central differences at 1e-4 carry noise of a few
    # 1e-2 in this loss (seen on small silhouette gradients), while larger steps cross more
    # discontinuities. The loss is piecewise smooth: it jumps where a pixel centre changes
    # triangle and where a triangle turns from front- to back-facing (the silhouette edges the
    # antialias finds change); those coordinates are skipped.
    eps = 3e-4

    def facing(p):
        q = p[0, :, :2] / p[0, :, 3:4]
        a, b, c = (q[tri[:, i].long()] for i in range(3))
        return ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]) > 0

    out0 = forward(pos0, colors)[0].double()
    checked = 0
    for idx in rng.permutation(pos.numel()):
        v, k = divmod(int(idx), 4)
        if k == 2:
            continue
        pp, pm = pos0.clone(), pos0.clone()
        pp.view(-1)[idx] += eps
        pm.view(-1)[idx] -= eps
        op, rp = forward(pp, colors)
        om, rm = forward(pm, colors)
        if not torch.equal(rp[..., 3], rm[..., 3]):
            continue  # a pixel centre changed triangle: not differentiable there
        if not torch.equal(facing(pp), facing(pm)):
            continue  # a triangle flipped facing: the silhouette itself changed
        # A jump without either of those (the found silhouette edge switching where two
        # edges meet) shows as one-sided differences that disagree: not differentiable there.
        fd_plus = (((op.double() - out0) * wts).sum() / eps).item()
        fd_minus = (((out0 - om.double()) * wts).sum() / eps).item()
        if abs(fd_plus - fd_minus) > 0.1 + 0.1 * abs(fd_plus + fd_minus):
            continue
        fd = (((op.double() - om.double()) * wts).sum() / (2 * eps)).item()
        gk = pos.grad.view(-1)[idx].item()
        assert abs(fd - gk) < 2e-2 + 3e-2 * abs(fd), (v, k, fd, gk)
        checked += abs(gk) > 1e-2
        if checked >= 8:
            break
    assert checked >= 4
    # Colour gradients are linear: exact.
    for idx in rng.choice(colors.numel(), 5, replace=False):
        fd = _fd(lambda c: (forward(pos0, c)[0].double() * wts).sum(), colors, int(idx), 0.1).item()
        assert abs(fd - col.grad.view(-1)[idx].item()) < 1e-3 * max(1.0, abs(fd))


def _supersampled_coverage(pos, tri, h, w, s=16):
    fine = R.rasterize(pos, tri, (h * s, w * s))
    return (fine[..., 3] > 0).double().reshape(pos.shape[0], h, s, w, s).mean((2, 4))


def test_antialias_silhouette_matches_supersampled_coverage(device, rng):
    """d(antialiased coverage)/d(edge vertex) against finite differences of the exact coverage
    (16 x 16 supersampling) of a single triangle."""
    h = w = 24
    verts = np.array([[-0.6, -0.5], [0.7, -0.3], [-0.1, 0.75]]) + 0.05 * rng.standard_normal((3, 2))
    wgt = rng.uniform(1.0, 2.0, 3)
    pos0 = _t(
        np.concatenate([verts * wgt[:, None], np.zeros((3, 1)), wgt[:, None]], 1)[None], device
    )
    tri = _t([[0, 1, 2]], device, torch.int32)
    wings = R.edge_wings(tri)
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    ramp = _t((1.0 + 0.8 * xx / w - 0.5 * yy / h)[None], device, torch.float64)

    def aa_cov(p):
        rast = R.rasterize(p, tri, (h, w))
        return R.antialias(R.coverage(rast), rast, p, tri, wings)[..., 0]

    ss = _supersampled_coverage(pos0, tri, h, w)
    aa = aa_cov(pos0).double()
    # The antialiased coverage approximates the true area coverage per pixel and in total.
    assert abs(aa.sum().item() - ss.sum().item()) < 0.01 * ss.sum().item()
    assert (aa - ss).abs().mean().item() < 0.02
    pos = pos0.clone().requires_grad_(True)
    (aa_cov(pos).double() * ramp).sum().backward()
    fd, g = [], []
    for v in range(3):
        for k in (0, 1, 3):
            idx = v * 4 + k
            eps = 0.02 * pos0[0, v, 3].item()  # about 0.25 px
            fd.append(
                _fd(
                    lambda p: (_supersampled_coverage(p, tri, h, w) * ramp).sum(), pos0, idx, eps
                ).item()
            )
            g.append(pos.grad.view(-1)[idx].item())
    fd, g = np.array(fd), np.array(g)
    # The analytic antialias is a first-order model of coverage (one crossing per pixel pair):
    # its gradient agrees with exact coverage to a few percent, not to rounding.
    assert np.linalg.norm(g - fd) < 0.1 * np.linalg.norm(fd), (fd, g)
    assert np.abs(g - fd).max() < 0.15 * np.abs(fd).max(), (fd, g)


def test_antialias_closed_mesh_silhouette_gradients(device, rng):
    """On a smooth closed mesh the silhouette edges often belong to triangles that cover no
    pixel centre (foreshortened at the limb): the walk across neighbouring triangles still
    finds them. d(antialiased coverage)/d(translation, scale) against finite differences of
    the exact (supersampled) coverage; nvdiffrast's rule (max_walk=0) recovers only a fraction."""
    h = w = 40
    sphere = trimesh.creation.icosphere(subdivisions=2)
    base = _t(sphere.vertices, device)
    tri = _t(sphere.faces, device, torch.int32)
    wings = R.edge_wings(tri)
    cams = orbit_cameras(rng.uniform(-180, 180, 2), rng.uniform(-30, 30, 2), 4.0, 40.0).to(device)
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    ramp = _t((1.0 + 0.8 * xx / w - 0.5 * yy / h)[None], device, torch.float64)
    p0 = _t([*rng.uniform(-0.2, 0.2, 3), rng.uniform(0.8, 1.0)], device)

    def clip(p):
        return cams.clip_positions(base * p[3] + p[:3])

    def grad(walk):
        p = p0.clone().requires_grad_(True)
        pos = clip(p)
        rast = R.rasterize(pos, tri, (h, w))
        cov = R.antialias(R.coverage(rast), rast, pos, tri, wings, max_walk=walk)
        (cov[..., 0].double() * ramp).sum().backward()
        err = (cov[..., 0].double() - _supersampled_coverage(clip(p0), tri, h, w)).abs().mean()
        return p.grad.cpu().numpy(), err.item()

    fd = np.array(
        [
            _fd(
                lambda p: (_supersampled_coverage(clip(p), tri, h, w) * ramp).sum(), p0, i, 0.01
            ).item()
            for i in range(4)
        ]
    )
    g, err = grad(ops.DEFAULT_AA_WALK)
    assert np.linalg.norm(g - fd) < 0.1 * np.linalg.norm(fd), (fd, g)
    assert err < 0.004
    g0, err0 = grad(0)
    assert abs(g0[3]) < 0.5 * abs(fd[3]) and err0 > err


def test_antialias_blends_each_silhouette_crossing_once(device, rng):
    """A silhouette edge crosses a pixel row (column) once, so at most one of two neighbouring
    horizontal (vertical) pairs may blend across it: the walk must stop in the far pixel's own
    triangle rather than blend an edge beyond the far centre, which the next pair blends (the
    walk used to: 2.2-2.8 % of the crossings on the built-in head were blended twice). The head
    from random views, where ears and eyelids fold."""
    from hew.templates import get_template
    from hew_kernels import raster as K

    template = get_template("makehuman")
    v = _t(template.vertices, device)
    tri = _t(np.ascontiguousarray(template.faces), device, torch.int32)
    centre = v.mean(0)
    size = float((v.max(0).values - v.min(0).values).max())
    cams = orbit_cameras(rng.uniform(-180, 180, 4), rng.uniform(-20, 30, 4), 2.2 * size, 40.0,
                         target=centre.tolist(), near=0.01 * size).to(device)
    pos = cams.clip_positions(v).contiguous()
    rast = R.rasterize(pos, tri, (256, 256))
    b, h, w = rast.shape[:3]
    alpha = torch.zeros((b, h, w, 2), device=pos.device)
    edge_of = torch.zeros((b, h, w, 2), dtype=torch.int32, device=pos.device)
    with ops._scope(pos):
        wp.launch(K.antialias_pairs, (b, h, w),
                  inputs=[ops._w(rast, wp.vec4), ops._w(pos, wp.vec4), ops._w(tri, wp.vec3i),
                          ops._w(R.edge_wings(tri)), ops.DEFAULT_AA_WALK],
                  outputs=[ops._w(alpha), ops._w(edge_of)], device=ops._wp_device(pos))
    edge_of = edge_of.cpu()
    assert int((edge_of >= 0).sum()) > 1000  # plenty of silhouette crossings
    assert float(alpha.abs().max()) > 0.4
    across = edge_of[:, :, :-1, 0]  # horizontal pairs, next to each other in a row
    down = edge_of[:, :-1, :, 1]  # vertical pairs, next to each other in a column
    twice_h = (across >= 0) & (across == edge_of[:, :, 1:, 0])
    twice_v = (down >= 0) & (down == edge_of[:, 1:, :, 1])
    assert int(twice_h.sum()) == 0 and int(twice_v.sum()) == 0


def test_edge_wings(rng):
    sphere = trimesh.creation.icosphere(subdivisions=1)
    f = sphere.faces
    wings = R.edge_wings(f)
    assert wings.dtype == np.int32 and wings.shape == (len(f), 6) and np.all(wings >= 0)
    for t in rng.choice(len(f), 10, replace=False):
        for k in range(3):
            a, b = f[t, (k + 1) % 3], f[t, (k + 2) % 3]
            nb = [s for s in range(len(f)) if s != t and {a, b} <= set(f[s])]
            assert len(nb) == 1 and wings[t, 3 + k] == nb[0]
            o = wings[t, k]
            assert o in f[nb[0]] and o not in (a, b)
    np.testing.assert_array_equal(R.edge_wings(np.array([[0, 1, 2]])), -1)
    # A non-manifold edge (three triangles) has no wing.
    fan = R.edge_wings(np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]))
    assert np.all(fan[:, 2] == -1) and np.all(fan[:, 5] == -1)
    tw = R.edge_wings(torch.as_tensor(f, dtype=torch.int32))
    assert torch.is_tensor(tw) and np.array_equal(tw.numpy(), wings)


# --------------------------------------------------------------------------------------------
# Warp-array API and capture


def _chain_torch(pos, tri, wings, attr, h, w):
    rast = R.rasterize(pos, tri, (h, w))
    img = R.interpolate(attr, rast, tri)
    return R.antialias(img, rast, pos, tri, wings)


def test_renderer_tape_matches_torch(device, rng):
    """The Warp-array path (project, rasterize, interpolate, antialias on a wp.Tape) gives the
    torch path's images and gradients, vertex gradients included."""
    h, w = 20, 24
    sphere = trimesh.creation.icosphere(subdivisions=1)
    cams = orbit_cameras(
        rng.uniform(-180, 180, 2), rng.uniform(-30, 30, 2), 3.2, 40.0, aspect=w / h
    )
    verts_np = (sphere.vertices + 0.05 * rng.standard_normal(sphere.vertices.shape)).astype(
        np.float32
    )
    attr_np = rng.uniform(0, 1, (len(verts_np), 2)).astype(np.float32)
    wts_np = rng.standard_normal((2, h, w, 2)).astype(np.float32)
    tri = _t(sphere.faces, device, torch.int32)
    wings = R.edge_wings(tri)
    v = _t(verts_np, device).requires_grad_(True)
    a = _t(attr_np, device).requires_grad_(True)
    out_t = _chain_torch(cams.to(device).clip_positions(v), tri, wings, a, h, w)
    (out_t * _t(wts_np, device)).sum().backward()

    rend = R.Renderer(sphere.faces, len(verts_np), h, w, batch=2, device=device)
    verts_w = wp.array(verts_np, dtype=wp.vec3, device=device, requires_grad=True)
    mvp = wp.array(cams.view_projection.numpy(), dtype=wp.mat44, device=device)
    attr_w = wp.array(attr_np, dtype=float, device=device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        pos_w = rend.project(verts_w, mvp)
        rast = rend.rasterize(pos_w)
        img = rend.interpolate(attr_w, rast)
        out = rend.antialias(img, rast, pos_w)
    np.testing.assert_allclose(out.numpy(), out_t.detach().cpu().numpy(), atol=1e-5)
    tape.backward(grads={out: wp.array(wts_np, dtype=float, device=device)})
    np.testing.assert_allclose(verts_w.grad.numpy(), v.grad.cpu().numpy(), rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(attr_w.grad.numpy(), a.grad.cpu().numpy(), rtol=1e-4, atol=1e-4)
    assert np.abs(verts_w.grad.numpy()).max() > 0.1


def test_renderer_graph_capture(device, rng):
    if not device.startswith("cuda"):
        pytest.skip("CUDA graph capture needs a GPU")
    h, w = 64, 64
    sphere, pos_t, tri = _sphere_clip(rng, device, h, w, subdiv=3, batch=4)
    rend = R.Renderer(sphere.faces, len(sphere.vertices), h, w, batch=4, device=device)
    pos_w = wp.from_torch(pos_t.contiguous(), dtype=wp.vec4, requires_grad=True)
    torch.cuda.synchronize()  # torch filled pos and its gradient on its own stream
    attr = wp.array(
        sphere.vertex_normals.astype(np.float32), dtype=float, device=device, requires_grad=True
    )
    seed = wp.array(
        rng.standard_normal((4, h, w, 3)).astype(np.float32), dtype=float, device=device
    )
    tape = wp.Tape()

    def step():
        tape.reset()
        with tape:
            rast = rend.rasterize(pos_w, validate=False)
            out = rend.antialias(rend.interpolate(attr, rast), rast, pos_w)
        tape.zero()
        tape.backward(grads={out: seed})
        return out

    out = step()
    eager_out, eager_grad = out.numpy().copy(), pos_w.grad.numpy().copy()
    with wp.ScopedCapture(device=device) as cap:
        step()
    pos_w.grad.zero_()
    out.zero_()
    wp.capture_launch(cap.graph)
    np.testing.assert_allclose(out.numpy(), eager_out, atol=1e-6)
    np.testing.assert_allclose(pos_w.grad.numpy(), eager_grad, rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------------------------
# Inverse rendering


def test_inverse_rendering_recovers_translation_and_scale(rng):
    h = w = 32
    sphere = trimesh.creation.icosphere(subdivisions=2)
    base = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    tri = torch.as_tensor(sphere.faces, dtype=torch.int32)
    wings = R.edge_wings(tri)
    cams = orbit_cameras([0.0, 90.0, 200.0, 30.0], [0.0, 20.0, -10.0, 60.0], 4.0, 40.0)
    t_true = torch.as_tensor(rng.uniform(-0.3, 0.3, 3), dtype=torch.float32)
    s_true = float(rng.uniform(0.7, 1.2))

    def render(t, s):
        # Normal image (camera space) and silhouette in one antialiased stack.
        v = base * s + t
        pos = cams.clip_positions(v)
        rast = R.rasterize(pos, tri, (h, w), validate=False)
        cov = R.coverage(rast)
        nrm = R.interpolate(R.vertex_normals(v, tri), rast, tri, validate=False)
        img = torch.cat([R.normal_image(nrm, cov, cams.view), cov], -1)
        return R.antialias(img, rast, pos, tri, wings, validate=False)

    with torch.no_grad():
        ref = render(t_true, s_true)
    t = torch.zeros(3, requires_grad=True)
    log_s = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam([t, log_s], lr=0.06)
    iters = 60
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        opt.zero_grad()
        loss = ((render(t, log_s.exp()) - ref) ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    # The start is up to 0.3 off in each translation component and up to 30% in scale.
    assert (t.detach() - t_true).abs().max().item() < 0.02, (t, t_true)
    assert abs(log_s.exp().item() - s_true) < 0.02, (log_s.exp(), s_true)


# --------------------------------------------------------------------------------------------
# Bad input


def test_bad_input_raises_clear_errors(device):
    dev = torch.device(device)
    pos = torch.rand(1, 4, 4, device=dev) + torch.tensor([0, 0, 0, 1.0], device=dev)
    tri = torch.tensor([[0, 1, 2], [1, 2, 3]], dtype=torch.int32, device=dev)
    with pytest.raises(R.RenderInputError, match="empty mesh"):
        R.rasterize(pos, tri[:0], (8, 8))
    with pytest.raises(R.RenderInputError, match="empty mesh"):
        R.rasterize(pos[:, :0], tri, (8, 8))
    with pytest.raises(R.RenderInputError, match=r"\[0, 4\)"):
        R.rasterize(pos, tri + 1, (8, 8))
    with pytest.raises(R.RenderInputError, match=r"\[0, 4\)"):
        R.rasterize(pos, tri - 1, (8, 8))
    for bad in (float("nan"), float("inf")):
        p = pos.clone()
        p[0, 2, 1] = bad
        with pytest.raises(R.RenderInputError, match="non-finite"):
            R.rasterize(p, tri, (8, 8))
    for res in ((0, 8), (8, 0), (-1, 4)):
        with pytest.raises(R.RenderInputError, match="image size"):
            R.rasterize(pos, tri, res)
    with pytest.raises(R.RenderInputError, match="float32"):
        R.rasterize(pos.double(), tri, (8, 8))
    with pytest.raises(R.RenderInputError, match="int32"):
        R.rasterize(pos, tri.long(), (8, 8))
    with pytest.raises(R.RenderInputError, match=r"\[B, V, 4\]"):
        R.rasterize(pos[0], tri, (8, 8))
    rast = R.rasterize(pos, tri, (8, 8))
    with pytest.raises(R.RenderInputError, match="attr"):
        R.interpolate(torch.rand(1, 4, 2, 3, device=dev), rast, tri)
    with pytest.raises(R.RenderInputError, match=r"\[0, 3\)"):
        R.interpolate(torch.rand(3, 2, device=dev), rast, tri)  # tri indexes vertex 3
    with pytest.raises(R.RenderInputError, match="rows"):
        fake = torch.zeros_like(rast)
        fake[0, 0, 0, 3] = 2.0  # shows triangle 1
        R.interpolate(torch.rand(4, 2, device=dev), fake, tri[:1])
    with pytest.raises(R.RenderInputError, match="color"):
        R.antialias(torch.rand(1, 4, 8, 3, device=dev), rast, pos, tri)
    with pytest.raises(R.RenderInputError, match="mode"):
        R.texture(torch.rand(4, 4, 3, device=dev), torch.rand(1, 8, 8, 2, device=dev), "mirror")
    with pytest.raises(ValueError, match=r"\[0, 4\)"):
        R.Renderer(np.array([[0, 1, 4]]), 4, 8, 8, device=device)
    with pytest.raises(ValueError, match="empty mesh"):
        R.Renderer(np.zeros((0, 3), int), 4, 8, 8, device=device)
    with pytest.raises(ValueError, match="image size"):
        R.Renderer(np.array([[0, 1, 2]]), 4, 0, 8, device=device)
    rend = R.Renderer(np.array([[0, 1, 2]]), 4, 8, 8, device=device)
    p = pos.clone()
    p[0, 0, 3] = float("nan")
    with pytest.raises(R.RenderInputError, match="non-finite"):
        rend.rasterize(wp.from_torch(p.contiguous(), dtype=wp.vec4))


# --------------------------------------------------------------------------------------------
# Texture on the tape and shading helpers


def test_renderer_texture_on_tape_matches_torch(device, rng):
    tex = rng.uniform(0, 1, (5, 7, 3)).astype(np.float32)
    uv = rng.uniform(-1, 2, (2, 4, 6, 2)).astype(np.float32)
    seed = rng.standard_normal((2, 4, 6, 3)).astype(np.float32)
    rend = R.Renderer(np.array([[0, 1, 2]]), 3, 4, 6, batch=2, device=device)
    for mode in ("clamp", "wrap"):
        tw = wp.array(tex, dtype=float, device=device, requires_grad=True)
        uw = wp.array(uv, dtype=float, device=device, requires_grad=True)
        tape = wp.Tape()
        with tape:
            out = rend.texture(tw, uw, mode)
        tape.backward(grads={out: wp.array(seed, dtype=float, device=device)})
        tt = _t(tex, device).requires_grad_(True)
        ut = _t(uv, device).requires_grad_(True)
        o = R.texture(tt, ut, mode)
        (o * _t(seed, device)).sum().backward()
        np.testing.assert_allclose(out.numpy(), o.detach().cpu().numpy(), atol=1e-6)
        np.testing.assert_allclose(tw.grad.numpy(), tt.grad.cpu().numpy(), atol=1e-5)
        np.testing.assert_allclose(uw.grad.numpy(), ut.grad.cpu().numpy(), atol=1e-4)


def test_shading_helpers(rng):
    l = torch.nn.functional.normalize(
        torch.as_tensor(rng.standard_normal((2, 3)), dtype=torch.float32), dim=-1
    )
    n = torch.stack([l, -l], 1)[:, :, None, :]  # [B=2, H=2, W=1, 3]: facing and away
    shaded = R.lambertian(n, l, albedo=[0.5, 1.0, 0.2], ambient=0.25, diffuse=0.75)
    torch.testing.assert_close(shaded[:, 0, 0], torch.tensor([0.5, 1.0, 0.2]).expand(2, 3))
    torch.testing.assert_close(shaded[:, 1, 0], 0.25 * torch.tensor([0.5, 1.0, 0.2]).expand(2, 3))
    fg = torch.rand(2, 3, 3, 3)
    mask = torch.zeros(2, 3, 3, 1)
    mask[:, 1] = 1.0
    out = R.composite(fg, mask, "white")
    torch.testing.assert_close(out[:, 1], fg[:, 1])
    assert torch.all(out[:, 0] == 1.0)
    rnd = R.composite(fg, mask, "random", rng=3)
    assert torch.all(rnd[:, 0] == rnd[:, 0, :1, :])  # one colour per view
    with pytest.raises(R.RenderInputError, match="background"):
        R.composite(fg, mask, "grey")
    sphere = trimesh.creation.icosphere(subdivisions=2)
    vn = R.vertex_normals(
        torch.as_tensor(sphere.vertices, dtype=torch.float32), torch.as_tensor(sphere.faces)
    )
    assert (vn * torch.as_tensor(sphere.vertices, dtype=torch.float32)).sum(-1).min() > 0.999
    cams = orbit_cameras(rng.uniform(-180, 180, 16), rng.uniform(-30, 30, 16), 3.0, 40.0)
    d = R.random_light_directions(cams, rng, max_angle=30.0)
    to_cam = torch.nn.functional.normalize(cams.eye, dim=-1)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(16))
    assert (d * to_cam).sum(-1).min() >= np.cos(np.deg2rad(30.0)) - 1e-5


@pytest.mark.parametrize("mode", ["normal_world", "normal_camera", "lambertian", "textured"])
def test_shade_modes(rng, mode):
    h = w = 24
    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = torch.as_tensor(sphere.vertices, dtype=torch.float32).requires_grad_(True)
    tri = torch.as_tensor(sphere.faces, dtype=torch.int32)
    cams = orbit_cameras([0.0, 120.0], [10.0, -20.0], 3.0, 40.0)
    uv = torch.as_tensor(rng.uniform(0, 1, (len(sphere.vertices), 2)), dtype=torch.float32)
    tex = torch.rand(8, 8, 3, requires_grad=True)
    out = R.shade(
        v, tri, cams, (h, w), mode=mode, uv=uv, tex=tex, background=(0.1, 0.2, 0.3), rng=1
    )
    img, mask = out["image"], out["mask"]
    assert img.shape == (2, h, w, 3) and mask.shape == (2, h, w, 1)
    assert 0.0 <= mask.min() and mask.max() <= 1.0 + 1e-6 and 0.2 < mask.mean() < 0.8
    bg = mask[..., 0] == 0
    torch.testing.assert_close(img[bg], torch.tensor([0.1, 0.2, 0.3]).expand(int(bg.sum()), 3))
    if mode == "normal_camera":
        # Facing the camera: the centre pixel's camera-space normal is +z.
        torch.testing.assert_close(img[:, h // 2, w // 2, 2], torch.ones(2), atol=0.03, rtol=0)
    img.sum().backward()
    assert v.grad.abs().max() > 0
    if mode == "textured":
        assert tex.grad.abs().max() > 0


def test_torch_renderer_matches_torch_ops(device, rng):
    """The taped-chain bridge (graphs replayed on CUDA) gives the per-op torch results, twice
    in a row (the second call replays, and must not accumulate stale gradients)."""
    h, w = 20, 24
    sphere = trimesh.creation.icosphere(subdivisions=1)
    tri = _t(sphere.faces, device, torch.int32)
    wings = R.edge_wings(tri)
    tr = R.TorchRenderer(
        sphere.faces, len(sphere.vertices), h, w, batch=2, channels=3, device=device, mvp_grad=True
    )
    for _ in range(2):
        cams = orbit_cameras(
            rng.uniform(-180, 180, 2), rng.uniform(-30, 30, 2), 3.2, 40.0, aspect=w / h
        ).to(device)
        verts = _t(sphere.vertices + 0.05 * rng.standard_normal(sphere.vertices.shape), device)
        attr = _t(np.c_[rng.uniform(0, 1, (len(verts), 2)), np.ones(len(verts))], device)
        wts = _t(rng.standard_normal((2, h, w, 3)), device)
        grads = []
        for path in ("bridge", "ops"):
            v = verts.clone().requires_grad_(True)
            a = attr.clone().requires_grad_(True)
            m = cams.view_projection.clone().requires_grad_(True)
            if path == "bridge":
                img, rast = tr(v, m, a)
                img = img.clone()
            else:
                pos = torch.einsum("vj,bij->bvi", torch.cat([v, torch.ones_like(v[:, :1])], 1), m)
                rast = R.rasterize(pos, tri, (h, w))
                img = R.antialias(R.interpolate(a, rast, tri), rast, pos, tri, wings)
            (img * wts).sum().backward()
            grads.append((img.detach(), rast[..., 3].clone(), v.grad, a.grad, m.grad))
        for x, y in zip(*grads, strict=True):
            torch.testing.assert_close(x, y, rtol=1e-3, atol=1e-3)
    with pytest.raises(R.RenderInputError, match="vertices"):
        tr(verts[:-1], m, a)
    # Camera gradients are opt-in.
    tr0 = R.TorchRenderer(sphere.faces, len(verts), h, w, batch=2, channels=3, device=device)
    m = cams.view_projection.clone().requires_grad_(True)
    v = verts.clone().requires_grad_(True)
    tr0(v, m, attr)[0].sum().backward()
    assert m.grad is None and v.grad.abs().max() > 0


def test_shadings_share_one_geometry_pass(rng):
    """shade, the fit's reference renders (render_geometry) and the landmark detector's grey
    renders all rasterize through raster_normals: the same silhouette, coverage and normals."""
    from hew.landmarks.mesh import render_shaded
    from hew.objectives.reference import render_geometry

    sphere = trimesh.creation.icosphere(subdivisions=2)
    v = sphere.vertices * (1.0 + 0.1 * rng.standard_normal((len(sphere.vertices), 1)))
    vt = torch.as_tensor(v, dtype=torch.float32)
    tri = torch.as_tensor(sphere.faces, dtype=torch.int32)
    cams = orbit_cameras(rng.uniform(-180, 180, 3), rng.uniform(-30, 30, 3), 3.5, 40.0)
    g = R.raster_normals(vt, tri, cams, 32)
    shaded = R.shade(vt, tri, cams, 32, rng=1)
    geo = render_geometry(vt, tri, cams, 32)
    assert 0.2 < float(g["coverage"].mean()) < 0.8
    torch.testing.assert_close(shaded["normals"], g["normals"], rtol=0, atol=0)
    torch.testing.assert_close(geo["coverage"], g["coverage"], rtol=0, atol=0)
    torch.testing.assert_close(geo["mask"], shaded["mask"], rtol=0, atol=1e-6)
    unit = g["normals"] / g["normals"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    torch.testing.assert_close(geo["normals"], unit * g["coverage"], rtol=0, atol=0)
    grey, rast = render_shaded(v, sphere.faces, cams, 32)
    torch.testing.assert_close(rast, g["rast"], rtol=0, atol=0)
    covered = g["coverage"][..., 0].numpy() > 0
    assert np.all(grey[~covered] == 0.5) and np.all(grey[covered] >= 0.8 * 0.2 - 1e-6)
