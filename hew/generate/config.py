"""Text-to-avatar configuration: :class:`GenerateConfig`, its presets, its errors, and the
fields a resumed or edited run may change.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hew.errors import HewError
from hew.run import outputs
from hew.run.settings import convert_fields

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

    Deformation: ``mode`` "jw" (H = W J, the paper's), "s" (isotropic), "j" (J only) or
    "displacement" (per-vertex offsets, the baseline); Adam learning rates ``lr_j`` (0.01),
    ``lr_w`` (0.015, W or S), ``lr_centroid`` (relative to the head's bounding-box diagonal; 0
    keeps the head in place), ``lr_offsets`` (displacement, relative to the diagonal).
    Loss weights: ``sds`` (λ1 = 1), ``landmark`` (λ2 = 200), ``contour`` (λ3 = 250, its reference
    refreshed every ``contour_refresh`` = 300 steps); ``symmetrize`` projects J, W and the
    centroids onto their mirror-symmetric part every iteration.

    Renders: ``resolution`` (512; the paper used 1024), ``views_per_step``, ``normal_probability``
    (geometry steps: normal render, else uniform-albedo shading with ``albedo``), ``ambient``
    and ``texture_ambient`` (Lambertian ambient term of geometry and texture steps),
    ``background``. Cameras: ``azimuth_range``, ``elevation_range`` (degrees), ``fov_range``,
    ``distance_range`` (times the distance at which the head's bounding sphere fills the field
    of view), ``target_jitter`` (relative to the diagonal), ``light_angle`` (degrees from the
    camera direction).

    Texture: ``texture_size`` (None: 1024 for a new avatar, the source avatar's albedo size for
    edit and texture), ``lr_texture`` (Adam on the logits), ``texture_init`` ("gray", or
    "template" for the template's own albedo).

    Guidance: ``sds_config`` (``hew.guidance.SDSConfig`` fields, e.g. guidance_scale) and
    ``models`` (``hew.guidance.GuidanceModels`` fields: base, vae, controlnet, ...).

    Running: ``preview_every``, ``preview_resolution``, ``checkpoint_every``,
    ``keep_checkpoints``, ``turntable`` (+ ``turntable_frames``, ``turntable_resolution``),
    ``seed``, ``device``, ``profile`` (synchronise the GPU around each phase so that the
    guidance / engine split in metrics.json is exact; slower).
    """

    prompt: str = ""
    negative_prompt: str | None = None
    template: str = "makehuman"
    stage: str = "generate"
    parts: list[str] | None = None
    preset: str = "paper"
    steps: int = 20000
    geometry_until: float = 1.0
    texture_from: float = 0.5
    mode: str = "jw"
    lr_j: float = 0.01
    lr_w: float = 0.015
    lr_centroid: float = 0.0
    lr_offsets: float = 0.0005
    sds: float = 1.0
    landmark: float = 200.0
    contour: float = 250.0
    contour_refresh: int = 300
    symmetrize: bool = True
    resolution: int = 512
    views_per_step: int = 1
    normal_probability: float = 0.5
    albedo: float = 0.8
    ambient: float = 0.3
    texture_ambient: float = 0.5
    background: float = 1.0
    azimuth_range: tuple[float, float] = (-180.0, 180.0)
    elevation_range: tuple[float, float] = (-10.0, 35.0)
    fov_range: tuple[float, float] = (30.0, 45.0)
    distance_range: tuple[float, float] = (1.0, 1.2)
    target_jitter: float = 0.02
    light_angle: float = 45.0
    texture_size: int | None = None
    lr_texture: float = 0.01
    texture_init: str = "gray"
    sds_config: dict = field(default_factory=dict)
    models: dict = field(default_factory=dict)
    preview_every: int = 500
    preview_resolution: int = 256
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    turntable: bool = True
    turntable_frames: int = 36
    turntable_resolution: int = 256
    seed: int = 0
    device: str | None = None
    profile: bool = False

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Convert every field to its declared type (values from YAML or ``--set`` may be
        strings: ``1e-3``), then raise GenerateError naming the first bad setting."""
        from hew.geometry.deform import MODES
        from hew.guidance.sds import SDSConfig
        from hew.guidance.weights import GuidanceModels

        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        for name, value in convert_fields(GenerateConfig, values, GenerateError).items():
            setattr(self, name, value)
        # the guidance's settings are typed by their own dataclasses (and misspelt keys
        # refused here, before any model loads)
        self.sds_config = convert_fields(SDSConfig, self.sds_config, GenerateError,
                                         "sds_config.")
        self.models = convert_fields(GuidanceModels, self.models, GenerateError, "models.")

        if self.mode not in MODES:
            raise GenerateError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.stage not in ("generate", "edit", "texture"):
            raise GenerateError(f"stage must be generate, edit or texture, got {self.stage!r}")
        if self.preset not in PRESETS:
            raise GenerateError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.texture_init not in ("gray", "template"):
            raise GenerateError(f"texture_init must be 'gray' or 'template', got "
                                f"{self.texture_init!r}")
        sizes = () if self.texture_size is None else ("texture_size",)  # None: resolved later
        for name in ("steps", "views_per_step", "resolution", "contour_refresh", *sizes,
                     "preview_every", "preview_resolution", "checkpoint_every",
                     "keep_checkpoints", "turntable_frames", "turntable_resolution"):
            value = getattr(self, name)
            if value <= 0:
                raise GenerateError(f"{name} must be a positive integer, got {value!r}")
        for name in ("lr_j", "lr_w", "lr_centroid", "lr_offsets", "lr_texture", "sds",
                     "landmark", "contour", "target_jitter", "light_angle"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise GenerateError(f"{name} must be a finite number >= 0, got {value}")
        for name in ("geometry_until", "texture_from", "normal_probability", "albedo",
                     "ambient", "texture_ambient", "background"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise GenerateError(f"{name} must lie in [0, 1], got {value}")
        for name in ("azimuth_range", "elevation_range", "fov_range", "distance_range"):
            pair = getattr(self, name)
            if not all(math.isfinite(x) for x in pair) or pair[0] > pair[1]:
                raise GenerateError(f"{name} must be a (low, high) pair, got {list(pair)!r}")
        if not (0.0 < self.fov_range[0] and self.fov_range[1] < 180.0):
            raise GenerateError(f"fov_range must lie in (0, 180), got {self.fov_range}")
        if self.distance_range[0] <= 0:
            raise GenerateError(f"distance_range must be positive, got {self.distance_range}")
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
        return {k: (list(v) if isinstance(v, tuple) else copy.deepcopy(v))
                for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> GenerateConfig:
        return cls(**convert_fields(cls, data, GenerateError))

    @classmethod
    def from_preset(cls, preset: str = "paper", **overrides) -> GenerateConfig:
        """Defaults of ``preset`` (``PRESETS``), then ``overrides``."""
        if preset not in PRESETS:
            raise GenerateError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
        return cls.from_dict({**PRESETS[preset], "preset": preset, **overrides})

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides) -> GenerateConfig:
        """A config file (a mapping of the fields; its ``preset`` supplies the defaults of the
        fields it does not set), then ``overrides``."""
        merged = {**cls.read_yaml(path), **overrides}
        return cls.from_preset(merged.pop("preset", "paper"), **merged)

    @classmethod
    def read_yaml(cls, path: str | Path) -> dict:
        """The settings a config file sets, each converted to its field's type."""
        import yaml

        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no config file at {path}")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise GenerateError(f"{path}: a config file must hold a mapping of settings")
        try:
            return convert_fields(cls, data, GenerateError)
        except GenerateError as exc:
            raise GenerateError(f"{path}: {exc}") from None

    def with_overrides(self, assignments: list[str]) -> GenerateConfig:
        """A copy with ``KEY=VALUE`` assignments applied (values parsed as YAML; dotted keys
        reach into ``sds_config`` and ``models``, e.g. ``sds_config.guidance_scale=50``)."""
        import yaml

        data = self.to_dict()
        for item in assignments:
            if "=" not in item:
                raise GenerateError(f"override {item!r} must look like KEY=VALUE")
            key, text = item.split("=", 1)
            value = yaml.safe_load(text) if text.strip() else None
            head, _, rest = key.strip().partition(".")
            if head not in data:
                raise GenerateError(f"unknown config key {head!r} in {item!r}")
            if rest:
                if not isinstance(data[head], dict):
                    raise GenerateError(f"{head} is not a mapping: cannot set {key}")
                data[head][rest] = value
            else:
                data[head] = value
        return GenerateConfig.from_dict(data)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "quick": {"steps": 3000, "preview_every": 250, "checkpoint_every": 500,
              "contour_refresh": 300},
    "edit": {"steps": 4000, "stage": "edit", "geometry_until": 1.0, "texture_from": 1.0,
             "preview_every": 500, "checkpoint_every": 1000},
    "texture": {"steps": 4000, "stage": "texture", "geometry_until": 0.0, "texture_from": 0.0,
                "preview_every": 500, "checkpoint_every": 1000},
}
"""Named defaults: "paper" (20,000 iterations, 512 px), "quick" (3,000 iterations), "edit"
(geometry only, on the chosen parts) and "texture" (texture only)."""


