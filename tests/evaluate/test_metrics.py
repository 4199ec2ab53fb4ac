"""hew.mesh.quality against independent references: libigl/CGAL for self-intersection, numpy and
trimesh for triangle quality and landmarks, a CLIPModel's own forward pass for the CLIP score."""

import json
import string

import igl
import igl.copyleft.cgal as igl_cgal
import numpy as np
import pytest
import torch
import trimesh

from hew.evaluate import drift as drift_metrics
from hew.guidance import clip as clip_metrics
from hew.guidance.clip import ClipWeightsUnavailable
from hew.mesh import quality as mesh_quality
from hew.mesh.quality import MetricsInputError

# ---------------------------------------------------------------------------------------------
# Meshes


def libigl_self_intersections(V, F):
    """(face mask [F], pair count) from libigl/CGAL (exact predicates)."""
    _, _, IF, _, _ = igl_cgal.remesh_self_intersections(
        np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64), detect_only=True
    )
    mask = np.zeros(len(F), dtype=bool)
    mask[np.unique(IF)] = True
    return mask, len(IF)


def assert_matches_libigl(V, F, device):
    ours = mesh_quality.self_intersections(V, F, device)
    mask, pairs = libigl_self_intersections(V, F)
    differ = np.flatnonzero(ours.face_mask != mask)
    assert len(differ) == 0, f"faces {differ[:10]} differ from libigl ({len(differ)} in all)"
    assert ours.num_pairs == pairs
    assert mesh_quality.self_intersection_ratio(V, F, device) == pytest.approx(
        len(np.flatnonzero(mask)) / len(F), abs=0
    )
    return ours


