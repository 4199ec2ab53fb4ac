"""The posed-image target (``hew fit --target-images``): the format's conventions (pixel
centres, depth holes, the depth weight's units, normal-map axes, mask channels, the README's
example), landmark triangulation across views, and the placement of the built-in head from
its detected landmarks without up/front."""

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from hew import fit
from hew import objectives as L
from hew.fit import image_landmarks as IL
from hew.mesh.io import write_image
from hew.render.cameras import orbit_cameras
from hew.templates import HeadTemplate

README = Path(__file__).resolve().parents[2] / "README.md"


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def _sphere_target(tmp_path, rng, convention, size=32, views=4, radius=1.0):
    """cameras.json + masks + normal maps of a sphere, the normals computed analytically (ray
    and sphere) in the convention's camera axes, black background. Returns (centre, spec)."""
    centre = rng.normal(size=3)
    fx = fy = float(rng.uniform(0.9, 1.1)) * size
    cx, cy = (size - 1) / 2 + rng.uniform(-1, 1, 2)
    az = rng.uniform(0, 360) + np.arange(views) * 360.0 / views
    gl = orbit_cameras(az, rng.uniform(-20, 20, views), 4.0, 40.0, centre.astype(np.float32))
    flip = np.diag([1.0, -1.0, -1.0])
    (tmp_path / "masks").mkdir()
    (tmp_path / "normals").mkdir()
    entries = []
    u, v = np.meshgrid(np.arange(size), np.arange(size))  # OpenCV pixel centres: whole numbers
    for k in range(views):
        view = gl.view[k].double().numpy()
        rot_gl, eye = view[:3, :3], gl.eye[k].double().numpy()
        rot_cv = flip @ rot_gl  # world -> OpenCV camera
        d_cv = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u, float)], -1)
        d = d_cv @ rot_cv  # world directions (row vectors: R^T d)
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        oc = eye - centre
        b = d @ oc
        disc = b * b - (oc @ oc - radius * radius)
        hit = disc > 0
        t = -b - np.sqrt(np.maximum(disc, 0))
        n_world = (eye + t[..., None] * d - centre) / radius
        rot = rot_cv if convention == "opencv" else rot_gl
        n_cam = n_world @ rot.T
        write_image(tmp_path / "masks" / f"{k}.png", hit.astype(np.float32))
        write_image(tmp_path / "normals" / f"{k}.png",
                    np.where(hit[..., None], 0.5 * (n_cam + 1), 0.0))
        w2c = np.eye(4)
        w2c[:3, :3] = rot
        w2c[:3, 3] = -rot @ eye
        entries.append({"mask": f"masks/{k}.png", "normal": f"normals/{k}.png", "fx": fx,
                        "fy": fy, "cx": float(cx), "cy": float(cy),
                        "world_to_camera": w2c.tolist()})
    spec = {"convention": convention, "views": entries}
    (tmp_path / "cameras.json").write_text(json.dumps(spec))
    return centre, spec


def test_opencv_intrinsics_put_pixel_centres_on_whole_numbers(tmp_path, rng):
    """A point that OpenCV's pinhole model (u = fx X / Z + cx, pixel centres on whole numbers)
    puts at pixel (u, v) lands on that pixel's centre in hew's continuous coordinates
    (u + 0.5, v + 0.5)."""
    _sphere_target(tmp_path, rng, "opencv")
    spec = json.loads((tmp_path / "cameras.json").read_text())
    target = fit.load_image_target(tmp_path, resolution=32)
    points = rng.normal(size=(20, 3)) * 0.5 + np.asarray(target["views"].cameras.eye[0]) * 0.2
    for k, entry in enumerate(spec["views"]):
        w2c = np.asarray(entry["world_to_camera"])
        cam = points @ w2c[:3, :3].T + w2c[:3, 3]
        u = entry["fx"] * cam[:, 0] / cam[:, 2] + entry["cx"]
        v = entry["fy"] * cam[:, 1] / cam[:, 2] + entry["cy"]
        got = target["views"].cameras[k].project(torch.as_tensor(points, dtype=torch.float32),
                                                 32, 32)[0].double().numpy()
        np.testing.assert_allclose(got, np.stack([u + 0.5, v + 0.5], 1), atol=2e-3)


