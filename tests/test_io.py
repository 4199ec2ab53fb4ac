"""Exports: OBJ round trip (exact UVs), GLB contents read back, the Khronos glTF validator."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from hew import io as hio
from hew.templates import HeadTemplate, Landmarks, Material, Skin, get_template

ROOT = Path(__file__).resolve().parent.parent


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


def _validator() -> list[str] | None:
    """(command, NODE_PATH) running tools/validate_gltf.js, None without node or validator."""
    node = shutil.which("node")
    if node is None:
        return None
    paths = [
        os.environ.get("HEW_GLTF_VALIDATOR_PATH", ""),
        str(ROOT / "node_modules"),
        "/tmp/gv/node_modules",
    ]
    for p in paths:
        if p and (Path(p) / "gltf-validator").exists():
            return [node, str(ROOT / "tools" / "validate_gltf.js")], p
    return None


@pytest.mark.skipif(
    _validator() is None, reason="node with the npm package gltf-validator is absent"
)
def test_glb_passes_khronos_validator(tmp_path, rng):
    cmd, node_path = _validator()
    t = _template(rng)
    files = [
        hio.write_glb(t, tmp_path / "full.glb"),
        hio.write_glb(t, tmp_path / "bare.glb", include_skin=False),
    ]
    t.material.texture = None
    files.append(hio.write_glb(t, tmp_path / "untextured.glb"))
    run = subprocess.run(cmd + [str(p) for p in files], capture_output=True, text=True,
                         env={**os.environ, "NODE_PATH": node_path}, timeout=120)  # fmt: skip
    reports = [json.loads(line) for line in run.stdout.splitlines() if line.startswith("{")]
    assert len(reports) == 3, run.stdout + run.stderr
    for r in reports:
        assert r["errors"] == 0, r
    assert run.returncode == 0
