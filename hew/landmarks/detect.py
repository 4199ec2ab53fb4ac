"""Face landmarks detected on images by MediaPipe's face mesh (478 points)."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from hew.errors import HewError

__all__ = [
    "LandmarkError",
    "LandmarksUnavailable",
    "NoFaceFound",
    "ImageLandmarks",
    "NUM_LANDMARKS",
    "MIN_CONFIDENCE",
    "detect_image",
]

NUM_LANDMARKS = 478  # the refined face mesh: 468 surface landmarks and 2 x 5 iris points
MIN_CONFIDENCE = 0.6
# The sweep that looks for the face ranks directions at a lower resolution and threshold; its
# candidates are then verified upright at the detection resolution against MIN_CONFIDENCE.
SWEEP_RESOLUTION = 320
SWEEP_CONFIDENCE = 0.4
MEDIAPIPE_VERSION = "0.10.14"
# Landmarks that fix the face's frame: eye outer corners (subject's right 33, left 263),
# forehead top 10, chin 152; the pupils (iris centres) for the interocular distance.
RIGHT_EYE_OUTER, LEFT_EYE_OUTER, FOREHEAD, CHIN = 33, 263, 10, 152
RIGHT_PUPIL, LEFT_PUPIL = 468, 473
RIGHT_EYE_CONTOUR = (33, 7, 163, 144, 145, 153, 154, 155, 133, 246, 161, 160, 159, 158, 157,
                     173)  # fmt: skip
LEFT_EYE_CONTOUR = (263, 249, 390, 373, 374, 380, 381, 382, 362, 466, 388, 387, 386, 385, 384,
                    398)  # fmt: skip
INNER_LIP_CONTOUR = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 95, 88, 178, 87, 14, 317,
                     402, 318, 324)  # fmt: skip
# Landmarks on the rims of the eye and mouth openings. A detection lifts them onto whatever the
# ray through the 2D point hits (the lid, or the socket or mouth behind the rim), whereas the
# built-in table has them snapped onto the rims (tools/make_makehuman_landmarks.py): on the
# demo character the detected eye contours lie 2.2 % of the head height from the table's (in
# front of and below them), the inner lips 5.4 % (behind them).
OPENING_CONTOURS = frozenset(RIGHT_EYE_CONTOUR + LEFT_EYE_CONTOUR + INNER_LIP_CONTOUR)


class LandmarkError(HewError, ValueError):
    """Landmarks cannot be detected: bad input, or no face found."""


class LandmarksUnavailable(LandmarkError):
    """The ``mediapipe`` package (with its bundled face models) is not installed."""


class NoFaceFound(LandmarkError):
    """No view of a mesh (or the image) shows a face the detector is confident about."""


# --------------------------------------------------------------------------------------------
# The detector


_DETECTORS: dict = {}


def _mediapipe():
    """The mediapipe module, or a LandmarksUnavailable that says how to install it."""
    os.environ.setdefault("GLOG_minloglevel", "2")  # MediaPipe's C++ start-up chatter
    try:
        import mediapipe as mp
    except ImportError as exc:
        raise LandmarksUnavailable(
            "landmark detection needs MediaPipe's face mesh, which is not installed: "
            f"pip install 'mediapipe=={MEDIAPIPE_VERSION}' (or pip install -e '.[landmarks]'; "
            "wheels exist for Python 3.8-3.12); or give the landmarks yourself "
            f"(--target-landmarks) ({exc})") from exc
    if not hasattr(getattr(mp, "solutions", None), "face_mesh"):
        raise LandmarksUnavailable(
            f"mediapipe {getattr(mp, '__version__', '?')} has no bundled face mesh "
            f"(mp.solutions.face_mesh); install mediapipe=={MEDIAPIPE_VERSION}, the version "
            "hew pins because its wheel ships the face models")
    return mp


# What MediaPipe's native graphs write to stderr as they start and run their first frames
# (TensorFlow Lite, absl and its inference calculators): nothing a user of hew can act on.
_MEDIAPIPE_NOISE = ("Created TensorFlow Lite XNNPACK delegate",
                    "All log messages before absl::InitializeLog()",
                    "inference_feedback_manager.cc")


def _detectors(min_confidence: float):
    """(face detector, face mesh) built once per process (MediaPipe graphs are slow to start)."""
    if "mesh" not in _DETECTORS:
        mp = _mediapipe()
        # The face detector only scores: its threshold is applied by the caller, so the
        # confidence of a rejected face can still be reported.
        from hew.device import native_stderr_without

        with native_stderr_without(_MEDIAPIPE_NOISE):
            _DETECTORS["detector"] = mp.solutions.face_detection.FaceDetection(
                model_selection=0, min_detection_confidence=0.05)
            _DETECTORS["mesh"] = mp.solutions.face_mesh.FaceMesh(
                static_image_mode=True, refine_landmarks=True, max_num_faces=1,
                min_detection_confidence=0.05)
            # the graphs open their inference calculators (and log it from their own
            # threads) on the first frame: run one here, where that log is held back
            blank = np.full((64, 64, 3), 128, np.uint8)
            for graph in (_DETECTORS["detector"], _DETECTORS["mesh"]):
                _process(graph, blank)
    return _DETECTORS["detector"], _DETECTORS["mesh"]


def _process(graph, image: np.ndarray):
    import warnings

    from hew.device import native_stderr_without

    with warnings.catch_warnings(), native_stderr_without(_MEDIAPIPE_NOISE):
        # protobuf 4 deprecates an API that mediapipe 0.10.14 calls on every frame
        warnings.filterwarnings("ignore", message="SymbolDatabase.GetPrototype",
                                category=UserWarning)
        return graph.process(image)


@dataclass
class ImageLandmarks:
    """Landmarks of one face in an image.

    points [478, 2] float64 pixels, x right, y down, pixel (row, col) covering [col, col + 1)
    x [row, row + 1) (as ``hew.guidance.condition`` draws them); z [478] MediaPipe's relative
    depth (x's scale, smaller is nearer); confidence: the face detector's score in [0, 1].
    """

    points: np.ndarray
    z: np.ndarray
    confidence: float

    @property
    def interocular(self) -> float:
        """Distance between the pupils, pixels."""
        return float(np.linalg.norm(self.points[LEFT_PUPIL] - self.points[RIGHT_PUPIL]))


def _as_uint8_rgb(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (3, 4) or min(img.shape[:2]) < 16:
        raise LandmarkError(f"an image must be [H, W, 3] (RGB, H and W >= 16), got "
                            f"{img.shape}")
    img = img[..., :3]
    if img.dtype != np.uint8:
        if not np.all(np.isfinite(img)):
            raise LandmarkError("the image has non-finite pixels")
        img = (np.clip(img, 0.0, 1.0) * 255.0).round().astype(np.uint8)
    return np.ascontiguousarray(img)


def face_confidence(image: np.ndarray) -> float:
    """The face detector's best score in an RGB image (0 where it sees no face)."""
    detector, _ = _detectors(MIN_CONFIDENCE)
    res = _process(detector, _as_uint8_rgb(image))
    if not res.detections:
        return 0.0
    return float(max(d.score[0] for d in res.detections))


def turn_confidences(image: np.ndarray) -> np.ndarray:
    """The face detector's best score [4] in ``np.rot90(image, k)`` for k = 0..3 (the image
    converted to 8-bit RGB once, not per turn)."""
    img = _as_uint8_rgb(image)
    return np.array([face_confidence(np.rot90(img, k)) for k in range(4)])


def detect_image(image: np.ndarray, min_confidence: float = MIN_CONFIDENCE
                 ) -> ImageLandmarks | None:
    """The 478 face-mesh landmarks of the face in ``image`` [H, W, 3] (uint8, or float in
    [0, 1]; RGB), or None where the detector's confidence stays below ``min_confidence``."""
    img = _as_uint8_rgb(image)
    conf = face_confidence(img)
    if conf < min_confidence:
        return None
    _, mesh = _detectors(min_confidence)
    res = _process(mesh, img)
    if not res.multi_face_landmarks:
        return None
    lm = res.multi_face_landmarks[0].landmark
    h, w = img.shape[:2]
    xyz = np.array([(p.x, p.y, p.z) for p in lm], dtype=np.float64)
    if len(xyz) != NUM_LANDMARKS:
        raise LandmarkError(f"the face mesh returned {len(xyz)} landmarks, expected "
                            f"{NUM_LANDMARKS} (refine_landmarks)")
    # MediaPipe's normalised coordinates are fractions of the image's width and height.
    return ImageLandmarks(xyz[:, :2] * [w, h], xyz[:, 2] * w, conf)


def _rotate_back(points: np.ndarray, k: int, size: int) -> np.ndarray:
    """Pixel coordinates found in ``np.rot90(image, k)`` of a square image, in the image."""
    p = np.array(points, dtype=np.float64)
    for _ in range(k % 4):
        # np.rot90 (counter-clockwise): rotated (x', y') = (y, size - x)
        p = np.stack([size - p[:, 1], p[:, 0]], axis=1)
    return p
