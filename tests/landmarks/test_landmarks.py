"""hew.landmarks: MediaPipe face-mesh landmarks on images and meshes (any pose and scale), the
lifting of 2D points onto a surface through the rasterizer, the robust fusion, the built-in
template's detected table, and fits that find the face first."""

import importlib.util

import numpy as np
import pytest

from hew import fit
from hew import landmarks as LM
from hew import objectives as L
from hew.fit import align as fit_align
from hew.landmarks import detect as lm_detect
from hew.landmarks import mesh as lm_mesh
from hew.mesh.query import closest_points
from hew.templates import get_template

needs_mediapipe = pytest.mark.skipif(
    importlib.util.find_spec("mediapipe") is None,
    reason="mediapipe is not installed (pip install -e '.[landmarks]')")


@pytest.fixture(scope="module")
def head():
    return get_template("makehuman")


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _pose(rng, kind: str) -> fit.Similarity:
    """A random placement: one of the 24 axis-aligned turns or a random rotation, a scale from
    1 (metres) to 1000 (millimetres), a translation of a few head sizes."""
    if kind == "turn":
        turns = fit_align._proper_signed_permutations()
        rot = turns[rng.integers(len(turns))]
    else:
        rot = _random_rotation(rng)
    scale = 10.0 ** rng.uniform(0.0, 3.0)
    return fit.Similarity(scale, rot, rng.normal(size=3) * scale * 0.5)


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def test_rotate_back_undoes_quarter_turns(rng):
    size = 32
    img = np.zeros((size, size))
    r, c = rng.integers(0, size, 2)
    img[r, c] = 1.0
    for k in range(4):
        rr, cc = np.argwhere(np.rot90(img, k))[0]
        back = lm_detect._rotate_back(np.array([[cc + 0.5, rr + 0.5]]), k, size)
        np.testing.assert_allclose(back[0], [c + 0.5, r + 0.5])


def test_lift_points_recovers_known_surface_points(head, rng):
    """Surface points of the posed head, projected into a view and lifted back: the same face
    and the same point wherever the view sees that face at the point's pixel."""
    pose = _pose(rng, "random")
    v = pose.apply(head.vertices)
    f = head.faces
    fid, bary = L.sample_surface(v, f, 400, rng)
    pts = L.surface_points(v, f, fid, bary)
    eye_dir = pose.apply_directions(np.array([[0.0, 0.3, 1.0]]))[0]
    center = v.mean(0)
    dist = 3.0 * np.ptp(v, axis=0).max()
    cams = lm_mesh._cameras(center[None] + dist * eye_dir[None] / np.linalg.norm(eye_dir), center,
                       pose.apply_directions(np.array([[0.0, 1.0, 0.0]])), dist, 30.0)
    _, rast = LM.render_shaded(v, f, cams, 256)
    px = lm_mesh._project(cams, 0, pts, 256)
    tri = rast[0, ..., 3].round().long().numpy() - 1
    col, row = np.floor(px).astype(int).T
    inside = (col >= 0) & (col < 256) & (row >= 0) & (row < 256)
    seen = np.zeros(len(pts), bool)
    seen[inside] = tri[row[inside], col[inside]] == fid[inside]
    assert seen.sum() > 50  # the front half of the samples, roughly
    got_f, got_b, got_p, cosine = LM.lift_points(v, f, cams, 0, rast, px, search=0)
    assert np.array_equal(got_f[seen], fid[seen])
    size = np.ptp(v, axis=0).max()
    assert np.abs(got_p[seen] - pts[seen]).max() < 1e-4 * size
    np.testing.assert_allclose(got_b[seen], bary[seen], atol=1e-3)
    assert np.all((cosine[seen] >= 0) & (cosine[seen] <= 1))
    # a point off the mesh, far from any covered pixel, is not lifted
    f2, *_ = LM.lift_points(v, f, cams, 0, rast, np.array([[0.5, 0.5]]), search=3)
    assert f2[0] == -1


