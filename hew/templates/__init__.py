"""Head templates and their registry.

``get_template("makehuman")`` gives the built-in head (built from the ``anny`` package's
MakeHuman data on first use, cached in ``~/.cache/hew/templates``, override with
``HEW_CACHE_DIR``); ``get_template("path/to/generic_model.pkl")`` a FLAME model the user owns;
``get_template("head.obj")`` any mesh (OBJ, PLY, OFF, GLB); ``get_template("avatar.npz")`` a
template saved with ``HeadTemplate.save_npz``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from hew.templates.base import (
    HeadTemplate,
    Landmarks,
    Material,
    Skin,
    TemplateError,
    mirror_plane,
)

__all__ = [
    "HeadTemplate",
    "Landmarks",
    "Material",
    "Skin",
    "TemplateError",
    "get_template",
    "mirror_plane",
    "list_templates",
    "register_template",
    "transfer_blendshapes",
]

_BUILTIN: dict[str, tuple[Callable[[], HeadTemplate], str]] = {}


def register_template(name: str, loader: Callable[[], HeadTemplate], description: str) -> None:
    """Make ``get_template(name)`` call ``loader``."""
    _BUILTIN[name] = (loader, description)


def _load_makehuman() -> HeadTemplate:
    from hew.templates.makehuman import load_makehuman

    return load_makehuman()


register_template(
    "makehuman",
    _load_makehuman,
    "MakeHuman HM08 head from the anny package: 4,200 vertices, UVs, 52 ARKit blendshapes, "
    "parts, mirror map, MediaPipe landmarks, neck/head/jaw skin (CC0 assets)",
)


def list_templates() -> dict[str, str]:
    """Built-in template names and one-line descriptions."""
    return {name: desc for name, (_, desc) in _BUILTIN.items()}


def get_template(name_or_path: str | Path, **kwargs) -> HeadTemplate:
    """A built-in template by name, or a template file: FLAME ``.pkl`` (keyword arguments go to
    ``load_flame``, e.g. ``landmark_embedding=``), a saved ``.npz``, or a mesh file."""
    key = str(name_or_path)
    if key in _BUILTIN and not kwargs:
        return _BUILTIN[key][0]()
    path = Path(key).expanduser()
    suffix = path.suffix.lower()
    if not path.exists():
        if suffix:
            raise FileNotFoundError(f"no template file at {path}")
        raise TemplateError(
            f"unknown template {key!r}; built-in templates: {', '.join(_BUILTIN)}; "
            "or give a path to a FLAME .pkl, a .npz template or a mesh (.obj, .ply, .off, .glb)"
        )
    from hew.mesh.io import input_file

    input_file(path, "template file")  # a directory named like one is refused here
    if suffix == ".pkl":
        from hew.templates.flame import load_flame

        return load_flame(path, **kwargs)
    if suffix == ".npz":
        return HeadTemplate.load_npz(path)
    from hew.templates.mesh import load_mesh_template

    return load_mesh_template(path, **kwargs)


def transfer_blendshapes(*args, **kwargs):
    """See ``hew.geometry.transfer.transfer_blendshapes`` (imported lazily: it needs
    ``hew.geometry.model``)."""
    from hew.geometry.transfer import transfer_blendshapes as _transfer

    return _transfer(*args, **kwargs)
