"""Face landmarks of a posed-image target (``hew fit --target-images``): MediaPipe's 2D
landmarks detected in each view's image, triangulated across the calibrated views into 3D
(for the placement), the 2D reprojection term of the fit, and its reprojection figures.

- :func:`detect_view_landmarks`: ``hew.landmarks.detect_image`` in each view (faces below its
  ``MIN_CONFIDENCE`` rejected), points scaled to the fit's image grid.
- :func:`triangulate_landmarks`: per landmark, the linear (DLT) triangulation over the views
  that saw it, robust to bad views: every pair of views proposes a point, the one that most
  views reproject within a threshold wins and is refitted on those views; views whose
  observations mostly disagree with the best pair of views (a face "found" on the back of a
  head, a mirrored detection) are dropped as a whole first.
- :class:`ImageLandmarkTerm`: the fit's 2D landmark term, the template's landmarks projected
  by each view's camera against the observations the triangulation kept (hidden landmarks,
  which MediaPipe places on the silhouette, disagree across views and are left out).
- :func:`reprojection_error`: the same distances as figures for ``metrics.json``.

Pixel coordinates are continuous, x right and y down, pixel (row, col) covering [col, col + 1)
x [row, row + 1), as ``hew.render.cameras.Cameras.project`` and ``hew.landmarks`` use them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import torch

from hew.evaluate.drift import landmark_error

__all__ = [
    "DEFAULT_IMAGE_LANDMARK_WEIGHT",
    "ViewLandmarks",
    "detect_view_landmarks",
    "pixel_matrices",
    "triangulate_landmarks",
    "ImageLandmarkTerm",
    "reprojection_error",
]

# Weight of the fit's 2D landmark term (mean squared distance over the target's median
# interocular distance); chosen on bench/image_fit.py (README, "Fitting from images").
DEFAULT_IMAGE_LANDMARK_WEIGHT = 1.0
# An observation agrees with a triangulated landmark when it reprojects within this fraction
# of the target's median interocular distance (MediaPipe's own scatter across views is a few
# per cent; hidden landmarks it puts on the silhouette land tens of per cent away).
INLIER_FRACTION = 0.08
# A view that agrees with the best pair of views on fewer landmarks than this is dropped as a
# whole (a view at 60 degrees still sees about half of them where the others do).
MIN_VIEW_AGREEMENT = 0.3


@dataclass
class ViewLandmarks:
    """MediaPipe's landmarks in K views, on the fit's image grid (``size`` = (H, W)).

    points [K, 478, 2] pixels (NaN in views without a face); found [K] bool; confidence [K];
    interocular [K] pixels (NaN without a face); scale: the median interocular distance over
    the views with a face (the unit of the 2D term); inlier [K, 478] bool, the observations the
    triangulation kept (set by :func:`triangulate_landmarks`, else all found)."""

    points: np.ndarray
    found: np.ndarray
    confidence: np.ndarray
    interocular: np.ndarray
    size: tuple[int, int]
    inlier: np.ndarray | None = None

    @property
    def scale(self) -> float:
        io = self.interocular[self.found]
        return float(np.median(io)) if len(io) else float("nan")

    @property
    def used(self) -> np.ndarray:
        """[K, 478] bool: the observations that take part (inliers, else every found one)."""
        if self.inlier is not None:
            return self.inlier
        return np.repeat(self.found[:, None], self.points.shape[1], axis=1)


def _crops(mask: np.ndarray, shape: tuple[int, int]) -> list[tuple[int, int, int, int]]:
    """Image regions (x0, y0, x1, y1) to look for a face in when the whole image shows none:
    the subject framed (a square around the mask's extent) and its top (squares of the mask's
    width and of 0.6 of it at its top: a bust or a body seen whole leaves the face small). ``mask``
    [h, w] on any grid; regions in the image's pixels ``shape`` (H, W), images upright."""
    ys, xs = np.nonzero(mask > 0.5)
    if len(xs) == 0:
        return []
    sy, sx = shape[0] / mask.shape[0], shape[1] / mask.shape[1]
    x0, x1, y0, y1 = xs.min() * sx, (xs.max() + 1) * sx, ys.min() * sy, (ys.max() + 1) * sy
    out = []
    wide = x1 - x0
    for side, cy in ((1.1 * max(wide, y1 - y0), 0.5 * (y0 + y1)),
                     (1.1 * wide, y0 + 0.5 * wide), (0.6 * wide, y0 + 0.3 * wide)):
        cx = 0.5 * (x0 + x1)
        box = (int(max(0, cx - side / 2)), int(max(0, cy - side / 2)),
               int(min(shape[1], cx + side / 2)), int(min(shape[0], cy + side / 2)))
        if box[2] - box[0] >= 16 and box[3] - box[1] >= 16 and box not in out:
            out.append(box)
    return out


