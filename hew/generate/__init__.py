"""Text to avatar: configuration and presets (``config``), the ControlNet condition
(``condition``), the loop (``loop``) and the commands (``api``).
"""

from hew.generate.api import (
    edit,
    generate,
    load_avatar,
    retexture,
)
from hew.generate.condition import (
    landmark_condition,
    project_landmarks,
    uv_region_mask,
)
from hew.generate.config import (
    PRESETS,
    GenerateConfig,
    GenerateError,
    NonFiniteLossError,
)
from hew.generate.loop import (
    AvatarPipeline,
    load_guidance,
)

__all__ = [
    "AvatarPipeline",
    "GenerateConfig",
    "GenerateError",
    "NonFiniteLossError",
    "PRESETS",
    "edit",
    "generate",
    "landmark_condition",
    "load_avatar",
    "load_guidance",
    "project_landmarks",
    "retexture",
    "uv_region_mask",
]
