"""MediaPipe Face Mesh landmarks found, not assumed: in images, on meshes, on templates.

- :func:`detect_image`: the 478 landmarks of the refined face mesh in one RGB image, with the
  face detector's confidence (``None`` where no face reaches ``min_confidence``).
- :func:`detect_mesh`: the landmarks of a head mesh in any orientation, scale and units.
  (1) A sweep: shaded renders from 20 directions spread over the sphere (taken in
  farthest-point order, 4 at a time), each at 8 image rolls (two camera rolls, four quarter
  turns of the image each), rank the views by the detector's confidence; it stops once two
  views from nearby directions agree on a confident, upright face. (2) The best view is
  rendered upright, read at its four quarter turns (the most confident reading kept: MediaPipe
  reads a face upside down as upright with its labels turned), and its landmarks are lifted
  onto the surface, which gives the face's frame (front, up) and size. (3) A spread of views
  around that front (the face framed to fill the image), each detected; every 2D landmark is
  lifted onto the surface through the rasterizer (the triangle under it, the camera ray through
  the landmark intersected with that triangle).
  (4) Per landmark, the views' surface points are fused: observations where the surface is
  seen at a grazing angle are dropped (MediaPipe also places landmarks the head hides, on the
  silhouette), then the coordinate-wise median, observations farther than 3 median absolute
  deviations (and at least 2 % of the interocular distance) from it rejected, the mean of the
  rest snapped onto the surface. The spread (RMS distance of the kept observations to the
  fused point) is reported per landmark.
- :func:`template_landmarks`: the same as a template's ``Landmarks`` (face + barycentrics).

Renders are lit from the camera (a light at the viewer): MediaPipe finds faces on plain grey
shaded renders lit so, and none on renders lit from a fixed world direction. Views below
``min_confidence`` are not used: the detector has "found" faces on the back of a head at
confidence 0.3 (0.6 by default here; frontal renders of the built-in head score about 0.9).

Needs the ``mediapipe`` package at the version the ``landmarks`` extra pins (its wheel ships
the face detection and face landmark models, so nothing is downloaded).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from hew.evaluate.drift import landmark_error
from hew.landmarks.detect import (
    CHIN,
    FOREHEAD,
    LEFT_EYE_CONTOUR,
    LEFT_EYE_OUTER,
    LEFT_PUPIL,
    MIN_CONFIDENCE,
    NUM_LANDMARKS,
    RIGHT_EYE_CONTOUR,
    RIGHT_EYE_OUTER,
    RIGHT_PUPIL,
    SWEEP_CONFIDENCE,
    SWEEP_RESOLUTION,
    LandmarkError,
    LandmarksUnavailable,
    NoFaceFound,
    detect_image,
    face_confidence,
    turn_confidences,
)

__all__ = [
    "MeshLandmarks",
    "detect_mesh",
    "template_landmarks",
    "render_shaded",
    "lift_points",
    "fuse_observations",
    "face_check",
    "face_check_or_reason",
    "front_view_face",
    "mirror_partners",
    "symmetrize_landmarks",
    "condition_check",
]


# --------------------------------------------------------------------------------------------
# Rendering and lifting


def render_shaded(vertices: np.ndarray, faces: np.ndarray, cameras, resolution: int,
                  background: float = 0.5) -> tuple[np.ndarray, torch.Tensor]:
    """Grey renders lit from the camera (a light at the viewer, two-sided: scans may be open or
    inconsistently wound) and their raster: (images [B, R, R, 3] float32 in [0, 1], rast [B, R,
    R, 4] as ``hew.render.rasterize`` returns it)."""
    from hew import render

    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int32)
    g = render.raster_normals(v, f, cameras, resolution)
    rast, covered = g["rast"], g["coverage"]
    normals = g["normals"] / g["normals"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    to_camera = torch.nn.functional.normalize(cameras.eye - v.mean(0), dim=-1)
    cos = torch.einsum("bhwi,bi->bhw", normals, to_camera).abs()[..., None]
    grey = 0.8 * (0.2 + 0.8 * cos)
    image = covered * grey + (1.0 - covered) * background
    return image.expand(*image.shape[:3], 3).numpy(), rast


def _project(cameras, index: int, points: np.ndarray, size: int) -> np.ndarray:
    """Continuous pixel coordinates [N, 2] of world points [N, 3] in view ``index`` (float64,
    ``Cameras.project``'s convention)."""
    mvp = cameras.view_projection[index].double().numpy()
    h = np.c_[points, np.ones(len(points))] @ mvp.T
    ndc = h[:, :2] / h[:, 3:4]
    return np.stack([(ndc[:, 0] + 1.0) * 0.5 * size, (1.0 - ndc[:, 1]) * 0.5 * size], axis=1)


def _unproject(cameras, index: int, pixels: np.ndarray, size: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """World rays (origins [N, 3], unit directions [N, 3]) through continuous pixel coordinates
    [N, 2] of view ``index`` (``Cameras.project``'s convention)."""
    mvp = cameras.view_projection[index].double().numpy()
    inv = np.linalg.inv(mvp)
    ndc = np.stack([2.0 * pixels[:, 0] / size - 1.0, 1.0 - 2.0 * pixels[:, 1] / size], axis=1)
    ends = []
    for z in (-1.0, 1.0):
        h = np.c_[ndc, np.full(len(ndc), z), np.ones(len(ndc))] @ inv.T
        ends.append(h[:, :3] / h[:, 3:4])
    d = ends[1] - ends[0]
    return ends[0], d / np.linalg.norm(d, axis=1, keepdims=True)


def lift_points(vertices: np.ndarray, faces: np.ndarray, cameras, index: int,
                rast: torch.Tensor, pixels: np.ndarray, search: int = 3
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lift 2D points of one view onto the surface the view sees.

    pixels [N, 2] continuous pixel coordinates in view ``index`` of ``cameras``, rendered as
    ``rast`` [B, R, R, 4]. The triangle under each point is the rasterizer's at its pixel (or,
    on the background, at the nearest covered pixel within ``search`` pixels: MediaPipe puts
    outline landmarks on the silhouette); the ray through the point is intersected with that
    triangle's plane. Returns (face [N] int64, -1 where nothing is under the point;
    barycentric [N, 3]; points [N, 3]; cosine [N] between the face normal and the direction to
    the camera, absolute: 1 seen head-on, 0 at grazing angle).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    tri = rast[index, ..., 3].round().long().numpy() - 1  # [R, R], -1 on the background
    size = tri.shape[0]
    px = np.asarray(pixels, np.float64)
    col = np.clip(np.floor(px[:, 0]).astype(np.int64), 0, size - 1)
    row = np.clip(np.floor(px[:, 1]).astype(np.int64), 0, size - 1)
    inside = (px[:, 0] >= 0) & (px[:, 0] < size) & (px[:, 1] >= 0) & (px[:, 1] < size)
    face = np.where(inside, tri[row, col], -1)
    if search > 0 and (face < 0).any():
        covered_r, covered_c = np.nonzero(tri >= 0)
        for n in np.flatnonzero((face < 0) & inside):
            d2 = (covered_r - row[n]) ** 2 + (covered_c - col[n]) ** 2
            if len(d2) and d2.min() <= search * search:
                k = int(np.argmin(d2))
                face[n] = tri[covered_r[k], covered_c[k]]
    origin, direction = _unproject(cameras, index, px, size)
    bary = np.zeros((len(px), 3))
    points = np.zeros((len(px), 3))
    cosine = np.zeros(len(px))
    ok = face >= 0
    if ok.any():
        a, b, c = (v[f[face[ok], k]] for k in range(3))
        n = np.cross(b - a, c - a)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        denom = (n * direction[ok]).sum(1)
        t = ((a - origin[ok]) * n).sum(1) / np.where(np.abs(denom) > 1e-12, denom, 1e-12)
        p = origin[ok] + t[:, None] * direction[ok]
        w = _barycentric(p, a, b, c)
        bary[ok] = w
        points[ok] = w[:, :1] * a + w[:, 1:2] * b + w[:, 2:3] * c
        cosine[ok] = np.abs(denom)
    return face, bary, points, cosine


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric weights [N, 3] of points [N, 3] in triangles (a, b, c), clamped onto the
    triangle (a ray near an edge may meet the plane just outside it)."""
    e1, e2, ep = b - a, c - a, p - a
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d20, d21 = (ep * e1).sum(1), (ep * e2).sum(1)
    den = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    wb = (d11 * d20 - d01 * d21) / den
    wc = (d00 * d21 - d01 * d20) / den
    w = np.clip(np.stack([1.0 - wb - wc, wb, wc], axis=1), 0.0, None)
    return w / np.maximum(w.sum(1, keepdims=True), 1e-300)


# detect_mesh's smallest rejection radius of a landmark's fused observations, a fraction of the
# interocular distance: observations this close to the median are all kept.
FUSION_FLOOR = 0.02


def fuse_observations(points: np.ndarray, valid: np.ndarray, floor: float
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust fusion of per-view observations.

    points [K, L, 3] surface points of L landmarks in K views, valid [K, L] bool; ``floor``:
    the smallest rejection radius (world units). Per landmark: the coordinate-wise median,
    observations beyond max(3 x the median absolute distance, floor) from it rejected, the mean
    of the rest. Returns (fused [L, 3] (NaN where no view has the landmark), spread [L] (RMS
    distance of the kept observations to the fused point), kept [K, L] bool).
    """
    k, n = valid.shape
    fused = np.full((n, 3), np.nan)
    spread = np.full(n, np.nan)
    kept = np.zeros_like(valid)
    for j in range(n):
        obs = np.flatnonzero(valid[:, j])
        if len(obs) == 0:
            continue
        p = points[obs, j]
        med = np.median(p, axis=0)
        dist = np.linalg.norm(p - med, axis=1)
        radius = max(3.0 * float(np.median(dist)), floor)
        keep = dist <= radius
        fused[j] = p[keep].mean(0)
        spread[j] = float(np.sqrt(np.mean(((p[keep] - fused[j]) ** 2).sum(1))))
        kept[obs[keep], j] = True
    return fused, spread, kept


# --------------------------------------------------------------------------------------------
# Meshes


def _fibonacci_directions(count: int) -> np.ndarray:
    """``count`` unit vectors spread evenly over the sphere [count, 3]."""
    i = np.arange(count) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / count)
    theta = math.pi * (1.0 + 5.0**0.5) * i
    return np.stack([np.sin(phi) * np.cos(theta), np.cos(phi), np.sin(phi) * np.sin(theta)], 1)