def sphere(subdivisions=2, center=(0.0, 0.0, 0.0), radius=1.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + np.asarray(center), np.asarray(s.faces)


def join(*meshes):
    vs, fs, offset = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def strip(polyline_xz, rows=3, width=1.0, per_segment=4):
    """A strip swept along a polyline in the xz plane, extruded along y: quads split in two."""
    pts = [np.asarray(polyline_xz[0], dtype=np.float64)]
    for a, b in zip(polyline_xz[:-1], polyline_xz[1:], strict=True):
        for t in np.linspace(0, 1, per_segment + 1)[1:]:
            pts.append((1 - t) * np.asarray(a) + t * np.asarray(b))
    pts = np.array(pts)
    ys = np.linspace(0.0, width, rows + 1)
    V = np.array([[x, y, z] for (x, z) in pts for y in ys])
    n = rows + 1
    F = []
    for i in range(len(pts) - 1):
        for j in range(rows):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            F += [[a, c, b], [b, c, d]]
    return V, np.array(F)


# ---------------------------------------------------------------------------------------------
# Self-intersection against libigl


def test_interpenetrating_spheres_match_libigl(device):
    V, F = join(sphere(2), sphere(2, center=(1.2, 0.1, 0.05)))
    result = assert_matches_libigl(V, F, device)
    assert 0.05 < result.ratio < 0.5  # a ring of faces around each intersection curve


def test_clean_sphere_has_no_self_intersection(device):
    V, F = sphere(3)
    result = assert_matches_libigl(V, F, device)
    assert result.ratio == 0.0 and result.num_pairs == 0


def test_folded_strip_matches_libigl(device):
    # The strip runs out along z=0, folds back below itself, then climbs back up through its
    # first part; the two sharp folds themselves do not intersect.
    V, F = strip([(0.0, 0.0), (2.0, 0.0), (1.0, -0.5), (0.5, 0.5)], rows=3, per_segment=5)
    result = assert_matches_libigl(V, F, device)
    assert result.num_pairs > 0
    # Only the first and the last legs cross.
    legs = np.arange(len(F)) // (2 * 3 * 5)
    assert set(legs[result.face_mask].tolist()) == {0, 2}


def test_flat_fold_and_shared_corner_cases_match_libigl(device):
    V = np.array(
        [
            [0.0, 0.0, 0.0],  # 0
            [1.0, 0.0, 0.0],  # 1
            [0.0, 1.0, 0.0],  # 2
            [0.5, 0.3, 0.0],  # 3: same side of edge 0-1 as 2, same plane: a flat fold
            [0.5, -0.4, 0.0],  # 4: other side of edge 0-1: a flat, valid neighbour
            [0.3, 0.3, -1.0],  # 5, 6: triangle (1, 5, 6) shares corner 1 and pierces (0, 1, 2)
            [0.3, 0.3, 1.0],
            [1.0, 0.0, 1.0],  # 7, 8: triangle (1, 7, 8) touches (0, 1, 2) only at corner 1
            [2.0, 0.5, 1.0],
            [0.2, 0.2, 0.0],  # 9: a vertex inside (0,1,2): (9, 10, 11) touches it at a point
            [0.2, 0.2, 2.0],
            [0.9, 0.9, 2.0],
            [1.0, 0.0, 0.0],  # 12: a copy of vertex 1: (12, 13, 14) shares it geometrically
            [1.5, -1.0, 0.5],
            [2.0, 1.0, 0.5],
            [0.3, 0.3, 0.5],  # 15: on the segment 5-6, so (5, 15, 6) is a degenerate needle
        ]
    )
    cases = {
        "flat fold": ([[0, 1, 2], [1, 0, 3]], True),
        "flat neighbour": ([[0, 1, 2], [1, 0, 4]], False),
        "shared corner, pierced": ([[0, 1, 2], [1, 5, 6]], True),
        "shared corner only": ([[0, 1, 2], [1, 7, 8]], False),
        "vertex on face": ([[0, 1, 2], [9, 10, 11]], True),
        "geometrically shared corner": ([[0, 1, 2], [12, 13, 14]], False),
        "duplicate face": ([[0, 1, 2], [2, 1, 0]], False),
        "degenerate needle through a face": ([[0, 1, 2], [5, 15, 6]], False),
    }
    for name, (F, intersects) in cases.items():
        F = np.array(F)
        mask, _ = libigl_self_intersections(V, F)
        assert mask.any() == intersects, f"libigl disagrees with the expectation for {name}"
        ours = mesh_quality.self_intersecting_faces(V, F, device)
        assert np.array_equal(ours, mask), name


def _random_soup(rng, num_vertices, num_faces, grid=None):
    V = rng.uniform(-1.0, 1.0, size=(num_vertices, 3))
    if grid is not None:
        V = np.round(V * grid) / grid  # exact coincidences: coplanar, touching, collinear
    F = np.array([rng.choice(num_vertices, 3, replace=False) for _ in range(num_faces)])
    return V, F


def test_random_meshes_match_libigl(device, rng):
    for _ in range(3):
        # Triangle soups over few vertices: every kind of shared corner and edge.
        assert_matches_libigl(*_random_soup(rng, 30, 80), device)
        # Integer-grid soups: exact degeneracies that float predicates must get right.
        assert_matches_libigl(*_random_soup(rng, 40, 80, grid=2), device)
        # A crumpled sphere: neighbours fold through each other.
        V, F = sphere(2)
        V = V + rng.normal(scale=0.12, size=V.shape)
        assert_matches_libigl(V, F, device)
    # A planar grid with jittered vertices: coplanar overlaps and flat folds.
    g = trimesh.creation.box().subdivide().subdivide()
    V = np.asarray(g.vertices).copy()
    V[:, 2] = 0.0
    V[:, :2] += rng.uniform(-0.2, 0.2, size=(len(V), 2))
    assert_matches_libigl(V, np.asarray(g.faces), device)
    # The same, rotated: coplanar in the reals but not in floating point, so float64 predicates
    # cannot decide and the exact fallback (which repeats libigl's rounded plane) must.
    from scipy.spatial.transform import Rotation

    R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    assert_matches_libigl(V @ R.T, np.asarray(g.faces), device)


def test_self_intersection_accepts_torch_and_float32(device):
    V, F = join(sphere(1), sphere(1, center=(0.9, 0.0, 0.0)))
    V32 = V.astype(np.float32)
    expected, _ = libigl_self_intersections(V32.astype(np.float64), F)
    ours = mesh_quality.self_intersecting_faces(torch.from_numpy(V32), torch.from_numpy(F), device)
    assert np.array_equal(ours, expected)


def test_self_intersection_rejects_bad_input():
    V, F = sphere(1)
    with pytest.raises(MetricsInputError, match="outside"):
        mesh_quality.self_intersection_ratio(V, F + 1, "cpu")
    with pytest.raises(MetricsInputError, match=r"\[F,3\]"):
        mesh_quality.self_intersection_ratio(V, F[:, :2], "cpu")
    bad = V.copy()
    bad[3, 1] = np.nan
    with pytest.raises(MetricsInputError, match="NaN"):
        mesh_quality.self_intersection_ratio(bad, F, "cpu")
    with pytest.raises(MetricsInputError, match="no faces"):
        mesh_quality.self_intersection_ratio(V, np.zeros((0, 3), dtype=int), "cpu")
    with pytest.raises(ValueError, match="unknown device"):
        mesh_quality.self_intersection_ratio(V, F, "tpu:3")


# ---------------------------------------------------------------------------------------------
# Triangle quality, flips, landmarks


def _numpy_aspect(V, F):
    p = V[F]
    a = np.linalg.norm(p[:, 1] - p[:, 2], axis=1)
    b = np.linalg.norm(p[:, 2] - p[:, 0], axis=1)
    c = np.linalg.norm(p[:, 0] - p[:, 1], axis=1)
    s = (a + b + c) / 2
    area = np.sqrt(np.maximum(s * (s - a) * (s - b) * (s - c), 0))  # Heron
    circumradius = a * b * c / (4 * area)
    inradius = area / s
    return circumradius / (2 * inradius)


def test_areas_and_aspect_ratios_match_references(device, rng):
    V, F = sphere(2)
    V = V + rng.normal(scale=0.05, size=V.shape)
    mesh = trimesh.Trimesh(V, F, process=False)
    np.testing.assert_allclose(mesh_quality.face_areas(V, F, device), mesh.area_faces, rtol=1e-12)
    np.testing.assert_allclose(
        mesh_quality.aspect_ratios(V, F, device), _numpy_aspect(V, F), rtol=1e-8
    )
    equilateral = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])
    assert mesh_quality.aspect_ratios(equilateral, [[0, 1, 2]], device)[0] == pytest.approx(1.0)
    sliver = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], dtype=float)
    assert np.isinf(mesh_quality.aspect_ratios(sliver, [[0, 1, 2]], device)[0])


