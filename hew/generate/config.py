"""Text-to-avatar configuration: :class:`GenerateConfig`, its presets, its errors, and the
fields a resumed or edited run may change.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hew.components import (
    FLAT_KEYS,
    DeformationConfig,
    GenerateCameraConfig,
    RegularizerConfig,
)
from hew.errors import HewError
from hew.guidance.sds import SDSConfig
from hew.guidance.weights import GuidanceModels
from hew.run import outputs
from hew.run.settings import (
    build_settings,
    check_on_init,
    check_settings,
    merge_settings,
    nest_keys,
    setting,
    settings_dict,
)

__all__ = [
    "GenerateError",
    "NonFiniteLossError",
    "GenerateConfig",
    "PRESETS",
]

CHECKPOINT_FORMAT = "hew.generate/1"
STATE_FILE = "avatar_state.pt"
TEMPLATE_FILE = "template.npz"
CHECKPOINT_DIR = outputs.CHECKPOINT_DIR
DEFAULT_TEXTURE_SIZE = 1024  # a new avatar's albedo map; edit and texture keep the source's
NUM_CONDITION_LANDMARKS = 478  # MediaPipe's refined face mesh: the pupils are 468 and 473


class GenerateError(HewError, ValueError):
    """A generation setting or input that cannot be used (the message says which and why)."""


class NonFiniteLossError(HewError, RuntimeError):
    """The loss or a gradient became NaN/Inf; the last good state was saved."""


# --------------------------------------------------------------------------------------------
# Configuration


def _generate_deformation() -> DeformationConfig:
    return DeformationConfig(mode="jw", lr_j=0.01, lr_w=0.015, lr_centroid=0.0,
                             lr_offsets=0.0005, symmetrize=True)  # the paper's


def _generate_cameras() -> GenerateCameraConfig:
    return GenerateCameraConfig(azimuth_range=(-180.0, 180.0), elevation_range=(-10.0, 35.0),
                                fov_range=(30.0, 45.0), distance_range=(1.0, 1.2),
                                target_jitter=0.02)


def _generate_regularizers() -> RegularizerConfig:
    return RegularizerConfig(landmark=200.0, contour=250.0, contour_refresh=300)  # λ2, λ3


def _presets():
    return PRESETS


@dataclass
class GenerateConfig:
    """Every setting of a generate / edit / texture run (``config.yaml`` holds one).

    What and where: ``prompt``, ``negative_prompt``, ``template`` (name or file), ``stage``
    ("generate", "edit", "texture"; set by the command), ``parts`` (edit: the faces whose H is
    optimised; texture: the region of the albedo map that may change; None: all).

    Schedule: ``steps`` iterations; geometry steps while ``step < geometry_until * steps``,
    texture steps from ``texture_from * steps``; where both hold the steps alternate (even
    geometry, odd texture). The paper's 20,000 iterations are the default; ``preset="quick"``
    gives a shorter run (``PRESETS``).

    Components (``hew.components``): ``deformation`` (mode "jw", "s", "j" or "displacement";
    Adam learning rates lr_j 0.01, lr_w 0.015, lr_centroid 0 (keeps the head in place),
    lr_offsets; symmetrize, on), ``cameras`` (azimuth_range, elevation_range, fov_range,
    distance_range, target_jitter), ``regularizers`` (landmark λ2 = 200, contour λ3 = 250 with
    its reference refreshed every contour_refresh = 300 steps), ``sds_config``
    (``hew.guidance.SDSConfig``: guidance_scale, ...; its seed is the run's ``seed``) and
    ``models`` (``hew.guidance.GuidanceModels``: base, vae, controlnet, ...). ``sds``: the SDS
    loss weight λ1 = 1.

    Renders: ``resolution`` (512; the paper used 1024), ``views_per_step``, ``normal_probability``
    (geometry steps: normal render, else uniform-albedo shading with ``albedo``), ``ambient``
    and ``texture_ambient`` (Lambertian ambient term of geometry and texture steps),
    ``background``, ``light_angle`` (degrees from the camera direction).

    Texture: ``texture_size`` (None: 1024 for a new avatar, the source avatar's albedo size for
    edit and texture), ``lr_texture`` (Adam on the logits), ``texture_init`` ("gray", or
    "template" for the template's own albedo).

    Running: ``preview_every``, ``preview_resolution``, ``checkpoint_every``,
    ``keep_checkpoints``, ``turntable`` (+ ``turntable_frames``, ``turntable_resolution``),
    ``seed``, ``device``, ``profile`` (synchronise the GPU around each phase so that the
    guidance / engine split in metrics.json is exact; slower).

    ``from_dict`` / ``from_yaml`` / ``with_overrides`` read the nested form
    (``deformation: {lr_j: 0.02}``), dotted keys (``deformation.lr_j``) and the flat names of
    earlier configs (``lr_j``, ``hew.components.FLAT_KEYS``); ``to_dict`` writes the nested form.
    """

    prompt: str = ""
    negative_prompt: str | None = None
    template: str = "makehuman"
    stage: str = setting("generate", choices=("generate", "edit", "texture"))
    parts: list[str] | None = None
    preset: str = setting("paper", choices=_presets)
    steps: int = setting(20000, check=("positive",))
    geometry_until: float = setting(1.0, check=("unit_interval",))
    texture_from: float = setting(0.5, check=("unit_interval",))
    deformation: DeformationConfig = field(default_factory=_generate_deformation)
    sds: float = setting(1.0, check=("nonnegative",))
    regularizers: RegularizerConfig = field(default_factory=_generate_regularizers)
    resolution: int = setting(512, check=("positive",))
    views_per_step: int = setting(1, check=("positive",))
    normal_probability: float = setting(0.5, check=("unit_interval",))
    albedo: float = setting(0.8, check=("unit_interval",))
    ambient: float = setting(0.3, check=("unit_interval",))
    texture_ambient: float = setting(0.5, check=("unit_interval",))
    background: float = setting(1.0, check=("unit_interval",))
    cameras: GenerateCameraConfig = field(default_factory=_generate_cameras)
    light_angle: float = setting(45.0, check=("nonnegative",))
    texture_size: int | None = setting(None, check=("positive",))  # None: resolved later
    lr_texture: float = setting(0.01, check=("nonnegative",))
    texture_init: str = setting("gray", choices=("gray", "template"))
    sds_config: SDSConfig = field(default_factory=SDSConfig)
    models: GuidanceModels = field(default_factory=GuidanceModels)
    preview_every: int = setting(500, check=("positive",))
    preview_resolution: int = setting(256, check=("positive",))
    checkpoint_every: int = setting(1000, check=("positive",))
    keep_checkpoints: int = setting(2, check=("positive",))
    turntable: bool = True
    turntable_frames: int = setting(36, check=("positive",))
    turntable_resolution: int = setting(256, check=("positive",))
    seed: int = 0
    device: str | None = None
    profile: bool = False

    def __post_init__(self):
        check_on_init(self, GenerateError)

    def validate(self) -> None:
        """Convert every field (the components' too) to its declared type (values from YAML
        or ``--set`` may be strings: ``1e-3``) and check it, then raise GenerateError naming
        the first bad setting."""
        check_settings(self, GenerateError)

    def check_rules(self) -> None:
        """The rules between fields (``check_settings`` runs it after each field's own
        checks)."""
        if self.sds_config.seed != self.seed:
            # one seed: the run's seeds its guidance too (a new instance: a component may be
            # shared with the config this one was replaced from)
            self.sds_config = dataclasses.replace(self.sds_config, seed=self.seed)
        geo, tex = self.geometry_until > 0, self.texture_from < 1
        if not geo and not tex:
            raise GenerateError("geometry_until = 0 and texture_from = 1: nothing to optimise")
        if geo and tex and self.geometry_until < self.texture_from:
            raise GenerateError(
                f"the steps between geometry_until ({self.geometry_until}) and texture_from "
                f"({self.texture_from}) would optimise nothing: let the stages meet or overlap")
        if self.parts is not None and not self.parts:
            raise GenerateError("parts is empty: name at least one part, or leave it unset")

    # ---- (de)serialisation and overrides

    def to_dict(self) -> dict:
        """The settings as plain nested data (config.yaml, checkpoints). The guidance's seed
        is the run's ``seed`` and written only there."""
        data = settings_dict(self)
        data["sds_config"].pop("seed")
        return data

    to_json = to_dict

    @classmethod
    def from_dict(cls, data: dict, where: str = "") -> GenerateConfig:
        """A GenerateConfig from a mapping: nested, dotted or the flat names of earlier
        configs; a key that names no setting is refused with the list of valid keys
        (``where``, e.g. the file, leads the message)."""
        return build_settings(cls, cls.nested(data, where), GenerateError)

    @classmethod
    def nested(cls, data: dict, where: str = "") -> dict:
        """``data`` (nested, dotted or flat keys) in the nested form, unknown keys refused;
        an ``sds_config.seed`` too, unless ``seed`` is given the same (the run's seed seeds
        its guidance)."""
        out = nest_keys(cls, data, GenerateError, FLAT_KEYS, where)
        sds = out.get("sds_config")
        if isinstance(sds, dict) and "seed" in sds:
            seed = sds.pop("seed")
            if seed != out.get("seed", seed) or "seed" not in out:
                raise GenerateError(f"{where + ': ' if where else ''}sds_config.seed is "
                                    f"{seed!r}: the run's seed seeds its guidance too; set "
                                    "seed instead")
        return out

    @classmethod
    def from_preset(cls, preset: str = "paper", **overrides) -> GenerateConfig:
        """Defaults of ``preset`` (``PRESETS``), then ``overrides`` (fields; components as
        mappings of their settings, e.g. ``deformation={"lr_j": 0.02}``)."""
        if preset not in PRESETS:
            raise GenerateError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        return cls.from_dict(merge_settings(cls.nested({**PRESETS[preset], "preset": preset}),
                                            cls.nested(overrides)))

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> GenerateConfig:
        """A config file (a mapping of the settings; its ``preset`` supplies the defaults of
        the settings it does not set), then ``overrides``."""
        merged = merge_settings(cls.read_yaml(path), cls.nested(overrides))
        try:
            return cls.from_preset(merged.pop("preset", "paper"), **merged)
        except GenerateError as exc:
            raise GenerateError(f"{Path(path).name}: {exc}") from None

    @classmethod
    def read_yaml(cls, path: str | Path) -> dict:
        """The settings a config file sets, in the nested form (flat names of earlier
        configs and dotted keys read too); a key that names no setting is refused."""
        import yaml

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no config file at {path}")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise GenerateError(f"{path}: a config file must hold a mapping of settings")
        return cls.nested(data, where=str(path))

    def with_overrides(self, assignments: list[str]) -> GenerateConfig:
        """A copy with ``KEY=VALUE`` assignments applied (values parsed as YAML; dotted keys
        reach into the components, e.g. ``deformation.lr_j=0.02``,
        ``sds_config.guidance_scale=50``; the flat names of earlier configs, ``lr_j=0.02``,
        too)."""
        import yaml

        changes = {}
        for item in assignments:
            if "=" not in item:
                raise GenerateError(f"override {item!r} must look like KEY=VALUE")
            key, text = item.split("=", 1)
            changes[key.strip()] = yaml.safe_load(text) if text.strip() else None
        return GenerateConfig.from_dict(merge_settings(self.to_dict(), self.nested(changes)))


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": {"steps": 3000, "preview_every": 250, "checkpoint_every": 500,
              "regularizers.contour_refresh": 300},
    "edit": {"steps": 4000, "stage": "edit", "geometry_until": 1.0, "texture_from": 1.0,
             "preview_every": 500, "checkpoint_every": 1000},
    "texture": {"steps": 4000, "stage": "texture", "geometry_until": 0.0, "texture_from": 0.0,
                "preview_every": 500, "checkpoint_every": 1000},
}
"""Named defaults: "paper" (20,000 iterations, 512 px), "quick" (3,000 iterations), "edit"
(geometry only, on the chosen parts) and "texture" (texture only)."""


