"""hew animate: curves files read back exactly, clear errors for bad ones, the GLB animation
read back (weights, times, head rotation; the Khronos validator), renders where the shape
moves, and the command's outputs."""

import json
import os

import numpy as np
import pytest
import torch

from hew import animate as anim
from hew.mesh import io as hio
from hew.templates import get_template
from hew.templates.makehuman import ARKIT_BLENDSHAPES

# The order Live Link Face writes its columns in (its export's header), after Timecode and
# BlendShapeCount: the 52 shapes, then head and eye angles.
LIVE_LINK_SHAPES = [
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight",
    "EyeLookOutRight", "EyeLookUpRight", "EyeSquintRight", "EyeWideRight", "JawForward",
    "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel", "MouthPucker", "MouthRight",
    "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
    "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft",
    "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft",
    "MouthUpperUpRight", "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft",
    "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft", "CheekSquintRight", "NoseSneerLeft",
    "NoseSneerRight", "TongueOut",
]  # fmt: skip
LIVE_LINK_ANGLES = ["HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch",
                    "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll"]


def _random_curves(rng, frames: int = 12, fps: float = 30.0, head: bool = True) -> anim.Curves:
    w = rng.uniform(0.0, 1.0, size=(frames, len(ARKIT_BLENDSHAPES)))
    angles = rng.uniform(-0.4, 0.4, size=(frames, 3)) if head else None
    return anim.Curves(w, np.arange(frames) / fps, fps, angles)


def _live_link_csv(path, rng, frames: int, start=(14, 3, 27, 17), rate: int = 30):
    """A Live Link Face export: timecodes from ``start`` (h, m, s, frame) at ``rate``, random
    weights and angles (normalised, -1..1 for -180..180 degrees, as the app writes them).
    Returns (weights [T, 52] in ARKIT_BLENDSHAPES order, head [T, 3] radians)."""
    cells = rng.uniform(0.0, 1.0, size=(frames, 52))
    angles = rng.uniform(-0.5, 0.5, size=(frames, 9))
    h, m, s, f = start
    lines = [",".join(["Timecode", "BlendShapeCount", *LIVE_LINK_SHAPES, *LIVE_LINK_ANGLES])]
    for k in range(frames):
        n = f + k
        sec = h * 3600 + m * 60 + s + n // rate
        tc = f"{sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}:{n % rate:02d}.000"
        values = [repr(float(x)) for x in (*cells[k], *angles[k])]
        lines.append(",".join([tc, "61", *values]))
    path.write_text("\n".join(lines) + "\n")
    order = [LIVE_LINK_SHAPES.index(n[0].upper() + n[1:]) for n in ARKIT_BLENDSHAPES]
    return cells[:, order], angles[:, :3] * np.pi


@pytest.mark.parametrize("suffix", [".csv", ".json"])
def test_plain_curves_round_trip_exactly(tmp_path, rng, suffix):
    curves = _random_curves(rng, frames=17)
    path = tmp_path / f"w{suffix}"
    (anim.write_weights_csv if suffix == ".csv" else anim.write_weights_json)(curves, path)
    back = anim.read_curves(path)
    assert np.array_equal(back.weights, curves.weights)
    assert np.array_equal(back.times, curves.times)
    assert np.array_equal(back.head, curves.head)
    assert back.fps == 30.0 and back.warnings == []
    # without head angles, and at a frame rate given on the command line
    bare = _random_curves(rng, frames=5, head=False)
    anim.write_weights_csv(bare, tmp_path / "bare.csv")
    again = anim.read_curves(tmp_path / "bare.csv", fps=24)
    assert again.head is None and np.array_equal(again.weights, bare.weights)
    assert np.array_equal(again.times, np.arange(5) / 24.0) and again.fps == 24


