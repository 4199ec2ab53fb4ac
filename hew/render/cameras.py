"""Perspective look-at cameras, batches of B views, and orbit sampling around a head.

Conventions (OpenGL, the ones nvdiffrast users know):

- World: +y is up; a head template faces +z. Camera space: the camera looks along -z, +x is to
  the right of the image, +y up.
- ``projection`` maps camera space to clip space with ``z/w = -1`` on the near plane and ``+1`` on
  the far plane; smaller ``z/w`` is nearer.
- Images (``hew.render``): pixel ``(x, y)`` has its centre at ``x_ndc = (2x + 1)/W - 1``,
  ``y_ndc = 1 - (2y + 1)/H``, so row 0 is the top of the image (upright when saved). Continuous
  pixel coordinates (``Cameras.project``) put that centre at ``(x + 0.5, y + 0.5)``.
- Orbit angles in degrees: azimuth 0 looks at the face (camera on +z), azimuth 90 puts the camera
  on +x (the subject's left), elevation > 0 is above the target.

All tensors are float32 torch tensors; ``Cameras.clip_positions`` is differentiable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from hew.errors import HewError


class CameraError(HewError, ValueError):
    """A camera parameter is out of range (non-finite, non-positive radius, bad field of view)."""


def _as_batch(value, batch: int | None, name: str, device, dims: int = 0) -> torch.Tensor:
    t = torch.as_tensor(
        np.asarray(value, dtype=np.float32) if not torch.is_tensor(value) else value
    )
    t = t.to(device=device, dtype=torch.float32)
    if t.ndim == dims:
        t = t.unsqueeze(0)
    if t.ndim != dims + 1:
        raise CameraError(f"{name} must be a scalar or a batch, got shape {tuple(t.shape)}")
    if batch is not None and t.shape[0] not in (1, batch):
        raise CameraError(f"{name} has batch {t.shape[0]}, expected 1 or {batch}")
    if not torch.isfinite(t).all():
        raise CameraError(f"{name} contains non-finite values")
    return t


def look_at(
    eye: torch.Tensor, target: torch.Tensor, up: Sequence[float] | torch.Tensor = (0.0, 1.0, 0.0)
) -> torch.Tensor:
    """World-to-camera matrices [B, 4, 4] of cameras at ``eye`` [B, 3] looking at ``target``
    [B, 3] (or [3]) with ``up`` [3] (or [B, 3]) projected to the image's +y.

    Where the view direction is parallel to ``up`` (straight above or below) the world z axis
    (or x) serves as up instead, so the matrix stays a rotation.
    """
    eye = torch.as_tensor(eye, dtype=torch.float32)
    device = eye.device
    eye = eye.reshape(-1, 3)
    target = torch.as_tensor(target, dtype=torch.float32, device=device).reshape(-1, 3)
    up = torch.as_tensor(up, dtype=torch.float32, device=device).reshape(-1, 3)
    batch = max(eye.shape[0], target.shape[0], up.shape[0])
    eye, target, up = (t.expand(batch, 3) for t in (eye, target, up))
    forward = target - eye
    dist = forward.norm(dim=-1, keepdim=True)
    if (dist <= 1e-12).any():
        raise CameraError("look_at: eye and target coincide; move the camera away from its target")
    forward = forward / dist
    right = torch.cross(forward, up, dim=-1)
    # Degenerate up: fall back to +z, then +x.
    for alt in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)):
        bad = right.norm(dim=-1, keepdim=True) < 1e-6
        if not bad.any():
            break
        alt_t = torch.tensor(alt, device=device).expand_as(forward)
        right = torch.where(bad, torch.cross(forward, alt_t, dim=-1), right)
    right = right / right.norm(dim=-1, keepdim=True)
    true_up = torch.cross(right, forward, dim=-1)
    view = torch.zeros(batch, 4, 4, device=device)
    view[:, 0, :3] = right
    view[:, 1, :3] = true_up
    view[:, 2, :3] = -forward
    view[:, :3, 3] = -torch.einsum("bij,bj->bi", view[:, :3, :3], eye)
    view[:, 3, 3] = 1.0
    return view


def perspective(
    fov_y: float | torch.Tensor,
    aspect: float = 1.0,
    near: float = 0.1,
    far: float = 100.0,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """OpenGL projection matrices [B, 4, 4] for vertical fields of view ``fov_y`` in degrees
    (scalar or [B]), ``aspect`` = width / height, clip planes ``0 < near < far``."""
    fov = _as_batch(fov_y, None, "fov_y", device)
    if ((fov <= 0) | (fov >= 180)).any():
        raise CameraError(f"fov_y must lie in (0, 180) degrees, got {fov.tolist()}")
    if not (math.isfinite(aspect) and aspect > 0):
        raise CameraError(f"aspect must be positive, got {aspect}")
    if not (math.isfinite(near) and math.isfinite(far) and 0 < near < far):
        raise CameraError(f"need 0 < near < far, got near={near}, far={far}")
    f = 1.0 / torch.tan(torch.deg2rad(fov) * 0.5)
    proj = torch.zeros(fov.shape[0], 4, 4, device=fov.device)
    proj[:, 0, 0] = f / aspect
    proj[:, 1, 1] = f
    proj[:, 2, 2] = (far + near) / (near - far)
    proj[:, 2, 3] = 2.0 * far * near / (near - far)
    proj[:, 3, 2] = -1.0
    return proj


def orbit_eye(
    azimuth: float | torch.Tensor,
    elevation: float | torch.Tensor,
    radius: float | torch.Tensor,
    target: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Eye positions [B, 3] on a sphere of ``radius`` around ``target``: azimuth about +y from
    +z towards +x, elevation towards +y, both in degrees (scalars or [B])."""
    az = _as_batch(azimuth, None, "azimuth", device)
    batch = az.shape[0]
    el = _as_batch(elevation, None, "elevation", device)
    r = _as_batch(radius, None, "radius", device)
    batch = max(batch, el.shape[0], r.shape[0])
    if (r <= 0).any():
        raise CameraError(f"radius must be positive, got {r.tolist()}")
    tgt = _as_batch(target, None, "target", device, dims=1)
    az, el = torch.deg2rad(az), torch.deg2rad(el)
    offset = torch.stack(
        [torch.cos(el) * torch.sin(az), torch.sin(el), torch.cos(el) * torch.cos(az)], dim=-1
    )
    return tgt + r.unsqueeze(-1) * offset.expand(batch, 3)


