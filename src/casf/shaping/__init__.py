"""CASF shaping: metrics from distance fields, and ṽ = M⁻¹ v."""

from casf.shaping.casf import CASF
from casf.shaping.metric import apply_inverse_metric, dense_metric
from casf.shaping.pullback import PullbackCASF
from casf.shaping.schedules import approach_gate, gaussian_influence

__all__ = ["CASF", "PullbackCASF", "apply_inverse_metric", "approach_gate", "dense_metric", "gaussian_influence"]
