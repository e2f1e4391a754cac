"""Baseline constraint handlers, called like the shapers: handler(x, v) -> v."""

from casf.baselines.filters import CBFQP, HardProjection
from casf.qp import solve_halfspace_qp

__all__ = ["CBFQP", "HardProjection", "solve_halfspace_qp"]
