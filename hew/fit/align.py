"""Rigid alignment of a target to the template: similarity transforms (Umeyama, robust Umeyama,
ICP), the target mesh's checks, and landmark pairs (from a file or detected on the target).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hew import objectives as L
from hew.errors import HewError
from hew.mesh.query import closest_points

__all__ = [
    "FitError",
    "Similarity",
    "umeyama",
    "robust_umeyama",
    "icp_similarity",
    "align_similarity",
    "refine_by_surface",
    "mirror_asymmetry",
    "check_target_mesh",
    "load_target_landmarks",
    "detect_target_landmarks",
    "reads_upright",
    "second_reading",
]


# L_lmk's weight towards a target's landmarks (mean squared distance in the template's units,
# metres for the built-in head) when none is given; chosen on the demo (README, "Fitting").
DEFAULT_LANDMARK_WEIGHT = 1000.0


class FitError(HewError, ValueError):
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
    # residuals this far below the target's size are round-off: without the floor an exact fit
    # (median ~1e-16) would reject good pairs whose round-off happens to be 3x the median
    floor = 1e-9 * max(float(np.sqrt(((dst - dst.mean(0)) ** 2).sum(1).mean())), 1e-300)
    for _ in range(iterations):
        r = np.linalg.norm(t.apply(src) - dst, axis=1)
        new = r <= threshold * max(float(np.median(r)), floor)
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
            d1, _, c1 = closest_points(moved, *fixed_mesh)
        if moving_mesh is None:
            d2, i2 = cKDTree(moved).query(fixed)
            c2 = moving[i2]
        else:
            mv = t.apply(moving_mesh[0])
            d2, _, c2 = closest_points(fixed, mv, moving_mesh[1])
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
        d1, face1, c1 = closest_points(y1, tv, tf)
        d2, face2, y2 = closest_points(fixed, t.apply(gv), gf)  # fixed matched to moved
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
                     final_iterations: int = 150, surface_refine: bool = False,
                     mirror_center: float | None = None,
                     ) -> tuple[Similarity, dict]:
    """The similarity that maps the target into the template's frame (see the module notes).

    template_* / target_*: triangle meshes ([V, 3], [F, 3]); optional paired landmarks
    ``template_landmarks`` / ``target_landmarks`` [L, 3] (same order, L >= 3).
    surface_refine: the landmark similarity is refined by the surfaces alone and the result
    kept where :func:`refine_by_surface` accepts it (for landmarks read with doubt);
    mirror_center: the template's mirror plane x = c, for its symmetry check. Returns
    ``(transform, info)`` with ``info`` = {"method", "rms" (residual in template units),
    "candidates"} (and "surface_refine" where it ran)."""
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
        info = {"method": "landmarks+icp", "rms": rms, "candidates": 1,
                "landmarks": int(len(lg)), "landmark_inliers": int(inliers.sum())}
        if surface_refine:
            refined, info["surface_refine"] = refine_by_surface(
                moving, fixed, t, (gv, gf), (tv, tf), final_iterations, mirror_center, gen,
                landmarks=(lg[inliers], lt[inliers]))
            if info["surface_refine"]["accepted"]:
                t, info["method"] = refined, "landmarks+icp+surface"
                info["rms"] = info["surface_refine"]["rms"]
        return t, info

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


# A surface refinement may turn the landmark similarity this far at most: beyond it the
# surfaces have slid into another basin (a bust's shoulders), not corrected a misread face (the
# ogre sculpt's landmark similarities lie 6-21 degrees from each other across poses).
MAX_SURFACE_TURN = 30.0
# ... and may move the landmark pairs' median residual to this multiple of the landmark
# similarity's at most (the ogre: 1.2-2.9x, its pose 0's reading tight but turned 10 degrees;
# the Nefertiti bust slid onto its shoulders: 14x).
MAX_SURFACE_LANDMARK_GROWTH = 5.0


def mirror_asymmetry(vertices: np.ndarray, faces: np.ndarray, center: float, axis: int = 0,
                     samples: int = 2000, rng: np.random.Generator | int | None = 0) -> float:
    """How far a mesh [V, 3] / [F, 3] is from symmetric about the plane x_axis = ``center``:
    the median distance between its surface samples reflected in the plane and the surface,
    over the bounding-box diagonal (0 for a mirror-symmetric mesh)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    pts = L.surface_points(v, f, *L.sample_surface(v, f, samples, gen))
    pts[:, axis] = 2.0 * center - pts[:, axis]
    d, _, _ = closest_points(pts, v, f)
    return float(np.median(d) / np.linalg.norm(np.ptp(v[np.unique(f)], axis=0)))


