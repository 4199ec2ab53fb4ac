"""Any triangle mesh as a template: OBJ, PLY, OFF, GLB/glTF through trimesh.

The file's vertex order is kept exactly, so per-vertex data made for the file still lines up:
OBJ is read by ``hew.mesh.io.read_obj`` (per-corner UVs kept, polygons fan-split), the other formats
by trimesh with ``process=False`` (no merging or reordering; one UV per vertex there). The mesh is
validated (``hew.mesh.validate``); pass ``repair=True`` to drop unreferenced vertices and degenerate
faces and to re-orient inconsistent faces, with the index maps recorded in ``source_vertex`` /
``source_face``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hew.mesh.validate import (
    MeshError,
    degenerate_faces,
    orient_faces_consistently,
    point_cloud_error,
    remove_faces,
    remove_unreferenced_vertices,
    validate_mesh,
)
from hew.templates.base import HeadTemplate, Material, TemplateError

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
    if isinstance(loaded, trimesh.PointCloud):
        raise point_cloud_error(path, len(loaded.vertices))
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

    from hew.mesh.io import input_file

    path = input_file(path, "mesh file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise TemplateError(
            f"{path}: unsupported mesh format; use one of {', '.join(MESH_SUFFIXES)}"
        )
    uv_faces = None
    if path.suffix.lower() == ".obj":
        # Our own reader: trimesh would split vertices at UV seams and renumber them.
        from hew.mesh.io import read_image, read_obj

        obj = read_obj(path)  # MeshError naming the file and line of a malformed one
        vertices, faces, uv, uv_faces = obj["vertices"], obj["faces"], obj["uv"], obj["uv_faces"]
        material = Material()
        if obj["texture"] is not None and Path(obj["texture"]).exists():
            material.texture = read_image(obj["texture"])[..., :3]
    else:
        try:
            loaded = trimesh.load(str(path), process=False, maintain_order=True)
        except Exception as exc:  # trimesh raises many types for malformed files
            raise TemplateError(f"{path}: trimesh could not read it ({exc})") from exc
        from hew.templates.accessories import drop_glb_accessories

        mesh = _as_single_mesh(drop_glb_accessories(loaded, path), path)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
        uv, material = _texture_of(mesh)
        if uv is not None and len(uv) == len(vertices):
            uv_faces = faces.copy()  # trimesh gives one UV per vertex
        else:
            uv = None
    source_vertex = np.arange(len(vertices))
    source_face = np.arange(len(faces))
    if repair:
        bad = degenerate_faces(vertices, faces)
        faces, kept = remove_faces(faces, bad)
        source_face = source_face[kept]
        faces, flipped = orient_faces_consistently(faces)
        if uv_faces is not None:
            uv_faces = uv_faces[kept]
            uv_faces = np.where(flipped[:, None], uv_faces[:, [0, 2, 1]], uv_faces)
        vertices, faces, _, new_to_old = remove_unreferenced_vertices(vertices, faces)
        source_vertex = new_to_old
    try:
        validate_mesh(vertices, faces)
    except MeshError as exc:
        hint = (
            ""
            if repair
            else " (repair=True drops degenerate faces and unreferenced vertices and re-orients)"
        )
        raise MeshError(f"{path}: {exc}{hint}", exc.problems) from exc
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
