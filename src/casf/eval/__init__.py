"""Evaluation: trajectory metrics (pure functions)."""

from casf.eval.metrics import (
    arc_length_resample,
    discrete_frechet,
    integrated_violation,
    masked_frechet,
    max_penetration_depth,
)

__all__ = ["arc_length_resample", "discrete_frechet", "integrated_violation", "masked_frechet", "max_penetration_depth"]
