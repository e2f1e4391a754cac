"""PushT with obstacles and workspace bounds: gym-pusht's simulator with a scenario's obstacles as bodies and its bounds counted.

Scenarios are :mod:`casf.envs.pusht_scenarios`, their fields :mod:`casf.envs.pusht_fields` (re-exported here with
the simulator). The simulator needs gym-pusht (``pip install "casf[pusht]"``); scenarios and fields do not.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from casf.envs.pusht_fields import RescaledField, crossing_fraction, pixel_fields, scenario_fields
from casf.envs.pusht_scenarios import (
    ACTION_HIGH,
    ACTION_LOW,
    AGENT_RADIUS,
    DEFAULT_SCENARIOS,
    TABLE_SIZE,
    Scenario,
    default_scenario,
    load_scenario,
)

__all__ = [
    "ACTION_HIGH", "ACTION_LOW", "AGENT_RADIUS", "DEFAULT_SCENARIOS", "TABLE_SIZE", "Counters", "PushTObstacleEnv", "PushTStep",
    "RescaledField", "Scenario", "crossing_fraction", "default_scenario", "load_scenario", "pixel_fields", "scenario_fields",
]

OBSTACLE_COLOR = (178, 34, 34, 255)  # firebrick: unlike the agent, block, goal and walls
OBSTACLE_COLLISION_TYPE = 2  # gym-pusht's agent and block have collision type 0
OBSERVATION_TYPES = ("state", "pixels_agent_pos")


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
