"""Exports: OBJ round trip (exact UVs), GLB contents read back, the Khronos glTF validator."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from gltf_validator import needs_validator, validate

from hew.mesh import io as hio
from hew.templates import HeadTemplate, Landmarks, Material, Skin, get_template

ROOT = Path(__file__).resolve().parents[2]


def _template(rng) -> HeadTemplate:
    m = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(m.vertices) * 0.1 + 0.001 * rng.normal(size=m.vertices.shape)
    f = np.asarray(m.faces)
    nf = len(f)
    uv = rng.uniform(size=(nf + 7, 2))
    uv_faces = rng.integers(0, len(uv), size=(nf, 3))
    j = rng.integers(0, 3, size=(len(v), 2))
    w = rng.dirichlet([1, 1], size=len(v))
    return HeadTemplate(
        "sphere",
        v,
        f,
        uv=uv,
        uv_faces=uv_faces,
        landmarks=Landmarks(
            [5, 9, 468], [3, 17, -1], [[0.2, 0.3, 0.5], [1, 0, 0], [0, 0, 0]], {468: [5, 9]}
        ),
        part_of_face=rng.integers(0, 2, size=nf),
        part_names=["a", "b"],
        blendshapes={
            "up": rng.normal(size=v.shape) * 1e-3,
            "down": rng.normal(size=v.shape) * 1e-3,
        },
        skin=Skin(["root", "mid", "tip"], [-1, 0, 1], rng.normal(size=(3, 3)) * 0.05, j, w),
        material=Material(
            "m", (0.9, 0.8, 0.7, 1.0), rng.integers(0, 255, size=(16, 32, 3), dtype=np.uint8)
        ),
    )


def test_obj_round_trip_is_exact(tmp_path, rng):
    t = _template(rng)
    written = hio.export_template(t, tmp_path / "a.obj")
    names = sorted(p.name for p in written)
    assert names == ["a.landmarks.json", "a.mtl", "a.obj", "a.parts.json", "a_albedo.png"]
    back = get_template(tmp_path / "a.obj")
    assert np.array_equal(back.vertices, t.vertices)
    assert np.array_equal(back.faces, t.faces)
    assert np.array_equal(back.uv[back.uv_faces], t.uv[t.uv_faces])  # bit-exact UVs
    assert np.array_equal(back.material.texture, t.material.texture)
    lm = json.loads((tmp_path / "a.landmarks.json").read_text())
    assert np.allclose(lm["positions"], t.landmark_positions())
    expect = (
        0.2 * t.vertices[t.faces[3, 0]]
        + 0.3 * t.vertices[t.faces[3, 1]]
        + 0.5 * t.vertices[t.faces[3, 2]]
    )
    assert np.allclose(lm["positions"][0], expect)
    assert np.allclose(lm["positions"][2], 0.5 * (expect + t.vertices[t.faces[17, 0]]))
    parts = json.loads((tmp_path / "a.parts.json").read_text())
    assert parts["part_of_face"] == t.part_of_face.tolist()


def _hostile_obj(rng) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """An OBJ as exporters in the wild write them: a UTF-8 byte-order mark, a Latin-1 comment,
    tabs and runs of spaces, quads, negative (relative) indices and every corner form.
    Returns (bytes, vertices [V,3], triangles [F,3], uv [U,2], uv triangles [F,3])."""
    m = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(m.vertices) + 0.01 * rng.normal(size=m.vertices.shape)
    uv = rng.uniform(size=(len(v), 2))
    # pairs of triangles sharing an edge become quads where possible; the rest stay triangles
    tris = np.asarray(m.faces)
    lines = ["# t\xeate sculpt\xe9e (Latin-1)", "mtllib\tnone.mtl"]
    lines += [f"v\t{x:.17g}  {y:.17g}\t{z:.17g}" for x, y, z in v]
    lines += [f"vt {a:.17g}\t{b:.17g}" for a, b in uv]
    lines += ["vn 0 0 1"]
    faces, corner_kinds = [], ["{v}/{t}", "{v}/{t}/1", "{v}/{t}/-1"]
    for i, (a, b, c) in enumerate(tris):
        kind = corner_kinds[i % 3]
        refs = []
        for k in (a, b, c):
            # half of the corners as negative indices, relative to the last v / vt read
            vi, ti = (k + 1, k + 1) if rng.random() < 0.5 else (k - len(v), k - len(uv))
            refs.append(kind.format(v=vi, t=ti))
        lines.append("f\t" + "  ".join(refs))
        faces.append((a, b, c))
    data = b"\xef\xbb\xbf" + ("\n".join(lines) + "\n").encode("latin-1")
    return data, v, np.asarray(faces), uv, tris


def test_obj_reader_tolerates_what_exporters_write(tmp_path, rng):
    data, v, f, uv, uf = _hostile_obj(rng)
    path = tmp_path / "wild.obj"
    path.write_bytes(data)
    m = hio.read_obj(path)
    assert np.array_equal(m["vertices"], v)  # the BOM does not drop the first vertex
    assert np.array_equal(m["faces"], f)
    assert np.array_equal(m["uv"][m["uv_faces"]], uv[uf])
    # a quad and the 'f v' / 'v//vn' forms, against trimesh's reader on the same file cleaned
    # (this trimesh reads no vertex after a byte-order mark or a tab)
    geometry = [line for line in data.split(b"\n") if not line.startswith((b"vt", b"f"))]
    geometry += [b"f\t1//1 2//1 3//1 4//1", b"f -1 -2 -3"]
    path.write_bytes(b"\n".join(geometry) + b"\n")
    m = hio.read_obj(path)
    clean = tmp_path / "clean.obj"
    clean.write_bytes(b"\n".join(geometry)[3:].replace(b"\t", b" ") + b"\n")
    ref = trimesh.load(str(clean), process=False, maintain_order=True, force="mesh")
    assert np.array_equal(m["vertices"], v) and np.array_equal(ref.vertices, v)
    n = len(v)
    assert m["faces"].tolist() == [[0, 1, 2], [0, 2, 3], [n - 1, n - 2, n - 3]]
    # the same triangles, each possibly started at another corner (trimesh splits a quad 0-2)
    def canon(tri):
        return [tuple(np.roll(t, -int(np.argmin(t)))) for t in tri]

    assert canon(m["faces"]) == canon(ref.faces) and m["uv"] is None


@pytest.mark.parametrize("line, message", [
    ("v 1 2", r":7: a 'v' line needs 3 numbers"),
    ("f 1 2", r":7: a face needs at least 3 corners"),
    ("f 1 2 x", r":7: face corners are 'v', 'v/vt'"),
    ("f 1 2 5", r":7: the face 'f 1 2 5' refers to a vertex that does not exist: the file has 4"),
    ("f 1 2 0", r":7: the face 'f 1 2 0' refers to a vertex"),
    ("f -1 -2 -5", r":7: the face 'f -1 -2 -5' refers to a vertex"),
    ("f 1/1 2/2 3/9", r":7: the face 'f 1/1 2/2 3/9' refers to a texture coordinate that does not "
                      r"exist: the file has 3"),
])  # fmt: skip
def test_obj_errors_name_file_line_and_obj_indices(tmp_path, rng, line, message):
    from hew.mesh.validate import MeshError

    v = rng.normal(size=(4, 3))
    body = ["vt 0 0", "vt 1 0", "vt 0 1"] + [f"v {x} {y} {z}" for x, y, z in v[:3]]
    body += [line, f"v {v[3, 0]} {v[3, 1]} {v[3, 2]}"]  # the bad line is line 7
    path = tmp_path / "bad.obj"
    path.write_text("\n".join(body) + "\n")
    with pytest.raises(MeshError, match=str(path).replace(".", r"\.") + message):
        hio.read_obj(path)
    folder = tmp_path / "x.obj"
    folder.mkdir()
    with pytest.raises(FileNotFoundError, match="x.obj is a directory, not a mesh file"):
        hio.read_obj(folder)


def test_glb_contents(tmp_path, rng):
    t = _template(rng)
    path = hio.write_glb(t, tmp_path / "a.glb", morph_weights={"up": 0.25})
    gltf, blob = hio.read_glb(path)
    prim = gltf["meshes"][0]["primitives"][0]
    acc = lambda i: hio.glb_accessor(gltf, blob, i)  # noqa: E731
    src = acc(prim["attributes"]["_HEW_VERTEX"])[:, 0].astype(np.int64)
    pos = acc(prim["attributes"]["POSITION"])
    tris = acc(prim["indices"]).reshape(-1, 3)
    uv = acc(prim["attributes"]["TEXCOORD_0"])
    assert np.allclose(pos, t.vertices[src], atol=1e-7)
    assert np.array_equal(src[tris], t.faces)  # same triangles, same order
    assert np.allclose(
        uv[tris], np.stack([t.uv[..., 0], 1 - t.uv[..., 1]], -1)[t.uv_faces], atol=1e-7
    )
    names = gltf["meshes"][0]["extras"]["targetNames"]
    assert names == ["up", "down"] and gltf["meshes"][0]["weights"] == [0.25, 0.0]
    for k, name in enumerate(names):
        assert np.allclose(acc(prim["targets"][k]["POSITION"]), t.blendshapes[name][src], atol=1e-9)
    dense = np.zeros((len(src), 3))
    joints = acc(prim["attributes"]["JOINTS_0"]).astype(np.int64)
    weights = acc(prim["attributes"]["WEIGHTS_0"])
    np.add.at(dense, (np.arange(len(src))[:, None].repeat(4, 1), joints), weights)
    expect = np.zeros((len(t.vertices), 3))
    np.add.at(
        expect,
        (np.arange(len(t.vertices))[:, None].repeat(2, 1), t.skin.vertex_joints),
        t.skin.vertex_weights,
    )
    assert np.allclose(dense, expect[src], atol=1e-6)
    ibm = acc(gltf["skins"][0]["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
    assert np.allclose(ibm[:, :3, 3], -t.skin.joint_positions, atol=1e-7)
    # trimesh (an independent reader) opens it
    scene = trimesh.load(path)
    geom = list(scene.geometry.values())[0]
    assert len(geom.faces) == len(t.faces)


@needs_validator
def test_glb_passes_khronos_validator(tmp_path, rng):
    t = _template(rng)
    files = [
        hio.write_glb(t, tmp_path / "full.glb"),
        hio.write_glb(t, tmp_path / "bare.glb", include_skin=False),
    ]
    t.material.texture = None
    files.append(hio.write_glb(t, tmp_path / "untextured.glb"))
    reports, run = validate(files)
    assert len(reports) == 3, run.stdout + run.stderr
    for r in reports:
        assert r["errors"] == 0, r
    assert run.returncode == 0


def _with_accessories(t: HeadTemplate, rng) -> HeadTemplate:
    """``t`` with an eye (per-vertex colours) and a jaw part (one colour), a 'head' joint."""
    from hew.templates.accessories import Accessory, uv_sphere_eye

    t.skin.joint_names = ["root", "head", "tip"]
    centre = rng.normal(size=3) * 0.01
    v, f, c = uv_sphere_eye(centre, 0.012)
    box = trimesh.creation.box([0.03, 0.01, 0.02])
    anchors = rng.choice(len(t.vertices), 6, replace=False)
    t.accessories = [
        Accessory("eye_L", v, f, c, centre, driver="eye_left", anchors=anchors),
        Accessory("teeth_lower", box.vertices, box.faces, np.tile([0.9, 0.9, 0.8], (8, 1)),
                  rng.normal(size=3) * 0.01, angle_per_weight=0.4, driver="jaw",
                  anchors=anchors),
    ]
    return t


@needs_validator
def test_glb_with_accessories_passes_khronos_validator(tmp_path, rng):
    """Eyes and teeth as their own meshes, materials and nodes (under the head joint, or scene
    roots without a skin), turned by the animation: 0 errors, 0 warnings."""
    t = _with_accessories(_template(rng), rng)
    frames = 5
    anim = hio.GlbAnimation(np.arange(frames) / 24.0, ["up"], rng.uniform(size=(frames, 1)),
                            np.tile([0.0, 0.0, 0.0, 1.0], (frames, 1)), joint="head",
                            eyes=rng.uniform(-0.3, 0.3, size=(frames, 4)))
    files = [hio.write_glb(t, tmp_path / "skinned.glb", animation=anim),
             hio.write_glb(t, tmp_path / "bare.glb", include_skin=False,
                           animation=dataclasses.replace(anim, rotations=None))]
    reports, run = validate(files)
    assert len(reports) == 2, run.stdout + run.stderr
    for r in reports:
        assert r["errors"] == 0 and r["warnings"] == 0, r
    gltf, _ = hio.read_glb(files[0])
    head = gltf["nodes"][2]  # the joints follow the mesh node: root, head, tip
    assert head["name"] == "head"
    assert [gltf["nodes"][c]["name"] for c in head["children"] if "mesh" in gltf["nodes"][c]] \
        == ["eye_L", "teeth_lower"]
    back = hio.read_glb_template(files[1])
    assert [a.name for a in back.accessories] == ["eye_L", "teeth_lower"]
    assert np.allclose(back.accessories[0].vertices, t.accessories[0].vertices, atol=1e-6)