def test_live_link_csv_reads_names_timecodes_and_head(tmp_path, rng):
    path = tmp_path / "take.csv"
    weights, head = _live_link_csv(path, rng, frames=45)  # crosses two seconds at 30 fps
    curves = anim.read_curves(path)
    assert np.array_equal(curves.weights, weights)
    assert np.array_equal(curves.head, head)
    assert curves.fps == 30.0
    assert np.allclose(curves.times, np.arange(45) / 30.0, atol=1e-9, rtol=0)
    # a 60 fps take: the rate comes from the frame numbers
    _live_link_csv(path, rng, frames=70, start=(0, 0, 5, 50), rate=60)
    assert anim.read_curves(path).fps == 60.0


def test_live_link_angles_are_normalised_half_turns(tmp_path):
    """Live Link Face writes head and eye angles as degrees / 180 (Epic's ARKit face support:
    -1..1 for -180..180 degrees): a row of known values reads as those angles in radians; a
    plain CSV's angles stay radians."""
    names = [*LIVE_LINK_SHAPES, *LIVE_LINK_ANGLES]
    known = {"JawOpen": 0.25, "HeadYaw": 0.1, "HeadPitch": -0.05, "HeadRoll": 1 / 36,
             "LeftEyeYaw": 0.125, "LeftEyePitch": -1 / 12, "LeftEyeRoll": 0.3,
             "RightEyeYaw": -0.125, "RightEyePitch": 1 / 18}
    rows = ["Timecode,BlendShapeCount," + ",".join(names)]
    for tc in ("00:00:00:28.000", "00:00:00:29.000", "00:00:01:00.000"):
        rows.append(f"{tc},61," + ",".join(repr(known.get(n, 0.0)) for n in names))
    path = tmp_path / "take.csv"
    path.write_text("\n".join(rows) + "\n")
    curves = anim.read_curves(path)
    degrees = np.degrees(curves.head[0])
    assert np.allclose(degrees, [18.0, -9.0, 5.0], atol=1e-9)  # yaw, pitch, roll
    # leftEyeYaw, leftEyePitch, rightEyeYaw, rightEyePitch (the rolls are not read)
    assert np.allclose(np.degrees(curves.eyes[0]), [22.5, -15.0, -22.5, 10.0], atol=1e-9)
    assert curves.weights[0, ARKIT_BLENDSHAPES.index("jawOpen")] == 0.25
    plain = tmp_path / "plain.csv"
    plain.write_text("time,jawOpen,headYaw,leftEyeYaw\n0,0.5,0.1,0.2\n0.1,0.5,0.1,0.2\n")
    back = anim.read_curves(plain)
    assert back.head[0, 0] == 0.1 and back.eyes[0, 0] == 0.2


@pytest.mark.parametrize("case", ["unknown name", "plain name capitalised", "not a number",
                                  "not finite", "short take", "bad timecode", "no times",
                                  "json unknown", "json not a number", "time goes back"])
def test_bad_curves_files_name_file_line_and_column(tmp_path, rng, case):
    path = tmp_path / ("c.json" if case.startswith("json") else "c.csv")
    live = tmp_path / "live.csv"
    _live_link_csv(live, rng, frames=40)
    lines = live.read_text().splitlines()
    jaw = lines[0].split(",").index("JawOpen")
    fps = None
    if case == "unknown name":
        lines[0] = lines[0].replace("JawOpen", "JawOpenn")
        message = rf":1: column {jaw + 1}: unknown name 'JawOpenn'"
    elif case == "plain name capitalised":
        lines = ["time,JawOpen", "0,0.5", "0.1,0.2"]
        message = r":1: column 2: unknown name 'JawOpen'; did you mean jawOpen\?"
    elif case in ("not a number", "not finite"):
        cells = lines[3].split(",")
        cells[jaw] = "abc" if case == "not a number" else "nan"
        lines[3] = ",".join(cells)
        message = rf":4: column {jaw + 1} \(JawOpen\): '{cells[jaw]}' is not a finite number"
    elif case == "short take":
        lines = lines[:5]  # 14:03:27:17 .. 21: never crosses a second
        message = "never crosses a second.*pass --fps"
    elif case == "bad timecode":
        lines[2] = "14:03:27," + lines[2].split(",", 1)[1]
        message = r":3: column Timecode: '14:03:27' is not a timecode"
    elif case == "no times":
        lines = ["jawOpen,browInnerUp", "0.5,0.1", "0.2,0.3"]
        message = "gives no times: pass --fps"
    elif case == "time goes back":
        lines = ["time,jawOpen", "0,0.5", "0.1,0.2", "0.05,0.3"]
        message = "line 4: the time does not increase"
    if case.startswith("json"):
        bad = {"jawOpn": 0.3} if case == "json unknown" else {"jawOpen": "0.3"}
        path.write_text(json.dumps({"fps": 30, "frames": [{"jawOpen": 0.1}, bad]}))
        message = (r"frames\[1\]\.jawOpn: unknown name" if case == "json unknown"
                   else r"frames\[1\]\.jawOpen: '0.3' is not a number")
    else:
        path.write_text("\n".join(lines) + "\n")
    with pytest.raises(anim.AnimateError, match=str(path).replace(".", r"\.") + ".*" + message):
        anim.read_curves(path, fps=fps)