def test_flipped_faces(device, rng):
    # A jittered planar grid: pushing one interior vertex past its ring turns faces over.
    g = trimesh.creation.box().subdivide().subdivide()
    T = np.asarray(g.vertices).copy()
    T[:, 2] = 0.0
    F = np.asarray(g.faces)
    T[:, :2] += rng.uniform(-0.02, 0.02, size=(len(T), 2))
    V = T.copy()
    V[:, 2] += rng.normal(scale=0.01, size=len(V))
    center = np.argmin(np.linalg.norm(T[:, :2], axis=1))
    V[center, :2] += [0.8, 0.3]
    n_t = np.cross(T[F[:, 1]] - T[F[:, 0]], T[F[:, 2]] - T[F[:, 0]])
    n_v = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    expected = (n_t * n_v).sum(1) < 0
    assert expected.sum() > 0
    flipped = mesh_quality.flipped_faces(V, F, T, device)
    assert np.array_equal(flipped, expected)
    cos = mesh_quality.normal_cosines(V, F, T, device)
    np.testing.assert_allclose(
        cos,
        (n_t * n_v).sum(1) / np.linalg.norm(n_t, axis=1) / np.linalg.norm(n_v, axis=1),
        rtol=1e-10,
        atol=1e-12,
    )
    assert not mesh_quality.flipped_faces(T, F, T, device).any()
    with pytest.raises(MetricsInputError, match="same topology"):
        mesh_quality.flipped_faces(V, F, T[:-1], device)