def detect_view_landmarks(images: list[np.ndarray | None], size: tuple[int, int],
                          masks: np.ndarray | None = None) -> ViewLandmarks:
    """Detect the face's 478 landmarks in each image [H, W, 3] (None: a view without an image)
    and scale them from the image's pixels to the fit's grid ``size`` (H', W'). With ``masks``
    [K, h, w] (any grid), a view whose whole image shows no face is tried again on crops of
    the subject (:func:`_crops`)."""
    from hew.landmarks import detect as LM

    k = len(images)
    points = np.full((k, LM.NUM_LANDMARKS, 2), np.nan)
    found = np.zeros(k, dtype=bool)
    conf = np.zeros(k)
    io = np.full(k, np.nan)
    for i, image in enumerate(images):
        if image is None:
            continue
        h, w = image.shape[:2]
        conf[i] = LM.face_confidence(image)
        det, offset = LM.detect_image(image), (0, 0)
        boxes = [] if det is not None or masks is None else _crops(masks[i], (h, w))
        for x0, y0, x1, y1 in boxes:
            det = LM.detect_image(np.ascontiguousarray(image[y0:y1, x0:x1]))
            if det is not None:
                offset = (x0, y0)
                conf[i] = det.confidence
                break
        if det is None:
            continue
        # continuous pixel coordinates scale exactly with the grid (pixel edges at integers)
        points[i] = (det.points + offset) * [size[1] / w, size[0] / h]
        found[i] = True
        io[i] = float(np.linalg.norm(points[i, LM.LEFT_PUPIL] - points[i, LM.RIGHT_PUPIL]))
    return ViewLandmarks(points, found, conf, io, size)


def pixel_matrices(cameras, height: int, width: int) -> np.ndarray:
    """[K, 3, 4] float64 projection matrices from world points to continuous pixel coordinates
    (``Cameras.project``'s convention): ``(u w, v w, w) = P (x, y, z, 1)``."""
    mvp = cameras.view_projection.detach().cpu().double().numpy()
    p = np.empty((len(mvp), 3, 4))
    p[:, 0] = 0.5 * width * (mvp[:, 0] + mvp[:, 3])
    p[:, 1] = 0.5 * height * (mvp[:, 3] - mvp[:, 1])
    p[:, 2] = mvp[:, 3]
    return p


