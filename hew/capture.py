"""``hew animate --video``: performance capture from a video (or a folder of frames) of a face,
with nothing but the avatar: MediaPipe face-mesh landmarks per frame, the head pose from the
rigid landmarks, the 52 ARKit weights by bounded least squares against the avatar's own
blendshapes at its landmarks, smoothed in time; the result is a ``hew.animate.Curves`` that
``hew.animate.animate`` turns into the GLB animation, the renders and ``weights.csv``.

Per frame (:func:`solve_frame`):

1. Landmarks: MediaPipe's face mesh in its video (tracking) mode, one graph a video: the face
   detector runs on the first frame and where tracking is lost, the landmark model follows the
   face from the previous frame (faster and steadier than detecting every frame); the attention
   model's refined eyelids and lips (``VideoTracker``: without them a blink barely showed, and
   on both eyes alike). A landmark's
   pixel x, y and MediaPipe's relative depth z (x's scale) make a point in the camera's frame
   (x right, y up, z towards the camera; right-handed as the avatar's frame is).
2. Pose: the similarity (scale s, rotation R, translation t; Umeyama's Procrustes) that maps
   the avatar's face onto the frame's landmarks, weighted: 1 on the rigid landmarks (forehead,
   nose bridge and eye corners, those of ``RIGID_CANDIDATES`` that none of the avatar's
   blendshapes moves by more than ``RIGID_MOTION`` of the interocular distance), ``POSE_OTHERS``
   on the others, the face shaped by the last round's weights; then refined by Gauss-Newton on
   the residual with the depth weighted by ``DEPTH_WEIGHT`` (0: the image plane only;
   MediaPipe's z is an estimate from one image, x and y are seen). A face beside the camera's
   axis is seen from the side: ``off_axis`` turns the fitted rotation by the ray's angle
   (``focal_pixels`` of the camera's field of view). R is the head's rotation, read as yaw,
   pitch, roll with R = R_y(yaw) R_x(pitch) R_z(roll), the convention of the curves files.
3. Weights: the frame's landmarks minus the posed neutral face, in the image plane, against the
   avatar's blendshape deltas at its landmarks (at the surface points nearest the detector's
   landmarks, ``_surface_basis``; uncalibrated, the landmark table's vertex combinations),
   posed and projected the same way: ``min |P R B w - d|^2 + lambda |w|^2`` over 0 <= w <= 1
   (``scipy.optimize.lsq_linear``), in interocular units. Steps 2 and 3 run twice, the second
   pose fitted to the face the first weights shape (the expression removed from every
   landmark, so a jaw or a smile does not turn the head) and against the neutral as the
   detector sees it at the first round's yaw (``FaceRig.turn_drift``).

The neutral face is the detector's view of the avatar itself (``_calibrate``): the avatar
rendered facing the camera (``front_renders``: textured with its albedo, its eyes and teeth in
place, as the closed loop's clip is) at rest and turned 15 degrees either way in yaw and 10 in
pitch (``CALIBRATION_TURNS``), detected, each landmark triangulated in the head's frame over
those known turns. This removes what the detector adds of its own (MediaPipe's z of a chin is
not the mesh's; on the built-in head's frontal render its landmarks are pitched 3-5 degrees
from the table's). MediaPipe's landmarks follow a pitch by about 2/3 of it, which no 3D face
explains: the gain of yaw and pitch, measured on the same renders through ``solve_frame`` as
the frames are read (``FaceRig.angle_gain``), scales the angles. What the turned views'
landmarks move beyond the rigid turn, linear and quadratic in yaw, is the neutral's drift
with the turn (``_turn_drift``): uncorrected, a turn to the face's left read as its left
smile. For another person's face, ``neutral_frame`` takes the neutral from a frame where the
person's face is at rest instead (their face is not the avatar's; no turns, no gain, no
drift, the table's basis).

In time: frames without a face take the weights and pose of their neighbours (linearly), then
a Savitzky-Golay filter (quadratic; ``smooth_seconds`` wide, at least ``HEAD_SMOOTH_SECONDS``
for the angles: ``smooth_solved``) smooths weights and angles. It is chosen over a One-Euro
filter because the whole take is known: the centred window adds no lag,
and a local quadratic keeps the height of a short peak (a blink of 4-5 frames), which a causal
low-pass flattens and delays.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hew.animate import AnimateError, Curves
from hew.templates.makehuman import ARKIT_BLENDSHAPES

__all__ = [
    "FaceRig",
    "VideoTracker",
    "avatar_landmark_weights",
    "face_rig",
    "read_video",
    "similarity",
    "solve_frame",
    "smooth_curves",
    "smooth_solved",
    "capture",
    "synthetic_clip",
]

NUM_MESH = 468  # the face mesh without the irises (the attention model's 10 iris points, unused)
# forehead (10, 151, 9, 8, 109, 338, 67, 297), nose bridge (168, 6, 197, 195), eye corners
# (33, 133, 362, 263). Not the face's outline (127, 234, ...): MediaPipe keeps those on the
# silhouette, so they slide over the surface as the head turns. Nor the nose tip (5, 4, 1):
# without it the closed loop's largest pitch error fell from 5.2 to 3.9 degrees at 512^2 (and
# by 0.4-0.8 degrees on two 256^2 clips), yaw's rose from 2.3 to 2.7.
RIGID_CANDIDATES = (10, 151, 9, 8, 109, 338, 67, 297, 168, 6, 197, 195, 33, 133, 362,
                    263)  # fmt: skip
RIGID_MOTION = 0.08  # most a rigid landmark may move under any one blendshape, x interocular
RIGHT_EYE_OUTER, LEFT_EYE_OUTER = 33, 263
DEPTH_WEIGHT = 0.0  # the closed loop: 0 gave the smallest angle errors of 0, 0.3, 0.5, 1
# The pose's weight of each non-rigid landmark (a rigid one's 1), with the frame's expression
# (the weights' motion of every landmark) removed: on the rigid landmarks alone a jaw, a
# blink or a smile leaked into the pose (the eye corners and nose bridge move with them in the
# detector's landmarks) and the shapes took up the pose's error. On the 512^2 closed loop
# (bench/animate_video.py's ablations) 0.03 read jawOpen 0.93 (0.87 on the rigid landmarks
# alone), mouthSmileRight 0.84 (0.78), the largest yaw and pitch errors 2.7 and 2.8 degrees
# (3.6, 3.7); on the test's 256^2 clips jawOpen 0.84-0.90 (0.62-0.73). Larger weights raised
# eyeBlinkLeft (0.52 to 0.70 at 0.2 and 1) but lowered browInnerUp (0.81 to 0.66 and 0.60).
POSE_OTHERS = 0.03
# seconds: the head angles' smoothing window, wider than the weights' (capture's
# smooth_seconds): a head turns slower than a blink, and the angles' frame-to-frame noise (the
# pitch gain of about 1.6 scales it) was the largest error left (the 512^2 closed loop's
# largest yaw and pitch errors 3.1 and 3.0 degrees smoothed as the weights, 2.7 and 2.8)
HEAD_SMOOTH_SECONDS = 0.5
# lambda, per landmark, in interocular units squared per unit weight. Strong: on exact
# landmarks it shrinks the weights (by 0.3-0.7 at 1e-3, under 0.04 at 1e-9). On the table's
# basis and MediaPipe's plain landmarks smaller ones (1e-4 to 1e-6) let nearly alike shapes take
# up the detector's own motion. With the surface basis, the refined landmarks and the turn's
# drift, the 512^2 closed loop's smiles read 0.85 / 0.81 at 1e-3, 0.87 / 0.91 at 3e-4, but
# jawOpen fell (0.88 to 0.84; on 256^2 clips 0.67 to 0.55).
REGULARIZER = 1e-3
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm")
# Head turns (yaw, pitch, roll radians) of the avatar's calibration renders: the detector's
# landmarks at rest and turned 15 degrees either way in yaw and 10 in pitch, from which the
# neutral face is triangulated in 3D (``_calibrate``).
CALIBRATION_TURNS = ((0.0, 0.0, 0.0), (0.26, 0.0, 0.0), (-0.26, 0.0, 0.0), (0.0, 0.17, 0.0),
                     (0.0, -0.17, 0.0))
DETECTION_FOV = 30.0  # degrees: hew.landmarks' detection camera (_head_orbit), front_renders'
DEFAULT_FOV = 40.0  # degrees, vertical: a webcam's or a phone's front camera, roughly
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


# ----------------------------------------------------------------------------------------------
# The avatar's landmark rig


@dataclasses.dataclass
class FaceRig:
    """The avatar at its landmarks: ``ids [L]`` MediaPipe ids (< 468), ``neutral [L, 3]`` the
    neutral face in the head's frame (avatar units), ``basis [L, 3, S]`` the blendshape deltas
    there, ``names [S]`` the ARKit names of the basis (ARKIT_BLENDSHAPES order, those the
    avatar has), ``rigid [K]`` rows of ``ids`` for the pose, ``interocular`` (avatar units)."""

    ids: np.ndarray
    neutral: np.ndarray
    basis: np.ndarray
    names: list[str]
    rigid: np.ndarray
    interocular: float
    table: np.ndarray  # [L, 3] the landmark table's points on the avatar at rest

    @property
    def gram(self) -> tuple[np.ndarray, np.ndarray]:
        """(sum_l B_l^T B_l [S, S], sum_l B_l[j]^T B_l[k] [3, 3, S, S]) in interocular units."""
        if getattr(self, "_gram", None) is None or self._gram[2] is not self.basis:
            b = self.basis / self.interocular
            cross = np.einsum("ljs,lkt->jkst", b, b)
            self._gram = (np.einsum("jjst->st", cross), cross, self.basis)
        return self._gram[0], self._gram[1]
    warnings: list[str] = dataclasses.field(default_factory=list)
    # yaw, pitch, roll: the detector's gain under known turns (``_calibrate``), 1 uncalibrated
    angle_gain: np.ndarray = dataclasses.field(default_factory=lambda: np.ones(3))
    # [L, 3, 2] how the detector's landmarks of the face at rest move, in the head's frame, per
    # radian of yaw and per radian squared beyond the turn of the head (``_turn_drift``), or None
    turn_drift: np.ndarray | None = None
    # the pose's weight of each landmark outside ``rigid`` (a rigid one's is 1; 0: the rigid
    # landmarks alone), fitted to the face as the frame's weights shape it (``solve_frame``)
    pose_others: float = 0.0

    def pose_weights(self) -> np.ndarray:
        """[L] each landmark's weight in the pose fit."""
        w = np.full(len(self.ids), self.pose_others)
        w[self.rigid] = 1.0
        return w

    def drift(self, angles: np.ndarray) -> np.ndarray:
        """[L, 3] ``turn_drift`` at head ``angles [3]`` (zeros where there is none)."""
        if self.turn_drift is None:
            return np.zeros_like(self.neutral)
        return self.turn_drift @ np.array([angles[0], angles[0] ** 2])

    def row(self, mediapipe_id: int) -> int:
        return int(np.flatnonzero(self.ids == mediapipe_id)[0])