@dataclass
class Cameras:
    """A batch of B perspective cameras.

    view: [B, 4, 4] world to camera; projection: [B, 4, 4] camera to clip; eye: [B, 3].
    azimuth, elevation, radius, fov_y: [B] orbit parameters in degrees / world units when the
    cameras came from an orbit (else None).
    """

    view: torch.Tensor
    projection: torch.Tensor
    eye: torch.Tensor
    azimuth: torch.Tensor | None = None
    elevation: torch.Tensor | None = None
    radius: torch.Tensor | None = None
    fov_y: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.view.shape[0]

    @property
    def device(self) -> torch.device:
        return self.view.device

    @property
    def view_projection(self) -> torch.Tensor:
        """[B, 4, 4] world to clip."""
        return self.projection @ self.view

    def to(self, device: torch.device | str) -> Cameras:
        """The cameras on ``device`` (host to GPU without waiting for the GPU's queue)."""
        from hew.device import to_device

        def move(t):
            return None if t is None else to_device(t, device)

        return Cameras(*(move(getattr(self, f)) for f in self.__dataclass_fields__))

    def __getitem__(self, index) -> Cameras:
        """Select views (an int keeps a batch of one)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)

        def pick(t):
            return None if t is None else t[index]

        return Cameras(*(pick(getattr(self, f)) for f in self.__dataclass_fields__))

    def clip_positions(self, vertices: torch.Tensor) -> torch.Tensor:
        """Clip-space positions [B, V, 4] of world vertices [V, 3] (all views) or [B, V, 3]."""
        if vertices.ndim not in (2, 3) or vertices.shape[-1] != 3:
            raise CameraError(f"vertices must be [V, 3] or [B, V, 3], got {tuple(vertices.shape)}")
        mvp = self.view_projection.to(vertices.dtype)
        homog = torch.cat([vertices, torch.ones_like(vertices[..., :1])], dim=-1)
        if vertices.ndim == 2:
            return torch.einsum("vj,bij->bvi", homog, mvp).contiguous()
        if vertices.shape[0] not in (1, len(self)):
            raise CameraError(
                f"vertices batch {vertices.shape[0]} does not match {len(self)} views"
            )
        return torch.einsum("bvj,bij->bvi", homog, mvp).contiguous()

    def world_to_camera_directions(self, directions: torch.Tensor) -> torch.Tensor:
        """Rotate world directions [B, ..., 3] into camera space (x right, y up, z towards the
        viewer)."""
        rot = self.view[:, :3, :3].to(directions.dtype)
        flat = directions.reshape(directions.shape[0], -1, 3)
        return torch.einsum("bij,bnj->bni", rot, flat).reshape(directions.shape)

    def project(self, points: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Continuous pixel coordinates [B, N, 2] (x right, y down; pixel (x, y) centred at
        (x + 0.5, y + 0.5)) of world points [N, 3] or [B, N, 3]."""
        clip = self.clip_positions(points)
        ndc = clip[..., :2] / clip[..., 3:4]
        return torch.stack(
            [(ndc[..., 0] + 1.0) * 0.5 * width, (1.0 - ndc[..., 1]) * 0.5 * height], dim=-1
        )

    def pixel_rays(self, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
        """World-space rays through every pixel centre: origins [B, H, W, 3] and unit
        directions [B, H, W, 3], with the image conventions of ``hew.render``."""
        device = self.device
        xs = (2.0 * torch.arange(width, device=device) + 1.0) / width - 1.0
        ys = 1.0 - (2.0 * torch.arange(height, device=device) + 1.0) / height
        yn, xn = torch.meshgrid(ys, xs, indexing="ij")
        proj = self.projection
        # Camera-space direction of ndc (xn, yn) on the z = -1 plane (perspective: P[3,2] = -1).
        dx = (xn[None] + proj[:, 0, 2, None, None]) / proj[:, 0, 0, None, None]
        dy = (yn[None] + proj[:, 1, 2, None, None]) / proj[:, 1, 1, None, None]
        d_cam = torch.stack([dx, dy, -torch.ones_like(dx)], dim=-1)
        rot = self.view[:, :3, :3]
        d_world = torch.einsum("bji,bhwj->bhwi", rot, d_cam)
        d_world = d_world / d_world.norm(dim=-1, keepdim=True)
        origins = self.eye[:, None, None, :].expand_as(d_world)
        return origins, d_world


def orbit_cameras(
    azimuth: float | Sequence[float] | torch.Tensor,
    elevation: float | Sequence[float] | torch.Tensor,
    radius: float | Sequence[float] | torch.Tensor,
    fov_y: float | Sequence[float] | torch.Tensor = 45.0,
    target: Sequence[float] | torch.Tensor = (0.0, 0.0, 0.0),
    aspect: float = 1.0,
    near: float = 0.1,
    far: float = 100.0,
    device: torch.device | str | None = None,
) -> Cameras:
    """Cameras orbiting ``target`` [3] (or [B, 3]); scalars broadcast to the batch size given by
    the longest argument. Angles in degrees."""
    args = [
        _as_batch(a, None, n, device)
        for a, n in (
            (azimuth, "azimuth"),
            (elevation, "elevation"),
            (radius, "radius"),
            (fov_y, "fov_y"),
        )
    ]
    tgt = _as_batch(target, None, "target", device, dims=1)
    batch = max([a.shape[0] for a in args] + [tgt.shape[0]])
    for a, n in zip(args, ("azimuth", "elevation", "radius", "fov_y"), strict=True):
        if a.shape[0] not in (1, batch):
            raise CameraError(f"{n} has {a.shape[0]} values, expected 1 or {batch}")
    az, el, r, fov = (a.expand(batch).contiguous() for a in args)
    tgt = tgt.expand(batch, 3)
    eye = orbit_eye(az, el, r, tgt, device=device)
    view = look_at(eye, tgt)
    proj = perspective(fov, aspect, near, far, device=device)
    return Cameras(view, proj, eye, az, el, r, fov)


def sample_orbit_cameras(
    batch: int,
    rng: np.random.Generator | int | None = None,
    azimuth_range: tuple[float, float] = (-180.0, 180.0),
    elevation_range: tuple[float, float] = (-10.0, 45.0),
    radius_range: tuple[float, float] = (2.5, 3.5),
    fov_range: tuple[float, float] = (35.0, 45.0),
    target: Sequence[float] = (0.0, 0.0, 0.0),
    target_jitter: float = 0.0,
    aspect: float = 1.0,
    near: float = 0.1,
    far: float = 100.0,
    device: torch.device | str | None = None,
) -> Cameras:
    """Sample ``batch`` views around a head: azimuth uniform in its range, elevation uniform in
    sin(elevation) (uniform over the sphere band), radius and fov uniform, the look-at target
    displaced uniformly in a cube of half-size ``target_jitter``."""
    if batch <= 0:
        raise CameraError(f"batch must be positive, got {batch}")
    for name, (lo, hi) in (
        ("azimuth_range", azimuth_range),
        ("elevation_range", elevation_range),
        ("radius_range", radius_range),
        ("fov_range", fov_range),
    ):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise CameraError(f"{name} must be a finite (low, high) pair, got {(lo, hi)}")
    if not (-90.0 <= elevation_range[0] and elevation_range[1] <= 90.0):
        raise CameraError(f"elevation_range must lie within [-90, 90], got {elevation_range}")
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    az = gen.uniform(*azimuth_range, batch)
    s_lo, s_hi = np.sin(np.deg2rad(elevation_range))
    el = np.rad2deg(np.arcsin(gen.uniform(s_lo, s_hi, batch)))
    r = gen.uniform(*radius_range, batch)
    fov = gen.uniform(*fov_range, batch)
    tgt = np.asarray(target, np.float64)[None] + gen.uniform(
        -target_jitter, target_jitter, (batch, 3)
    )
    return orbit_cameras(az, el, r, fov, tgt.astype(np.float32), aspect, near, far, device)


def view_labels(
    azimuth: torch.Tensor | np.ndarray | Sequence[float],
    front_half_angle: float = 45.0,
    back_half_angle: float = 45.0,
) -> list[str]:
    """ "front", "side" or "back" per azimuth in degrees, for view-dependent prompts."""
    az = np.asarray(azimuth.detach().cpu() if torch.is_tensor(azimuth) else azimuth, np.float64)
    wrapped = np.abs((az + 180.0) % 360.0 - 180.0)
    return [
        "front" if a <= front_half_angle else "back" if a >= 180.0 - back_half_angle else "side"
        for a in np.atleast_1d(wrapped)
    ]
