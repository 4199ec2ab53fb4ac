"""hew animate --video (hew.capture): the pose and weight solve on exact landmarks, the closed
loop (the built-in head rendered with known weights and head turns, read back through
MediaPipe), the command's outputs and their round trip through --curves, and clear errors."""

import json

import numpy as np
import pytest

from hew import animate as anim
from hew import capture as cap
from hew.mesh import io as hio
from hew.templates import get_template
from hew.templates.makehuman import ARKIT_BLENDSHAPES


@pytest.fixture(scope="module")
def avatar_glb(tmp_path_factory):
    """The built-in head as ``hew template makehuman --out`` writes it (with its
    ``head.landmarks.json``)."""
    path = tmp_path_factory.mktemp("avatar") / "head.glb"
    hio.export_template(get_template("makehuman"), path)
    return path


@pytest.fixture(scope="module")
def calibrated(avatar_glb):
    """(the avatar, its rig calibrated on its own 256^2 renders)."""
    model = anim.load_avatar_glb(avatar_glb)
    rig = cap.face_rig(model, *cap.avatar_landmark_weights(avatar_glb, len(model.vertices)),
                       resolution=256)
    return model, rig


def _detect(frame, **kw):
    tracker = cap.VideoTracker(settle=3, **kw)
    try:
        return tracker(frame)
    finally:
        tracker.close()


def _rig(avatar_glb):
    model = anim.load_avatar_glb(avatar_glb)
    return cap.face_rig(model, *cap.avatar_landmark_weights(avatar_glb, len(model.vertices)),
                        calibrate=False)


def _posed_frame(rig, rng):
    """A frame's detector points [NUM_MESH, 3] made by the rig itself, s R (neutral + B w) + t,
    with random closed-loop weights and head angles: (points, weights, angles, s, R, t)."""
    truth = np.zeros(len(rig.names))
    for name in cap.CLOSED_LOOP_SHAPES:
        truth[rig.names.index(name)] = rng.uniform(0.1, 0.9)
    angles = rng.uniform(-0.3, 0.3, size=3)
    rot = anim._rotation_matrices(angles[None])[0]
    s, t = rng.uniform(500, 900), rng.uniform(-40, 40, size=3)
    points = np.zeros((cap.NUM_MESH, 3))
    points[rig.ids] = s * (rig.neutral + rig.basis @ truth) @ rot.T + t
    return points, truth, angles, s, rot, t


def test_solve_frame_recovers_weights_and_pose_from_exact_landmarks(avatar_glb, rng):
    """Landmarks made by the model itself (s R (neutral + B w) + t) give back w and the angles:
    the pose, the image-plane residual and the bounded solve agree on their conventions."""
    rig = _rig(avatar_glb)
    points, truth, angles, s, rot, t = _posed_frame(rig, rng)
    w, got = cap.solve_frame(rig, points, regularizer=1e-9)
    # under 0.3 degrees: the second round poses the face its weights shape (one round: 1.1)
    assert np.abs(got - angles).max() < 0.005
    # the shapes set; the others stay free (some pairs are nearly alike at the landmarks)
    rows = [rig.names.index(n) for n in cap.CLOSED_LOOP_SHAPES]
    assert np.abs(w[rows] - truth[rows]).max() < 0.05
    # the bounds hold: pushed past 1, the weight stops there
    jaw = rig.names.index("jawOpen")
    truth[jaw] = 1.6
    points[rig.ids] = s * (rig.neutral + rig.basis @ truth) @ rot.T + t
    w, _ = cap.solve_frame(rig, points, regularizer=1e-9)
    assert w.min() >= 0.0 and w.max() <= 1.0
    assert w[jaw] == pytest.approx(1.0, abs=1e-6)