def test_triangle_quality_statistics(device, rng):
    T, F = sphere(2)
    scale = rng.uniform(0.5, 2.0)
    V = T * scale  # uniform scaling: same shapes, areas times scale^2, nothing flipped
    q = mesh_quality.triangle_quality(V, F, T, device)
    assert q["area_ratio"]["min"] == pytest.approx(scale**2)
    assert q["area_ratio"]["max"] == pytest.approx(scale**2)
    assert q["flipped_faces"] == 0 and q["flipped_ratio"] == 0.0
    assert q["degenerate_faces"] == 0
    aspect = _numpy_aspect(T, F)
    assert q["aspect_ratio"]["median"] == pytest.approx(np.median(aspect))
    assert q["template_aspect_ratio"]["max"] == pytest.approx(aspect.max())
    assert q["aspect_ratio"]["p95"] == pytest.approx(np.percentile(aspect, 95))
    json.dumps(q)  # plain Python numbers only
    assert set(mesh_quality.triangle_quality(V, F, device=device)) == {
        "aspect_ratio",
        "degenerate_faces",
    }


def test_landmark_drift(rng):
    T, F = sphere(2)
    n = 25
    lf = rng.choice(len(F), n)
    bc = rng.dirichlet(np.ones(3), size=n)
    expected = trimesh.triangles.barycentric_to_points(T[F[lf]], bc)
    np.testing.assert_allclose(drift_metrics.landmark_positions(T, F, lf, bc), expected, rtol=1e-12)
    shift = rng.normal(size=3)
    V = T + shift
    V[F[lf[0]]] += 0.5  # move the first landmark's face further, by 0.5 per axis
    drift = drift_metrics.landmark_drift(V, F, T, lf, bc)
    d = np.linalg.norm(drift_metrics.landmark_positions(V, F, lf, bc) - expected, axis=1)
    np.testing.assert_allclose(drift["per_landmark"], d, rtol=1e-12)
    # The first landmark's whole face moved by shift + 0.5 (other landmarks move by shift, or
    # partly more where their face shares corners, so any of them can be the largest).
    assert d[0] == pytest.approx(np.linalg.norm(shift + 0.5))
    assert drift["max"] == pytest.approx(d.max())
    assert drift["rms"] == pytest.approx(np.sqrt(np.mean(d**2)))
    assert drift["mean_relative"] == pytest.approx(d.mean() / np.linalg.norm(T.max(0) - T.min(0)))
    with pytest.raises(MetricsInputError, match="sum to 1"):
        drift_metrics.landmark_drift(V, F, T, lf, bc * 2)
    with pytest.raises(MetricsInputError, match="face ids"):
        drift_metrics.landmark_drift(V, F, T, lf + len(F), bc)


# ---------------------------------------------------------------------------------------------
# CLIP score with a tiny random CLIP model built here (no weights can be downloaded)


