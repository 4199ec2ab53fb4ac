"""What a run leaves behind, shared by fitting (``hew.fit``) and generation (``hew.pipeline``):
the output directory's guard against overwriting, the avatar files (OBJ / MTL / albedo PNG, GLB
with transferred morph targets, landmarks.json, parts.json), config.yaml and metrics.json,
uniformly shaded or textured preview renders, image grids, the turntable GIF, atomic
checkpoints, and the progress bar.

One mechanism for every command: a run's directory is *finished* when ``metrics.json`` exists
(written last), and :func:`check_output_dir` refuses to overwrite a finished run unless forced.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "OutputError",
    "FINISHED_MARKER",
    "check_output_dir",
    "progress_bar",
    "format_terms",
    "json_safe",
    "avatar_template",
    "framing_cameras",
    "shaded_views",
    "image_grid",
    "render_turntable",
    "write_avatar",
    "write_config",
    "write_metrics",
    "save_checkpoint",
    "load_checkpoint",
]

FINISHED_MARKER = "metrics.json"
"""The file written last: its presence marks a finished run."""


class OutputError(ValueError):
    """An output directory that cannot be written as asked (a finished run without ``force``),
    or a checkpoint that cannot be read."""


def check_output_dir(out: str | Path, force: bool, what: str = "run",
                     error: type[Exception] = OutputError) -> Path:
    """Refuse to overwrite a finished run in ``out`` (``metrics.json`` present) unless
    ``force``; raises ``error`` saying what to do. Creates nothing."""
    out = Path(out)
    if (out / FINISHED_MARKER).exists() and not force:
        raise error(f"{out} already holds a finished {what} ({FINISHED_MARKER}); pass --force to "
                    "overwrite it or choose another --out")
    return out


def progress_bar(total: int, enabled: bool, desc: str, initial: int = 0):
    """A tqdm bar counting iterations (it/s shown by tqdm), or None when disabled."""
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True)


def format_terms(terms: dict) -> str:
    """``"a=1.234 b=5.678e-05"``: loss terms for a progress bar or a message."""
    return " ".join(f"{k}={float(v):.4g}" for k, v in terms.items())


def json_safe(x):
    """``x`` with numpy scalars turned into Python numbers and non-finite floats into None (JSON
    has no NaN)."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


# --------------------------------------------------------------------------------------------
# The avatar


def avatar_template(template, vertices: np.ndarray, name: str = "avatar",
                    blendshapes: bool = True, texture: np.ndarray | None = None):
    """The deformed avatar as a HeadTemplate: new vertices, blendshapes carried over by
    deformation transfer, skin joints moved with the surface (each joint by the skin-weighted
    mean displacement of its vertices), and ``texture`` [H, W, 3] (float in [0, 1] or uint8) as
    its albedo when given."""
    v = np.asarray(vertices, np.float64)
    shapes = None
    if blendshapes and template.blendshapes:
        from hew.templates import transfer_blendshapes

        shapes = transfer_blendshapes(template, v)
    avatar = template.with_vertices(v, name=name, blendshapes=shapes)
    if template.skin is not None:
        skin = template.skin
        disp = v - template.vertices
        nj = len(skin.joint_names)
        wsum = np.zeros(nj)
        moved = np.zeros((nj, 3))
        for k in range(skin.vertex_joints.shape[1]):
            np.add.at(wsum, skin.vertex_joints[:, k], skin.vertex_weights[:, k])
            np.add.at(moved, skin.vertex_joints[:, k], skin.vertex_weights[:, k, None] * disp)
        joints = skin.joint_positions + moved / np.maximum(wsum, 1e-12)[:, None]
        avatar.skin = dataclasses.replace(skin, joint_positions=joints)
    if texture is not None:
        avatar.material = dataclasses.replace(avatar.material, texture=np.asarray(texture),
                                              base_color=(1.0, 1.0, 1.0, 1.0))
    return avatar


def write_avatar(avatar, out: str | Path) -> list[Path]:
    """Write ``avatar.obj`` / ``avatar.mtl`` (and ``albedo.png`` when the avatar has a texture
    and UVs), ``avatar.glb`` (morph targets, skin, texture), ``landmarks.json`` and
    ``parts.json`` (when the avatar has them) into ``out``. Returns the written paths."""
    from hew.io import write_glb, write_landmarks_json, write_obj, write_parts_json

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = list(write_obj(avatar, out / "avatar.obj", texture_name="albedo.png"))
    written.append(write_glb(avatar, out / "avatar.glb"))
    if avatar.landmarks is not None:
        written.append(write_landmarks_json(avatar, out / "landmarks.json"))
    if avatar.part_of_face is not None:
        written.append(write_parts_json(avatar, out / "parts.json"))
    return written


def write_config(out: str | Path, config: dict, name: str = "config.yaml") -> Path:
    """``config.yaml``: the settings of the run (plain types; tuples become lists)."""
    import yaml

    path = Path(out) / name
    path.write_text(yaml.safe_dump(json_safe(config), sort_keys=False))
    return path


