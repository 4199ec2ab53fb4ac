"""hew: animatable 3D head avatars by deforming a template mesh (HeadEvolver).

The public API, by stage of the pipeline (each name lives in the package shown; they are
imported on first use, so ``import hew`` stays cheap and does not import torch or Warp):

- templates: :func:`get_template`, :func:`list_templates`, :func:`register_template`,
  :class:`HeadTemplate`, :func:`transfer_blendshapes` (``hew.templates``)
- text to avatar: ``hew.generate.generate`` (the package ``hew.generate`` takes the name, so the
  function is not repeated here), :func:`edit`, :func:`retexture`, :func:`load_avatar`,
  :class:`GenerateConfig`, :class:`AvatarPipeline`
- fitting: :func:`fit_mesh`, :func:`fit_images`, :func:`load_image_target`,
  :class:`FitConfig`, :class:`FitResult` (``hew.fit``)
- evaluation: :func:`evaluate_mesh`, :func:`format_eval_table` (``hew.evaluate``)
- geometry: :class:`DeformModel`, :class:`DeformState`, :func:`deform`, :func:`jacobians`,
  :func:`make_solver` (``hew.geometry``), :class:`GeometryIteration` (``hew.iteration``)
- rendering: :func:`rasterize`, :func:`interpolate`, :func:`texture`, :func:`antialias`,
  :func:`shade`, :class:`Renderer`, :class:`TorchRenderer`, :class:`Cameras`,
  :func:`look_at`, :func:`perspective`, :func:`orbit_cameras` (``hew.render``)
- meshes: :func:`validate_mesh`, :func:`read_obj`, :func:`write_obj`, :func:`write_glb`,
  :func:`read_glb_template`, :func:`export_template`, :func:`self_intersection_ratio`
  (``hew.mesh``)
- errors: :class:`HewError`, the base of every user-facing error
"""

from __future__ import annotations

import importlib

from hew.errors import HewError

__version__ = "0.1.0"

# public name -> the module that defines it (imported on first access, PEP 562)
_LAZY: dict[str, str] = {
    **dict.fromkeys(
        ["get_template", "list_templates", "register_template", "HeadTemplate",
         "transfer_blendshapes"], "hew.templates"),
    **dict.fromkeys(["edit", "retexture", "load_avatar"], "hew.generate.api"),
    "GenerateConfig": "hew.generate.config",
    "AvatarPipeline": "hew.generate.loop",
    **dict.fromkeys(["fit_mesh", "FitConfig", "FitResult"], "hew.fit.loop"),
    **dict.fromkeys(["fit_images", "load_image_target"], "hew.fit.images"),
    **dict.fromkeys(["evaluate_mesh", "format_eval_table"], "hew.evaluate.report"),
    "DeformModel": "hew.geometry.model",
    **dict.fromkeys(["DeformState", "deform", "jacobians"], "hew.geometry.deform"),
    "make_solver": "hew.geometry.solvers",
    "GeometryIteration": "hew.iteration",
    **dict.fromkeys(["rasterize", "interpolate", "texture", "antialias"], "hew.render.ops"),
    "shade": "hew.render.shading",
    **dict.fromkeys(["Renderer", "TorchRenderer"], "hew.render.renderer"),
    **dict.fromkeys(["Cameras", "look_at", "perspective", "orbit_cameras"], "hew.render.cameras"),
    "validate_mesh": "hew.mesh.validate",
    **dict.fromkeys(
        ["read_obj", "write_obj", "write_glb", "read_glb_template", "export_template"],
        "hew.mesh.io"),
    "self_intersection_ratio": "hew.mesh.quality",
}

__all__ = ["HewError", "__version__", *sorted(_LAZY)]


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'hew' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