def refine_by_surface(moving: np.ndarray, fixed: np.ndarray, init: Similarity,
                      moving_mesh: tuple, fixed_mesh: tuple, iterations: int = 150,
                      mirror_center: float | None = None,
                      rng: np.random.Generator | int | None = 0,
                      landmarks: tuple[np.ndarray, np.ndarray] | None = None
                      ) -> tuple[Similarity, dict]:
    """Refine a landmark similarity ``init`` (target -> template) by the surfaces alone
    (point-to-plane ICP on ``moving`` / ``fixed`` samples of ``moving_mesh`` / ``fixed_mesh``,
    (V, F) each), for landmarks read with doubt: a surface is the same in every pose, so the
    refinement lands where the surfaces agree, whatever the reading's noise. Accepted only
    where it turns ``init`` by at most ``MAX_SURFACE_TURN`` degrees, keeps the ``landmarks``
    pairs ((target, template) [L, 3] each) within ``MAX_SURFACE_LANDMARK_GROWTH`` times their
    median residual under ``init``, MediaPipe finds an upright
    face on the refined target from the template's front
    (``hew.landmarks.front_view_face``), and, with ``mirror_center`` (the template's mirror
    plane x = c), the refined target is no less symmetric about that plane than ``init``'s.
    Returns (the refined similarity, {"accepted", "turn_deg", "rms", "face", "asymmetry"
    (init's, the refined's) or None, "landmark_residual" (init's, the refined's), "why" where
    refused}."""
    from hew.landmarks import front_view_face

    t, rms = _icp_point_to_plane(moving, fixed, init, moving_mesh, fixed_mesh, iterations)
    c = (np.trace(t.rotation @ init.rotation.T) - 1.0) / 2.0
    turn = math.degrees(math.acos(min(1.0, max(-1.0, c))))
    gv, gf = moving_mesh
    info = {"accepted": False, "turn_deg": round(turn, 3), "rms": rms, "face": None,
            "asymmetry": None}
    if landmarks is not None:  # the landmark pairs' median residual, before and after
        lm_moving, lm_fixed = landmarks
        info["landmark_residual"] = [
            float(np.median(np.linalg.norm(x.apply(lm_moving) - lm_fixed, axis=1)))
            for x in (init, t)]
    if turn > MAX_SURFACE_TURN:
        info["why"] = f"turned {turn:.1f} degrees (> {MAX_SURFACE_TURN:g})"
        return t, info
    if landmarks is not None and (info["landmark_residual"][1]
                                  > MAX_SURFACE_LANDMARK_GROWTH * info["landmark_residual"][0]):
        info["why"] = "moved the landmarks away from their pairs"
        return t, info
    info["face"] = front_view_face(t.apply(gv), gf, frame=fixed_mesh[0])
    if not (info["face"]["found"] and info["face"]["upright"]):
        info["why"] = "no upright face from the template's front"
        return t, info
    if mirror_center is not None:
        before = mirror_asymmetry(init.apply(gv), gf, mirror_center, rng=rng)
        after = mirror_asymmetry(t.apply(gv), gf, mirror_center, rng=rng)
        info["asymmetry"] = [round(before, 5), round(after, 5)]
        if after > before:
            info["why"] = "less symmetric about the template's mirror plane"
            return t, info
    info["accepted"] = True
    return t, info


