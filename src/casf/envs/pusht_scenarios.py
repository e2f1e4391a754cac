"""PushT scenarios: obstacles and workspace bounds on gym-pusht's table, read from JSON or named, checked.

Coordinates are gym-pusht's pixels of the 512 × 512 table. pymunk's y axis is the image's row
axis (gym-pusht draws with ``positive_y_is_up = False``): a body at (x, y) is drawn at column x,
row y, and there is no flip anywhere between physics, rendering and the fields below.

A *scenario* is ``{"obstacles": [...], "bounds": [[x0, y0], [x1, y1]]}`` (bounds optional) with
obstacles ``{"type": "sphere", "center": [x, y], "radius": r}`` (a circle) or
``{"type": "box", "center": [x, y], "half_extents": [hx, hy]}`` (axis-aligned). Obstacles are
static pymunk bodies; the bounds are a constraint on the agent, not a wall. The agent is a disc
of radius :data:`AGENT_RADIUS`, so every field here measures the clearance of the agent's
*centre*: obstacles inflated by the radius, bounds shrunk by it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

AGENT_RADIUS = 15.0  # gym-pusht's agent: pymunk.Circle(body, 15) in PushTEnv._setup
TABLE_SIZE = 512.0
ACTION_LOW = (12.0, 25.0)  # min and max of data/action over the 206 demonstrations (pixels)
ACTION_HIGH = (511.0, 511.0)
DEFAULT_SCENARIOS = ("prototype", "prototype-flipped", "circle", "box", "bounds", "circle_bounds")


@dataclass(frozen=True)
class Scenario:
    """Obstacles (dicts as in the module docstring) and optional bounds ((x0, y0), (x1, y1)), pixels.

    Checked on construction (known types, shapes inside the table, well-formed bounds; a ValueError names
    the offending entry) and stored with float entries.
    """

    obstacles: tuple[dict[str, Any], ...] = ()
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None

    def __post_init__(self):
        if not isinstance(self.obstacles, Sequence) or isinstance(self.obstacles, str):
            raise ValueError(f"scenario.obstacles must be a list, got {self.obstacles!r}")
        object.__setattr__(self, "obstacles", tuple(_obstacle(o, f"scenario.obstacles[{i}]") for i, o in enumerate(self.obstacles)))
        if self.bounds is not None:
            object.__setattr__(self, "bounds", _bounds(self.bounds))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form: ``load_scenario(s.to_dict()) == s``."""
        out: dict[str, Any] = {"obstacles": [dict(o) for o in self.obstacles]}
        if self.bounds is not None:
            out["bounds"] = [list(self.bounds[0]), list(self.bounds[1])]
        return out


def load_scenario(source: Scenario | Mapping[str, Any] | str | Path) -> Scenario:
    """A scenario from a dict ``{"obstacles": [...], "bounds": [[x0, y0], [x1, y1]]}`` or a JSON file of one.

    Raises:
        FileNotFoundError: a path that does not exist.
        ValueError: anything malformed, naming the offending entry.
    """
    if isinstance(source, Scenario):
        return source
    if isinstance(source, (str, Path)):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"scenario file not found: {path}")
        try:
            source = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"scenario file {path} is not valid JSON: {err}") from err
    if not isinstance(source, Mapping):
        raise ValueError(f"scenario must be an object with 'obstacles' and optional 'bounds', got {source!r}")
    unknown = sorted(set(source) - {"obstacles", "bounds"})
    if unknown:
        raise ValueError(f"scenario has unknown keys {unknown}; allowed: ['bounds', 'obstacles']")
    return Scenario(source.get("obstacles", ()), source.get("bounds"))


def _number(value: Any, where: str) -> float:
    if isinstance(value, (str, bool)):  # float("10") and float(True) would pass: a JSON number is meant
        raise ValueError(f"{where} must be a number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where} must be a number, got {value!r}") from err
    if not math.isfinite(out):
        raise ValueError(f"{where} must be finite, got {value!r}")
    return out


def _pair(value: Any, where: str) -> list[float]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise ValueError(f"{where} must be a pair of numbers [x, y], got {value!r}")
    return [_number(v, where) for v in value]


