"""Posed-image targets rendered from a mesh, in the format ``hew fit --target-images`` reads
(README.md, "Fitting from images"): for tests, benchmarks, and checking a capture set-up.

:func:`write_image_target` renders shaded images (grey, lit from the camera, as MediaPipe
finds faces on them), masks and optionally normal and depth maps of a mesh at given cameras,
and writes them with ``cameras.json`` (OpenCV or OpenGL convention, OpenCV intrinsics),
optionally in another world frame (a similarity applied to the mesh and the cameras alike, as
a calibration's arbitrary world would be).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

__all__ = ["write_image_target"]

_FLIP = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes <-> OpenCV camera axes


def write_image_target(directory: str | Path, vertices: np.ndarray, faces: np.ndarray,
                       cameras, resolution: int = 512, *, to_world=None,
                       convention: str = "opencv", normals: bool = True, depth: bool = False,
                       images: bool = True, extra: dict | None = None) -> dict:
    """Render ``vertices`` [V, 3] / ``faces`` [F, 3] at ``cameras`` (``hew.render.cameras.Cameras``
    [K], symmetric perspective, in the mesh's frame) into ``directory``: ``images/``,
    ``masks/`` (and ``normals/``, ``depth/*.npy``) and ``cameras.json``, square images of
    ``resolution`` pixels. ``to_world`` (a ``hew.fit.Similarity``) expresses everything in
    another world frame: cameras.json's matrices, depths scaled. ``extra`` is merged into
    cameras.json (e.g. ``up``). Returns the written spec."""
    from hew import objectives as L
    from hew.fit.align import Similarity
    from hew.fit.images import _intrinsics_projection
    from hew.landmarks import render_shaded
    from hew.mesh.io import write_image
    from hew.render.cameras import Cameras

    if convention not in ("opencv", "opengl"):
        raise ValueError(f"convention must be 'opencv' or 'opengl', got {convention!r}")
    out = Path(directory)
    to_world = to_world or Similarity()
    v = np.asarray(vertices, np.float64)
    size = int(resolution)
    # OpenCV intrinsics of each camera's field of view, principal point at the image centre
    # (OpenCV's pixel centres on whole numbers: (size - 1) / 2)
    p11 = cameras.projection[:, 1, 1].double().numpy()
    focal = 0.5 * size * p11
    c = 0.5 * (size - 1)
    views, projs = [], []
    for k in range(len(cameras)):
        near = -float(cameras.projection[k, 2, 3]) / (1.0 - float(cameras.projection[k, 2, 2]))
        far = float(cameras.projection[k, 2, 3]) / (float(cameras.projection[k, 2, 2]) + 1.0)
        projs.append(_intrinsics_projection(focal[k], focal[k], c, c, size, size, near, far))
    cams = Cameras(cameras.view, torch.as_tensor(np.stack(projs), dtype=torch.float32),
                   cameras.eye)
    shaded, _ = render_shaded(v, faces, cams, size)
    vt = torch.as_tensor(v, dtype=torch.float32)
    ft = torch.as_tensor(np.asarray(faces), dtype=torch.int32)
    for name in ("images", "masks") + (("normals",) if normals else ()) + (
            ("depth",) if depth else ()):
        (out / name).mkdir(parents=True, exist_ok=True)
    for k in range(len(cams)):
        geo = L.render_geometry(vt, ft, cams[k], size, depth=depth)
        view = cams.view[k].double().numpy()
        rot = view[:3, :3]  # world (mesh frame) -> OpenGL camera
        eye = cams.eye[k].double().numpy()
        # the same camera in the world frame: eye moved, rotation composed, scale dropped
        rot_w = rot @ to_world.rotation.T
        eye_w = to_world.apply(eye[None])[0]
        axes = _FLIP if convention == "opencv" else np.eye(3)
        w2c = np.eye(4)
        w2c[:3, :3] = axes @ rot_w
        w2c[:3, 3] = -(axes @ rot_w) @ eye_w
        stem = f"{k:03d}"
        entry = {"mask": f"masks/{stem}.png", "fx": float(focal[k]), "fy": float(focal[k]),
                 "cx": c, "cy": c, "world_to_camera": w2c.tolist()}
        write_image(out / entry["mask"], geo["mask"][0].numpy())
        if images:
            entry["image"] = f"images/{stem}.png"
            write_image(out / entry["image"], shaded[k])
        if normals:
            n = geo["normals"][0].double().numpy()  # world normals, zero on the background
            n_cam = n @ rot.T
            n_cam = np.where(n_cam[..., 2:3] < 0, -n_cam, n_cam)  # towards the camera (+z)
            n_cam = n_cam @ axes.T
            entry["normal"] = f"normals/{stem}.png"
            write_image(out / entry["normal"], np.clip(0.5 * (n_cam + 1.0), 0.0, 1.0) * (
                geo["coverage"][0].numpy() > 0))
        if depth:
            entry["depth"] = f"depth/{stem}.npy"
            np.save(out / entry["depth"], (geo["depth"][0].numpy() * to_world.scale).astype(
                np.float32))
        views.append(entry)
    spec = {"convention": convention, **(extra or {}), "views": views}
    if not math.isfinite(sum(e["fx"] for e in views)):
        raise ValueError("the cameras' projections are not perspective")
    (out / "cameras.json").write_text(json.dumps(spec, indent=1))
    return spec
