"""Mesh validation: each check against a brute-force or libigl reference on fresh meshes."""

import igl
import numpy as np
import pytest
import trimesh

from hew.mesh import validate
from hew.mesh.validate import MeshError, validate_mesh


def _sphere(rng, subdivisions=2):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(m.vertices) * rng.uniform(0.5, 2.0) + rng.normal(size=3)
    return v + 0.01 * rng.normal(size=v.shape), np.asarray(m.faces, dtype=np.int64)


def _grid(rng, n=6):
    """An open (n x n) grid of triangles with jittered vertices: has a boundary."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = np.stack([i.ravel(), j.ravel(), np.zeros(n * n)], 1).astype(float)
    v[:, :2] += 0.1 * rng.uniform(-1, 1, size=(n * n, 2))
    v[:, 2] = 0.2 * rng.normal(size=n * n)
    idx = (i * n + j)[:-1, :-1].ravel()
    f = np.concatenate(
        [np.stack([idx, idx + n, idx + 1], 1), np.stack([idx + 1, idx + n, idx + n + 1], 1)]
    )
    return v, f


def test_valid_meshes_pass_and_report_components(rng):
    v1, f1 = _sphere(rng)
    v2, f2 = _grid(rng)
    v = np.concatenate([v1, v2])
    f = np.concatenate([f1, f2 + len(v1)])
    report = validate_mesh(v, f)
    assert report.num_components == 2
    assert report.num_boundary_edges == len(igl.boundary_facets(f2)[0]) == 4 * (6 - 1)
    assert np.all(report.component_of_vertex[: len(v1)] == report.component_of_vertex[0])
    with pytest.raises(MeshError, match="boundary edges"):
        validate_mesh(v, f, allow_boundary=False)
    assert validate_mesh(v1, f1, allow_boundary=False).num_boundary_edges == 0


def test_non_finite_and_out_of_range_are_named(rng):
    v, f = _sphere(rng)
    bad = v.copy()
    bad[[3, 17]] = [np.nan, 0, np.inf]
    with pytest.raises(MeshError, match=r"2 vertices with NaN.*\[3, 17\]") as info:
        validate_mesh(bad, f)
    assert info.value.problems["non_finite_vertices"].tolist() == [3, 17]
    f_bad = f.copy()
    f_bad[5, 1] = len(v)
    f_bad[9, 0] = -1
    with pytest.raises(MeshError, match=r"faces referencing a vertex outside.*\[5, 9\]"):
        validate_mesh(v, f_bad)
    assert issubclass(MeshError, ValueError)


def test_shape_errors(rng):
    v, f = _sphere(rng)
    with pytest.raises(MeshError, match=r"\[V,3\]"):
        validate_mesh(v[:, :2], f)
    with pytest.raises(MeshError, match="triangles"):
        validate_mesh(v, np.zeros((4, 4), dtype=np.int32))
    with pytest.raises(MeshError, match="integer"):
        validate_mesh(v, f + 0.5)
    with pytest.raises(MeshError, match="no faces"):
        validate_mesh(v, np.zeros((0, 3), dtype=np.int32))


def test_degenerate_faces_against_brute_force(rng):
    v, f = _grid(rng)
    picks = rng.choice(len(f), size=4, replace=False)
    f = f.copy()
    v = v.copy()
    f[picks[0], 2] = f[picks[0], 0]  # repeated index
    # collinear: move a vertex of a face onto the midpoint of its other two
    a, b, c = f[picks[1]]
    v[c] = 0.5 * (v[a] + v[b])
    found = validate.degenerate_faces(v, f)
    # brute force: area from Heron-free cross product, one face at a time
    expected = []
    for k, (i, j, m) in enumerate(f):
        d = 0.5 * np.linalg.norm(np.cross(v[j] - v[i], v[m] - v[i]))
        lmax = max(
            np.linalg.norm(v[j] - v[i]), np.linalg.norm(v[m] - v[j]), np.linalg.norm(v[i] - v[m])
        )
        if len({i, j, m}) < 3 or 2 * d <= 1e-10 * lmax**2:
            expected.append(k)
    assert found.tolist() == expected
    assert picks[0] in found and picks[1] in found
    with pytest.raises(MeshError, match="degenerate faces") as info:
        validate_mesh(v, f)
    assert set(info.value.problems["degenerate_faces"].tolist()) == set(expected)
    f2, kept = validate.remove_degenerate_faces(v, f)
    assert len(f2) == len(f) - len(expected)
    assert np.array_equal(f2, f[kept])


def test_non_manifold_edges_and_vertices_match_libigl(rng):
    v, f = _sphere(rng, 1)
    # a fin: a third face on an existing edge (non-manifold edge)
    a, b = f[0, 0], f[0, 1]
    v_fin = np.concatenate([v, rng.normal(size=(1, 3)) * 3])
    f_fin = np.concatenate([f, [[a, b, len(v)]]])
    nm = validate.non_manifold_edges(f_fin)
    assert nm.tolist() == [sorted([int(a), int(b)])]
    assert igl.is_edge_manifold(f)[0] and not igl.is_edge_manifold(f_fin)[0]
    with pytest.raises(MeshError, match="non-manifold edges"):
        validate_mesh(v_fin, f_fin)

    # a bow-tie: two spheres sharing one vertex
    v2, f2 = _sphere(rng, 1)
    shift = len(v)
    f2 = f2 + shift
    f2[f2 == shift] = 0  # identify vertex 0 of the second sphere with vertex 0 of the first
    vv = np.concatenate([v, v2])
    ff = np.concatenate([f, f2])
    bad = validate.non_manifold_vertices(ff, len(vv))
    assert bad.tolist() == [0]
    manifold = np.asarray(igl.is_vertex_manifold(ff)).reshape(-1).astype(bool)
    referenced = np.isin(np.arange(len(vv)), ff)  # libigl also flags unreferenced vertex 42
    assert np.flatnonzero(~manifold & referenced).tolist() == [0]  # libigl agrees
    with pytest.raises(MeshError, match=r"non-manifold vertices.*\[0\]"):
        validate_mesh(vv, ff, allow_unreferenced=True)


def test_open_fans_and_boundaries_are_manifold(rng):
    v, f = _grid(rng)
    assert validate.non_manifold_vertices(f, len(v)).size == 0
    validate_mesh(v, f)


def test_unreferenced_vertices_and_repair_map(rng):
    v, f = _sphere(rng)
    extra = rng.normal(size=(3, 3))
    # put the unused vertices in the middle of the numbering
    v2 = np.concatenate([v[:10], extra, v[10:]])
    f2 = np.where(f >= 10, f + 3, f)
    assert validate.unreferenced_vertices(len(v2), f2).tolist() == [10, 11, 12]
    with pytest.raises(MeshError, match=r"3 unreferenced vertices.*\[10, 11, 12\]"):
        validate_mesh(v2, f2)
    validate_mesh(v2, f2, allow_unreferenced=True)
    v3, f3, old_to_new, new_to_old = validate.remove_unreferenced_vertices(v2, f2)
    assert np.array_equal(v3, v) and np.array_equal(f3, f)
    assert np.array_equal(old_to_new[[10, 11, 12]], [-1, -1, -1])
    assert np.array_equal(v2[new_to_old], v3)
    assert np.array_equal(old_to_new[new_to_old], np.arange(len(v3)))


def test_winding_check_and_reorientation(rng):
    v, f = _sphere(rng)
    flip = rng.choice(len(f), size=7, replace=False)
    f_bad = f.copy()
    f_bad[flip] = f_bad[flip][:, ::-1]
    edges = validate.inconsistently_wound_edges(f_bad)
    # brute force: an edge is inconsistent when its two faces traverse it the same way
    directed = {}
    for face in f_bad:
        for i in range(3):
            directed.setdefault(tuple(sorted((face[i], face[(i + 1) % 3]))), []).append(
                face[i] < face[(i + 1) % 3]
            )
    expected = sorted(e for e, d in directed.items() if len(d) == 2 and d[0] == d[1])
    assert [tuple(e) for e in edges.tolist()] == [tuple(map(int, e)) for e in expected]
    with pytest.raises(MeshError, match="wound the same way"):
        validate_mesh(v, f_bad)
    fixed, flipped = validate.orient_faces_consistently(f_bad)
    assert set(np.flatnonzero(flipped).tolist()) == set(flip.tolist())
    assert validate.inconsistently_wound_edges(fixed).size == 0
    # the same cyclic triangles as the original outward sphere
    assert np.array_equal(np.sort(fixed, 1), np.sort(f, 1))
    validate_mesh(v, fixed)


def test_duplicate_faces(rng):
    v, f = _sphere(rng)
    f2 = np.concatenate([f, f[[4]][:, [1, 2, 0]]])
    assert validate.duplicate_faces(f2).tolist() == [len(f)]
    with pytest.raises(MeshError, match="duplicate faces"):
        validate_mesh(v, f2)


def test_reports_every_problem_at_once(rng):
    v, f = _sphere(rng)
    v = np.concatenate([v, [[9.0, 9, 9]]])
    f = f.copy()
    f[0] = f[0][::-1]
    with pytest.raises(MeshError) as info:
        validate_mesh(v, f)
    assert set(info.value.problems) == {"unreferenced_vertices", "inconsistently_wound_edges"}