def avatar_landmark_weights(avatar: str | Path, vertices: int
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The landmark table beside an avatar: a run folder's ``landmarks.json`` or a GLB's
    ``<stem>.landmarks.json`` (as hew writes them). Returns (ids [L], vertex_ids [L, K], vertex
    weights [L, K]) with landmark l at ``sum_k w[l, k] V[vertex_ids[l, k]]``."""
    import json

    path = Path(avatar).expanduser()
    table = path / "landmarks.json" if path.is_dir() else path.with_name(
        path.stem + ".landmarks.json")
    if not table.exists():
        raise AnimateError(
            f"no landmark table for {path} (looked for {table}): --video fits the avatar's own "
            "blendshapes at its landmarks; give a hew run folder (it has landmarks.json) or keep "
            "the <stem>.landmarks.json that hew template --out writes beside the GLB")
    try:
        data = json.loads(table.read_text(encoding="utf-8"))
        ids = np.asarray(data["ids"], np.int64)
        idx = np.asarray(data["vertex_ids"], np.int64)
        w = np.asarray(data["vertex_weights"], np.float64)
    except (ValueError, KeyError, TypeError) as exc:
        raise AnimateError(f"{table}: not a landmark table as hew writes it (ids, vertex_ids, "
                           f"vertex_weights): {exc}") from exc
    if idx.shape != w.shape or idx.ndim != 2 or len(idx) != len(ids):
        raise AnimateError(f"{table}: vertex_ids {list(idx.shape)} and vertex_weights "
                           f"{list(w.shape)} must both be [L, K] for the {len(ids)} ids")
    if idx.size and (idx.max() >= vertices or idx.min() < 0):
        raise AnimateError(f"{table}: vertex_ids reach {idx.max()}, past the {vertices} "
                           "vertices of the avatar; it belongs to another mesh: export both again")
    return ids, idx, w


def face_rig(avatar, ids: np.ndarray, vertex_ids: np.ndarray, weights: np.ndarray,
             calibrate: bool = True, resolution: int = 512,
             turns: tuple = CALIBRATION_TURNS) -> FaceRig:
    """The :class:`FaceRig` of ``avatar`` (a HeadTemplate with blendshapes) from its landmark
    table (``avatar_landmark_weights``). With ``calibrate`` the neutral face is the detector's
    view of the avatar's own renders at head ``turns`` (yaw, pitch, roll radians; the first at
    rest; module notes); without it, the table's points."""
    keep = np.flatnonzero(ids < NUM_MESH)
    ids, vertex_ids, weights = ids[keep], vertex_ids[keep], weights[keep]
    for need in (RIGHT_EYE_OUTER, LEFT_EYE_OUTER):
        if need not in ids:
            raise AnimateError(f"the avatar's landmark table lacks landmark {need} (an eye "
                               "corner), which the pose needs")

    def at(v: np.ndarray) -> np.ndarray:
        return (v[vertex_ids] * weights[..., None]).sum(1)

    names = [n for n in ARKIT_BLENDSHAPES if n in avatar.blendshapes]
    table = at(avatar.vertices)
    basis = np.stack([at(avatar.blendshapes[n]) for n in names], -1)  # [L, 3, S]
    rows = {int(i): r for r, i in enumerate(ids)}
    interocular = float(np.linalg.norm(table[rows[LEFT_EYE_OUTER]] - table[rows[RIGHT_EYE_OUTER]]))
    motion = np.linalg.norm(basis, axis=1).max(1) / interocular  # [L]
    rigid = np.array([rows[i] for i in RIGID_CANDIDATES
                      if i in rows and motion[rows[i]] <= RIGID_MOTION])
    if len(rigid) < 6:
        raise AnimateError(f"only {len(rigid)} of the avatar's forehead, nose and eye-corner "
                           "landmarks stay still under its blendshapes; the head pose needs 6")
    rig = FaceRig(ids, table.copy(), basis, names, rigid, interocular, table,
                  pose_others=POSE_OTHERS)
    if calibrate:
        _calibrate(rig, avatar, resolution, turns=turns)
    return rig