def test_head_pose_weights_the_points(rng):
    """A weighted fit follows the points that count: with the outliers' weight 0 the pose of
    the others is recovered exactly (the unweighted fit is pulled off by them), and the
    weighted Umeyama similarity is the one of the weighted points alone."""
    model = rng.normal(0.0, 1.0, (40, 3))
    angles = rng.uniform(-0.4, 0.4, 3)
    rot = anim._rotation_matrices(angles[None])[0]
    s, t = rng.uniform(100, 300), rng.uniform(-50, 50, 3)
    points = s * model @ rot.T + t
    points[:8, :2] += rng.normal(0.0, 0.5 * s, (8, 2))  # outliers in the image plane
    weights = np.ones(40)
    weights[:8] = 0.0
    got = cap.head_pose(model, points, weights=weights)
    assert np.allclose(cap._angles(got[1]), angles, atol=1e-6) and got[0] == pytest.approx(s)
    plain = cap.head_pose(model, points)
    assert np.abs(cap._angles(plain[1]) - angles).max() > 0.01
    a, b = cap.similarity(model, points, weights), cap.similarity(model[8:], points[8:])
    assert all(np.allclose(x, y) for x, y in zip(a, b, strict=True))


def test_pose_on_every_landmark_with_the_expression_removed_is_steadier(avatar_glb, rng):
    """The detector's noise on every landmark (2% of the interocular distance), the face
    carrying an expression: the pose fitted to every landmark, the face shaped by the
    frame's weights (``POSE_OTHERS``), reads the head closer than the rigid landmarks alone
    (measured: 1.1 against 2.6 degrees on average over 10 such frames)."""
    rig = _rig(avatar_glb)
    assert rig.pose_others == cap.POSE_OTHERS > 0
    errors = {0.0: [], cap.POSE_OTHERS: []}
    for _ in range(20):
        points, _, angles, s, _, _ = _posed_frame(rig, rng)
        points[rig.ids, :2] += rng.normal(0.0, 0.02 * s * rig.interocular, (len(rig.ids), 2))
        for others in errors:
            rig.pose_others = others
            errors[others].append(np.abs(cap.solve_frame(rig, points)[1] - angles).max())
    assert np.mean(errors[cap.POSE_OTHERS]) < 0.6 * np.mean(errors[0.0]), errors


def test_triangulate_recovers_the_face_from_known_turns(avatar_glb, rng):
    """Image points of a face (the table's with its depths changed) turned by the calibration's
    known turns, scaled and shifted per view: the triangulation starts from the table's depths
    and recovers the face's, as the pose fit sees it (x, y only)."""
    from hew.animate import _rotation_matrices

    rig = _rig(avatar_glb)
    face = rig.table + rng.normal(0.0, 0.1 * rig.interocular, rig.table.shape) * [0, 0, 1]
    rots = _rotation_matrices(np.asarray(cap.CALIBRATION_TURNS))
    views = []
    for rot in rots:
        points = np.zeros((cap.NUM_MESH, 3))
        points[rig.ids] = rng.uniform(500, 900) * face @ rot.T + rng.uniform(-40, 40, 3)
        views.append(points)
    rig.neutral = rig.table.copy()
    got = cap._triangulate(rig, views, rots, None, iterations=10)
    s, rot, t = cap.similarity(got, face)
    assert np.allclose(rot, np.eye(3), atol=1e-3)
    error = np.linalg.norm(s * got @ rot.T + t - face, axis=1) / rig.interocular
    before = np.linalg.norm(rig.table - rig.table.mean(0) - face + face.mean(0), axis=1)
    assert error.max() < 0.01 < before.max() / rig.interocular