def _obstacle(spec: Any, where: str) -> dict[str, Any]:
    """A checked copy of one obstacle spec; its extent c ± h (h = r for a circle) must lie in [0, 512]²."""
    keys = {"sphere": ("center", "radius"), "box": ("center", "half_extents")}
    if not isinstance(spec, Mapping) or spec.get("type") not in keys:
        kind = spec.get("type") if isinstance(spec, Mapping) else spec
        raise ValueError(f"{where}: unknown obstacle type {kind!r}; known: {sorted(keys)}")
    kind = spec["type"]
    if set(spec) != {"type", *keys[kind]}:
        raise ValueError(f"{where}: a {kind} has exactly the keys {['type', *keys[kind]]}, got {sorted(spec)}")
    center = _pair(spec["center"], f"{where}.center")
    if kind == "sphere":
        radius = _number(spec["radius"], f"{where}.radius")
        if radius <= 0:
            raise ValueError(f"{where}.radius must be positive, got {radius}")
        half, out = [radius, radius], {"type": kind, "center": center, "radius": radius}
    else:
        half = _pair(spec["half_extents"], f"{where}.half_extents")
        if min(half) <= 0:
            raise ValueError(f"{where}.half_extents must be positive, got {half}")
        out = {"type": kind, "center": center, "half_extents": half}
    low, high = [c - h for c, h in zip(center, half)], [c + h for c, h in zip(center, half)]
    if min(low) < 0 or max(high) > TABLE_SIZE:
        raise ValueError(f"{where}: the {kind} spans {low} to {high}, outside the {TABLE_SIZE:g} x {TABLE_SIZE:g} table")
    return out


def _bounds(value: Any) -> tuple[tuple[float, float], tuple[float, float]]:
    """((x0, y0), (x1, y1)) inside the table, wider than the agent in both axes."""
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        raise ValueError(f"scenario.bounds must be [[x0, y0], [x1, y1]], got {value!r}")
    low, high = _pair(value[0], "scenario.bounds[0]"), _pair(value[1], "scenario.bounds[1]")
    if min(low) < 0 or max(high) > TABLE_SIZE or any(h - lo <= 2 * AGENT_RADIUS for lo, h in zip(low, high)):
        raise ValueError(
            f"scenario.bounds must satisfy 0 <= x0, y0 and x1, y1 <= {TABLE_SIZE:g} with x1 - x0 and y1 - y0 "
            f"> {2 * AGENT_RADIUS:g} (the agent's diameter), got {value!r}"
        )
    return (low[0], low[1]), (high[0], high[1])


def default_scenario(name: str) -> Scenario:
    """The named benchmark scenarios (:data:`DEFAULT_SCENARIOS`), all crossing the demonstrated agent paths.

    With the demonstrations' action range lo = (12, 25), hi = (511, 511) and span s = hi − lo:

    - ``prototype``: the public prototype's circle, centre lo + (¼, ¾) s = (136.75, 389.5), i.e. (−½, +½)
      in the normalised frame (a quarter in from its left edge and, with y_n pointing up as in the
      prototype's plots, its top edge; in the image it is the lower left), radius 0.15 · mean(s) =
      73.875 (0.3 of the normalised span 2, the two axes' spans averaged). It cuts 15 px into the goal T
      (6.6 % of its area), so full coverage is out of reach there;
    - ``prototype-flipped``: the same circle mirrored in y, (136.75, 122.5) — the prototype flipped y
      between its environment and its shaper, so which of the two its physics had is not known; this one
      leaves the goal free;
    - ``circle``: radius 50 at (380, 380), clear of the goal T by 65 px;
    - ``box``: half extents (60, 25) at (256, 450), clear of the goal by 75 px;
    - ``bounds``: the workspace [40, 472]², no obstacle;
    - ``circle_bounds``: ``circle`` inside ``bounds``.
    """
    lo, hi = np.array(ACTION_LOW), np.array(ACTION_HIGH)
    span = hi - lo
    prototype = {"type": "sphere", "center": (lo + np.array([0.25, 0.75]) * span).tolist(), "radius": 0.15 * span.mean()}
    circle = {"type": "sphere", "center": [380.0, 380.0], "radius": 50.0}
    box = {"type": "box", "center": [256.0, 450.0], "half_extents": [60.0, 25.0]}
    bounds = [[40.0, 40.0], [472.0, 472.0]]
    table = {
        "prototype": {"obstacles": [prototype]},
        "prototype-flipped": {"obstacles": [{**prototype, "center": [prototype["center"][0], TABLE_SIZE - prototype["center"][1]]}]},
        "circle": {"obstacles": [circle]},
        "box": {"obstacles": [box]},
        "bounds": {"bounds": bounds},
        "circle_bounds": {"obstacles": [circle], "bounds": bounds},
    }
    if name not in table:
        raise ValueError(f"unknown PushT scenario {name!r}; choose from {', '.join(DEFAULT_SCENARIOS)}")
    return load_scenario(table[name])
