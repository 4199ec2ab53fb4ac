"""CLIP score of rendered views against a prompt, from local CLIP weights."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hew.errors import HewError
from hew.mesh.quality import MetricsInputError, _mesh_arrays, _numpy

__all__ = [
    "ClipWeightsUnavailable",
    "ClipScorer",
    "import_transformers",
    "load_clip",
    "clip_score",
    "clip_views",
]


class ClipWeightsUnavailable(HewError, ValueError):
    """The CLIP weights named are not on this machine (and hew does not download at run time)."""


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


def import_transformers():
    """Import and return ``transformers``, or raise ClipWeightsUnavailable saying how to get it."""
    import importlib

    try:
        return importlib.import_module("transformers")
    except ImportError as exc:
        raise ClipWeightsUnavailable(
            "the CLIP score needs the transformers package: pip install transformers"
        ) from exc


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
        from hew.device import torch_device

        device = torch_device()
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
    ``hew.render.cameras``) at ``views`` evenly spaced azimuths and ``elevation`` degrees, framing
    the bounding sphere in a ``fov``-degree view; a light at each camera, white background.
    ``vertices [V,3]``, ``faces [F,3]``; ``uv [U,2]`` in the OBJ convention (v = 0 at the
    bottom of the image) with per-corner ``uv_faces [F,3]``; ``texture [Ht,Wt,3]`` uint8 or
    float in [0,1].

    Returns ``{"geometry": [views,H,W,3]}`` plus ``"appearance"`` when a texture and UVs are
    given: float32 torch tensors in [0,1].
    """
    import torch

    from hew import render
    from hew.render import cameras as cam

    v, f = _mesh_arrays(vertices, faces)
    if views < 1 or resolution < 8:
        raise MetricsInputError(f"need views >= 1 and resolution >= 8, got {views}, {resolution}")
    if device is None:
        from hew.device import torch_device

        device = torch_device()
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
        out["appearance"] = render.shade(
            verts,
            tri,
            cameras,
            resolution,
            mode="textured",
            uv=torch.as_tensor(uv_np, dtype=torch.float32, device=device),
            uv_tri=torch.as_tensor(uv_f, dtype=torch.int32, device=device),
            tex=torch.as_tensor(np.ascontiguousarray(tex), device=device),
            **common,
        )["image"].clamp(0.0, 1.0)
    return out
