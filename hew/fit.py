"""Reference-guided fitting: wrap a template (rig, UVs, blendshapes, landmarks kept) onto a
target mesh of any topology, scale and placement, or onto posed images with masks.

Pipeline:

1. **Similarity alignment** (scale, rotation, translation) of the target into the template's
   frame, :func:`align_similarity`:

   - with target landmarks (MediaPipe ids matching the template's, at least 3; given, or
     detected on the target by ``hew.landmarks.detect_mesh``): the closed-form least-squares
     similarity of the landmark pairs (Umeyama 1991), refitted without the pairs beyond 3x the
     median residual (:func:`robust_umeyama`), then ICP;
   - otherwise (no face found: a warning): moment initialisation (centroids, the ratio of RMS
     radii for the scale) with 48 rotation candidates (the 24 proper rotations between the two
     principal-axis frames, to cover the sign and order ambiguity of PCA, and the 24 axis-aligned
     rotations, for files saved z-up or facing another axis), each refined by a few iterations of
     ICP; the lowest untrimmed symmetric mean distance wins (the trimmed residual cannot tell
     near-symmetric flips apart) and is refined to convergence. The ICP is symmetric (closest
     points both ways, pairs beyond 2.5x the median distance dropped) with a similarity Umeyama
     step per iteration; the last stage is point-to-plane Gauss-Newton on exact closest points
     (point-to-point converges only linearly and stalls where the surfaces slide).
   - image targets: :func:`align_to_images` places the template in the cameras' world by
     triangulating the mask centroids (translation), the mask extents (scale) and the up/front
     hints (rotation), then refines scale, rotation and translation on the silhouettes by
     gradient descent through the rasterizer.

2. **Deformation** (:func:`fit_views`): Adam on the Jacobians J (lr 0.01), the per-face scales W
   (lr 0.015) and the component centroids, against reference views at cameras sampled around
   the head (renders of the aligned target, or the posed images): antialiased silhouettes,
   normal images and optionally depth (``hew.losses.multiview_loss``), plus the regularizers of
   ``hew.losses`` (landmarks, evolving contour, symmetry) and an optional 3D chamfer term.

3. **Outputs** (:func:`write_fit_outputs`): ``avatar.obj`` / ``.mtl`` / ``albedo.png``,
   ``avatar.glb`` with blendshapes carried over by deformation transfer and the skin joints
   moved with the surface, ``landmarks.json``, ``parts.json``, ``alignment.json``,
   ``metrics.json``, ``config.yaml``, ``preview.png`` and ``turntable.gif``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from hew import losses as L
from hew.device import torch_device
from hew.outputs import (
    RunFolder,
    avatar_template,
    format_terms,
    progress_bar,
    render_turntable,
    shaded_views,
    write_avatar,
    write_config,
    write_metrics,
)

__all__ = [
    "FitError",
    "FitConfig",
    "FitResult",
    "Similarity",
    "ReferenceViews",
    "umeyama",
    "robust_umeyama",
    "icp_similarity",
    "align_similarity",
    "check_target_mesh",
    "check_image_views",
    "load_target_landmarks",
    "head_cameras",
    "render_reference_views",
    "fit_views",
    "fit_mesh",
    "detect_target_landmarks",
    "load_image_target",
    "align_to_images",
    "fit_images",
    "fit_metrics",
    "fit_warnings",
    "avatar_template",
    "write_fit_outputs",
    "render_preview",
    "render_turntable",
]


# L_lmk's weight towards a target's landmarks (mean squared distance in the template's units,
# metres for the built-in head) when none is given; chosen on the demo (README, "Fitting").
DEFAULT_LANDMARK_WEIGHT = 1000.0


class FitError(ValueError):
    """A target that cannot be fitted (empty, non-finite, degenerate, unreadable) or a bad
    fitting option."""


# --------------------------------------------------------------------------------------------
# Similarity transforms


@dataclass
class Similarity:
    """``y = scale * rotation @ x + translation`` (rotation [3, 3] proper, translation [3])."""

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.scale = float(self.scale)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(3)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points [N, 3]."""
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def apply_directions(self, directions: np.ndarray) -> np.ndarray:
        """Rotate directions [N, 3] (normals stay unit)."""
        return np.asarray(directions, np.float64) @ self.rotation.T

    def inverse(self) -> Similarity:
        return Similarity(1.0 / self.scale, self.rotation.T,
                          -self.rotation.T @ self.translation / self.scale)

    def compose(self, inner: Similarity) -> Similarity:
        """``self ∘ inner``: first ``inner``, then ``self``."""
        return Similarity(self.scale * inner.scale, self.rotation @ inner.rotation,
                          self.scale * self.rotation @ inner.translation + self.translation)

    @property
    def matrix(self) -> np.ndarray:
        """[4, 4] homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def to_json(self) -> dict:
        return {"scale": self.scale, "rotation": self.rotation.tolist(),
                "translation": self.translation.tolist(), "matrix": self.matrix.tolist()}


def umeyama(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None,
            with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``target ≈ s R source + t`` for paired points [N, 3]
    (Umeyama 1991), optionally weighted [N]. Raises FitError for fewer than 3 pairs or
    collinear points."""
    src = np.asarray(source, np.float64)
    dst = np.asarray(target, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise FitError(f"umeyama needs two [N, 3] arrays of pairs, got {src.shape}, {dst.shape}")
    if len(src) < 3:
        raise FitError(f"a similarity needs at least 3 point pairs, got {len(src)}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    var_s = float(w @ (xs * xs).sum(1))
    if var_s <= 0 or d[1] <= 1e-12 * max(d[0], 1e-300):
        raise FitError("the point pairs are (nearly) collinear: a rotation is not determined")
    e = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2] = -1.0
    rot = u @ np.diag(e) @ vt
    scale = float((d * e).sum() / var_s) if with_scale else 1.0
    return Similarity(scale, rot, mu_d - scale * rot @ mu_s)


def robust_umeyama(source: np.ndarray, target: np.ndarray, iterations: int = 10,
                   threshold: float = 3.0) -> tuple[Similarity, np.ndarray]:
    """``umeyama`` robust to a few bad pairs (a mislocated landmark): refit on the pairs whose
    residual is at most ``threshold`` times the median residual (of the last fit) until the
    inliers stop changing. Returns (transform, inliers [N] bool)."""
    src = np.asarray(source, np.float64)
    dst = np.asarray(target, np.float64)
    keep = np.ones(len(src), dtype=bool)
    t = umeyama(src, dst)
    for _ in range(iterations):
        r = np.linalg.norm(t.apply(src) - dst, axis=1)
        new = r <= threshold * max(float(np.median(r)), 1e-300)
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
        t = umeyama(src[keep], dst[keep])
    return t, keep


def _signed_permutations() -> list[np.ndarray]:
    """The 48 matrices that permute and flip the coordinate axes (proper and improper)."""
    import itertools

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            mats.append(m)
    return mats


def _proper_signed_permutations() -> list[np.ndarray]:
    """The 24 rotation matrices that permute and flip the coordinate axes."""
    import itertools

    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[np.arange(3), perm] = signs
            if np.linalg.det(m) > 0:
                mats.append(m)
    return mats


def icp_similarity(moving: np.ndarray, fixed: np.ndarray, init: Similarity,
                   iterations: int = 30, with_scale: bool = True, trim: float = 2.5,
                   moving_landmarks: np.ndarray | None = None,
                   fixed_landmarks: np.ndarray | None = None, landmark_weight: float = 10.0,
                   tol: float = 1e-6, moving_mesh: tuple | None = None,
                   fixed_mesh: tuple | None = None) -> tuple[Similarity, float]:
    """Refine ``init`` (mapping ``moving`` points [N, 3] onto ``fixed`` points [M, 3]) by
    symmetric ICP: closest points both ways, pairs farther than ``trim`` times the median
    distance dropped, a weighted Umeyama step per iteration; landmark pairs (``[L, 3]`` each),
    when given, join every step with ``landmark_weight`` times the weight of a surface pair.
    With ``moving_mesh`` / ``fixed_mesh`` ((V, F) of the surfaces the points were sampled
    from) the closest points are exact points on the other surface instead of its samples,
    which removes the sampling noise from the estimate. Returns the transform and its RMS
    residual over the kept pairs (in fixed units)."""
    from scipy.spatial import cKDTree

    fixed = np.asarray(fixed, np.float64)
    moving = np.asarray(moving, np.float64)
    fixed_tree = cKDTree(fixed) if fixed_mesh is None else None

    def pairs(t: Similarity):
        moved = t.apply(moving)
        if fixed_mesh is None:
            d1, i1 = fixed_tree.query(moved)
            c1 = fixed[i1]
        else:
            d1, _, c1 = _closest_points(moved, *fixed_mesh)
        if moving_mesh is None:
            d2, i2 = cKDTree(moved).query(fixed)
            c2 = moving[i2]
        else:
            mv = t.apply(moving_mesh[0])
            d2, _, c2 = _closest_points(fixed, mv, moving_mesh[1])
            c2 = t.inverse().apply(c2)
        src = np.concatenate([moving, c2])
        dst = np.concatenate([c1, fixed])
        d = np.concatenate([d1, d2])
        keep = d <= trim * max(np.median(d), 1e-300)
        return src[keep], dst[keep], d[keep]

    t = init
    prev = math.inf
    for _ in range(iterations):
        src, dst, d = pairs(t)
        wts = np.ones(len(src))
        if moving_landmarks is not None and fixed_landmarks is not None:
            src = np.concatenate([src, moving_landmarks])
            dst = np.concatenate([dst, fixed_landmarks])
            wts = np.concatenate([wts, np.full(len(moving_landmarks),
                                               landmark_weight * len(wts) / 1000.0)])
        rms = float(np.sqrt(np.mean(d * d)))
        t = umeyama(src, dst, wts, with_scale)
        if abs(prev - rms) <= tol * max(rms, 1e-300):
            break
        prev = rms
    _, _, d = pairs(t)
    return t, float(np.sqrt(np.mean(d * d)))


def _icp_point_to_plane(moving: np.ndarray, fixed: np.ndarray, init: Similarity,
                        moving_mesh: tuple, fixed_mesh: tuple, iterations: int = 150,
                        trim: float = 2.5, tol: float = 1e-10) -> tuple[Similarity, float]:
    """Refine ``init`` (mapping ``moving`` samples [N, 3] of ``moving_mesh`` onto ``fixed``
    samples [M, 3] of ``fixed_mesh``) by symmetric point-to-plane Gauss-Newton: exact closest
    points both ways, pairs farther than ``trim`` times the median distance dropped, each step
    the linearised least-squares update of scale, rotation and translation. Returns the
    transform and the RMS closest-point distance over the kept pairs (in fixed units)."""
    import igl

    gv, gf = (np.asarray(a) for a in moving_mesh)
    tv, tf = (np.asarray(a) for a in fixed_mesh)
    fixed_normals = igl.per_face_normals(tv, tf, np.ones(3) / np.sqrt(3))
    moving_normals = igl.per_face_normals(gv, gf, np.ones(3) / np.sqrt(3))
    size = float(np.ptp(fixed, axis=0).max())

    def pairs(t: Similarity):
        y1 = t.apply(moving)  # moved points, matched to the fixed surface
        d1, face1, c1 = _closest_points(y1, tv, tf)
        d2, face2, y2 = _closest_points(fixed, t.apply(gv), gf)  # fixed matched to moved
        y = np.concatenate([y1, y2])
        c = np.concatenate([c1, fixed])
        n = np.concatenate([fixed_normals[face1], t.apply_directions(moving_normals[face2])])
        d = np.concatenate([d1, d2])
        keep = d <= trim * max(np.median(d), 1e-300)
        return y[keep], c[keep], n[keep], d[keep]

    t = init
    for _ in range(iterations):
        y, c, n, _ = pairs(t)
        mu = y.mean(0)
        yc = y - mu  # linearise about the centroid: better conditioned
        # residual (y' - c).n with y' = mu + (1 + ds)(yc + w x yc) + dt, to first order
        a = np.column_stack([(yc * n).sum(1), np.cross(yc, n), n])
        b = -((y - c) * n).sum(1)
        x = np.linalg.lstsq(a, b, rcond=None)[0]
        ds, w, dt = x[0], x[1:4], x[4:]
        angle = float(np.linalg.norm(w))
        rot = np.eye(3)
        if angle > 0:
            k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / angle
            rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
        step = Similarity(1.0 + ds, rot, mu + dt - (1.0 + ds) * rot @ mu)
        t = step.compose(t)
        if angle + abs(ds) + float(np.linalg.norm(dt)) / size <= tol:
            break
    _, _, _, d = pairs(t)
    return t, float(np.sqrt(np.mean(d * d)))


def _closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    import igl

    d2, face, closest = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, np.float64), np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64))
    return np.sqrt(np.maximum(d2, 0.0)), face, np.asarray(closest)