def _surface_basis(rig: FaceRig, avatar) -> np.ndarray:
    """[L, 3, S] the blendshape deltas at the avatar's surface point nearest each landmark of
    the calibrated neutral (brought onto the table by the similarity of the rigid landmarks),
    in the neutral's frame. The table's vertex combinations are not where the detector sees
    the landmarks: the built-in head's upper-lid landmarks (386, 159) sit 0.18 interocular
    outwards of the detector's, on vertices its blinks barely move (0.006 interocular; the
    lid moves 0.15 there), so a blink showed in no weight. On the 512^2 closed loop this basis
    raised eyeBlinkLeft's correlation from 0.03 to 0.41, eyeBlinkRight's from 0.59 to 0.83,
    the smiles' from 0.33 / 0.76 to 0.45 / 0.84 (bench/animate_video.py's ablations)."""
    import igl

    from hew.mesh.query import closest_points

    s, rot, t = similarity(rig.neutral[rig.rigid], rig.table[rig.rigid])
    _, face, closest = closest_points(s * rig.neutral @ rot.T + t, avatar.vertices,
                                       avatar.faces)
    corners = np.asarray(avatar.vertices, np.float64)[np.asarray(avatar.faces)[face]]
    bary = igl.barycentric_coordinates(np.ascontiguousarray(closest),
                                       *(np.ascontiguousarray(corners[:, k]) for k in range(3)))
    deltas = np.stack([avatar.blendshapes[n] for n in rig.names], -1)  # [V, 3, S]
    basis = np.einsum("lk,lkjs->ljs", bary, deltas[np.asarray(avatar.faces)[face]])
    return np.einsum("ji,ljs->lis", rot, basis) / s  # back into the neutral's frame


def _calibrate(rig: FaceRig, avatar, resolution: int, turns: tuple = CALIBRATION_TURNS
               ) -> bool:
    """Replace ``rig.neutral`` by the face as the detector places it: the avatar rendered at
    rest and at the known head ``turns`` (``front_renders``), detected, and each landmark
    triangulated in the head's frame from its image points over the views (``_triangulate``).
    MediaPipe's landmarks do not sit on the mesh's surface points: on the frontal render alone
    (the neutral's x, y and MediaPipe's own z) the closed loop's pitch came out 0.8 times the
    truth's (the rigid points' depths too shallow), and a head turn left a residual that the
    weights took up. A warning and the table's points where no face is found (False)."""
    frames = list(front_renders(avatar, np.zeros((len(turns), len(ARKIT_BLENDSHAPES))),
                                np.asarray(turns, np.float64), resolution))
    views = []
    for frame in frames:
        # in video mode, as the frames will be read: its landmarks differ from the static
        # mode's by a few degrees of pitch; a few passes let the tracking settle on the face
        tracker = VideoTracker(settle=4)
        try:
            views.append(tracker(frame))
        finally:
            tracker.close()
    return _calibrate_views(rig, views, turns, resolution, avatar)


