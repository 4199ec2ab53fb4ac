"""Face landmarks: detected on images (``detect``) and on meshes (``mesh``).
"""

from hew.landmarks.detect import (
    MIN_CONFIDENCE,
    NUM_LANDMARKS,
    ImageLandmarks,
    LandmarkError,
    LandmarksUnavailable,
    NoFaceFound,
    detect_image,
)
from hew.landmarks.mesh import (
    MeshLandmarks,
    condition_check,
    detect_mesh,
    face_check,
    face_check_or_reason,
    fuse_observations,
    lift_points,
    render_shaded,
    template_landmarks,
)

__all__ = [
    "ImageLandmarks",
    "LandmarkError",
    "LandmarksUnavailable",
    "MIN_CONFIDENCE",
    "MeshLandmarks",
    "NUM_LANDMARKS",
    "NoFaceFound",
    "condition_check",
    "detect_image",
    "detect_mesh",
    "face_check",
    "face_check_or_reason",
    "fuse_observations",
    "lift_points",
    "render_shaded",
    "template_landmarks",
]
