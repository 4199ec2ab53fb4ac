"""``hew bench``'s configuration, stages, goals and error."""

from __future__ import annotations

from dataclasses import dataclass

from hew.errors import HewError

SCHEMA = "hew.bench/1"

FORWARD_STAGES = ("jacobians", "divergence", "poisson_forward", "raster", "regularizers")
BACKWARD_STAGES = (
    "regularizers_backward",
    "raster_backward",
    "poisson_adjoint",
    "divergence_backward",
    "jacobians_backward",
)
STAGES = FORWARD_STAGES + BACKWARD_STAGES
STAGE_LABELS = {
    "jacobians": "H = W J",
    "divergence": "divergence ∇ᵀ A H",
    "poisson_forward": "Poisson solve",
    "raster": "normals + raster + interp + AA",
    "regularizers": "loss: guidance, opacity, lmk, sym",
    "regularizers_backward": "loss backward",
    "raster_backward": "backward through raster",
    "poisson_adjoint": "Poisson adjoint",
    "divergence_backward": "divergence backward",
    "jacobians_backward": "H = W J backward",
}

GOAL_GRAPH_MS = 1.5
GOAL_SPEEDUP = 3.0


class BenchError(HewError, ValueError):
    """The benchmark cannot run as asked (device, sizes, missing pieces)."""


@dataclass
class BenchConfig:
    """What ``hew bench`` runs. ``quick()`` gives the small CPU variant."""

    template: str = "makehuman"
    views: int = 4
    resolution: int = 512
    repeats: int = 50
    warmup: int = 3
    solver: str = "auto"
    cg_iterations: int = 1  # one refinement step with the dense inverse; raise it for Jacobi
    preconditioner: str = "auto"
    antialias_walk: int = 8
    landmark_weight: float = 200.0
    opacity_weight: float = 250.0
    symmetry_weight: float = 100.0
    w_noise: float = 0.05
    seed: int = 0
    reference: bool = True
    nvdiffrast: bool = True

    @classmethod
    def quick(cls, **overrides) -> BenchConfig:
        """Small images and few repeats (what the CPU can do in well under a minute)."""
        return cls(**{"resolution": 96, "repeats": 3, "warmup": 1, **overrides})

    def check(self) -> None:
        for name in ("views", "resolution", "repeats", "cg_iterations"):
            if int(getattr(self, name)) <= 0:
                raise BenchError(f"{name} must be positive, got {getattr(self, name)}")
        if self.warmup < 0:
            raise BenchError(f"warmup must be >= 0, got {self.warmup}")
        if self.solver not in ("auto", "cg", "cholesky"):
            raise BenchError(f"solver must be 'auto', 'cg' or 'cholesky', got {self.solver!r}")
        if self.preconditioner not in ("auto", "inverse", "factor", "jacobi"):
            raise BenchError(f"preconditioner must be 'auto', 'inverse', 'factor' or 'jacobi', "
                             f"got {self.preconditioner!r}")