def _cameras(eyes: np.ndarray, target: np.ndarray, ups: np.ndarray, dist: float, fov: float):
    """Cameras at ``eyes`` [B, 3] looking at ``target`` [3] with image-up ``ups`` [B, 3]."""
    from hew.render.cameras import Cameras, look_at, perspective

    eye = torch.as_tensor(eyes, dtype=torch.float32)
    tgt = torch.as_tensor(np.broadcast_to(target, eyes.shape).copy(), dtype=torch.float32)
    view = look_at(eye, tgt, torch.as_tensor(ups, dtype=torch.float32))
    proj = perspective(torch.full((len(eyes),), float(fov)), 1.0, dist * 0.05, dist * 4.0)
    return Cameras(view, proj, eye)


def _spread_order(dirs: np.ndarray) -> np.ndarray:
    """``dirs`` [N, 3] in farthest-point order (each next direction the one farthest from those
    before it), starting from the first."""
    order = [0]
    nearest = dirs @ dirs[0]
    for _ in range(len(dirs) - 1):
        nearest[order] = np.inf
        nxt = int(np.argmin(nearest))
        order.append(nxt)
        nearest = np.maximum(nearest, dirs @ dirs[nxt])
    return dirs[order]


def _turned_up(sweep_views: list, row: int, k: int) -> np.ndarray:
    """The world direction at the top of sweep view ``row``'s image after ``k`` quarter turns:
    np.rot90 turns counter-clockwise, so the top then shows what lay towards cos(k 90) up +
    sin(k 90) right."""
    _, right, up = next(entry for entry in sweep_views if entry[0] == row)
    angle = math.radians(90.0 * k)
    return math.cos(angle) * up + math.sin(angle) * right


