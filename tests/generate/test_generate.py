"""hew.generate and the generate / edit / texture commands, offline: tiny random diffusers models
written to disk (tests/tiny_models.py) and loaded through the real code path, the built-in
MakeHuman head rendered at 48 px, a few iterations per run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from tiny_models import build_tiny_models, write_tiny_controlnet

from hew import generate as P
from hew.generate import api as gen_api
from hew.generate import config as gen_config
from hew.guidance import CONTOUR_GROUPS, GuidanceUnavailable, palette
from hew.guidance import condition as cond_mod
from hew.run import outputs
from hew.templates import get_template

SMALL = {"resolution": 48, "texture_size": 32, "preview_resolution": 32, "turntable_frames": 2,
         "turntable_resolution": 32, "preview_every": 1000, "checkpoint_every": 1000,
         "device": "cpu", "texture_from": 0.5}


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    return build_tiny_models(tmp_path_factory.mktemp("tiny_sd"))


@pytest.fixture(scope="module")
def template():
    return get_template("makehuman")


def model_flags(models) -> list[str]:
    return ["--sd-model", models["base"], "--vae", models["vae"], "--controlnet",
            models["controlnet"]]


class _StopRun(Exception):
    """Ends a run after step 1's checkpoint: a run in progress."""


def _run_in_progress(out, cfg) -> None:
    """Start ``hew generate`` into ``out`` and stop it after step 1's checkpoint."""

    def stop(step, record, pipe):
        if step == 1:
            raise _StopRun

    with pytest.raises(_StopRun):
        P.generate("a goblin", out, cfg, progress=False, callback=stop)


def small_config(models, **overrides) -> P.GenerateConfig:
    return P.GenerateConfig.from_preset("quick", prompt="a goblin", models=dict(models),
                                        **{**SMALL, **overrides})


def small_flags(steps: int) -> list[str]:
    return ["--steps", str(steps), "--resolution", "48", "--texture-size", "32", "--device",
            "cpu", "--quiet", "--set", "preview_resolution=32", "--set", "turntable_frames=2",
            "--set", "turntable_resolution=32"]


@pytest.fixture(scope="module")
def generated(tiny_models, tmp_path_factory):
    """`hew generate` run for 4 iterations (geometry, geometry, geometry, texture)."""
    from hew.cli import main

    out = tmp_path_factory.mktemp("gen") / "goblin"
    args = ["generate", "a goblin", "--out", str(out), *model_flags(tiny_models),
            *small_flags(4), "--preview-every", "2", "--checkpoint-every", "2"]
    assert main(args) == 0
    return out, args


# --------------------------------------------------------------------------------------------
# generate, edit, texture end to end


def test_generate_writes_every_output(generated, template):
    from hew.mesh.io import glb_accessor, read_glb, read_image, read_obj

    out, args = generated
    for name in ("avatar.obj", "avatar.mtl", "albedo.png", "avatar.glb", "landmarks.json",
                 "parts.json", "config.yaml", "metrics.json", "turntable.gif",
                 "previews/step_000002.png", "previews/final.png", "checkpoints/step_000002.pt",
                 gen_config.STATE_FILE, gen_config.TEMPLATE_FILE):
        assert (out / name).exists(), name
    m = json.loads((out / "metrics.json").read_text())
    assert m["steps"] == 4 and m["prompt"] == "a goblin"
    assert 0.0 <= m["self_intersection"]["ratio"] < 0.05
    assert m["landmark_drift"]["mean"] >= 0.0
    assert set(m["final_losses"]) == {"geometry", "texture"}
    assert {"sds", "landmark", "contour"} <= set(m["final_losses"]["geometry"])
    for key in ("iteration_ms", "guidance_ms_per_iteration", "engine_ms_per_iteration"):
        assert m["timings"][key] > 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["steps"] == 4 and cfg["resolution"] == 48 and cfg["prompt"] == "a goblin"
    assert P.GenerateConfig.from_dict(cfg).to_dict() == cfg
    # the avatar keeps the template's topology, UVs, landmarks and morph targets
    mesh = read_obj(out / "avatar.obj")
    assert mesh["vertices"].shape == template.vertices.shape
    np.testing.assert_array_equal(mesh["faces"], template.faces)
    assert read_image(out / "albedo.png").shape[:2] == (32, 32)
    gltf, blob = read_glb(out / "avatar.glb")
    prim = gltf["meshes"][0]["primitives"][0]
    assert len(prim["targets"]) == len(template.blendshapes)
    assert glb_accessor(gltf, blob, prim["targets"][0]["POSITION"]).shape[1] == 3
    lm = json.loads((out / "landmarks.json").read_text())
    assert len(lm["ids"]) == len(template.landmarks)
    # a finished run is not overwritten without --force
    from hew.cli import main

    assert main(args) == 1


FACE_CHECK_KEYS = {"face_found", "resolution", "views", "error"}  # as hew eval documents them