def test_fusion_rejects_outliers_and_reports_the_spread(rng):
    truth = rng.normal(size=(20, 3))
    noise = 0.01
    obs = truth[None] + rng.normal(size=(9, 20, 3)) * noise
    bad = rng.random((9, 20)) < 0.15
    obs[bad] += rng.normal(size=(bad.sum(), 3)) * 5.0  # mislocated observations
    valid = rng.random((9, 20)) > 0.1
    valid[0] = True  # every landmark seen at least once
    fused, spread, kept = LM.fuse_observations(obs, valid, floor=0.005)
    err = np.linalg.norm(fused - truth, axis=1)
    good, wrong = (valid & ~bad).sum(0), (valid & bad).sum(0)
    clear = (good >= 4) & (good >= 2 * wrong)  # a clear majority of good observations
    assert clear.sum() >= 12
    assert err[clear].max() < 4 * noise
    assert not np.any(kept & ~valid)
    assert not np.any((kept & bad)[:, clear])
    assert np.all(spread[clear] < 4 * noise)


def test_robust_umeyama_ignores_a_few_bad_pairs(rng):
    p = rng.normal(size=(60, 3))
    truth = fit.Similarity(rng.uniform(0.1, 10), _random_rotation(rng), rng.normal(size=3))
    q = truth.apply(p)
    bad = rng.choice(60, 6, replace=False)
    q[bad] += rng.normal(size=(6, 3)) * 3 * truth.scale
    got, inliers = fit.robust_umeyama(p, q)
    assert _angle(got.rotation, truth.rotation) < 0.01
    assert got.scale == pytest.approx(truth.scale, rel=1e-6)
    assert not inliers[bad].any() and inliers.sum() == 54
    plain = fit.umeyama(p, q)
    assert _angle(plain.rotation, truth.rotation) > 0.1  # the bad pairs do move a plain fit


@needs_mediapipe
def test_detect_image_finds_the_face_in_a_front_render_only(head):
    cams, _ = lm_mesh._head_orbit(head.vertices, (0.0, 180.0), 0.0)
    images, _ = LM.render_shaded(head.vertices, head.faces, cams, 256)
    front = LM.detect_image(images[0])
    assert front is not None and front.points.shape == (478, 2)
    assert front.confidence >= LM.MIN_CONFIDENCE
    # the subject's left eye (263) on the image's right, the chin (152) below the nose (4)
    assert front.points[263, 0] > front.points[33, 0]
    assert front.points[152, 1] > front.points[4, 1]
    assert LM.detect_image(images[1]) is None
    with pytest.raises(LM.LandmarkError, match="must be"):
        LM.detect_image(np.zeros((8, 8, 3)))


@needs_mediapipe
def test_turn_confidences_score_each_quarter_turn_of_the_image(head, rng):
    """One conversion for the four turns, the same scores as each turn read alone; the turn
    that rights a face rolled by k quarter turns scores highest."""
    cams, _ = lm_mesh._head_orbit(head.vertices, (float(rng.uniform(-15, 15)),), 0.0)
    image = LM.render_shaded(head.vertices, head.faces, cams, 256)[0][0]
    k = int(rng.integers(1, 4))
    rolled = np.rot90(image, -k)
    scores = LM.turn_confidences(rolled)
    assert scores.shape == (4,)
    assert np.allclose(scores, [LM.face_confidence(np.rot90(rolled, j)) for j in range(4)])
    assert int(np.argmax(scores)) == k


@needs_mediapipe
@pytest.mark.parametrize("kind", ["turn", "random"])
def test_detect_mesh_in_any_pose_and_scale(head, rng, kind):
    """The head turned (24 axis-aligned turns or at random) and scaled from metres to
    millimetres: the face's frame is found and the landmarks land where the template's table
    puts them (the table was detected on the head upright: this checks pose independence)."""
    pose = _pose(rng, kind)
    found = LM.detect_mesh(pose.apply(head.vertices), head.faces)
    back = pose.inverse()
    front = back.apply_directions(found.front[None])[0]
    up = back.apply_directions(found.up[None])[0]
    assert np.degrees(np.arccos(front @ [0, 0, 1])) < 20
    assert np.degrees(np.arccos(up @ [0, 1, 0])) < 20
    table = head.landmark_positions()
    row = {int(i): k for k, i in enumerate(head.landmarks.ids)}
    common = [k for k, i in enumerate(found.ids) if i < 468 and int(i) in row]
    assert len(common) > 440
    d = np.linalg.norm(back.apply(found.positions[common])
                       - table[[row[int(found.ids[k])] for k in common]], axis=1)
    interocular = found.interocular / pose.scale
    assert np.median(d) < 0.1 * interocular, np.median(d) / interocular
    np.testing.assert_allclose(found.barycentric.sum(1), 1.0)
    # the sweep stops once two nearby views agree on the face (all 20 directions x 8 rolls,
    # the face frame and the 13 fused views were 175 detector runs)
    assert found.views_tried <= 120, found.views_tried