RESUMABLE_FIELDS = frozenset({
    "steps", "lr_j", "lr_w", "lr_centroid", "lr_offsets", "lr_texture", "sds", "landmark",
    "contour", "preview_every", "preview_resolution", "checkpoint_every", "keep_checkpoints",
    "turntable", "turntable_frames", "turntable_resolution", "device", "profile"})
"""GenerateConfig fields a resumed run may change: how long, how fast, how hard each loss
pulls, what it writes on the way and where it runs. The rest (prompt, template, mode,
resolution, cameras, texture size, seed, the models, ...) define the run under way."""

RESUMABLE_SUBFIELDS = {
    "sds_config": frozenset({"grad_clip", "compile", "compile_vae", "channels_last",
                             "cuda_graphs", "cudnn_benchmark", "vae_math_attention",
                             "vae_group_norm_nhwc"}),
    "models": frozenset({"cache_dir", "local_files_only"}),
}
"""Entries of ``sds_config`` / ``models`` a resumed run may change: the gradient clip and
how the same networks run, never which networks or what they compute."""


def saved_config(out: str | Path, **changes) -> GenerateConfig:
    """The settings the run in progress for ``out`` started with (its config.yaml, in
    ``<out>.partial`` where the run waits), then ``changes``."""
    path = outputs.partial_dir(out) / "config.yaml"
    if not path.exists():
        raise GenerateError(f"nothing to resume in {out}: no config.yaml (a run writes it "
                            "when it starts)")
    return GenerateConfig.from_yaml(path, **changes)