@pytest.mark.parametrize("mediapipe", [True, False], ids=["mediapipe", "no_mediapipe"])
def test_text_run_metrics_and_summary_hold_the_face_check(tiny_models, tmp_path, capsys,
                                                          monkeypatch, mediapipe):
    """`hew generate`'s metrics.json holds the face check of the avatar (as a fit's does), and
    the summary prints its line; without MediaPipe it reads n/a, the run still succeeds."""
    from hew import landmarks as LM
    from hew.cli import main
    from hew.landmarks import mesh as lm_mesh

    if not mediapipe:
        def missing(*args, **kwargs):
            raise LM.LandmarksUnavailable("mediapipe is not installed")
        monkeypatch.setattr(lm_mesh, "face_check", missing)
    out = tmp_path / "goblin"
    assert main(["generate", "a goblin", "--out", str(out), *model_flags(tiny_models),
                 *small_flags(1), "--no-turntable"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    printed = capsys.readouterr().out
    line = [row for row in printed.splitlines() if row.startswith("face check")]
    assert len(line) == 1, printed
    if mediapipe:
        assert set(m["face_check"]) == FACE_CHECK_KEYS
        assert [v["azimuth"] for v in m["face_check"]["views"]] == [0.0, 45.0, -45.0]
        assert "landmark error / interocular" in line[0] and "+45°" in line[0], line
        assert m["timings"]["face_check_seconds"] > 0
    else:
        assert m["face_check"]["face_found"] is None and "unavailable" in m["face_check"]
        assert "n/a (mediapipe is not installed)" in line[0], line


def _vector_field(avatar_dir) -> np.ndarray:
    _, start, _ = P.load_avatar(avatar_dir)
    return (start["w"][:, :, None] * start["j"]).numpy()


def test_edit_changes_only_the_chosen_parts(generated, tiny_models, template, tmp_path):
    from hew.cli import main

    src, _ = generated
    out = tmp_path / "long_nose"
    args = ["edit", str(src), "--prompt", "a goblin with a long nose", "--parts", "nose,ears",
            "--out", str(out), *model_flags(tiny_models), *small_flags(2),
            "--set", "deformation.lr_j=0.05", "--set", "deformation.lr_w=0.05"]
    assert main(args) == 0
    for name in ("avatar.obj", "albedo.png", "avatar.glb", "metrics.json", "previews/final.png"):
        assert (out / name).exists(), name
    before, after = _vector_field(src), _vector_field(out)
    inside = template.part_mask(["nose", "ears"])
    np.testing.assert_array_equal(after[~inside], before[~inside])
    changed = np.abs(after - before).reshape(len(inside), -1).max(1) > 1e-6
    assert changed[inside].mean() > 0.5
    # the texture is kept
    _, s0, _ = P.load_avatar(src)
    _, s1, _ = P.load_avatar(out)
    assert torch.equal(s0["texture"], s1["texture"])
    assert json.loads((out / "metrics.json").read_text())["parts"] == ["nose", "ears"]


def test_texture_only_in_a_region(generated, tiny_models, template, tmp_path):
    from hew.cli import main

    src, _ = generated
    out = tmp_path / "red_lips"
    args = ["texture", str(src), "--prompt", "a goblin with red lips", "--parts", "lips",
            "--out", str(out), *model_flags(tiny_models), *small_flags(2),
            "--set", "lr_texture=0.2"]
    assert main(args) == 0
    _, s0, _ = P.load_avatar(src)
    _, s1, _ = P.load_avatar(out)
    for k in ("j", "w", "centroids"):  # geometry fixed
        assert torch.equal(s0[k], s1[k]), k
    region = P.uv_region_mask(template, template.part_mask("lips"), 32)[..., 0].bool()
    assert 0 < int(region.sum()) < region.numel() // 2
    diff = (s1["texture"] - s0["texture"]).abs().amax(-1)
    assert float(diff[~region].max()) == 0.0
    assert float(diff[region].max()) > 1e-3
    from hew.mesh.io import read_obj

    np.testing.assert_array_equal(read_obj(out / "avatar.obj")["vertices"],
                                  read_obj(src / "avatar.obj")["vertices"])


def test_mismatched_controlnet_is_refused_before_writing(tiny_models, tmp_path, capsys):
    from hew.cli import main

    bad = write_tiny_controlnet(tmp_path / "sdxl_like", cross_attention_dim=48)
    out = tmp_path / "goblin"
    args = ["generate", "a goblin", "--out", str(out), "--sd-model", tiny_models["base"],
            "--vae", tiny_models["vae"], "--controlnet", bad, *small_flags(1)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert f"the ControlNet {bad}" in err and f"the UNet of {tiny_models['base']}" in err, err
    assert "cross_attention_dim 48 vs 32" in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["generate", "edit", "texture"])
def test_unknown_part_is_reported_before_the_models_load(template, monkeypatch, tmp_path, capsys,
                                                         command):
    """Models that do not exist: a command that loaded them before checking its parts would
    report them missing instead."""
    from hew.cli import main

    monkeypatch.setattr(gen_api, "load_avatar", lambda avatar_dir: (
        template, {}, {"deformation": {"mode": "jw"}, "template": "makehuman"}))
    missing = str(tmp_path / "no_such_models")
    head = (["generate", "a goblin"] if command == "generate"
            else [command, str(tmp_path / "avatar"), "--prompt", "a goblin"])
    out = tmp_path / "out"
    args = [*head, "--parts", "nose,snout", "--out", str(out), "--sd-model", missing, "--vae",
            missing, "--controlnet", missing, *small_flags(1)]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "unknown parts ['snout']" in err and "'nose'" in err and "Traceback" not in err, err
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# Where the painted albedo lands in the exported files (read back by trimesh alone)

RED, GREEN, BLUE = (0.9, 0.1, 0.1), (0.1, 0.9, 0.1), (0.1, 0.1, 0.9)
# A front half-orbit; texture_ambient 1 makes the rendered colour the albedo itself.
PAINT = {"steps": 12, "resolution": 96, "device": "cpu", "turntable": False,
         "texture_ambient": 1.0, "cameras.azimuth_range": [-40, 40],
         "cameras.elevation_range": [-15, 15],
         "lr_texture": 0.3, "preview_resolution": 32}
PAINT_FLAGS = ["--quiet"] + [a for k, v in PAINT.items() for a in ("--set", f"{k}={json.dumps(v)}")]


class PaintByPart:
    """A stand-in for the guidance that pulls every rendered pixel towards RED where a face of
    ``part`` is under it and GREEN elsewhere (the pipeline's cameras recorded as it draws them,
    the faces under each pixel rasterized again): after a texture run the albedo holds the
    part's colour wherever the texture op put that part, so the exports show where it went."""

    def __init__(self, template, part: str):
        self.part = torch.as_tensor(template.part_mask(part))
        self.pipe = None

    def attach(self, pipe) -> None:
        self.pipe = pipe
        draw = pipe.sample_cameras

        def record(batch):
            self.cameras = draw(batch)
            return self.cameras

        pipe.sample_cameras = record

    def __call__(self, images, condition, azimuth, elevation, step, steps):
        from hew import render

        cams = self.cameras.to(images.device)
        rast = render.rasterize(cams.clip_positions(self.pipe.vertices()), self.pipe.faces,
                                images.shape[1])
        face = rast[..., 3].long() - 1
        target = torch.where(self.part[face.clamp_min(0)][..., None], images.new_tensor(RED),
                             images.new_tensor(GREEN))
        return (((images - target) ** 2) * (face >= 0)[..., None]).sum(), {}


def paint_everything(colour):
    """A stand-in guidance pulling every pixel towards ``colour`` (the background has no
    gradient: only what the texture op samples on the head moves)."""
    def guidance(images, condition, azimuth, elevation, step, steps):
        return ((images - images.new_tensor(colour)) ** 2).sum(), {}
    return guidance


def _coloured(colours: np.ndarray, rgb) -> np.ndarray:
    """[F] bool: which faces read back as ``rgb`` (the brightest channel well above the rest)."""
    c = colours.astype(np.int64)
    k = int(np.argmax(rgb))
    others = np.delete(c, k, axis=1)
    return (c[:, k] > 150) & (others.max(1) < 100)


@pytest.fixture(scope="module")
def painted_lips(tmp_path_factory, template):
    """An avatar whose albedo (128², grey at first) a texture run painted RED on the lips and
    GREEN elsewhere, as the renders saw them."""
    cfg = P.GenerateConfig.from_preset("texture", prompt="red lips", texture_size=128, **PAINT)
    guide = PaintByPart(template, "lips")
    pipe = P.AvatarPipeline(template, guide, cfg)
    guide.attach(pipe)
    out = tmp_path_factory.mktemp("paint") / "lips"
    pipe.run(out, progress=False)
    return out, pipe.vertices().double().cpu().numpy()


def test_painted_albedo_lands_on_its_faces_in_the_exports(painted_lips, template):
    """OBJ + MTL + PNG and GLB, each read by trimesh with its own UV convention: the lips'
    colour is on the lips' faces (the ones the renders showed), nowhere else."""
    from uv_readback import face_colours

    out, verts = painted_lips
    lips = template.part_mask("lips")
    for name in ("avatar.obj", "avatar.glb"):
        colours = face_colours(out / name, verts, template.faces)
        red, green = _coloured(colours, RED), _coloured(colours, GREEN)
        assert red[lips].mean() > 0.5, name  # some lips faces face away from every view
        assert red[~lips].mean() < 0.02, name
        assert green[~lips].mean() > 0.5, name


def test_template_texture_init_renders_on_its_faces(template):
    """texture_init: template, rendered as the texture steps render it (the pipeline's UVs and
    albedo through render.shade): the template's lip colour lands on the lips' pixels."""
    from hew import render
    from hew.render.cameras import orbit_cameras

    cfg = P.GenerateConfig.from_preset("texture", prompt="lips", texture_size=256,
                                       texture_init="template", **PAINT)
    pipe = P.AvatarPipeline(template, paint_everything(BLUE), cfg)
    lips = template.part_mask("lips")
    centre = template.vertices[template.faces[lips]].reshape(-1, 3).mean(0)
    cams = orbit_cameras(0.0, 0.0, 0.25, 30.0, target=centre.astype(np.float32), near=0.01,
                         far=1.0)
    out = render.shade(pipe.vertices(), pipe.faces, cams, 64, "textured", uv=pipe._uv(),
                       uv_tri=pipe._uv_faces(), tex=pipe.albedo(), ambient=1.0)
    face = out["rast"][0, ..., 3].long().numpy() - 1
    on_lips = (face >= 0) & lips[np.maximum(face, 0)]
    elsewhere = (face >= 0) & ~on_lips
    assert on_lips.sum() > 100 and elsewhere.sum() > 1000
    lip_coloured = out["image"][0, ..., 1].detach().numpy() < 0.5  # lips green 0.38, skin 0.62
    assert lip_coloured[on_lips].mean() > 0.9
    assert lip_coloured[elsewhere].mean() < 0.02


def _far_in_uv(template, faces: np.ndarray, texels: float, size: int) -> np.ndarray:
    """[F] bool: faces whose UV centroid lies more than ``texels`` texels of a ``size``² map
    from every point of the UV triangles of ``faces`` (sampled densely): the texels a part edit
    may touch (uv_region_mask's texels within one texel of its triangles, read at the centroid's
    texel) end nearer."""
    from scipy.spatial import cKDTree

    a, b = np.meshgrid(np.linspace(0, 1, 12), np.linspace(0, 1, 12))
    keep = a + b <= 1
    bary = np.stack([a[keep], b[keep], 1 - a[keep] - b[keep]], 1)  # [S, 3]
    corners = template.uv[template.uv_faces[faces]]  # [P, 3, 2]
    points = np.einsum("sk,pkd->psd", bary, corners).reshape(-1, 2)
    centroids = template.uv[template.uv_faces].mean(1)
    return cKDTree(points).query(centroids)[0] > texels / size


def _bilinear_taps(uv: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns [N, 4] of the texels a wrapped bilinear lookup at ``uv`` [N, 2] reads
    (texel (i, j) centred at ((j + .5) / size, 1 - (i + .5) / size), as hew.render.texture)."""
    j0 = np.floor(uv[:, 0] * size - 0.5).astype(np.int64)
    i0 = np.floor((1 - uv[:, 1]) * size - 0.5).astype(np.int64)
    rows = np.stack([i0, i0, i0 + 1, i0 + 1], 1) % size
    cols = np.stack([j0, j0 + 1, j0, j0 + 1], 1) % size
    return rows, cols


@pytest.mark.parametrize("size", [32, 128])
def test_uv_region_mask_holds_every_texel_a_lookup_in_the_part_reads(template, rng, size):
    """Random points in every part's UV triangles: each of their four bilinear taps is in the
    part's region (no seam of unpainted texels at its border, slivers included)."""
    uv = template.uv[template.uv_faces]
    for name in template.part_names:
        part = np.flatnonzero(template.part_mask(name))
        if len(part) == 0:
            continue
        region = P.uv_region_mask(template, part, size)[..., 0].numpy() > 0
        bary = rng.dirichlet(np.ones(3), size=(len(part), 8))  # [P, 8, 3]
        points = np.einsum("psk,pkd->psd", bary, uv[part]).reshape(-1, 2)
        rows, cols = _bilinear_taps(points, size)
        assert region[rows, cols].all(), (name, size, int((~region[rows, cols]).sum()))


def test_uv_region_mask_spills_little_onto_other_parts(template):
    """The nose's region of a 128² map reaches the UV-centroid texels of few other faces (its
    triangles' texels and one texel around them: 6.4 %; grown by 2 texels it was 14.9 %)."""
    size = 128
    nose = template.part_mask("nose")
    region = P.uv_region_mask(template, nose, size)[..., 0].numpy() > 0
    centroids = template.uv[template.uv_faces[~nose]].mean(1)
    col = np.clip(np.floor(centroids[:, 0] * size), 0, size - 1).astype(np.int64)
    row = np.clip(np.floor((1 - centroids[:, 1]) * size), 0, size - 1).astype(np.int64)
    spill = region[row, col].mean()
    assert 0.0 < spill < 0.08, spill


def test_texture_parts_lands_on_the_parts_in_the_exports(painted_lips, template, tmp_path,
                                                         monkeypatch):
    """``hew texture --parts nose`` painting BLUE, read back from the OBJ and the GLB: blue on
    the nose's faces, and every face away from the nose's UVs exactly as before; the source's
    128² albedo size is kept."""
    from uv_readback import face_colours

    from hew.cli import main
    from hew.mesh.io import read_image

    src, verts = painted_lips
    monkeypatch.setattr(gen_api, "load_guidance", lambda cfg, **_: paint_everything(BLUE))
    out = tmp_path / "blue_nose"
    assert main(["texture", str(src), "--prompt", "a blue nose", "--parts", "nose",
                 "--out", str(out), *PAINT_FLAGS]) == 0
    nose = template.part_mask("nose")
    # a texel the edit may change lies within one texel per axis of the nose's triangles
    # (sqrt 2), and a face's centroid reads the texel within sqrt(.5) of it: 2.5 texels
    far = _far_in_uv(template, nose, 2.5, 128)
    assert far.mean() > 0.5
    for name in ("avatar.obj", "avatar.glb"):
        before = face_colours(src / name, verts, template.faces)
        after = face_colours(out / name, verts, template.faces)
        assert _coloured(after, BLUE)[nose].mean() > 0.5, name
        np.testing.assert_array_equal(after[far], before[far], err_msg=name)
        spill = (after != before).any(1)[~nose].mean()
        print(f"{name}: non-nose faces changed {100 * spill:.2f} %, nose faces blue "
              f"{100 * _coloured(after, BLUE)[nose].mean():.1f} %")
        assert spill < 0.08, (name, spill)
    assert read_image(out / "albedo.png").shape[:2] == (128, 128)


def test_edit_and_texture_keep_the_albedo_size(painted_lips, tmp_path, monkeypatch):
    """edit and texture keep the source avatar's albedo size (128² here, not 1024²) unless
    --texture-size says otherwise."""
    from hew.cli import main
    from hew.mesh.io import read_image

    src, _ = painted_lips
    monkeypatch.setattr(gen_api, "load_guidance", lambda cfg, **_: paint_everything(BLUE))
    quick = ["--steps", "1", "--resolution", "32", "--device", "cpu", "--quiet",
             "--no-turntable", "--set", "preview_resolution=32"]
    assert main(["edit", str(src), "--prompt", "a longer nose", "--parts", "nose",
                 "--out", str(tmp_path / "edit"), *quick]) == 0
    _, s0, _ = P.load_avatar(src)
    _, s1, c1 = P.load_avatar(tmp_path / "edit")
    assert torch.equal(s1["texture"], s0["texture"]) and c1["texture_size"] == 128
    assert read_image(tmp_path / "edit" / "albedo.png").shape[:2] == (128, 128)
    assert main(["texture", str(src), "--prompt", "blue", "--from-scratch",
                 "--out", str(tmp_path / "scratch"), *quick]) == 0
    assert read_image(tmp_path / "scratch" / "albedo.png").shape[:2] == (128, 128)
    assert main(["texture", str(src), "--prompt", "blue", "--texture-size", "64",
                 "--out", str(tmp_path / "given"), *quick]) == 0
    assert read_image(tmp_path / "given" / "albedo.png").shape[:2] == (64, 64)


# --------------------------------------------------------------------------------------------
# Gradients, resume, NaN stop


def test_gradients_reach_j_w_and_texture(tiny_models, template):
    cfg = small_config(tiny_models, steps=2, normal_probability=0.0)
    pipe = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    assert pipe.stage_of(0) == "geometry" and pipe.stage_of(1) == "texture"
    j0 = pipe.parameters()["j"].detach().clone()
    record = pipe.step()
    assert record["stage"] == "geometry" and math.isfinite(record["sds"])
    for name in ("j", "w"):
        g = pipe.parameters()[name].grad
        assert g is not None and torch.isfinite(g).all() and float(g.abs().max()) > 0, name
    assert not torch.equal(pipe.parameters()["j"].detach(), j0)
    t0 = pipe.texture_logits.detach().clone()
    record = pipe.step()
    assert record["stage"] == "texture"
    g = pipe.texture_logits.grad
    assert torch.isfinite(g).all() and float(g.abs().max()) > 0
    assert not torch.equal(pipe.texture_logits.detach(), t0)


def test_resume_continues_exactly(tiny_models, template, tmp_path):
    """Interrupted after step 2 (its checkpoint written) and resumed in a new pipeline with a
    new guidance: the same parameters, texture and history as one run straight through."""
    cfg = small_config(tiny_models, steps=4, checkpoint_every=2, turntable=False)
    straight = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    straight.run(tmp_path / "a", progress=False)

    class Interrupt(Exception):
        """Stands in for a crash after step 2's checkpoint."""

    def stop(step, record, pipe):
        if step == 2:
            raise Interrupt

    first = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    with pytest.raises(Interrupt):
        first.run(tmp_path / "b", progress=False, callback=stop)
    assert not (tmp_path / "b" / "metrics.json").exists()
    with pytest.raises(P.GenerateError, match="resume"):
        P.AvatarPipeline(template, P.load_guidance(cfg), cfg).run(tmp_path / "b",
                                                                   progress=False)
    resumed = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    resumed.run(tmp_path / "b", resume=True, progress=False)
    a, b = straight.state_dict(), resumed.state_dict()
    assert a["step"] == b["step"] == 4
    for k in a["params"]:
        assert torch.equal(a["params"][k], b["params"][k]), k
    assert [r["stage"] for r in a["history"]] == ["geometry"] * 3 + ["texture"]
    assert [{k: v for k, v in r.items()} for r in a["history"]] == b["history"]
    assert torch.equal(a["contour"]["reference"], b["contour"]["reference"])


@pytest.mark.parametrize("bad", [2, 3])
def test_nan_stops_with_the_last_good_state(tiny_models, template, tmp_path, bad):
    """A NaN at step ``bad`` (2: geometry, 3: texture) stops the run with the state before it
    checkpointed and in the pipeline."""
    cfg = small_config(tiny_models, steps=5, turntable=False)
    guidance = P.load_guidance(cfg)

    def poisoned(images, condition, azimuth, elevation, step, total):
        loss, info = guidance(images, condition, azimuth, elevation, step, total)
        return (loss * math.nan if step == bad else loss), info

    poisoned.resolution = guidance.resolution
    poisoned.generator = guidance.generator
    pipe = P.AvatarPipeline(template, poisoned, cfg)
    assert pipe.stage_of(bad) == ("geometry" if bad == 2 else "texture")
    with pytest.raises(P.NonFiniteLossError, match=f"step {bad}"):
        pipe.run(tmp_path, progress=False)
    assert not (tmp_path / "metrics.json").exists()
    # the run in progress, its checkpoints with it, waits beside --out
    saved = sorted((outputs.partial_dir(tmp_path) / gen_config.CHECKPOINT_DIR).glob("step_*.pt"))
    assert [p.name for p in saved] == [f"step_{bad:06d}.pt"]
    data = torch.load(saved[0], weights_only=True)
    assert data["step"] == bad and len(data["history"]) == bad
    for k, v in pipe.parameters().items():  # the failed step changed nothing
        assert torch.isfinite(v).all() and torch.equal(data["params"][k], v.detach()), k
    # The run issues each step before reading the previous one back (step_async), so the bad
    # step was found after the next had run from it: both are undone, exactly. Clean
    # synchronous steps up to it give the same state and optimiser moments.
    clean = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    for _ in range(bad):
        clean.step()
    for k, v in clean.parameters().items():
        assert torch.equal(data["params"][k], v.detach().cpu()), k
    assert torch.equal(data["params"]["texture"], clean.texture_logits.detach().cpu())
    assert torch.equal(pipe.texture_logits, clean.texture_logits)
    for opt_a, opt_b, params in ((pipe.geometry_optimizer, clean.geometry_optimizer,
                                  lambda q: q.parameters()),
                                 (pipe.texture_optimizer, clean.texture_optimizer,
                                  lambda q: {"texture": q.texture_logits})):
        pa, pb = params(pipe), params(clean)
        assert {n for n, t in pa.items() if t in opt_a.state} == \
            {n for n, t in pb.items() if t in opt_b.state}
        for n, t in pa.items():
            if t in opt_a.state:
                for key in ("exp_avg", "exp_avg_sq"):
                    assert torch.equal(opt_a.state[t][key], opt_b.state[pb[n]][key]), (n, key)


def test_pipelined_steps_equal_synchronous_steps(tiny_models, template):
    """step_async (each step's read-back one step late) computes exactly what step() does."""
    cfg = small_config(tiny_models, steps=4)
    a = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    b = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    finished = []
    for _ in range(4):
        finished += a.step_async()
    assert len(finished) == 3 and a.step_index == 4
    finished += a.flush()
    records = [b.step() for _ in range(4)]
    assert finished == records == a.history == b.history
    assert [r["stage"] for r in records] == ["geometry", "geometry", "geometry", "texture"]
    for k, v in b.parameters().items():
        assert torch.equal(a.parameters()[k], v), k
    assert torch.equal(a.texture_logits, b.texture_logits)
    assert a.flush() == []


# --------------------------------------------------------------------------------------------
# The ControlNet condition


def _first_group(mediapipe_id: int) -> int:
    for g, (_, connections, _) in enumerate(CONTOUR_GROUPS):
        if any(mediapipe_id in e for e in connections):
            return g
    return -1


def _ray_visible(template, eye: np.ndarray, points: np.ndarray, tol: float) -> np.ndarray:
    """Independent visibility: the first hit of the ray from the eye to each point (libigl's
    ray-mesh intersection) is not nearer than the point."""
    import igl

    out = np.zeros(len(points), bool)
    v, f = template.vertices, template.faces.astype(np.int64)
    for i, p in enumerate(points):
        d = p - eye
        dist = np.linalg.norm(d)
        hits = igl.ray_mesh_intersect(eye.astype(np.float64), (d / dist).astype(np.float64), v, f)
        first = min((h[1] for h in hits), default=math.inf) if hits else math.inf
        out[i] = first >= dist - tol
    return out


@pytest.mark.parametrize("azimuth", [0.0, 35.0, 180.0])
def test_condition_colours_and_hidden_landmarks(template, azimuth):
    from hew import render
    from hew.run.outputs import framing_cameras

    size = 256
    verts = torch.as_tensor(template.vertices, dtype=torch.float32)
    faces = torch.as_tensor(template.faces, dtype=torch.int32)
    cams = framing_cameras(template.vertices, [azimuth], elevation=5.0)
    rast = render.rasterize(cams.clip_positions(verts), faces, size)
    diag = float(np.linalg.norm(np.ptp(template.vertices, axis=0)))
    image, pixels, visible = P.landmark_condition(template, verts, cams, rast, size,
                                                  tolerance=0.01 * diag)
    assert image.shape == (1, size, size, 3) and pixels.shape == (1, 478, 2)
    rgb = (image[0].numpy() * 255).round().astype(int)
    assert {tuple(c) for c in rgb.reshape(-1, 3)} <= {tuple(c) for c in palette().tolist()}
    # visibility agrees with ray casting against the mesh
    rows = template.landmarks.ids
    on_surface = template.landmarks.faces >= 0
    ids = rows[on_surface]
    points = template.landmark_positions()[on_surface]
    eye = cams.eye[0].numpy().astype(np.float64)
    reference = _ray_visible(template, eye, points, 0.01 * diag)
    # Landmarks on a rim (eyelids, inner lips, the far jaw's silhouette) are hidden or not by
    # a hair: compare where the exact answer holds from half to twice the tolerance.
    clear = (_ray_visible(template, eye, points, 0.005 * diag)
             == _ray_visible(template, eye, points, 0.02 * diag))
    assert clear.mean() > 0.85, clear.mean()
    got = visible[0, torch.as_tensor(ids.astype(np.int64))].numpy()
    assert (got == reference)[clear].mean() > 0.95, (got == reference)[clear].mean()
    if azimuth == 180.0:  # from behind: at most a few face-oval points at the silhouette
        assert got.mean() < 0.05
        drawn = {tuple(c) for c in rgb.reshape(-1, 3)}
        assert drawn <= {(0, 0, 0), CONTOUR_GROUPS[0][2]}
        return
    assert got.mean() > 0.6
    # each drawn landmark's pixel holds its group's colour (or a group drawn later over it)
    pupils = pixels[0, [cond_mod.RIGHT_PUPIL, cond_mod.LEFT_PUPIL]].numpy()
    shown = visible[0].numpy()
    exact = checked = 0
    for i in ids[got]:
        g = _first_group(int(i))
        if g < 0 or not any(shown[a] and shown[b] for a, b in CONTOUR_GROUPS[g][1]
                            if i in (a, b)):
            continue  # no line of its group reaches it (the other end is hidden)
        x, y = np.floor(pixels[0, i].numpy()).astype(int)
        if np.abs(pupils - [x, y]).max(1).min() <= 3:
            continue  # under a pupil square, drawn last
        colour = tuple(rgb[y, x])
        allowed = {c for _, _, c in CONTOUR_GROUPS[g:]}
        assert colour in allowed, (int(i), colour)
        exact += colour == CONTOUR_GROUPS[g][2]
        checked += 1
    assert checked > 50 and exact / checked > 0.9, (exact, checked)


# --------------------------------------------------------------------------------------------
# Configuration and the offline message


def test_config_yaml_overrides_and_errors(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({"preset": "quick", "prompt": "an elf",
                                    "deformation": {"lr_j": 0.02},
                                    "sds_config": {"guidance_scale": 50}}))
    cfg = P.GenerateConfig.from_yaml(path, seed=3)
    assert (cfg.steps, cfg.deformation.lr_j, cfg.seed, cfg.prompt) == (3000, 0.02, 3, "an elf")
    assert cfg.deformation.lr_w == 0.015  # what the file leaves out keeps its default
    cfg = cfg.with_overrides(["sds_config.anneal=linear", "cameras.azimuth_range=[-90, 90]",
                              "parts=nose,ears"])
    assert (cfg.sds_config.guidance_scale, cfg.sds_config.anneal) == (50.0, "linear")
    assert cfg.cameras.azimuth_range == (-90.0, 90.0) and cfg.parts == ["nose", "ears"]
    assert P.GenerateConfig.from_preset("paper").steps == 20000
    for bad, words in ((["deformation.lr_j=-1"],
                        r"deformation\.lr_j must be a finite number >= 0, got -1"),
                       (["bogus=1"], "unknown"), (["steps"], "KEY=VALUE"),
                       (["deformation.mode=xyz"], "deformation.mode must be one of"),
                       (["geometry_until=0.2"], "optimise nothing"),
                       (["cameras.fov_range=[50, 10]"], r"cameras\.fov_range must be a \(low, "),
                       (["cameras.fov_range=[0, 10]"], r"cameras\.fov_range must be an angle"),
                       (["sds_config.anneal=cubic"],
                        "sds_config.anneal must be one of none, linear"),
                       (["sds_config.min_step_percent=0.99"],
                        "sds_config: need 0 <= min_step_percent <= max_step_percent")):
        with pytest.raises(P.GenerateError, match=words):
            cfg.with_overrides(bad)


def test_offline_message_and_nothing_written(monkeypatch, tmp_path, capsys):
    from hew.cli import main

    for name in ("HEW_SD_MODEL", "HEW_SD_VAE", "HEW_CONTROLNET", "HEW_ALLOW_DOWNLOAD"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    out = tmp_path / "goblin"
    with pytest.raises(GuidanceUnavailable):
        P.generate("a goblin", out, P.GenerateConfig.from_preset("quick", device="cpu"))
    assert main(["generate", "a goblin", "--out", str(out), "--device", "cpu", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "hew generate: error:" in err
    for needed in ("SG161222/Realistic_Vision_V5.1_noVAE", "CrucibleAI/ControlNetMediaPipeFace",
                   "HEW_SD_MODEL", "local copy"):
        assert needed in err, needed
    assert not out.exists()


def test_one_refinement_step_matches_tolerance_mode(device, rng):
    """The generate loop's (and the fit's) solver setting (one refinement step from the warm
    start, no read-back) gives the tolerance-mode vertices to float32 rounding along a run of
    small updates of W; a Jacobi or Cholesky solver is left as it is."""
    import trimesh

    from hew.geometry.deform import deform
    from hew.geometry.model import DeformModel
    from hew.geometry.solvers import SolverCG, SolverCholesky, use_one_refinement_step

    m = trimesh.creation.icosphere(3)
    V = m.vertices * rng.uniform(0.8, 1.3, 3) + 0.01 * rng.standard_normal(m.vertices.shape)
    wp_device = "cpu" if device == "cpu" else device
    model = DeformModel(V, m.faces, device=wp_device, dtype="float32")
    fixed = SolverCG(model, preconditioner="inverse")
    reference = SolverCG(model, preconditioner="inverse", tol=1e-7)
    assert use_one_refinement_step(fixed)
    assert fixed.max_iters == 1 and fixed.check_every == 0
    states = [model.state("jw") for _ in range(2)]
    scale = np.abs(V).max()
    for _ in range(4):
        dw = 0.05 * rng.standard_normal((model.num_faces, 3))
        for s in states:
            s.w.assign(s.w.numpy() + dw.astype(np.float32))
        a, b = (deform(model, solver, s).numpy() for solver, s in zip((fixed, reference),
                                                                        states, strict=True))
        assert np.abs(a - b).max() < 1e-5 * scale
    jacobi = SolverCG(model, preconditioner="jacobi")
    before = (jacobi.max_iters, jacobi.check_every)
    assert not use_one_refinement_step(jacobi)
    assert (jacobi.max_iters, jacobi.check_every) == before
    assert not use_one_refinement_step(SolverCholesky(DeformModel(V, m.faces, device="cpu")))


def test_geometry_steps_are_geometry_iteration_steps(tiny_models, template, monkeypatch):
    """A geometry step of the pipeline is a hew.iteration.GeometryIteration.step (the object
    fit and bench run too), on the pipeline's state; a texture step is not."""
    from hew.iteration import GeometryIteration

    calls = []
    step = GeometryIteration.step
    monkeypatch.setattr(GeometryIteration, "step",
                        lambda self: calls.append((self.step_index, self.state)) or step(self))
    cfg = small_config(tiny_models, steps=2)
    pipe = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    records = [pipe.step() for _ in range(2)]
    assert [r["stage"] for r in records] == ["geometry", "texture"]
    assert len(calls) == 1 and calls[0][1] is pipe.state


def test_config_values_take_their_field_types(tmp_path):
    """YAML reads 1e-3 as a string and 3e3 too: every field (the guidance's included) is
    converted to its declared type, from a file and from --set alike, or refused naming the
    field, the value and the type wanted."""
    path = tmp_path / "run.yaml"
    path.write_text("preset: quick\ndeformation:\n  lr_j: 1e-3\nsteps: 3e3\nturntable: off\n"
                    "sds_config:\n  grad_clip: 1e-2\n")
    cfg = P.GenerateConfig.from_yaml(path)
    assert yaml.safe_load("lr_j: 1e-3")["lr_j"] == "1e-3"  # what the conversion is for
    assert (cfg.deformation.lr_j, cfg.steps, cfg.turntable, cfg.sds_config.grad_clip) == \
        (0.001, 3000, False, 0.01)
    assert type(cfg.deformation.lr_j) is float and type(cfg.steps) is int
    assert type(cfg.sds_config.grad_clip) is float
    cfg = cfg.with_overrides(["deformation.lr_w=2e-3", "lr_texture=5E-4",
                              "cameras.elevation_range=[-5, 1e1]",
                              "models.local_files_only=true", "seed=7.0"])
    assert (cfg.deformation.lr_w, cfg.lr_texture, cfg.cameras.elevation_range, cfg.seed) == \
        (0.002, 0.0005, (-5.0, 10.0), 7)
    assert type(cfg.deformation.lr_w) is float and type(cfg.seed) is int
    assert cfg.models.local_files_only is True and cfg.sds_config.seed == 7
    # the values as the optimiser takes them: Adam accepts the lr it is given
    torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=cfg.deformation.lr_w)
    for bad, words in ((["deformation.lr_j=1e-3x"],
                        r"deformation\.lr_j is '1e-3x' \(str\): expected a number"),
                       (["steps=12.5"], r"steps is 12.5 \(float\): expected an integer"),
                       (["deformation.symmetrize=maybe"],
                        r"deformation\.symmetrize .* expected true or false"),
                       (["cameras.fov_range=[30]"],
                        r"cameras\.fov_range .* expected a list of 2 values"),
                       (["sds_config.guidance_scale=high"],
                        r"sds_config.guidance_scale is 'high' \(str\): expected a number"),
                       (["sds_config.guidance=50"], "unknown setting sds_config.guidance"),
                       (["models.bse=/x"], "unknown setting models.bse")):
        with pytest.raises(P.GenerateError, match=words):
            cfg.with_overrides(bad)
    path.write_text("deformation:\n  lr_j: fast\n")
    with pytest.raises(P.GenerateError, match=rf"{path.name}: setting deformation\.lr_j is "
                       r"'fast'.*e\.g\. deformation\.lr_j: 0\.01"):
        P.GenerateConfig.from_yaml(path)


def test_nan_stop_then_resume_with_lower_learning_rates(tiny_models, tmp_path, capsys):
    """The NaN stop says to lower the learning rates and resume: the resumed run takes the
    new rates, steps and cadence from the command line (and through to its optimisers), and
    refuses, naming it, a setting that cannot change in a run under way."""
    from hew.cli import main

    out = tmp_path / "run"
    cfg = small_config(tiny_models, steps=4, turntable=False)
    guidance = P.load_guidance(cfg)

    def poisoned(images, condition, azimuth, elevation, step, total):
        loss, info = guidance(images, condition, azimuth, elevation, step, total)
        return (loss * math.nan if step == 2 else loss), info

    poisoned.resolution = guidance.resolution
    with pytest.raises(P.NonFiniteLossError,
                       match=r"--resume --set deformation\.lr_j=0\.005") as err:
        P.generate("a goblin", out, cfg, guidance=poisoned, progress=False)
    assert "--set deformation.lr_w=0.0075" in str(err.value)
    for flags, words in ((["--mode", "s"], "deformation.mode is 'jw' there, 's' here"),
                         (["--resolution", "64"], "resolution is 48 there, 64 here"),
                         (["--seed", "5"], "seed is 0 there, 5 here"),
                         (["--set", "sds_config.guidance_scale=7"],
                          "sds_config.guidance_scale is 100.0 there, 7.0 here"),
                         (["--set", "texture_size=64"], "texture_size"),
                         (["--template", "flame"], "template is 'makehuman' there"),
                         (["--steps", "1"], "has done 2 steps")):
        code = main(["generate", "--resume", "--out", str(out), "--quiet", *flags])
        assert code == 1, flags
        assert words in capsys.readouterr().err, flags
    assert main(["generate", "a troll", "--resume", "--out", str(out), "--quiet"]) == 1
    assert "prompt is 'a goblin' there, 'a troll' here" in capsys.readouterr().err
    code = main(["generate", "--resume", "--out", str(out), "--quiet", "--steps", "5",
                 "--set", "deformation.lr_j=1e-3", "--set", "lr_w=2e-3",  # dotted and flat
                 "--set", "lr_texture=5e-3",
                 "--checkpoint-every", "1"])
    assert code == 0, capsys.readouterr().err
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert (saved["steps"], saved["deformation"]["lr_j"], saved["deformation"]["lr_w"],
            saved["checkpoint_every"]) == \
        (5, 0.001, 0.002, 1)
    assert json.loads((out / "metrics.json").read_text())["steps"] == 5
    state = torch.load(out / gen_config.CHECKPOINT_DIR / "step_000004.pt", weights_only=True)
    assert state["step"] == 4 and len(state["history"]) == 4
    assert [g["lr"] for g in state["optimizers"]["geometry"]["param_groups"]] == [0.001, 0.002]
    assert state["optimizers"]["texture"]["param_groups"][0]["lr"] == 0.005


def test_interrupted_run_resumes_exactly(tiny_models, template, tmp_path):
    """Ctrl-C inside a step (after it drew its cameras and render choice, in the guidance; or
    after its update, before the step was counted) saves the state after the last finished
    step, random generators included: resumed, the run ends as the uninterrupted one."""
    cfg = small_config(tiny_models, steps=4, turntable=False)
    straight = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
    straight.run(tmp_path / "straight", progress=False)
    for k, where in ((2, "guidance"), (3, "update")):
        guidance = P.load_guidance(cfg)

        def interrupting(images, condition, azimuth, elevation, step, total,
                         guidance=guidance, k=k, where=where):
            if step == k and where == "guidance":
                raise KeyboardInterrupt
            return guidance(images, condition, azimuth, elevation, step, total)

        interrupting.resolution = guidance.resolution
        interrupting.generator = guidance.generator
        pipe = P.AvatarPipeline(template, interrupting, cfg)
        if where == "update":  # step 3 is a texture step: cut off after its Adam update
            assert pipe.stage_of(k) == "texture"
            update = pipe.texture_optimizer.step

            def update_then_interrupt(*args, update=update, pipe=pipe, k=k, **kwargs):
                update(*args, **kwargs)
                if pipe.step_index == k:
                    raise KeyboardInterrupt

            pipe.texture_optimizer.step = update_then_interrupt
        out = tmp_path / where
        with pytest.raises(KeyboardInterrupt):
            pipe.run(out, progress=False)
        # the run in progress waits in <out>.partial (hew.run.outputs.RunFolder)
        saved = sorted((outputs.partial_dir(out) / gen_config.CHECKPOINT_DIR).glob("step_*.pt"))
        assert [p.name for p in saved] == [f"step_{k:06d}.pt"], where
        data = torch.load(saved[0], weights_only=False)
        assert data["step"] == k and len(data["history"]) == k, where
        resumed = P.AvatarPipeline(template, P.load_guidance(cfg), cfg)
        resumed.run(out, resume=True, progress=False)
        a, b = straight.state_dict(), resumed.state_dict()
        assert b["step"] == 4, where
        for name in a["params"]:
            torch.testing.assert_close(b["params"][name], a["params"][name], rtol=1e-5,
                                       atol=1e-6, msg=f"{where}: {name}")
        assert [r["stage"] for r in b["history"]] == [r["stage"] for r in a["history"]]
        for ra, rb in zip(a["history"], b["history"], strict=True):
            assert {k: v for k, v in rb.items() if k != "stage"} == pytest.approx(
                {k: v for k, v in ra.items() if k != "stage"}, rel=1e-5), where
        torch.testing.assert_close(b["contour"]["reference"], a["contour"]["reference"])


def test_config_records_the_weights_and_resume_keeps_them(tiny_models, tmp_path, monkeypatch,
                                                          capsys):
    """Weights named by HEW_* variables (a relative directory, a hub id in the local cache)
    are recorded in config.yaml as absolute paths and the hub revision; a resume that would
    load other weights (another variable, another flag) is refused, naming it."""
    import shutil

    from hew.cli import main

    commit = "0123456789abcdef0123456789abcdef01234567"
    hub = tmp_path / "hub"
    repo = hub / "models--tiny-org--tiny-base"
    shutil.copytree(tiny_models["base"], repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    shutil.copytree(tiny_models["vae"], tmp_path / "weights" / "vae")
    shutil.copytree(tiny_models["vae"], tmp_path / "weights" / "other_vae")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HEW_SD_MODEL", "tiny-org/tiny-base")
    monkeypatch.setenv("HEW_SD_VAE", "weights/vae")
    monkeypatch.setenv("HEW_CONTROLNET", tiny_models["controlnet"])
    cfg = small_config({"cache_dir": str(hub)}, steps=3, checkpoint_every=1, turntable=False)
    assert cfg.models.cache_dir == str(hub)
    assert cfg.models.base == "tiny-org/tiny-base"  # HEW_SD_MODEL's

    out = tmp_path / "run"
    _run_in_progress(out, cfg)
    # the run in progress waits in <out>.partial
    models = yaml.safe_load((outputs.partial_dir(out) / "config.yaml").read_text())["models"]
    assert models["base"] == "tiny-org/tiny-base" and models["base_revision"] == commit
    assert models["vae"] == str(tmp_path / "weights" / "vae")
    assert models["controlnet"] == str(Path(tiny_models["controlnet"]).resolve())
    assert models["vae_revision"] is None and models["controlnet_revision"] is None
    for env, flags, words in (
            ({"HEW_SD_VAE": "weights/other_vae"}, [], "HEW_SD_VAE is 'weights/other_vae'"),
            ({}, ["--sd-model", tiny_models["base"]], "models.base is 'tiny-org/tiny-base'"),
            ({}, ["--set", "models.base_revision=main"], "models.base_revision")):
        for k, v in env.items():
            monkeypatch.setenv(k, v)
        assert main(["generate", "--resume", "--out", str(out), "--quiet", *flags]) == 1
        assert words in capsys.readouterr().err, words
        monkeypatch.setenv("HEW_SD_VAE", "weights/vae")
    # the same weights named another way (absolute path) resume, pinned to the revision
    monkeypatch.setenv("HEW_SD_VAE", str(tmp_path / "weights" / "vae"))
    assert main(["generate", "--resume", "--out", str(out), "--quiet"]) == 0, \
        capsys.readouterr().err
    assert yaml.safe_load((out / "config.yaml").read_text())["models"] == models


def test_quiet_generate_prints_nothing_on_stderr(tiny_models, tmp_path):
    """`hew generate --quiet --device cpu`, with a local ControlNet folder that holds only the
    default (not fp16) files: stderr stays empty (no Warp CUDA driver warning on a machine
    without a GPU, no loading bars, no error logged for the fp16 variant it does not hold,
    nothing at exit)."""
    import os
    import shutil
    import subprocess
    import sys

    plain = tmp_path / "controlnet" / "diffusion_sd15"
    plain.mkdir(parents=True)
    source = Path(tiny_models["controlnet"]) / "diffusion_sd15"
    shutil.copy(source / "config.json", plain)
    shutil.copy(source / "diffusion_pytorch_model.fp16.safetensors",
                plain / "diffusion_pytorch_model.safetensors")
    env = {k: v for k, v in os.environ.items() if k != "HEW_WARP_VERBOSE"}
    flags = [a for a in small_flags(1) if a != "--quiet"]
    result = subprocess.run(
        [sys.executable, "-m", "hew", "generate", "a goblin", "--out", str(tmp_path / "out"),
         "--sd-model", tiny_models["base"], "--vae", tiny_models["vae"], "--controlnet",
         str(plain.parent), *flags, "--no-turntable", "--quiet"],
        cwd=Path(__file__).resolve().parents[2], env=env, capture_output=True, text=True,
        timeout=600)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert "self-intersection" in result.stdout and (tmp_path / "out" / "metrics.json").exists()


# --------------------------------------------------------------------------------------------
# The component configs: files of earlier runs, round trips, misspelt keys

FLAT_CONFIG = Path(__file__).with_name("flat_config.yaml")


def _flat(nested: dict) -> dict:
    """A config dict in the layout of configs written before the components: each component's
    settings at the top level (sds_config and models were mappings already)."""
    out = {}
    for key, value in nested.items():
        out.update(value) if key in ("deformation", "cameras", "regularizers") else \
            out.__setitem__(key, value)
    return out


def test_a_flat_config_of_earlier_runs_reads_into_the_components():
    flat = yaml.safe_load(FLAT_CONFIG.read_text())
    assert "lr_j" in flat and "deformation" not in flat  # the file is the old layout
    cfg = P.GenerateConfig.from_yaml(FLAT_CONFIG)
    assert (cfg.deformation.mode, cfg.deformation.lr_j, cfg.deformation.symmetrize) == \
        ("s", 0.02, False)
    assert (cfg.regularizers.landmark, cfg.cameras.fov_range, cfg.steps) == \
        (150.0, (35.0, 40.0), 3000)
    assert (cfg.sds_config.guidance_scale, cfg.models.base, cfg.models.vae) == \
        (50.0, "/m/base", None)
    written = cfg.to_dict()
    assert "lr_j" not in written and written["deformation"]["lr_j"] == 0.02
    assert P.GenerateConfig.from_dict(written) == cfg
    # one seed: the guidance's is the run's, and a separate one is refused, saying so
    assert cfg.with_overrides(["seed=4"]).sds_config.seed == 4
    with pytest.raises(P.GenerateError, match="sds_config.seed is 4: the run's seed"):
        cfg.with_overrides(["sds_config.seed=4"])


def test_generate_config_round_trips_through_json(rng):
    low = float(rng.uniform(-30, 0))
    cfg = P.GenerateConfig.from_preset(
        "quick", prompt="a troll", seed=int(rng.integers(1 << 16)),
        deformation={"lr_j": float(rng.uniform(1e-4, 0.1)), "mode": "j"},
        cameras={"elevation_range": [low, low + float(rng.uniform(1, 40))]},
        regularizers={"contour": float(rng.uniform(0, 300))},
        sds_config={"guidance_scale": float(rng.uniform(1, 100)), "anneal": "sqrt"},
        models={"base": "/models/base", "controlnet": None})
    text = json.dumps(cfg.to_json())
    assert P.GenerateConfig.from_dict(json.loads(text)) == cfg
    assert P.GenerateConfig.from_dict(cfg.to_dict()).to_dict() == cfg.to_dict()


@pytest.mark.parametrize("how", ["flat", "dotted", "file"])
def test_a_misspelt_setting_is_refused_before_the_models_load(tmp_path, capsys, how):
    from hew.cli import main

    missing = str(tmp_path / "no_such_models")
    key = {"flat": "lr_jj", "dotted": "deformation.lr_jj", "file": "regularizers.landmrk"}[how]
    given = ["--set", f"{key}=0.1"]
    if how == "file":
        (tmp_path / "run.yaml").write_text("regularizers:\n  landmrk: 5\n")
        given = ["--config", str(tmp_path / "run.yaml")]
    out = tmp_path / "out"
    assert main(["generate", "a goblin", "--out", str(out), "--sd-model", missing, "--vae",
                 missing, "--controlnet", missing, *small_flags(1), *given]) == 1
    err = capsys.readouterr().err
    if how == "file":  # in a file's section: that section's settings
        assert f"run.yaml: unknown setting {key}; valid settings: regularizers.landmark, " \
            "regularizers.contour, regularizers.contour_refresh" in err, err
    else:
        assert f"unknown setting {key}; valid settings: prompt, " in err, err
        assert "deformation.lr_j, " in err and "sds_config.guidance_scale, " in err, err
    assert "no_such_models" not in err and not out.exists()


def test_resume_and_edit_read_the_flat_files_of_earlier_runs(tiny_models, template, tmp_path):
    """A run in progress whose config.yaml, and an avatar whose avatar_state.pt, hold the flat
    settings of earlier configs: --resume continues the run, edit starts from the avatar."""
    from hew.cli import main

    cfg = small_config(tiny_models, steps=2, checkpoint_every=1, turntable=False)

    out = tmp_path / "run"
    _run_in_progress(out, cfg)
    path = outputs.partial_dir(out) / "config.yaml"
    path.write_text(yaml.safe_dump(_flat(yaml.safe_load(path.read_text()))))
    assert "lr_j" in yaml.safe_load(path.read_text())
    assert main(["generate", "--resume", "--out", str(out), "--quiet"]) == 0
    written = yaml.safe_load((out / "config.yaml").read_text())
    assert written["deformation"]["lr_j"] == cfg.deformation.lr_j and "lr_j" not in written

    state = torch.load(out / gen_config.STATE_FILE, weights_only=True)
    state["config"] = _flat(state["config"])
    torch.save(state, out / gen_config.STATE_FILE)
    _, _, saved = gen_api.load_avatar(out)
    assert saved["deformation"]["mode"] == "jw" and saved["template"] == "makehuman"
    edited = tmp_path / "edit"
    assert main(["edit", str(out), "--prompt", "a goblin", "--parts", "nose", "--out",
                 str(edited), *model_flags(tiny_models), *small_flags(1)]) == 0
    assert yaml.safe_load((edited / "config.yaml").read_text())["stage"] == "edit"


def test_fit_and_generate_help_list_their_options(capsys):
    from hew.cli import main

    for command, options in (("fit", ("--lr-j", "--lr-w", "--symmetrize", "--landmark",
                                       "--penetration", "--views-per-step")),
                             ("generate", ("--set", "deformation.lr_j", "--mode", "--steps",
                                           "--sd-model", "--resume"))):
        with pytest.raises(SystemExit) as info:
            main([command, "--help"])
        assert info.value.code == 0
        text = capsys.readouterr().out
        for option in options:
            assert option in text, (command, option)