@needs_mediapipe
@pytest.mark.parametrize("turn", [90, 180, 270])
def test_detect_mesh_rights_a_view_that_sees_the_face_turned(head, rng, turn):
    """The face's frame taken from a view whose up is a quarter or half turn off (the sweep's
    guess, or the caller's): the renders see the face sideways or upside down, which MediaPipe
    misses or reads with its labels turned; every turn of the image is read and the face's own
    up comes out."""
    pose = _pose(rng, "random")
    a = np.radians(turn)
    wrong_up = np.array([np.sin(a), np.cos(a), 0.0])
    found = LM.detect_mesh(pose.apply(head.vertices), head.faces,
                           front=pose.apply_directions(np.array([[0.0, 0.0, 1.0]]))[0],
                           up=pose.apply_directions(wrong_up[None])[0])
    up = pose.inverse().apply_directions(found.up[None])[0]
    assert np.degrees(np.arccos(up @ [0, 1, 0])) < 20
    table = head.landmark_positions()
    row = {int(i): k for k, i in enumerate(head.landmarks.ids)}
    common = [k for k, i in enumerate(found.ids) if i < 468 and int(i) in row]
    d = np.linalg.norm(pose.inverse().apply(found.positions[common])
                       - table[[row[int(found.ids[k])] for k in common]], axis=1)
    assert np.median(d) < 0.1 * found.interocular / pose.scale


@needs_mediapipe
def test_detect_mesh_fuses_a_face_that_no_view_is_sure_of(head, rng):
    """A face whose frame is found at the sweep's threshold but that no view around it scores
    at min_confidence (a stylised sculpt, a worn bust; here: a threshold above what any render
    of the head reaches): the views at the sweep's threshold are fused, flagged low_confidence,
    and the landmarks still land where the table puts them."""
    pose = _pose(rng, "turn")
    found = LM.detect_mesh(pose.apply(head.vertices), head.faces, min_confidence=0.995)
    assert found.info["low_confidence"] and found.views >= 3
    assert found.confidence < 0.995
    table = head.landmark_positions()
    row = {int(i): k for k, i in enumerate(head.landmarks.ids)}
    common = [k for k, i in enumerate(found.ids) if i < 468 and int(i) in row]
    assert len(common) > 400
    d = np.linalg.norm(pose.inverse().apply(found.positions[common])
                       - table[[row[int(found.ids[k])] for k in common]], axis=1)
    assert np.median(d) < 0.1 * found.interocular / pose.scale


@needs_mediapipe
def test_detect_mesh_sets_aside_a_frame_whose_views_show_the_face_once(head, rng, monkeypatch):
    """A face frame whose views around it show a face in one view only (a frame lifted off
    the face: Max Planck's pose 6, the reading fused from that one view upside down with its
    labels turned) gives way to the next candidate's frame, whose views show the face."""
    pose = _pose(rng, "random")
    real = lm_mesh._detect_views
    calls = []

    def first_frame_sees_one_face(*args, **kwargs):
        images, rast, found = real(*args, **kwargs)
        if not calls:  # the first frame's views: all but one of its faces missed
            keep = int(rng.integers(len(found)))
            found = [d if i == keep else None for i, d in enumerate(found)]
        calls.append(len(found))
        return images, rast, found

    monkeypatch.setattr(lm_mesh, "_detect_views", first_frame_sees_one_face)
    found = LM.detect_mesh(pose.apply(head.vertices), head.faces)
    assert len(calls) >= 2 and found.info["frames_tried"] >= 2
    assert found.views >= lm_mesh.MIN_FRAME_VIEWS and not found.info["low_confidence"]
    front = pose.inverse().apply_directions(found.front[None])[0]
    assert np.degrees(np.arccos(front @ [0, 0, 1])) < 20