def test_out_of_range_weights_are_clamped_with_one_warning(tmp_path, rng):
    curves = _random_curves(rng, frames=6, head=False)
    w = curves.weights.copy()
    w[2, 5], w[4, 7] = 1.25, -0.5
    anim.write_weights_csv(anim.Curves(w, curves.times, 30.0), tmp_path / "c.csv")
    back = anim.read_curves(tmp_path / "c.csv")
    assert np.array_equal(back.weights, np.clip(w, 0, 1))
    assert len(back.warnings) == 1
    assert "2 weights outside 0..1 (from -0.5 to 1.25; the first at line 4, column 7 " \
           f"({ARKIT_BLENDSHAPES[5]})" in back.warnings[0]


@pytest.fixture(scope="module")
def template_glb(tmp_path_factory):
    path = tmp_path_factory.mktemp("template") / "makehuman.glb"
    hio.write_glb(get_template("makehuman"), path)
    return path


def test_glb_template_reads_back_what_write_glb_wrote(template_glb):
    t = get_template("makehuman")
    back = hio.read_glb_template(template_glb)
    assert np.array_equal(back.faces, t.faces)
    assert np.allclose(back.vertices, t.vertices, atol=1e-6, rtol=0)
    assert np.allclose(back.uv[back.uv_faces], t.uv[t.uv_faces], atol=1e-6, rtol=0)
    assert list(back.blendshapes) == list(t.blendshapes)
    for name, offsets in t.blendshapes.items():
        assert np.allclose(back.blendshapes[name], offsets, atol=1e-7, rtol=0), name
    assert back.skin.joint_names == t.skin.joint_names
    assert np.array_equal(back.skin.parents, t.skin.parents)
    assert np.allclose(back.skin.joint_positions, t.skin.joint_positions, atol=1e-7)
    assert np.array_equal(back.material.texture, t.material.texture)


def _check_validator(paths):
    """Run the Khronos validator on ``paths`` when installed (tests/gltf_validator.py finds it);
    with HEW_GLTF_VALIDATOR_PATH set, it must be found."""
    from gltf_validator import validate, validator

    if validator() is None:
        assert not os.environ.get("HEW_GLTF_VALIDATOR_PATH"), "HEW_GLTF_VALIDATOR_PATH is set " \
            "but node or gltf-validator was not found there"
        return None
    reports, run = validate(paths)
    assert len(reports) == len(paths), run.stdout + run.stderr
    for r in reports:
        assert r["errors"] == 0, r
    return reports


