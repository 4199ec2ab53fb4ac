"""hew.fit: alignment, target checks, a fit to a known deformation, the image-target format and
the CLI outputs. Small meshes keep this on the CPU in well under a minute per test."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from hew import fit
from hew import objectives as L
from hew.fit import images as image_target
from hew.fit import loop as fit_loop
from hew.fit import outputs as fit_outputs
from hew.templates import HeadTemplate


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _lumpy(subdivisions: int = 3):
    """An asymmetric closed surface (an ellipsoid with two bumps): orientation is unique."""
    s = trimesh.creation.icosphere(subdivisions)
    v = np.asarray(s.vertices) * [1.0, 1.4, 0.8]
    for centre, height in (([0.6, 0.8, 0.3], 0.35), ([-0.5, -0.2, 0.7], 0.2)):
        c = np.asarray(centre) / np.linalg.norm(centre)
        v = v + height * np.exp(-8 * np.sum((np.asarray(s.vertices) - c) ** 2, 1))[:, None] * c
    return v, np.asarray(s.faces, np.int64)


def _relative_chamfer(template, vertices, tv, tf) -> float:
    c = L.chamfer_distance(vertices, template.faces, tv, tf, samples=4000)
    return c["chamfer"] / float(np.ptp(tv[:, 1]))


def test_umeyama_recovers_a_similarity_exactly(rng):
    p = rng.normal(size=(30, 3))
    truth = fit.Similarity(rng.uniform(0.2, 5), _random_rotation(rng), rng.normal(size=3))
    got = fit.umeyama(p, truth.apply(p))
    assert got.scale == pytest.approx(truth.scale, rel=1e-10)
    np.testing.assert_allclose(got.rotation, truth.rotation, atol=1e-10)
    np.testing.assert_allclose(got.translation, truth.translation, atol=1e-10)
    np.testing.assert_allclose(got.inverse().apply(truth.apply(p)), p, atol=1e-10)
    with pytest.raises(fit.FitError):
        fit.umeyama(p[:2], p[:2])
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(fit.FitError):
        fit.umeyama(line, line)


def test_alignment_recovers_scale_rotation_and_translation(rng):
    v, f = _lumpy(3)
    truth = fit.Similarity(rng.uniform(0.3, 30.0), _random_rotation(rng), rng.normal(size=3) * 5)
    target = truth.inverse().apply(v)  # the target sits elsewhere; truth maps it back
    got, info = fit.align_similarity(v, f, target, f, samples=2000, rng=rng)
    assert info["method"] == "moments+icp"
    assert got.scale == pytest.approx(truth.scale, rel=0.01)
    angle = np.degrees(np.arccos(np.clip((np.trace(got.rotation.T @ truth.rotation) - 1) / 2,
                                         -1, 1)))
    assert angle < 1.0
    size = np.ptp(v, axis=0).max()
    assert np.abs(got.apply(target) - v).max() < 0.02 * size


def test_alignment_with_landmarks(rng):
    v, f = _lumpy(3)
    truth = fit.Similarity(2.5, _random_rotation(rng), [1.0, -2.0, 3.0])
    target = truth.inverse().apply(v)
    rows = rng.choice(len(v), 8, replace=False)
    got, info = fit.align_similarity(v, f, target, f, template_landmarks=v[rows],
                                     target_landmarks=target[rows], rng=rng)
    assert info["method"] == "landmarks+icp"
    assert np.abs(got.apply(target) - v).max() < 0.01 * np.ptp(v, axis=0).max()


@pytest.mark.parametrize("case", ["empty", "no_faces", "nan", "degenerate", "flat", "range"])
def test_bad_targets_get_a_clear_error(case):
    v, f = _lumpy(1)
    if case == "empty":
        v, f = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    elif case == "no_faces":
        f = np.zeros((0, 3), np.int64)
    elif case == "nan":
        v = v.copy()
        v[3] = np.nan
    elif case == "degenerate":
        v = np.zeros_like(v)
    elif case == "flat":
        v = v.copy()
        v[:, 2] = 0.0
    elif case == "range":
        f = f.copy()
        f[0, 0] = len(v)
    template = HeadTemplate("lumpy", *_lumpy(1))
    with pytest.raises(fit.FitError) as err:
        fit.fit_mesh(template, v, f, fit.FitConfig(steps=1), progress=False)
    words = {"empty": "no vertices", "no_faces": "no triangles", "nan": "non-finite",
             "degenerate": "degenerate", "flat": "flat", "range": "face indices"}
    assert words[case] in str(err.value)


def test_fit_config_rejects_bad_options():
    with pytest.raises(fit.FitError, match="deformation.mode must be one of jw, s, j"):
        fit.FitConfig.from_dict({"deformation.mode": "bogus"})
    with pytest.raises(fit.FitError, match="steps must be a positive integer, got 0"):
        fit.FitConfig(steps=0)
    with pytest.raises(fit.FitError, match=r"reference.normal must be a finite number >= 0, "
                       r"got -1\.0"):
        fit.FitConfig.from_dict({"reference": {"normal": -1.0}})
    with pytest.raises(fit.FitError, match="cameras.fov must be an angle in"):
        fit.FitConfig.from_dict({"fov": 180})  # a flat name of earlier configs


def test_fit_config_fields_take_their_declared_types():
    """Values as a YAML file gives them (1e-3 is a string there) become the declared types;
    what cannot be converted is refused naming the field, the value and the type."""
    cfg = fit.FitConfig.from_dict({"deformation.lr_j": "1e-3", "steps": "3e2",
                                   "deformation": {"symmetrize": "on"},
                                   "cameras.azimuth_range": [-90, "9e1"]})
    assert (cfg.deformation.lr_j, cfg.steps, cfg.deformation.symmetrize,
            cfg.cameras.azimuth_range) == (0.001, 300, True, (-90.0, 90.0))
    assert type(cfg.deformation.lr_j) is float and type(cfg.steps) is int
    with pytest.raises(fit.FitError,
                       match=r"deformation.lr_w is 'fast' \(str\): expected a number"):
        fit.FitConfig.from_dict({"deformation.lr_w": "fast"})
    with pytest.raises(fit.FitError, match=r"views is 2\.5 \(float\): expected an integer"):
        fit.FitConfig(views=2.5)



FLAT_FIT_CONFIG = Path(__file__).with_name("flat_fit_config.yaml")


def test_a_flat_fit_config_of_earlier_runs_reads_into_the_components():
    """config.yaml as hew fit wrote it before the components (every setting flat) reads into
    the same settings, nested; what the config writes now is the nested form."""
    import yaml

    flat = yaml.safe_load(FLAT_FIT_CONFIG.read_text())
    assert "lr_j" in flat and "deformation" not in flat  # the file is the old layout
    cfg = fit.FitConfig.from_dict(flat, where=FLAT_FIT_CONFIG.name)
    assert (cfg.deformation.lr_j, cfg.deformation.lr_w, cfg.deformation.symmetrize) == \
        (0.004, 0.005, True)
    assert (cfg.cameras.fov, cfg.cameras.elevation_range) == (35.0, (-10.0, 30.0))
    assert (cfg.regularizers.landmark, cfg.reference.chamfer) == (20.0, 0.5)
    written = cfg.to_dict()
    assert written["deformation"]["lr_j"] == 0.004 and "lr_j" not in written
    assert fit.FitConfig.from_dict(written) == cfg


def test_fit_config_round_trips_through_json(rng):
    lr = rng.uniform(1e-4, 1e-1, 4)
    low = float(rng.uniform(-30, 0))
    cfg = fit.FitConfig.from_dict({
        "steps": int(rng.integers(1, 1000)), "deformation": {
            "mode": str(rng.choice(["jw", "s", "j", "displacement"])), "lr_j": lr[0],
            "lr_w": lr[1], "lr_centroid": lr[2], "lr_offsets": lr[3]},
        "cameras.elevation_range": [low, low + float(rng.uniform(1, 60))],
        "cameras.fov": float(rng.uniform(10, 90)),
        "regularizers.symmetry": float(rng.uniform(0, 5)),
        "reference.normal": float(rng.uniform(0, 2)), "seed": int(rng.integers(1 << 16))})
    text = json.dumps(cfg.to_json())
    assert fit.FitConfig.from_dict(json.loads(text)) == cfg
    assert fit.FitConfig.from_dict(cfg.to_dict()).to_json() == cfg.to_json()


@pytest.mark.parametrize("key", ["lr_jj", "deformation.lr_jj", "regularizers.landmrk",
                                 "camera.fov"])
def test_a_misspelt_fit_setting_is_refused_with_the_valid_keys(key):
    with pytest.raises(fit.FitError, match=rf"settings\.yaml: unknown setting {key}; valid "
                       r"settings: .*deformation\.lr_j, .*regularizers\.landmark, "):
        fit.FitConfig.from_dict({key: 1.0}, where="settings.yaml")


def test_a_component_built_on_its_own_checks_its_fields():
    from hew.components import DeformationConfig, GenerateCameraConfig, SettingsError

    with pytest.raises(SettingsError, match=r"^lr_j must be a finite number >= 0, got -1"):
        DeformationConfig(lr_j=-1)
    with pytest.raises(SettingsError, match=r"distance_range must be a finite number > 0 "
                       r"\(each end\)"):
        GenerateCameraConfig(distance_range=(0.0, 1.0))
    assert DeformationConfig(lr_j="2e-2").lr_j == 0.02


def test_fit_to_a_known_deformation_converges(rng):
    """The sphere-like template fitted to a known smooth deformation of itself (target given in
    the template frame): relative chamfer from ~4 % to below 1 %, without self-intersections."""
    v, f = _lumpy(3)
    template = HeadTemplate("lumpy", v, f)
    x = v / np.linalg.norm(v, axis=1, keepdims=True)
    target = v * [1.15, 0.9, 1.1] + 0.12 * np.exp(-6 * np.sum((x - [0, 0, 1]) ** 2, 1))[:, None] * x
    start = _relative_chamfer(template, v, target, f)
    cfg = fit.FitConfig.from_dict({"steps": 80, "resolution": 64, "views": 24,
                                   "deformation.lr_j": 0.01, "deformation.lr_w": 0.015,
                                   "seed": 1})
    result = fit.fit_mesh(template, target, f, cfg, align=False, progress=False)
    end = _relative_chamfer(template, result.vertices, target, f)
    assert start > 0.03
    assert end < 0.01, (start, end)
    assert result.history[-1]["total"] < 0.3 * result.history[0]["total"]
    from hew.mesh import quality

    assert quality.self_intersection_ratio(result.vertices, f) == 0.0


def _write_image_target(tmp_path, vertices, faces, convention="opencv", size=(40, 48)):
    """Render masks and camera-space normals of a mesh at 6 cameras into the documented
    format (cameras.json + PNGs), with OpenCV intrinsics."""
    from hew.mesh.io import write_image
    from hew.render.cameras import orbit_cameras

    h, w = size
    fy = fx = 0.5 * h / np.tan(np.radians(20.0))
    cx, cy = w / 2.0, h / 2.0
    cams = orbit_cameras([0.0, 60.0, 120.0, 180.0, 240.0, 300.0], [5.0, 20, -10, 5, 25, 0],
                         6.0, 40.0, aspect=w / h)
    proj = image_target._intrinsics_projection(fx, fy, cx, cy, w, h, 0.1, 100.0)
    from hew.render.cameras import Cameras

    cams = Cameras(cams.view, torch.as_tensor(proj, dtype=torch.float32).expand(6, 4, 4),
                   cams.eye)
    out = L.render_geometry(torch.as_tensor(vertices, dtype=torch.float32),
                            torch.as_tensor(faces, dtype=torch.int32), cams, (h, w))
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    views = []
    (tmp_path / "masks").mkdir()
    (tmp_path / "normals").mkdir()
    for k in range(6):
        view_gl = cams.view[k].numpy().astype(np.float64)
        w2c = flip @ view_gl if convention == "opencv" else view_gl
        n_world = out["normals"][k].numpy()
        n_cam = n_world @ view_gl[:3, :3].T
        if convention == "opencv":
            n_cam = n_cam * [1.0, -1.0, -1.0]
        write_image(tmp_path / "masks" / f"{k}.png", out["mask"][k].numpy())
        write_image(tmp_path / "normals" / f"{k}.png", np.clip(n_cam * 0.5 + 0.5, 0, 1))
        views.append({"mask": f"masks/{k}.png", "normal": f"normals/{k}.png", "fx": fx,
                      "fy": fy, "cx": cx, "cy": cy, "world_to_camera": w2c.tolist()})
    spec = {"convention": convention, "up": [0, 1, 0], "views": views}
    (tmp_path / "cameras.json").write_text(json.dumps(spec))
    return cams


def test_image_target_format_reads_back_the_rendered_views(tmp_path):
    v, f = _lumpy(2)
    cams = _write_image_target(tmp_path, v, f)
    target = fit.load_image_target(tmp_path, resolution=48)
    ref = target["views"]
    assert ref.mask.shape == (6, 40, 48, 1)
    again = L.render_geometry(torch.as_tensor(v, dtype=torch.float32),
                              torch.as_tensor(f, dtype=torch.int32), ref.cameras, (40, 48))
    # Same cameras back from the file: the silhouettes agree up to PNG quantisation.
    assert float((again["mask"] - ref.mask).abs().max()) < 0.01
    torch.testing.assert_close(ref.cameras.view, cams.view, atol=1e-5, rtol=0)
    inside = (ref.mask[..., 0] > 0.99) & (again["coverage"][..., 0] > 0)
    cos = (ref.normals[inside] * again["normals"][inside]).sum(-1)
    assert float(cos.min()) > 0.98


def test_image_target_errors(tmp_path):
    with pytest.raises(fit.FitError, match="cameras.json"):
        fit.load_image_target(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps({"views": []}))
    with pytest.raises(fit.FitError, match="non-empty"):
        fit.load_image_target(tmp_path)
    (tmp_path / "cameras.json").write_text(json.dumps({"views": [{"mask": "m.png"}]}))
    with pytest.raises(fit.FitError, match="lacks"):
        fit.load_image_target(tmp_path)


def _edit_spec(tmp_path, change):
    spec = json.loads((tmp_path / "cameras.json").read_text())
    spec = change(spec) or spec
    (tmp_path / "cameras.json").write_text(json.dumps(spec))


def _set(view_index, key, value):
    def change(spec):
        spec["views"][view_index][key] = value

    return change


def _looking_away(spec):
    # each camera turned 180 degrees about its own vertical axis: it faces away from the head
    turn = np.diag([-1.0, 1.0, -1.0, 1.0])
    for v in spec["views"]:
        v["world_to_camera"] = (turn @ np.asarray(v["world_to_camera"])).tolist()


@pytest.mark.parametrize("case, change, message", [
    ("list", lambda spec: spec["views"], r"must hold a JSON object .*got an array"),
    ("view not an object", lambda spec: {"views": ["masks/0.png"]},
     r"views\[0\] must be an object with mask, .*got a string"),
    ("string fx", _set(2, "fx", "800"), r"views\[2\]: 'fx' must be a finite positive number, "
                                        r"got a string"),
    ("bad matrix", _set(1, "world_to_camera", [[1, 0], [0, 1]]),
     r"'world_to_camera' must be 4 x 4"),
    ("string near", lambda spec: {**spec, "near": "0.1"}, r"'near' must be a finite positive"),
    ("parent path", _set(3, "mask", "../outside.png"), r"views\[3\]: 'mask' '../outside.png' "
                                                       r"points outside"),
    ("absolute path", _set(0, "normal", "/etc/passwd"), r"'normal' '/etc/passwd' points outside"),
    ("single view", lambda spec: {**spec, "views": spec["views"][:1]},
     r"1 view: one silhouette does not fix"),
    ("one direction", lambda spec: {**spec, "views": [spec["views"][0]] * 3},
     r"along nearly one direction"),
    ("looking away", _looking_away, r"view 0 \(0\): .* lies behind it: the camera looks away"),
])  # fmt: skip
def test_image_target_refuses_what_cannot_be_fitted(tmp_path, case, change, message):
    v, f = _lumpy(1)
    _write_image_target(tmp_path, v, f)
    (tmp_path.parent / "outside.png").write_bytes((tmp_path / "masks" / "0.png").read_bytes())
    _edit_spec(tmp_path, change)
    with pytest.raises(fit.FitError, match=message):
        fit.load_image_target(tmp_path, resolution=24)


def test_image_target_refuses_black_masks_links_out_and_folders(tmp_path, rng):
    from hew.mesh.io import write_image

    v, f = _lumpy(1)
    _write_image_target(tmp_path, v, f)
    k = int(rng.integers(0, 6))
    write_image(tmp_path / "masks" / f"{k}.png", np.zeros((40, 48)))
    with pytest.raises(fit.FitError, match=rf"views\[{k}\]: the mask masks/{k}.png has no "
                                           "foreground"):
        fit.load_image_target(tmp_path, resolution=24)
    outside = tmp_path.parent / "secret.png"
    write_image(outside, rng.random((40, 48)))
    (tmp_path / "masks" / f"{k}.png").unlink()
    (tmp_path / "masks" / f"{k}.png").symlink_to(outside)
    with pytest.raises(fit.FitError, match="points outside"):
        fit.load_image_target(tmp_path, resolution=24)
    (tmp_path / "cameras.json").unlink()
    (tmp_path / "cameras.json").mkdir()
    with pytest.raises(fit.FitError, match="is a directory, not cameras.json"):
        fit.load_image_target(tmp_path, resolution=24)


def test_image_target_refuses_unreadable_npy_maps(tmp_path, rng):
    v, f = _lumpy(1)
    _write_image_target(tmp_path, v, f)
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "line.npy", rng.random(40))
    for name, words in (("pickled.npy", "as a numeric .npy array"),
                        ("line.npy", r"must be \[H, W\] or \[H, W, C\], got \(40,\)")):
        _edit_spec(tmp_path, _set(0, "depth", name))
        with pytest.raises(fit.FitError, match=words):
            fit.load_image_target(tmp_path, resolution=24)


def test_fit_images_places_and_fits_the_template(tmp_path):
    """The template (at the origin, unit size) fitted to views of a moved, scaled and deformed
    copy: the alignment finds the placement and the fit improves the silhouettes."""
    v, f = _lumpy(2)
    template = HeadTemplate("lumpy", v, f)
    placed = fit.Similarity(1.8, np.eye(3), [0.3, -0.2, 0.1])
    x = v / np.linalg.norm(v, axis=1, keepdims=True)
    target = placed.apply(v * [1.1, 0.95, 1.05] + 0.1 * np.exp(-5 * np.sum(
        (x - [1, 0, 0]) ** 2, 1))[:, None] * x)
    _write_image_target(tmp_path, target, f, convention="opengl")
    cfg = fit.FitConfig.from_dict({"steps": 40, "resolution": 48, "deformation.lr_j": 0.01,
                                   "deformation.lr_w": 0.015})
    result = fit.fit_images(template, tmp_path, cfg, progress=False)
    to_world = result.alignment.inverse()
    assert to_world.scale == pytest.approx(1.8 * 1.03, rel=0.08)
    np.testing.assert_allclose(to_world.translation, placed.translation, atol=0.15)
    iou = fit_outputs._silhouette_iou(template, result.vertices, result.reference)
    iou0 = fit_outputs._silhouette_iou(template, template.vertices, result.reference)
    assert iou > 0.95 and iou >= iou0
    assert _relative_chamfer(template, to_world.apply(result.vertices), target, f) < 0.02


def test_cli_fit_writes_every_output(tmp_path):
    from hew.cli import main

    v, f = _lumpy(2)
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "template.obj")
    moved = fit.Similarity(3.0, _random_rotation(np.random.default_rng(3)), [1, 2, 3])
    trimesh.Trimesh(moved.apply(v * [1.1, 1, 1]), f, process=False).export(tmp_path / "scan.ply")
    out = tmp_path / "out"
    args = ["fit", "--target", str(tmp_path / "scan.ply"), "--template",
            str(tmp_path / "template.obj"), "--out", str(out), "--steps", "5",
            "--resolution", "48", "--quiet"]
    assert main(args) == 0
    for name in ("avatar.obj", "avatar.mtl", "avatar.glb", "metrics.json", "alignment.json",
                 "preview.png", "turntable.gif", "config.yaml"):
        assert (out / name).exists(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["chamfer"]["relative"] < 0.05
    assert m["self_intersection"]["ratio"] == 0.0
    assert 0.9 < m["normal_consistency"] <= 1.0
    assert main(args) == 1  # a finished run is not overwritten without --force
    assert main([*args, "--force", "--no-turntable"]) == 0


@pytest.mark.parametrize("case", ["directory obj", "npz without keys", "landmarks wrong shape",
                                  "landmarks not an object", "point cloud", "cameras list",
                                  "cameras directory"])
def test_cli_reports_bad_inputs_without_traceback(tmp_path, capsys, rng, case):
    """Expected failures end in one message and exit 1 (an exception escaping main() would be
    a traceback)."""
    from hew.cli import main

    v, f = _lumpy(1)
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "template.obj")
    scan = tmp_path / "scan.ply"
    trimesh.Trimesh(v * rng.uniform(0.9, 1.1, 3), f, process=False).export(scan)
    fit_args = ["fit", "--template", str(tmp_path / "template.obj"), "--out",
                str(tmp_path / "out"), "--steps", "1", "--resolution", "24", "--quiet"]
    if case == "directory obj":
        (tmp_path / "x.obj").mkdir()
        argv, words = [*fit_args, "--target", str(tmp_path / "x.obj")], "is a directory"
    elif case == "npz without keys":
        np.savez(tmp_path / "t.npz", vertices=v)
        argv, words = ["eval", str(tmp_path / "t.npz")], "lacks the arrays ['faces', 'meta_json']"
    elif case.startswith("landmarks"):
        lm = tmp_path / "lm.json"
        data = (rng.normal(size=(5, 3)).tolist() if case.endswith("object")
                else {"ids": [1, 4, 33], "positions": rng.normal(size=(3, 2)).tolist()})
        lm.write_text(json.dumps(data))
        argv = [*fit_args, "--target", str(scan), "--target-landmarks", str(lm)]
        words = "must be a JSON object" if case.endswith("object") else "3 rows of 3 finite"
    elif case == "point cloud":
        trimesh.PointCloud(v).export(tmp_path / "cloud.ply")
        argv, words = [*fit_args, "--target", str(tmp_path / "cloud.ply")], "is a point cloud"
    else:
        target = tmp_path / "views"
        target.mkdir()
        if case == "cameras list":
            (target / "cameras.json").write_text(json.dumps([{"mask": "m.png"}]))
            words = "must hold a JSON object"
        else:
            (target / "cameras.json").mkdir()
            words = "is a directory, not cameras.json"
        argv = [*fit_args, "--target-images", str(target)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err, err


def test_cli_warns_at_a_low_final_silhouette_iou(capsys, rng):
    from hew.cli import _print_fit_summary

    low = float(rng.uniform(0.0, 0.7))
    _print_fit_summary({"silhouette_iou": low}, "out")
    err = capsys.readouterr().err
    assert f"warning: the avatar's silhouettes overlap the reference views by IoU {low:.2f}" in err
    assert "check the cameras" in err
    # a mesh target (it has a chamfer) has no cameras: the advice is about the mesh
    (warning,) = fit.fit_warnings({"silhouette_iou": low, "chamfer": {"relative": 0.01}})
    assert "more than a head" in warning and "cameras" not in warning, warning
    _print_fit_summary({"silhouette_iou": float(rng.uniform(0.9, 1.0))}, "out")
    assert "warning" not in capsys.readouterr().err


def test_short_demo_fit_keeps_the_closed_lips_apart(rng):
    """The built-in head fitted to the demo character (in the template's frame) for a few
    steps: without the penetration term the closed lips and the mouth cavity behind them press
    through each other within 20 steps; with it (the default) they stay apart."""
    from hew.mesh import quality
    from hew.run.demo import demo_character
    from hew.templates import get_template

    template = get_template("makehuman")
    character = demo_character(template)
    target = character["template_frame"].apply(character["vertices"])
    seed = int(rng.integers(1 << 16))
    ratios = {}
    for name, extra in (("off", {"regularizers.penetration": 0.0}), ("default", {})):
        cfg = fit.FitConfig.from_dict({"steps": 20, "resolution": 64, "views": 16,
                                       "deformation.symmetrize": True, "seed": seed, **extra})
        result = fit.fit_mesh(template, target, character["faces"], cfg, align=False,
                              progress=False)
        mask = quality.self_intersecting_faces(result.vertices, template.faces)
        ratios[name] = float(mask.mean())
        if name == "off":
            mouth = template.part_mask(["lips", "mouth_interior"])
            assert mask[mouth].sum() > 0.8 * mask.sum()  # the case this test is about
    assert ratios["off"] > 0.005, ratios
    assert ratios["default"] < 0.001, ratios


def test_detected_eye_and_lip_contours_do_not_pull_the_rims(rng, monkeypatch):
    """A detection lifts the eye and inner-lip contours off the rims (into the socket or mouth
    behind, or onto the lid: 2.2 % of the head height on the demo character's eyes) while the
    built-in table has them on the rims, and the alignment's 3x-median filter lets such
    offsets through: L_lmk must not pull the template's rims after them. Target: the template
    itself, its "detected" landmarks the table's own with 2 mm noise, the opening contours
    pushed 3-5 mm into the head."""
    from hew.landmarks import OPENING_CONTOURS
    from hew.templates import get_template

    template = get_template("makehuman")
    ids = template.landmarks.ids
    on = template.landmarks.faces >= 0
    pos = template.landmark_positions()[on] + rng.normal(scale=2e-3, size=(int(on.sum()), 3))
    rim = np.isin(ids[on], list(OPENING_CONTOURS))
    assert rim.sum() == len(OPENING_CONTOURS)
    push = rng.uniform(0.003, 0.005, size=int(rim.sum()))
    pos[rim, 2] -= push

    def detected(vertices, faces):
        return {"ids": ids[on], "positions": pos}, {"found": True, "seconds": 0.0}

    monkeypatch.setattr(fit_loop, "detect_target_landmarks", detected)
    cfg = fit.FitConfig(steps=12, resolution=64, views=16, seed=int(rng.integers(1 << 16)))
    result = fit.fit_mesh(template, template.vertices, template.faces, cfg, align=False,
                          progress=False)
    pulled = -(template.landmark_positions(result.vertices)[on]
               - template.landmark_positions()[on])[rim, 2].mean()
    # measured (seed 1): pulled in by 49 % of the push when L_lmk used them, 28 % without
    assert pulled < 0.4 * push.mean(), (pulled, push.mean())


def _landmarks_off_by(template, rng, far: int, factor: float):
    """The table's surface landmarks (rows) each moved by 4 mm in a random direction, ``far``
    of them (not on the opening contours) by ``factor`` times that: (rows, positions, the far
    rows, the opening contours' rows)."""
    from hew.landmarks import OPENING_CONTOURS

    rows = np.nonzero(template.landmarks.faces >= 0)[0]
    opening = rows[np.isin(template.landmarks.ids[rows], list(OPENING_CONTOURS))]
    pick = rng.choice(np.nonzero(~np.isin(rows, opening))[0], size=far, replace=False)
    d = rng.normal(size=(len(rows), 3))
    d *= 0.004 / np.linalg.norm(d, axis=1, keepdims=True)
    d[pick] *= factor
    return rows, template.landmark_positions()[rows] + d, rows[pick], opening


def test_a_doubtful_reading_pulls_with_fewer_of_its_far_landmarks(rng, monkeypatch):
    """L_lmk leaves out landmarks farther than 3x the median from the aligned template's, and
    for a doubtful reading (``doubtful_detection``) farther than 2x: the ogre's misread brow
    landmarks folded its eyelid at 3x."""
    from hew.templates import get_template

    template = get_template("makehuman")
    rows, pos, far, opening = _landmarks_off_by(template, rng, 6, rng.uniform(2.2, 2.8))
    kept, _ = fit.detected_landmark_targets(template, rows, pos)
    assert len(kept) == len(rows) - len(opening)  # 3x keeps them
    kept, _ = fit.detected_landmark_targets(template, rows, pos,
                                            fit_loop.DOUBTFUL_LANDMARK_RESIDUAL_GATE)
    assert len(kept) == len(rows) - len(opening) - len(far)
    assert not np.isin(far, kept).any()

    ids = template.landmarks.ids[rows]
    cfg = fit.FitConfig(steps=1, resolution=32, views=4)
    for doubtful, gate, count in ((False, 3.0, len(rows) - len(opening)),
                                  (True, 2.0, len(rows) - len(opening) - len(far))):
        def detected(vertices, faces, low=doubtful):
            return {"ids": ids, "positions": pos}, {"found": True, "low_confidence": low,
                                                    "seconds": 0.0}

        monkeypatch.setattr(fit_loop, "detect_target_landmarks", detected)
        result = fit.fit_mesh(template, template.vertices, template.faces, cfg, align=False,
                              progress=False, symmetrize_detected=False,
                              calibrate_detected=False)
        assert result.alignment_info["landmark_targets"] == {
            "kept": count, "of": len(rows), "residual_gate": gate}


def test_landmark_spread_weights_give_a_scattered_detection_less_pull(rng):
    """L_lmk's weight of a detected landmark is the inverse of its fused views' variance
    (floored at the fusion's rejection radius), mean 1; a landmark of unknown spread (NaN: one
    view placed it) counts as the most scattered one kept."""
    from hew.landmarks.mesh import FUSION_FLOOR

    interocular = float(rng.uniform(0.03, 70.0))  # any units
    spread = rng.uniform(0.0, 0.1, size=40) * interocular
    spread[rng.choice(40, size=3, replace=False)] = np.nan
    w = fit.landmark_spread_weights(spread, interocular)
    assert w.shape == (40,) and np.all(np.isfinite(w)) and w.mean() == pytest.approx(1.0)
    known = np.isfinite(spread)
    order = np.argsort(spread[known])
    assert np.all(np.diff(w[known][order]) <= 0)  # more scatter, less pull
    expected = 1.0 / (spread[known] ** 2 + (FUSION_FLOOR * interocular) ** 2)
    np.testing.assert_allclose(w[known] / w[known].max(), expected / expected.max())
    at_max = 1.0 / (spread[known].max() ** 2 + (FUSION_FLOOR * interocular) ** 2)
    np.testing.assert_allclose(w[~known] / w[known].max(), at_max / expected.max())
    # the same detection in other units weighs alike
    np.testing.assert_allclose(fit.landmark_spread_weights(spread * 1000.0, interocular * 1000.0),
                               w)
    with pytest.raises(fit.FitError, match="interocular"):
        fit.landmark_spread_weights(spread, 0.0)


def test_calibrated_targets_cancel_the_detectors_own_offsets(rng):
    """A detector that places each landmark off the table by its own convention (about the
    same surface offset on any head) reads the template off by that offset too: the
    calibrated targets are the target's true landmarks, on the target's surface; landmarks the
    template's reading lacks are left out."""
    from hew.mesh.query import closest_points
    from hew.templates import get_template

    template = get_template("makehuman")
    # the target: the template scaled up by 5 % (its surface curves less)
    target = template.vertices * 1.05
    on = np.flatnonzero(template.landmarks.faces >= 0)
    rows = rng.choice(on, size=60, replace=False)
    table = template.landmark_positions()[rows]
    truth = template.landmark_positions(target)[rows]
    direction = rng.normal(size=(60, 3))
    offset = 3e-3 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
    missing = rng.choice(60, size=5, replace=False)
    seen = np.setdiff1d(np.arange(60), missing)
    read = closest_points(table + offset, template.vertices, template.faces)[2]
    detected = closest_points(truth + offset, target, template.faces)[2]
    reading = {"ids": template.landmarks.ids[rows[seen]], "positions": read[seen]}
    got_rows, got = fit.calibrated_landmark_targets(template, rows, detected, reading, target,
                                                    template.faces)
    np.testing.assert_array_equal(got_rows, rows[seen])
    assert closest_points(got, target, template.faces)[0].max() < 1e-9  # on the surface
    before = np.linalg.norm(detected[seen] - truth[seen], axis=1).mean()
    after = np.linalg.norm(got - truth[seen], axis=1).mean()
    # measured (seed of this test): 2.43 mm -> 0.018 mm
    assert after < 0.2 * before, (before, after)


def test_template_reading_is_cached_by_what_it_depends_on(rng, monkeypatch, tmp_path):
    """The template's reading is made once and read back (positions bit for bit); another
    setting (no symmetrisation) or a damaged file reads the template again."""
    from hew import landmarks as LM
    from hew.fit import loop
    from hew.landmarks.mesh import MeshLandmarks
    from hew.templates import get_template

    template = get_template("makehuman")
    on = (template.landmarks.faces >= 0) & (template.landmarks.ids < 468)
    ids = template.landmarks.ids[on]
    calls = []

    def detect_mesh(vertices, faces, what="mesh", **kwargs):
        calls.append(what)
        return MeshLandmarks(
            ids=ids, faces=np.zeros(len(ids), np.int32), barycentric=np.zeros((len(ids), 3)),
            positions=template.landmark_positions()[on] + rng.normal(scale=2e-3,
                                                                     size=(len(ids), 3)),
            spread=np.full(len(ids), 1e-3), observations=np.full(len(ids), 13), views=13,
            views_tried=13, confidence=0.9, front=np.array([0.0, 0.0, 1.0]),
            up=np.array([0.0, 1.0, 0.0]), interocular=0.06)

    monkeypatch.setattr(LM, "detect_mesh", detect_mesh)
    monkeypatch.setattr(loop, "_reading_cache_dir", lambda: tmp_path)
    first, info = fit.template_reading(template)
    again, info_again = fit.template_reading(template)
    assert len(calls) == 1 and not info["cached"] and info_again["cached"]
    np.testing.assert_array_equal(again["ids"], first["ids"])
    np.testing.assert_array_equal(again["positions"], first["positions"])
    assert info_again["landmark_symmetry"] == info["landmark_symmetry"]
    other, _ = fit.template_reading(template, symmetrize=False)
    assert len(calls) == 2
    assert not np.allclose(other["positions"], first["positions"])
    for f in tmp_path.glob("*.npz"):
        f.write_bytes(b"damaged")
    fit.template_reading(template)
    assert len(calls) == 3


def test_fit_mesh_calibrates_and_weighs_the_detected_landmarks(rng, monkeypatch, tmp_path):
    """fit_mesh reads the template with the target's detector and moves the target's detected
    landmarks by the template's offsets: a target that is the template itself, read by a
    detector that puts every landmark 3-5 mm off the table, keeps its landmarks in place
    (uncalibrated, L_lmk pulls them after the detector's offsets)."""
    from hew import landmarks as LM
    from hew.landmarks.mesh import MeshLandmarks
    from hew.templates import get_template

    template = get_template("makehuman")
    on = (template.landmarks.faces >= 0) & (template.landmarks.ids < 468)
    ids = template.landmarks.ids[on]
    direction = rng.normal(size=(len(ids), 3))
    offset = direction / np.linalg.norm(direction, axis=1, keepdims=True) * rng.uniform(
        0.003, 0.005, size=(len(ids), 1))
    spread = rng.uniform(0.001, 0.004, size=len(ids))
    noise = rng.normal(scale=1e-3, size=(len(ids), 3))  # the target's reading's own
    calls = []
    doubtful = []  # set: the target's reading disagrees with its surface

    def detect_mesh(vertices, faces, what="mesh", **kwargs):
        calls.append(what)
        positions = template.landmark_positions(vertices)[on] + offset
        if what == "target":
            positions = positions + noise
        return MeshLandmarks(
            ids=ids, faces=np.zeros(len(ids), np.int32), barycentric=np.zeros((len(ids), 3)),
            positions=positions, spread=spread,
            observations=np.full(len(ids), 13), views=13, views_tried=13, confidence=0.9,
            front=np.array([0.0, 0.0, 1.0]), up=np.array([0.0, 1.0, 0.0]), interocular=0.06,
            info={"depth_agreement": not (doubtful and what == "target")})

    monkeypatch.setattr(LM, "detect_mesh", detect_mesh)
    from hew.fit import loop

    monkeypatch.setattr(loop, "_reading_cache_dir", lambda: tmp_path)  # not the user's cache
    pulled = []
    fit_views = loop.fit_views

    def recording_fit_views(*args, **kwargs):
        pulled.append((kwargs["landmark_rows"], kwargs["landmark_weights"]))
        return fit_views(*args, **kwargs)

    monkeypatch.setattr(loop, "fit_views", recording_fit_views)
    cfg = fit.FitConfig(steps=12, resolution=64, views=16, seed=int(rng.integers(1 << 16)))
    moved = {}
    for calibrate in (True, False):
        result = fit.fit_mesh(template, template.vertices, template.faces, cfg, align=False,
                              progress=False, symmetrize_detected=False,
                              calibrate_detected=calibrate, weigh_detected=True)
        shift = template.landmark_positions(result.vertices)[on] - template.landmark_positions()[on]
        # how far along the detector's offsets the landmarks went
        moved[calibrate] = float(np.mean(np.sum(shift * offset, axis=1)
                                         / np.linalg.norm(offset, axis=1)))
    # each landmark L_lmk pulls weighs by the inverse of its detection's variance
    rows, weights = pulled[0]
    spread_of = dict(zip(ids.tolist(), spread.tolist(), strict=True))
    np.testing.assert_allclose(weights, fit.landmark_spread_weights(
        np.array([spread_of[int(i)] for i in template.landmarks.ids[rows]]), 0.06))
    # the template is read once by the same detection, for the calibrated fit only
    assert calls == ["target", f"template {template.name!r}", "target"], calls
    # measured (seed of this test): calibrated -0.009 mm, uncalibrated 0.33 mm in 12 steps
    assert moved[False] > 1e-4 and abs(moved[True]) < 0.2 * moved[False], moved
    # a doubtful reading is not calibrated: its error is its own, not the template's
    doubtful.append(True)
    calls.clear()
    result = fit.fit_mesh(template, template.vertices, template.faces, cfg, align=False,
                          progress=False, symmetrize_detected=False, calibrate_detected=True)
    assert calls == ["target"], calls
    assert "skipped" in result.alignment_info["template_reading"]
