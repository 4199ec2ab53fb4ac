"""Reading an exported avatar's texture back without hew: trimesh's loaders (OBJ + MTL + PNG,
GLB) and trimesh's own UV convention (``visual.uv`` with v up from the image's bottom, sampled by
``trimesh.visual.color.uv_to_color``), so a v flip anywhere in hew's chain shows up here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from trimesh.visual.color import uv_to_color

# The built-in head's albedo (hew.templates.makehuman): skin green 0.62, lips green 0.38.
LIP_GREEN = 128


def face_colours(path: str | Path, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[F, 3] uint8: the texture colour at each face's UV centroid of the mesh file ``path``,
    whose faces must be ``faces`` [F, 3] of ``vertices`` [V, 3] in order (checked)."""
    # No maintain_order: trimesh then splits vertices along UV seams (with it, a vertex keeps one
    # of its UVs and the faces across a seam read the wrong texels).
    from hew.templates.accessories import drop_glb_accessories

    mesh = trimesh.load(str(path), process=False)
    if isinstance(mesh, trimesh.Scene):  # a GLB: the head, without its eyes and teeth
        mesh = drop_glb_accessories(mesh, path).to_mesh()
    assert len(mesh.faces) == len(faces), f"{path}: {len(mesh.faces)} faces, not {len(faces)}"
    np.testing.assert_allclose(mesh.vertices[mesh.faces].mean(1), vertices[faces].mean(1),
                               atol=1e-5 * np.ptp(vertices), err_msg=f"{path}: other faces")
    visual = mesh.visual
    assert visual.kind == "texture" and visual.uv is not None, f"{path}: no texture read"
    image = getattr(visual.material, "image", None) or getattr(
        visual.material, "baseColorTexture", None)
    assert image is not None, f"{path}: no texture image read"
    centroids = np.asarray(visual.uv, np.float64)[mesh.faces].mean(1)
    return uv_to_color(centroids, image)[:, :3]