def test_animation_glb_holds_weights_times_and_head_rotation(tmp_path, rng, template_glb):
    curves = _random_curves(rng, frames=9)
    curves.times = np.cumsum(rng.uniform(0.02, 0.05, size=9)) - 0.02  # uneven keys kept as is
    curves.times -= curves.times[0]
    m = anim.animate(template_glb, curves, tmp_path / "run", video=False)
    assert m["files"] == ["animation.glb", "weights.csv"]
    assert (tmp_path / "run" / "metrics.json").exists()
    gltf, blob = hio.read_glb(tmp_path / "run" / "animation.glb")
    acc = lambda i: hio.glb_accessor(gltf, blob, i)  # noqa: E731
    (animation,) = gltf["animations"]
    names = gltf["meshes"][0]["extras"]["targetNames"]
    by_path = {}  # the first of each: the head's rotation comes before the eyes' and jaw's
    for c in animation["channels"]:
        by_path.setdefault(c["target"]["path"], c)
    weights = animation["samplers"][by_path["weights"]["sampler"]]
    assert by_path["weights"]["target"]["node"] == 0 and gltf["nodes"][0]["mesh"] == 0
    assert np.array_equal(acc(weights["input"])[:, 0], curves.times.astype(np.float32))
    got = acc(weights["output"]).reshape(9, len(names))
    expect = curves.weights[:, [ARKIT_BLENDSHAPES.index(n) for n in names]]
    assert np.array_equal(got, expect.astype(np.float32))
    rotation = animation["samplers"][by_path["rotation"]["sampler"]]
    assert gltf["nodes"][by_path["rotation"]["target"]["node"]]["name"] == "head"
    assert np.array_equal(acc(rotation["input"])[:, 0], curves.times.astype(np.float32))
    q = acc(rotation["output"]).astype(np.float64)
    assert np.allclose(q, anim.head_quaternions(curves.head), atol=1e-7, rtol=0)
    # the quaternion turns as the renders do: R_y(yaw) R_x(pitch) R_z(roll)
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = curves.head[3]
    expect_r = Rotation.from_euler("YXZ", [yaw, pitch, roll])  # intrinsic y, then x, then z
    assert np.allclose(Rotation.from_quat(q[3]).as_matrix(), expect_r.as_matrix(), atol=1e-6)
    assert np.array_equal(anim.read_curves(tmp_path / "run" / "weights.csv").weights,
                          curves.weights)
    import trimesh  # an independent reader opens it

    scene = trimesh.load(tmp_path / "run" / "animation.glb")
    assert len(next(iter(scene.geometry.values())).faces) == len(get_template("makehuman").faces)
    _check_validator([tmp_path / "run" / "animation.glb"])


def test_rendered_jaw_open_differs_from_neutral_where_the_chin_is(template_glb):
    from hew.run.outputs import framing_cameras

    avatar = anim.load_avatar_glb(template_glb)
    w = np.zeros((2, 52))
    w[1, ARKIT_BLENDSHAPES.index("jawOpen")] = 1.0
    curves = anim.Curves(w, [0.0, 0.1], 10.0)
    neutral, open_ = list(anim.render_frames(avatar, curves, resolution=128, azimuth=0.0))
    changed = np.abs(neutral.astype(int) - open_.astype(int)).max(-1) > 8
    assert changed.sum() > 100
    # where the jaw's vertices project, before and after (those jawOpen moves by over 2 % of
    # its most)
    jaw = avatar.blendshapes["jawOpen"]
    moving = np.linalg.norm(jaw, axis=1) > 0.02 * np.linalg.norm(jaw, axis=1).max()
    points = np.concatenate([avatar.vertices[moving], (avatar.vertices + jaw)[moving]])
    cams = framing_cameras(avatar.vertices, [0.0])
    xy = cams.project(torch.as_tensor(points, dtype=torch.float32), 128, 128)[0].numpy()
    lo, hi = np.floor(xy.min(0)) - 2, np.ceil(xy.max(0)) + 2
    rows, cols = np.nonzero(changed)
    inside = (cols >= lo[0]) & (cols <= hi[0]) & (rows >= lo[1]) & (rows <= hi[1])
    assert inside.mean() > 0.99, inside.mean()
    # and the change lies on the lower face: below the projected nose tip (landmark 1)
    head = get_template("makehuman")
    nose = cams.project(torch.as_tensor(head.landmark_positions()[[head.landmarks.index(1)]],
                                        dtype=torch.float32), 128, 128)[0, 0].numpy()
    assert np.median(rows) > nose[1]


