"""Guidance for the optimisation: score distillation from Stable Diffusion 1.5-family weights with
ControlNetMediaPipeFace (``sds``) and the ControlNet's landmark condition image (``condition``).

diffusers and transformers are imported only when models are loaded, so importing this package
stays cheap.
"""

from hew.guidance.condition import (
    CONTOUR_GROUPS,
    ConditionInputError,
    draw_mediapipe_face,
    draw_mediapipe_face_labels,
    landmark_visibility_from_depth,
    palette,
    pupil_positions,
)
from hew.guidance.sds import (
    DEFAULT_NEGATIVE_PROMPT,
    VIEW_SUFFIXES,
    GuidanceInputError,
    SDSConfig,
    SDSGuidance,
    sds_weight,
    timestep_bounds,
    view_direction,
    view_prompt,
)
from hew.guidance.weights import (
    DEFAULT_BASE_MODEL,
    DEFAULT_CONTROLNET,
    DEFAULT_CONTROLNET_SUBFOLDER,
    DEFAULT_VAE,
    GuidanceModels,
    GuidanceUnavailable,
    load_components,
)

__all__ = [
    "CONTOUR_GROUPS",
    "DEFAULT_BASE_MODEL",
    "DEFAULT_CONTROLNET",
    "DEFAULT_CONTROLNET_SUBFOLDER",
    "DEFAULT_NEGATIVE_PROMPT",
    "DEFAULT_VAE",
    "VIEW_SUFFIXES",
    "ConditionInputError",
    "GuidanceInputError",
    "GuidanceModels",
    "GuidanceUnavailable",
    "SDSConfig",
    "SDSGuidance",
    "draw_mediapipe_face",
    "draw_mediapipe_face_labels",
    "landmark_visibility_from_depth",
    "load_components",
    "palette",
    "pupil_positions",
    "sds_weight",
    "timestep_bounds",
    "view_direction",
    "view_prompt",
]
