"""Component configs that ``hew.fit.FitConfig`` and ``hew.generate.GenerateConfig`` compose: the
deformation, the cameras, the regularizers (and the fit's reference terms); the guidance's
``SDSConfig`` and ``GuidanceModels`` are components of ``GenerateConfig`` too.

Each field declares its type and its checks (``hew.run.settings.setting``); one function,
``hew.run.settings.check_settings``, converts and checks them all, naming the dotted key of a
bad value (``deformation.lr_j must be a finite number >= 0, got -1``). Fit and generate share
these classes and keep their own defaults through their default factories (a fit's learning
rates 0.003 / 0.005, the paper's 0.01 / 0.015).

Configs written before the components existed hold the same settings flat (``lr_j: 0.02``);
``FLAT_KEYS`` is the one table that maps those names to the dotted keys, applied where a file,
a checkpoint or ``--set`` comes in (``hew.run.settings.nest_keys``).
"""

from __future__ import annotations

from dataclasses import dataclass

from hew.errors import HewError
from hew.run.settings import check_on_init, setting

__all__ = [
    "SettingsError",
    "DeformationConfig",
    "CameraConfig",
    "FitCameraConfig",
    "GenerateCameraConfig",
    "RegularizerConfig",
    "FitRegularizerConfig",
    "ReferenceTermsConfig",
    "FLAT_KEYS",
]


class SettingsError(HewError, ValueError):
    """A component config built on its own with a bad value (inside a ``FitConfig`` or a
    ``GenerateConfig`` the error is theirs, ``FitError`` / ``GenerateError``)."""


def _modes():
    from hew.geometry.deform import MODES

    return MODES


class _Checked:
    """Components check their fields when built (names relative to the component)."""

    def __post_init__(self):
        check_on_init(self, SettingsError)


@dataclass
class DeformationConfig(_Checked):
    """What is optimised and how fast. mode: "jw" (H = W J, the paper's), "s" (isotropic
    scale), "j" (J only) or "displacement" (per-vertex offsets, the baseline); Adam learning
    rates lr_j (J), lr_w (W or S), lr_centroid (the component centroids, relative to the head's
    bounding-box diagonal; 0 keeps the head in place), lr_offsets (displacement, relative to
    the diagonal); symmetrize: project J, W and the centroids onto their mirror-symmetric part
    every step."""

    mode: str = setting("jw", choices=_modes)
    lr_j: float = setting(0.01, check=("nonnegative",))
    lr_w: float = setting(0.015, check=("nonnegative",))
    lr_centroid: float = setting(0.0, check=("nonnegative",))
    lr_offsets: float = setting(0.0005, check=("nonnegative",))
    symmetrize: bool = True


@dataclass
class CameraConfig(_Checked):
    """Where the cameras look from, in degrees: azimuth_range (0 = the face's front) and
    elevation_range, each (low, high)."""

    azimuth_range: tuple[float, float] = setting((-180.0, 180.0), check=("range_pair",))
    elevation_range: tuple[float, float] = setting((-10.0, 35.0), check=("range_pair",))


@dataclass
class FitCameraConfig(CameraConfig):
    """A fit's pool of reference cameras: the ranges, and one vertical field of view fov
    (degrees; the distance makes the head's bounding sphere fill about 90 % of it)."""

    fov: float = setting(30.0, check=("angle",))


@dataclass
class GenerateCameraConfig(CameraConfig):
    """A text run's cameras, drawn each step: the ranges, fov_range (degrees),
    distance_range (times the distance at which the head's bounding sphere fills the field of
    view) and target_jitter (of the look-at point, relative to the bounding-box diagonal)."""

    fov_range: tuple[float, float] = setting((30.0, 45.0), check=("range_pair", "angle"))
    distance_range: tuple[float, float] = setting((1.0, 1.2), check=("range_pair", "positive"))
    target_jitter: float = setting(0.02, check=("nonnegative",))


@dataclass
class RegularizerConfig(_Checked):
    """Weights of the regularizers (``hew.objectives``): landmark (L_lmk, the paper's λ2),
    contour (L_op, λ3; its reference refreshed every contour_refresh steps)."""

    landmark: float = setting(200.0, check=("nonnegative",))
    contour: float = setting(250.0, check=("nonnegative",))
    contour_refresh: int = setting(300, check=("positive",))


@dataclass
class FitRegularizerConfig(RegularizerConfig):
    """A fit's regularizers: landmark (None: ``hew.fit.align.DEFAULT_LANDMARK_WEIGHT`` towards
    the target's landmarks when it has them, else 0), contour, contour_refresh, symmetry (soft
    loss through the mirror map), penetration (``hew.objectives.PenetrationTerm``: surfaces near
    each other at rest keep their side; 0 turns it off) and landmark_2d (an image target's 2D
    landmark term)."""

    landmark: float | None = setting(None, check=("nonnegative",))
    symmetry: float = setting(0.0, check=("nonnegative",))
    penetration: float = setting(1.0, check=("nonnegative",))
    landmark_2d: float = setting(1.0, check=("nonnegative",))


@dataclass
class ReferenceTermsConfig(_Checked):
    """A fit's terms against the reference (``hew.objectives.multiview_loss``, chamfer):
    silhouette, normal, depth (the mean squared depth error over the bounding-box diagonal
    squared, so it does not depend on the units), chamfer (3D, mesh targets) with
    chamfer_samples points a side."""

    silhouette: float = setting(1.0, check=("nonnegative",))
    normal: float = setting(0.5, check=("nonnegative",))
    depth: float = setting(0.0, check=("nonnegative",))
    chamfer: float = setting(0.0, check=("nonnegative",))
    chamfer_samples: int = setting(3000, check=("positive",))


FLAT_KEYS: dict[str, str] = {
    **{k: f"deformation.{k}" for k in ("mode", "lr_j", "lr_w", "lr_centroid", "lr_offsets",
                                       "symmetrize")},
    **{k: f"cameras.{k}" for k in ("azimuth_range", "elevation_range", "fov", "fov_range",
                                   "distance_range", "target_jitter")},
    **{k: f"regularizers.{k}" for k in ("landmark", "contour", "contour_refresh", "symmetry",
                                        "penetration", "landmark_2d")},
    **{k: f"reference.{k}" for k in ("silhouette", "normal", "depth", "chamfer",
                                     "chamfer_samples")},
}
"""The flat names of configs written before the components (``lr_j``) -> their dotted keys
(``deformation.lr_j``); a name maps only where the config has that component."""
