"""``hew bench``'s configuration, goals and error."""

from __future__ import annotations

from dataclasses import dataclass

from hew.errors import HewError

SCHEMA = "hew.bench/2"

# Issue 17's goal for the product's geometry step on CUDA: the engine's host time per step
# (issuing one step, no device synchronisation).
GOAL_HOST_MS = 1.5


class BenchError(HewError, ValueError):
    """The benchmark cannot run as asked (device, sizes, missing pieces)."""


@dataclass
class BenchConfig:
    """What ``hew bench`` runs. ``quick()`` gives the small CPU variant. The step's weights,
    learning rates, solver and render are ``hew generate``'s defaults (``GenerateConfig``,
    ``make_solver``); ``views`` x ``resolution``² per step; ``w_noise`` and ``seed`` make W
    and the fixed guidance gradient."""

    template: str = "makehuman"
    views: int = 4
    resolution: int = 512
    repeats: int = 50
    warmup: int = 3
    w_noise: float = 0.05
    seed: int = 0
    reference: bool = True
    nvdiffrast: bool = True

    @classmethod
    def quick(cls, **overrides) -> BenchConfig:
        """Small images and few repeats (what the CPU can do in well under a minute)."""
        return cls(**{"resolution": 96, "repeats": 3, "warmup": 1, **overrides})

    def check(self) -> None:
        for name in ("views", "resolution", "repeats"):
            if int(getattr(self, name)) <= 0:
                raise BenchError(f"{name} must be positive, got {getattr(self, name)}")
        if self.warmup < 0:
            raise BenchError(f"warmup must be >= 0, got {self.warmup}")
