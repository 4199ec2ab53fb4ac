"""``hew template`` as one function: list the built-in templates, or describe one and export
it with all its attributes. ``hew.cli`` parses the arguments and prints the lines."""

from __future__ import annotations

from pathlib import Path

__all__ = ["run_template"]


def run_template(name: str | None = None, *, list_all: bool = False,
                 out: str | Path | None = None,
                 landmark_embedding: str | Path | None = None) -> list[str]:
    """The report lines of ``hew template``: with ``list_all`` one line per built-in template;
    else ``name``'s (a built-in name or a mesh file; ``landmark_embedding`` for a FLAME file)
    counts, and with ``out`` the files :func:`hew.mesh.io.export_template` wrote."""
    from hew.templates import TemplateError, get_template, list_templates

    if list_all:
        return [f"{n:12s} {desc}" for n, desc in list_templates().items()]
    if not name:
        raise TemplateError("give a template name or path (or --list)")
    kwargs = {"landmark_embedding": landmark_embedding} if landmark_embedding else {}
    template = get_template(name, **kwargs)
    parts = ", ".join(template.part_names) or "none"
    lines = [
        f"{template.name}: {template.num_vertices} vertices, {template.num_faces} triangles, "
        f"{len(template.blendshapes)} blendshapes, "
        f"{0 if template.landmarks is None else len(template.landmarks)} landmarks, parts: {parts}"
    ]
    if out:
        from hew.mesh.io import export_template

        lines += [f"wrote {path}" for path in export_template(template, out)]
    return lines