def _project(p: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [K, N, 2] and homogeneous depth [K, N] (> 0 in front) of points [N, 3]."""
    h = np.einsum("kij,nj->kni", p, np.c_[x, np.ones(len(x))])
    w = h[..., 2]
    return h[..., :2] / np.where(np.abs(w) > 1e-300, w, 1e-300)[..., None], w


def _dlt(p: np.ndarray, points: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Linear triangulation of N points over K views: p [K, 3, 4], points [K, N, 2], use
    [K, N] bool (at least 2 per point). Returns [N, 3] (NaN where fewer than 2 views)."""
    # Rows u P3 - P1 and v P3 - P2 per view, each normalised (pixels and world units differ).
    pts = np.nan_to_num(points)
    a1 = pts[..., 0:1] * p[:, None, 2] - p[:, None, 0]  # [K, N, 4]
    a2 = pts[..., 1:2] * p[:, None, 2] - p[:, None, 1]
    rows = np.concatenate([a1, a2], axis=0)  # [2K, N, 4]
    rows = rows / np.maximum(np.linalg.norm(rows, axis=-1, keepdims=True), 1e-300)
    rows = rows * np.concatenate([use, use], axis=0)[..., None]
    a = np.transpose(rows, (1, 0, 2))  # [N, 2K, 4]
    _, _, vt = np.linalg.svd(np.einsum("nki,nkj->nij", a, a))
    x = vt[:, -1]
    out = x[:, :3] / np.where(np.abs(x[:, 3:]) > 1e-300, x[:, 3:], 1e-300)
    out[use.sum(0) < 2] = np.nan
    return out


def triangulate_landmarks(cameras, views: ViewLandmarks, threshold: float | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """3D landmarks [478, 3] (world; NaN where fewer than 2 views agree) and the inlier mask
    [K, 478] (also stored in ``views.inlier``). ``threshold``: pixels within which an
    observation agrees (default ``INLIER_FRACTION`` x ``views.scale``)."""
    h, w = views.size
    p = pixel_matrices(cameras, h, w)
    tau = INLIER_FRACTION * views.scale if threshold is None else threshold
    n = views.points.shape[1]
    found = _consensus_views(p, views.points, views.found, tau)
    if found.sum() < 2:
        x, inlier = np.full((n, 3), np.nan), np.zeros((len(found), n), dtype=bool)
    else:
        x, inlier = _ransac_pairs(p, views.points, found, tau)
    views.inlier = inlier
    return x, inlier


def _consensus_views(p: np.ndarray, points: np.ndarray, found: np.ndarray, tau: float
                     ) -> np.ndarray:
    """[K] bool: the views that agree with the best pair of views, the pair whose
    triangulation of every landmark the most observations reproject onto. Views that agree on
    fewer than ``MIN_VIEW_AGREEMENT`` of the landmarks are dropped as a whole: a face "found"
    on the back or the side of a head agrees on almost none, and several such views can
    agree with each other on a few landmarks, enough to outvote per landmark."""
    idx = np.flatnonzero(found)
    best_score, best = -1, None
    for a, b in itertools.combinations(idx.tolist(), 2):
        use = np.zeros(points.shape[:2], dtype=bool)
        use[[a, b]] = True
        inl, _ = _agreement(p, points, found, _dlt(p, points, use), tau)
        score = int(inl.sum())
        if score > best_score:
            best_score, best = score, inl
    if best is None:
        return found.copy()
    return found & (best.mean(1) >= MIN_VIEW_AGREEMENT)


def _ransac_pairs(p: np.ndarray, points: np.ndarray, found: np.ndarray, tau: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    k, n = points.shape[:2]
    idx = np.flatnonzero(found)
    best_count = np.zeros(n, dtype=np.int64)
    best_err = np.full(n, np.inf)
    best = np.zeros((k, n), dtype=bool)
    for a, b in itertools.combinations(idx.tolist(), 2):
        use = np.zeros((k, n), dtype=bool)
        use[[a, b]] = True
        x = _dlt(p, points, use)
        inl, err = _agreement(p, points, found, x, tau)
        count = inl.sum(0)
        better = (count > best_count) | ((count == best_count) & (err < best_err))
        best_count = np.where(better, count, best_count)
        best_err = np.where(better, err, best_err)
        best[:, better] = inl[:, better]
    # refit each landmark on its inliers, then take the inliers of the refit
    x = _dlt(p, points, best & (best_count >= 2))
    inl, _ = _agreement(p, points, found, x, tau)
    inl &= (inl.sum(0) >= 2)[None]
    x[inl.sum(0) < 2] = np.nan
    return x, inl


def _agreement(p, points, found, x, tau):
    """(inlier [K, N], mean inlier error [N]) of points [N, 3] against the observations."""
    proj, depth = _project(p, np.nan_to_num(x))
    d = np.linalg.norm(proj - points, axis=-1)
    ok = found[:, None] & (depth > 0) & np.isfinite(d) & np.isfinite(x[:, 0])[None]
    inl = ok & (d <= tau)
    err = np.where(inl, d, 0.0).sum(0) / np.maximum(inl.sum(0), 1)
    return inl, err


class ImageLandmarkTerm:
    """The fit's 2D landmark term: mean over the kept observations of the squared pixel
    distance between the template's landmark (projected by the view's camera) and MediaPipe's,
    over the target's median interocular distance squared (so it does not depend on the image
    size or the units). ``cameras`` in the frame of the vertices the term is called with."""

    def __init__(self, template, cameras, views: ViewLandmarks, device=None):
        ids = np.asarray(template.landmarks.ids)
        rows = np.flatnonzero(ids < views.points.shape[1])
        vid, wts = template.landmarks.vertex_weights(template.faces)
        used = views.used[:, ids[rows]]  # [K, L]
        keep = used.any(0)
        rows = rows[keep]
        self.rows = rows
        self.ids = ids[rows]
        self.vertex_ids = torch.as_tensor(vid[rows], device=device)
        self.weights = torch.as_tensor(wts[rows], dtype=torch.float32, device=device)
        self.target = torch.as_tensor(np.nan_to_num(views.points[:, self.ids]),
                                      dtype=torch.float32, device=device)
        self.mask = torch.as_tensor(used[:, keep], dtype=torch.float32, device=device)
        self.cameras = cameras
        self.size = views.size
        self.scale = views.scale

    def __len__(self) -> int:
        return int(self.mask.sum())

    def pixels(self, vertices: torch.Tensor) -> torch.Tensor:
        """[K, L, 2] the template's landmarks on ``vertices`` [V, 3] in each view."""
        pos = (vertices[self.vertex_ids] * self.weights[..., None].to(vertices.dtype)).sum(1)
        return self.cameras.project(pos.float(), *self.size)

    def __call__(self, vertices: torch.Tensor) -> torch.Tensor:
        d2 = (self.pixels(vertices) - self.target).square().sum(-1)
        return (d2 * self.mask).sum() / self.mask.sum().clamp_min(1.0) / (self.scale ** 2)


def reprojection_error(template, vertices: np.ndarray, cameras, views: ViewLandmarks,
                       names: list[str] | None = None) -> dict:
    """The template's landmarks on ``vertices`` (projected by ``cameras``, the vertices'
    frame) against the kept detections: per view and overall, pixels of the fit's grid and
    the fraction of the interocular distance (the view's own, and overall the target's
    median)."""
    term = ImageLandmarkTerm(template, cameras, views)
    with torch.no_grad():
        px = term.pixels(torch.as_tensor(np.asarray(vertices), dtype=torch.float32)).numpy()
    target = term.target.numpy()
    used = term.mask.numpy() > 0
    per_view = []
    for k in range(len(px)):
        entry = {"view": names[k] if names else k, "face_found": bool(views.found[k]),
                 "confidence": round(float(views.confidence[k]), 4)}
        if views.found[k]:
            entry["interocular_px"] = round(float(views.interocular[k]), 3)
            entry["landmarks"] = int(used[k].sum())
            if used[k].any():
                e = landmark_error(px[k, used[k]], target[k, used[k]],
                                   float(views.interocular[k]))
                entry["error_px_median"] = round(e["median"], 3)
                entry["error_median"] = round(e["median_relative"], 4)
        per_view.append(entry)
    out = {"views_with_face": int(views.found.sum()), "views": per_view,
           "resolution": list(views.size), "observations": int(used.sum())}
    if used.any():
        e = landmark_error(px[used], target[used], views.scale)
        out.update({"error_px_median": round(e["median"], 3),
                    "error_px_p90": round(e["p90"], 3),
                    "interocular_px": round(views.scale, 3),
                    "error_median": round(e["median_relative"], 4),
                    "error_p90": round(e["p90_relative"], 4)})
    return out