def build_tiny_clip(directory, seed=0):
    tf = clip_metrics.import_transformers()
    CLIPConfig, CLIPModel, CLIPProcessor = tf.CLIPConfig, tf.CLIPModel, tf.CLIPProcessor
    CLIPTextConfig, CLIPVisionConfig = tf.CLIPTextConfig, tf.CLIPVisionConfig
    CLIPTokenizer, CLIPImageProcessor = tf.CLIPTokenizer, tf.CLIPImageProcessor

    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase:
        vocab[c] = len(vocab)
    for c in string.ascii_lowercase:
        vocab[c + "</w>"] = len(vocab)
    merges = [("h", "e"), ("he", "a"), ("hea", "d</w>")]
    for token in ("he", "hea", "head</w>"):
        vocab[token] = len(vocab)
    tokenizer = CLIPTokenizer(vocab=vocab, merges=merges)
    text = CLIPTextConfig(
        vocab_size=len(vocab), hidden_size=32, intermediate_size=37, num_hidden_layers=2,
        num_attention_heads=4, max_position_embeddings=77, projection_dim=16,
        bos_token_id=0, eos_token_id=1, pad_token_id=1,
    )  # fmt: skip
    vision = CLIPVisionConfig(
        image_size=32, patch_size=8, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
        num_attention_heads=4, projection_dim=16,
    )  # fmt: skip
    torch.manual_seed(seed)
    model = CLIPModel(
        CLIPConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), projection_dim=16)
    )
    image_processor = CLIPImageProcessor(
        size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32}
    )
    processor = CLIPProcessor(image_processor=image_processor, tokenizer=tokenizer)
    model.save_pretrained(directory)
    processor.save_pretrained(directory)
    return model, processor


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    directory = tmp_path_factory.mktemp("tiny_clip")
    model, processor = build_tiny_clip(directory)
    return directory, model, processor


def test_clip_score_matches_model_forward(tiny_clip, rng):
    directory, model, processor = tiny_clip
    images = torch.from_numpy(rng.uniform(0, 1, size=(3, 40, 48, 3))).float()
    prompt = "a bald head"
    scorer = clip_metrics.load_clip(str(directory), device="cpu")
    per_image = scorer.score(images, prompt)
    # Reference: the model's own forward pass, logits_per_image = exp(logit_scale) * cosine.
    inputs = processor(
        text=[prompt], images=list(images.permute(0, 3, 1, 2)), return_tensors="pt",
        padding=True, do_rescale=False,
    )  # fmt: skip
    with torch.no_grad():
        out = model.eval()(**inputs)
        cosine = out.logits_per_image[:, 0] / model.logit_scale.exp()
    expected = (100 * cosine).clamp(min=0)
    torch.testing.assert_close(per_image, expected, rtol=1e-4, atol=1e-4)
    assert clip_metrics.clip_score(images, prompt, str(directory), device="cpu") == pytest.approx(
        float(expected.mean()), abs=1e-4
    )
    assert clip_metrics.clip_score(images, prompt, scorer) == pytest.approx(
        float(expected.mean()), abs=1e-4
    )
    # The score depends on the prompt and on the images.
    other = scorer.score(images.flip(1), "zzz qqq")
    assert not torch.allclose(other, per_image)


