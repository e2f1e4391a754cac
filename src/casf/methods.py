"""The constraint-handling methods by name, as the CLI, the benchmarks and the JSON call them.

    none              NoShaping
    projection        HardProjection
    cbf               CBFQP (daqp)
    casf              CASF, the paper's schedule (constant α, β)
    casf-barrier      CASF, barrier schedule α = α0/d (forward-invariant)
    casf-directional  CASF, barrier schedule, gated by the approach direction
    ee-casf           (robots only) the barrier CASF on the end-effector point alone: the task-space filter

Every method is built from the same fields with :func:`make_handler`; keyword
overrides go to the handler's constructor. Given a ``robot``, the same names act in
joint space: the fields are workspace obstacles seen by every body point (pulled back,
:class:`casf.PullbackCASF`), fused with the robot's joint limits; ``projection`` and
``cbf`` get one row per body point and obstacle plus the joint limits.
"""

from __future__ import annotations

from collections.abc import Sequence

from casf.baselines import CBFQP, HardProjection
from casf.fields import DistanceField
from casf.handler import ConstraintHandler, NoShaping
from casf.shaping import CASF

METHODS = ("none", "projection", "cbf", "casf", "casf-barrier", "casf-directional")
ROBOT_METHODS = ("none", "ee-casf", "projection", "cbf", "casf", "casf-barrier", "casf-directional")
BARRIER_METHODS = ("casf-barrier", "casf-directional")  # the methods on the barrier schedule (α = α0 / d, α0 a length)


def make_handler(name: str, fields: DistanceField | Sequence[DistanceField], robot=None, **overrides) -> ConstraintHandler:
    """The handler called ``name`` (one of :data:`METHODS`; with a robot, :data:`ROBOT_METHODS`) over ``fields``."""
    if robot is not None:
        return _robot_handler(name, fields, robot, **overrides)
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


def _robot_handler(name: str, fields, robot, **overrides) -> ConstraintHandler:
    from casf.robots.constraints import RobotConstraints
    from casf.shaping import PullbackCASF
    from casf.shaping.pullback import joint_speeds

    if name == "none":
        return NoShaping()
    if name in ("projection", "cbf"):
        every_pair = RobotConstraints(robot, fields, nearest=10**9)  # one row per body point and obstacle
        overrides.setdefault("velocity_limits", joint_speeds(robot, True))  # the joint speed box, as PullbackCASF keeps
        return HardProjection(every_pair, **overrides) if name == "projection" else CBFQP(every_pair, **overrides)
    schedules = {"casf": ("paper", False, "body"), "casf-barrier": ("barrier", False, "body"),
                 "casf-directional": ("barrier", True, "body"), "ee-casf": ("barrier", False, "ee")}
    if name not in schedules:
        raise ValueError(f"unknown method {name!r}; choose from {', '.join(ROBOT_METHODS)}")
    schedule, directional, points = schedules[name]
    return PullbackCASF(robot, fields, schedule=schedule, directional=directional, points=points, **overrides)


def parse_methods(text: str | Sequence[str] | None) -> list[str]:
    """A list of method names from 'a,b' or a sequence (None: all), each checked."""
    if text is None:
        return list(METHODS)
    names = [n.strip() for n in (text.split(",") if isinstance(text, str) else text) if n.strip()]
    for n in names:
        if n not in METHODS:
            raise ValueError(f"unknown method {n!r}; choose from {', '.join(METHODS)}")
    if not names:
        raise ValueError(f"no method named in {text!r}; choose from {', '.join(METHODS)}")
    return names