@needs_mediapipe
def test_detect_mesh_on_the_face_only(head, rng):
    """A scan without the back of its head: the faces in front of the ears only."""
    v, f = head.vertices, head.faces
    keep = v[f].mean(1)[:, 2] > np.percentile(v[:, 2], 55)
    used, faces = np.unique(f[keep], return_inverse=True)
    pose = _pose(rng, "random")
    found = LM.detect_mesh(pose.apply(v[used]), faces.reshape(-1, 3))
    front = pose.inverse().apply_directions(found.front[None])[0]
    assert np.degrees(np.arccos(front @ [0, 0, 1])) < 20
    assert len(found.ids) > 400


@needs_mediapipe
def test_no_face_is_a_clear_error(rng):
    import trimesh

    s = trimesh.creation.icosphere(3)
    v = np.asarray(s.vertices) * rng.uniform(0.5, 2.0, 3)
    with pytest.raises(LM.NoFaceFound, match="no face found"):
        LM.detect_mesh(v, np.asarray(s.faces), what="blob.obj")


@needs_mediapipe
def test_builtin_table_draws_the_face_in_front_and_nothing_behind(head):
    cond = LM.condition_check(head)
    assert cond["front"]["oval_shown"] == cond["front"]["oval"]  # the whole face oval
    assert cond["back"]["drawn_pixels"] == 0
    check = LM.face_check(head, azimuths=(0.0,))
    assert check["face_found"]
    assert check["views"][0]["error_median"] < 0.03  # of the interocular distance


@needs_mediapipe
@pytest.mark.parametrize("kind", ["turn", "random"])
def test_alignment_from_detected_landmarks_recovers_the_pose(head, rng, kind):
    pose = _pose(rng, "turn" if kind == "turn" else "random")
    tv = pose.apply(head.vertices)
    target, info = fit.detect_target_landmarks(tv, head.faces)
    assert info["found"]
    rows, lm_target = fit_align._landmark_pairs(head, target)
    got, ainfo = fit.align_similarity(head.vertices, head.faces, tv, head.faces,
                                      template_landmarks=head.landmark_positions()[rows],
                                      target_landmarks=lm_target, rng=rng)
    assert ainfo["method"] == "landmarks+icp"
    truth = pose.inverse()
    assert _angle(got.rotation, truth.rotation) < 2.0
    assert got.scale == pytest.approx(truth.scale, rel=0.02)