def test_cli_animate_writes_every_output(tmp_path, rng, template_glb, capsys):
    import imageio_ffmpeg
    from PIL import Image

    from hew.cli import main

    take = tmp_path / "take.csv"
    _live_link_csv(take, rng, frames=14, start=(0, 0, 0, 20))
    out = tmp_path / "anim"
    argv = ["animate", str(template_glb), "--curves", str(take), "--out", str(out),
            "--resolution", "64", "--quiet"]
    assert main(argv) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["animation.gif", "animation.glb", "animation.mp4", "hew_run.json",
                     "metrics.json", "weights.csv"]
    reader = imageio_ffmpeg.read_frames(str(out / "animation.mp4"))
    meta = next(reader)
    assert meta["size"] == (64, 64) and meta["fps"] == 30.0
    assert sum(1 for _ in reader) == 14
    assert Image.open(out / "animation.gif").n_frames == 14
    assert json.loads((out / "metrics.json").read_text())["video_frames"] == 14
    assert main(argv) == 1  # a finished animation is not replaced without --force
    assert "already holds a finished animation; pass --force" in capsys.readouterr().err
    assert main([*argv, "--force", "--no-video"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["animation.glb", "hew_run.json",
                                                     "metrics.json", "weights.csv"]
    _check_validator([out / "animation.glb"])


def test_eye_angles_are_read_round_trip_and_turn_the_eyes(tmp_path, rng, template_glb):
    """Live Link's eye yaw / pitch columns are read (roll ignored), a plain CSV keeps them
    exactly, and the animation turns the eye nodes by them (the eyeLook weights then only move
    the lids)."""
    import csv

    from scipy.spatial.transform import Rotation

    from hew.templates.accessories import accessory_rotations

    _live_link_csv(tmp_path / "take.csv", rng, frames=20)
    rows = list(csv.reader(open(tmp_path / "take.csv")))
    cols = [rows[0].index(n) for n in ("LeftEyeYaw", "LeftEyePitch", "RightEyeYaw",
                                       "RightEyePitch")]
    expect = np.array([[float(r[c]) for c in cols] for r in rows[1:]]) * np.pi
    curves = anim.read_curves(tmp_path / "take.csv")
    assert np.array_equal(curves.eyes, expect)
    anim.write_weights_csv(curves, tmp_path / "plain.csv")
    back = anim.read_curves(tmp_path / "plain.csv")
    assert np.array_equal(back.eyes, curves.eyes) and np.array_equal(back.head, curves.head)

    anim.animate(template_glb, curves, tmp_path / "run", video=False)
    gltf, blob = hio.read_glb(tmp_path / "run" / "animation.glb")
    nodes = gltf["nodes"]
    (animation,) = gltf["animations"]
    avatar = hio.read_glb_template(template_glb)
    for channel in animation["channels"]:
        name = nodes[channel["target"]["node"]].get("name")
        if name not in ("eye_L", "eye_R"):
            continue
        q = hio.glb_accessor(gltf, blob, animation["samplers"][channel["sampler"]]["output"])
        k = [a.name for a in avatar.accessories].index(name)
        for t in range(len(curves.times)):
            weights = dict(zip(ARKIT_BLENDSHAPES, curves.weights[t], strict=True))
            want = accessory_rotations(avatar.accessories, weights, curves.eyes[t])[k]
            assert np.allclose(Rotation.from_quat(q[t]).as_matrix(), want, atol=1e-6)
            # yaw about the eye's up axis: the left eye's yaw alone sets its rotation's y part
            side = 0 if name == "eye_L" else 2
            assert np.allclose(Rotation.from_matrix(want).as_euler("YXZ")[:2],
                               curves.eyes[t, side:side + 2], atol=1e-9)
