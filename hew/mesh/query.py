"""Point queries against a triangle mesh."""

from __future__ import annotations

import numpy as np

__all__ = ["closest_points"]


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The exact closest surface point of each point [N, 3] on the triangle mesh (vertices
    [V, 3], faces [F, 3]): distances [N], closest faces [N] (int64) and closest points [N, 3],
    all float64 (libigl's ``point_mesh_squared_distance``)."""
    import igl

    d2, face, closest = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64))
    return (np.sqrt(np.maximum(d2, 0.0)), np.asarray(face, dtype=np.int64),
            np.asarray(closest, dtype=np.float64))