def check_target_mesh(vertices, faces, what: str = "target") -> tuple[np.ndarray, np.ndarray]:
    """Validate a target mesh for fitting: non-empty, finite, faces in range, some area, not
    flat. Returns float64 vertices [V, 3] and int64 faces [F, 3]; FitError says what is
    wrong."""
    v = np.asarray(vertices, dtype=np.float64) if vertices is not None else np.zeros((0, 3))
    f = np.asarray(faces) if faces is not None else np.zeros((0, 3), np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise FitError(f"{what} has no vertices (shape {v.shape}); give a triangle mesh")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise FitError(f"{what} has no triangles (faces shape {f.shape}); a point cloud cannot "
                       "be rendered: give a triangle mesh")
    if not np.issubdtype(f.dtype, np.integer):
        raise FitError(f"{what}: faces must be integer vertex indices, got {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise FitError(f"{what}: face indices must lie in [0, {len(v)}), found "
                       f"[{f.min()}, {f.max()}]")
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise FitError(f"{what} has {int(bad.sum())} vertices with non-finite coordinates "
                       f"(first rows {np.flatnonzero(bad)[:5].tolist()}); repair the file")
    used = v[np.unique(f)]
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    extent = float(np.linalg.norm(used.max(0) - used.min(0)))
    if extent <= 0 or area.sum() <= 1e-12 * extent * extent:
        raise FitError(f"{what} is degenerate: all of its {len(f)} triangles have zero area")
    sv = np.linalg.svd(used - used.mean(0), compute_uv=False)
    if sv[2] <= 1e-6 * sv[0]:
        raise FitError(f"{what} is flat (all vertices on one plane): a head cannot be aligned "
                       "to it")
    return v, f


def align_similarity(template_vertices: np.ndarray, template_faces: np.ndarray,
                     target_vertices: np.ndarray, target_faces: np.ndarray, *,
                     template_landmarks: np.ndarray | None = None,
                     target_landmarks: np.ndarray | None = None,
                     samples: int = 4000, rng: np.random.Generator | int | None = 0,
                     candidates_iterations: int = 8, iterations: int = 40, refine: int = 3,
                     final_iterations: int = 150,
                     ) -> tuple[Similarity, dict]:
    """The similarity that maps the target into the template's frame (see the module notes).

    template_* / target_*: triangle meshes ([V, 3], [F, 3]); optional paired landmarks
    ``template_landmarks`` / ``target_landmarks`` [L, 3] (same order, L >= 3). Returns
    ``(transform, info)`` with ``info`` = {"method", "rms" (residual in template units),
    "candidates"}."""
    tv, tf = check_target_mesh(template_vertices, template_faces, "template")
    gv, gf = check_target_mesh(target_vertices, target_faces)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    fixed = L.surface_points(tv, tf, *L.sample_surface(tv, tf, samples, gen))
    moving = L.surface_points(gv, gf, *L.sample_surface(gv, gf, samples, gen))
    if template_landmarks is not None and target_landmarks is not None:
        lt = np.asarray(template_landmarks, np.float64)
        lg = np.asarray(target_landmarks, np.float64)
        if lt.shape != lg.shape or len(lt) < 3:
            raise FitError(f"landmark alignment needs >= 3 paired landmarks, got {lt.shape} "
                           f"and {lg.shape}")
        init, inliers = robust_umeyama(lg, lt)
        t, rms = icp_similarity(moving, fixed, init, final_iterations,
                                moving_landmarks=lg[inliers], fixed_landmarks=lt[inliers],
                                moving_mesh=(gv, gf), fixed_mesh=(tv, tf), tol=1e-9)
        return t, {"method": "landmarks+icp", "rms": rms, "candidates": 1,
                   "landmarks": int(len(lg)), "landmark_inliers": int(inliers.sum())}

    def frame(points):
        mu = points.mean(0)
        x = points - mu
        _, vecs = np.linalg.eigh(x.T @ x / len(x))
        return mu, vecs[:, ::-1], float(np.sqrt((x * x).sum(1).mean()))

    mu_f, e_f, r_f = frame(fixed)
    mu_m, e_m, r_m = frame(moving)
    scale = r_f / r_m
    # Every rotation taking the target's principal axes onto the template's: e_f P e_m^T over
    # the 48 signed permutations P, keeping the 24 proper ones (eigh's bases may be
    # left-handed, so P's own determinant does not decide; flipping a world axis instead
    # would break the axis correspondence).
    rotations = [r for r in (e_f @ p @ e_m.T for p in _signed_permutations())
                 if np.linalg.det(r) > 0]
    rotations += _proper_signed_permutations()
    # A few cheap ICP iterations on a subsample rank the candidates; the best few are refined
    # to convergence (a single short run can stop in a neighbouring basin).
    sub_f, sub_m = fixed[: samples // 3], moving[: samples // 3]
    # Candidates are ranked by the untrimmed symmetric mean distance: the ICP's own trimmed
    # residual drops exactly the pairs that tell a near-symmetric shape's flipped poses apart
    # (a 180-degree turn of an ellipsoid with bumps fits the ellipsoid and trims the bumps).
    from scipy.spatial import cKDTree

    trees = {len(sub_f): cKDTree(sub_f), len(fixed): cKDTree(fixed)}

    def score(t: Similarity, mov: np.ndarray, fix: np.ndarray) -> float:
        moved = t.apply(mov)
        return float(trees[len(fix)].query(moved)[0].mean()
                     + cKDTree(moved).query(fix)[0].mean())

    ranked = []
    for rot in rotations:
        init = Similarity(scale, rot, mu_f - scale * rot @ mu_m)
        t0, _ = icp_similarity(sub_m, sub_f, init, candidates_iterations)
        ranked.append((t0, score(t0, sub_m, sub_f)))
    ranked.sort(key=lambda pair: pair[1])
    refined = [icp_similarity(moving, fixed, t0, iterations // 2)[0] for t0, _ in ranked[:refine]]
    t = min(refined, key=lambda t1: score(t1, moving, fixed))
    # Last, exact closest points on both surfaces (no sampling noise in the estimate), by
    # point-to-plane Gauss-Newton: point-to-point ICP converges only linearly and stalls
    # where the surfaces can slide along each other (degrees off after 150 iterations).
    t, rms = _icp_point_to_plane(moving, fixed, t, (gv, gf), (tv, tf), final_iterations)
    return t, {"method": "moments+icp", "rms": rms, "candidates": len(rotations)}


# --------------------------------------------------------------------------------------------
# Reference views


@dataclass
class ReferenceViews:
    """Reference images at known cameras, in the template's frame.

    cameras: ``hew.cameras.Cameras`` [K]; mask [K, H, W, 1] in [0, 1]; normals [K, H, W, 3]
    unit world normals (zero outside) or None; depth [K, H, W, 1] distance along the viewing
    axis or None."""

    cameras: object
    mask: torch.Tensor
    normals: torch.Tensor | None = None
    depth: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.mask.shape[0]

    @property
    def resolution(self) -> tuple[int, int]:
        return int(self.mask.shape[1]), int(self.mask.shape[2])

    def select(self, index: torch.Tensor) -> tuple[object, dict]:
        idx = index.to(self.mask.device)
        cams = self.cameras[idx]
        ref = {"mask": self.mask[idx],
               "normals": None if self.normals is None else self.normals[idx],
               "depth": None if self.depth is None else self.depth[idx]}
        return cams, ref


def head_cameras(vertices: np.ndarray, count: int, rng: np.random.Generator | int | None = 0,
                 elevation_range: tuple[float, float] = (-15.0, 40.0),
                 azimuth_range: tuple[float, float] = (-180.0, 180.0), fov: float = 30.0,
                 device=None):
    """``count`` orbit cameras around a head [V, 3] (template frame: +y up, face along +z):
    azimuths stratified over ``azimuth_range`` (jittered), elevations uniform in sin over the
    range, radius so the bounding sphere fills about 90 % of the field of view."""
    from hew.cameras import orbit_cameras

    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    center = 0.5 * (lo + hi)
    radius_bound = 0.5 * float(np.linalg.norm(hi - lo))
    dist = radius_bound / math.sin(math.radians(fov) * 0.5) * 1.05
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    a0, a1 = azimuth_range
    az = a0 + (a1 - a0) * (np.arange(count) + gen.random(count)) / count
    s0, s1 = np.sin(np.deg2rad(elevation_range))
    el = np.rad2deg(np.arcsin(gen.uniform(s0, s1, count)))
    return orbit_cameras(az, el, dist, fov, center.astype(np.float32),
                         near=max(dist - 2 * radius_bound, 1e-3 * dist) * 0.5,
                         far=(dist + 2 * radius_bound) * 2.0, device=device)


@torch.no_grad()
def render_reference_views(vertices: np.ndarray, faces: np.ndarray, cameras, resolution: int,
                           depth: bool = False, batch: int = 8) -> ReferenceViews:
    """Render a target mesh (any topology) at ``cameras``: masks, world normals (and depth)."""
    from hew import render

    dev = cameras.device
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32, device=dev)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int32, device=dev)
    wings = render.edge_wings(f)
    masks, normals, depths = [], [], []
    for start in range(0, len(cameras), batch):
        cams = cameras[start:start + batch]
        out = L.render_geometry(v, f, cams, resolution, wings=wings, depth=depth)
        masks.append(out["mask"])
        # A scan's winding may be inconsistent: orient normals towards the camera.
        n = out["normals"]
        origins, dirs = cams.pixel_rays(*out["mask"].shape[1:3])
        facing = (n * dirs).sum(-1, keepdim=True)
        normals.append(torch.where(facing > 0, -n, n))
        if depth:
            depths.append(out["depth"])
    return ReferenceViews(cameras, torch.cat(masks), torch.cat(normals),
                          torch.cat(depths) if depth else None)


# --------------------------------------------------------------------------------------------
# The fit


@dataclass
class FitConfig:
    """Options of a fit (all have working defaults; ``hew fit --help`` lists them too).

    mode: deformation parameterisation, "jw" (H = W J, the paper's), "s", "j" or
    "displacement". steps: optimisation steps; views_per_step: cameras per step; views: size of
    the pool of reference views rendered from a mesh target; resolution: render size.
    lr_j / lr_w: Adam learning rates of J and W. The paper's 0.01 / 0.015 suit 20,000 noisy SDS
    steps; a fit's gradients are consistent and a few hundred steps at 0.003 / 0.005 converge
    without crumpling the closed lips and cavities (0.01 self-intersects there). lr_centroid and
    lr_offsets are relative to the template's bounding-box diagonal. Weights: silhouette,
    normal, depth (reference terms), landmark (L_lmk against the target's landmarks when it has
    them, else the template's; None: ``DEFAULT_LANDMARK_WEIGHT`` with target landmarks,
    detected or given, and 0 without), contour (L_op, reference refreshed every
    contour_refresh steps), symmetry (soft loss through the mirror map), chamfer (3D, mesh
    targets) and penetration (``hew.losses.PenetrationTerm``: surfaces near each other at
    rest, the closed lips and the mouth cavity behind them, stay on their side; 0 turns it off).
    symmetrize: project J, W and centroids onto their mirror-symmetric part every step.
    detect_landmarks: a mesh target without given landmarks gets MediaPipe's
    (``hew.landmarks.detect_mesh``) for the alignment and L_lmk.
    """

    mode: str = "jw"
    steps: int = 300
    views_per_step: int = 4
    views: int = 48
    resolution: int = 128
    lr_j: float = 0.003
    lr_w: float = 0.005
    lr_centroid: float = 0.005
    lr_offsets: float = 0.001
    silhouette: float = 1.0
    normal: float = 0.5
    depth: float = 0.0
    landmark: float | None = None
    contour: float = 0.0
    contour_refresh: int = 300
    symmetry: float = 0.0
    symmetrize: bool = False
    chamfer: float = 0.0
    chamfer_samples: int = 3000
    penetration: float = 1.0
    elevation_range: tuple[float, float] = (-15.0, 40.0)
    azimuth_range: tuple[float, float] = (-180.0, 180.0)
    fov: float = 30.0
    decay_start: float = 0.7
    seed: int = 0
    device: str | None = None
    detect_landmarks: bool = True

    def __post_init__(self):
        from hew.deform import MODES
        from hew.settings import convert_fields

        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in convert_fields(FitConfig, values, FitError).items():
            setattr(self, name, value)  # typed as declared ("1e-3" from a file is a number)
        if self.mode not in MODES:
            raise FitError(f"mode must be one of {MODES}, got {self.mode!r}")
        for name in ("steps", "views_per_step", "views", "resolution", "contour_refresh"):
            if int(getattr(self, name)) <= 0:
                raise FitError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("lr_j", "lr_w", "lr_centroid", "lr_offsets", "silhouette", "normal",
                     "depth", "landmark", "contour", "symmetry", "chamfer", "penetration"):
            if name == "landmark" and self.landmark is None:
                continue
            value = float(getattr(self, name))
            if not math.isfinite(value) or value < 0:
                raise FitError(f"{name} must be a finite number >= 0, got {value}")

    def to_json(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in dataclasses.asdict(self).items()}

    def landmark_weight(self, target_landmarks: bool) -> float:
        """L_lmk's weight: ``landmark`` when set, else the default for a target with (or
        without) landmarks."""
        if self.landmark is not None:
            return float(self.landmark)
        return DEFAULT_LANDMARK_WEIGHT if target_landmarks else 0.0


@dataclass
class FitResult:
    """vertices [V, 3] of the fitted avatar (template frame); state: the DeformationState;
    history: per-step loss terms; alignment: target -> template similarity (None when the
    target was given in the template frame); seconds: wall time of the optimisation."""

    vertices: np.ndarray
    state: object
    history: list[dict]
    alignment: Similarity | None = None
    alignment_info: dict = field(default_factory=dict)
    seconds: float = 0.0
    reference: ReferenceViews | None = None


def fit_views(
    template,
    reference: ReferenceViews,
    config: FitConfig | None = None,
    *,
    target_landmarks: np.ndarray | None = None,
    landmark_rows: np.ndarray | None = None,
    target_points: np.ndarray | None = None,
    model=None,
    gradient_hook: Callable[[int, dict], None] | None = None,
    extra_loss: Callable[[int, dict, object], torch.Tensor] | None = None,
    progress: bool = True,
) -> FitResult:
    """Deform ``template`` (a ``HeadTemplate``) to match ``reference`` views (template frame).

    target_landmarks [L, 3] with landmark_rows [L] (rows of ``template.landmarks``): L_lmk pulls
    those landmarks onto the target's; without them the landmark term (if weighted) holds the
    template's landmarks. target_points [N, 3]: surface samples of the target for the chamfer
    term. gradient_hook(step, parameters) runs after backward and before the optimiser step
    (the ablation adds noise there). extra_loss(step, rendered, cameras) adds a term computed
    from this step's render (``hew.losses.render_geometry``'s dict; ``bench/ablation.py`` adds
    SDS-like image-space noise through it). Returns a FitResult."""
    from hew.deform import DeformationState
    from hew.model import DeformModel
    from hew.render import edge_wings

    cfg = config or FitConfig()
    dev = reference.mask.device
    if model is None:
        model = DeformModel(template.vertices, template.faces, device=_wp_alias(dev),
                            dtype="float32")
    state = DeformationState(model, cfg.mode)
    params = state.parameters()
    diag = float(np.linalg.norm(template.vertices.max(0) - template.vertices.min(0)))
    groups = []
    if cfg.mode == "displacement":
        groups.append({"params": [params["offsets"]], "lr": cfg.lr_offsets * diag})
    else:
        groups.append({"params": [params["j"]], "lr": cfg.lr_j})
        groups.append({"params": [params["centroids"]], "lr": cfg.lr_centroid * diag})
        if "w" in params:
            groups.append({"params": [params["w"]], "lr": cfg.lr_w})
    for g in groups:
        for p in g["params"]:
            p.requires_grad_(True)
        g["initial_lr"] = g["lr"]
    opt = torch.optim.Adam(groups)

    faces = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    wings = edge_wings(faces)
    weights = {"silhouette": cfg.silhouette, "normal": cfg.normal, "depth": cfg.depth}
    need_depth = cfg.depth > 0 and reference.depth is not None
    lmk = None
    landmark_weight = cfg.landmark_weight(target_landmarks is not None)
    if landmark_weight > 0:
        lmk = L.LandmarkRegularizer(template, reference=target_landmarks, rows=landmark_rows,
                                    device=dev)
    contour = None
    if cfg.contour > 0:
        contour = L.EvolvingContour(torch.as_tensor(template.vertices, device=dev), faces,
                                    cfg.contour_refresh)
    mirror = None
    face_mirror = None
    if cfg.symmetry > 0 or cfg.symmetrize:
        if template.mirror is None:
            raise FitError(f"template {template.name!r} has no mirror map: symmetry is not "
                           "available; drop --symmetry/--symmetrize")
        mirror = torch.as_tensor(template.mirror, device=dev).long()
        center = float(np.mean(template.vertices[:, 0] + template.vertices[template.mirror, 0])
                       / 2.0)
        face_mirror = torch.as_tensor(  # on the device once: no per-step copy
            template.mirror if cfg.mode == "displacement"
            else L.mirror_faces(template.faces, template.mirror), device=dev).long()
    chamfer_target = None
    if cfg.chamfer > 0:
        if target_points is None:
            raise FitError("the chamfer term needs a target mesh (it is not available for "
                           "image targets)")
        chamfer_target = torch.as_tensor(target_points, dtype=torch.float32, device=dev)
        sample_faces, sample_bary = L.sample_surface(template.vertices, template.faces,
                                                     cfg.chamfer_samples, cfg.seed)

    penetration = None
    if cfg.penetration > 0:
        penetration = L.PenetrationTerm(template.vertices, template.faces, device=dev)

    gen = torch.Generator().manual_seed(cfg.seed)
    k = min(cfg.views_per_step, len(reference))
    history: list[dict] = []
    bar = _progress(cfg.steps, progress, "fit")
    start = time.perf_counter()
    for step in range(cfg.steps):
        # Cosine decay of every learning rate over the last part of the run.
        frac = step / max(cfg.steps - 1, 1)
        if frac > cfg.decay_start:
            u = (frac - cfg.decay_start) / max(1.0 - cfg.decay_start, 1e-9)
            factor = 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * u))
            for g in opt.param_groups:
                g["lr"] = g["initial_lr"] * factor
        opt.zero_grad(set_to_none=True)
        index = torch.randperm(len(reference), generator=gen)[:k]
        cams, ref = reference.select(index)
        verts = state.vertices().float()
        out = L.render_geometry(verts, faces, cams, reference.resolution, wings=wings,
                                depth=need_depth)
        terms = L.multiview_loss(out, ref, weights)
        loss = terms.pop("total")
        if lmk is not None:
            terms["landmark"] = landmark_weight * lmk(verts)
        if contour is not None:
            terms["contour"] = cfg.contour * contour.loss(out["mask"], cams, reference.resolution,
                                                          step, verts)
        if cfg.symmetry > 0:
            terms["symmetry"] = cfg.symmetry * L.symmetry_loss(verts, mirror, 0, center) / (
                diag * diag)
        if chamfer_target is not None:
            pts = L.surface_points(verts, template.faces, sample_faces, sample_bary)
            terms["chamfer"] = cfg.chamfer * L.chamfer_loss(pts, chamfer_target) / (diag * diag)
        if penetration is not None:
            terms["penetration"] = cfg.penetration * penetration(verts, step)
        if extra_loss is not None:
            terms["extra"] = extra_loss(step, out, cams)
        loss = sum(terms.values())
        if not torch.isfinite(loss):
            raise FitError(f"the loss became non-finite at step {step} ({_fmt(terms)}); lower "
                           "the learning rates")
        loss.backward()
        if gradient_hook is not None:
            gradient_hook(step, params)
        opt.step()
        if face_mirror is not None and cfg.symmetrize:
            L.symmetrize_deformation(state, face_mirror, 0, center)
        record = {k2: float(v.detach()) for k2, v in terms.items()}
        record["total"] = float(loss.detach())
        history.append(record)
        if bar is not None:
            bar.set_postfix_str(_fmt(record), refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - start
    with torch.no_grad():
        final = state.vertices().double().cpu().numpy()
    return FitResult(final, state, history, seconds=seconds, reference=reference)


def _wp_alias(dev: torch.device) -> str:
    return "cpu" if dev.type == "cpu" else f"cuda:{dev.index or 0}"


def _fmt(terms: dict) -> str:
    return format_terms(terms)


def _progress(total: int, enabled: bool, desc: str):
    return progress_bar(total, enabled, desc)


def _read_json(path: str | Path, what: str):
    """A user's JSON file, parsed; FitError naming the file when it is missing or not JSON."""
    from hew.io import input_file

    try:
        path = input_file(path, what)
        return json.loads(path.read_bytes().decode("utf-8-sig"))
    except FileNotFoundError as exc:
        raise FitError(str(exc)) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FitError(f"{path}: not valid JSON ({exc})") from exc


def load_target_landmarks(path: str | Path) -> dict:
    """A ``--target-landmarks`` file: ``{"ids": [L MediaPipe ids], "positions": [[x, y, z] x
    L]}`` (``landmarks.json`` as hew writes it qualifies); FitError naming what is wrong."""
    data = _read_json(path, "landmark JSON file")
    _check_target_landmarks(data, str(path))
    return data


def _check_target_landmarks(data, where: str) -> tuple[np.ndarray, np.ndarray]:
    """(ids [L] int64, positions [L, 3] float64) of a target-landmark dict, checked."""
    form = 'a JSON object {"ids": [L MediaPipe ids], "positions": [[x, y, z], ... L rows]}'
    if not isinstance(data, dict) or "ids" not in data or "positions" not in data:
        got = (f"an object with keys {sorted(data)[:6]}" if isinstance(data, dict)
               else _json_kind(data))
        raise FitError(f"{where}: target landmarks must be {form}, got {got}")
    try:
        ids = np.asarray(data["ids"])
        pos = np.asarray(data["positions"], dtype=np.float64)
    except (TypeError, ValueError):
        ids = pos = np.zeros(0)
    if ids.ndim != 1 or not (np.issubdtype(ids.dtype, np.integer) or len(ids) == 0):
        raise FitError(f"{where}: target landmarks' 'ids' must be a list of integer MediaPipe "
                       f"ids, got {str(data['ids'])[:60]}")
    if pos.shape != (len(ids), 3) or not np.all(np.isfinite(pos)):
        raise FitError(f"{where}: target landmarks' 'positions' must be {len(ids)} rows of 3 "
                       f"finite numbers (one per id), got shape {pos.shape}")
    return ids.astype(np.int64), pos


def _landmark_pairs(template, target_landmarks: dict | None):
    """(rows into template.landmarks, target positions [L, 3]) of landmarks on the template's
    surface that the target also has; (None, None) without target landmarks."""
    if target_landmarks is None:
        return None, None
    if template.landmarks is None:
        raise FitError(f"target landmarks were given but template {template.name!r} has none")
    ids, pos = _check_target_landmarks(target_landmarks, "target landmarks")
    row_of = {int(i): r for r, i in enumerate(template.landmarks.ids.tolist())}
    rows, keep = [], []
    for j, i in enumerate(ids.tolist()):
        if i in row_of:
            rows.append(row_of[i])
            keep.append(j)
    if len(rows) < 3:
        raise FitError(f"target landmarks: only {len(rows)} of their ids are on template "
                       f"{template.name!r}; need at least 3 (MediaPipe Face Mesh ids)")
    return np.asarray(rows), pos[keep]


def detect_target_landmarks(vertices: np.ndarray, faces: np.ndarray
                            ) -> tuple[dict | None, dict]:
    """MediaPipe's landmarks on a target mesh [V, 3] / [F, 3] (``hew.landmarks.detect_mesh``)
    as ``fit_mesh``'s ``target_landmarks`` ({"ids", "positions"}: the surface landmarks 0..467
    whose views agree, spread at most 10 % of the interocular distance; the iris points are
    left out, they lie in the eyes, which many heads leave open), and what happened
    ({"found", "landmarks", "views", "confidence", "seconds"}). Where no face is found (or
    MediaPipe is not installed) it warns and returns (None, info): the fit aligns by moments +
    ICP instead."""
    import warnings

    from hew import landmarks as LM

    start = time.perf_counter()
    try:
        found = LM.detect_mesh(vertices, faces, what="target")
    except (LM.NoFaceFound, LM.LandmarksUnavailable) as exc:
        warnings.warn(f"{exc}. Aligning the target by moments + ICP instead, which can put the "
                      "face on the back of the head: check preview.png", stacklevel=2)
        return None, {"found": False, "reason": str(exc),
                      "seconds": round(time.perf_counter() - start, 3)}
    keep = (found.ids < 468) & ~(found.spread > 0.1 * found.interocular)
    return ({"ids": found.ids[keep], "positions": found.positions[keep]},
            {"found": True, "landmarks": int(keep.sum()), "views": found.views,
             "views_tried": found.views_tried, "confidence": round(found.confidence, 4),
             "seconds": round(time.perf_counter() - start, 3)})


def fit_mesh(
    template,
    target_vertices: np.ndarray,
    target_faces: np.ndarray,
    config: FitConfig | None = None,
    *,
    target_landmarks: dict | None = None,
    align: bool = True,
    progress: bool = True,
    gradient_hook: Callable[[int, dict], None] | None = None,
) -> FitResult:
    """Fit ``template`` to a target mesh of any topology, scale and placement.

    target_landmarks: optional {"ids": [L] MediaPipe ids, "positions": [L, 3] in the target's
    frame} (used for the alignment and as L_lmk's reference); without them, and with
    ``config.detect_landmarks``, MediaPipe's are detected on the target
    (:func:`detect_target_landmarks`; moments + ICP with a warning where no face is found).
    align=False takes the target as already in the template's frame. The result's
    ``alignment`` maps the target into the template frame, where the avatar lives."""
    cfg = config or FitConfig()
    tv, tf = check_target_mesh(target_vertices, target_faces)
    detection = None
    if target_landmarks is None and cfg.detect_landmarks and template.landmarks is not None:
        target_landmarks, detection = detect_target_landmarks(tv, tf)
    rows, lm_target = _landmark_pairs(template, target_landmarks)
    alignment, info = Similarity(), {"method": "none"}
    if align:
        lm_template = None if rows is None else template.landmark_positions()[rows]
        alignment, info = align_similarity(template.vertices, template.faces, tv, tf,
                                           template_landmarks=lm_template,
                                           target_landmarks=lm_target, rng=cfg.seed)
    if detection is not None:
        info["landmark_detection"] = detection
    aligned = alignment.apply(tv)
    lm_aligned = None if lm_target is None else alignment.apply(lm_target)
    if detection is not None and lm_aligned is not None:
        # L_lmk pulls towards the landmarks the aligned pairs agree on (a detection can
        # misplace a few, and the template's and the target's faces differ)
        r = np.linalg.norm(lm_aligned - template.landmark_positions()[rows], axis=1)
        keep = r <= 3.0 * np.median(r)
        rows, lm_aligned = rows[keep], lm_aligned[keep]
    dev = torch_device(cfg.device)
    cams = head_cameras(np.concatenate([template.vertices, aligned]), cfg.views, cfg.seed,
                        cfg.elevation_range, cfg.azimuth_range, cfg.fov, device=dev)
    reference = render_reference_views(aligned, tf, cams, cfg.resolution, depth=cfg.depth > 0)
    points = None
    if cfg.chamfer > 0:
        points = L.surface_points(aligned, tf, *L.sample_surface(aligned, tf,
                                                                 cfg.chamfer_samples, cfg.seed))
    result = fit_views(template, reference, cfg, target_landmarks=lm_aligned,
                       landmark_rows=rows, target_points=points, progress=progress,
                       gradient_hook=gradient_hook)
    result.alignment, result.alignment_info = alignment, info
    return result


# --------------------------------------------------------------------------------------------
# Posed images


def _read_float_image(path: Path) -> np.ndarray:
    """[H, W, C] float32 (uint8 files scaled to [0, 1]; .npy arrays as stored)."""
    if path.suffix.lower() == ".npy":
        try:
            a = np.load(path, allow_pickle=False).astype(np.float32)
        except (OSError, ValueError, TypeError) as exc:
            raise FitError(f"cannot read {path} as a numeric .npy array ({exc})") from exc
        if a.ndim not in (2, 3):
            raise FitError(f"{path}: an image array must be [H, W] or [H, W, C], got {a.shape}")
        return a[..., None] if a.ndim == 2 else a
    import OpenImageIO as oiio

    buf = oiio.ImageBuf(str(path))
    if buf.has_error:
        raise FitError(f"cannot read image {path}: {buf.geterror()}")
    a = buf.get_pixels(oiio.FLOAT)
    return np.asarray(a, dtype=np.float32).reshape(buf.spec().height, buf.spec().width, -1)


def _resize(image: np.ndarray, height: int, width: int, nearest: bool = False) -> np.ndarray:
    t = torch.as_tensor(image, dtype=torch.float32).permute(2, 0, 1)[None]
    mode = "nearest" if nearest else "area"
    return torch.nn.functional.interpolate(t, size=(height, width), mode=mode)[0].permute(
        1, 2, 0).numpy()


def _intrinsics_projection(fx, fy, cx, cy, width, height, near, far) -> np.ndarray:
    """OpenGL projection [4, 4] of a pinhole camera in pixels (OpenCV intrinsics, pixel
    centres at half-integers) with hew's image convention (row 0 at the top)."""
    p = np.zeros((4, 4))
    p[0, 0] = 2.0 * fx / width
    p[0, 2] = 1.0 - 2.0 * cx / width
    p[1, 1] = 2.0 * fy / height
    p[1, 2] = 2.0 * cy / height - 1.0
    p[2, 2] = (far + near) / (near - far)
    p[2, 3] = 2.0 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


def _json_kind(value) -> str:
    """The JSON name of a parsed value's type, for messages about a user's file."""
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), "a number")


