"""Measurements of a result mesh: self-intersection, triangle quality against a template of the
same topology, landmark drift, and the CLIP score of rendered views against a prompt.

Shapes: ``vertices [V,3]`` real (numpy or torch; computed in float64), ``faces [F,3]`` integer,
``images [B,H,W,3]`` float in [0, 1]. Functions return numpy arrays or Python floats.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "MetricsInputError",
    "ClipWeightsUnavailable",
    "SelfIntersections",
    "self_intersections",
    "self_intersecting_faces",
    "self_intersection_ratio",
    "face_areas",
    "aspect_ratios",
    "normal_cosines",
    "flipped_faces",
    "triangle_quality",
    "landmark_positions",
    "landmark_drift",
    "ClipScorer",
    "import_transformers",
    "load_clip",
    "clip_score",
    "clip_views",
]


class MetricsInputError(ValueError):
    """Input a metric cannot measure (wrong shape, indices out of range, NaN, ...)."""


class ClipWeightsUnavailable(ValueError):
    """The CLIP weights named are not on this machine (and hew does not download at run time)."""


# --------------------------------------------------------------------------------------------
# Input checking


def _numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor on any device
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _mesh_arrays(
    vertices: Any, faces: Any, what: str = "vertices"
) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices [V,3] float64 contiguous, faces [F,3] int32 contiguous)``, or a
    MetricsInputError that says what is wrong."""
    v = _numpy(vertices)
    f = _numpy(faces)
    if (
        v.ndim != 2
        or v.shape[1] != 3
        or not np.issubdtype(v.dtype, np.number)
        or np.iscomplexobj(v)
    ):
        raise MetricsInputError(f"{what} must be a real [V,3] array, got shape {v.shape} {v.dtype}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise MetricsInputError(
            f"faces must be a [F,3] array of vertex indices, got shape {f.shape}; "
            "triangulate quads first"
        )
    if not np.issubdtype(f.dtype, np.integer):
        raise MetricsInputError(f"faces must hold integer vertex indices, got dtype {f.dtype}")
    if len(f) == 0:
        raise MetricsInputError("the mesh has no faces")
    if f.min() < 0 or f.max() >= len(v):
        bad = np.flatnonzero(np.any((f < 0) | (f >= len(v)), axis=1))
        raise MetricsInputError(
            f"{len(bad)} faces index vertices outside 0..{len(v) - 1} (first: face {bad[0]} = "
            f"{f[bad[0]].tolist()}); faces index vertices from 0"
        )
    if not np.all(np.isfinite(v)):
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        raise MetricsInputError(
            f"{len(bad)} {what} have NaN or infinite coordinates (first: {bad[0]})"
        )
    if len(v) >= 2**31:
        raise MetricsInputError("meshes of 2^31 or more vertices are not supported")
    return (
        np.ascontiguousarray(v, dtype=np.float64),
        np.ascontiguousarray(f, dtype=np.int32),
    )


def _same_topology(vertices: np.ndarray, template_vertices: Any) -> np.ndarray:
    t = _numpy(template_vertices)
    if t.shape != vertices.shape:
        raise MetricsInputError(
            f"template vertices have shape {t.shape} but the mesh has {vertices.shape}: "
            "comparing with a template needs the same vertices and faces (same topology)"
        )
    if not np.all(np.isfinite(t)):
        raise MetricsInputError("template vertices have NaN or infinite coordinates")
    return np.ascontiguousarray(t, dtype=np.float64)


def _warp_mesh(vertices: np.ndarray, faces: np.ndarray, device):
    import warp as wp

    from hew.device import resolve_device

    dev = resolve_device(device)
    points = wp.array(vertices, dtype=wp.vec3d, device=dev)
    tris = wp.array(faces, dtype=wp.vec3i, device=dev)
    return wp, dev, points, tris


# --------------------------------------------------------------------------------------------
# Self-intersection


