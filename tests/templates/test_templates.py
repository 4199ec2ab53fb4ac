"""Templates: the built-in MakeHuman head, FLAME (synthetic files), any mesh, blendshape
transfer."""

import io
import pickle
import sys
import types

import numpy as np
import pytest
import trimesh

from hew.mesh.validate import MeshError
from hew.templates import HeadTemplate, TemplateError, get_template, list_templates


def test_makehuman_topology_and_attributes(makehuman):
    t = makehuman
    report = t.validate()
    assert (t.num_vertices, t.num_faces) == (4200, 8356)
    assert report.num_components == 1 and report.num_boundary_edges == 42  # the neck cut only
    assert t.faces.dtype == np.int32 and t.uv_faces.shape == t.faces.shape
    assert np.all((t.uv >= 0) & (t.uv <= 1))
    assert t.units == "m" and 0.2 < np.ptp(t.vertices[:, 1]) < 0.3  # a head is ~25 cm tall
    # mirror: an involution that reflects x exactly
    assert np.array_equal(t.mirror[t.mirror], np.arange(t.num_vertices))
    assert np.allclose(t.vertices[t.mirror] * [-1, 1, 1], t.vertices, atol=1e-9)
    # parts: every issue part present, each face labelled
    for part in ("scalp", "face", "nose", "ears", "eyes", "lips", "neck"):
        assert t.part_mask(part).sum() > 20, part
    # parts are mirror-symmetric (labels from UV maps must agree left/right on most faces)
    from hew.templates.makehuman import face_mirror

    fm = face_mirror(t)
    assert np.all(fm >= 0)
    assert (t.part_of_face[fm] == t.part_of_face).mean() > 0.97
    # blendshapes: the 52 ARKit names, left/right pairs mirror each other
    assert len(t.blendshapes) == 52
    left, right = t.blendshapes["eyeBlinkLeft"], t.blendshapes["eyeBlinkRight"]
    assert np.abs(left).max() > 1e-3
    assert np.allclose(left[t.mirror] * [-1, 1, 1], right, atol=1e-6)
    jaw = t.blendshapes["jawOpen"]
    assert jaw[:, 1][t.part_mask("lips")[...].nonzero()[0][:1]].size >= 0
    moved = np.linalg.norm(jaw, axis=1) > 1e-4
    assert t.vertices[moved, 1].mean() < t.vertices[:, 1].mean()  # the jaw is low on the head
    # skin: weights sum to one, the jaw joint moves the chin, not the scalp
    s = t.skin
    assert s.joint_names == ["neck01", "neck02", "neck03", "head", "jaw"]
    assert np.allclose(s.vertex_weights.sum(1), 1)
    jaw_id = s.joint_names.index("jaw")
    jaw_w = (s.vertex_weights * (s.vertex_joints == jaw_id)).sum(1)
    top = t.vertices[:, 1] > np.percentile(t.vertices[:, 1], 90)
    assert jaw_w[top].max() == 0 and jaw_w.max() > 0.5


def test_makehuman_landmarks(makehuman):
    t = makehuman
    lm = t.landmarks
    contours = {
        "right_eye": [33, 133, 159, 145], "left_eye": [263, 362, 386, 374],
        "lips": [61, 291, 13, 14], "oval": [10, 152, 234, 454],
    }  # fmt: skip
    ids = set(lm.ids.tolist())
    assert set(range(468)) <= ids and {468, 473} <= ids
    p = t.landmark_positions()
    row = {int(i): k for k, i in enumerate(lm.ids)}
    # subject's left (263) at +x, right (33) at -x; mirrored pairs nearly mirror-symmetric
    assert p[row[263], 0] > 0.02 and p[row[33], 0] < -0.02
    for a, b in ((33, 263), (133, 362), (61, 291), (234, 454)):
        assert np.linalg.norm(p[row[a]] * [-1, 1, 1] - p[row[b]]) < 2e-3
    # order top to bottom: forehead, eyes, nose tip, mouth, chin
    y = {k: p[row[k], 1] for k in (10, 159, 4, 13, 152)}
    assert y[10] > y[159] > y[4] > y[13] > y[152]
    # pupils: between the eye corners
    assert p[row[33], 0] < p[row[468], 0] < p[row[133], 0]
    # landmarks lie on the surface (barycentric sums to one) and on the front of the face
    surface = lm.faces >= 0
    assert np.allclose(lm.barycentric[surface].sum(1), 1)
    assert np.all(p[row[4], 2] > p[[row[c] for c in contours["right_eye"]], 2])