def _calibrate_views(rig: FaceRig, views: list[np.ndarray | None], turns: tuple,
                     resolution: int, avatar=None) -> bool:
    """``_calibrate`` past the detection: ``views`` (``VideoTracker``'s [468, 3] or None) of
    the avatar's ``resolution``-high renders at head ``turns``, the first at rest; the basis
    taken at the calibrated landmarks (``_surface_basis``) where ``avatar`` is given."""
    from hew.animate import _rotation_matrices

    if views[0] is None:
        rig.warnings.append("no face found on the avatar's own frontal render: the neutral "
                            "face is its landmark table's (weights may carry an offset)")
        return False
    focal = focal_pixels(DETECTION_FOV, resolution)
    # The render faces the camera: the neutral is its detection unturned (not turned onto the
    # table's points as _neutral_from does for a person's frame, whose head may be turned: the
    # detector's landmarks are pitched 3-5 degrees from the table's, and every frame's angles
    # carried that turn), and turned back by the camera's ray (the face is below the axis:
    # off_axis turns even a face at rest by a degree of pitch)
    obs = views[0][rig.ids]
    s, _, t = similarity(rig.table[rig.rigid], obs[rig.rigid])
    rig.neutral = (obs - t) / s @ off_axis(obs[rig.rigid], focal).T
    seen = [k for k, v in enumerate(views) if v is not None]
    if len(seen) >= 3:
        rots = _rotation_matrices(np.asarray(turns, np.float64)[seen])
        rig.neutral = _triangulate(rig, [views[k] for k in seen], rots, focal)
        # turned so that the rest view reads no turn: the triangulation, a compromise over the
        # views, left the built-in head's rest render reading up to 1 degree of yaw (512^2) or
        # 2 of pitch (256^2)
        rest = obs[rig.rigid]
        rig.neutral = rig.neutral @ (off_axis(rest, focal) @ head_pose(
            rig.neutral[rig.rigid], rest)[1]).T
        true = np.asarray(turns, np.float64)[seen]
        rig.turn_drift = _turn_drift(rig, [views[k] for k in seen], true, rots, focal)
    if avatar is not None:
        rig.basis = _surface_basis(rig, avatar)
    if len(seen) >= 3:
        _angle_gain(rig, [views[k] for k in seen], true, focal)
    return True


def _angle_gain(rig: FaceRig, views: list[np.ndarray], turns: np.ndarray,
                focal: float | None) -> None:
    """Set ``rig.angle_gain`` from ``views`` of the head at known ``turns [K, 3]``.

    MediaPipe's landmarks follow a pitch by about 2/3 of it, and no 3D face explains that (the
    triangulated face's pose of the 10-degree views reads 5-6): the gain of each of yaw and
    pitch, measured on these views, scales the frames' angles (one gain both ways: a gain for
    each way, though MediaPipe follows a pitch down less than one up, raised the 512^2 closed
    loop's largest pitch error from 5.2 to 8.2 degrees). Measured through ``solve_frame``
    with the rig as it will read the frames (its basis, drift and pose weights): the gain of
    the rigid landmarks' bare pose (0.90 in yaw, 1.87 in pitch on the built-in head at 512^2;
    through the solve 0.99 and 1.60) read the 512^2 closed loop's yaw 13% short."""
    rig.angle_gain = np.ones(3)
    got = np.array([solve_frame(rig, v, focal=focal)[1] for v in views])
    for axis in (0, 1):
        dot = float(got[:, axis] @ got[:, axis])
        if dot > 1e-6:
            rig.angle_gain[axis] = float(np.clip(got[:, axis] @ turns[:, axis] / dot, 0.5, 2))


def _turn_drift(rig: FaceRig, views: list[np.ndarray], turns: np.ndarray, rotations: np.ndarray,
                focal: float | None, ridge: float = 1e-3) -> np.ndarray | None:
    """[L, 3, 2] ``FaceRig.turn_drift``: the image residual of the face at rest in ``views``
    (of the known ``turns [K, 3]``, ``rotations [K, 3, 3]``) that no rigid turn of the neutral
    explains, as offsets in the head's image plane (x, y; depth 0) linear in yaw and yaw^2,
    by least squares over the views (a small ``ridge`` keeps a lone yaw view's fit tame). On
    the built-in head MediaPipe's landmarks of a face turned 20 degrees to its left read as
    mouthSmileLeft 0.14 and cheekSquintLeft 0.11 (to its right: the right shapes), so the
    turn coupled into one side's shapes: the 512^2 closed loop's mouthSmileLeft correlation
    was 0.45 with mouthSmileRight 0.84 (with it 0.85 and 0.81), browInnerUp 0.69 (0.87). None
    without a yaw view."""
    if not np.any(turns[:, 0]):
        return None
    rows, rhs = [], []
    for view, turn, rot in zip(views, turns, rotations, strict=True):
        obs = view[rig.ids]
        seen = off_axis(obs[rig.rigid], focal).T @ rot  # as _triangulate models a view
        p = (rig.neutral @ seen.T)[:, :2]
        s, t = _scale_shift(p[rig.rigid], obs[rig.rigid, :2])
        rhs.append(((obs[:, :2] - s * p - t) / s).T)  # [2, L] head units
        # x, y of the image = seen[:2, :2] (x, y of the head-frame offset), per feature
        rows.append(np.einsum("f,ij->ifj", [turn[0], turn[0] ** 2], seen[:2, :2]).reshape(2, 4))
    a, b = np.concatenate(rows), np.concatenate(rhs)
    x = np.linalg.solve(a.T @ a + ridge * np.eye(4), a.T @ b)  # [4, L]: (feature, x/y) rows
    drift = np.zeros((len(rig.ids), 3, 2))
    drift[:, :2, :] = x.T.reshape(-1, 2, 2).transpose(0, 2, 1)
    return drift


def _scale_shift(model: np.ndarray, image: np.ndarray) -> tuple[float, np.ndarray]:
    """(s, t [2]) minimising |s model_i + t - image_i|^2 over points [K, 2]."""
    q, o = model - model.mean(0), image - image.mean(0)
    s = float((q * o).sum() / (q * q).sum())
    return s, image.mean(0) - s * model.mean(0)


def _triangulate(rig: FaceRig, views: list[np.ndarray], rotations: np.ndarray,
                 focal: float | None, iterations: int = 3) -> np.ndarray:
    """[L, 3] the landmarks in the head's frame that best explain their image points in
    ``views`` (``VideoTracker``'s [468, 3]) of the head turned by the known ``rotations [K, 3,
    3]``, as ``solve_frame`` poses a face (scaled orthographic, turned by the camera's ray,
    ``off_axis``): alternately each view's scale and shift from the rigid rows, then each
    landmark's point by linear least squares over the views' x and y. Starts from
    ``rig.neutral``."""
    obs = np.stack([v[rig.ids][:, :2] for v in views])  # [K, L, 2]
    seen = np.stack([off_axis(v[rig.ids][rig.rigid], focal).T for v in views]) @ rotations
    x = rig.neutral.copy()
    for _ in range(iterations):
        rows = []
        for k in range(len(views)):
            p = (x @ seen[k].T)[:, :2]  # [L, 2] the model turned, before scale and shift
            rows.append(_scale_shift(p[rig.rigid], obs[k][rig.rigid]))
        a = np.concatenate([s * seen[k][:2] for k, (s, _) in enumerate(rows)])  # [2K, 3]
        b = np.concatenate([(obs[k] - t).T for k, (_, t) in enumerate(rows)])  # [2K, L]
        x = np.linalg.lstsq(a, b, rcond=None)[0].T
    return x


