"""Triangle-mesh validation with errors that name the offending elements, and repairs that
return their index maps (nothing is renumbered silently).

Each check is one function named after what it finds, taking ``vertices [V,3]`` and/or
``faces [F,3]`` and returning the indices of the offending elements. ``validate_mesh`` runs
them all and raises one ``MeshError`` listing every problem it found.

Several connected components are fine (FLAME's head and eyeballs): the Poisson solver fixes
one mean per component. Boundaries (a neck cut, the mouth) are fine unless
``allow_boundary=False``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components as _csgraph_components

from hew.errors import HewError

__all__ = [
    "MeshError",
    "MeshReport",
    "as_mesh_arrays",
    "non_finite_vertices",
    "out_of_range_faces",
    "degenerate_faces",
    "duplicate_faces",
    "unique_edges",
    "boundary_edges",
    "non_manifold_edges",
    "non_manifold_vertices",
    "unreferenced_vertices",
    "inconsistently_wound_edges",
    "connected_components",
    "validate_mesh",
    "remove_unreferenced_vertices",
    "remove_faces",
    "remove_degenerate_faces",
    "orient_faces_consistently",
    "point_cloud_error",
]

_LIST_AT_MOST = 10


class MeshError(HewError, ValueError):
    """A mesh that hew cannot use. ``problems`` maps a problem name (``"degenerate_faces"``,
    ``"non_manifold_edges"``, ...) to the offending element indices (int64 arrays)."""

    def __init__(self, message: str, problems: dict[str, np.ndarray] | None = None):
        super().__init__(message)
        self.problems: dict[str, np.ndarray] = problems or {}


def point_cloud_error(path, points: int) -> MeshError:
    """The error for a file that holds points but no faces (a scanner's raw .ply)."""
    return MeshError(f"{path} is a point cloud ({points} points, no faces): hew needs a triangle "
                     "mesh; reconstruct a surface from the points first (e.g. screened Poisson "
                     "reconstruction in MeshLab or Open3D)")


@dataclass(frozen=True)
class MeshReport:
    """What ``validate_mesh`` found on a mesh it accepted."""

    num_vertices: int
    num_faces: int
    num_components: int
    component_of_vertex: np.ndarray = field(repr=False)  # [V] int64
    num_boundary_edges: int
    num_unreferenced_vertices: int


def _listing(indices: np.ndarray) -> str:
    items = [str(x) for x in np.asarray(indices)[:_LIST_AT_MOST].tolist()]
    more = len(indices) - len(items)
    return "[" + ", ".join(items) + (f", ... {more} more" if more > 0 else "") + "]"


def as_mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check shapes and dtypes; return ``(vertices [V,3] float64, faces [F,3] int64)``.

    Raises MeshError when ``vertices`` is not [V,3] real or ``faces`` is not [F,3] integer.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.issubdtype(v.dtype, np.number):
        raise MeshError(f"vertices must be a real [V,3] array, got shape {v.shape} {v.dtype}")
    if np.iscomplexobj(v):
        raise MeshError("vertices must be real, got a complex array")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MeshError(
            f"faces must be a [F,3] array of vertex indices (triangles), got shape {f.shape}; "
            "split quads or polygons into triangles first"
        )
    if not np.issubdtype(f.dtype, np.integer):
        if f.size and np.issubdtype(f.dtype, np.floating) and np.all(f == np.round(f)):
            f = f.astype(np.int64)
        elif f.size:
            raise MeshError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
        else:
            f = f.astype(np.int64)
    return v.astype(np.float64, copy=False), f.astype(np.int64, copy=False)


def non_finite_vertices(vertices: np.ndarray) -> np.ndarray:
    """Indices of vertices [V,3] with a NaN or infinite coordinate."""
    return np.flatnonzero(~np.all(np.isfinite(vertices), axis=1))


def out_of_range_faces(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Indices of faces [F,3] referencing a vertex outside ``0 .. num_vertices-1``."""
    f = np.asarray(faces)
    return np.flatnonzero(np.any((f < 0) | (f >= num_vertices), axis=1))


def degenerate_faces(vertices: np.ndarray, faces: np.ndarray, rel_tol: float = 1e-10) -> np.ndarray:
    """Indices of faces [F,3] that are degenerate: a repeated vertex index, or (near-)collinear
    corners, ``2 * area <= rel_tol * longest_edge**2`` (scale-invariant; zero-length faces too).

    Their per-face gradient does not exist, so the Poisson system would divide by zero.
    """
    f = np.asarray(faces)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    p = vertices[f]
    e0, e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 1], p[:, 0] - p[:, 2]
    double_area = np.linalg.norm(np.cross(e0, -e2), axis=1)
    longest_sq = np.max(np.stack([(e * e).sum(1) for e in (e0, e1, e2)], 1), axis=1)
    with np.errstate(invalid="ignore"):
        flat = ~(double_area > rel_tol * longest_sq)  # also catches NaN and 0 <= 0
    return np.flatnonzero(repeated | flat)


def duplicate_faces(faces: np.ndarray) -> np.ndarray:
    """Indices of faces [F,3] that repeat an earlier face's vertex set (any order or winding)."""
    key = np.sort(np.asarray(faces), axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    keep = np.zeros(len(key), dtype=bool)
    keep[first] = True
    return np.flatnonzero(~keep)


def _edge_incidence(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Directed half-edges (f, i): edge ``faces[f,i] -> faces[f,(i+1)%3]``.

    Returns ``(edges [E,2] sorted, edge_of_halfedge [3F], counts [E])``; half-edge
    ``h = i * F + f`` (corner-major) runs from corner i to corner (i+1)%3 of face f.
    """
    f = np.asarray(faces)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    undirected = np.sort(directed, axis=1)
    edges, inverse, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    return edges, inverse.reshape(-1), counts


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges [E,2] (each row sorted) of the triangles [F,3]."""
    return _edge_incidence(faces)[0]


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """Edges [B,2] (sorted vertex pairs) that belong to exactly one face."""
    edges, _, counts = _edge_incidence(faces)
    return edges[counts == 1]


def non_manifold_edges(faces: np.ndarray) -> np.ndarray:
    """Edges [N,2] (sorted vertex pairs) shared by more than two faces."""
    edges, _, counts = _edge_incidence(faces)
    return edges[counts > 2]


def non_manifold_vertices(faces: np.ndarray, num_vertices: int | None = None) -> np.ndarray:
    """Indices of vertices whose incident faces do not form one fan (a disc or an open fan):
    two surfaces touching at a point ("bow-tie"), or a vertex on a non-manifold edge.

    Counted by grouping each vertex's face corners that are joined across a shared edge.
    """
    f = np.asarray(faces, dtype=np.int64)
    nf = len(f)
    if nf == 0:
        return np.zeros(0, dtype=np.int64)
    nv = int(f.max()) + 1 if num_vertices is None else num_vertices
    _, edge_of, counts = _edge_incidence(f)
    # Half-edge h = i*F + face runs from corner i to corner (i+1)%3 of its face; it joins the
    # corners at its two ends to the corners at the same vertices in the other faces of the edge.
    face_of = np.tile(np.arange(nf), 3)
    corner_i = np.repeat(np.arange(3), nf)
    start_corner = corner_i * nf + face_of  # corner id = i*F + face
    end_corner = ((corner_i + 1) % 3) * nf + face_of
    start_vertex = f[face_of, corner_i]
    # Pair up corners at the same vertex along the same edge: sort by (edge, vertex) and link
    # consecutive entries of each group (a chain connects the whole group).
    edge2 = np.concatenate([edge_of, edge_of])
    vert2 = np.concatenate([start_vertex, f[face_of, (corner_i + 1) % 3]])
    corner2 = np.concatenate([start_corner, end_corner])
    order = np.lexsort((vert2, edge2))
    e_s, v_s, c_s = edge2[order], vert2[order], corner2[order]
    same = (e_s[1:] == e_s[:-1]) & (v_s[1:] == v_s[:-1])
    a, b = c_s[:-1][same], c_s[1:][same]
    n_corners = 3 * nf
    graph = sp.coo_matrix((np.ones(len(a)), (a, b)), shape=(n_corners, n_corners))
    _, fan = _csgraph_components(graph, directed=False)
    corner_vertex = f.T.reshape(-1)  # corner id i*F+face -> vertex
    fans_per_vertex = np.zeros(nv, dtype=np.int64)
    pairs = np.unique(np.stack([corner_vertex, fan], 1), axis=0)
    np.add.at(fans_per_vertex, pairs[:, 0], 1)
    bad = fans_per_vertex > 1
    # A vertex on an edge of three or more faces is non-manifold even if its fan is connected.
    nm_edges = _edge_incidence(f)[0][counts > 2]
    bad[nm_edges.reshape(-1)] = True
    return np.flatnonzero(bad)


def unreferenced_vertices(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Indices of vertices ``0 .. num_vertices-1`` that no face references."""
    used = np.zeros(num_vertices, dtype=bool)
    f = np.asarray(faces).reshape(-1)
    used[f[(f >= 0) & (f < num_vertices)]] = True
    return np.flatnonzero(~used)


def inconsistently_wound_edges(faces: np.ndarray) -> np.ndarray:
    """Edges [N,2] (sorted vertex pairs) of exactly two faces that traverse them in the same
    direction: the two faces' normals disagree (one of them is flipped)."""
    f = np.asarray(faces)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    edges, edge_of, counts = _edge_incidence(f)
    forward = directed[:, 0] < directed[:, 1]
    n_forward = np.bincount(edge_of, weights=forward, minlength=len(edges))
    bad = (counts == 2) & (n_forward != 1)
    return edges[bad]


def connected_components(faces: np.ndarray, num_vertices: int) -> tuple[int, np.ndarray]:
    """Components of the mesh joined through faces: ``(count, component_of_vertex [V])``.

    An unreferenced vertex is a component of its own.
    """
    f = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    graph = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(num_vertices,) * 2)
    count, labels = _csgraph_components(graph, directed=False)
    return int(count), labels.astype(np.int64)


def validate_mesh(
    vertices,
    faces,
    *,
    allow_boundary: bool = True,
    allow_unreferenced: bool = False,
    allow_duplicate_faces: bool = False,
    check_winding: bool = True,
    degenerate_rel_tol: float = 1e-10,
) -> MeshReport:
    """Check a triangle mesh ``vertices [V,3]``, ``faces [F,3]`` for what breaks the per-face
    Jacobian / Poisson machinery: shapes, non-finite coordinates, out-of-range indices,
    degenerate faces, duplicate faces, non-manifold edges and vertices, unreferenced vertices,
    inconsistent winding and (if ``allow_boundary`` is False) boundary edges.

    Returns a MeshReport (components, boundary size) when the mesh is usable; raises one
    MeshError listing every problem, with the offending indices, otherwise.
    """
    v, f = as_mesh_arrays(vertices, faces)
    nv = len(v)
    if len(f) == 0:
        raise MeshError("the mesh has no faces")
    problems: dict[str, np.ndarray] = {}
    lines: list[str] = []

    def note(name: str, found: np.ndarray, what: str, fix: str) -> None:
        if len(found):
            problems[name] = np.asarray(found, dtype=np.int64)
            shown = found if found.ndim == 1 else [tuple(e) for e in found.tolist()]
            lines.append(f"{len(found)} {what}: {_listing(np.asarray(shown, dtype=object))}; {fix}")

    note(
        "non_finite_vertices",
        non_finite_vertices(v),
        "vertices with NaN or infinite coordinates",
        "fix or drop those vertices",
    )
    bad_index = out_of_range_faces(f, nv)
    note(
        "out_of_range_faces",
        bad_index,
        f"faces referencing a vertex outside 0..{nv - 1}",
        "faces index vertices from 0 (OBJ's 1-based indices must be shifted)",
    )
    if len(bad_index) or "non_finite_vertices" in problems:
        # The topological checks below would index out of bounds or see NaN areas.
        raise MeshError("invalid mesh: " + "; ".join(lines), problems)

    note(
        "degenerate_faces",
        degenerate_faces(v, f, degenerate_rel_tol),
        "degenerate faces (repeated vertex or zero area)",
        "remove them with hew.mesh.validate.remove_degenerate_faces (returns the kept-face map)",
    )
    if not allow_duplicate_faces:
        note(
            "duplicate_faces",
            duplicate_faces(f),
            "duplicate faces (same three vertices as an earlier face)",
            "remove them with hew.mesh.validate.remove_faces",
        )
    note(
        "non_manifold_edges",
        non_manifold_edges(f),
        "non-manifold edges (shared by more than two faces)",
        "split the surfaces apart (each edge may border at most two faces)",
    )
    note(
        "non_manifold_vertices",
        non_manifold_vertices(f, nv),
        "non-manifold vertices (faces around them form more than one fan)",
        "duplicate the vertex per fan (igl.split_nonmanifold) or remove the touching faces",
    )
    if not allow_unreferenced:
        note(
            "unreferenced_vertices",
            unreferenced_vertices(nv, f),
            "unreferenced vertices (in no face)",
            "drop them with hew.mesh.validate.remove_unreferenced_vertices (returns the index map)",
        )
    if check_winding:
        note(
            "inconsistently_wound_edges",
            inconsistently_wound_edges(f),
            "edges whose two faces are wound the same way (inconsistent orientation)",
            "re-orient with hew.mesh.validate.orient_faces_consistently",
        )
    n_boundary = len(boundary_edges(f))
    if not allow_boundary:
        note(
            "boundary_edges",
            boundary_edges(f),
            "boundary edges (the mesh is not closed)",
            "close the holes or pass allow_boundary=True",
        )
    if problems:
        raise MeshError("invalid mesh: " + "; ".join(lines), problems)
    count, labels = connected_components(f, nv)
    return MeshReport(
        num_vertices=nv,
        num_faces=len(f),
        num_components=count,
        component_of_vertex=labels,
        num_boundary_edges=n_boundary,
        num_unreferenced_vertices=len(unreferenced_vertices(nv, f)),
    )


# --------------------------------------------------------------------------------------------
# Repairs: each returns its index maps so attributes (UVs, blendshapes, landmarks) can follow.


def remove_unreferenced_vertices(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Drop vertices no face uses.

    Returns ``(vertices [V',3], faces [F,3] renumbered, old_to_new [V] (-1 where dropped),
    new_to_old [V'])``; per-vertex attributes follow with ``attr[new_to_old]``.
    """
    v, f = as_mesh_arrays(vertices, faces)
    used = np.zeros(len(v), dtype=bool)
    used[f.reshape(-1)] = True
    new_to_old = np.flatnonzero(used)
    old_to_new = np.full(len(v), -1, dtype=np.int64)
    old_to_new[new_to_old] = np.arange(len(new_to_old))
    return v[new_to_old], old_to_new[f], old_to_new, new_to_old


def remove_faces(faces: np.ndarray, drop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove the faces with indices ``drop``: ``(faces [F',3], kept [F'] old face indices)``;
    per-face attributes follow with ``attr[kept]``. Vertices are not renumbered."""
    f = np.asarray(faces)
    keep = np.ones(len(f), dtype=bool)
    keep[np.asarray(drop, dtype=np.int64)] = False
    kept = np.flatnonzero(keep)
    return f[kept], kept


def remove_degenerate_faces(
    vertices: np.ndarray, faces: np.ndarray, rel_tol: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """Remove degenerate faces (see ``degenerate_faces``): ``(faces [F',3], kept [F'])``."""
    v, f = as_mesh_arrays(vertices, faces)
    return remove_faces(f, degenerate_faces(v, f, rel_tol))


def orient_faces_consistently(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flip faces so that each edge-manifold patch is consistently wound (libigl
    ``bfs_orient``; a patch keeps the winding of its first face, so an outward mesh whose few
    faces are flipped comes back outward when most of each patch was right: the majority
    winding of each patch is kept).

    Returns ``(faces [F,3], flipped [F] bool)``; vertex indices are not renumbered.
    """
    import igl

    f = np.asarray(faces)
    dtype = f.dtype if np.issubdtype(f.dtype, np.integer) else np.int64
    f = np.ascontiguousarray(f, dtype=np.int64)
    oriented, patch = igl.bfs_orient(f)
    oriented = np.asarray(oriented, dtype=np.int64)
    patch = np.asarray(patch).reshape(-1)
    # bfs_orient may also rotate a face's corners: a face is flipped when its first oriented
    # edge is not one of the original face's directed edges.
    a, b = oriented[:, 0], oriented[:, 1]
    same = ((f[:, 0] == a) & (f[:, 1] == b)) | ((f[:, 1] == a) & (f[:, 2] == b))
    same |= (f[:, 2] == a) & (f[:, 0] == b)
    flipped = ~same
    # bfs_orient keeps the seed face's winding; keep each patch's majority winding instead.
    for p in np.unique(patch):
        members = patch == p
        if flipped[members].sum() * 2 > members.sum():
            flipped[members] = ~flipped[members]
    result = np.where(flipped[:, None], f[:, [0, 2, 1]], f)
    return result.astype(dtype), flipped