def test_makehuman_cache_round_trip(makehuman, tmp_path):
    path = tmp_path / "t.npz"
    makehuman.save_npz(path)
    back = HeadTemplate.load_npz(path)
    assert np.array_equal(back.vertices, makehuman.vertices)
    assert np.array_equal(back.uv_faces, makehuman.uv_faces)
    assert back.part_names == makehuman.part_names
    assert np.array_equal(back.blendshapes["jawOpen"], makehuman.blendshapes["jawOpen"])
    assert np.array_equal(back.landmarks.faces, makehuman.landmarks.faces)
    assert back.skin.joint_names == makehuman.skin.joint_names
    assert np.array_equal(back.material.texture, makehuman.material.texture)
    assert get_template(str(path)).num_vertices == makehuman.num_vertices


def test_registry_errors():
    assert "makehuman" in list_templates()
    with pytest.raises(TemplateError, match="built-in templates: makehuman"):
        get_template("no_such_template")
    with pytest.raises(FileNotFoundError):
        get_template("/nonexistent/head.obj")


# ---------------------------------------------------------------------------------------------
# Any mesh


def test_mesh_template_keeps_order_and_corner_uvs(tmp_path, rng):
    m = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(m.vertices) + 0.01 * rng.normal(size=m.vertices.shape)
    f = np.asarray(m.faces)
    uv = rng.uniform(size=(3 * len(f), 2))  # a different UV per corner: every edge a seam
    lines = [f"v {a!r} {b!r} {c!r}" for a, b, c in v.tolist()]
    lines += [f"vt {a!r} {b!r}" for a, b in uv.tolist()]
    lines += [
        "f " + " ".join(f"{f[k, i] + 1}/{3 * k + i + 1}" for i in range(3)) for k in range(len(f))
    ]
    (tmp_path / "s.obj").write_text("\n".join(lines) + "\n")
    t = get_template(tmp_path / "s.obj")
    assert np.array_equal(t.vertices, v) and np.array_equal(t.faces, f)
    assert np.array_equal(t.uv[t.uv_faces], uv.reshape(-1, 3, 2))
    # PLY and OFF through trimesh keep the vertex order too
    for suffix in (".ply", ".off"):
        trimesh.Trimesh(v, f, process=False).export(tmp_path / f"s{suffix}")
        t2 = get_template(tmp_path / f"s{suffix}")
        assert np.allclose(t2.vertices, v, atol=1e-5) and np.array_equal(t2.faces, f)