def _neutral_from(rig: FaceRig, points: np.ndarray) -> np.ndarray:
    """A neutral face [L, 3]: one frame's landmarks at rest brought into the head's frame by
    the similarity of the table's rigid landmarks onto them (depth included: it is the
    detector's depth of this face, as later frames' will be)."""
    obs = points[rig.ids]
    s, rot, t = similarity(rig.table[rig.rigid], obs[rig.rigid])
    return (obs - t) @ rot / s


# ----------------------------------------------------------------------------------------------
# Frames in, landmarks out


class VideoTracker:
    """MediaPipe's face mesh on a sequence of RGB frames: ``tracker(frame)`` gives the 468
    landmarks [468, 3] in the camera's frame (pixels from the image's centre; x right, y up, z
    towards the camera) or None. ``static=False`` is MediaPipe's video mode (tracking from
    frame to frame); use one tracker per video. ``refine`` runs MediaPipe's attention model,
    which refines the eyelid and lip contours (and adds the irises, unused): without it the
    eyelid landmarks of the closed loop barely followed a blink, and followed one eye's blink on
    both eyes alike (the eye openings' correlation with eyeBlinkLeft 0.77 on the left eye,
    0.73 on the right; with it 0.74 and 0.01, the lids closing fully), for a sixth of the
    detection's speed. ``settle``: passes over a frame where the face is found afresh (the
    first, or the first after the face was lost), so the landmark model tracks the face from
    its own landmarks rather than the detector's box (the calibration's still renders take 4;
    on the closed loop's first frame 3 passes read pitch 1.3 degrees off against one pass's
    4.3, but on still 256^2 renders pitched 4-9 degrees they were no closer)."""

    def __init__(self, static: bool = False, min_confidence: float = 0.5,
                 refine: bool = True, settle: int = 1) -> None:
        from hew.device import native_stderr_without
        from hew.landmarks.detect import _MEDIAPIPE_NOISE, _mediapipe

        mp = _mediapipe()
        with native_stderr_without(_MEDIAPIPE_NOISE):
            self.mesh = mp.solutions.face_mesh.FaceMesh(
                static_image_mode=static, refine_landmarks=refine, max_num_faces=1,
                min_detection_confidence=min_confidence, min_tracking_confidence=min_confidence)
        self.settle = 1 if static else max(int(settle), 1)
        self.tracking = False  # the last frame's face was found: the model tracks from it

    def __call__(self, frame: np.ndarray) -> np.ndarray | None:
        from hew.landmarks.detect import _as_uint8_rgb, _process

        img = _as_uint8_rgb(frame)
        for _ in range(1 if self.tracking else self.settle):
            res = _process(self.mesh, img)
            if not res.multi_face_landmarks:
                break
        self.tracking = bool(res.multi_face_landmarks)
        if not res.multi_face_landmarks:
            return None
        h, w = img.shape[:2]
        xyz = np.array([(p.x, p.y, p.z) for p in res.multi_face_landmarks[0].landmark[:NUM_MESH]])
        # from the image's centre, where the camera's axis is (the off-axis correction's origin)
        return np.stack([xyz[:, 0] * w - 0.5 * w, 0.5 * h - xyz[:, 1] * h, -xyz[:, 2] * w], 1)

    def close(self) -> None:
        self.mesh.close()


def read_video(path: str | Path, fps: float | None = None
               ) -> tuple[Iterator[np.ndarray], float, int | None, str]:
    """(frames: an iterator of [H, W, 3] uint8 RGB, fps, frame count or None where unknown,
    what was read) of a video file (through imageio-ffmpeg's ffmpeg; its frame rate unless
    ``fps``) or a folder of images (sorted by name; ``fps`` required)."""
    import imageio_ffmpeg

    path = Path(path).expanduser()
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise AnimateError(f"--fps must be a positive number, got {fps}")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise AnimateError(f"{path} holds no images ({', '.join(IMAGE_SUFFIXES)}): give a "
                               "folder of frames or a video file")
        if fps is None:
            raise AnimateError(f"{path} is a folder of images, which has no frame rate: pass "
                               "--fps")

        def images() -> Iterator[np.ndarray]:
            from hew.mesh.io import read_image

            for f in files:
                try:
                    yield read_image(f)[..., :3]
                except FileNotFoundError as exc:
                    raise AnimateError(f"{f}: cannot read the image ({exc})") from exc

        return images(), float(fps), len(files), f"{path} ({len(files)} images)"
    if not path.exists():
        raise AnimateError(f"no video at {path}: give a video file ({', '.join(VIDEO_SUFFIXES)}) "
                           "or a folder of images")
    try:
        reader = imageio_ffmpeg.read_frames(str(path), pix_fmt="rgb24")
        meta = reader.__next__()
    except (OSError, RuntimeError, StopIteration) as exc:
        raise AnimateError(f"{path}: ffmpeg cannot read it as a video ({exc}); give an MP4 or "
                           "a folder of images") from exc
    rate = fps if fps is not None else meta.get("fps")
    if not rate or not math.isfinite(rate) or rate <= 0:
        raise AnimateError(f"{path}: the video states no frame rate: pass --fps")
    w, h = meta["size"]
    count = meta.get("duration", 0) and int(round(meta["duration"] * meta.get("fps", rate)))

    def frames() -> Iterator[np.ndarray]:
        for data in reader:
            yield np.frombuffer(data, np.uint8).reshape(h, w, 3)

    return frames(), float(rate), count or None, str(path)


# ----------------------------------------------------------------------------------------------
# Solving