def test_calibrated_rig_reads_the_avatar_at_rest_and_turned(calibrated):
    """The avatar's own renders at rest and turned (not the calibration's turns) read back
    within 2 degrees: at rest the neutral is not pitched by the detector's tilt against the
    table (it read 3-4 degrees), by the camera's ray nor by the triangulation's compromise
    over the views (2.3 degrees of pitch at 256^2 before the rest view anchored it), and a
    pitch is read at its size (MediaPipe's landmarks follow about 2/3 of it: angle_gain)."""
    model, rig = calibrated
    assert not rig.warnings and 1.2 < rig.angle_gain[1] < 2.0
    turns = np.array([[0.0, 0.0, 0.0], [0.0, 0.12, 0.0], [0.0, -0.12, 0.0], [0.2, 0.06, 0.0]])
    focal = cap.focal_pixels(cap.DETECTION_FOV, 256)
    for frame, truth in zip(cap.front_renders(model, np.zeros((4, 52)), turns, 256), turns,
                            strict=True):
        _, angles = cap.solve_frame(rig, _detect(frame), focal=focal)
        assert np.degrees(np.abs(angles - truth)).max() < 2.0, (truth, angles)


def test_refined_eyelids_follow_one_eye_blinking():
    """The tracker's refined (attention) landmarks close the blinking eye's lids and leave the
    other's: MediaPipe's plain face mesh closed both by a fifth (eyeBlinkLeft 0.9 on the
    built-in head at 256^2: gaps 0.76 and 0.82 of the rest's; refined 0.27 and 0.97)."""
    model = get_template("makehuman")
    weights = np.zeros((3, len(ARKIT_BLENDSHAPES)))
    weights[1, ARKIT_BLENDSHAPES.index("eyeBlinkLeft")] = 0.9
    weights[2, ARKIT_BLENDSHAPES.index("eyeBlinkRight")] = 0.9
    gaps = []
    for frame in cap.front_renders(model, weights, None, 256):
        p = _detect(frame)
        interocular = np.linalg.norm(p[263, :2] - p[33, :2])
        # the subject's left eye (upper lid 386, lower 374), then the right (159, 145)
        gaps.append([np.linalg.norm(p[386, :2] - p[374, :2]),
                     np.linalg.norm(p[159, :2] - p[145, :2])] / interocular)
    ratio = np.array(gaps[1:]) / gaps[0]  # [blink left, blink right] x [left eye, right eye]
    assert ratio[0, 0] < 0.5 and ratio[1, 1] < 0.5, ratio
    assert ratio[0, 1] > 0.85 and ratio[1, 0] > 0.85, ratio


def test_rig_basis_moves_where_the_detector_sees_the_lids(calibrated, avatar_glb):
    """The calibrated rig's blendshapes are taken at the surface points nearest the detector's
    landmarks: eyeBlinkLeft moves the left upper lid's landmark (386) down. The landmark
    table's vertices for it (0.18 interocular outwards of the detector's) barely move (0.006
    interocular), so a blink had nothing to show in."""
    _, rig = calibrated
    row, blink = rig.row(386), rig.names.index("eyeBlinkLeft")
    down = -rig.basis[row, 1, blink] / rig.interocular
    assert down > 0.05, down
    table = _rig(avatar_glb)  # uncalibrated: the table's vertex combinations
    assert abs(table.basis[row, 1, blink]) / rig.interocular < 0.02


def test_a_turned_face_at_rest_reads_no_shape_and_its_turn(calibrated):
    """The built-in head at rest turned 20 degrees either way reads every weight under 0.1:
    without the neutral's drift with the yaw (turn_drift) a turn to the face's left read as
    cheekSquintLeft 0.27, to its right cheekSquintRight 0.26 (256^2). And its yaw within a
    degree: the angles' gain measured on the rigid landmarks' bare pose, not through the solve
    that reads the frames, read these 1.9 and 2.1 degrees short."""
    model, rig = calibrated
    turns = np.array([[0.35, 0.0, 0.0], [-0.35, 0.0, 0.0]])
    focal = cap.focal_pixels(cap.DETECTION_FOV, 256)
    for frame, truth in zip(cap.front_renders(model, np.zeros((2, 52)), turns, 256), turns,
                            strict=True):
        w, angles = cap.solve_frame(rig, _detect(frame), focal=focal)
        assert w.max() < 0.1, (rig.names[int(np.argmax(w))], w.max())
        assert np.degrees(abs(angles[0] - truth[0])) < 1.0, angles