RESUMABLE_FIELDS = frozenset({
    "steps", "deformation.lr_j", "deformation.lr_w", "deformation.lr_centroid",
    "deformation.lr_offsets", "lr_texture", "sds", "regularizers.landmark",
    "regularizers.contour", "preview_every", "preview_resolution", "checkpoint_every",
    "keep_checkpoints", "turntable", "turntable_frames", "turntable_resolution", "device",
    "profile",
    # the gradient clip and how the same networks run, never which networks or what they
    # compute
    *(f"sds_config.{k}" for k in ("grad_clip", "compile", "compile_vae", "channels_last",
                                  "cuda_graphs", "cudnn_benchmark", "vae_math_attention",
                                  "vae_group_norm_nhwc")),
    "models.cache_dir", "models.local_files_only"})
"""GenerateConfig settings (dotted keys) a resumed run may change: how long, how fast, how hard
each loss pulls, what it writes on the way and where it runs. The rest (prompt, template, mode,
resolution, cameras, texture size, seed, the models, ...) define the run under way."""


def saved_config(out: str | Path, **changes) -> GenerateConfig:
    """The settings the run in progress for ``out`` started with (its config.yaml, in
    ``<out>.partial`` where the run waits), then ``changes``."""
    path = outputs.partial_dir(out) / "config.yaml"
    if not path.exists():
        raise GenerateError(f"nothing to resume in {out}: no config.yaml (a run writes it "
                            "when it starts)")
    return GenerateConfig.from_yaml(path, **changes)