def _ranked_views(scores: np.ndarray) -> list[tuple[int, int, float]]:
    """(row, best quarter turn, its score) of each swept view [R, 4], best first."""
    turn = scores.argmax(1)
    return [(int(r), int(turn[r]), float(scores[r, turn[r]])) for r in np.argsort(-scores.max(1))]


def _sweep_settled(scores: np.ndarray, dirs: np.ndarray, sweep_views: list,
                   min_confidence: float) -> bool:
    """Whether the sweep so far has seen the face for sure: two views from different
    directions (within 90 degrees of each other) at ``min_confidence`` or more whose upright
    turns agree within 60 degrees. One confident view alone may be a false hit (on hair or a
    crown); the rest of the sweep is then run so that the real face gets its turn."""
    confident = [(r, k) for r, k, s in _ranked_views(scores) if s >= min_confidence]
    for a, (ra, ka) in enumerate(confident):
        for rb, kb in confident[a + 1:]:
            da, db = dirs[ra % len(dirs)], dirs[rb % len(dirs)]
            if ra % len(dirs) == rb % len(dirs) or da @ db < 0.0:
                continue
            if _turned_up(sweep_views, ra, ka) @ _turned_up(sweep_views, rb, kb) > 0.5:
                return True
    return False


# A reading whose shape disagrees with the surface it lies on is a misreading: MediaPipe's
# predicted depth of the 468 surface landmarks against the rendered depth at their lifted
# points correlates 0.90-0.96 for readings of a face upright (igea, nefertiti, the built-in
# head) and 0.71 for the Nefertiti bust read upside down with its labels turned.
MIN_DEPTH_AGREEMENT = 0.8
# The sweep stops early only on views this confident (frontal renders of the scans score
# 0.8-0.9): on the ogre, two views at 0.6-0.74 stopped it before its best view (0.81) came,
# and the frame from them was 70-170 degrees off (ogre_head poses 2 and 6).
SWEEP_SETTLE_CONFIDENCE = 0.8
# The views around a face's frame that must show a face for the frame to be taken at once:
# a frame lifted off the face shows it in one or two of its 13 views (Max Planck's pose 6 and
# the ogre's pose 14: one view at 0.52-0.57, the frame 107 and 170 degrees off the face, the
# reading fused from it upside down with its labels turned); ogre_head pose 8's second frame
# had 2 (at 0.82-0.85) and was 180 degrees off.
MIN_FRAME_VIEWS = 3


def _depth_agreement(vertices, faces, cameras, rast: torch.Tensor, read) -> float:
    """Correlation between MediaPipe's predicted relative depth of the 468 surface landmarks of
    ``read`` (view 0 of ``cameras``) and the distance from the camera of the surface points they
    lift onto: near 1 where the reading's shape is the mesh's."""
    fid, _, pts, _ = lift_points(vertices, faces, cameras, 0, rast, read.points[:468], search=0)
    ok = fid >= 0
    if ok.sum() < 100:
        return 0.0
    depth = np.linalg.norm(pts[ok] - cameras.eye[0].double().numpy(), axis=1)
    return float(np.corrcoef(read.z[:468][ok], depth)[0, 1])


def _read_turns(image: np.ndarray, threshold: float, agreement, min_agreement: float,
                upright_first: bool = False):
    """The landmarks of ``image`` [R, R, 3] read at those of its quarter turns the detector
    scores at ``threshold`` or more, most confident first (the image as it is first where
    ``upright_first``), points turned back into the image: the first reading with
    ``agreement(reading) >= min_agreement``, or None; and the detector runs."""
    from hew.landmarks.detect import ImageLandmarks, _rotate_back

    scores = turn_confidences(image)
    runs = 4
    order = np.argsort(-scores)
    if upright_first:
        order = np.r_[0, order[order != 0]]
    for k in order:
        if scores[k] < threshold:
            break
        found = detect_image(np.rot90(image, int(k)), threshold)
        runs += 1
        if found is None:
            continue
        read = ImageLandmarks(_rotate_back(found.points, int(k), image.shape[0]), found.z,
                              found.confidence)
        if agreement(read) >= min_agreement:
            return read, runs
    return None, runs


@dataclass
class MeshLandmarks:
    """Landmarks detected on a mesh.

    ids [L] MediaPipe ids (0..477); faces [L] the mesh face each lies on, barycentric [L, 3];
    positions [L, 3] (mesh units); spread [L]: RMS distance of the fused views' observations to
    the landmark (mesh units); observations [L]: views kept per landmark; views: views with a
    confident face (of ``views_tried``); confidence: the detector's median score over them;
    front / up [3]: the face's viewing direction and up in the mesh's frame; interocular:
    distance between the pupils (mesh units).
    """

    ids: np.ndarray
    faces: np.ndarray
    barycentric: np.ndarray
    positions: np.ndarray
    spread: np.ndarray
    observations: np.ndarray
    views: int
    views_tried: int
    confidence: float
    front: np.ndarray
    up: np.ndarray
    interocular: float
    info: dict = field(default_factory=dict)

    def position(self, mediapipe_id: int) -> np.ndarray:
        return self.positions[int(np.flatnonzero(self.ids == mediapipe_id)[0])]

    def to_target(self) -> dict:
        """{"ids", "positions"}: the form ``hew.fit.fit_mesh(target_landmarks=)`` takes."""
        return {"ids": self.ids.copy(), "positions": self.positions.copy()}


