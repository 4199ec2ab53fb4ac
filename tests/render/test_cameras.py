"""Cameras: look-at and projection conventions, orbit parameters, rays, projection, sampling."""

import numpy as np
import pytest
import torch

from hew.render.cameras import (
    CameraError,
    look_at,
    orbit_cameras,
    orbit_eye,
    perspective,
    sample_orbit_cameras,
    view_labels,
)


def test_look_at_is_a_rigid_view(rng):
    eye = torch.as_tensor(rng.uniform(-3, 3, (5, 3)), dtype=torch.float32)
    target = torch.as_tensor(rng.uniform(-0.5, 0.5, (5, 3)), dtype=torch.float32)
    view = look_at(eye, target)
    rot = view[:, :3, :3]
    torch.testing.assert_close(
        rot @ rot.transpose(1, 2), torch.eye(3).expand(5, 3, 3), atol=1e-5, rtol=0
    )
    assert torch.allclose(torch.linalg.det(rot), torch.ones(5), atol=1e-5)
    h_eye = torch.cat([eye, torch.ones(5, 1)], 1)
    torch.testing.assert_close(
        (view @ h_eye[..., None])[:, :3, 0], torch.zeros(5, 3), atol=1e-5, rtol=0
    )
    # The target lies straight ahead on -z at its distance; world up points to camera +y.
    h_tgt = torch.cat([target, torch.ones(5, 1)], 1)
    cam_t = (view @ h_tgt[..., None])[:, :3, 0]
    dist = (target - eye).norm(dim=-1)
    torch.testing.assert_close(
        cam_t, torch.stack([0 * dist, 0 * dist, -dist], 1), atol=1e-5, rtol=0
    )
    up_cam = rot @ torch.tensor([0.0, 1.0, 0.0])
    assert torch.all(up_cam[:, 1] > 0) and torch.allclose(up_cam[:, 0], torch.zeros(5), atol=1e-6)


def test_look_at_straight_down_stays_orthonormal():
    view = look_at(torch.tensor([[0.0, 5.0, 0.0], [0.0, -5.0, 0.0]]), torch.zeros(3))
    rot = view[:, :3, :3]
    assert torch.isfinite(view).all()
    torch.testing.assert_close(
        rot @ rot.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-6, rtol=0
    )


def test_perspective_maps_near_far_and_field_of_view(rng):
    fov = float(rng.uniform(20, 90))
    near, far, aspect = 0.5, 20.0, 1.5
    proj = perspective(fov, aspect, near, far)[0].double()
    half = np.tan(np.deg2rad(fov) / 2)
    for z, zn in ((-near, -1.0), (-far, 1.0)):
        # A point on the top-right corner of the frustum at depth z maps to ndc (1, 1, zn).
        p = torch.tensor([-z * half * aspect, -z * half, z, 1.0], dtype=torch.float64)
        c = proj @ p
        np.testing.assert_allclose((c[:3] / c[3]).numpy(), [1.0, 1.0, zn], atol=1e-6)


def test_orbit_angles():
    eye = orbit_eye([0.0, 90.0, 0.0, 180.0], [0.0, 0.0, 90.0, 0.0], 2.0, target=(1.0, 0.0, 0.0))
    expect = [[1, 0, 2], [3, 0, 0], [1, 2, 0], [1, 0, -2]]
    torch.testing.assert_close(eye, torch.tensor(expect, dtype=torch.float32), atol=1e-5, rtol=0)
    cams = orbit_cameras([0.0, 90.0], 15.0, [2.0, 3.0], 40.0)
    assert len(cams) == 2 and cams.view.shape == (2, 4, 4) and cams.projection.shape == (2, 4, 4)
    torch.testing.assert_close(cams.eye.norm(dim=-1), torch.tensor([2.0, 3.0]))
    assert view_labels(torch.tensor([0.0, 30.0, 90.0, -100.0, 170.0, -180.0])) == [
        "front",
        "front",
        "side",
        "side",
        "back",
        "back",
    ]