def _spec_number(entry: dict, key: str, where: str, default: float | None = None,
                 positive: bool = False) -> float:
    """``entry[key]`` as a finite float (``default`` when absent); FitError naming it else."""
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value) or (positive and value <= 0):
        raise FitError(f"{where}: {key!r} must be a finite{' positive' if positive else ''} "
                       f"number, got {_json_kind(value)} ({value!r})")
    return float(value)


def _spec_matrix(value, shape: tuple[int, ...], where: str, key: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise FitError(f"{where}: {key!r} must be {' x '.join(map(str, shape))} finite numbers, "
                       f"got {value!r:.80}")
    return a


def _view_file(directory: Path, value, where: str, key: str) -> Path:
    """A view's file named in cameras.json, which must lie inside ``directory``: a cameras.json
    written by someone else must not make hew read files elsewhere (``../``, absolute paths,
    symbolic links out)."""
    if not isinstance(value, str) or not value.strip():
        raise FitError(f"{where}: {key!r} must be a file name relative to {directory}, got "
                       f"{_json_kind(value)}")
    rel = Path(value)
    inside = not rel.is_absolute() and ".." not in rel.parts
    path = directory / rel
    if inside and path.exists():
        inside = path.resolve().is_relative_to(directory.resolve())
    if not inside:
        raise FitError(f"{where}: {key!r} {value!r} points outside {directory}; name files "
                       "inside the target folder (e.g. masks/000.png)")
    if not path.is_file():
        raise FitError(f"{where}: no {key} file at {path}")
    return path


MIN_VIEW_SPREAD_DEGREES = 5.0


def _mask_centroid_rays(ref: ReferenceViews) -> tuple[np.ndarray, np.ndarray]:
    """The ray through each view's mask centroid: origins [K, 3], unit directions [K, 3]
    (float64; views with an empty mask get NaN rows)."""
    h, w = ref.resolution
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    origins, dirs = ref.cameras.pixel_rays(h, w)
    o = np.full((len(ref), 3), np.nan)
    d = np.full((len(ref), 3), np.nan)
    for k in range(len(ref)):
        m = ref.mask[k, ..., 0].cpu()
        total = float(m.sum())
        if total <= 0:
            continue
        cy, cx = float((m * ys).sum() / total), float((m * xs).sum() / total)
        iy, ix = min(h - 1, int(round(cy))), min(w - 1, int(round(cx)))
        d[k] = dirs[k, iy, ix].cpu().double().numpy()
        o[k] = origins[k, iy, ix].cpu().double().numpy()
    return o, d


def _nearest_point(origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point nearest (least squares) to lines ``origins + t dirs`` [K, 3] (NaN rows
    skipped), and the eigenvalues of the normal matrix sum(I - d d^T) (ascending): the smallest
    is 0 when the lines are parallel and the point's distance along them is undetermined."""
    a, b = np.zeros((3, 3)), np.zeros(3)
    for o, d in zip(origins, dirs, strict=True):
        if np.all(np.isfinite(d)):
            proj = np.eye(3) - np.outer(d, d)
            a += proj
            b += proj @ o
    return np.linalg.lstsq(a, b, rcond=None)[0], np.linalg.eigvalsh(a)


def check_image_views(ref: ReferenceViews, names: list[str], where: str) -> np.ndarray:
    """Refuse views that cannot fix a head's placement before any fitting: fewer than 2, all
    looking along nearly one direction, or a view that faces away from (or does not see) the
    point that the others' masks agree on. Returns that point (world frame) [3]."""
    if len(ref) < 2:
        raise FitError(f"{where}: {len(ref)} view: one silhouette does not fix the head's "
                       "distance, size or depth; give at least 2 views from different directions "
                       "(4 or more around the head fit well)")
    origins, dirs = _mask_centroid_rays(ref)
    center, eig = _nearest_point(origins, dirs)
    # Two lines at angle a give a smallest eigenvalue of 1 - cos(a).
    if eig[0] < 1.0 - math.cos(math.radians(MIN_VIEW_SPREAD_DEGREES)):
        raise FitError(f"{where}: the {len(ref)} views look at the subject along nearly one "
                       f"direction (less than {MIN_VIEW_SPREAD_DEGREES:g} degrees apart), so its "
                       "distance is undetermined; add views from other directions")
    clip = torch.cat([torch.as_tensor(center, dtype=torch.float32), torch.ones(1)])
    clip = torch.einsum("kij,kjl,l->ki", ref.cameras.projection.cpu(), ref.cameras.view.cpu(),
                        clip.to(ref.cameras.view.dtype))
    for k in range(len(ref)):
        ahead = float((center - origins[k]) @ dirs[k])
        x, y, wc = (float(c) for c in (clip[k, 0], clip[k, 1], clip[k, 3]))
        seen = wc > 0 and abs(x / wc) <= 1.0 and abs(y / wc) <= 1.0
        if ahead <= 0 or not seen:
            why = ("lies behind it: the camera looks away from the subject" if ahead <= 0
                   else "is outside its image")
            raise FitError(f"{where}: view {k} ({names[k]}): the point the views' masks agree "
                           f"on {why}; check its matrix (world_to_camera vs camera_to_world, the "
                           "convention) or remove the view")
    return center


def load_image_target(directory: str | Path, resolution: int = 128, device=None) -> dict:
    """Read a posed-image target (the format is in README.md, "Fitting"):
    ``DIR/cameras.json`` with ``views``, each naming a mask (and optionally a normal map and
    a depth map) with pinhole intrinsics and a world-to-camera matrix. Images are resized so
    their longer side is ``resolution`` (all views must share one size). Returns {"views":
    ReferenceViews in the cameras' world frame, "up", "front" (world directions or None),
    "names"}."""
    from hew.cameras import Cameras

    directory = Path(directory)
    if not directory.is_dir():
        raise FitError(f"{directory}: --target-images needs a folder holding cameras.json and "
                       "the masks (see README.md, 'Fitting from images')")
    spec_path = directory / "cameras.json"
    if not spec_path.is_file():
        what = "is a directory, not" if spec_path.is_dir() else "holds no"
        raise FitError(f"{directory} {what} cameras.json (see README.md, 'Fitting from images')")
    spec = _read_json(spec_path, "cameras.json")
    if not isinstance(spec, dict):
        raise FitError(f"{spec_path}: must hold a JSON object {{\"views\": [...], ...}}, got "
                       f"{_json_kind(spec)}")
    views = spec.get("views")
    if not isinstance(views, list) or not views:
        raise FitError(f"{spec_path}: 'views' must be a non-empty list")
    convention = spec.get("convention", "opencv")
    if convention not in ("opencv", "opengl"):
        raise FitError(f"{spec_path}: convention must be 'opencv' or 'opengl', got {convention!r}")
    flip = np.diag([1.0, -1.0, -1.0, 1.0]) if convention == "opencv" else np.eye(4)
    dev = torch_device(device)
    masks, normals, depths, view_m, proj_m, eyes, names = [], [], [], [], [], [], []
    size = None
    near = _spec_number(spec, "near", str(spec_path), 1e-3, positive=True)
    far = _spec_number(spec, "far", str(spec_path), 1e4, positive=True)
    for i, v in enumerate(views):
        where = f"{spec_path}: views[{i}]"
        if not isinstance(v, dict):
            raise FitError(f"{where} must be an object with mask, fx, fy, cx, cy and a camera "
                           f"matrix, got {_json_kind(v)}")
        for key in ("mask", "fx", "fy", "cx", "cy"):
            if key not in v:
                raise FitError(f"{where} lacks {key!r}")
        fx, fy = (_spec_number(v, k, where, positive=True) for k in ("fx", "fy"))
        cx, cy = (_spec_number(v, k, where) for k in ("cx", "cy"))
        mask = _read_float_image(_view_file(directory, v["mask"], where, "mask"))
        mask = mask[..., 3:4] if mask.shape[-1] == 4 else mask[..., :1]
        if not float(mask.max()) > 0.5:
            raise FitError(f"{where}: the mask {v['mask']} has no foreground (no pixel > 0.5): "
                           "a view that does not show the subject cannot be fitted; fix the mask "
                           "(white or alpha = subject) or remove the view")
        h, w = mask.shape[:2]
        if size is None:
            size = (h, w)
        elif size != (h, w):
            raise FitError(f"{where}: every view must have the same size; {v['mask']} is "
                           f"{w}x{h}, the first is {size[1]}x{size[0]}")
        if "world_to_camera" in v:
            w2c = _spec_matrix(v["world_to_camera"], (4, 4), where, "world_to_camera")
        elif "camera_to_world" in v:
            c2w = _spec_matrix(v["camera_to_world"], (4, 4), where, "camera_to_world")
            if abs(np.linalg.det(c2w)) < 1e-12:
                raise FitError(f"{where}: 'camera_to_world' is singular")
            w2c = np.linalg.inv(c2w)
        else:
            raise FitError(f"{where} needs 'world_to_camera' or 'camera_to_world' (4x4)")
        view = flip @ w2c
        rot = view[:3, :3]
        if abs(np.linalg.det(rot) - 1.0) > 1e-3 or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-3:
            raise FitError(f"{where}: the camera matrix's rotation is not orthonormal")
        eye = -rot.T @ view[:3, 3]
        if not near < far:
            raise FitError(f"{spec_path}: need near < far, got near={near}, far={far}")
        proj = _intrinsics_projection(fx, fy, cx, cy, w, h, near, far)
        scale = resolution / max(h, w)
        hh, ww = max(1, round(h * scale)), max(1, round(w * scale))
        m = _resize(mask, hh, ww)
        masks.append(np.clip(m, 0.0, 1.0))
        if v.get("normal"):
            n = _read_float_image(_view_file(directory, v["normal"], where, "normal"))
            n = n[..., :3] * 2.0 - 1.0
            n = n @ flip[:3, :3]  # to OpenGL camera axes (flip is its own inverse)
            n = n @ rot  # camera to world: R^T n, row vectors
            n = _resize(n, hh, ww)
            n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
            normals.append(n * (m > 0.5))
        if v.get("depth"):
            d = _read_float_image(_view_file(directory, v["depth"], where, "depth"))[..., :1]
            depths.append(_resize(d, hh, ww, nearest=True))
        view_m.append(view)
        proj_m.append(proj)
        eyes.append(eye)
        names.append(str(v.get("name", Path(v["mask"]).stem)))
    for kind, lst in (("normal", normals), ("depth", depths)):
        if lst and len(lst) != len(views):
            raise FitError(f"{spec_path}: give a {kind} map for every view or for none")

    def tens(a):
        return torch.as_tensor(np.stack(a), dtype=torch.float32, device=dev)

    cams = Cameras(tens(view_m), tens(proj_m), tens(eyes))
    ref = ReferenceViews(cams, tens(masks), tens(normals) if normals else None,
                         tens(depths) if depths else None)
    up, front = (None if spec.get(k) is None else _spec_matrix(spec[k], (3,), str(spec_path), k)
                 for k in ("up", "front"))
    for key, value in (("up", up), ("front", front)):
        if value is not None and np.linalg.norm(value) == 0:
            raise FitError(f"{spec_path}: {key!r} must be a non-zero direction")
    check_image_views(ref, names, str(spec_path))
    return {"views": ref, "up": up, "front": front, "names": names}


def _views_in_frame(views: ReferenceViews, world_to_frame: Similarity) -> ReferenceViews:
    """The same views with cameras and reference data expressed in another frame (a
    similarity ``x_frame = s R x_world + t``): views rotate, positions scale, depths scale."""
    from hew.cameras import Cameras

    inv = world_to_frame.inverse()  # frame -> world
    dev = views.mask.device
    m = torch.as_tensor(inv.matrix, dtype=torch.float32, device=dev)
    view = views.cameras.view @ m
    view[:, :3, :] = view[:, :3, :] / float(inv.scale)  # perspective is scale invariant
    eye = torch.as_tensor(world_to_frame.apply(views.cameras.eye.cpu().numpy()),
                          dtype=torch.float32, device=dev)
    cams = Cameras(view, views.cameras.projection.clone(), eye)
    normals = None
    if views.normals is not None:
        r = torch.as_tensor(world_to_frame.rotation, dtype=torch.float32, device=dev)
        normals = views.normals @ r.T
    depth = None if views.depth is None else views.depth * float(world_to_frame.scale)
    return ReferenceViews(cams, views.mask, normals, depth)


def _with_depth_range(cameras, center: np.ndarray, radius: float):
    """The same cameras with each projection's near/far planes reset around a sphere
    (``center``, ``radius``): keeps the depth test precise whatever the file's units."""
    from hew.cameras import Cameras

    dist = torch.linalg.norm(cameras.eye - torch.as_tensor(center, dtype=torch.float32,
                                                           device=cameras.device), dim=-1)
    near = (dist - 2.0 * radius).clamp_min(1e-3 * dist) * 0.5
    far = (dist + 2.0 * radius) * 2.0
    proj = cameras.projection.clone()
    proj[:, 2, 2] = (far + near) / (near - far)
    proj[:, 2, 3] = 2.0 * far * near / (near - far)
    return Cameras(cameras.view, proj, cameras.eye)


def _rotation_from_axis_angle(v: torch.Tensor) -> torch.Tensor:
    theta = v.norm().clamp_min(1e-12)
    k = v / theta
    zero = torch.zeros((), dtype=v.dtype)
    kx = torch.stack([torch.stack([zero, -k[2], k[1]]), torch.stack([k[2], zero, -k[0]]),
                      torch.stack([-k[1], k[0], zero])])
    return torch.eye(3, dtype=v.dtype) + torch.sin(theta) * kx + (1 - torch.cos(theta)) * kx @ kx


def align_to_images(template, target: dict, steps: int = 150, progress: bool = True
                    ) -> tuple[Similarity, dict]:
    """Place the template in the cameras' world: the similarity template -> world that makes
    its silhouettes match the masks (see the module notes). Returns ``(transform, info)``."""
    ref: ReferenceViews = target["views"]
    cams = ref.cameras
    h, w = ref.resolution
    # Translation: the point closest to the rays through the mask centroids.
    center, _ = _nearest_point(*_mask_centroid_rays(ref))
    extents = []
    for k in range(len(ref)):
        rows = np.flatnonzero(ref.mask[k, ..., 0].cpu().numpy().max(1) > 0.5)
        if len(rows):
            extents.append((k, (rows.max() - rows.min() + 1) / h))
    # Scale: the mask height at the centre's distance, against the template's height.
    heights = []
    for k, frac in extents:
        dist = float(np.linalg.norm(cams.eye[k].cpu().numpy() - center))
        p11 = float(cams.projection[k, 1, 1])
        heights.append(frac * 2.0 * dist / p11)
    tv = template.vertices
    t_height = float(tv[:, 1].max() - tv[:, 1].min())
    scale = float(np.median(heights)) / t_height if heights else 1.0
    # Rotation: template +y to the world's up, +z (the face) to the front.
    up = target.get("up")
    up = np.array([0.0, 1.0, 0.0]) if up is None else up / np.linalg.norm(up)
    front = target.get("front")
    if front is None:
        front = cams.eye[0].cpu().double().numpy() - center
    front = front - up * (front @ up)
    if np.linalg.norm(front) < 1e-9:
        front = np.cross(up, [1.0, 0.0, 0.0])
    front /= np.linalg.norm(front)
    rot0 = np.stack([np.cross(up, front), up, front], axis=1)  # columns: x, y, z images
    t_center = 0.5 * (tv.min(0) + tv.max(0))
    init = Similarity(scale, rot0, center - scale * rot0 @ t_center)
    cams = _with_depth_range(cams, center, scale * float(np.linalg.norm(tv.max(0) - tv.min(0))))

    # Silhouette refinement of log-scale, axis-angle and translation.
    dev = ref.mask.device
    verts0 = torch.as_tensor(tv - t_center, dtype=torch.float32)
    faces = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    from hew.render import edge_wings

    wings = edge_wings(faces)
    log_s = torch.tensor(math.log(scale), requires_grad=True)
    aa = torch.full((3,), 1e-6, requires_grad=True)
    trans = torch.tensor(center, dtype=torch.float32, requires_grad=True)
    base = torch.as_tensor(rot0, dtype=torch.float32)
    size = scale * t_height
    opt = torch.optim.Adam([{"params": [log_s], "lr": 0.01}, {"params": [aa], "lr": 0.01},
                            {"params": [trans], "lr": 0.01 * size}])
    bar = _progress(steps, progress, "align")
    loss_value = math.nan
    for _ in range(steps):
        opt.zero_grad()
        rot = _rotation_from_axis_angle(aa) @ base
        v = (torch.exp(log_s) * verts0 @ rot.T + trans).to(dev)
        out = L.render_geometry(v, faces, cams, (h, w), wings=wings)
        loss = L.silhouette_loss(out["mask"], ref.mask)
        loss.backward()
        opt.step()
        loss_value = float(loss.detach())
        if bar is not None:
            bar.set_postfix_str(f"silhouette={loss_value:.4g}", refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()
    with torch.no_grad():
        rot = (_rotation_from_axis_angle(aa) @ base).double().numpy()
        s = float(torch.exp(log_s))
        t = trans.double().numpy() - s * rot @ t_center
    return Similarity(s, rot, t), {"method": "silhouettes", "initial": init.to_json(),
                                   "silhouette": loss_value}


def fit_images(template, directory: str | Path, config: FitConfig | None = None, *,
               progress: bool = True) -> FitResult:
    """Fit ``template`` to posed images with masks (README.md, "Fitting from images"). The
    result's ``alignment`` maps the cameras' world into the template frame."""
    cfg = config or FitConfig()
    target = load_image_target(directory, cfg.resolution, cfg.device)
    template_to_world, info = align_to_images(template, target, progress=progress)
    world_to_template = template_to_world.inverse()
    views = _views_in_frame(target["views"], world_to_template)
    tv = template.vertices
    views.cameras = _with_depth_range(views.cameras, 0.5 * (tv.min(0) + tv.max(0)),
                                      float(np.linalg.norm(tv.max(0) - tv.min(0))))
    if cfg.chamfer > 0:
        raise FitError("the chamfer term needs a target mesh; set it to 0 for image targets")
    result = fit_views(template, views, cfg, progress=progress)
    result.alignment, result.alignment_info = world_to_template, info
    return result


# --------------------------------------------------------------------------------------------
# Metrics and outputs


def fit_metrics(template, vertices: np.ndarray, *, target: tuple | None = None,
                reference: ReferenceViews | None = None, true_landmarks: dict | None = None,
                alignment: Similarity | None = None, samples: int = 20000) -> dict:
    """What ``metrics.json`` holds (template frame; see README.md, "Fitting"):
    chamfer (symmetric, exact point-to-surface, and divided by the target's head height along
    +y), normal consistency, self-intersection ratio, flipped faces, landmark drift against the
    template, landmark error against ``true_landmarks`` when known, and the silhouette IoU over
    the reference views."""
    from hew import metrics

    v = np.asarray(vertices, np.float64)
    f = template.faces
    out: dict = {"vertices": int(len(v)), "faces": int(len(f))}
    si = metrics.self_intersections(v, f)
    out["self_intersection"] = {"ratio": si.ratio, "faces": int(si.face_mask.sum()),
                                "pairs": si.num_pairs}
    t_si = metrics.self_intersection_ratio(template.vertices, f)
    out["self_intersection"]["template_ratio"] = t_si
    flipped = metrics.flipped_faces(v, f, template.vertices)
    out["flipped_faces"] = int(flipped.sum())
    if target is not None:
        tv, tf = target
        tv = alignment.apply(tv) if alignment is not None else np.asarray(tv, np.float64)
        height = float(tv[:, 1].max() - tv[:, 1].min())
        c = L.chamfer_distance(v, f, tv, tf, samples=samples)
        start = L.chamfer_distance(template.vertices, f, tv, tf, samples=samples)
        out["chamfer"] = {
            "symmetric": c["chamfer"], "relative": c["chamfer"] / height,
            "avatar_to_target": c["a_to_b"], "target_to_avatar": c["b_to_a"],
            "p95": max(c["a_to_b_p95"], c["b_to_a_p95"]),
            "head_height": height,
            "template_relative": start["chamfer"] / height,
        }
        out["normal_consistency"] = c["normal_consistency"]
        out["template_normal_consistency"] = start["normal_consistency"]
    if template.landmarks is not None and np.any(template.landmarks.faces >= 0):
        on = template.landmarks.faces >= 0
        d = metrics.landmark_drift(v, f, template.vertices, template.landmarks.faces[on],
                                   template.landmarks.barycentric[on])
        out["landmark_drift"] = {k: d[k] for k in ("mean", "rms", "max", "mean_relative")}
        if true_landmarks is not None:
            rows, pos = _landmark_pairs(template, true_landmarks)
            if alignment is not None:
                pos = alignment.apply(pos)
            got = template.landmark_positions(v)[rows]
            start = template.landmark_positions()[rows]
            err = np.linalg.norm(got - pos, axis=1)
            err0 = np.linalg.norm(start - pos, axis=1)
            height = out.get("chamfer", {}).get("head_height", float(np.ptp(v[:, 1])))
            out["landmark_error"] = {"mean": float(err.mean()), "max": float(err.max()),
                                     "mean_relative": float(err.mean() / height),
                                     "template_mean_relative": float(err0.mean() / height)}
    if reference is not None:
        out["silhouette_iou"] = _silhouette_iou(template, v, reference)
    if template.landmarks is not None:
        from hew.landmarks import face_check_or_reason

        out["face_check"] = face_check_or_reason(template, v)
    return out


# A fit that converged overlaps its reference silhouettes by 0.9 or more (the tests' fits reach
# 0.95); below this, the cameras, masks or alignment are likely wrong.
LOW_SILHOUETTE_IOU = 0.8


def fit_warnings(metrics: dict) -> list[str]:
    """What a user must hear about a finished fit's ``metrics`` (empty when it looks right)."""
    iou = metrics.get("silhouette_iou")
    if iou is not None and iou < LOW_SILHOUETTE_IOU:
        # a mesh target (it has a chamfer) has no cameras to check: its views are ours
        advice = ("the target may hold more than a head (shoulders, a bust's base, a body): "
                  "cut it below the chin and neck, check the placement in alignment.json, or "
                  "run more --steps" if "chamfer" in metrics else
                  "check the cameras (convention, world_to_camera vs camera_to_world, "
                  "intrinsics in pixels) and the masks, or run more --steps")
        return [f"the avatar's silhouettes overlap the reference views by IoU {iou:.2f} only "
                f"(a fit reaches {LOW_SILHOUETTE_IOU} or more): {advice}"]
    return []


@torch.no_grad()
def _silhouette_iou(template, vertices: np.ndarray, reference: ReferenceViews) -> float:
    dev = reference.mask.device
    v = torch.as_tensor(vertices, dtype=torch.float32, device=dev)
    f = torch.as_tensor(template.faces, dtype=torch.int32, device=dev)
    ious = []
    for start in range(0, len(reference), 8):
        idx = torch.arange(start, min(start + 8, len(reference)))
        cams, ref = reference.select(idx)
        cov = L.render_geometry(v, f, cams, reference.resolution)["coverage"] > 0.5
        tgt = ref["mask"] > 0.5
        inter = (cov & tgt).sum((1, 2, 3)).float()
        union = (cov | tgt).sum((1, 2, 3)).float().clamp_min(1)
        ious.append(inter / union)
    return float(torch.cat(ious).mean())


def _shaded(vertices: np.ndarray, faces: np.ndarray, cams, resolution: int,
            accessories: list | None = None) -> np.ndarray:
    from hew.templates.accessories import display_parts

    parts = display_parts(accessories) if accessories else None
    return shaded_views(vertices, faces, cams, resolution, accessories=parts)


def render_preview(template, vertices: np.ndarray, target: tuple | None, path: Path,
                   resolution: int = 256, reference: ReferenceViews | None = None) -> Path:
    """A grid PNG: the template, the target (or the reference masks) and the avatar from the
    front, three-quarter, side and back, shaded with a uniform albedo."""
    from hew.cameras import orbit_cameras
    from hew.io import write_image

    lo, hi = template.vertices.min(0), template.vertices.max(0)
    dist = 0.5 * float(np.linalg.norm(hi - lo)) / math.sin(math.radians(15.0)) * 1.05
    cams = orbit_cameras([0.0, 40.0, 90.0, 180.0], 10.0, dist, 30.0,
                         (0.5 * (lo + hi)).astype(np.float32), near=dist * 0.2, far=dist * 4)
    rows = [_shaded(template.vertices, template.faces, cams, resolution, template.accessories)]
    if target is not None:
        rows.append(_shaded(target[0], target[1], cams, resolution))
    elif reference is not None:
        k = min(4, len(reference))
        m = reference.mask[:k].cpu().numpy()
        m = _resize(np.concatenate(list(m), axis=1), resolution, resolution * k)
        row = np.ones((1, resolution, resolution * 4, 3), np.float32)
        row[0, :, : resolution * k] = 1.0 - 0.7 * m
        rows.append(row.reshape(1, resolution, 4, resolution, 3).transpose(0, 2, 1, 3, 4)[0])
    placed = None
    if template.accessories:  # the eyes and teeth follow the avatar (display only)
        from hew.templates.accessories import place_accessories

        placed = place_accessories(template, vertices)
    rows.append(_shaded(vertices, template.faces, cams, resolution, placed))
    grid = np.concatenate([np.concatenate(list(r), axis=1) for r in rows], axis=0)
    write_image(path, grid)
    return path


def write_fit_outputs(result: FitResult, template, out: str | Path, *,
                      config: FitConfig | None = None, target: tuple | None = None,
                      true_landmarks: dict | None = None, turntable: bool = True,
                      force: bool = False, extra: dict | None = None,
                      started: float | None = None,
                      files: Callable[[Path], object] | None = None,
                      inputs: Sequence[str | Path | None] = ()) -> dict:
    """Write the avatar and its reports as a run in ``out`` (see the module notes; staged
    beside it and renamed into place when complete, ``hew.outputs.RunFolder``) and return the
    metrics dict (also written to ``metrics.json``). ``files(folder)`` writes further files
    into the run (the demo's target). Refuses a finished run in ``out`` unless ``force``, and
    ``inputs`` that lie in ``out``."""
    with RunFolder(out, "fit", force=force, inputs=inputs, error=FitError) as run:
        return _write_fit_files(result, template, run.path, config, target, true_landmarks,
                                turntable, extra, started, files)


def _write_fit_files(result: FitResult, template, out: Path, config, target, true_landmarks,
                     turntable: bool, extra, started, files) -> dict:
    t0 = time.perf_counter()
    avatar = avatar_template(template, result.vertices)
    write_avatar(avatar, out)
    export_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = fit_metrics(template, result.vertices, target=target, reference=result.reference,
                    true_landmarks=true_landmarks, alignment=result.alignment)
    m["final_losses"] = result.history[-1] if result.history else {}
    m["alignment"] = {"target_to_template": None if result.alignment is None
                      else result.alignment.to_json(), **result.alignment_info}
    m["timings"] = {"fit_seconds": result.seconds, "export_seconds": export_seconds,
                    "metrics_seconds": time.perf_counter() - t0}
    if extra:
        m.update(extra)
    (out / "alignment.json").write_text(json.dumps(m["alignment"], indent=2))
    render_target = None
    if target is not None:
        render_target = (result.alignment.apply(target[0]) if result.alignment is not None
                         else target[0], target[1])
    t0 = time.perf_counter()
    render_preview(template, result.vertices, render_target, out / "preview.png",
                   reference=result.reference if target is None else None)
    if turntable:
        from hew.templates.accessories import display_parts

        render_turntable(result.vertices, template.faces, out / "turntable.gif",
                         accessories=display_parts(avatar.accessories))
    m["timings"]["preview_seconds"] = time.perf_counter() - t0
    if started is not None:
        m["timings"]["total_seconds"] = time.perf_counter() - started
    if config is not None:
        write_config(out, config.to_json())
    if files is not None:
        files(out)
    write_metrics(out, m)
    return m

