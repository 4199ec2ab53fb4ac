"""Reference-guided fitting: alignment (``align``), image targets (``images``), the loop
(``loop``) and a fit's metrics and files (``outputs``).
"""

from hew.fit.align import (
    FitError,
    Similarity,
    align_similarity,
    check_target_mesh,
    detect_target_landmarks,
    icp_similarity,
    load_target_landmarks,
    robust_umeyama,
    umeyama,
)
from hew.fit.api import run_fit
from hew.fit.images import (
    align_to_images,
    check_image_views,
    fit_images,
    load_image_target,
)
from hew.fit.loop import (
    FitConfig,
    FitResult,
    ReferenceViews,
    align_target_mesh,
    calibrated_landmark_targets,
    detected_landmark_targets,
    fit_mesh,
    fit_step_iteration,
    fit_views,
    head_cameras,
    landmark_spread_weights,
    render_reference_views,
    template_reading,
)
from hew.fit.outputs import (
    fit_metrics,
    fit_warnings,
    render_preview,
    write_fit_outputs,
)
from hew.run.outputs import (
    avatar_template,
    render_turntable,
)

__all__ = [
    "FitConfig",
    "FitError",
    "FitResult",
    "ReferenceViews",
    "Similarity",
    "align_similarity",
    "align_to_images",
    "avatar_template",
    "check_image_views",
    "check_target_mesh",
    "detect_target_landmarks",
    "fit_images",
    "align_target_mesh",
    "calibrated_landmark_targets",
    "detected_landmark_targets",
    "fit_mesh",
    "fit_metrics",
    "fit_step_iteration",
    "fit_views",
    "fit_warnings",
    "head_cameras",
    "landmark_spread_weights",
    "icp_similarity",
    "load_image_target",
    "load_target_landmarks",
    "render_preview",
    "render_reference_views",
    "run_fit",
    "template_reading",
    "render_turntable",
    "robust_umeyama",
    "umeyama",
    "write_fit_outputs",
]
