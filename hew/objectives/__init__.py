"""What the optimisation minimises besides the guidance: regularizers on the mesh
(``regularizers``) and terms against a reference (``reference``).
"""

from hew.objectives.reference import (
    LossInputError,
    chamfer_distance,
    chamfer_loss,
    depth_loss,
    multiview_loss,
    nearest_squared_distances,
    normal_loss,
    opacity_loss,
    point_to_surface_distances,
    render_geometry,
    sample_surface,
    silhouette_loss,
    surface_points,
)
from hew.objectives.regularizers import (
    EvolvingContour,
    LandmarkRegularizer,
    PenetrationTerm,
    landmark_loss,
    landmark_points,
    mirror_faces,
    penetration_energy,
    reflect,
    symmetrize_deformation,
    symmetry_loss,
)

__all__ = [
    "EvolvingContour",
    "LandmarkRegularizer",
    "LossInputError",
    "PenetrationTerm",
    "chamfer_distance",
    "chamfer_loss",
    "depth_loss",
    "landmark_loss",
    "landmark_points",
    "mirror_faces",
    "multiview_loss",
    "nearest_squared_distances",
    "normal_loss",
    "opacity_loss",
    "penetration_energy",
    "point_to_surface_distances",
    "reflect",
    "render_geometry",
    "sample_surface",
    "silhouette_loss",
    "surface_points",
    "symmetrize_deformation",
    "symmetry_loss",
]