def write_metrics(out: str | Path, metrics: dict) -> Path:
    """``metrics.json``, written last (atomically): it marks the run as finished."""
    path = Path(out) / FINISHED_MARKER
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(metrics), indent=2))
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------
# Renders for previews


def framing_cameras(vertices: np.ndarray, azimuths: Sequence[float], elevation: float = 10.0,
                    fov: float = 30.0, device=None):
    """Orbit cameras at ``azimuths`` (degrees) that frame the bounding sphere of ``vertices``
    [V, 3] (+y up, the face along +z)."""
    from hew.cameras import orbit_cameras

    v = np.asarray(vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    dist = 0.5 * float(np.linalg.norm(hi - lo)) / math.sin(math.radians(fov) * 0.5) * 1.05
    return orbit_cameras(np.asarray(azimuths, np.float64), elevation, dist, fov,
                         (0.5 * (lo + hi)).astype(np.float32), near=dist * 0.2, far=dist * 4,
                         device=device)


@torch.no_grad()
def shaded_views(vertices, faces, cameras, resolution: int, *, uv=None, uv_faces=None,
                 texture=None, background: float = 1.0) -> np.ndarray:
    """[B, H, W, 3] float32 renders of a mesh (``vertices`` [V, 3], or [B, V, 3]: one pose a
    camera) at ``cameras``: a uniform albedo, or ``texture`` [Ht, Wt, 3] through ``uv`` [U, 2]
    / ``uv_faces`` [F, 3] when given; lit from the camera's side and a little above."""
    from hew import render

    dev = cameras.device
    v = torch.as_tensor(np.asarray(vertices), dtype=torch.float32, device=dev)
    f = torch.as_tensor(np.asarray(faces), dtype=torch.int32, device=dev)
    light = torch.nn.functional.normalize(cameras.eye - v.mean(-2), dim=-1)  # [V,3] or [B,V,3]
    up = torch.tensor([0.0, 1.0, 0.0], device=dev)
    light = torch.nn.functional.normalize(light + 0.5 * up, dim=-1)
    kwargs: dict = {"mode": "lambertian", "albedo": 0.8}
    if texture is not None and uv is not None:
        tex = torch.as_tensor(np.asarray(texture), device=dev)
        tex = tex.float() / 255.0 if tex.dtype == torch.uint8 else tex.float()
        kwargs = {"mode": "textured", "tex": tex.contiguous(),
                  "uv": torch.as_tensor(np.asarray(uv), dtype=torch.float32, device=dev),
                  "uv_tri": torch.as_tensor(np.asarray(uv_faces), dtype=torch.int32, device=dev)}
    out = render.shade(v, f, cameras, resolution, light_dir=light, background=background,
                       **kwargs)
    return out["image"].clamp(0, 1).cpu().numpy()


def image_grid(rows: Sequence[np.ndarray]) -> np.ndarray:
    """One image [sum H, max W, 3] from rows of views, each [B, H, W, 3] (or [H, W, 3]);
    narrower rows are padded with white."""
    strips = []
    for r in rows:
        r = np.asarray(r, np.float32)
        strips.append(np.concatenate(list(r), axis=1) if r.ndim == 4 else r)
    width = max(s.shape[1] for s in strips)
    padded = [np.pad(s, ((0, 0), (0, width - s.shape[1]), (0, 0)), constant_values=1.0)
              for s in strips]
    return np.concatenate(padded, axis=0)


def render_turntable(vertices: np.ndarray, faces: np.ndarray, path: str | Path,
                     frames: int = 36, resolution: int = 256, fps: int = 12, *, uv=None,
                     uv_faces=None, texture=None, device=None) -> Path:
    """An animated GIF of the mesh turning once (uniform albedo, or ``texture`` through
    ``uv`` / ``uv_faces``; light from the camera side), written with Pillow."""
    from PIL import Image

    v = np.asarray(vertices, np.float64)
    az = np.linspace(0.0, 360.0, frames, endpoint=False)
    images = []
    for start in range(0, frames, 8):
        cams = framing_cameras(v, az[start:start + 8], device=device)
        images.append(shaded_views(v, faces, cams, resolution, uv=uv, uv_faces=uv_faces,
                                   texture=texture))
    frames_u8 = [Image.fromarray(np.round(255 * im).astype(np.uint8))
                 for im in np.concatenate(images)]
    frames_u8[0].save(path, save_all=True, append_images=frames_u8[1:],
                      duration=int(1000 / fps), loop=0)
    return Path(path)


# --------------------------------------------------------------------------------------------
# Checkpoints


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` (tensors, numbers, strings, lists, dicts) with ``torch.save``, through
    a temporary file replaced atomically: an interrupted write never leaves half a checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (tensors and plain data only:
    ``weights_only`` loading, nothing executed)."""
    path = Path(path)
    if not path.exists():
        raise OutputError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - a corrupt or foreign file: say which
        raise OutputError(f"{path} is not a readable hew checkpoint ({exc})") from exc