@pytest.mark.parametrize("convention", ["opencv", "opengl"])
def test_normal_maps_read_in_the_conventions_camera_axes(tmp_path, rng, convention):
    """Analytic normal maps of a sphere (OpenCV: x right, y down, z forward; OpenGL: x right,
    y up, z towards the viewer; black background), read at half the size: every foreground
    pixel's world normal matches the sphere's, the silhouette's pixels included."""
    centre, _ = _sphere_target(tmp_path, rng, convention, size=32)
    ref = fit.load_image_target(tmp_path, resolution=16)["views"]
    origins, dirs = ref.cameras.pixel_rays(16, 16)
    inside = ref.mask[..., 0] > 0.5
    o, d = origins[inside].double().numpy(), dirs[inside].double().numpy()
    oc = o - centre
    b = (d * oc).sum(1)
    t = -b - np.sqrt(np.maximum(b * b - ((oc * oc).sum(1) - 1.0), 0))
    truth = o + t[:, None] * d - centre
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    cos = (ref.normals[inside].double().numpy() * truth).sum(1)
    # (a quarter of a silhouette pixel on the black background decodes to (-1, -1, -1)
    # and turned edge normals by up to 60 degrees)
    assert cos.min() > 0.9, np.sort(cos)[:5]


def test_a_grey_mask_saved_with_an_opaque_alpha_is_read_by_its_grey(tmp_path, rng):
    _sphere_target(tmp_path, rng, "opencv", size=24)
    grey = fit.images._read_float_image(tmp_path / "masks" / "1.png")[..., :1]
    noise = rng.uniform(0.0, 0.3, grey.shape)
    rgba = np.concatenate([np.repeat(grey, 3, -1) * 0.7 + noise, np.ones_like(grey)], -1)
    write_image(tmp_path / "masks" / "1.png", np.clip(rgba, 0, 1))
    want = np.clip(grey * 0.7 + noise, 0, 1)
    m = fit.load_image_target(tmp_path, resolution=24)["views"].mask[1].numpy()
    np.testing.assert_allclose(m, want, atol=0.01)
    # a real alpha (not all opaque) wins over the colours, as for a cut-out photograph
    rgba = np.concatenate([rng.uniform(0, 1, (24, 24, 3)), grey], -1)
    write_image(tmp_path / "masks" / "1.png", rgba)
    m = fit.load_image_target(tmp_path, resolution=24)["views"].mask[1].numpy()
    np.testing.assert_allclose(m, grey, atol=0.01)


def test_depth_zero_inside_the_mask_is_no_data(rng):
    """A depth map's holes (0 inside the mask) do not pull the surface to the camera."""
    h = w = 12
    cov = torch.ones(2, h, w, 1)
    rendered = {"mask": cov, "coverage": cov, "normals": torch.zeros(2, h, w, 3),
                "depth": torch.as_tensor(rng.uniform(2, 3, (2, h, w, 1)), dtype=torch.float32)}
    depth = torch.as_tensor(rng.uniform(2, 3, (2, h, w, 1)), dtype=torch.float32)
    holes = torch.as_tensor(rng.random((2, h, w, 1)) < 0.3)
    ref = {"mask": torch.ones(2, h, w, 1), "depth": torch.where(holes, 0.0, depth)}
    got = L.multiview_loss(rendered, ref, {"depth": 1.0})["depth"]
    keep = ~holes
    want = (rendered["depth"][keep] - depth[keep]).square().mean()
    torch.testing.assert_close(got, want)


def _lumpy():
    import trimesh

    s = trimesh.creation.icosphere(2)
    v = np.asarray(s.vertices) * [1.0, 1.4, 0.8]
    c = np.array([0.6, 0.8, 0.3]) / np.linalg.norm([0.6, 0.8, 0.3])
    v = v + 0.3 * np.exp(-8 * np.sum((np.asarray(s.vertices) - c) ** 2, 1))[:, None] * c
    return v, np.asarray(s.faces, np.int64)