@dataclass(frozen=True)
class SelfIntersections:
    """Faces of ``F`` that intersect another face other than where they are joined."""

    face_mask: np.ndarray  # [F] bool: face in at least one intersecting pair
    num_pairs: int  # intersecting face pairs (libigl's IF rows)
    num_degenerate: int  # collinear faces, left out of every pair (still counted in F)

    @property
    def ratio(self) -> float:
        return float(self.face_mask.mean())


def self_intersections(vertices: Any, faces: Any, device=None) -> SelfIntersections:
    """Find the faces [F,3] of ``vertices [V,3]`` that take part in a self-intersection.

    Pairs of faces joined at an edge or a corner only count where they meet elsewhere (see
    ``kernels.quality``); the result equals libigl's
    ``igl.copyleft.cgal.remesh_self_intersections(V, F, detect_only=True)``: faces =
    ``unique(IF)``, pairs = ``len(IF)``. Candidate pairs come from a Warp BVH over face boxes.
    """
    from kernels import quality

    v, f = _mesh_arrays(vertices, faces)
    wp, dev, points, tris = _warp_mesh(v, f, device)
    nf = len(f)
    used = v[np.unique(f)]
    # float32 boxes must contain the float64 triangles: grow them by well over float32 rounding.
    pad = float(np.abs(used).max()) * 1e-6 + 1e-30
    lowers = wp.empty(nf, dtype=wp.vec3, device=dev)
    uppers = wp.empty(nf, dtype=wp.vec3, device=dev)
    degenerate = wp.zeros(nf, dtype=wp.int32, device=dev)
    face_hit = wp.zeros(nf, dtype=wp.int32, device=dev)
    pair_count = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(
        quality.face_bounds, nf, inputs=[points, tris, pad], outputs=[lowers, uppers], device=dev
    )
    wp.launch(
        quality.degenerate_face_mask, nf, inputs=[points, tris], outputs=[degenerate], device=dev
    )
    bvh = wp.Bvh(lowers, uppers)
    wp.launch(
        quality.mark_self_intersections,
        nf,
        inputs=[bvh.id, points, tris, lowers, uppers, degenerate],
        outputs=[face_hit, pair_count],
        device=dev,
    )
    return SelfIntersections(
        face_mask=face_hit.numpy().astype(bool),
        num_pairs=int(pair_count.numpy()[0]),
        num_degenerate=int(degenerate.numpy().sum()),
    )


