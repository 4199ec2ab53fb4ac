"""Eyes, teeth and tongue of the built-in head: sizes, sockets, following the avatar, eyeLook
and jawOpen, the GLB node tree, and a render that shows the eye whites."""

import math

import numpy as np
import pytest
from gltf_validator import needs_validator, validate

from hew.templates import TemplateError, get_template
from hew.templates.accessories import (
    ACCESSORY_COLOURS,
    EYE_LOOK_DEGREES,
    accessory_rotations,
    fit_sphere,
    place_accessories,
    pose_accessories,
)

NAMES = ["eye_L", "eye_R", "teeth_upper", "teeth_lower", "tongue"]


def _by_name(accessories) -> dict:
    return {a.name: a for a in accessories}


def _pupil_direction(acc, vertices: np.ndarray) -> np.ndarray:
    """Unit direction from the eye centre to the pupil's centre (the pupil-coloured vertices)."""
    pupil = np.all(np.isclose(acc.colors, ACCESSORY_COLOURS["pupil"]), axis=1)
    d = vertices[pupil].mean(0) - acc.pivot
    return d / np.linalg.norm(d)


def _similarity(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    return float(rng.uniform(0.5, 2.0)), q, rng.normal(size=3)


def test_accessories_load_with_sane_sizes_and_colours(makehuman):
    t = makehuman
    acc = _by_name(t.accessories)
    assert list(acc) == NAMES
    head_width = float(np.ptp(t.vertices[:, 0]))
    for side in ("eye_L", "eye_R"):
        centre, radius = fit_sphere(acc[side].vertices)
        assert np.allclose(centre, acc[side].pivot, atol=1e-9)
        # 11.93 mm (a human eye's ~12 mm), 6.8 % of the head's width (12 mm of ~15-18 cm)
        assert 0.011 < radius < 0.013
        assert 0.06 < radius / head_width < 0.085
        colours = {tuple(c) for c in np.round(acc[side].colors, 6)}
        assert colours == {tuple(np.round(ACCESSORY_COLOURS[k], 6))
                           for k in ("sclera", "iris", "pupil")}
        # at rest the pupil looks forward (+z)
        assert _pupil_direction(acc[side], acc[side].vertices) @ [0, 0, 1] > 0.999
        # not part of the head mesh, and no head vertex (the lid margins) inside the eyeball
        assert np.linalg.norm(t.vertices - centre, axis=1).min() > radius
    distance = np.linalg.norm(acc["eye_L"].pivot - acc["eye_R"].pivot)
    assert 0.055 < distance < 0.07  # interpupillary distance ~ 6.3 cm
    assert acc["eye_L"].pivot[0] > 0 > acc["eye_R"].pivot[0]  # left eye on the subject's left
    for name in ("teeth_upper", "teeth_lower"):
        assert 0.04 < np.ptp(acc[name].vertices[:, 0]) < 0.07  # the dental arch's width
        assert np.allclose(acc[name].colors, ACCESSORY_COLOURS["teeth"])
    tongue = acc["tongue"].colors[0]
    assert tongue[0] > tongue[1] + 0.2  # pink
    assert [a.driver for a in t.accessories] == ["eye_left", "eye_right", "", "jaw", "jaw"]


def test_accessories_sit_inside_their_sockets(makehuman):
    from scipy.spatial import ConvexHull

    t = makehuman
    hull = ConvexHull(t.vertices)
    lids = np.unique(t.faces[t.part_mask("eyes")])
    rim = np.intersect1d(lids, np.unique(t.faces[t.part_mask("eye_sockets")]))
    for acc in t.accessories:
        outside = (acc.vertices @ hull.equations[:, :3].T + hull.equations[:, 3]).max(1)
        assert outside.max() < 0.5e-3, acc.name  # inside the head's hull
    for acc in t.accessories[:2]:
        side = lids[np.sign(t.vertices[lids, 0]) == np.sign(acc.pivot[0])]
        # every eye vertex behind the front of its eyelids (the eye does not poke through)
        assert acc.vertices[:, 2].max() < t.vertices[side, 2].max()
        # the lids rest on the eye: the lid margins lie 0.1 to 3 mm outside the eyeball
        radius = np.linalg.norm(acc.vertices - acc.pivot, axis=1).max()
        margin = rim[np.sign(t.vertices[rim, 0]) == np.sign(acc.pivot[0])]
        gap = np.linalg.norm(t.vertices[margin] - acc.pivot, axis=1) - radius
        assert 0.1e-3 < gap.min() < 0.5e-3 and gap.max() < 3e-3


def test_npz_keeps_the_accessories(makehuman, tmp_path):
    from hew.templates import HeadTemplate

    makehuman.save_npz(tmp_path / "t.npz")
    back = HeadTemplate.load_npz(tmp_path / "t.npz")
    assert [a.name for a in back.accessories] == NAMES
    for a, b in zip(makehuman.accessories, back.accessories, strict=True):
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
        assert np.array_equal(a.anchors, b.anchors) and a.driver == b.driver
        assert np.array_equal(a.frame, b.frame) and a.angle_per_weight == b.angle_per_weight


def test_accessories_follow_a_similarity_exactly(makehuman, rng):
    t = makehuman
    s, r, shift = _similarity(rng)
    moved = s * t.vertices @ r.T + shift
    shapes = {k: s * off @ r.T for k, off in t.blendshapes.items()}  # offsets turn with the head
    avatar = t.with_vertices(moved, blendshapes=shapes)
    w = {"jawOpen": float(rng.uniform(0.3, 1.0)), "eyeLookUpLeft": float(rng.uniform(0.3, 1.0))}
    for a, b, pa, pb in zip(t.accessories, avatar.accessories, pose_accessories(t.accessories, w),
                            pose_accessories(avatar.accessories, w), strict=True):
        assert np.allclose(b.vertices, s * a.vertices @ r.T + shift, atol=1e-9), a.name
        assert np.allclose(pb, s * pa @ r.T + shift, atol=1e-7 * s), a.name


def test_accessories_follow_a_reshaped_head(makehuman, rng):
    """A head reshaped away from the face (bumps of up to 5 mm on the scalp and the back of the
    head), a little noise (0.1 mm) everywhere, then a similarity: each accessory lands within
    0.3 mm (times the scale) of where the similarity puts it, whatever the far reshaping."""
    t = makehuman
    s, r, shift = _similarity(rng)
    v = t.vertices
    centre = v.mean(0)
    far = np.flatnonzero((v[:, 2] < centre[2] - 0.05) | (v[:, 1] > v[:, 1].max() - 0.04))
    bump = np.zeros_like(v)
    for c in v[rng.choice(far, 6, replace=False)]:
        bump += 5e-3 * rng.uniform(-1, 1, size=3) * np.exp(-np.sum((v - c) ** 2, 1)
                                                          / 0.03**2)[:, None]
    noisy = v + bump + 1e-4 * rng.normal(size=v.shape)
    placed = place_accessories(t, s * noisy @ r.T + shift)
    assert np.abs(bump).max() > 2e-3
    for a, b in zip(t.accessories, placed, strict=True):
        error = np.linalg.norm(b.vertices - (s * a.vertices @ r.T + shift), axis=1).max()
        assert error < 0.3e-3 * s, (a.name, error / s)
    # a similarity fitted to the whole head instead would not do: the reshaping shifts it
    from hew.fit import umeyama

    whole = umeyama(v, s * noisy @ r.T + shift)
    eye = t.accessories[0].vertices
    assert np.linalg.norm(whole.apply(eye) - (s * eye @ r.T + shift), axis=1).max() > 0.3e-3 * s


def test_eyes_turn_by_the_mapped_angles(makehuman, rng):
    t = makehuman
    left, right = t.accessories[0], t.accessories[1]
    w = float(rng.uniform(0.2, 1.0))
    cases = [("eyeLookOutLeft", left, "out", [1, 0, 0]), ("eyeLookInLeft", left, "in", [-1, 0, 0]),
             ("eyeLookUpRight", right, "up", [0, 1, 0]),
             ("eyeLookDownRight", right, "down", [0, -1, 0])]
    for name, eye, key, towards in cases:
        posed = pose_accessories(t.accessories, {name: w})
        k = t.accessories.index(eye)
        d = _pupil_direction(eye, posed[k])
        angle = math.degrees(math.acos(np.clip(d @ [0, 0, 1], -1, 1)))
        assert angle == pytest.approx(w * EYE_LOOK_DEGREES[key], abs=1e-6), name
        assert d @ towards > 0, name
        other = posed[1 - k]  # the other eye stays
        assert np.allclose(other, t.accessories[1 - k].vertices)
    # explicit eye angles (Live Link's yaw / pitch, radians) replace the eyeLook weights
    yaw, pitch = rng.uniform(-0.4, 0.4, size=2)
    posed = pose_accessories(t.accessories, {"eyeLookOutLeft": 1.0},
                             np.array([yaw, pitch, 0.0, 0.0]))
    d = _pupil_direction(left, posed[0])
    assert np.allclose(d, [math.sin(yaw) * math.cos(pitch), -math.sin(pitch),
                           math.cos(yaw) * math.cos(pitch)], atol=1e-9)
    assert np.allclose(posed[1], right.vertices)


def test_lower_teeth_move_with_jaw_open_as_makehuman_moves_them(makehuman, rng):
    """The lower teeth turn about the hinge fitted to the head's jawOpen field; MakeHuman's own
    jawOpen target moves its lower-teeth helper, which is the truth to compare with."""
    from hew.templates.makehuman import _read_target, anny_data_dir, read_base_mesh

    t = makehuman
    data = anny_data_dir()
    base = read_base_mesh(data)
    ids = np.unique(base["quads"][base["groups"] == "helper-lower-teeth"])
    idx, off = _read_target(data / "faceunits01" / "targets" / "faceunits" / "jawOpen.target")
    offsets = np.zeros_like(base["vertices"])
    offsets[idx] = off
    w = float(rng.uniform(0.3, 1.0))
    truth = (base["vertices"][ids] + w * offsets[ids]) * 0.1
    posed = pose_accessories(t.accessories, {"jawOpen": w})
    lower, upper = posed[NAMES.index("teeth_lower")], posed[NAMES.index("teeth_upper")]
    travel = np.linalg.norm(truth - t.accessories[3].vertices, axis=1).max()
    assert travel > 0.2 * 0.03
    assert np.linalg.norm(lower - truth, axis=1).max() < 0.12 * travel
    assert np.array_equal(upper, t.accessories[2].vertices)  # the upper teeth stay
    assert not np.allclose(posed[NAMES.index("tongue")], t.accessories[4].vertices)
    # the lower teeth open downwards
    assert lower[:, 1].mean() < t.accessories[3].vertices[:, 1].mean() - 0.3 * travel


def test_glb_holds_the_accessories_and_turns_them(makehuman, tmp_path, rng):
    from scipy.spatial.transform import Rotation

    from hew.mesh.io import GlbAnimation, glb_accessor, read_glb, read_glb_template, write_glb

    t = makehuman
    names = ["jawOpen", "eyeLookOutLeft", "eyeLookDownRight"]
    frames = 4
    weights = rng.uniform(0, 1, size=(frames, len(names)))
    anim = GlbAnimation(np.arange(frames) / 10.0, names, weights,
                        np.tile([0.0, 0.0, 0.0, 1.0], (frames, 1)))
    path = write_glb(t, tmp_path / "a.glb", animation=anim)
    gltf, blob = read_glb(path)
    nodes = gltf["nodes"]
    head = next(i for i, n in enumerate(nodes) if n.get("name") == "head" and "mesh" not in n)
    children = [nodes[c]["name"] for c in nodes[head]["children"] if "mesh" in nodes[c]]
    assert children == NAMES
    channels = {nodes[c["target"]["node"]]["name"]: c for c in gltf["animations"][0]["channels"]
                if c["target"]["path"] == "rotation" and "mesh" in nodes[c["target"]["node"]]}
    assert sorted(channels) == sorted(["eye_L", "eye_R", "teeth_lower", "tongue"])
    for k in range(frames):
        want = accessory_rotations(t.accessories, dict(zip(names, weights[k], strict=True)))
        for name, channel in channels.items():
            sampler = gltf["animations"][0]["samplers"][channel["sampler"]]
            q = glb_accessor(gltf, blob, sampler["output"])[k]
            got = Rotation.from_quat(q).as_matrix()
            assert np.allclose(got, want[NAMES.index(name)], atol=1e-6), (name, k)
    back = read_glb_template(path)
    assert [a.name for a in back.accessories] == NAMES
    for a, b in zip(t.accessories, back.accessories, strict=True):
        assert np.allclose(a.vertices, b.vertices, atol=1e-6) and a.driver == b.driver
        assert np.allclose(a.colors, b.colors, atol=1e-6)
        assert np.array_equal(a.anchors, b.anchors)


def test_front_render_shows_eye_whites_and_irises(makehuman):
    import torch

    from hew.run.outputs import framing_cameras, shaded_views
    from hew.templates.accessories import display_parts

    t = makehuman
    cams = framing_cameras(t.vertices, [0.0])
    res = 256
    kwargs = {"uv": t.uv, "uv_faces": t.uv_faces, "texture": t.material.texture}
    with_eyes = shaded_views(t.vertices, t.faces, cams, res,
                             accessories=display_parts(t.accessories), **kwargs)[0]
    without = shaded_views(t.vertices, t.faces, cams, res, **kwargs)[0]
    for acc in t.accessories[:2]:
        clip = cams.clip_positions(torch.as_tensor(acc.pivot[None], dtype=torch.float32))
        ndc = (clip[0, 0, :2] / clip[0, 0, 3]).numpy()
        col, row = int((ndc[0] * 0.5 + 0.5) * res), int((0.5 - ndc[1] * 0.5) * res)
        window = (slice(row - 6, row + 7), slice(col - 12, col + 13))

        def counts(image, window=window):
            p = image[window].reshape(-1, 3)
            white = (p.min(1) > 0.5) & (p.max(1) - p.min(1) < 0.1)  # lit sclera, not skin
            blue = p[:, 2] > p[:, 0] + 0.1
            return int(white.sum()), int(blue.sum())

        white, blue = counts(with_eyes)
        assert white >= 10 and blue >= 10, (acc.name, white, blue)
        assert counts(without) == (0, 0), acc.name


def test_avatar_files_carry_the_accessories(makehuman, tmp_path, rng):
    """write_avatar: accessories.obj holds one object per accessory (the avatar.obj keeps the
    template's vertices), avatar.glb the accessories' nodes, both placed on the avatar."""
    import trimesh

    from hew.mesh.io import read_glb_template, read_obj
    from hew.run.outputs import write_avatar

    t = makehuman
    s, r, shift = _similarity(rng)
    avatar = t.with_vertices(s * t.vertices @ r.T + shift)
    written = {p.name for p in write_avatar(avatar, tmp_path)}
    assert {"accessories.obj", "accessories.mtl", "avatar.obj", "avatar.glb"} <= written
    assert len(read_obj(tmp_path / "avatar.obj")["vertices"]) == t.num_vertices
    text = (tmp_path / "accessories.obj").read_text()
    assert [line[2:] for line in text.splitlines() if line.startswith("o ")] == NAMES
    scene = trimesh.load(tmp_path / "accessories.obj", process=False)
    points = np.concatenate([g.vertices for g in scene.geometry.values()])
    expect = np.concatenate([a.vertices for a in avatar.accessories])
    assert len(np.unique(points.round(6), axis=0)) == len(np.unique(expect.round(6), axis=0))
    assert np.abs(np.sort(points, 0) - np.sort(expect, 0)).max() < 1e-6
    back = read_glb_template(tmp_path / "avatar.glb")
    for a, b in zip(avatar.accessories, back.accessories, strict=True):
        assert np.allclose(a.vertices, b.vertices, atol=1e-6 * max(s, 1.0) + 1e-5)


def test_mesh_readers_take_the_head_without_its_accessories(makehuman, tmp_path):
    """A hew GLB read as a plain mesh (a template file, ``hew eval``) is its head alone."""
    from hew.evaluate.report import _load_eval_mesh
    from hew.mesh.io import write_glb

    path = write_glb(makehuman, tmp_path / "head.glb")
    assert get_template(str(path)).num_faces == makehuman.num_faces
    assert len(_load_eval_mesh(str(path))["faces"]) == makehuman.num_faces


# ---------------------------------------------------------------------------------------------
# FLAME: its eyeballs (two closed components of its mesh) as accessories, on the synthetic
# FLAME-format file of test_templates.py


@pytest.fixture
def flame_file(tmp_path, rng):
    """A synthetic FLAME 2020-like pickle (``test_templates._synthetic_flame``) and its model."""
    from test_templates import _synthetic_flame

    blob, model, *_ = _synthetic_flame(rng, 2)
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(blob)
    return path, model


def test_flame_eyeballs_become_accessories_out_of_the_deformed_mesh(flame_file):
    path, model = flame_file
    t = get_template(path)
    v, f = model["v_template"], model["f"].astype(np.int64)
    head = 162  # the icosphere head comes first, then the two 42-vertex eyeballs
    assert t.num_vertices == head and t.validate().num_components == 1  # no eyeball to deform
    assert np.array_equal(t.source_vertex, np.arange(head))
    assert all(b.shape == (head, 3) for b in t.blendshapes.values())
    assert [a.name for a in t.accessories] == ["eye_L", "eye_R"]
    left, right = t.accessories
    assert left.driver == "eye_left" and right.driver == "eye_right"
    # each is FLAME's own eyeball, faces and all, its pivot the eyeball's centre; the file's
    # first one is on -x (the subject's right), the second on +x (the left)
    for acc, ids in ((right, np.arange(head, head + 42)), (left, np.arange(head + 42, head + 84))):
        assert np.array_equal(acc.vertices, v[ids]), acc.name
        faces = f[np.isin(f[:, 0], ids)] - ids[0]
        assert np.array_equal(np.sort(acc.faces, 1), np.sort(faces, 1)), acc.name
        centre, _ = fit_sphere(v[ids])
        assert np.allclose(acc.pivot, centre), acc.name
        # anchored to the socket: head vertices nearer the eye than the rest
        gap = np.linalg.norm(t.vertices - acc.pivot, axis=1)
        assert len(acc.anchors) >= 12 and gap[acc.anchors].max() < np.median(gap), acc.name
    assert left.pivot[0] > 0 > right.pivot[0]
    # the other modes: kept in the mesh (deformed with it, no accessories), or dropped
    kept = get_template(path, eyeballs="mesh")
    assert kept.num_vertices == len(v) and not kept.accessories
    dropped = get_template(path, eyeballs="remove")
    assert dropped.num_vertices == head and not dropped.accessories
    with pytest.raises(TemplateError, match=r"eyeballs='both': give one of accessories, mesh"):
        get_template(path, eyeballs="both")


def test_flame_eyes_follow_the_avatar_and_turn_by_eye_look(flame_file, rng):
    path, _ = flame_file
    t = get_template(path)
    s, r, shift = _similarity(rng)
    avatar = t.with_vertices(s * t.vertices @ r.T + shift)
    for a, b in zip(t.accessories, avatar.accessories, strict=True):
        assert np.allclose(b.vertices, s * a.vertices @ r.T + shift, atol=1e-9), a.name
        assert np.allclose(b.pivot, s * a.pivot @ r.T + shift, atol=1e-9), a.name
    # eyeLookOutLeft turns the left eye about its own centre towards +x (the subject's left)
    # by EYE_LOOK_DEGREES["out"] per unit weight; the right eye stays
    w = float(rng.uniform(0.2, 1.0))
    left, right = t.accessories
    posed = pose_accessories(t.accessories, {"eyeLookOutLeft": w})
    rest, moved = left.vertices - left.pivot, posed[0] - left.pivot
    assert np.allclose(np.linalg.norm(moved, axis=1), np.linalg.norm(rest, axis=1))
    turn, *_ = np.linalg.lstsq(rest, moved, rcond=None)  # moved = rest @ turn
    forward = turn.T @ [0.0, 0.0, 1.0]
    angle = math.degrees(math.acos(np.clip(forward[2], -1, 1)))
    assert angle == pytest.approx(w * EYE_LOOK_DEGREES["out"], abs=1e-6)
    assert forward[0] > 0 and abs(forward[1]) < 1e-9
    assert np.array_equal(posed[1], right.vertices)
    # the eye angles of an animation (radians) turn it instead: pitch down
    pitch = float(rng.uniform(0.1, 0.4))
    posed = pose_accessories(t.accessories, {}, np.array([0.0, 0.0, 0.0, pitch]))
    turn, *_ = np.linalg.lstsq(right.vertices - right.pivot, posed[1] - right.pivot, rcond=None)
    assert np.allclose(turn.T @ [0.0, 0.0, 1.0], [0.0, -math.sin(pitch), math.cos(pitch)])


def test_flame_eyes_in_the_glb_viewer_and_renders(flame_file, tmp_path, rng):
    from hew import view
    from hew.mesh.io import GlbAnimation, read_glb, read_glb_template, write_glb
    from hew.templates.accessories import display_mesh, display_parts

    path, _ = flame_file
    t = get_template(path)
    frames = 3
    anim = GlbAnimation(np.arange(frames) / 24.0, ["expression000"],
                        rng.uniform(size=(frames, 1)), eyes=rng.uniform(-0.3, 0.3, (frames, 4)))
    glb = write_glb(t, tmp_path / "flame.glb", animation=anim)
    gltf, _ = read_glb(glb)
    names = [n.get("name") for n in gltf["nodes"] if "mesh" in n]
    assert names[-2:] == ["eye_L", "eye_R"]
    turned = {gltf["nodes"][c["target"]["node"]].get("name")
              for c in gltf["animations"][0]["channels"] if c["target"]["path"] == "rotation"}
    assert {"eye_L", "eye_R"} <= turned
    back = read_glb_template(glb)
    assert back.num_vertices == t.num_vertices
    for a, b in zip(t.accessories, back.accessories, strict=True):
        assert np.allclose(a.vertices, b.vertices, atol=1e-6) and a.driver == b.driver
    shown = view.load_source(glb)  # the viewer poses them with its sliders
    assert [a.name for a in shown.accessories] == ["eye_L", "eye_R"]
    # renders draw the head and the eyes as one display mesh
    mesh = display_mesh(t.vertices, t.faces, display_parts(t.accessories))
    assert len(mesh["vertices"]) == t.num_vertices + 84


@needs_validator
def test_flame_glb_with_eyes_passes_khronos_validator(flame_file, tmp_path, rng):
    from hew.mesh.io import GlbAnimation, write_glb

    t = get_template(flame_file[0])
    frames = 3
    anim = GlbAnimation(np.arange(frames) / 24.0, ["expression000"],
                        rng.uniform(size=(frames, 1)), eyes=rng.uniform(-0.3, 0.3, (frames, 4)))
    files = [write_glb(t, tmp_path / "flame.glb", animation=anim),
             write_glb(t, tmp_path / "bare.glb", include_skin=False)]
    reports, run = validate(files)
    assert len(reports) == 2, run.stdout + run.stderr
    for report in reports:
        assert report["errors"] == 0 and report["warnings"] == 0, report