def test_the_depth_weight_does_not_depend_on_the_units(rng):
    """The same fit in metres and in centimetres has the same depth term (it is relative to
    the template's size, as the symmetry and chamfer terms are)."""
    v, f = _lumpy()
    target = v * rng.uniform(0.9, 1.1, 3)
    terms = []
    for unit in (1.0, 100.0):
        template = HeadTemplate("lumpy", v * unit, f)
        cams = fit.head_cameras(v * unit, 4, 0)
        ref = fit.render_reference_views(target * unit, f, cams, 24, depth=True)
        cfg = fit.FitConfig.from_dict({"steps": 1, "resolution": 24, "reference.depth": 1.0,
                                       "regularizers.penetration": 0.0, "views_per_step": 4})
        terms.append(fit.fit_views(template, ref, cfg, progress=False).history[0]["depth"])
    assert terms[0] > 0
    assert terms[1] == pytest.approx(terms[0], rel=1e-3)


def test_readme_image_format_example_is_valid_json_that_the_loader_reads(tmp_path, rng):
    text = README.read_text()
    section = text[text.index("### Fitting from images"):]
    block = re.search(r"`cameras.json`[^\n]*\n\n((?:    [^\n]*\n)+)", section).group(1)
    spec = json.loads("\n".join(line[4:] for line in block.splitlines()))
    view = spec["views"][0]
    # the example's files, made: the loader takes the example as it stands
    size = int(round(2 * view["cx"] + 1))
    for key in ("mask", "image", "normal"):
        (tmp_path / Path(view[key]).parent).mkdir(exist_ok=True)
        write_image(tmp_path / view[key], rng.uniform(0.6, 1.0, (size, size, 3)))
    (tmp_path / Path(view["depth"]).parent).mkdir(exist_ok=True)
    np.save(tmp_path / view["depth"], rng.uniform(1, 2, (size, size)).astype(np.float32))
    second = json.loads(json.dumps(view))
    second["world_to_camera"] = [[0, 0, -1, 0], [0, 1, 0, 0], [1, 0, 0, 0.6], [0, 0, 0, 1]]
    spec["views"].append(second)
    (tmp_path / "cameras.json").write_text(json.dumps(spec))
    target = fit.load_image_target(tmp_path, resolution=16)
    assert len(target["views"]) == 2 and target["images"] is not None


def _cameras_of(rng, points, views=6, size=200.0):
    """Random cameras looking at ``points`` [N, 3] from around them, with their pixel
    matrices for a ``size`` square image."""
    centre = points.mean(0)
    az = rng.uniform(0, 360) + np.arange(views) * 360.0 / views
    cams = orbit_cameras(az, rng.uniform(-30, 30, views), 8.0, 40.0, centre.astype(np.float32))
    return cams


def test_triangulation_recovers_landmarks_despite_a_bad_view(rng):
    """DLT over the views with a mirrored detection in one view and hidden landmarks
    misplaced in another: the landmarks come back within the noise, the bad view is dropped
    and the misplaced observations left out."""
    n = 478
    x = rng.normal(size=(n, 3)) * [1.0, 1.3, 0.6]
    cams = _cameras_of(rng, x)
    size = 200
    p = IL.pixel_matrices(cams, size, size)
    obs, _ = IL._project(p, x)
    obs = obs + rng.normal(scale=0.3, size=obs.shape)
    bad = int(rng.integers(len(cams)))
    obs[bad] = obs[bad][rng.permutation(n)]  # that view's landmarks say nothing
    other = (bad + 1 + int(rng.integers(len(cams) - 1))) % len(cams)
    hidden = rng.random(n) < 0.2
    obs[other, hidden] += rng.normal(scale=40.0, size=(int(hidden.sum()), 2))
    views = IL.ViewLandmarks(obs, np.ones(len(cams), bool), np.ones(len(cams)),
                             np.full(len(cams), 40.0), (size, size))
    got, inlier = IL.triangulate_landmarks(cams, views)
    assert not inlier[bad].any()
    assert inlier[other, hidden].mean() < 0.1 and inlier[other, ~hidden].mean() > 0.9
    err = np.linalg.norm(got - x, axis=1)
    assert np.all(np.isfinite(err)) and np.median(err) < 0.05, np.median(err)