def test_smooth_solved_smooths_the_angles_over_a_wider_window(rng):
    """The head angles are smoothed over HEAD_SMOOTH_SECONDS, the weights over the given
    window: a slow head turn keeps its size, the angles' frame-to-frame noise falls further
    than the weights'; nothing is smoothed at 0 seconds."""
    fps, frames = 30.0, 180
    t = np.arange(frames) / fps
    clean = np.stack([np.sin(2 * np.pi * t / 3.0 + rng.uniform(0, 6))] * 4, 1) * 0.3
    noisy = clean + rng.normal(0.0, 0.05, clean.shape)
    got = cap.smooth_solved(noisy, fps, 0.15)
    assert np.allclose(got[:, 0], cap.smooth_curves(noisy, fps, 0.15)[:, 0])
    # a quadratic Savitzky-Golay window of 15 frames keeps 0.39 of the noise, one of 5 0.70
    rms = np.sqrt(((got - clean) ** 2).mean(0))
    assert rms[1:].max() < 0.75 * rms[0], rms  # the angles (the last 3) against a weight
    # the 3-second turn keeps its size
    assert np.abs(cap.smooth_solved(clean, fps, 0.15) - clean).max() < 0.003
    assert np.array_equal(cap.smooth_solved(noisy, fps, 0.0), noisy)


def test_off_axis_face_is_seen_turned_by_the_ray_angle():
    """A face beside the camera's axis: the correction turns by the angle of the ray to it."""
    focal = cap.focal_pixels(30.0, 512)
    rot = cap.off_axis(np.array([[100.0, 0.0], [120.0, 0.0]]), focal)
    yaw = cap._angles(rot)[0]
    assert yaw == pytest.approx(-np.arctan2(110.0, focal), abs=1e-9)
    assert np.allclose(cap.off_axis(np.zeros((2, 2)), focal), np.eye(3))


def test_closed_loop_recovers_jaw_blink_brow_and_head_angles(tmp_path, rng, avatar_glb):
    """The built-in head rendered with known weights and head turns (textured, its eyes and
    teeth posed), written to an MP4 and captured back. On these 256^2 frames at 12 fps (seeds
    0, 1 and 2 of HEW_TEST_SEED) jawOpen reads 0.84-0.90 (0.62-0.73 with the pose on the rigid
    landmarks alone, the jaw's motion leaking into it), the smiles 0.90-0.94, eyeBlinkRight
    0.71-0.78, browInnerUp 0.60-0.61, eyeBlinkLeft 0.43-0.62; the angles within 1.1 degrees on
    average, 2.5 at most (5.0 before). The bench (bench/animate_video.py, 512^2) reports every
    shape."""
    truth = cap.closed_loop_curves(fps=12.0, hold=0.5, mixes=1, seed=int(rng.integers(2**31)))
    clip = cap.write_clip(cap.synthetic_clip(get_template("makehuman"), truth, 256),
                          tmp_path / "clip.mp4", truth.fps)
    timings = {}
    got = cap.capture(avatar_glb, clip, fov=30.0, timings=timings)
    assert timings["faces_found"] == len(truth.times) == len(got.times)
    assert got.fps == truth.fps

    def correlation(name):
        k = ARKIT_BLENDSHAPES.index(name)
        return np.corrcoef(got.weights[:, k], truth.weights[:, k])[0, 1]

    assert correlation("mouthSmileLeft") >= 0.8 and correlation("mouthSmileRight") >= 0.8
    assert correlation("jawOpen") >= 0.8 and correlation("eyeBlinkRight") >= 0.6
    assert correlation("browInnerUp") >= 0.5
    error = np.degrees(np.abs(got.head - truth.head))  # [T, 3] yaw, pitch, roll
    assert error.mean(0).max() <= 1.5
    assert error.max() <= 3.0


