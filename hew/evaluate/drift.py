"""Landmark drift: where a deformed mesh's landmarks moved against the template's."""

from __future__ import annotations

from typing import Any

import numpy as np

from hew.mesh.quality import MetricsInputError, _mesh_arrays, _numpy, _same_topology

__all__ = [
    "landmark_positions",
    "landmark_drift",
    "landmark_error",
]


# --------------------------------------------------------------------------------------------
# Landmarks


def _landmark_arrays(
    faces: np.ndarray, landmark_faces: Any, barycentrics: Any
) -> tuple[np.ndarray, np.ndarray]:
    lf = _numpy(landmark_faces)
    bc = _numpy(barycentrics)
    if lf.ndim != 1 or not np.issubdtype(lf.dtype, np.integer):
        raise MetricsInputError(
            f"landmark faces must be an integer [L] array, got {lf.shape} {lf.dtype}"
        )
    if bc.shape != (len(lf), 3):
        raise MetricsInputError(
            f"landmark barycentrics must be [L,3] = [{len(lf)},3], got {bc.shape}"
        )
    if len(lf) and (lf.min() < 0 or lf.max() >= len(faces)):
        raise MetricsInputError(f"landmark face ids must lie in 0..{len(faces) - 1}")
    bc = bc.astype(np.float64)
    if not np.all(np.isfinite(bc)) or np.any(np.abs(bc.sum(1) - 1.0) > 1e-4):
        raise MetricsInputError("landmark barycentrics must be finite and sum to 1 per landmark")
    return lf.astype(np.int64), bc


def landmark_positions(
    vertices: Any, faces: Any, landmark_faces: Any, barycentrics: Any
) -> np.ndarray:
    """Surface points [L,3] = sum_i barycentrics[l,i] * vertices[faces[landmark_faces[l], i]]."""
    v, f = _mesh_arrays(vertices, faces)
    lf, bc = _landmark_arrays(f, landmark_faces, barycentrics)
    return np.einsum("li,lij->lj", bc, v[f[lf]])


def landmark_drift(
    vertices: Any,
    faces: Any,
    template_vertices: Any,
    landmark_faces: Any,
    barycentrics: Any,
) -> dict[str, Any]:
    """How far landmarks fixed on the surface (face id [L] + barycentrics [L,3]) moved from the
    template to the mesh (same topology).

    Returns ``per_landmark`` [L] distances and their ``mean``, ``rms``, ``max``, plus the same
    three divided by the template's bounding-box diagonal (``*_relative``), in mesh units.
    """
    v, f = _mesh_arrays(vertices, faces)
    t = _same_topology(v, template_vertices)
    p = landmark_positions(v, f, landmark_faces, barycentrics)
    q = landmark_positions(t, f, landmark_faces, barycentrics)
    d = np.linalg.norm(p - q, axis=1)
    if len(d) == 0:
        raise MetricsInputError("no landmarks given")
    diag = float(np.linalg.norm(t.max(0) - t.min(0)))
    mean, rms, mx = float(d.mean()), float(np.sqrt((d * d).mean())), float(d.max())
    return {
        "per_landmark": d,
        "mean": mean,
        "rms": rms,
        "max": mx,
        "mean_relative": mean / diag,
        "rms_relative": rms / diag,
        "max_relative": mx / diag,
    }


def landmark_error(points: Any, truth: Any, scale: float) -> dict[str, Any]:
    """Landmark positions ``points`` [N, D] against where they should be, ``truth`` [N, D]
    (D = 3 in mesh units over the head height, or D = 2 in pixels over the interocular
    distance): ``per_landmark`` [N] distances (NaN where a row is), their ``mean``, ``median``,
    ``p90`` and ``max``, and each over ``scale`` as ``*_relative``. The one landmark error of
    fit metrics, the face check, image-fit reprojection and the landmark benches. The arrays
    keep their dtype (a float32 detection is measured in float32, as it was made)."""
    p, t = np.asarray(points), np.asarray(truth)
    if p.ndim != 2 or p.shape != t.shape or p.shape[1] not in (2, 3):
        raise MetricsInputError(f"landmark points and truth must both be [N, 2] or [N, 3], got "
                                f"{p.shape} and {t.shape}")
    if not (np.isfinite(scale) and scale > 0):
        raise MetricsInputError(f"the landmark error's scale (head height or interocular "
                                f"distance) must be positive, got {scale}")
    d = np.linalg.norm(p - t, axis=1)
    out: dict[str, Any] = {"per_landmark": d}
    if len(d):
        stats = {"mean": float(d.mean()), "median": float(np.median(d)),
                 "p90": float(np.percentile(d, 90)), "max": float(d.max())}
        out.update(stats)
        out.update({f"{k}_relative": v / scale for k, v in stats.items()})
    return out