def test_detected_landmarks_agree_by_the_face_size_not_the_pupils(head, rng, monkeypatch):
    """The views' agreement is judged against the face's size (its landmarks' RMS radius), not
    the interocular distance, which is no yardstick where the pupils lie deep under a brow (the
    ogre sculpt's pose 7: 9 landmarks within 10 % of it, no face)."""
    pose = _pose(rng, "random")
    surface = head.landmarks.ids < 468
    ids = head.landmarks.ids[surface]
    positions = pose.apply(head.landmark_positions()[surface])
    radius = fit_align.face_radius(positions)
    # pupils lifted deep under the brow, half as far apart as the face's own
    interocular = 0.5 * float(np.linalg.norm(positions[ids == 263] - positions[ids == 33]))
    spread = rng.uniform(0.4, 0.95, len(ids)) * fit_align.MAX_LANDMARK_SPREAD * radius
    spread[rng.permutation(len(ids))[: len(ids) // 4]] *= rng.uniform(1.2, 3.0)  # disagree
    found = lm_mesh.MeshLandmarks(
        ids=ids, faces=np.zeros(len(ids), np.int32), barycentric=np.full((len(ids), 3), 1 / 3),
        positions=positions, spread=spread, observations=np.full(len(ids), 9), views=11,
        views_tried=150, confidence=0.78, front=np.zeros(3), up=np.zeros(3),
        interocular=interocular, info={})
    monkeypatch.setattr(LM, "detect_mesh", lambda *a, **k: found)
    target, info = fit.detect_target_landmarks(positions, np.zeros((1, 3), np.int64))
    assert info["found"], info.get("reason")
    agree = spread <= fit_align.MAX_LANDMARK_SPREAD * radius
    np.testing.assert_array_equal(target["ids"], ids[agree])
    # the scans' yardstick before: 10 % of their interocular distance, 1.17-1.25 radii
    table = head.landmark_positions()
    pupils = [np.flatnonzero(head.landmarks.ids == i)[0] for i in (468, 473)]
    ratio = np.linalg.norm(table[pupils[0]] - table[pupils[1]]) / fit_align.face_radius(
        table[surface])
    assert 0.1 * ratio == pytest.approx(fit_align.MAX_LANDMARK_SPREAD, rel=0.2)


@needs_mediapipe
def test_fit_never_puts_the_face_on_the_back_of_the_head(head, rng):
    """A MakeHuman character of other topology (the demo's), turned and scaled at random: the
    fit detects its face, aligns by it, and the avatar's face check finds a face in front."""
    from hew.run.demo import demo_character

    pose = _pose(rng, "turn" if rng.random() < 0.5 else "random")
    ch = demo_character(head, faces=4000, frame={"scale": 1.0, "axis": [0, 1, 0],
                                                 "angle_degrees": 0.0,
                                                 "translation": [0, 0, 0]})
    tv = pose.apply(ch["vertices"])
    cfg = fit.FitConfig(steps=4, views=8, resolution=48, seed=1)
    result = fit.fit_mesh(head, tv, ch["faces"], cfg, progress=False)
    assert result.alignment_info["method"] == "landmarks+icp"
    assert result.alignment_info["landmark_detection"]["found"]
    truth = pose.inverse()
    assert _angle(result.alignment.rotation, truth.rotation) < 2.0
    assert result.history[0]["landmark"] > 0  # L_lmk on by default towards the detection
    check = LM.face_check(head, result.vertices, azimuths=(0.0,), resolution=256)
    assert check["face_found"]


@needs_mediapipe
def test_fit_falls_back_to_moments_with_a_warning_where_no_face_is_found(head, rng):
    import trimesh

    s = trimesh.creation.icosphere(3)
    v = np.asarray(s.vertices) * [0.09, 0.12, 0.1] * rng.uniform(0.8, 1.2)
    cfg = fit.FitConfig(steps=1, views=4, resolution=32)
    with pytest.warns(UserWarning, match="moments"):
        result = fit.fit_mesh(head, v, np.asarray(s.faces), cfg, progress=False)
    assert result.alignment_info["method"] == "moments+icp"
    assert not result.alignment_info["landmark_detection"]["found"]
    assert "landmark" not in result.history[0]


def test_missing_mediapipe_is_a_clear_error(monkeypatch):
    import builtins

    real = builtins.__import__

    def no_mediapipe(name, *args, **kwargs):
        if name == "mediapipe":
            raise ImportError("No module named 'mediapipe'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_mediapipe)
    monkeypatch.setattr(lm_detect, "_DETECTORS", {})
    with pytest.raises(LM.LandmarksUnavailable, match=r"pip install 'mediapipe==0\.10\.14'"):
        LM.detect_image(np.full((32, 32, 3), 0.5))


@needs_mediapipe
def test_face_check_finds_the_face_in_front_and_fails_where_it_is_behind(head, tmp_path):
    from hew.evaluate.report import evaluate_mesh, format_eval_table
    from hew.mesh.io import write_obj

    good = fit.fit_metrics(head, head.vertices)["face_check"]
    assert good["face_found"] and good["error"] < 0.15
    assert all(v["face_found"] for v in good["views"])
    # the same topology turned 180 degrees about its up axis: the front views see the back
    turned = head.vertices * [-1.0, 1.0, -1.0] + [0.0, 0.0, 2 * head.vertices[:, 2].mean()]
    path = tmp_path / "turned.obj"
    write_obj(head, path, vertices=turned)
    report = evaluate_mesh(str(path), template="makehuman")
    bad = report["template"]["face_check"]
    assert bad["face_found"] is False and bad["error"] is None
    assert "NOT found" in format_eval_table(report)


@needs_mediapipe
def test_face_check_frames_the_face_of_a_head_with_a_tall_crown(head, rng):
    """A bust's crown (Nefertiti's) made the whole avatar too tall for the face to show at a
    size the detector finds; the check frames the face's landmarks instead."""
    brow = head.landmark_positions()[:, 1].max()
    v = head.vertices.copy()
    above = v[:, 1] > brow
    v[above, 1] = brow + rng.uniform(3.5, 4.5) * (v[above, 1] - brow)
    check = LM.face_check(head, v)
    assert check["face_found"], [e["confidence"] for e in check["views"]]
    assert check["error"] < 0.15
    box = LM.face_box(head.landmarks.positions(v, head.faces))
    assert box[1, 1] - box[0, 1] < 0.6 * np.ptp(v[:, 1])  # the face, not the crown


@needs_mediapipe
def test_detection_prints_nothing_on_stderr(tmp_path):
    """MediaPipe's native graphs log their start-up (TensorFlow Lite, absl) to stderr: a quiet
    command prints what its user needs, so detection on a front render writes nothing there."""
    import subprocess
    import sys

    script = (
        "import numpy as np\n"
        "from hew import landmarks as LM\n"
        "from hew.landmarks import mesh as lm_mesh\n"
        "from hew.templates import get_template\n"
        "t = get_template('makehuman')\n"
        "cams, _ = lm_mesh._head_orbit(t.vertices, [0.0], 0.0)\n"
        "image = LM.render_shaded(t.vertices, t.faces, cams, 256)[0][0]\n"
        "print(LM.detect_image(image).confidence > 0.6)\n")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "True"
    assert run.stderr == "", run.stderr


def _turn_about(points: np.ndarray, degrees: float, rng) -> np.ndarray:
    """``points`` [N, 3] turned by ``degrees`` about a random axis through their centroid."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    rot = Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()
    mu = points.mean(0)
    return (points - mu) @ rot.T + mu


@needs_mediapipe
def test_surface_refinement_corrects_a_misread_landmark_similarity(head, rng):
    """Landmarks read with doubt (the ogre sculpt: its similarities 6-21 degrees apart across
    poses) mislead the landmark alignment by as much; refined by the surfaces, and accepted by
    the face and symmetry checks, the pose is recovered."""
    pose = _pose(rng, "random")
    tv = pose.apply(head.vertices)
    lt = head.landmark_positions()[head.landmarks.ids < 468]
    # a reading turned as a whole, with scatter of 3 % of the head height per landmark
    height = float(np.ptp(head.vertices[:, 1]))
    scatter = rng.normal(scale=0.03 * height, size=lt.shape)
    misread = pose.apply(_turn_about(lt, rng.uniform(10.0, 15.0), rng) + scatter)
    center = fit.loop._mirror_center(head)
    truth = pose.inverse()
    kwargs = dict(template_landmarks=lt, target_landmarks=misread, rng=rng,
                  mirror_center=center)
    plain, _ = fit.align_similarity(head.vertices, head.faces, tv, head.faces, **kwargs)
    assert _angle(plain.rotation, truth.rotation) > 5.0  # the landmarks lead it astray
    got, info = fit.align_similarity(head.vertices, head.faces, tv, head.faces,
                                     surface_refine=True, **kwargs)
    assert info["method"] == "landmarks+icp+surface", info["surface_refine"]
    refine = info["surface_refine"]
    assert refine["face"]["found"] and refine["face"]["upright"]
    assert refine["asymmetry"][1] < refine["asymmetry"][0]
    assert _angle(got.rotation, truth.rotation) < 1.0
    assert got.scale == pytest.approx(truth.scale, rel=0.01)


@needs_mediapipe
def test_surface_refinement_is_refused_where_it_turns_too_far(head, rng):
    """A surface refinement that turns the landmark similarity by more than MAX_SURFACE_TURN
    has found another basin (a bust's shoulders), not corrected the reading: it is refused."""
    pose = _pose(rng, "random")
    tv = pose.apply(head.vertices)
    lt = head.landmark_positions()[head.landmarks.ids < 468]
    turn = fit_align.MAX_SURFACE_TURN + rng.uniform(8.0, 15.0)
    misread = pose.apply(_turn_about(lt, turn, rng))
    got, info = fit.align_similarity(head.vertices, head.faces, tv, head.faces,
                                     template_landmarks=lt, target_landmarks=misread, rng=rng,
                                     surface_refine=True)
    refine = info["surface_refine"]
    assert info["method"] == "landmarks+icp"
    assert not refine["accepted"] and refine["turn_deg"] > fit_align.MAX_SURFACE_TURN
    assert "turned" in refine["why"]


@needs_mediapipe
def test_front_view_face_tells_a_face_turned_upside_down_from_an_upright_one(head, rng):
    """MediaPipe reads a face upside down as upright with its labels turned, so the labels'
    order alone passes it; the detector's scores over the image's quarter turns do not."""
    c = head.landmark_positions().mean(0)
    a = np.radians(rng.uniform(150.0, 210.0))
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    upright = LM.front_view_face(head.vertices, head.faces)
    assert upright["upright"] and int(np.argmax(upright["turn_scores"])) == 0
    turned = LM.front_view_face((head.vertices - c) @ turn.T + c, head.faces, frame=head.vertices)
    assert not turned["upright"] and int(np.argmax(turned["turn_scores"])) != 0


@needs_mediapipe
def test_a_reading_with_a_wrong_roll_is_read_again_where_the_face_shows(head, rng, monkeypatch):
    """A doubtful reading whose labels are turned about the face's axis (MediaPipe reads a
    face upside down as upright: Max Planck's pose 6, the ogre's 14) puts the face upside down
    or askew; its alignment shows no upright face from the template's front, so the
    alignment is found where one shows and the landmarks are read again from there."""
    pose = _pose(rng, "random")
    tv = pose.apply(head.vertices)
    surface = head.landmarks.ids < 468
    table = head.landmark_positions()[surface]
    angle = rng.uniform(90.0, 270.0)  # rolls the detector tells from upright (not 60)
    c, a = table.mean(0), np.radians(angle)
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    misread = {"ids": head.landmarks.ids[surface],
               "positions": pose.apply((table - c) @ turn.T + c)}
    doubtful = {"found": True, "landmarks": int(surface.sum()), "low_confidence": True,
                "depth_agreement": False}
    monkeypatch.setattr(fit.loop, "detect_target_landmarks", lambda v, f: (misread, doubtful))
    truth = pose.inverse()
    got, info, rows, lm_target, det = fit.align_target_mesh(head, tv, head.faces)
    assert not info["upright_check"]["ok"]  # the misread similarity: no upright face in front
    assert info["second_reading"]["from"] and info["method"].endswith("+reread"), info
    assert _angle(got.rotation, truth.rotation) < 2.0
    # the landmarks read again lie where the table puts them
    d = np.linalg.norm(got.apply(lm_target) - head.landmark_positions()[rows], axis=1)
    assert np.median(d) < 0.02 * np.ptp(head.vertices[:, 1])


@needs_mediapipe
def test_a_turned_face_no_reading_rights_keeps_the_upright_surface_alignment(head, rng,
                                                                          monkeypatch):
    """Where the reading's alignment shows the face turned and the landmarks read again from
    an upright candidate do not align upright either (the ogre sculpt's pose 17), the upright
    candidate (the half turn or moments + ICP, both refined by the surfaces) is kept without
    landmarks rather than the turned face."""
    pose = _pose(rng, "random")
    tv = pose.apply(head.vertices)
    surface = head.landmarks.ids < 468
    table = head.landmark_positions()[surface]
    # a roll the half turn does not right (it leaves it 30-80 degrees off)
    c, a = table.mean(0), np.radians(rng.uniform(100.0, 150.0))
    turn = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    misread = {"ids": head.landmarks.ids[surface],
               "positions": pose.apply((table - c) @ turn.T + c)}
    doubtful = {"found": True, "landmarks": int(surface.sum()), "low_confidence": True,
                "depth_agreement": False}
    truth = pose.inverse()
    # every reading is the misread one; "upright" where the alignment is within 10 degrees
    monkeypatch.setattr(fit.loop, "detect_target_landmarks", lambda v, f: (misread, doubtful))
    monkeypatch.setattr(fit_align, "detect_target_landmarks",
                        lambda v, f, front=None, up=None: (misread, doubtful))

    def reads_upright(template, v, f, alignment):
        ok = _angle(alignment.rotation, truth.rotation) < 10.0
        return {"ok": ok, "found": True, "upright": ok, "confidence": 0.9, "views_found": 3}

    monkeypatch.setattr(fit_align, "reads_upright", reads_upright)
    got, info, rows, lm_target, det = fit.align_target_mesh(head, tv, head.faces)
    assert info["method"].endswith("+upright"), info.get("second_reading")
    assert info["second_reading"]["landmarks"] == "dropped"
    assert rows is None and lm_target is None and not det["found"]
    assert _angle(got.rotation, truth.rotation) < 10.0


@needs_mediapipe
def test_no_face_found_is_read_again_from_the_surfaces_alignment(head, rng, monkeypatch):
    """Where the first reading finds no face (Igea's pose 13: its frame 55 degrees off the
    face, its views' readings apart), the surfaces' alignment that shows an upright face gives
    the face's front and up, and the landmarks read from there place the face."""
    pose = _pose(rng, "turn")
    tv = pose.apply(head.vertices)
    none = {"found": False, "reason": "target: only 15 of the 478 detected landmarks agree"}
    monkeypatch.setattr(fit.loop, "detect_target_landmarks", lambda v, f: (None, none))
    got, info, rows, lm_target, det = fit.align_target_mesh(head, tv, head.faces)
    assert info["upright_check"]["ok"] and info["method"] == "landmarks+icp+reread", info
    assert det["found"] and len(rows) > 400
    assert _angle(got.rotation, pose.inverse().rotation) < 2.0


def test_doubtful_detections_are_the_ones_refined_by_the_surface():
    assert fit.loop.doubtful_detection({"found": True, "low_confidence": True,
                                        "depth_agreement": True})
    assert fit.loop.doubtful_detection({"found": True, "low_confidence": False,
                                        "depth_agreement": False})
    assert not fit.loop.doubtful_detection({"found": True, "low_confidence": False,
                                            "depth_agreement": True})
    assert not fit.loop.doubtful_detection({"found": False})
    assert not fit.loop.doubtful_detection(None)


def test_mirror_partners_pair_the_table_across_the_midline(head):
    surface = head.landmarks.ids < 468
    ids, pos = head.landmarks.ids[surface], head.landmark_positions()[surface]
    center = fit.loop._mirror_center(head)
    partners = LM.mirror_partners(ids, pos, center)
    assert len(partners) >= 450
    assert all(partners[partners[i]] == i for i in partners)  # an involution
    assert partners[lm_detect.RIGHT_EYE_OUTER] == lm_detect.LEFT_EYE_OUTER
    assert partners[lm_detect.CHIN] == lm_detect.CHIN
    row = {int(i): r for r, i in enumerate(ids)}
    a = np.array([row[i] for i in partners])
    b = np.array([row[partners[i]] for i in partners])
    mirrored = pos[b] * [-1.0, 1.0, 1.0] + [2.0 * center, 0.0, 0.0]
    height = float(np.ptp(head.vertices[:, 1]))
    assert np.median(np.linalg.norm(pos[a] - mirrored, axis=1)) < 0.005 * height


def test_symmetrizing_detected_landmarks_halves_their_scatter_on_a_symmetric_face(head, rng):
    """Independent scatter on the two sides of a symmetric face: the mean of each landmark and
    its partner's reflection lies about 1/sqrt(2) as far from the truth; on a face made
    asymmetric the landmarks are left as detected."""
    pose = _pose(rng, "random")
    surface = head.landmarks.ids < 468
    ids, truth = head.landmarks.ids[surface], head.landmark_positions()[surface]
    partners = LM.mirror_partners(ids, truth, fit.loop._mirror_center(head))
    height = float(np.ptp(head.vertices[:, 1]))
    _, _, noisy = closest_points(
        truth + rng.normal(scale=0.01 * height, size=truth.shape), head.vertices, head.faces)
    tv = pose.apply(head.vertices)
    got, info = LM.symmetrize_landmarks(ids, pose.apply(noisy), partners, tv, head.faces)
    assert info["symmetrized"] and info["asymmetry"] < 0.01
    before = np.linalg.norm(noisy - truth, axis=1).mean()
    after = np.linalg.norm(pose.inverse().apply(got) - truth, axis=1).mean()
    assert after < 0.85 * before
    # one side of the face pushed forward: the surface is no longer symmetric
    bent = head.vertices.copy()
    side = bent[:, 0] > fit.loop._mirror_center(head)
    bent[side, 2] += rng.uniform(0.03, 0.05) * height
    bent_truth = head.landmark_positions(bent)[surface]
    kept, info = LM.symmetrize_landmarks(ids, bent_truth, partners, bent, head.faces)
    assert not info["symmetrized"] and info["asymmetry"] > lm_mesh.MAX_LANDMARK_ASYMMETRY
    assert np.array_equal(kept, bent_truth)