def test_cli_video_writes_outputs_that_round_trip_through_curves(tmp_path, rng, avatar_glb,
                                                                   capsys):
    """A folder of frames (--fps) with --side-by-side: every output, the source left of the
    render in the MP4, and weights.csv read back by --curves gives the same animation."""
    import imageio_ffmpeg

    from hew.cli import main
    from hew.mesh.io import write_image

    truth = cap.closed_loop_curves(fps=10.0, hold=0.4, mixes=0, seed=int(rng.integers(2**31)))
    truth = anim.Curves(truth.weights[:6], truth.times[:6], truth.fps, truth.head[:6])
    frames = tmp_path / "frames"
    frames.mkdir()
    for k, image in enumerate(cap.synthetic_clip(get_template("makehuman"), truth, 192)):
        write_image(frames / f"f{k:03d}.png", image)
    out = tmp_path / "anim"
    argv = ["animate", str(avatar_glb), "--video", str(frames), "--fps", "10", "--out",
            str(out), "--side-by-side", "--fov", "30", "--resolution", "64", "--quiet"]
    assert main(argv) == 0, capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == [
        "animation.gif", "animation.glb", "animation.mp4", "hew_run.json", "metrics.json",
        "weights.csv"]
    reader = imageio_ffmpeg.read_frames(str(out / "animation.mp4"))
    assert next(reader)["size"] == (128, 64)  # the 192^2 source scaled to 64, then the render
    assert sum(1 for _ in reader) == 6
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["capture"]["faces_found"] == 6 and metrics["head_rotation"]
    curves = anim.read_curves(out / "weights.csv")
    assert curves.weights.shape == (6, len(ARKIT_BLENDSHAPES)) and curves.head is not None
    again = tmp_path / "again"
    assert main(["animate", str(avatar_glb), "--curves", str(out / "weights.csv"), "--out",
                 str(again), "--no-video", "--quiet"]) == 0

    def samplers(path):
        gltf, blob = hio.read_glb(path)
        (animation,) = gltf["animations"]
        return [hio.glb_accessor(gltf, blob, s[k]) for s in animation["samplers"]
                for k in ("input", "output")]

    for a, b in zip(samplers(out / "animation.glb"), samplers(again / "animation.glb"),
                    strict=True):
        assert np.array_equal(a, b)


def test_bad_video_inputs_are_refused_with_what_to_do(tmp_path, avatar_glb):
    frames = tmp_path / "frames"
    frames.mkdir()
    with pytest.raises(anim.AnimateError, match="holds no images"):
        cap.capture(avatar_glb, frames, fps=10)
    for k in range(3):  # a face-less take: uniform grey frames
        hio.write_image(frames / f"{k}.png", np.full((64, 64, 3), 128, np.uint8))
    with pytest.raises(anim.AnimateError, match="--fov must be the camera's vertical field"):
        cap.capture(avatar_glb, frames, fps=10, fov=-30.0)
    with pytest.raises(anim.AnimateError, match="--smooth must be seconds >= 0"):
        cap.capture(avatar_glb, frames, fps=10, smooth_seconds=-1.0)
    with pytest.raises(anim.AnimateError, match="folder of images, which has no frame rate"):
        cap.capture(avatar_glb, frames)
    with pytest.raises(anim.AnimateError, match="no face found in any of its 3 frames"):
        cap.capture(avatar_glb, frames, fps=10)
    bare = tmp_path / "bare.glb"  # a GLB without its landmark table beside it
    hio.write_glb(get_template("makehuman"), bare)
    with pytest.raises(anim.AnimateError, match=r"no landmark table .*bare\.landmarks\.json"):
        cap.capture(bare, frames, fps=10)
    not_video = tmp_path / "notes.mp4"
    not_video.write_text("not a video")
    with pytest.raises(anim.AnimateError, match="ffmpeg cannot read it as a video"):
        cap.capture(avatar_glb, not_video)
