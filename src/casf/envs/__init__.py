"""Simulated benchmark environments: PushT with obstacles and workspace bounds."""

from casf.envs.pusht import (
    AGENT_RADIUS,
    DEFAULT_SCENARIOS,
    Counters,
    PushTObstacleEnv,
    PushTStep,
    RescaledField,
    Scenario,
    crossing_fraction,
    default_scenario,
    load_scenario,
    pixel_fields,
    scenario_fields,
)

__all__ = [
    "AGENT_RADIUS",
    "DEFAULT_SCENARIOS",
    "Counters",
    "PushTObstacleEnv",
    "PushTStep",
    "RescaledField",
    "Scenario",
    "crossing_fraction",
    "default_scenario",
    "load_scenario",
    "pixel_fields",
    "scenario_fields",
]