def _read_json(path: str | Path, what: str):
    """A user's JSON file, parsed; FitError naming the file when it is missing or not JSON."""
    from hew.mesh.io import input_file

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


# Fewer detected landmarks than this that agree across the views place no face (the landmark
# similarity wants many pairs to be robust to a few bad ones)
MIN_DETECTED_LANDMARKS = 20
# A detected landmark agrees across the views where its spread is at most this fraction of the
# face's size, the RMS radius of the fused surface landmarks about their centroid. The
# interocular distance is no yardstick where the pupils lie deep under a brow: the ogre
# sculpt's lifted pupils lie 0.58-1.11 of that radius apart from pose to pose, the scans'
# 1.17-1.25, the built-in head's 1.31 (so on the scans 0.12 of the radius is the 10 % of the
# interocular distance it replaces).
MAX_LANDMARK_SPREAD = 0.12


def face_radius(positions: np.ndarray) -> float:
    """A face's size: the RMS distance of its landmark positions [L, 3] to their centroid."""
    p = np.asarray(positions, np.float64)
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))


def detect_target_landmarks(vertices: np.ndarray, faces: np.ndarray,
                            front: np.ndarray | None = None, up: np.ndarray | None = None
                            ) -> tuple[dict | None, dict]:
    """MediaPipe's landmarks on a target mesh [V, 3] / [F, 3] (``hew.landmarks.detect_mesh``)
    as ``fit_mesh``'s ``target_landmarks`` ({"ids", "positions", "spread" (the fused views'
    scatter per landmark, NaN where one view placed it)}: the surface landmarks 0..467
    whose views agree, spread at most ``MAX_LANDMARK_SPREAD`` of the face's RMS radius; the
    iris points are left out, they lie in the eyes, which many heads leave open), and what
    happened ({"found", "landmarks", "views", "interocular" (mesh units), "confidence",
    "low_confidence" (no view reached
    min_confidence: views at the sweep's threshold were fused), "depth_agreement" (the face
    frame's reading agrees with the surface: ``hew.landmarks.mesh.MIN_DEPTH_AGREEMENT``),
    "seconds"}). Where no face is
    found (or MediaPipe is not installed: "unavailable") it warns and returns (None, info): the
    fit aligns by moments + ICP instead. front / up [3]: the face's direction and up in the
    mesh's frame where known (``detect_mesh`` then skips its sweep)."""
    import warnings

    from hew import landmarks as LM

    start = time.perf_counter()
    try:
        return read_mesh_landmarks(vertices, faces, front=front, up=up)
    except (LM.NoFaceFound, LM.LandmarksUnavailable) as exc:
        warnings.warn(f"{exc}. Aligning the target by moments + ICP instead, which can put the "
                      "face on the back of the head: check preview.png", stacklevel=2)
        return None, {"found": False, "reason": str(exc),
                      "unavailable": isinstance(exc, LM.LandmarksUnavailable),
                      "seconds": round(time.perf_counter() - start, 3)}


