"""PushT with obstacles and workspace bounds: scenarios, their distance fields, and the simulator.

Coordinates are gym-pusht's pixels of the 512 × 512 table. pymunk's y axis is the image's row
axis (gym-pusht draws with ``positive_y_is_up = False``): a body at (x, y) is drawn at column x,
row y, and there is no flip anywhere between physics, rendering and the fields below.

A *scenario* is ``{"obstacles": [...], "bounds": [[x0, y0], [x1, y1]]}`` (bounds optional) with
obstacles ``{"type": "sphere", "center": [x, y], "radius": r}`` (a circle) or
``{"type": "box", "center": [x, y], "half_extents": [hx, hy]}`` (axis-aligned). Obstacles are
static pymunk bodies; the bounds are a constraint on the agent, not a wall. The agent is a disc
of radius :data:`AGENT_RADIUS`, so every field here measures the clearance of the agent's
*centre*: obstacles inflated by the radius, bounds shrunk by it.

The simulator needs gym-pusht (``pip install "casf[pusht]"``); scenarios and fields do not.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from casf.checks import as_parameter, require_number, require_positive
from casf.fields.base import DistanceField
from casf.fields.bounds import InsideBox
from casf.fields.primitives import Box, Sphere
from casf.policy.normalizer import MinMaxNormalizer

AGENT_RADIUS = 15.0  # gym-pusht's agent: pymunk.Circle(body, 15) in PushTEnv._setup
TABLE_SIZE = 512.0
ACTION_LOW = (12.0, 25.0)  # min and max of data/action over the 206 demonstrations (pixels)
ACTION_HIGH = (511.0, 511.0)
DEFAULT_SCENARIOS = ("prototype", "prototype-flipped", "circle", "box", "bounds", "circle_bounds")
OBSTACLE_COLOR = (178, 34, 34, 255)  # firebrick: unlike the agent, block, goal and walls
OBSTACLE_COLLISION_TYPE = 2  # gym-pusht's agent and block have collision type 0
OBSERVATION_TYPES = ("state", "pixels_agent_pos")


# ---------------------------------------------------------------- scenarios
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


# ---------------------------------------------------------------- fields
class RescaledField(DistanceField):
    """A pixel-space field seen in a per-axis scaled frame, offset by a margin.

    With x = c + s ⊙ y (pixels from frame coordinates y, scale s > 0 per axis) and a pixel field d_px:

        d(y) = (d_px(c + s ⊙ y) − m) / max_i s_i,    ∇d(y) = s ⊙ ∇d_px(x) / max_i s_i.

    If d_px is the exact signed distance of a convex set S, then d_px − m is that of S inflated by m,
    d is 1-Lipschitz in y (|Δd| <= ‖s ⊙ Δy‖ / max s <= ‖Δy‖), its zero level is exactly the image of
    the inflated set's boundary, and it brackets the exact signed distance δ of that image:
    (min s / max s) |δ| <= |d| <= |δ|, same sign. So a circle, an ellipse in the normalised frame when
    the axes scale differently, is represented exactly (same zero level, conservative distances,
    within 2.6 % for PushT's action ranges); with equal scales d is the exact SDF.

    Args:
        field: the pixel-space field d_px (any dimension D).
        offset, scale: (D,) c and s, s > 0 (for a :class:`MinMaxNormalizer`: the centre and half range).
        margin: m >= 0 (pixels).
    """

    def __init__(self, field: DistanceField, offset, scale, margin: float = 0.0):
        super().__init__(field.dim)
        offset = as_parameter(offset, "offset", ndim=(1,))
        scale = as_parameter(scale, "scale", ndim=(1,))
        if offset.shape != (self.dim,) or scale.shape != (self.dim,):
            raise ValueError(f"offset and scale must have shape ({self.dim},), got {tuple(offset.shape)} and {tuple(scale.shape)}")
        require_positive(scale, "scale")
        self.field = field
        self.margin = require_number(margin, "margin")
        self.register_buffer("offset", offset)
        self.register_buffer("scale", scale)
        self.unit_gradient = field.unit_gradient and bool((scale == scale[0]).all())
        self.convex = field.convex

    def to_pixels(self, y: Tensor) -> Tensor:
        """x = c + s ⊙ y, (..., D) -> (..., D)."""
        return self.offset.to(y) + self.scale.to(y) * y

    def _distance(self, y: Tensor) -> Tensor:
        return (self.field._distance(self.to_pixels(y)) - self.margin) / self.scale.max().to(y)

    def _distance_and_gradient(self, y: Tensor) -> tuple[Tensor, Tensor]:
        d, g = self.field._distance_and_gradient(self.to_pixels(y))
        scale = self.scale.to(y)
        return (d - self.margin) / scale.max(), g * scale / scale.max()


def _shape_field(spec: Mapping[str, Any]) -> DistanceField:
    if spec["type"] == "sphere":
        return Sphere(spec["center"], spec["radius"])
    return Box(spec["center"], spec["half_extents"])


def _fields(scenario: Scenario, offset: Tensor, scale: Tensor) -> list[DistanceField]:
    """Obstacles inflated by the agent radius, then the bounds shrunk by it, in the frame y = (x − c) / s."""
    fields: list[DistanceField] = [RescaledField(_shape_field(o), offset, scale, AGENT_RADIUS) for o in scenario.obstacles]
    if scenario.bounds is not None:
        low, high = torch.tensor(scenario.bounds, dtype=torch.float64) + torch.tensor([[AGENT_RADIUS], [-AGENT_RADIUS]])
        fields.append(InsideBox((low - offset) / scale, (high - offset) / scale))
    return fields


def pixel_fields(scenario: Scenario) -> list[DistanceField]:
    """The scenario's constraints on the agent's centre in pixels: obstacles + radius, then bounds − radius."""
    return _fields(scenario, torch.zeros(2, dtype=torch.float64), torch.ones(2, dtype=torch.float64))


def scenario_fields(scenario: Scenario, normalizer: MinMaxNormalizer) -> list[DistanceField]:
    """The same constraints in the policy's normalised action frame y = (x − centre) / half of ``normalizer``.

    Obstacles become :class:`RescaledField` (exact zero level, 1-Lipschitz, see there); bounds stay an
    exact :class:`InsideBox`, since a box scales to a box.
    """
    if not isinstance(normalizer, MinMaxNormalizer) or normalizer.lo.shape != (2,):
        raise ValueError("normalizer must be a MinMaxNormalizer over the 2 action features (pixels)")
    centre = ((normalizer.hi + normalizer.lo) / 2).detach().to("cpu", torch.float64)
    return _fields(scenario, centre, normalizer.scale(centre))


def crossing_fraction(scenario: Scenario, paths: Sequence[Tensor]) -> float:
    """Fraction of agent paths (each (T, 2), pixels) that touch an inflated obstacle or leave the shrunk bounds
    (some step with d <= 0 in :func:`pixel_fields`)."""
    fields = pixel_fields(scenario)
    if not fields or not paths:
        return 0.0
    hits = [min(f(p.to(torch.float64)).min().item() for f in fields) <= 0.0 for p in paths]
    return sum(hits) / len(hits)


# ---------------------------------------------------------------- simulator
@dataclass(frozen=True)
class Counters:
    """Steps of the episode so far, and how many had an obstacle contact, a bounds violation, either."""

    steps: int = 0
    obstacle_contacts: int = 0
    bounds_violations: int = 0
    contacts: int = 0


@dataclass(frozen=True)
class PushTStep:
    """One control step: gym-pusht's observation, reward = clip(coverage / 0.95, 0, 1), the goal coverage
    |block ∩ goal| / |goal|, this step's contact flags, the agent centre's clearance (pixels, < 0 in
    violation) at its end, and the episode's counters."""

    observation: Any
    reward: float
    coverage: float
    obstacle_contact: bool
    out_of_bounds: bool
    clearance: float
    counters: Counters


class PushTObstacleEnv:
    """gym-pusht's ``gym_pusht/PushT-v0`` (10 Hz PD control of the agent, 10 pymunk steps per action), headless,
    with a scenario's obstacles as static pymunk bodies (drawn in frames) and its bounds as a counted constraint.

    The agent is kinematic in gym-pusht, so pymunk finds its contacts with static bodies but applies no
    response. A collision handler between the agent and the obstacles supplies one: each contact counts and
    is resolved as an inelastic frictionless wall, p ← p − depth · n, v ← v − max(v·n, 0) n (n from the agent
    into the obstacle), so the agent ends every pymunk step outside every obstacle. The block is dynamic and
    collides with the obstacles through pymunk itself. (A block squeezed between the agent and an obstacle
    can still be pushed into it: the kinematic agent has infinite mass.)

    A step is an obstacle contact if pymunk reported an agent-obstacle contact in any of its 10 pymunk steps,
    a bounds violation if at its end the agent's disc touches or crosses the bounds (the rate at which the
    demonstrations are recorded).
    """

    def __init__(self, scenario: Scenario | Mapping[str, Any] | str | Path | None = None, obs_type: str = "state"):
        if obs_type not in OBSERVATION_TYPES:
            raise ValueError(f"obs_type must be one of {OBSERVATION_TYPES}, got {obs_type!r}")
        gym, self._pymunk = _import_simulator()
        self.scenario = Scenario() if scenario is None else load_scenario(scenario)
        self.env = gym.make("gym_pusht/PushT-v0", obs_type=obs_type, render_mode="rgb_array").unwrapped
        self.fields = pixel_fields(self.scenario)
        self._bounds_fields = pixel_fields(Scenario(bounds=self.scenario.bounds))  # [] or [InsideBox]
        self.obstacle_bodies: list = []
        self.counters = Counters()
        self._touched = False

    def reset(self, seed: int | None = None, state: Sequence[float] | None = None) -> Any:
        """Start an episode; returns the observation.

        ``state`` (agent x, y, block x, y, θ) is set exactly (:meth:`set_state`) in a fresh pymunk space:
        contacts pymunk caches from gym-pusht's random start would otherwise push the block by up to a few
        pixels. Without it the start is gym-pusht's for ``seed``, redrawn from the same random stream
        (gym-pusht's distribution) while the agent's disc overlaps an obstacle or touches the bounds, or
        the block overlaps an obstacle.
        """
        self.env.reset(seed=seed)
        if state is not None:
            self.env._setup()  # gym-pusht 0.1.8: builds the space, agent, block and goal anew
            self._add_obstacles()
            self.set_state(state)
        else:
            self._add_obstacles()
            for _ in range(1000):
                if self._start_is_free():
                    break
                self.env.reset(options={"reset_to_state": _random_state(self.env.np_random)})
                self._add_obstacles()
            else:
                raise RuntimeError("found no start state clear of the scenario's constraints in 1000 draws")
        self.counters = Counters()
        return self.env.get_obs()

    def set_state(self, state: Sequence[float]) -> None:
        """Agent position, then block angle, then block position, at rest; then one pymunk step.

        The order matters: the angle turns the block about its centre of gravity, so setting it after the
        position (gym-pusht's ``reset_to_state``) moves the block 15–35 px off the recorded state. Called
        mid-episode, the impulses pymunk caches for the contacts of the last steps still act on the first
        step; ``reset(state=...)`` starts from a fresh space and replays demonstrations to < 1e-4 px.
        """
        s = _finite(state, (5,), "state")
        agent, block = self.env.agent, self.env.block
        agent.position, agent.velocity = (s[0], s[1]), (0.0, 0.0)
        block.angle = s[4]
        block.position, block.velocity, block.angular_velocity = (s[2], s[3]), (0.0, 0.0), 0.0
        self.env.space.step(self.env.dt)

    def step(self, action: Sequence[float]) -> PushTStep:
        """Drive the agent toward ``action`` (target position, pixels, shape (2,)) for one control step."""
        target = _finite(action, (2,), "action")
        self._touched = False
        observation, reward, _, _, info = self.env.step(target)
        clearance = self.clearance()
        out = any(f(self._agent()).item() <= 0 for f in self._bounds_fields)
        c = self.counters
        self.counters = replace(
            c,
            steps=c.steps + 1,
            obstacle_contacts=c.obstacle_contacts + self._touched,
            bounds_violations=c.bounds_violations + out,
            contacts=c.contacts + (self._touched or out),
        )
        return PushTStep(observation, float(reward), float(info["coverage"]), self._touched, out, clearance, self.counters)

    def coverage(self) -> float:
        """|block ∩ goal| / |goal| now (gym-pusht's shapely computation)."""
        return float(self.env._get_coverage())

    def clearance(self) -> float:
        """min_k d_k(agent centre) over :func:`pixel_fields` (pixels; +inf with no constraint)."""
        return min((f(self._agent()).item() for f in self.fields), default=math.inf)

    def state(self) -> np.ndarray:
        """(5,) float64: agent x, y, block x, y, θ (θ in [0, 2π))."""
        e = self.env
        return np.array([*e.agent.position, *e.block.position, e.block.angle % (2 * math.pi)])

    def render(self, visualize: bool = False, obstacles: bool = True) -> np.ndarray:
        """An RGB frame, (96, 96, 3) uint8 as the policy sees it, or (680, 680, 3) with the last action marked.

        ``obstacles=False`` draws the table without them: the frame an image policy was trained on
        (the demonstrations have no obstacles; the constraints are the shaper's business, not its input).
        """
        shapes = [] if obstacles else [shape for body in self.obstacle_bodies for shape in body.shapes]
        self.env.space.remove(*shapes)
        try:
            return self.env.render() if visualize else self.env._render(visualize=False)
        finally:
            self.env.space.add(*shapes)

    def close(self) -> None:
        self.env.close()

    def _agent(self) -> Tensor:
        return torch.tensor(tuple(self.env.agent.position), dtype=torch.float64)

    def _add_obstacles(self) -> None:
        """The scenario's obstacles as static bodies in the (fresh) space of the last gym-pusht reset."""
        pymunk, space = self._pymunk, self.env.space
        self.obstacle_bodies = []
        for spec in self.scenario.obstacles:
            body = pymunk.Body(body_type=pymunk.Body.STATIC)
            body.position = tuple(spec["center"])
            if spec["type"] == "sphere":
                shape = pymunk.Circle(body, spec["radius"])
            else:
                shape = pymunk.Poly.create_box(body, tuple(2 * h for h in spec["half_extents"]))
            shape.color, shape.collision_type = OBSTACLE_COLOR, OBSTACLE_COLLISION_TYPE
            space.add(body, shape)
            self.obstacle_bodies.append(body)
        space.add_collision_handler(0, OBSTACLE_COLLISION_TYPE).pre_solve = self._on_obstacle_contact

    def _on_obstacle_contact(self, arbiter, space, data) -> bool:
        """pymunk pre-solve callback for (agent or block, obstacle): resolve the agent's contacts (see the class)."""
        agent = self.env.agent
        if arbiter.shapes[0].body is not agent:
            return True  # the block: pymunk's own rigid contact
        self._touched = True
        contact = arbiter.contact_point_set
        depth = max(-p.distance for p in contact.points)
        agent.position -= contact.normal * depth
        inward = agent.velocity.dot(contact.normal)
        if inward > 0:
            agent.velocity -= contact.normal * inward
        return False

    def _start_is_free(self) -> bool:
        obstacles = [shape for body in self.obstacle_bodies for shape in body.shapes]
        block_hits = any(s.shapes_collide(o).points for s in self.env.block.shapes for o in obstacles)
        return self.clearance() > 0 and not block_hits


def _random_state(rng: np.random.Generator) -> np.ndarray:
    """gym-pusht's start distribution: agent in [50, 450)², block in [100, 400)², θ ~ U(−π, π)."""
    agent = [rng.integers(50, 450), rng.integers(50, 450)]
    block = [rng.integers(100, 400), rng.integers(100, 400)]
    return np.array([*agent, *block, rng.uniform(-np.pi, np.pi)])


def _finite(value: Sequence[float], shape: tuple[int, ...], name: str) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64)
    if out.shape != shape or not np.isfinite(out).all():
        raise ValueError(f"{name} must be finite with shape {shape}, got {value!r}")
    return out


def _import_simulator():
    """gymnasium with gym-pusht registered, and pymunk; pygame (imported by gym-pusht) headless."""
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)
        import gymnasium
        import pymunk
    except ImportError as err:
        raise ImportError('the PushT simulator needs gym-pusht: pip install "casf[pusht]"') from err
    return gymnasium, pymunk