def similarity(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None
               ) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R [3, 3], t [3]) minimising sum_i c_i |s R a_i + t - b_i|^2 over points ``a, b [N,
    3]`` with ``weights`` c [N] >= 0 (default 1; Umeyama 1991; R a proper rotation)."""
    c = np.ones(len(a)) if weights is None else np.asarray(weights, np.float64)
    c = c / c.sum()
    ma, mb = c @ a, c @ b
    x, y = a - ma, b - mb
    u, sig, vt = np.linalg.svd((y * c[:, None]).T @ x)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rot = (u * d) @ vt
    s = float((sig * d).sum() / (c @ (x * x).sum(1)))
    return s, rot, mb - s * rot @ ma


def _angles(rot: np.ndarray) -> np.ndarray:
    """(yaw, pitch, roll) radians with rot = R_y(yaw) R_x(pitch) R_z(roll)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rot).as_euler("YXZ")


def _skew(a: np.ndarray) -> np.ndarray:
    """[N, 3, 3] cross-product matrices of ``a [N, 3]``."""
    z = np.zeros(len(a))
    return np.stack([z, -a[:, 2], a[:, 1], a[:, 2], z, -a[:, 0], -a[:, 1], a[:, 0], z],
                    1).reshape(-1, 3, 3)


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """[3, 3] the rotation of rotation vector ``w [3]``."""
    angle = float(np.linalg.norm(w))
    k = _skew(w[None] / max(angle, 1e-300))[0]
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def head_pose(model: np.ndarray, points: np.ndarray, depth_weight: float = DEPTH_WEIGHT,
              iterations: int = 5, weights: np.ndarray | None = None
              ) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R [3, 3], t [3]) of the head: model points [K, 3] (head frame) onto a frame's points
    [K, 3] (``VideoTracker``'s), minimising ``sum_i c_i |D (s R a_i + t - b_i)|^2`` with D =
    diag(1, 1, ``depth_weight``) and ``weights`` c [K] (default 1): Umeyama's similarity
    first, then Gauss-Newton. MediaPipe's depth is an estimate from one image, x and y are
    seen: the depth counts less (scaled orthographic)."""
    s, rot, t = similarity(model, points, weights)
    dw = np.array([1.0, 1.0, depth_weight])
    # each point's rows scaled by sqrt(c_i): the least squares of the weighted residual
    dw = dw * np.sqrt(np.ones(len(model)) if weights is None else weights)[:, None]  # [K, 3]
    sk = _skew(model)
    eye = np.broadcast_to(np.eye(3), (len(model), 3, 3))
    for _ in range(iterations):
        ra = model @ rot.T
        r = ((s * ra + t - points) * dw).reshape(-1)
        # d(R exp([w]x) a)/dw at w = 0 is -R [a]x
        jw = -s * np.einsum("ij,njk->nik", rot, sk)
        jac = (np.concatenate([jw, ra[:, :, None], eye], 2) * dw[:, :, None]).reshape(-1, 7)
        step = np.linalg.solve(jac.T @ jac + 1e-12 * np.eye(7), -jac.T @ r)
        rot = rot @ _rodrigues(step[:3])
        s += step[3]
        t = t + step[4:]
        if np.abs(step[:4]).max() < 1e-7:
            break
    return s, rot, t


def off_axis(points: np.ndarray, focal: float | None) -> np.ndarray:
    """[3, 3] the rotation from the camera's axis to its ray through the centroid of
    ``points [K, 2+]`` (pixels from the image's centre) with ``focal`` length in pixels
    (identity for None). A face beside the axis is seen from the side: a camera of field of view
    30 degrees sees a head turned 19 degrees, whose face swings 7 cm aside, turned 24 degrees in
    a scaled orthographic fit; its rotation is this one times the fitted one."""
    from scipy.spatial.transform import Rotation

    if not focal:
        return np.eye(3)
    c = points[:, :2].mean(0)
    ray = np.array([c[0], c[1], -focal]) / math.sqrt(c @ c + focal * focal)
    axis = np.cross([0.0, 0.0, -1.0], ray)
    sin = float(np.linalg.norm(axis))
    if sin < 1e-12:
        return np.eye(3)
    return Rotation.from_rotvec(axis / sin * math.atan2(sin, -ray[2])).as_matrix()


def focal_pixels(fov: float | None, height: int) -> float | None:
    """The focal length in pixels of a camera of vertical field of view ``fov`` degrees whose
    image is ``height`` pixels high (None for None or 0: no off-axis correction)."""
    if not fov:
        return None
    return 0.5 * height / math.tan(math.radians(fov) * 0.5)


def solve_frame(rig: FaceRig, points: np.ndarray, neutral: np.ndarray | None = None,
                regularizer: float = REGULARIZER, focal: float | None = None,
                rounds: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(weights [S] in [0, 1] over ``rig.names``, head angles [3] yaw, pitch, roll) of one frame's
    landmarks ``points [468, 3]`` (``VideoTracker``'s), against ``neutral [L, 3]`` (default
    ``rig.neutral``), a camera of ``focal`` length in pixels (``focal_pixels``); the steps are the
    module notes', ``rounds`` times (the pose of the face shaped by the last round's weights)."""
    from scipy.optimize import lsq_linear

    own = neutral is None  # the avatar's own neutral, which drifts with the turn (turn_drift)
    rest = rig.neutral if own else neutral
    obs = points[rig.ids]
    gram = rig.gram[0] + regularizer * len(rig.ids) * np.eye(len(rig.names))
    w, neutral = np.zeros(len(rig.names)), rest
    for k in range(rounds):
        # the rigid landmarks move a little with the shapes (up to RIGID_MOTION): the pose of
        # the face as the last weights shape it; on every landmark once the weights are known
        # (before, the expression would pull the pose)
        face = neutral + rig.basis @ w
        if rig.pose_others > 0 and k > 0:
            s, rot, t = head_pose(face, obs, weights=rig.pose_weights())
        else:
            s, rot, t = head_pose(face[rig.rigid], obs[rig.rigid])
        # the pose removed in the image plane: what the shapes must explain, interocular units
        d = (obs[:, :2] - (s * neutral @ rot.T + t)[:, :2]) / (s * rig.interocular)  # [L, 2]
        # the normal equations of |A w - d|^2 + lambda |w|^2 with A = P R B (P drops the
        # depth): A^T A = sum_l B_l^T (I - r r^T) B_l, r the depth row of R, from sums kept in
        # the rig (no [2L, S] products per frame: with BLAS threads on a busy CPU they cost
        # more than the rest)
        r = rot[2]
        normal = gram - np.einsum("j,k,jkst->st", r, r, rig.gram[1])
        rhs = np.einsum("lj,ljs->s", d @ rot[:2], rig.basis) / rig.interocular
        # bounded least squares on the S rows of the Cholesky factor C: |C^T w - C^-1 A^T d|^2
        # differs from the problem's by a constant
        chol = np.linalg.cholesky(normal)
        w = lsq_linear(chol.T, np.linalg.solve(chol, rhs), bounds=(0.0, 1.0), method="bvls").x
        w = np.clip(w, 0.0, 1.0)
        angles = rig.angle_gain * _angles(off_axis(obs[rig.rigid], focal) @ rot)
        if own:
            neutral = rest + rig.drift(angles)
    return w, angles


def smooth_curves(values: np.ndarray, fps: float, seconds: float) -> np.ndarray:
    """``values [T, C]`` smoothed along T by a Savitzky-Golay filter (quadratic, the odd window
    nearest ``seconds``, at least 5 frames; unchanged where the take is shorter or
    ``seconds`` is 0)."""
    from scipy.signal import savgol_filter

    window = int(round(seconds * fps)) // 2 * 2 + 1
    if seconds <= 0 or window < 5 or len(values) < window:
        return values
    return savgol_filter(values, window, 2, axis=0, mode="interp")


def smooth_solved(solved: np.ndarray, fps: float, seconds: float,
                  head_seconds: float = HEAD_SMOOTH_SECONDS) -> np.ndarray:
    """``solved [T, S + 3]`` (the weights, then yaw, pitch, roll per frame) smoothed in time
    (``smooth_curves``): the weights over ``seconds``, the angles over at least
    ``head_seconds`` (neither where ``seconds`` is 0)."""
    out = np.array(smooth_curves(solved, fps, seconds))
    if seconds > 0:
        out[:, -3:] = smooth_curves(solved[:, -3:], fps, max(seconds, head_seconds))
    return out


def _fill_gaps(values: np.ndarray, found: np.ndarray) -> np.ndarray:
    """Rows of ``values [T, C]`` where ``found`` is False, linear between the found ones."""
    if found.all():
        return values
    k = np.arange(len(values))
    return np.stack([np.interp(k, k[found], c[found]) for c in values.T], 1)


def capture(avatar: str | Path, video: str | Path, fps: float | None = None, *,
            fov: float | None = DEFAULT_FOV, neutral_frame: int | None = None,
            smooth_seconds: float = 0.15, regularizer: float = REGULARIZER, progress: bool = False,
            timings: dict | None = None, calibration_turns: tuple = CALIBRATION_TURNS) -> Curves:
    """Curves (the 52 ARKit weights and the head's yaw, pitch, roll per frame) captured from
    ``video`` (a video file or a folder of images) for ``avatar`` (a run folder or a GLB hew
    wrote, with its landmark table beside it). ``neutral_frame``: the frame whose face is at
    rest (default: the avatar's own render, module notes). ``smooth_seconds``: the weights'
    smoothing window, the angles' at least ``HEAD_SMOOTH_SECONDS`` (``smooth_solved``; 0:
    none). ``fov``: the camera's vertical field of view in degrees, for the off-axis
    correction (``off_axis``; None: none).
    ``timings`` (a dict) gets the seconds spent reading and detecting, solving, and the frame
    count. ``calibration_turns``: the head turns of the avatar's calibration renders
    (``face_rig``; ``((0, 0, 0),)``: the frontal render only)."""
    from hew.animate import load_avatar_glb
    from hew.run.outputs import progress_bar

    if fov is not None and not (0.0 <= fov < 180.0):
        raise AnimateError(f"--fov must be the camera's vertical field of view in degrees, "
                           f"0 < fov < 180 (0: no off-axis correction), got {fov}")
    if not (math.isfinite(smooth_seconds) and smooth_seconds >= 0):
        raise AnimateError(f"--smooth must be seconds >= 0 (0: no smoothing), got "
                           f"{smooth_seconds}")
    frames, rate, count, what = read_video(video, fps)  # bad input refused before any work
    start = time.perf_counter()
    model = load_avatar_glb(avatar)
    rig = face_rig(model, *avatar_landmark_weights(avatar, len(model.vertices)),
                   calibrate=neutral_frame is None, turns=calibration_turns)
    clock_rig = time.perf_counter() - start
    tracker = VideoTracker()
    bar = progress_bar(count or 0, progress, "track")
    points, clock, height = [], {"detect_seconds": 0.0, "solve_seconds": 0.0}, 0
    try:
        start = time.perf_counter()
        for frame in frames:
            height = frame.shape[0]
            points.append(tracker(frame))
            if bar is not None:
                bar.update(1)
        clock["detect_seconds"] = time.perf_counter() - start
    finally:
        tracker.close()
        if bar is not None:
            bar.close()
    found = np.array([p is not None for p in points])
    if not len(points):
        raise AnimateError(f"{what}: no frames")
    if not found.any():
        raise AnimateError(f"{what}: no face found in any of its {len(points)} frames; give a "
                           "video of a face seen from the front, lit, filling a fair part of "
                           "the frame")
    neutral = None
    if neutral_frame is not None:
        if not (0 <= neutral_frame < len(points)) or points[neutral_frame] is None:
            raise AnimateError(f"--neutral-frame {neutral_frame}: the video has {len(points)} "
                               "frames (from 0) and the neutral frame must show a face")
        neutral = _neutral_from(rig, points[neutral_frame])
    start = time.perf_counter()
    solved = np.zeros((len(points), len(rig.names) + 3))
    focal = focal_pixels(fov, height)
    for k in np.flatnonzero(found):
        w, angles = solve_frame(rig, points[k], neutral, regularizer, focal)
        solved[k] = np.concatenate([w, angles])
    solved[:, -3:] = np.unwrap(solved[:, -3:], axis=0)
    solved = smooth_solved(_fill_gaps(solved, found), rate, smooth_seconds)
    clock["solve_seconds"] = time.perf_counter() - start
    weights = np.zeros((len(points), len(ARKIT_BLENDSHAPES)))
    weights[:, [ARKIT_BLENDSHAPES.index(n) for n in rig.names]] = np.clip(solved[:, :-3], 0, 1)
    warnings = list(rig.warnings)
    if not found.all():
        warnings.append(f"{what}: no face in {int((~found).sum())} of {len(points)} frames "
                        f"(the first at frame {int(np.argmin(found))}): their weights and pose "
                        "are interpolated from the frames beside them")
    if timings is not None:
        timings.update(clock, rig_seconds=clock_rig, frames=len(points),
                       faces_found=int(found.sum()))
    return Curves(weights, np.arange(len(points)) / rate, rate, solved[:, -3:], source=str(video),
                  warnings=warnings)


# ----------------------------------------------------------------------------------------------
# The closed loop's clip


def front_renders(avatar, weights: np.ndarray, head: np.ndarray | None = None,
                  resolution: int = 512, grey: bool = False, batch: int = 8
                  ) -> Iterator[np.ndarray]:
    """Yield [R, R, 3] uint8 renders of ``avatar`` (a HeadTemplate) with ARKit ``weights [T,
    52]`` and head angles ``head [T, 3]`` (or None), from one camera in front of the neutral head
    (``hew.landmarks``' detection camera), ``batch`` poses a render call. Textured (its albedo)
    with its eyes, teeth and tongue posed per frame (``hew.animate.posed_accessories``), lit from
    the camera's side (``hew.run.outputs.shaded_views``) where the avatar has them: a blink over
    an empty socket is not a face MediaPipe was trained on, and its eyelid landmarks barely
    follow it. ``grey``: the untextured, accessory-less render of ``hew.landmarks``."""
    from hew.animate import posed_accessories, posed_vertices
    from hew.landmarks.mesh import _head_orbit, render_shaded
    from hew.run.outputs import shaded_views
    from hew.templates.accessories import display_parts

    weights = np.asarray(weights, np.float64)
    tex = avatar.material.texture if avatar.uv is not None else None
    for start in range(0, len(weights), batch):
        ks = range(start, min(start + batch, len(weights)))
        heads = [None if head is None else head[k] for k in ks]
        poses = np.stack([posed_vertices(avatar, weights[k], h) for k, h in zip(ks, heads,
                                                                              strict=True)])
        cams, _ = _head_orbit(avatar.vertices, [0.0] * len(ks), 0.0)
        if grey:
            one, _ = _head_orbit(avatar.vertices, (0.0,), 0.0)
            images = np.concatenate([render_shaded(v, avatar.faces, one, resolution)[0]
                                     for v in poses])
        else:
            parts = None
            if avatar.accessories:  # each part [B, N, 3]: one pose a frame
                posed = [posed_accessories(avatar, weights[k], h) for k, h in zip(ks, heads,
                                                                                  strict=True)]
                parts = display_parts(avatar.accessories,
                                      [np.stack(p) for p in zip(*posed, strict=True)])
            images = shaded_views(poses, avatar.faces, cams, resolution, uv=avatar.uv,
                                  uv_faces=avatar.uv_faces, texture=tex, background=0.5,
                                  accessories=parts)
        yield from np.round(255 * images).astype(np.uint8)


def synthetic_clip(avatar, curves: Curves, resolution: int = 512, grey: bool = False
                   ) -> Iterator[np.ndarray]:
    """Yield [R, R, 3] uint8 frames of ``avatar`` (a HeadTemplate) posed by ``curves`` frame by
    frame (``hew.animate.posed_vertices``), from one camera in front of the neutral head
    (``front_renders``: textured with its eyes and teeth, or ``grey``): a face whose true
    weights and head angles are known."""
    yield from front_renders(avatar, curves.weights, curves.head, resolution, grey)


CLOSED_LOOP_SHAPES = ("jawOpen", "mouthSmileLeft", "mouthSmileRight", "eyeBlinkLeft",
                      "eyeBlinkRight", "browInnerUp", "mouthPucker")


def closed_loop_curves(fps: float = 30.0, hold: float = 0.6, mixes: int = 3, seed: int = 0,
                       turns: tuple[float, float, float] = (0.35, 0.15, 0.08)) -> Curves:
    """Known curves for the closed loop: each of ``CLOSED_LOOP_SHAPES`` alone in turn (up to a
    peak of 0.6-0.9 and back, ``hold`` seconds each), then ``mixes`` random mixes of them
    (``seed``), while the head turns (yaw, pitch, roll up to ``turns`` radians, slow sines of
    different periods)."""
    rng = np.random.default_rng(seed)
    steps = max(int(round(hold * fps)), 4)
    ramp = np.sin(np.linspace(0.0, math.pi, steps)) ** 2  # 0 -> 1 -> 0
    blocks = []
    for name in CLOSED_LOOP_SHAPES:
        w = np.zeros((steps, len(ARKIT_BLENDSHAPES)))
        w[:, ARKIT_BLENDSHAPES.index(name)] = rng.uniform(0.6, 0.9) * ramp
        blocks.append(w)
    for _ in range(mixes):
        w = np.zeros((steps, len(ARKIT_BLENDSHAPES)))
        for name in CLOSED_LOOP_SHAPES:
            w[:, ARKIT_BLENDSHAPES.index(name)] = rng.uniform(0.0, 0.8) * ramp
        blocks.append(w)
    weights = np.concatenate(blocks)
    t = np.arange(len(weights)) / fps
    span = max(t[-1], 1e-6)
    head = np.stack([turns[0] * np.sin(2 * math.pi * t / span),
                     turns[1] * np.sin(4 * math.pi * t / span + 0.5),
                     turns[2] * np.sin(6 * math.pi * t / span + 1.0)], 1)
    return Curves(weights, t, fps, head, source="closed loop")


def write_clip(frames: Iterator[np.ndarray], path: str | Path, fps: float) -> Path:
    """An H.264 MP4 of ``frames`` ([H, W, 3] uint8, H and W even) at ``fps`` (imageio-ffmpeg's
    ffmpeg): a synthetic clip for ``hew animate --video``."""
    import imageio_ffmpeg

    frames = iter(frames)
    first = next(frames)
    h, w = first.shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264",
                                         pix_fmt_out="yuv420p", macro_block_size=1,
                                         output_params=["-crf", "16"])
    writer.send(None)
    try:
        writer.send(np.ascontiguousarray(first))
        for frame in frames:
            writer.send(np.ascontiguousarray(frame))
    finally:
        writer.close()
    return Path(path)
