"""The constraint-handling methods by name, as the CLI, the benchmarks and the JSON call them.

    none              NoShaping
    projection        HardProjection
    cbf               CBFQP (daqp)
    casf              CASF, the paper's schedule (constant α, β)
    casf-barrier      CASF, barrier schedule α = α0/d (forward-invariant)
    casf-directional  CASF, barrier schedule, gated by the approach direction

Every method is built from the same fields with :func:`make_handler`; keyword
overrides go to the handler's constructor.
"""

from __future__ import annotations

from collections.abc import Sequence

from casf.baselines import CBFQP, HardProjection
from casf.fields import DistanceField
from casf.handler import ConstraintHandler, NoShaping
from casf.shaping import CASF

METHODS = ("none", "projection", "cbf", "casf", "casf-barrier", "casf-directional")


def make_handler(name: str, fields: DistanceField | Sequence[DistanceField], **overrides) -> ConstraintHandler:
    """The handler called ``name`` (one of :data:`METHODS`) over ``fields``."""
    if name == "none":
        return NoShaping()
    if name == "projection":
        return HardProjection(fields, **overrides)
    if name == "cbf":
        return CBFQP(fields, **overrides)
    if name == "casf":
        return CASF(fields, schedule="paper", **overrides)
    if name == "casf-barrier":
        return CASF(fields, schedule="barrier", **overrides)
    if name == "casf-directional":
        return CASF(fields, schedule="barrier", directional=True, **overrides)
    raise ValueError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")


def parse_methods(text: str | Sequence[str] | None) -> list[str]:
    """A list of method names from 'a,b' or a sequence (None: all), each checked."""
    if text is None:
        return list(METHODS)
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    for n in names:
        if n not in METHODS:
            raise ValueError(f"unknown method {n!r}; choose from {', '.join(METHODS)}")
    return names
