"""Face landmarks: detected on images (``detect``) and on meshes (``mesh``).
"""

from hew.landmarks.detect import (
    INNER_LIP_CONTOUR,
    MIN_CONFIDENCE,
    NUM_LANDMARKS,
    OPENING_CONTOURS,
    ImageLandmarks,
    LandmarkError,
    LandmarksUnavailable,
    NoFaceFound,
    detect_image,
    face_confidence,
)
from hew.landmarks.mesh import (
    MeshLandmarks,
    condition_check,
    detect_mesh,
    face_check,
    face_check_or_reason,
    front_view_face,
    fuse_observations,
    lift_points,
    mirror_partners,
    render_shaded,
    symmetrize_landmarks,
    template_landmarks,
)

__all__ = [
    "INNER_LIP_CONTOUR",
    "ImageLandmarks",
    "LandmarkError",
    "LandmarksUnavailable",
    "MIN_CONFIDENCE",
    "MeshLandmarks",
    "NUM_LANDMARKS",
    "NoFaceFound",
    "OPENING_CONTOURS",
    "condition_check",
    "detect_image",
    "detect_mesh",
    "face_confidence",
    "face_check",
    "face_check_or_reason",
    "front_view_face",
    "fuse_observations",
    "lift_points",
    "mirror_partners",
    "render_shaded",
    "symmetrize_landmarks",
    "template_landmarks",
]