def test_rays_and_projection_agree_with_pixel_convention(rng):
    h, w = 12, 20
    cams = orbit_cameras(
        rng.uniform(-180, 180, 3), rng.uniform(-40, 40, 3), 3.0, 50.0, aspect=w / h
    )
    origins, dirs = cams.pixel_rays(h, w)
    assert origins.shape == (3, h, w, 3) and dirs.shape == (3, h, w, 3)
    torch.testing.assert_close(dirs.norm(dim=-1), torch.ones(3, h, w))
    pts = (origins + 2.5 * dirs).reshape(3, -1, 3)
    px = cams.project(pts, h, w).reshape(3, h, w, 2)
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    torch.testing.assert_close(px, torch.stack([xs, ys], -1).expand(3, h, w, 2), atol=1e-3, rtol=0)
    # Image-space orientation: camera +x is right (larger column), camera +y is up (smaller row).
    cam = cams[0]
    rot = cam.view[0, :3, :3]
    ahead = cam.eye[0] + 3.0 * (-rot[2])
    right, up = ahead + 0.3 * rot[0], ahead + 0.3 * rot[1]
    p = cam.project(torch.stack([ahead, right, up]), h, w)[0]
    torch.testing.assert_close(p[0], torch.tensor([w / 2, h / 2]), atol=1e-4, rtol=0)
    assert p[1, 0] > p[0, 0] and p[2, 1] < p[0, 1]


def test_clip_positions_shared_and_batched(rng):
    cams = orbit_cameras([10.0, 50.0], [5.0, -5.0], 3.0, 45.0)
    v = torch.as_tensor(rng.standard_normal((7, 3)), dtype=torch.float32)
    a = cams.clip_positions(v)
    b = cams.clip_positions(v.expand(2, 7, 3))
    torch.testing.assert_close(a, b)
    ref = torch.einsum("bij,vj->bvi", cams.view_projection, torch.cat([v, torch.ones(7, 1)], 1))
    torch.testing.assert_close(a, ref)
    assert a.shape == (2, 7, 4)


def test_sample_orbit_cameras_ranges_and_seed():
    a = sample_orbit_cameras(
        64,
        7,
        azimuth_range=(-90, 90),
        elevation_range=(0, 30),
        radius_range=(2, 3),
        fov_range=(30, 40),
        target_jitter=0.1,
    )
    b = sample_orbit_cameras(
        64,
        7,
        azimuth_range=(-90, 90),
        elevation_range=(0, 30),
        radius_range=(2, 3),
        fov_range=(30, 40),
        target_jitter=0.1,
    )
    torch.testing.assert_close(a.view, b.view)
    assert a.azimuth.min() >= -90 and a.azimuth.max() <= 90
    assert a.elevation.min() >= 0 and a.elevation.max() <= 30 + 1e-4
    assert a.radius.min() >= 2 and a.radius.max() <= 3
    assert a.fov_y.min() >= 30 and a.fov_y.max() <= 40
    # The eye sits at the sampled radius from its (jittered) target, above it.
    assert torch.all(a.eye[:, 1] > -0.1)
    assert a.azimuth.std() > 20  # actually spread


def test_bad_camera_parameters_raise():
    with pytest.raises(CameraError, match="fov_y"):
        perspective(0.0)
    with pytest.raises(CameraError, match="fov_y"):
        perspective(180.0)
    with pytest.raises(CameraError, match="near < far"):
        perspective(40.0, near=1.0, far=0.5)
    with pytest.raises(CameraError, match="radius"):
        orbit_cameras(0.0, 0.0, -1.0)
    with pytest.raises(CameraError, match="non-finite"):
        orbit_cameras(float("nan"), 0.0, 1.0)
    with pytest.raises(CameraError, match="coincide"):
        look_at(torch.zeros(1, 3), torch.zeros(1, 3))
    with pytest.raises(CameraError, match="elevation_range"):
        sample_orbit_cameras(2, 0, elevation_range=(0, 120))
    with pytest.raises(CameraError, match="batch"):
        sample_orbit_cameras(0)
    with pytest.raises(CameraError, match="expected 1 or 3"):
        orbit_cameras([0.0, 1.0, 2.0], [0.0, 1.0], 2.0)
