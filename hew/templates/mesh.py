"""Any triangle mesh as a template: OBJ, PLY, OFF, GLB/glTF through trimesh.

The file's vertex order is kept exactly (``process=False``: trimesh neither merges nor
reorders vertices), so per-vertex data made for the file still lines up; faces that are quads or
polygons are split into triangles by trimesh. UVs come through as per-corner UVs. The mesh is
validated (``hew.validate``); pass ``repair=True`` to drop unreferenced vertices and degenerate
faces and to re-orient inconsistent faces, with the index maps recorded in ``source_vertex`` /
``source_face``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hew.templates.base import HeadTemplate, Material, TemplateError
from hew.validate import (
    MeshError,
    degenerate_faces,
    orient_faces_consistently,
    remove_faces,
    remove_unreferenced_vertices,
    validate_mesh,
)

__all__ = ["MESH_SUFFIXES", "load_mesh_template"]

MESH_SUFFIXES = (".obj", ".ply", ".off", ".glb", ".gltf", ".stl")


def _as_single_mesh(loaded, path: Path):
    import trimesh

    if isinstance(loaded, trimesh.Scene):
        geometries = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if len(geometries) != 1:
            raise TemplateError(
                f"{path}: a template file must hold exactly one triangle mesh, found "
                f"{len(geometries)} (join them into one mesh first)"
            )
        if len(loaded.graph.nodes_geometry) == 1:
            # Apply the node transform so the mesh sits where the file places it.
            node = loaded.graph.nodes_geometry[0]
            transform, _ = loaded.graph[node]
            mesh = geometries[0].copy()
            if not np.allclose(transform, np.eye(4)):
                mesh.apply_transform(transform)
            return mesh
        return geometries[0]
    if not isinstance(loaded, trimesh.Trimesh):
        raise TemplateError(f"{path}: not a triangle mesh (trimesh read a {type(loaded).__name__})")
    return loaded


def _texture_of(mesh) -> tuple[np.ndarray | None, Material]:
    visual = getattr(mesh, "visual", None)
    material = Material()
    uv = None
    if visual is not None and getattr(visual, "kind", None) == "texture":
        uv = None if visual.uv is None else np.asarray(visual.uv, dtype=np.float64)
        mat = getattr(visual, "material", None)
        image = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if image is not None:
            material.texture = np.asarray(image.convert("RGB"))
        color = getattr(mat, "baseColorFactor", None)
        if color is None:
            color = getattr(mat, "diffuse", None)
        if color is not None:
            c = np.asarray(color, dtype=np.float64).reshape(-1)
            c = c / 255.0 if c.max() > 1.0 else c
            material.base_color = tuple(
                float(x) for x in np.concatenate([c[:3], c[3:4] if len(c) > 3 else [1.0]])
            )
    return uv, material


def load_mesh_template(
    path: str | Path, *, name: str | None = None, repair: bool = False, units: str = "unknown"
) -> HeadTemplate:
    """Load a mesh file as a HeadTemplate (vertices, faces, per-corner UVs, material texture).

    Raises FileNotFoundError for a missing file, TemplateError for an unsupported format and
    MeshError (naming the offending elements) for a mesh that fails validation.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no mesh file at {path}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise TemplateError(
            f"{path}: unsupported mesh format; use one of {', '.join(MESH_SUFFIXES)}"
        )
    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many types for malformed files
        raise TemplateError(f"{path}: trimesh could not read it ({exc})") from exc
    mesh = _as_single_mesh(loaded, path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    uv, material = _texture_of(mesh)
    source_vertex = np.arange(len(vertices))
    source_face = np.arange(len(faces))
    if repair:
        bad = degenerate_faces(vertices, faces)
        faces, kept = remove_faces(faces, bad)
        source_face = source_face[kept]
        faces, _ = orient_faces_consistently(faces)
        vertices, faces, _, new_to_old = remove_unreferenced_vertices(vertices, faces)
        source_vertex = new_to_old
        if uv is not None:
            uv = uv[new_to_old]
    try:
        validate_mesh(vertices, faces)
    except MeshError as exc:
        hint = (
            ""
            if repair
            else " (repair=True drops degenerate faces and unreferenced vertices and re-orients)"
        )
        raise MeshError(f"{path}: {exc}{hint}", exc.problems) from exc
    # trimesh gives UVs per vertex (it splits vertices at UV seams only when processing, which
    # we turned off, so a seam shows as one UV per vertex); store them per corner.
    uv_faces = faces.copy() if uv is not None and len(uv) == len(vertices) else None
    if uv_faces is None:
        uv = None
    return HeadTemplate(
        name=name or path.stem,
        vertices=vertices,
        faces=faces,
        uv=uv,
        uv_faces=uv_faces,
        material=material,
        units=units,
        up_axis="unknown",
        front_axis="unknown",
        source_vertex=source_vertex,
        source_face=source_face,
        metadata={"source": str(path)},
    )