def _face_frame(points: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(front, up, right) of a face from its eye corners, forehead and chin: right points to
    the subject's left (+x of a template that faces +z)."""
    right = points[LEFT_EYE_OUTER] - points[RIGHT_EYE_OUTER]
    right /= np.linalg.norm(right)
    up = points[FOREHEAD] - points[CHIN]
    up -= (up @ right) * right
    up /= np.linalg.norm(up)
    return np.cross(right, up), up, right


def _detect_views(vertices, faces, cameras, resolution: int, min_confidence: float):
    """Detect in every view of ``cameras``: (images, rast, [ImageLandmarks | None])."""
    images, rast = render_shaded(vertices, faces, cameras, resolution)
    return images, rast, [detect_image(im, min_confidence) for im in images]


def detect_mesh(vertices: np.ndarray, faces: np.ndarray, *, resolution: int = 512,
                min_confidence: float = MIN_CONFIDENCE, sweep: int = 20, sweep_batch: int = 4,
                spread_degrees: tuple[float, ...] = (0.0, 20.0, 40.0),
                front: np.ndarray | None = None, up: np.ndarray | None = None,
                what: str = "mesh") -> MeshLandmarks:
    """The 478 MediaPipe landmarks of a head mesh [V, 3] / [F, 3], in any orientation, scale
    and units (see the module notes).

    resolution: size of the detection renders; sweep: directions tried to find the face
    (skipped when ``front`` and ``up``, the face's direction and up in the mesh's frame, are
    given; ``up`` may be off by quarter turns), rendered ``sweep_batch`` at a time until the
    face is settled; spread_degrees: the fused views' angles off the front (0, and rings of 6
    views at each further angle, elevations squeezed to two thirds; where none of them reaches
    ``min_confidence``, those at the sweep's threshold are fused and ``info["low_confidence"]``
    says so). Raises NoFaceFound where no view
    shows a face the detector is confident about; ``what`` names the mesh in messages.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise LandmarkError(f"{what}: vertices must be [V, 3] and faces [F, 3], got {v.shape} "
                            f"and {f.shape}")
    if not np.all(np.isfinite(v)) or f.min() < 0 or f.max() >= len(v):
        raise LandmarkError(f"{what}: non-finite vertices or face indices out of range")
    lo, hi = v[np.unique(f)].min(0), v[np.unique(f)].max(0)
    center = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    if radius <= 0:
        raise LandmarkError(f"{what}: all vertices coincide")
    fov = 30.0
    dist = radius / math.sin(math.radians(fov) * 0.5) * 1.05
    tried = 0

    # 1. the sweep: which directions, and which quarter turns of the image, show a face
    candidates = []  # (front, up, sweep confidence), best first
    sweep_views = []  # (score row, camera right [3], camera up [3]) of each view swept
    best = None
    if front is None or up is None:
        # Farthest-point order: the first few directions already cover the sphere coarsely,
        # so a sweep stopped early has looked all round the mesh.
        dirs = _spread_order(_fibonacci_directions(sweep))
        scores = np.zeros((2 * len(dirs), 4))  # rows: each direction at its two camera rolls
        for start in range(0, len(dirs), sweep_batch):
            idx = np.arange(start, min(start + sweep_batch, len(dirs)))
            block = dirs[idx]
            ups = np.where(np.abs(block[:, 1:2]) > 0.9, [[0.0, 0.0, 1.0]], [[0.0, 1.0, 0.0]])
            # two camera rolls 45 degrees apart, each image at its 4 quarter turns: the face
            # is within 22.5 degrees of upright in one of the 8 (the detector tolerates that)
            tilted = np.cross(block, ups)
            ups = np.concatenate([ups, ups + tilted / np.linalg.norm(tilted, axis=1,
                                                                      keepdims=True)])
            cams = _cameras(center + dist * np.concatenate([block, block]), center, ups, dist,
                            fov)
            images, _ = render_shaded(v, f, cams, SWEEP_RESOLUTION)
            for j, im in enumerate(images):
                row = idx[j % len(idx)] + (len(dirs) if j >= len(idx) else 0)
                scores[row] = turn_confidences(im)
                view = cams.view[j].double().numpy()
                sweep_views.append((row, view[0, :3], view[1, :3]))
            tried += 8 * len(idx)
            if _sweep_settled(scores, dirs, sweep_views, max(min_confidence,
                                                             SWEEP_SETTLE_CONFIDENCE)):
                break
        best = round(float(scores.max()), 2)
        # the sweep only ranks: every candidate is verified upright at full resolution below
        if best < SWEEP_CONFIDENCE:
            raise NoFaceFound(
                f"{what}: no face found in shaded renders from {sweep} directions at 8 image "
                f"rolls each (best detector confidence {best:.2f} < {SWEEP_CONFIDENCE}); "
                "hew needs a head with a face (eyes, nose, mouth) to place its landmarks, or "
                "give the landmarks yourself (--target-landmarks)")
        # the best turn of each view, the 8 best views (a false hit, on hair or a crown, scores
        # in one view: the real face must still get its turn)
        for row, k, score in _ranked_views(scores)[:8]:
            if score < SWEEP_CONFIDENCE:
                break
            candidates.append((dirs[row % len(dirs)], _turned_up(sweep_views, row, k), score))
    else:
        candidates.append((np.asarray(front, np.float64), np.asarray(up, np.float64), None))

    # 2. the face's frame and size from the landmarks of the upright view towards it (the
    # sweep's best candidates in turn: a low-resolution hit may not hold up)
    frame_ids = [RIGHT_EYE_OUTER, LEFT_EYE_OUTER, FOREHEAD, CHIN]

    def face_frame(front: np.ndarray, up: np.ndarray, threshold: float, min_agreement: float,
                   upright_first: bool):
        """(front, up, right, lifted frame points) of the face seen upright from ``front``."""
        nonlocal tried
        front = front / np.linalg.norm(front)
        up = up - (up @ front) * front
        up = up / np.linalg.norm(up)
        cams = _cameras(center[None] + dist * front[None], center, up[None], dist, fov)
        images, rast = render_shaded(v, f, cams, resolution)
        # The view's up is a guess (the sweep's, or the caller's): the face may lie turned by a
        # quarter or a half turn in the image, and MediaPipe reads a face upside down as an
        # upright one with its labels turned (a frame 180 degrees off). Each quarter turn of
        # the image is read, most confident first, until a reading's shape agrees with the
        # surface; its points are turned back.
        read, runs = _read_turns(images[0], threshold,
                                 lambda r: _depth_agreement(v, f, cams, rast, r), min_agreement,
                                 upright_first)
        tried += runs
        if read is None:
            return None
        fid, _, pts, _ = lift_points(v, f, cams, 0, rast, read.points[frame_ids])
        if (fid < 0).any():
            return None
        face_front, face_up, face_right = _face_frame(dict(zip(frame_ids, pts, strict=True)))
        if face_front @ front < 0:  # a mirrored detection would flip the frame
            face_front = -face_front
        return face_front, face_up, face_right, pts

    # The sweep's best view may see the face three-quarters (the detector is less sure there):
    # its frame is taken at the sweep's threshold, then refined once from straight in front.
    # Readings that disagree with the surface are passed over while any candidate gives one
    # that agrees; a stylised face may agree with none (the ogre: under 0.8), and then each
    # view is read as the sweep turned it first, its other turns only where that reads none.
    def frames():
        for min_agreement, upright_first in ((MIN_DEPTH_AGREEMENT, False), (-1.0, True)):
            for cand_front, cand_up, _ in candidates:
                frame = face_frame(cand_front, cand_up, SWEEP_CONFIDENCE, min_agreement,
                                   upright_first)
                if frame is None:
                    continue
                if best is not None:  # a frame found by the sweep; a given front and up are kept
                    frame = face_frame(frame[0], frame[1], min_confidence, min_agreement,
                                       upright_first) or frame
                yield frame, min_agreement > 0

    # 3. a spread of views around the front, the face framed to fill about 60 % of the image
    relaxed = min(SWEEP_CONFIDENCE, min_confidence)

    def fused_views(frame):
        nonlocal tried
        face_front, face_up, face_right, pts = frame
        face_center = pts.mean(0)
        face_size = float(np.linalg.norm(pts[2] - pts[3]))  # forehead to chin
        fdist = 0.5 * face_size / 0.6 / math.tan(math.radians(fov) * 0.5) * 1.4
        basis = np.stack([face_right, face_up, face_front], 1)
        eyes, ups = [], []
        for ring in spread_degrees:
            for az in (0.0,) if ring == 0 else np.arange(6) * 60.0 + 30.0:
                a, b = math.radians(ring) * math.cos(math.radians(az)), math.radians(
                    ring) * math.sin(math.radians(az)) * 2.0 / 3.0
                d = basis @ np.array([math.sin(a) * math.cos(b), math.sin(b),
                                      math.cos(a) * math.cos(b)])
                eyes.append(face_center + fdist * d)
                ups.append(face_up)
        cams = _cameras(np.asarray(eyes), face_center, np.asarray(ups), fdist, fov)
        views, rast, found = _detect_views(v, f, cams, resolution, relaxed)
        tried += len(eyes)
        confident = [i for i, d in enumerate(found)
                     if d is not None and d.confidence >= min_confidence]
        low_confidence = not confident
        if low_confidence:
            # A stylised or worn face (a sculpt, a bust) may score under min_confidence in
            # every view although its frame was found: these views all look at that face from
            # within 40 degrees, where no false hit on the back of a head can come in, so the
            # views at the sweep's threshold are fused (reported as low_confidence).
            confident = [i for i, d in enumerate(found) if d is not None]
        return cams, rast, found, confident, low_confidence, face_size, views

    # A frame whose views around it show no face (a misread frame lifted askew) gives way to
    # the next candidate's, up to three frames.
    # A frame must show the face in MIN_FRAME_VIEWS of its views: one seen in fewer is set
    # aside for the next candidate's and is used only where no later frame does better.
    attempts = 0
    set_aside = None
    confident = []
    for tried_frame in frames():
        frame, agreed = tried_frame
        attempts += 1
        cams, rast, found, confident, low_confidence, face_size, views = fused_views(frame)
        if len(confident) < MIN_FRAME_VIEWS:
            if attempts == 1 and confident:
                set_aside = (tried_frame, cams, rast, found, confident, low_confidence,
                             face_size, views)
            confident = []
        if confident or attempts == 3:
            break
    if not confident and set_aside is not None:
        (frame, agreed), cams, rast, found, confident, low_confidence, face_size, views = (
            set_aside)
    if attempts == 0:
        raise NoFaceFound(
            f"{what}: no face found: the sweep's {len(candidates)} best views (confidence up to "
            f"{best}) show none at {resolution} px at any quarter turn (or its eyes, forehead "
            "or chin are not on the surface); the mesh may not be a head with a face, or give "
            "the landmarks yourself (--target-landmarks)")
    if not confident:
        raise NoFaceFound(f"{what}: no face in the {len(found)} views around the face's front "
                          f"reaches the detector confidence {relaxed} (the best "
                          f"{max(face_confidence(im) for im in views):.2f}, {attempts} face "
                          "frames tried); the face may be too stylised or worn for MediaPipe: "
                          "give the landmarks yourself (--target-landmarks)")
    face_front, face_up = frame[0], frame[1]

    # 4. lift each view's landmarks and fuse
    obs = np.zeros((len(confident), NUM_LANDMARKS, 3))
    valid = np.zeros((len(confident), NUM_LANDMARKS), dtype=bool)
    for r, i in enumerate(confident):
        fid, _, pts, cosine = lift_points(v, f, cams, i, rast, found[i].points)
        obs[r] = pts
        # grazing: MediaPipe also places the landmarks the head hides, on the silhouette
        valid[r] = (fid >= 0) & (cosine > 0.25)
    eyes_np = obs[:, [RIGHT_PUPIL, LEFT_PUPIL]]
    interocular = float(np.median(np.linalg.norm(eyes_np[:, 0] - eyes_np[:, 1], axis=1)))
    fused, spread, kept = fuse_observations(obs, valid, FUSION_FLOOR * interocular)
    missing = np.flatnonzero(np.isnan(fused[:, 0]))
    if len(missing):  # seen only at grazing angles: the front view's lift
        fid, _, pts, _ = lift_points(v, f, cams, confident[0], rast,
                                     found[confident[0]].points[missing])
        fused[missing] = np.where((fid >= 0)[:, None], pts, np.nan)
        spread[missing] = np.nan
        kept[0, missing] = fid >= 0
    # The fused mean of points on a curved surface lies off it (inside a convex jaw): each is
    # lifted again through the rasterizer, in the kept view that sees it most head-on, so the
    # landmark is a surface point a camera sees (a closest point can land in the mouth cavity).
    good = np.flatnonzero(np.isfinite(fused[:, 0]))
    face_ids = np.full(NUM_LANDMARKS, -1, np.int64)
    bary = np.zeros((NUM_LANDMARKS, 3))
    positions = np.full((NUM_LANDMARKS, 3), np.nan)
    best_cos = np.full(NUM_LANDMARKS, -1.0)
    for r, i in enumerate(confident):
        sel = good[kept[r, good]]
        if len(sel) == 0:
            continue
        pixels = _project(cams, i, fused[sel], resolution)
        fid, w, pts, cosine = lift_points(v, f, cams, i, rast, pixels)
        better = (fid >= 0) & (cosine > best_cos[sel])
        take = sel[better]
        face_ids[take], bary[take], positions[take] = fid[better], w[better], pts[better]
        best_cos[take] = cosine[better]
    good = np.flatnonzero(face_ids >= 0)
    face_ids, bary, positions = face_ids[good], bary[good], positions[good]
    left, right = (np.flatnonzero(good == i) for i in (LEFT_PUPIL, RIGHT_PUPIL))
    if len(left) and len(right):
        interocular = float(np.linalg.norm(positions[left[0]] - positions[right[0]]))
    conf = float(np.median([found[i].confidence for i in confident]))
    return MeshLandmarks(
        ids=good.astype(np.int32), faces=face_ids.astype(np.int32), barycentric=bary,
        positions=positions, spread=spread[good], observations=kept.sum(0)[good],
        views=len(confident), views_tried=tried, confidence=conf, front=face_front,
        up=face_up, interocular=interocular,
        info={"sweep_confidence": best, "fused_views": len(found), "face_size": face_size,
              "low_confidence": low_confidence, "depth_agreement": agreed,
              "frames_tried": attempts,
              "fused_confidence": [None if d is None else round(d.confidence, 3)
                                   for d in found]})


def template_landmarks(template, **kwargs):
    """Detect a template's landmarks on its own renders (``detect_mesh``) as its
    ``Landmarks`` (face index + barycentrics): the 468 surface landmarks, and the pupils 468 /
    473 as the centroid of their eye contour (on a head whose eyes are holes an iris centre has
    no surface point; the ControlNet annotator draws the pupils there)."""
    from hew.templates.base import Landmarks

    found = detect_mesh(template.vertices, template.faces, what=f"template {template.name!r}",
                        **kwargs)
    surface = found.ids < 468
    ids = np.concatenate([found.ids[surface], [RIGHT_PUPIL, LEFT_PUPIL]])
    faces = np.concatenate([found.faces[surface], [-1, -1]])
    bary = np.concatenate([found.barycentric[surface], np.zeros((2, 3))])
    centroid_of = {RIGHT_PUPIL: list(RIGHT_EYE_CONTOUR), LEFT_PUPIL: list(LEFT_EYE_CONTOUR)}
    return Landmarks(ids, faces, bary, centroid_of), found


# --------------------------------------------------------------------------------------------
# Mirror symmetry


def mirror_partners(ids: np.ndarray, positions: np.ndarray, center: float, axis: int = 0
                    ) -> dict[int, int]:
    """The mirror partner of each landmark of a symmetric face (a template's table: ``ids``
    [L], ``positions`` [L, 3], mirror plane x_axis = ``center``): the landmark nearest to its
    reflection, kept where the pairing is mutual (a landmark on the midline is its own)."""
    from scipy.spatial import cKDTree

    p = np.asarray(positions, np.float64)
    ids = np.asarray(ids, np.int64)
    q = p.copy()
    q[:, axis] = 2.0 * center - q[:, axis]
    _, nearest = cKDTree(p).query(q)
    return {int(ids[a]): int(ids[b]) for a, b in enumerate(nearest) if nearest[b] == a}


# A face is symmetrised only where its surface is nearly mirror-symmetric about the plane its
# landmark pairs give: the landmarks reflected in that plane lie within this fraction of the
# face's RMS radius (the landmarks' about their centroid) of the surface (median).
MAX_LANDMARK_ASYMMETRY = 0.02


def symmetrize_landmarks(ids: np.ndarray, positions: np.ndarray, partners: dict[int, int],
                         vertices: np.ndarray, faces: np.ndarray,
                         max_asymmetry: float = MAX_LANDMARK_ASYMMETRY
                         ) -> tuple[np.ndarray, dict]:
    """Average detected landmarks with their mirror partners' reflections, on a face that is
    symmetric: MediaPipe's scatter on one side is independent of the other's, so the average
    of the two halves it (what ``tools/make_makehuman_landmarks.py`` does for the built-in
    table).

    ids [L] / positions [L, 3]: landmarks on the mesh ``vertices`` [V, 3] / ``faces`` [F, 3];
    partners: MediaPipe id -> its mirror's (``mirror_partners``). The mirror plane is the
    face's own, fitted to the pairs (normal: the main direction of the differences between
    partners; offset: their midpoints'). The face counts as symmetric where the landmarks
    reflected in that plane lie within ``max_asymmetry`` x the face's RMS radius (the
    landmarks' about their centroid) of the surface (median); then each landmark whose
    partner was detected is replaced by the mean of itself and its partner's reflection,
    snapped onto the surface. Returns (positions [L, 3], {"symmetrized", "asymmetry" (the
    median over the radius), "pairs"}).
    """
    from hew.mesh.query import closest_points

    ids = np.asarray(ids, np.int64)
    p = np.asarray(positions, np.float64)
    row = {int(i): r for r, i in enumerate(ids.tolist())}
    pairs = np.array([(r, row[partners[int(i)]]) for r, i in enumerate(ids.tolist())
                      if partners.get(int(i)) in row], dtype=np.int64).reshape(-1, 2)
    info = {"symmetrized": False, "asymmetry": None, "pairs": int(len(pairs))}
    sides = pairs[pairs[:, 0] != pairs[:, 1]]
    if len(sides) < 6:
        return p, info
    d = p[sides[:, 0]] - p[sides[:, 1]]
    normal = np.linalg.eigh(d.T @ d)[1][:, -1]
    offset = float(np.mean((p[pairs[:, 0]] + p[pairs[:, 1]]) @ normal) * 0.5)

    def reflect(x: np.ndarray) -> np.ndarray:
        return x - 2.0 * (x @ normal - offset)[:, None] * normal

    radius = float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    gap, _, _ = closest_points(reflect(p), v, f)
    info["asymmetry"] = round(float(np.median(gap)) / max(radius, 1e-300), 5)
    if info["asymmetry"] > max_asymmetry:
        return p, info
    out = p.copy()
    out[pairs[:, 0]] = 0.5 * (p[pairs[:, 0]] + reflect(p[pairs[:, 1]]))
    _, _, out[pairs[:, 0]] = closest_points(out[pairs[:, 0]], v, f)
    info["symmetrized"] = True
    return out, info


# --------------------------------------------------------------------------------------------
# The face check


def _head_orbit(vertices: np.ndarray, azimuths, elevation: float, fov: float = 30.0):
    """Orbit cameras around a head in the template frame (+y up, the face towards +z) that
    frame the whole head; (cameras, distance)."""
    from hew.render.cameras import orbit_cameras

    lo, hi = vertices.min(0), vertices.max(0)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    dist = radius / math.sin(math.radians(fov) * 0.5) * 1.05
    cams = orbit_cameras(list(azimuths), elevation, dist, fov,
                         (0.5 * (lo + hi)).astype(np.float32), near=dist * 0.05,
                         far=dist * 4.0)
    return cams, dist


def projected_landmarks(template, vertices: np.ndarray, cameras, rast: torch.Tensor
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The template's landmarks on ``vertices`` projected into each view: (ids [L], pixels
    [B, L, 2], visible [B, L] bool), visibility by the rendered depth as the ControlNet
    condition decides it."""
    from hew.generate.condition import _linear_depth, project_landmarks
    from hew.guidance import landmark_visibility_from_depth

    v = np.asarray(vertices, np.float64)
    points = torch.as_tensor(template.landmarks.positions(v, template.faces), dtype=torch.float32)
    size = rast.shape[1]
    pixels, depth = project_landmarks(points, cameras, size, size)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    dist = float(cameras.radius.max()) if cameras.radius is not None else diag
    pixel = 2.0 * dist * math.tan(math.radians(float(cameras.fov_y.max())) * 0.5) / size
    visible = landmark_visibility_from_depth(pixels, depth, _linear_depth(rast, cameras),
                                             0.01 * diag + 2.0 * pixel)
    return np.asarray(template.landmarks.ids), pixels.numpy().astype(np.float64), visible.numpy()


# The face check frames the avatar's landmarks' box grown by this factor about its centre, not
# the whole avatar: a bust's crown or shoulders otherwise shrink the face below what the
# detector finds (Nefertiti's fitted head: no face in any view framed whole, confidence
# 0.76-0.82 framed so). 1.4-1.6 found every view of the built-in head, the demo's result and
# that bust; 1.75 lost the bust's +45 degree view (confidence 0.59).
FACE_BOX_MARGIN = 1.5


def face_box(landmarks: np.ndarray, margin: float = FACE_BOX_MARGIN) -> np.ndarray:
    """The box [2, 3] (min, max corners) that the face check frames: the bounding box of
    ``landmarks`` [L, 3] grown ``margin`` times about its centre."""
    p = np.asarray(landmarks, np.float64)
    lo, hi = p.min(0), p.max(0)
    center, half = 0.5 * (lo + hi), 0.5 * (hi - lo) * margin
    return np.stack([center - half, center + half])


def face_check(template, vertices: np.ndarray | None = None,
               azimuths: tuple[float, ...] = (0.0, 45.0, -45.0), elevation: float = 0.0,
               resolution: int = 512, min_confidence: float = MIN_CONFIDENCE) -> dict:
    """A weight-free check that a mesh with the template's topology is still a face with its
    landmarks in place: MediaPipe on shaded renders (front and +-45 degrees by default, framing
    the face: :func:`face_box` of the mesh's landmarks) against the template's own landmarks
    projected into the same views.

    Per view: face found, the detector's confidence, and the pixel distances between detected
    and projected landmarks (the landmarks the head does not hide) over the detected
    interocular distance. Returns {"face_found" (every view), "views" [...], "error" (mean of
    the views' median relative errors; None where a view has no face)}.
    """
    if template.landmarks is None:
        raise LandmarkError(f"template {template.name!r} has no landmarks to check against")
    v = np.asarray(template.vertices if vertices is None else vertices, np.float64)
    cams, _ = _head_orbit(face_box(template.landmarks.positions(v, template.faces)),
                          azimuths, elevation)
    images, rast = render_shaded(v, template.faces, cams, resolution)
    ids, pixels, visible = projected_landmarks(template, v, cams, rast)
    views = []
    for b, az in enumerate(azimuths):
        found = detect_image(images[b], min_confidence)
        entry = {"azimuth": float(az), "elevation": float(elevation), "face_found": found is
                 not None, "confidence": round(face_confidence(images[b]), 4)}
        if found is not None:
            sel = visible[b] & (ids < NUM_LANDMARKS)
            io = found.interocular
            e = landmark_error(found.points[ids[sel]], pixels[b, sel], io)
            entry.update({
                "landmarks": int(sel.sum()), "interocular_px": round(io, 2),
                "error_px_median": round(e["median"], 3),
                "error_px_p90": round(e["p90"], 3),
                "error_median": round(e["median_relative"], 4),
                "error_p90": round(e["p90_relative"], 4),
            })
        views.append(entry)
    ok = all(e["face_found"] for e in views)
    return {"face_found": ok, "resolution": resolution, "views": views,
            "error": round(float(np.mean([e["error_median"] for e in views])), 4) if ok else None}


def front_view_face(vertices: np.ndarray, faces: np.ndarray, resolution: int = 512,
                    min_confidence: float = SWEEP_CONFIDENCE,
                    frame: np.ndarray | None = None,
                    azimuths: tuple[float, ...] = (0.0, 20.0, -20.0)) -> dict:
    """Whether a mesh [V, 3] / [F, 3] placed in the template frame (+y up, the face towards
    +z) shows an upright face from the front: MediaPipe on shaded renders from the front and
    ``azimuths`` degrees about +y that frame the points ``frame`` [N, 3] (default: the whole
    mesh; the template's head, so that a bust's shoulders do not shrink the face). Returns
    {"found": a face at ``min_confidence`` or more in some view (MediaPipe's face mesh misses
    now and then a face its detector scores at 0.8), "confidence" (the best view's),
    "upright": every reading with the subject's left eye on the image's right and the forehead
    above the chin, and the detector's scores summed over the views highest for the images as
    rendered of their four quarter turns ("turn_scores"; False where no face is found)}. A
    weight-free check of an alignment for meshes of any topology (``face_check`` needs the
    template's landmarks)."""
    from hew.landmarks.detect import CHIN, FOREHEAD, LEFT_EYE_OUTER, RIGHT_EYE_OUTER

    v = np.asarray(vertices, np.float64)
    box = v[np.unique(np.asarray(faces))] if frame is None else np.asarray(frame, np.float64)
    cams, _ = _head_orbit(box, azimuths, 0.0)
    images, _ = render_shaded(v, faces, cams, resolution)
    readings = [detect_image(im, min_confidence) for im in images]
    found = [r for r in readings if r is not None]
    # MediaPipe reads a face upside down (or rolled) as an upright one with its labels turned,
    # so the labels' order alone passes it; the face detector's score is what tells the turns
    # apart (the built-in head rolled by 90-180 degrees: 0.51-0.77 as rendered, 0.79-0.94 at
    # the quarter turn that rights it)
    per_view = np.array([turn_confidences(im) for im in images])  # [views, 4]
    turn_scores = per_view.sum(0)
    upright = [bool(r.points[LEFT_EYE_OUTER, 0] > r.points[RIGHT_EYE_OUTER, 0]
                    and r.points[FOREHEAD, 1] < r.points[CHIN, 1]) for r in found]
    return {"found": bool(found), "views": len(images), "views_found": len(found),
            "confidence": round(float(per_view[:, 0].max()), 4),
            "turn_scores": [round(float(x), 3) for x in turn_scores],
            "upright": bool(found) and all(upright) and int(np.argmax(turn_scores)) == 0}


def face_check_or_reason(template, vertices: np.ndarray | None = None, **kwargs) -> dict:
    """``face_check``, or {"face_found": None, "unavailable": why} where MediaPipe is not
    installed (metrics stay computable without it)."""
    try:
        return face_check(template, vertices, **kwargs)
    except LandmarksUnavailable as exc:
        return {"face_found": None, "unavailable": str(exc)}


def condition_check(template, size: int = 512) -> dict:
    """The ControlNet condition drawn from the template's landmarks for a front view and a back
    view (elevation 0): which face-oval landmarks, and how many face features (contour and
    pupil landmarks), each shows, and how many pixels it draws."""
    import torch

    from hew import render
    from hew.generate.condition import landmark_condition
    from hew.guidance.condition import CONTOUR_GROUPS

    v = template.vertices
    cams, dist = _head_orbit(v, (0.0, 180.0), 0.0)
    vt = torch.as_tensor(v, dtype=torch.float32)
    ft = torch.as_tensor(template.faces, dtype=torch.int32)
    rast = render.rasterize(cams.clip_positions(vt), ft, size)
    diag = float(np.linalg.norm(v.max(0) - v.min(0)))
    pixel = 2.0 * dist * np.tan(np.radians(15.0)) / size
    images, _, shown = landmark_condition(template, vt, cams, rast, size, 0.01 * diag + 2 * pixel)
    oval = sorted({i for pair in CONTOUR_GROUPS[0][1] for i in pair})
    features = sorted({i for _, pairs, _ in CONTOUR_GROUPS for pair in pairs for i in pair}
                      | {RIGHT_PUPIL, LEFT_PUPIL})
    out = {}
    for b, name in enumerate(("front", "back")):
        s = shown[b].numpy()
        out[name] = {"oval_shown": int(s[oval].sum()), "oval": len(oval),
                     "oval_hidden": [i for i in oval if not s[i]],
                     "features_shown": int(s[features].sum()), "features": len(features),
                     "drawn_pixels": int((images[b].sum(-1) > 0).sum())}
    return out