def test_upside_down_head_at_a_random_placement_is_placed_right_side_up(tmp_path, rng):
    """The built-in head turned upside down (and turned, moved, scaled to centimetres) in the
    cameras' world, its 8 views' images and no up/front: fit_images (what ``hew fit
    --target-images`` runs; a short alignment and fit) places it within 5 degrees, and its
    metrics hold the landmark reprojection per view."""
    from hew.fit.synthetic_target import write_image_target
    from hew.templates import get_template

    template = get_template("makehuman")
    flip = np.diag([1.0, -1.0, -1.0])  # upside down
    rot = _random_rotation(rng)
    rot = rot if _angle(rot @ flip, np.eye(3)) > 120 else rot @ flip
    rot = rot if _angle(rot, np.eye(3)) > 120 else flip
    truth = fit.Similarity(100.0 * rng.uniform(0.7, 1.3), rot, rng.normal(size=3) * 50)
    cams = fit.head_cameras(template.vertices, 8, int(rng.integers(1 << 16)), (-10.0, 25.0),
                            (-120.0, 120.0))
    write_image_target(tmp_path, template.vertices, template.faces, cams, 256, to_world=truth,
                       normals=False)
    assert "up" not in json.loads((tmp_path / "cameras.json").read_text())
    cfg = fit.FitConfig(steps=2, resolution=48, views_per_step=2)
    result = fit.fit_images(template, tmp_path, cfg, progress=False, align_steps=10)
    got = result.alignment.inverse()  # template -> world
    assert result.alignment_info["method"] == "landmarks+silhouettes"
    assert _angle(got.rotation, truth.rotation) < 5.0
    assert got.scale == pytest.approx(truth.scale, rel=0.05)
    rep = result.metrics["landmark_reprojection"]
    assert len(rep["views"]) == 8 and rep["views_with_face"] >= 2
    assert rep["error_median"] < 0.1 and rep["template_error_median"] < 0.1, rep


def test_views_without_images_fall_back_to_the_masks_with_a_warning(tmp_path, rng):
    _sphere_target(tmp_path, rng, "opengl", size=16)
    target = fit.load_image_target(tmp_path, resolution=16)
    with pytest.warns(UserWarning, match="names no 'image' per view"):
        lm, info = fit.images.detect_image_target_landmarks(target)
    assert lm is None and info["found"] is False


def test_a_face_small_in_the_frame_is_found_on_a_crop_of_the_subject(rng):
    """The built-in head far from the camera (a bust or a body seen whole leaves the face as
    small): MediaPipe finds no face in the whole image, and finds it on the subject's crop;
    the points come back in the whole image's pixels, on the head's projected landmarks."""
    from hew import render
    from hew.landmarks import mesh as LM
    from hew.templates import get_template

    t = get_template("makehuman")
    c = 0.5 * (t.vertices.min(0) + t.vertices.max(0))
    cams = orbit_cameras([float(rng.uniform(-15, 15))], float(rng.uniform(-5, 10)),
                         float(rng.uniform(2.5, 3.5)), 30.0, c.astype(np.float32), near=0.1,
                         far=10.0)
    img, rast = LM.render_shaded(t.vertices, t.faces, cams, 256)
    mask = render.coverage(rast)[..., 0].numpy()
    whole = IL.detect_view_landmarks(list(img), (256, 256))
    assert not whole.found[0]  # the case this test is about
    got = IL.detect_view_landmarks(list(img), (256, 256), mask[:, ::2, ::2])
    assert got.found[0]
    ids, pixels, visible = LM.projected_landmarks(t, t.vertices, cams, rast)
    sel = visible[0] & (ids < 468)
    d = np.linalg.norm(got.points[0, ids[sel]] - pixels[0, sel], axis=1)
    # (a crop's offset lost would put them tens of pixels away; the face is 8 px wide here)
    assert np.median(d) < 0.25 * got.interocular[0], (np.median(d), got.interocular[0])