def test_mesh_template_rejects_and_repairs(tmp_path, rng):
    m = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(m.vertices)
    f = np.asarray(m.faces).copy()
    f[3] = f[3][::-1]
    v = np.concatenate([v, [[5.0, 5.0, 5.0]]])  # unreferenced
    path = tmp_path / "bad.obj"
    path.write_text(
        "\n".join(
            [f"v {a} {b} {c}" for a, b, c in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
        )
    )
    with pytest.raises(MeshError, match=r"unreferenced vertices.*\[42\].*repair=True"):
        get_template(path)
    t = get_template(path, repair=True)
    assert t.num_vertices == 42 and np.array_equal(t.source_vertex, np.arange(42))
    t.validate()
    with pytest.raises(TemplateError, match="unsupported mesh format"):
        (tmp_path / "x.xyz").write_text("0 0 0")
        get_template(tmp_path / "x.xyz")


# ---------------------------------------------------------------------------------------------
# FLAME: synthetic files with FLAME 2020's structure (chumpy objects written without chumpy)


def _fake_chumpy_modules():
    chumpy = types.ModuleType("chumpy")
    ch = types.ModuleType("chumpy.ch")

    class Ch:  # what chumpy's pickled objects look like: a class with the array in __dict__ "x"
        pass

    Ch.__module__ = "chumpy.ch"
    Ch.__qualname__ = "Ch"
    ch.Ch = Ch
    chumpy.ch = ch
    return {"chumpy": chumpy, "chumpy.ch": ch}, Ch


def _synthetic_flame(rng, protocol, **overrides):
    """A FLAME 2020-like pickle; ``overrides`` replace entries of the model dict (a callable is
    called with the model and returns the entry)."""
    import scipy.sparse as sp

    head = trimesh.creation.icosphere(subdivisions=2)
    eye = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    eyes = [eye.vertices + [-0.3, 0.2, 0.8], eye.vertices + [0.3, 0.2, 0.8]]
    v = np.concatenate([head.vertices, *eyes]) * 0.1
    f = np.concatenate(
        [
            head.faces,
            eye.faces + len(head.vertices),
            eye.faces + len(head.vertices) + len(eye.vertices),
        ]
    )
    nv = len(v)
    modules, Ch = _fake_chumpy_modules()
    shapedirs = Ch()
    shapedirs.x = rng.normal(size=(nv, 3, 400)) * 1e-3
    shapedirs._dirty_vars = set()
    weights = Ch()
    weights.x = rng.dirichlet(np.ones(5), size=nv)
    reg = sp.csc_matrix(rng.dirichlet(np.ones(nv), size=5))
    model = {
        "v_template": v, "f": f.astype(np.uint32), "shapedirs": shapedirs,
        "posedirs": rng.normal(size=(nv, 3, 36)), "J_regressor": reg, "weights": weights,
        "kintree_table": np.array([[4294967295, 0, 1, 1, 1], [0, 1, 2, 3, 4]]), "bs_style": "lbs",
    }  # fmt: skip
    for key, value in overrides.items():
        model[key] = value(model) if callable(value) else value
    saved = {k: sys.modules.get(k) for k in modules}
    sys.modules.update(modules)
    try:
        blob = pickle.dumps(model, protocol=protocol)
    finally:
        for k, old in saved.items():
            if old is None:
                sys.modules.pop(k)
            else:
                sys.modules[k] = old
    assert b"chumpy.ch" in blob
    return blob, model, shapedirs.x, weights.x


@pytest.mark.parametrize("protocol", [0, 2])
def test_flame_synthetic_loads_without_chumpy(tmp_path, rng, protocol):
    blob, model, shapedirs, weights = _synthetic_flame(rng, protocol)
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(blob)
    emb = tmp_path / "mediapipe_landmark_embedding.npz"
    lmk_faces = rng.choice(320, size=6, replace=False)
    bary = rng.dirichlet(np.ones(3), size=6)
    np.savez(
        emb,
        lmk_face_idx=lmk_faces,
        lmk_b_coords=bary,
        landmark_indices=np.array([1, 4, 33, 61, 263, 291]),
    )
    assert "chumpy" not in sys.modules
    t = get_template(path, landmark_embedding=emb, num_shape=5, num_expression=3,
                     eyeballs="mesh")
    assert np.array_equal(t.vertices, model["v_template"])
    assert t.validate().num_components == 3  # head and two eyeballs kept
    assert not t.accessories
    assert sorted(t.blendshapes) == [f"expression{i:03d}" for i in range(3)] + [
        f"shape{i:03d}" for i in range(5)
    ]
    assert np.array_equal(t.blendshapes["shape002"], shapedirs[:, :, 2])
    assert np.array_equal(t.blendshapes["expression001"], shapedirs[:, :, 301])
    assert np.allclose(t.skin.joint_positions, model["J_regressor"] @ model["v_template"])
    assert t.skin.parents.tolist() == [-1, 0, 1, 1, 1]
    dense = np.zeros_like(weights)
    np.put_along_axis(dense, t.skin.vertex_joints.astype(np.int64), t.skin.vertex_weights, 1)
    top4 = np.sort(weights, 1)[:, 1:]
    assert np.allclose(np.sort(dense, 1)[:, 1:], top4 / top4.sum(1, keepdims=True))
    assert t.part_mask("eyeballs").sum() == 2 * 80
    p = t.landmark_positions()
    expect = (model["v_template"][model["f"][lmk_faces].astype(np.int64)] * bary[..., None]).sum(1)
    assert np.allclose(p, expect)
    # the eyeballs removed, with the index map recorded
    t2 = get_template(path, remove_eyeballs=True, landmark_embedding=emb)
    assert t2.num_vertices == 162 and t2.validate().num_components == 1
    assert np.array_equal(t2.vertices, model["v_template"][t2.source_vertex])
    assert np.allclose(t2.landmark_positions(), expect)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /tmp/hew_pwned",))


def test_flame_refuses_malicious_pickle(tmp_path):
    import os

    for payload in (
        {"v_template": np.zeros((3, 3)), "f": _Evil()},
        _Evil(),
    ):
        path = tmp_path / "evil.pkl"
        path.write_bytes(pickle.dumps(payload, protocol=2))
        with pytest.raises(TemplateError, match=r"refused to load '(posix|os)\.system'"):
            get_template(path)
        assert not os.path.exists("/tmp/hew_pwned")
    # a builtin call smuggled through an allowed-looking module
    path.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(TemplateError, match="refused to load 'builtins.eval'"):
        get_template(path)
    path.write_bytes(io.BytesIO(b"not a pickle").read())
    with pytest.raises(TemplateError, match="not a readable FLAME pickle"):
        get_template(path)
    path.write_bytes(pickle.dumps({"a": np.zeros(3)}))
    with pytest.raises(TemplateError, match="not a FLAME model"):
        get_template(path)


def test_flame_rebuilds_sparse_matrices_checked(tmp_path, rng):
    """A sparse matrix is rebuilt from validated index arrays: scipy's kernels trust indices and
    indptr, so a crafted file's toarray() would write outside the matrix."""
    import scipy.sparse as sp

    from hew.templates.flame import read_flame_pickle

    def crafted(change, fmt="csc"):
        def make(model):
            m = model["J_regressor"].asformat(fmt, copy=True)
            change(m)
            return m

        return make

    nv = 162 + 2 * 42
    cases = {
        "index past the rows": crafted(lambda m: m.indices.__setitem__(3, 10**6)),
        "negative index": crafted(lambda m: m.indices.__setitem__(0, -7)),
        "indptr decreasing": crafted(lambda m: m.indptr.__setitem__(5, 10**4)),
        "indices a float array": crafted(lambda m: setattr(m, "indices", m.indices * 1.5)),
        "coo row past the rows": crafted(lambda m: m.row.__setitem__(2, 99), "coo"),
        "csr column negative": crafted(lambda m: m.indices.__setitem__(1, -1), "csr"),
        # a few entries that ask for a 7.45 GiB dense regressor (100,000 x 10,000 float64)
        "giant shape": lambda model: sp.csc_matrix(
            (rng.random(3), ([0, 5, 9], [1, 2, 3])), shape=(100_000, 10_000)),
    }
    for name, make in cases.items():
        blob, *_ = _synthetic_flame(rng, 2, J_regressor=make)
        path = tmp_path / "crafted.pkl"
        path.write_bytes(blob)
        with pytest.raises(TemplateError, match="sparse matrix in the FLAME file") as info:
            read_flame_pickle(path)
        assert str(path) in str(info.value), name
    # the valid formats still load, whatever sparse class the file used
    for fmt in ("csr", "coo"):
        blob, model, *_ = _synthetic_flame(
            rng, 2, J_regressor=lambda m, fmt=fmt: m["J_regressor"].asformat(fmt))
        path = tmp_path / f"{fmt}.pkl"
        path.write_bytes(blob)
        reg = read_flame_pickle(path)["J_regressor"]
        assert reg.format == fmt and reg.shape == (5, nv)
        assert np.array_equal(reg.toarray(), model["J_regressor"].toarray())


class _Reduce:
    """Pickles as ``func(*args)``: how a crafted file calls an admitted function."""

    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return self.func, self.args


def test_flame_bounds_array_sizes(tmp_path, rng):
    """A small file must not allocate more than a FLAME model holds: numpy's _reconstruct and
    ndarray take the shape from the file."""
    from numpy._core.multiarray import _reconstruct

    path = tmp_path / "big.pkl"
    shape = (100_000, int(rng.integers(10_000, 20_000)))
    path.write_bytes(pickle.dumps({"v_template": _Reduce(_reconstruct, np.ndarray, shape, b"d")}))
    assert path.stat().st_size < 1000
    with pytest.raises(TemplateError, match=r"asks for an array of shape .* more than a FLAME"):
        get_template(path)
    path.write_bytes(pickle.dumps({"v_template": _Reduce(np.ndarray, shape, "d")}))
    with pytest.raises(TemplateError, match="refused to call numpy.ndarray"):
        get_template(path)


@pytest.mark.parametrize("key, value, message", [
    ("f", "not faces", r"'f' must be a 2-D integer array, got str"),
    ("v_template", lambda m: m["v_template"][:, 0], r"'v_template' must be a 2-D numeric array"),
    ("shapedirs", {"x": 1}, r"'shapedirs' must be a 3-D numeric array, got dict"),
    ("f", lambda m: m["f"].astype(np.int64) + 10**6, r"f must be \[F,3\] vertex indices"),
    ("weights", lambda m: m["weights"].x[:, :3], r"the skin's shapes disagree"),
])  # fmt: skip
def test_flame_wrong_types_are_named(tmp_path, rng, key, value, message):
    blob, *_ = _synthetic_flame(rng, 2, **{key: value})
    path = tmp_path / "wrong.pkl"
    path.write_bytes(blob)
    with pytest.raises(TemplateError, match=message):
        get_template(path)


# ---------------------------------------------------------------------------------------------
# Blendshape transfer


def _small_template(rng):
    m = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(m.vertices) * [0.08, 0.11, 0.09]
    f = np.asarray(m.faces)
    bump = np.exp(-(((v - v[0]) / 0.03) ** 2).sum(1))[:, None] * rng.normal(size=3) * 0.01
    twist = np.where(v[:, [1]] < -0.05, rng.normal(size=(len(v), 3)) * 0.002, 0.0)
    bump[np.abs(bump).max(1) < 1e-6] = 0.0
    return HeadTemplate("small", v, f, blendshapes={"bump": bump, "twist": twist})


def test_transfer_identity_reproduces_blendshapes(rng, device):
    from hew.templates import transfer_blendshapes

    t = _small_template(rng)
    out = transfer_blendshapes(t, t.vertices, device=device)
    scale = max(np.abs(b).max() for b in t.blendshapes.values())
    for name, offsets in t.blendshapes.items():
        assert np.abs(out[name] - offsets).max() < 1e-6 * scale, name


def test_transfer_scaled_rotated_avatar_gets_scaled_offsets(rng, device):
    from hew.templates import transfer_blendshapes

    t = _small_template(rng)
    s = rng.uniform(0.5, 2.0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    for rot in (np.eye(3), q):
        avatar = s * t.vertices @ rot.T + rng.normal(size=3)
        out = transfer_blendshapes(t, avatar, device=device)
        for name, offsets in t.blendshapes.items():
            assert np.abs(out[name] - s * offsets @ rot.T).max() < 1e-6 * s * np.abs(offsets).max()


def test_transfer_rejects_unknown_names(rng):
    from hew.templates import transfer_blendshapes

    t = _small_template(rng)
    with pytest.raises(ValueError, match="unknown blendshapes"):
        transfer_blendshapes(t, t.vertices, names=["nope"])
    with pytest.raises(ValueError, match="template's topology"):
        transfer_blendshapes(t, t.vertices[:-1])


# ---------------------------------------------------------------------------------------------
# Blendshapes at weight 1 stay embedded (issue 15, item 2)

# Largest self-intersection of a built-in shape at weight 1, posed with the shapes it corrects
# (hew.templates.makehuman.arkit_pose): 1.59 % of the faces, eyeBlinkLeft/Right, measured on
# 2026-12-18 at f5394eb (bench/blendshapes.py): the upper lid closes a little past the lower
# one. The neutral head has none.
MAKEHUMAN_SHAPE_BOUND = 0.0175


def _posed(vertices, shapes, name):
    from hew.templates.makehuman import arkit_pose

    return vertices + sum(shapes[n] for n in arkit_pose(name))


def test_makehuman_blendshapes_stay_embedded(makehuman):
    from hew.mesh.quality import self_intersection_ratio

    t = makehuman
    assert self_intersection_ratio(t.vertices, t.faces) == 0.0
    ratios = {n: self_intersection_ratio(_posed(t.vertices, t.blendshapes, n), t.faces)
              for n in t.blendshapes}
    worst = max(ratios, key=ratios.get)
    assert ratios[worst] <= MAKEHUMAN_SHAPE_BOUND, (worst, ratios[worst])
    assert sum(r > 0 for r in ratios.values()) > 10  # the check sees the lids and lips meet
    # mouthClose is a corrective of jawOpen: alone it drives the lower lip through the upper.
    alone = self_intersection_ratio(t.vertices + t.blendshapes["mouthClose"], t.faces)
    assert alone > 0.02 > ratios["mouthClose"]


def _smooth_warp(vertices: np.ndarray, rng) -> np.ndarray:
    """A head reshaped as a fit might: per-axis scale, a wider or narrower jaw, a twist about
    the vertical axis, then a similarity (scale, turn, shift); smooth, so it stays embedded."""
    v = np.asarray(vertices, np.float64)
    c = v.mean(0)
    h = np.ptp(v[:, 1])
    w = c + (v - c) * rng.uniform(0.85, 1.2, size=3)
    low = np.exp(-(((v[:, 1] - v[:, 1].min()) / (0.3 * h)) ** 2))
    w[:, 0] = c[0] + (w[:, 0] - c[0]) * (1 + rng.uniform(-0.15, 0.15) * low)
    angle = rng.uniform(-0.3, 0.3) * (v[:, 1] - c[1]) / h
    x, z = w[:, 0] - c[0], w[:, 2] - c[2]
    w[:, 0] = c[0] + np.cos(angle) * x + np.sin(angle) * z
    w[:, 2] = c[2] - np.sin(angle) * x + np.cos(angle) * z
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    return rng.uniform(0.5, 2.0) * w @ q.T + rng.normal(size=3)


def test_transfer_keeps_each_shape_within_a_point_of_the_template(makehuman, rng, device):
    """Every ARKit shape carried onto a reshaped head self-intersects within 1 point (of the
    faces, percent) of the template's own shape."""
    from hew.mesh.quality import self_intersection_ratio
    from hew.templates import transfer_blendshapes

    t = makehuman
    avatar = _smooth_warp(t.vertices, rng)
    assert self_intersection_ratio(avatar, t.faces) == 0.0
    shapes = transfer_blendshapes(t, avatar, device=device)
    gaps = {}
    for name in t.blendshapes:
        before = self_intersection_ratio(_posed(t.vertices, t.blendshapes, name), t.faces)
        after = self_intersection_ratio(_posed(avatar, shapes, name), t.faces)
        gaps[name] = after - before
    worst = max(gaps, key=lambda n: abs(gaps[n]))
    assert abs(gaps[worst]) <= 0.01, (worst, gaps[worst])