def test_clip_score_errors(tiny_clip, tmp_path):
    directory = tiny_clip[0]
    with pytest.raises(ClipWeightsUnavailable, match="not available on this machine"):
        clip_metrics.load_clip("hew-tests/no-such-clip-model")
    with pytest.raises(ClipWeightsUnavailable, match="does not exist"):
        clip_metrics.load_clip(str(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(ClipWeightsUnavailable):
        clip_metrics.load_clip(str(tmp_path / "empty"))
    scorer = clip_metrics.load_clip(str(directory), device="cpu")
    with pytest.raises(MetricsInputError, match=r"\[B,H,W,3\]"):
        scorer.score(torch.rand(2, 3, 16, 16), "a head")
    with pytest.raises(MetricsInputError, match=r"\[0,1\]"):
        scorer.score(torch.rand(1, 16, 16, 3) * 2, "a head")
    with pytest.raises(MetricsInputError, match="prompt"):
        scorer.score(torch.rand(1, 16, 16, 3), " ")


def test_builtin_head_matches_libigl(device, rng):
    from hew.templates import get_template

    head = get_template("makehuman")
    result = assert_matches_libigl(head.vertices, head.faces, device)
    assert result.ratio == 0.0  # the template is embedded
    crumpled = head.vertices + rng.normal(scale=5e-4, size=head.vertices.shape)
    assert assert_matches_libigl(crumpled, head.faces, device).num_pairs > 0


# ---------------------------------------------------------------------------------------------
# hew eval


def _eval(capsys, *argv):
    from hew.cli import main

    code = main(["eval", *map(str, argv)])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_eval_json_and_table(tmp_path, capsys, rng):
    from hew.templates import HeadTemplate, Landmarks

    T, F = join(sphere(2), sphere(2, center=(1.2, 0.1, 0.05)))
    lf = rng.choice(len(F), 12, replace=False)
    bc = rng.dirichlet(np.ones(3), size=12)
    template = tmp_path / "template.npz"
    HeadTemplate(
        name="spheres", vertices=T, faces=F, landmarks=Landmarks(np.arange(12), lf, bc)
    ).save_npz(template)
    scale = rng.uniform(1.1, 1.5)
    mesh = tmp_path / "mesh.ply"
    trimesh.Trimesh(T * scale, F, process=False).export(mesh)

    code, out, _ = _eval(capsys, mesh, "--template", template, "--json")
    assert code == 0
    report = json.loads(out)
    assert report["schema"] == "hew.eval/1"
    # The documented keys (hew.evaluate.report.EVAL_JSON_DOC) are a contract: nothing more, nothing
    # less.
    assert set(report) == {
        "schema", "mesh", "self_intersection", "aspect_ratio", "degenerate_faces", "template",
        "clip",
    }  # fmt: skip
    assert set(report["self_intersection"]) == {"ratio", "faces", "pairs", "degenerate_faces"}
    assert set(report["template"]) == {
        "source", "flipped_faces", "flipped_ratio", "area_ratio", "aspect_ratio", "landmark_drift",
        "face_check",
    }  # fmt: skip
    if report["template"]["face_check"] is not None:
        assert set(report["template"]["face_check"]) == {"face_found", "resolution", "views",
                                                         "error"}
    assert set(report["template"]["landmark_drift"]) == {
        "landmarks", "mean", "rms", "max", "mean_relative", "rms_relative", "max_relative",
    }  # fmt: skip
    assert report["mesh"] == {"path": str(mesh), "vertices": len(T), "faces": len(F)}
    mask, pairs = libigl_self_intersections(T * scale, F)
    assert report["self_intersection"]["ratio"] == pytest.approx(mask.mean())
    assert report["self_intersection"]["faces"] == mask.sum()
    assert report["self_intersection"]["pairs"] == pairs
    assert set(report["aspect_ratio"]) == {"min", "p05", "median", "mean", "p95", "max"}
    t = report["template"]
    assert t["flipped_faces"] == 0
    assert t["area_ratio"]["median"] == pytest.approx(scale**2)
    p = drift_metrics.landmark_positions(T, F, lf, bc)
    d = np.linalg.norm(p * scale - p, axis=1)
    drift = t["landmark_drift"]
    assert drift["landmarks"] == 12
    assert drift["mean"] == pytest.approx(d.mean()) and drift["max"] == pytest.approx(d.max())
    assert drift["rms_relative"] == pytest.approx(
        np.sqrt((d**2).mean()) / np.linalg.norm(T.max(0) - T.min(0))
    )
    assert report["clip"] is None

    code, out, _ = _eval(capsys, mesh)
    assert code == 0
    assert "self-intersection" in out and f"{100 * mask.mean():.2f} %" in out


def test_eval_errors(tmp_path, capsys):
    V, F = sphere(1)
    mesh = tmp_path / "mesh.ply"
    trimesh.Trimesh(V, F, process=False).export(mesh)
    other = tmp_path / "other.ply"
    trimesh.Trimesh(*sphere(2), process=False).export(other)
    code, _, err = _eval(capsys, mesh, "--template", other)
    assert code == 1 and "topology" in err
    code, _, err = _eval(capsys, mesh, "--prompt", "a head")
    assert code == 1 and "--clip" in err
    code, _, err = _eval(capsys, tmp_path / "missing.obj")
    assert code == 1 and "no mesh file" in err
    code, _, err = _eval(capsys, mesh, "--prompt", "a head", "--clip", tmp_path / "no-clip")
    assert code == 1 and "does not exist" in err


def test_eval_builtin_head_with_clip(tmp_path, capsys, tiny_clip, rng):
    from hew.mesh.io import write_obj
    from hew.templates import get_template

    head = get_template("makehuman")
    deformed = head.vertices + rng.normal(scale=1e-4, size=head.vertices.shape)
    mesh = tmp_path / "avatar.obj"
    write_obj(head, mesh, vertices=deformed)
    directory = tiny_clip[0]
    code, out, err = _eval(
        capsys, mesh, "--template", "makehuman", "--prompt", "a bald head", "--clip", directory,
        "--views", 3, "--resolution", 32, "--device", "cpu", "--json",
    )  # fmt: skip
    assert code == 0, err
    report = json.loads(out)
    assert report["template"]["source"] == "makehuman"
    expected_si = libigl_self_intersections(deformed, head.faces)[0].mean()
    assert report["self_intersection"]["ratio"] == pytest.approx(expected_si)
    drift = report["template"]["landmark_drift"]
    if head.landmarks is not None:
        assert drift["landmarks"] > 0 and 0 < drift["mean"] < 1e-3
    # The CLIP numbers are the scorer's on the protocol's renders of this mesh.
    c = report["clip"]
    assert set(c) == {"model", "prompt", "views", "resolution", "geometry", "appearance"}
    assert c["views"] == 3 and c["appearance"] is not None
    images = clip_metrics.clip_views(
        deformed, head.faces, views=3, resolution=32, uv=head.uv, uv_faces=head.uv_faces,
        texture=head.material.texture, device="cpu",
    )  # fmt: skip
    assert images["geometry"].shape == (3, 32, 32, 3)
    scorer = clip_metrics.load_clip(str(directory), device="cpu")
    assert c["geometry"] == pytest.approx(
        float(scorer.score(images["geometry"], "a bald head").mean()), abs=1e-4
    )
    assert c["appearance"] == pytest.approx(
        float(scorer.score(images["appearance"], "a bald head").mean()), abs=1e-4
    )
    # Geometry views are grey (uniform albedo); appearance views carry the texture's colour.
    geo, app = images["geometry"], images["appearance"]
    fg = geo.min(-1).values < 0.99
    assert fg.any()
    assert (geo[..., 0] - geo[..., 2]).abs()[fg].max() < 1e-5
    assert (app[..., 0] - app[..., 2]).abs()[fg].mean() > 0.02


def test_appearance_views_put_the_albedo_on_its_faces(tmp_path):
    """hew eval's appearance renders of an exported OBJ (its loader, then clip_views): the
    built-in head's lip colour lands on the lips' pixels (UVs in hew's one convention, v up)."""
    from hew.evaluate.report import _load_eval_mesh
    from hew.mesh.io import write_obj
    from hew.render.cameras import orbit_cameras
    from hew.render.ops import rasterize
    from hew.templates import get_template

    t = get_template("makehuman")
    write_obj(t, tmp_path / "head.obj", texture_name="albedo.png")
    mesh = _load_eval_mesh(str(tmp_path / "head.obj"))
    res, fov, elevation = 192, 40.0, 10.0
    images = clip_metrics.clip_views(mesh["vertices"], mesh["faces"], views=1, resolution=res,
                                uv=mesh["uv"], uv_faces=mesh["uv_faces"],
                                texture=mesh["texture"], elevation=elevation, fov=fov,
                                device="cpu")
    # the same camera as clip_views' (its docstring), to know the face under each pixel
    v = t.vertices
    centre = (v.min(0) + v.max(0)) / 2
    bound = float(np.linalg.norm(v - centre, axis=1).max())
    radius = bound / np.sin(np.radians(fov) / 2) * 1.05
    cams = orbit_cameras(0.0, elevation, radius, fov, target=centre.astype(np.float32),
                         near=max(radius - 1.5 * bound, radius * 1e-3), far=radius + 1.5 * bound)
    rast = rasterize(cams.clip_positions(torch.as_tensor(v, dtype=torch.float32)),
                     torch.as_tensor(t.faces, dtype=torch.int32), res)
    face = rast[0, ..., 3].long().numpy() - 1
    lips = t.part_mask("lips")
    on_lips = (face >= 0) & lips[np.maximum(face, 0)]
    elsewhere = (face >= 0) & ~on_lips
    assert on_lips.sum() > 30 and elsewhere.sum() > 3000
    img = images["appearance"][0].numpy()
    # green / red: 0.54 on the lips, 0.78 on the skin, whatever the light
    lip_coloured = img[..., 1] / np.maximum(img[..., 0], 1e-3) < 0.65
    assert lip_coloured[on_lips].mean() > 0.8
    assert lip_coloured[elsewhere].mean() < 0.02


def _brute_near_vertex_faces(V, F, radius):
    """Every (vertex, face) pair with the face not using the vertex and the closed triangle
    within ``radius[v]`` of it, from libigl's point-triangle distances."""
    pairs = []
    for f in range(len(F)):
        d2, _, _ = igl.point_mesh_squared_distance(V, V, F[f:f + 1].astype(np.int64))
        near = np.flatnonzero(np.sqrt(d2) <= radius)
        pairs += [(v, f) for v in near.tolist() if v not in F[f]]
    pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def test_near_vertex_faces_matches_brute_force(device, rng):
    for _ in range(3):
        V, F = _random_soup(rng, 60, 90)
        radius = rng.uniform(0.05, 0.6, size=len(V))
        d2 = np.stack([igl.point_mesh_squared_distance(V, V, F[f:f + 1].astype(np.int64))[0]
                       for f in range(len(F))])
        # No distance within rounding of its radius: the comparison is not decided by rounding.
        assert np.abs(np.sqrt(d2) - radius[None]).min() > 1e-9
        expected = _brute_near_vertex_faces(V, F, radius)
        got = mesh_quality.near_vertex_faces(V, F, radius, device)
        assert len(expected) > 50
        assert np.array_equal(got, expected)
    # A scalar radius, and more pairs than the first buffer holds (the kernel runs again).
    V, F = _random_soup(rng, 40, 400)
    got = mesh_quality.near_vertex_faces(V, F, 0.8, device)
    assert len(got) > 16 * len(V)
    assert np.array_equal(got, _brute_near_vertex_faces(V, F, np.full(len(V), 0.8)))
    with pytest.raises(MetricsInputError, match="radius"):
        mesh_quality.near_vertex_faces(V, F, -1.0, device)


def test_landmark_error_is_the_one_summary(rng):
    """hew.evaluate.landmark_error, which fit metrics, the face check and the image fit's
    reprojection report: distances and their summaries over the scale, 2D and 3D; bad shapes
    or a scale <= 0 are refused."""
    from hew.evaluate import landmark_error
    from hew.mesh.quality import MetricsInputError

    for dim in (2, 3):
        truth = rng.standard_normal((40, dim))
        points = truth + 0.1 * rng.standard_normal((40, dim))
        scale = float(rng.uniform(0.5, 2.0))
        e = landmark_error(points, truth, scale)
        d = np.sqrt(((points - truth) ** 2).sum(1))
        np.testing.assert_allclose(e["per_landmark"], d, rtol=1e-12)
        for name, want in (("mean", d.mean()), ("median", np.median(d)),
                           ("p90", np.percentile(d, 90)), ("max", d.max())):
            assert e[name] == pytest.approx(want, rel=1e-12)
            assert e[f"{name}_relative"] == pytest.approx(want / scale, rel=1e-12)
    with pytest.raises(MetricsInputError, match=r"\[N, 2\] or \[N, 3\]"):
        landmark_error(np.zeros((4, 3)) + 1.0, np.ones((5, 3)), 1.0)
    with pytest.raises(MetricsInputError, match="must be positive"):
        landmark_error(truth, truth, 0.0)