def read_mesh_landmarks(vertices: np.ndarray, faces: np.ndarray, what: str = "target",
                        front: np.ndarray | None = None, up: np.ndarray | None = None
                        ) -> tuple[dict, dict]:
    """:func:`detect_target_landmarks`' detection and its filter, raising
    ``hew.landmarks.NoFaceFound`` (or ``LandmarksUnavailable``) instead of warning; ``front``
    / ``up``: the face's direction and up where known (``detect_mesh`` then skips its
    sweep); ``what`` names the mesh in messages."""
    from hew import landmarks as LM

    start = time.perf_counter()
    found = LM.detect_mesh(vertices, faces, what=what, front=front, up=up)
    surface = found.ids < 468
    radius = face_radius(found.positions[surface]) if surface.any() else 0.0
    keep = surface & ~(found.spread > MAX_LANDMARK_SPREAD * radius)
    if keep.sum() < MIN_DETECTED_LANDMARKS:
        # views that disagree everywhere (a stylised face read at low confidence): too few
        # landmarks for a robust similarity
        raise LM.NoFaceFound(
            f"{what}: only {int(keep.sum())} of the {len(found.ids)} detected landmarks "
            f"agree across the {found.views} views (spread within "
            f"{100 * MAX_LANDMARK_SPREAD:g} % of the face's RMS radius; at least "
            f"{MIN_DETECTED_LANDMARKS} needed)")
    return ({"ids": found.ids[keep], "positions": found.positions[keep],
             "spread": found.spread[keep]},
            {"found": True, "landmarks": int(keep.sum()), "views": found.views,
             "interocular": found.interocular,
             "views_tried": found.views_tried, "confidence": round(found.confidence, 4),
             "low_confidence": bool(found.info.get("low_confidence")),
             "depth_agreement": bool(found.info.get("depth_agreement")),
             "front": found.front.tolist(), "up": found.up.tolist(),
             "seconds": round(time.perf_counter() - start, 3)})


def _json_kind(value) -> str:
    """The JSON name of a parsed value's type, for messages about a user's file."""
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
            type(None): "null"}.get(type(value), "a number")


def reads_upright(template, target_vertices: np.ndarray, target_faces: np.ndarray,
                  alignment: Similarity) -> dict:
    """``hew.landmarks.front_view_face`` of the target [V, 3] / [F, 3] placed by ``alignment``
    (target -> template), framed on the template's head, with "ok": an upright face found in
    two of its three views or more."""
    from hew.landmarks import front_view_face

    check = front_view_face(alignment.apply(target_vertices), target_faces,
                            frame=template.vertices)
    # one view of three is no sure face (the ogre's back of the head once read so, at 0.69)
    return {**check, "ok": bool(check["upright"] and check["views_found"] >= 2)}


def _half_turned(template, target_vertices: np.ndarray, target_faces: np.ndarray,
                 alignment: Similarity, rng) -> Similarity:
    """``alignment`` turned by 180 degrees about the template's front axis (+z) through its
    landmarks' centroid, refined by the surfaces alone: where a reading's labels are turned
    about the face's axis (MediaPipe reads a face upside down as upright), its similarity
    is off by that half turn."""
    centre = template.landmark_positions().mean(0)
    turn = np.diag([-1.0, -1.0, 1.0])
    turned = Similarity(1.0, turn, centre - turn @ centre).compose(alignment)
    tv, tf = template.vertices, template.faces
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    fixed = L.surface_points(tv, tf, *L.sample_surface(tv, tf, 4000, gen))
    moving = L.surface_points(target_vertices, target_faces,
                              *L.sample_surface(target_vertices, target_faces, 4000, gen))
    return _icp_point_to_plane(moving, fixed, turned, (target_vertices, target_faces), (tv, tf))[0]