def self_intersecting_faces(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """[F] bool: face in at least one intersecting pair (see ``self_intersections``)."""
    return self_intersections(vertices, faces, device).face_mask


def self_intersection_ratio(vertices: Any, faces: Any, device=None) -> float:
    """Faces in any intersecting pair over all faces (the paper's self-intersection ratio; 0 for
    an embedded surface). Equals ``len(unique(IF)) / len(F)`` with libigl's ``IF``."""
    return self_intersections(vertices, faces, device).ratio


# --------------------------------------------------------------------------------------------
# Per-face quality against a template


def _quality_arrays(v: np.ndarray, f: np.ndarray, device) -> tuple[np.ndarray, np.ndarray]:
    from kernels import quality

    wp, dev, points, tris = _warp_mesh(v, f, device)
    area = wp.empty(len(f), dtype=wp.float64, device=dev)
    aspect = wp.empty(len(f), dtype=wp.float64, device=dev)
    wp.launch(
        quality.triangle_quality, len(f), inputs=[points, tris], outputs=[area, aspect], device=dev
    )
    return area.numpy(), aspect.numpy()


def face_areas(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """Per-face area [F] of the triangles ``faces [F,3]`` on ``vertices [V,3]``."""
    v, f = _mesh_arrays(vertices, faces)
    return _quality_arrays(v, f, device)[0]


def aspect_ratios(vertices: Any, faces: Any, device=None) -> np.ndarray:
    """Per-face aspect ratio [F] = circumradius / (2 inradius): 1 for an equilateral triangle,
    larger for worse shapes, +inf for zero area."""
    v, f = _mesh_arrays(vertices, faces)
    return _quality_arrays(v, f, device)[1]


def normal_cosines(vertices: Any, faces: Any, template_vertices: Any, device=None) -> np.ndarray:
    """Per-face cosine [F] between the normals of each face on ``vertices`` and on
    ``template_vertices`` (same faces); 0 where either face has zero area."""
    from kernels import quality

    v, f = _mesh_arrays(vertices, faces)
    t = _same_topology(v, template_vertices)
    wp, dev, points, tris = _warp_mesh(v, f, device)
    reference = wp.array(t, dtype=wp.vec3d, device=dev)
    cosine = wp.empty(len(f), dtype=wp.float64, device=dev)
    wp.launch(
        quality.normal_agreement,
        len(f),
        inputs=[points, reference, tris],
        outputs=[cosine],
        device=dev,
    )
    return cosine.numpy()


def flipped_faces(vertices: Any, faces: Any, template_vertices: Any, device=None) -> np.ndarray:
    """[F] bool: faces whose normal points against their template normal (cosine < 0)."""
    return normal_cosines(vertices, faces, template_vertices, device) < 0.0


def _summary(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    finite = x[np.isfinite(x)]
    if len(finite) == 0:
        return {k: math.inf for k in ("min", "p05", "median", "mean", "p95", "max")}
    return {
        "min": float(finite.min()),
        "p05": float(np.percentile(finite, 5)),
        "median": float(np.median(finite)),
        "mean": float(finite.mean()),
        "p95": float(np.percentile(finite, 95)),
        "max": float(x.max()),  # +inf when a face has zero area
    }


def triangle_quality(
    vertices: Any, faces: Any, template_vertices: Any | None = None, device=None
) -> dict[str, Any]:
    """Triangle quality statistics of the mesh ``vertices [V,3]``, ``faces [F,3]``.

    Returns a dict (the keys are part of ``hew eval --json``, see ``hew.cli``):

    - ``aspect_ratio``: min/p05/median/mean/p95/max of per-face R / (2 r) (finite values;
      ``max`` is inf when a face has zero area);
    - ``degenerate_faces``: faces of zero area;
    - with a template: ``template_aspect_ratio`` (same statistics on the template),
      ``area_ratio`` (statistics of area / template area, faces of zero template area left
      out), ``flipped_faces`` and ``flipped_ratio`` (normal against the template's).
    """
    v, f = _mesh_arrays(vertices, faces)
    area, aspect = _quality_arrays(v, f, device)
    out: dict[str, Any] = {
        "aspect_ratio": _summary(aspect),
        "degenerate_faces": int(np.count_nonzero(area == 0.0)),
    }
    if template_vertices is not None:
        t = _same_topology(v, template_vertices)
        t_area, t_aspect = _quality_arrays(t, f, device)
        out["template_aspect_ratio"] = _summary(t_aspect)
        ok = t_area > 0.0
        out["area_ratio"] = _summary(area[ok] / t_area[ok])
        flipped = flipped_faces(v, f, t, device)
        out["flipped_faces"] = int(flipped.sum())
        out["flipped_ratio"] = float(flipped.mean())
    return out


# --------------------------------------------------------------------------------------------
# Landmarks


def _landmark_arrays(
    faces: np.ndarray, landmark_faces: Any, barycentrics: Any
) -> tuple[np.ndarray, np.ndarray]:
    lf = _numpy(landmark_faces)
    bc = _numpy(barycentrics)
    if lf.ndim != 1 or not np.issubdtype(lf.dtype, np.integer):
        raise MetricsInputError(
            f"landmark faces must be an integer [L] array, got {lf.shape} {lf.dtype}"
        )
    if bc.shape != (len(lf), 3):
        raise MetricsInputError(
            f"landmark barycentrics must be [L,3] = [{len(lf)},3], got {bc.shape}"
        )
    if len(lf) and (lf.min() < 0 or lf.max() >= len(faces)):
        raise MetricsInputError(f"landmark face ids must lie in 0..{len(faces) - 1}")
    bc = bc.astype(np.float64)
    if not np.all(np.isfinite(bc)) or np.any(np.abs(bc.sum(1) - 1.0) > 1e-4):
        raise MetricsInputError("landmark barycentrics must be finite and sum to 1 per landmark")
    return lf.astype(np.int64), bc


def landmark_positions(
    vertices: Any, faces: Any, landmark_faces: Any, barycentrics: Any
) -> np.ndarray:
    """Surface points [L,3] = sum_i barycentrics[l,i] * vertices[faces[landmark_faces[l], i]]."""
    v, f = _mesh_arrays(vertices, faces)
    lf, bc = _landmark_arrays(f, landmark_faces, barycentrics)
    return np.einsum("li,lij->lj", bc, v[f[lf]])


def landmark_drift(
    vertices: Any,
    faces: Any,
    template_vertices: Any,
    landmark_faces: Any,
    barycentrics: Any,
) -> dict[str, Any]:
    """How far landmarks fixed on the surface (face id [L] + barycentrics [L,3]) moved from the
    template to the mesh (same topology).

    Returns ``per_landmark`` [L] distances and their ``mean``, ``rms``, ``max``, plus the same
    three divided by the template's bounding-box diagonal (``*_relative``), in mesh units.
    """
    v, f = _mesh_arrays(vertices, faces)
    t = _same_topology(v, template_vertices)
    p = landmark_positions(v, f, landmark_faces, barycentrics)
    q = landmark_positions(t, f, landmark_faces, barycentrics)
    d = np.linalg.norm(p - q, axis=1)
    if len(d) == 0:
        raise MetricsInputError("no landmarks given")
    diag = float(np.linalg.norm(t.max(0) - t.min(0)))
    mean, rms, mx = float(d.mean()), float(np.sqrt((d * d).mean())), float(d.max())
    return {
        "per_landmark": d,
        "mean": mean,
        "rms": rms,
        "max": mx,
        "mean_relative": mean / diag,
        "rms_relative": rms / diag,
        "max_relative": mx / diag,
    }


# --------------------------------------------------------------------------------------------
# CLIP score


class ClipScorer:
    """A CLIP model and its processor, loaded once, scoring images against text.

    ``score(images [B,H,W,3] in [0,1], prompt)`` gives, per image, 100 * max(cos(image
    embedding, text embedding), 0) (the CLIPScore of Hessel et al. 2021, as torchmetrics
    defines it).
    """

    def __init__(self, model, processor, device: str = "cpu"):
        self.model = model.eval().to(device)
        self.processor = processor
        self.device = device

    def _embedding(self, out) -> Any:
        # transformers 5 returns a model output from get_*_features, transformers 4 a tensor.
        return out if hasattr(out, "norm") else out.pooler_output

    def score(self, images, prompt: str):
        import torch

        if not isinstance(images, torch.Tensor):
            images = torch.as_tensor(np.asarray(images))
        if images.ndim != 4 or images.shape[-1] != 3:
            raise MetricsInputError(f"images must be [B,H,W,3], got shape {tuple(images.shape)}")
        if not torch.is_floating_point(images):
            raise MetricsInputError(f"images must be float in [0,1], got dtype {images.dtype}")
        if images.numel() and (images.min() < 0 or images.max() > 1):
            raise MetricsInputError("images must lie in [0,1] (got values outside)")
        if not isinstance(prompt, str) or not prompt.strip():
            raise MetricsInputError("the prompt must be a non-empty string")
        pixels = images.detach().float().cpu().permute(0, 3, 1, 2)  # [B,3,H,W]
        # The processor resizes, crops and normalises; the images are already in [0,1].
        image_inputs = self.processor(images=list(pixels), return_tensors="pt", do_rescale=False)
        text_inputs = self.processor(
            text=[prompt], return_tensors="pt", padding=True, truncation=True
        )
        with torch.no_grad():
            img = self._embedding(
                self.model.get_image_features(
                    pixel_values=image_inputs["pixel_values"].to(self.device)
                )
            )
            txt = self._embedding(
                self.model.get_text_features(
                    **{k: t.to(self.device) for k, t in text_inputs.items() if k != "pixel_values"}
                )
            )
        img = img / img.norm(dim=-1, keepdim=True)
        txt = txt / txt.norm(dim=-1, keepdim=True)
        return (100.0 * (img @ txt.T).squeeze(-1)).clamp(min=0.0).cpu()


def _no_hub_kernels(*args, **kwargs) -> bool:
    return False


def import_transformers():
    """Import and return ``transformers``, keeping it from mistaking hew's ``kernels`` package
    for Hugging Face's ``kernels`` (a dependency of transformers 5): both are imported as
    ``kernels``, and transformers' hub-kernel integration imports names from ours and fails.
    hew never uses hub kernels, so transformers is told they are not installed."""
    import importlib
    import sys

    loaded = sys.modules.get("kernels")
    if loaded is None:
        loaded = importlib.import_module("kernels")
    if not hasattr(loaded, "get_kernel"):  # ours, not Hugging Face's
        try:
            import_utils = importlib.import_module("transformers.utils.import_utils")
        except ImportError as exc:
            raise ClipWeightsUnavailable(
                "the CLIP score needs the transformers package: pip install transformers"
            ) from exc
        import_utils.is_kernels_available = _no_hub_kernels
        importlib.import_module("transformers.utils").is_kernels_available = _no_hub_kernels
    return importlib.import_module("transformers")


def load_clip(model: str, device: str | None = None, local_files_only: bool = True) -> ClipScorer:
    """Load a CLIPModel and CLIPProcessor from a local directory or a Hugging Face hub id.

    By default only files already on this machine are used (a directory written with
    ``save_pretrained``, or the hub cache); raises ClipWeightsUnavailable saying how to get
    them otherwise.
    """
    import os

    transformers = import_transformers()
    CLIPModel, CLIPProcessor = transformers.CLIPModel, transformers.CLIPProcessor

    if device is None:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    model = os.path.expanduser(str(model))
    # A hub id is "name" or "owner/name"; anything else that names no directory is a path.
    looks_like_path = (
        os.path.isabs(model) or model.startswith(".") or model.count("/") > 1 or "\\" in model
    )
    if looks_like_path and not os.path.isdir(model):
        raise ClipWeightsUnavailable(f"CLIP model directory {model!r} does not exist")
    try:
        # use_kernels=False: no hub kernels (transformers 5 would otherwise try to fetch them).
        clip = CLIPModel.from_pretrained(
            model, local_files_only=local_files_only, use_kernels=False
        )
        processor = CLIPProcessor.from_pretrained(model, local_files_only=local_files_only)
    except (OSError, ValueError) as exc:
        raise ClipWeightsUnavailable(
            f"CLIP weights {model!r} are not available on this machine ({type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else 'not found'}). Pass a local directory "
            "holding a CLIPModel and its processor (model.save_pretrained(DIR) and "
            "processor.save_pretrained(DIR)), or download the hub id once, e.g. "
            f"`hf download {model}`, into the Hugging Face cache"
        ) from exc
    return ClipScorer(clip, processor, device)


def clip_score(images, prompt: str, model: str | ClipScorer, device: str | None = None) -> float:
    """Mean CLIP score of ``images [B,H,W,3]`` (float in [0,1]) against ``prompt``:
    mean over images of 100 * max(cos(image, text), 0).

    ``model`` is a local directory, a hub id already in the local cache, or a ClipScorer from
    ``load_clip`` (to load once and score many image sets).
    """
    scorer = model if isinstance(model, ClipScorer) else load_clip(model, device)
    return float(scorer.score(images, prompt).mean())


def clip_views(
    vertices: Any,
    faces: Any,
    *,
    views: int = 20,
    resolution: int = 512,
    uv: Any | None = None,
    uv_faces: Any | None = None,
    texture: Any | None = None,
    elevation: float = 10.0,
    fov: float = 40.0,
    albedo: float = 0.8,
    device: str | None = None,
) -> dict[str, Any]:
    """Render the views the CLIP score is measured on (the paper's protocol: 20 views, geometry
    with a uniform albedo and appearance with the texture).

    Cameras orbit the mesh's bounding-box centre (+y up, azimuth 0 looking at +z, as
    ``hew.cameras``) at ``views`` evenly spaced azimuths and ``elevation`` degrees, framing the
    bounding sphere in a ``fov``-degree view; a light at each camera, white background.
    ``vertices [V,3]``, ``faces [F,3]``; ``uv [U,2]`` in the OBJ convention (v = 0 at the
    bottom of the image) with per-corner ``uv_faces [F,3]``; ``texture [Ht,Wt,3]`` uint8 or
    float in [0,1].

    Returns ``{"geometry": [views,H,W,3]}`` plus ``"appearance"`` when a texture and UVs are
    given: float32 torch tensors in [0,1].
    """
    import torch

    from hew import cameras as cam
    from hew import render

    v, f = _mesh_arrays(vertices, faces)
    if views < 1 or resolution < 8:
        raise MetricsInputError(f"need views >= 1 and resolution >= 8, got {views}, {resolution}")
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    used = v[np.unique(f)]
    lo, hi = used.min(0), used.max(0)
    center = (lo + hi) / 2
    bound = float(np.linalg.norm(used - center, axis=1).max())
    if not bound > 0:
        raise MetricsInputError("the mesh has no extent (all vertices coincide)")
    radius = bound / math.sin(math.radians(fov) / 2) * 1.05
    cameras = cam.orbit_cameras(
        azimuth=np.arange(views) * (360.0 / views),
        elevation=float(elevation),
        radius=radius,
        fov_y=fov,
        target=center.astype(np.float32),
        near=max(radius - 1.5 * bound, radius * 1e-3),
        far=radius + 1.5 * bound,
        device=device,
    )
    verts = torch.as_tensor(v, dtype=torch.float32, device=device)
    tri = torch.as_tensor(f, dtype=torch.int32, device=device)
    light = cameras.eye - verts.new_tensor(center)
    light = light / light.norm(dim=-1, keepdim=True)
    common = dict(light_dir=light, background=1.0, validate=False)
    out = {
        "geometry": render.shade(
            verts, tri, cameras, resolution, mode="lambertian", albedo=albedo, **common
        )["image"].clamp(0.0, 1.0)
    }
    if texture is not None and uv is not None:
        uv_np = _numpy(uv).astype(np.float64)
        uv_f = f if uv_faces is None else _numpy(uv_faces)
        if uv_np.ndim != 2 or uv_np.shape[1] != 2 or _numpy(uv_f).shape != f.shape:
            raise MetricsInputError("uv must be [U,2] with uv_faces [F,3] (per-corner UVs)")
        if uv_f.min() < 0 or uv_f.max() >= len(uv_np):
            raise MetricsInputError("uv_faces index outside uv")
        tex = _numpy(texture)
        if tex.ndim != 3 or tex.shape[2] < 3:
            raise MetricsInputError(f"texture must be [Ht,Wt,3], got {tex.shape}")
        tex = tex[..., :3].astype(np.float32) / (255.0 if tex.dtype == np.uint8 else 1.0)
        uv_img = np.stack([uv_np[:, 0], 1.0 - uv_np[:, 1]], axis=1)  # row 0 = top of the image
        out["appearance"] = render.shade(
            verts,
            tri,
            cameras,
            resolution,
            mode="textured",
            uv=torch.as_tensor(uv_img, dtype=torch.float32, device=device),
            uv_tri=torch.as_tensor(uv_f, dtype=torch.int32, device=device),
            tex=torch.as_tensor(np.ascontiguousarray(tex), device=device),
            **common,
        )["image"].clamp(0.0, 1.0)
    return out
