"""The text-to-avatar commands: :func:`generate`, :func:`edit`, :func:`retexture`, and
:func:`load_avatar` (a saved run back into an :class:`AvatarPipeline`).
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path
from typing import Any

from hew.generate.condition import part_faces_of
from hew.generate.config import (
    CHECKPOINT_FORMAT,
    RESUMABLE_FIELDS,
    STATE_FILE,
    TEMPLATE_FILE,
    GenerateConfig,
    GenerateError,
    saved_config,
)
from hew.generate.loop import AvatarPipeline, _with_texture_size, load_guidance
from hew.run import outputs

__all__ = [
    "load_avatar",
    "generate",
    "edit",
    "retexture",
]


# --------------------------------------------------------------------------------------------
# Commands as functions


def load_avatar(avatar_dir: str | Path) -> tuple[Any, dict, dict]:
    """An avatar written by generate / edit / texture: ``(template, start, config)`` with the
    source template (``template.npz``), the start state for ``AvatarPipeline`` ({"mode", "j",
    "w", "centroids" | "offsets", "texture"}) and the run's config as a dict, in the nested form
    (``config["deformation"]["mode"]``; an avatar saved with the flat settings of earlier
    configs reads the same)."""
    from hew.templates import HeadTemplate

    d = Path(avatar_dir)
    if not (d / STATE_FILE).exists() or not (d / TEMPLATE_FILE).exists():
        raise GenerateError(f"{d} is not an avatar written by hew generate (it needs "
                            f"{STATE_FILE} and {TEMPLATE_FILE})")
    data = outputs.load_checkpoint(d / STATE_FILE)
    if data.get("format") != CHECKPOINT_FORMAT:
        raise GenerateError(f"{d / STATE_FILE}: not a hew avatar state")
    start = {"mode": data["mode"], **data["params"], "texture": data.get("texture")}
    config = GenerateConfig.nested(data["config"], where=str(d / STATE_FILE))
    return HeadTemplate.load_npz(d / TEMPLATE_FILE), start, config


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:40] or "edit"


def generate(prompt: str, out: str | Path, config: GenerateConfig | None = None, *,
             template=None, guidance=None, resume: bool = False, force: bool = False,
             progress: bool = True, callback=None) -> dict:
    """``hew generate``: a new avatar for ``prompt`` from ``config.template`` (or
    ``template``, a HeadTemplate). The guidance loads first, so a missing model fails before
    anything is written. Returns the metrics."""
    from hew.templates import get_template

    cfg = config or GenerateConfig()
    # before any work; a run in progress (and its config.yaml) is in <out>.partial
    outputs.check_output_dir(out, force, "generate run", GenerateError, resume=resume,
                             inputs=[cfg.template])
    if resume:
        cfg = _resumed_config(out, config, **({"prompt": prompt} if prompt else {}))
    elif prompt:
        cfg = dataclasses.replace(cfg, prompt=prompt)
    if cfg.parts is not None:  # parts are checked on the template before the models load
        template = template if template is not None else get_template(cfg.template)
        part_faces_of(template, cfg.parts)
    guidance = guidance or load_guidance(cfg, progress=progress)
    template = template if template is not None else get_template(cfg.template)
    pipe = AvatarPipeline(template, guidance, cfg)
    return pipe.run(out, resume=resume, force=force, progress=progress, callback=callback)


def _resumed_config(out, config: GenerateConfig | None, **given) -> GenerateConfig:
    """The config of a resumed run: the run's own (``saved_config``) when ``config`` is None,
    else ``config``, which may differ from it only in ``RESUMABLE_FIELDS``; ``given`` (the
    command's prompt, parts) must match too. Anything else raises GenerateError naming the
    setting (its dotted key) and both values."""
    from hew.guidance.weights import ENV_BASE_MODEL, ENV_CONTROLNET, ENV_VAE, GuidanceModels

    saved = saved_config(out)
    cfg = dataclasses.replace(config or saved,
                              **{k: v for k, v in given.items() if v not in (None, "")})
    # the weights compared as they resolve (absolute paths, hub revisions; HEW_* variables
    # fill what a config leaves out, as in a run that recorded nothing)
    was_models = saved.models.resolved()
    old = _leaves(dataclasses.replace(saved, models=was_models).to_dict())
    new = _leaves(dataclasses.replace(cfg, models=cfg.models.resolved()).to_dict())
    here = GuidanceModels().resolved()
    for key, var in (("base", ENV_BASE_MODEL), ("vae", ENV_VAE), ("controlnet", ENV_CONTROLNET)):
        if var in os.environ and getattr(here, key) != getattr(was_models, key):
            was = getattr(was_models, key)
            raise GenerateError(
                f"{var} is {os.environ[var]!r} (that is {getattr(here, key)!r}), but the run in "
                f"{out} was made with {key} {was!r}: a run continues with its own weights. "
                f"Unset {var} or set it to {was!r}")
    differ = [(key, old.get(key), new.get(key)) for key in sorted(set(old) | set(new))
              if key not in RESUMABLE_FIELDS]
    if (saved.deformation.lr_centroid > 0) != (cfg.deformation.lr_centroid > 0):
        # 0 leaves the centroids out of the optimiser: its saved state would not fit
        differ.append(("deformation.lr_centroid", saved.deformation.lr_centroid,
                       cfg.deformation.lr_centroid))
    for key, was, now in differ:
        if was != now:
            raise GenerateError(
                f"--resume continues the run in {out} as it started: {key} is {was!r} there, "
                f"{now!r} here, and it cannot change in a run under way. Drop that setting, or "
                f"start a new run in another --out. A resumed run may change "
                f"{', '.join(sorted(RESUMABLE_FIELDS))}")
    return cfg


def _leaves(data: dict, prefix: str = "") -> dict:
    """A nested config dict as {dotted key: value}."""
    out = {}
    for k, v in data.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _stage_config(stage: str, out, config: GenerateConfig | None, saved: dict, prompt: str,
                  parts, resume: bool) -> GenerateConfig:
    """The config of an edit (geometry only) or texture (albedo only) run of an avatar whose
    config is ``saved`` (``load_avatar``'s): ``config`` (default: the stage's preset) with the
    stage, prompt and parts, the avatar's own template and deformation mode, and the stage's
    schedule; a resumed run's own (``_resumed_config``)."""
    if resume:
        return _resumed_config(out, config, prompt=prompt, parts=parts)
    cfg = config or GenerateConfig.from_preset(stage)
    geometry = stage == "edit"
    return dataclasses.replace(
        cfg, stage=stage, prompt=prompt, parts=parts, template=saved["template"],
        deformation=dataclasses.replace(cfg.deformation, mode=saved["deformation"]["mode"]),
        texture_from=1.0 if geometry else 0.0, geometry_until=1.0 if geometry else 0.0)


def edit(avatar_dir: str | Path, prompt: str, parts: list[str] | str, out: str | Path,
         config: GenerateConfig | None = None, *, guidance=None, resume: bool = False,
         force: bool = False, progress: bool = True, callback=None) -> dict:
    """``hew edit``: re-optimise H only on the faces of ``parts`` of an avatar, for
    ``prompt`` (geometry only; the texture is kept). Returns the metrics."""
    outputs.check_output_dir(out, force, "edit run", GenerateError, resume=resume,
                             inputs=[avatar_dir])
    template, start, saved = load_avatar(avatar_dir)
    cfg = _stage_config("edit", out, config, saved, prompt, parts, resume)
    part_faces_of(template, cfg.parts)
    guidance = guidance or load_guidance(cfg, progress=progress)
    pipe = AvatarPipeline(template, guidance, cfg, start=start)
    return pipe.run(out, resume=resume, force=force, progress=progress, callback=callback)


def retexture(avatar_dir: str | Path, prompt: str, out: str | Path,
              config: GenerateConfig | None = None, *, parts: list[str] | str | None = None,
              from_scratch: bool = False, guidance=None, resume: bool = False,
              force: bool = False, progress: bool = True, callback=None) -> dict:
    """``hew texture``: optimise only the albedo map of an avatar (geometry fixed) for
    ``prompt``, only inside ``parts`` when given. ``from_scratch`` starts from the config's
    texture init instead of the avatar's albedo. Returns the metrics."""
    outputs.check_output_dir(out, force, "texture run", GenerateError, resume=resume,
                             inputs=[avatar_dir])
    template, start, saved = load_avatar(avatar_dir)
    cfg = _stage_config("texture", out, config, saved, prompt, parts, resume)
    if from_scratch:
        cfg = _with_texture_size(cfg, start.get("texture"))  # the source's size all the same
        start = {**start, "texture": None}
    if cfg.parts is not None:
        part_faces_of(template, cfg.parts)
    guidance = guidance or load_guidance(cfg, progress=progress)
    pipe = AvatarPipeline(template, guidance, cfg, start=start)
    return pipe.run(out, resume=resume, force=force, progress=progress, callback=callback)