def second_reading(template, target_vertices: np.ndarray, target_faces: np.ndarray,
                   alignment: Similarity, info: dict, rows: np.ndarray | None,
                   target_landmarks: np.ndarray | None, detection: dict, *, rng=0,
                   mirror_center: float | None = None, doubtful=None):
    """Check that ``alignment`` (target [V, 3] / [F, 3] -> template; ``info`` as
    ``align_similarity`` returns it; ``rows`` / ``target_landmarks`` [L, 3] the landmark pairs
    it used, as ``align_target_mesh`` returns them, None where no face was found;
    ``detection`` the detection's info) shows an upright face from the template's front
    (:func:`reads_upright`), and where it does not, or where no face was found, read the
    landmarks again from where one shows.

    A reading with a wrong roll (its labels turned about the face's axis: MediaPipe reads a
    face upside down as upright) leaves the face upside down or askew. Candidates, in turn:
    the landmark similarity turned by 180 degrees about the face's axis and refined by the
    surfaces (:func:`_half_turned`), and the surfaces' own alignment (moments + ICP; where no
    face was found, the alignment given). From the first that shows an upright face the
    landmarks are detected again, its front and up given (``detect_target_landmarks``), and
    aligned (``align_similarity``, refined by the surfaces where ``doubtful(detection)``);
    that alignment is kept where it too shows an upright face. Where no candidate gives one,
    the alignment and landmarks given are kept. Returns ``(alignment, info, rows,
    target_landmarks, detection)`` as ``align_target_mesh`` does, with
    ``info["upright_check"]`` and, where a second reading was tried,
    ``info["second_reading"]``."""
    import warnings

    refined = info.get("surface_refine") or {}
    if refined.get("accepted"):  # refine_by_surface found an upright face on it already
        check = {**refined["face"], "ok": True}
    else:
        check = reads_upright(template, target_vertices, target_faces, alignment)
    info["upright_check"] = {k: check[k] for k in ("ok", "found", "upright", "confidence")}
    have_landmarks = target_landmarks is not None
    if check["ok"] and have_landmarks:
        return alignment, info, rows, target_landmarks, detection
    candidates = []
    if have_landmarks:
        candidates.append(("half turn", lambda: _half_turned(
            template, target_vertices, target_faces, alignment, rng)))
        candidates.append(("moments+icp", lambda: align_similarity(
            template.vertices, template.faces, target_vertices, target_faces, rng=rng)[0]))
    elif check["ok"]:  # no face found, but the surfaces' alignment shows one
        candidates.append((info["method"], lambda: alignment))
    tried = []
    upright = None  # the first candidate that shows an upright face, (name, alignment)
    for name, make in candidates:
        candidate = make()
        c = check if candidate is alignment else reads_upright(
            template, target_vertices, target_faces, candidate)
        entry = {"candidate": name, "upright": c["ok"], "confidence": c["confidence"]}
        tried.append(entry)
        if not c["ok"]:
            continue
        upright = upright or (name, candidate)
        front, up = candidate.inverse().apply_directions(np.array([[0.0, 0, 1], [0, 1, 0]]))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the first reading has warned already, if at all
            landmarks, det2 = detect_target_landmarks(target_vertices, target_faces, front, up)
        entry["found"] = det2["found"]
        if landmarks is None:
            entry["reason"] = det2.get("reason")
            continue
        rows2, lm2 = _landmark_pairs(template, landmarks)
        a2, info2 = align_similarity(
            template.vertices, template.faces, target_vertices, target_faces,
            template_landmarks=template.landmark_positions()[rows2], target_landmarks=lm2,
            rng=rng, mirror_center=mirror_center,
            surface_refine=bool(doubtful and doubtful(det2)))
        entry["upright_reread"] = reads_upright(template, target_vertices, target_faces,
                                                a2)["ok"]
        if entry["upright_reread"]:
            info2["upright_check"] = info["upright_check"]
            info2["second_reading"] = {"tried": tried, "from": name}
            info2["method"] += "+reread"
            return a2, info2, rows2, lm2, det2
    if upright is not None and check["found"] and not check["upright"] and have_landmarks:
        # The first reading's alignment shows the face turned, and no reading from an upright
        # candidate aligns upright (the ogre sculpt's pose 17: its re-read frame lifted 60-72
        # degrees off): the upright candidate is kept without landmarks, rather than a face
        # known to be turned.
        name, candidate = upright
        info = {**info, "method": f"{name}+upright",
                "second_reading": {"tried": tried, "from": name, "landmarks": "dropped"}}
        return candidate, info, None, None, {**detection, "found": False,
                                              "reason": "the reading's alignment showed the "
                                                        "face turned; none read again aligned "
                                                        "upright"}
    info["second_reading"] = {"tried": tried, "from": None}
    return alignment, info, rows, target_landmarks, detection
