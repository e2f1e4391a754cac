"""PushT with obstacles: demonstrations, exact replay, scenarios, their fields against the physics, rendering.

Needs the demonstrations (CASF_PUSHT_ZARR, set by the Makefile) and gym-pusht + zarr (the `pusht` extra).
"""

import json
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("gym_pusht")
pytest.importorskip("zarr")

ZARR = os.environ.get("CASF_PUSHT_ZARR")
if not ZARR or not Path(ZARR).exists():
    pytest.skip("CASF_PUSHT_ZARR is unset or does not exist", allow_module_level=True)

from casf.data.pusht import load_pusht  # noqa: E402
from casf.envs.pusht import (  # noqa: E402
    ACTION_HIGH,
    ACTION_LOW,
    AGENT_RADIUS,
    DEFAULT_SCENARIOS,
    PushTObstacleEnv,
    RescaledField,
    crossing_fraction,
    default_scenario,
    load_scenario,
    pixel_fields,
    scenario_fields,
)
from casf.fields.base import autograd_distance_and_gradient  # noqa: E402
from casf.policy.normalizer import MinMaxNormalizer  # noqa: E402

F64 = torch.float64


@pytest.fixture(scope="module")
def demos():
    return load_pusht(ZARR)


@pytest.fixture(scope="module")
def normalizer(demos):
    return MinMaxNormalizer(2).to(F64).fit(torch.cat(demos.actions))


def is_obstacle_colour(rgb) -> bool:
    r, g, b = (int(v) for v in rgb)
    return r > 150 and g < 90 and b < 90


# ---------------------------------------------------------------- data
def test_load_pusht_shapes_and_action_range(demos):
    assert len(demos) == 206 and demos.images is None
    assert sum(len(s) for s in demos.states) == 25650
    assert all(s.shape[1:] == (5,) and a.shape == (len(s), 2) and s.dtype == F64 for s, a in zip(demos.states, demos.actions))
    actions = torch.cat(demos.actions)
    assert actions.min(0).values.tolist() == list(ACTION_LOW) and actions.max(0).values.tolist() == list(ACTION_HIGH)
    some = load_pusht(ZARR, episodes=[3], images=True)
    assert some.episodes == [3] and some.images[0].dtype == torch.uint8
    assert some.images[0].shape == (len(some.states[0]), 96, 96, 3)
    assert torch.equal(some.states[0], demos.states[3])


def test_load_pusht_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.zarr"):
        load_pusht(tmp_path / "nowhere.zarr")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty is not a zarr store"):
        load_pusht(tmp_path / "empty")
    import zarr

    group = zarr.open_group(str(tmp_path / "partial.zarr"), mode="w", zarr_format=2)
    group.create_array("meta/episode_ends", data=np.array([3]))
    with pytest.raises(ValueError, match="data/state"):
        load_pusht(tmp_path / "partial.zarr")
    with pytest.raises(ValueError, match=re.escape("episodes must lie in [0, 206), got [206]")):
        load_pusht(ZARR, episodes=[206])


# ---------------------------------------------------------------- replay
def test_demonstration_replays_exactly(demos):
    """Set the first recorded state (agent, then angle, then position), play the recorded actions."""
    env = PushTObstacleEnv()
    for e, seed in ((0, 1), (0, 38), (101, 50), (101, 6)):  # seeds whose random start used to leak into the replay
        states, actions = demos.states[e].numpy(), demos.actions[e].numpy()
        env.reset(seed=seed, state=states[0])
        assert list(env.env.agent.shapes)[0].radius == AGENT_RADIUS  # gym-pusht's agent disc
        errors = [np.abs(env.state()[:4] - states[0, :4]).max()]
        for t in range(len(states) - 1):
            step = env.step(actions[t])
            s = env.state()
            angle = (s[4] - states[t + 1, 4] + math.pi) % (2 * math.pi) - math.pi
            errors.append(max(np.abs(s[:4] - states[t + 1, :4]).max(), abs(angle)))
        assert max(errors) < 1e-3, (e, max(errors))
        assert 0.7 < step.coverage <= 1 and step.reward == pytest.approx(min(step.coverage / 0.95, 1.0))


def test_rendered_frames_match_the_recorded_images(demos):
    some = load_pusht(ZARR, episodes=[0], images=True)
    env = PushTObstacleEnv()
    env.reset(state=some.states[0][0].numpy())
    for t in range(20):
        diff = np.abs(env.render().astype(float) - some.images[0][t].numpy()).mean()
        assert diff < 1.0, (t, diff)
        env.step(some.actions[0][t].numpy())


# ---------------------------------------------------------------- scenarios
def test_default_scenarios(demos):
    proto = default_scenario("prototype").obstacles[0]
    assert proto["center"] == [136.75, 389.5] and proto["radius"] == 73.875
    paths = [s[:, :2] for s in demos.states]
    for name in DEFAULT_SCENARIOS:
        assert crossing_fraction(default_scenario(name), paths) > 0.2, name
    assert crossing_fraction(default_scenario("prototype"), paths) == pytest.approx(165 / 206)


def test_default_obstacles_other_than_the_prototype_leave_the_goal_free():
    import shapely.geometry as sg
    from gym_pusht.envs.pusht import pymunk_to_shapely

    env = PushTObstacleEnv()
    env.reset(seed=0)
    goal = pymunk_to_shapely(env.env.get_goal_pose_body(env.env.goal_pose), env.env.block.shapes)
    for name in DEFAULT_SCENARIOS:
        for o in default_scenario(name).obstacles:
            c = o["center"]
            if o["type"] == "sphere":
                geom = sg.Point(c).buffer(o["radius"])
            else:
                geom = sg.box(*np.subtract(c, o["half_extents"]), *np.add(c, o["half_extents"]))
            assert (goal.distance(geom) > 0) == (name != "prototype"), name


def test_scenario_loading_and_errors(tmp_path):
    spec = {"obstacles": [{"type": "box", "center": [100, 200], "half_extents": [20, 30]}], "bounds": [[10, 10], [500, 500]]}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(spec))
    scenario = load_scenario(path)
    assert scenario == load_scenario(spec) == load_scenario(scenario.to_dict())
    bad = {
        "outside the 512 x 512 table": {"obstacles": [{"type": "sphere", "center": [500, 200], "radius": 30}]},
        "unknown obstacle type 'cylinder'": {"obstacles": [{"type": "cylinder", "center": [1, 2]}]},
        r"obstacles\[0\]\.radius must be positive": {"obstacles": [{"type": "sphere", "center": [200, 200], "radius": -1}]},
        "exactly the keys": {"obstacles": [{"type": "sphere", "center": [200, 200], "radius": 5, "rotation": 1}]},
        r"center must be a pair": {"obstacles": [{"type": "sphere", "center": [200], "radius": 5}]},
        r"scenario.bounds must satisfy 0 <= x0, y0 and x1, y1 <= 512 with x1 - x0 and y1 - y0 > 30 \(the agent's diameter\), "
        r"got \[\[300, 10\], \[200, 500\]\]": {"bounds": [[300, 10], [200, 500]]},
        r"scenario.bounds\[1\]": {"bounds": [[10, 10], [200, "x"]]},
        "unknown keys": {"obstacle": []},
    }
    for message, spec in bad.items():
        with pytest.raises(ValueError, match=message):
            load_scenario(spec)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_scenario(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="unknown PushT scenario"):
        default_scenario("maze")


# ---------------------------------------------------------------- fields against the physics
def inflated_boundary(spec, n: int = 64) -> torch.Tensor:
    """Points where the agent's centre touches the obstacle: (n, 2) pixels."""
    angle = torch.linspace(0, 2 * math.pi, n + 1, dtype=F64)[:-1]
    ring = torch.stack([angle.cos(), angle.sin()], -1)
    centre = torch.tensor(spec["center"], dtype=F64)
    if spec["type"] == "sphere":
        return centre + (spec["radius"] + AGENT_RADIUS) * ring
    half = torch.tensor(spec["half_extents"], dtype=F64)
    square = ring / ring.abs().amax(-1, keepdim=True)  # on the box |p| = h after scaling
    surface = half * square
    normal = square.sign() * (square.abs() == 1)  # the face normal; the diagonal at a corner
    normal = normal / normal.norm(dim=-1, keepdim=True)
    return centre + surface + AGENT_RADIUS * normal


@pytest.mark.parametrize("name", ["prototype", "box", "circle_bounds"])
def test_fields_zero_level_is_where_the_physics_has_the_body(name, normalizer):
    scenario = default_scenario(name)
    env = PushTObstacleEnv(scenario)
    env.reset(seed=0)
    fields = scenario_fields(scenario, normalizer)
    assert len(fields) == len(scenario.obstacles) + (scenario.bounds is not None)
    for spec, body, field in zip(scenario.obstacles, env.obstacle_bodies, fields):
        assert list(body.position) == spec["center"]  # the pymunk body, no y flip
        (shape,) = body.shapes
        touch = inflated_boundary(spec)
        assert all(shape.point_query(tuple(p.tolist())).distance == pytest.approx(AGENT_RADIUS, abs=1e-9) for p in touch)
        y = normalizer.normalize(touch)
        assert torch.allclose(normalizer.unnormalize(y), touch, atol=1e-9) and torch.allclose(field.to_pixels(y), touch, atol=1e-9)
        assert field(y).abs().max() < 1e-9
        centre = normalizer.normalize(torch.tensor(spec["center"], dtype=F64))
        assert (field(centre + 0.99 * (y - centre)) < 0).all() and (field(centre + 1.01 * (y - centre)) > 0).all()
    if scenario.bounds is not None:
        (x0, y0), (x1, y1) = scenario.bounds
        r = AGENT_RADIUS
        touch = torch.tensor([[x0 + r, 200.0], [x1 - r, 300.0], [250.0, y0 + r], [260.0, y1 - r]], dtype=F64)
        assert fields[-1](normalizer.normalize(touch)).abs().max() < 1e-12
        assert (fields[-1](normalizer.normalize(touch + torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]]))) < 0).all()


def test_rescaled_field_is_one_lipschitz_with_exact_gradients(normalizer):
    scale = normalizer.scale(torch.zeros(2, dtype=F64))
    assert scale[0] != scale[1]  # the PushT axes differ: circles become ellipses
    fields = scenario_fields(default_scenario("prototype"), normalizer) + scenario_fields(default_scenario("box"), normalizer)
    g = torch.Generator().manual_seed(0)
    a, b = torch.rand(2, 4000, 2, generator=g, dtype=F64) * 2 - 1
    for field in fields:
        assert isinstance(field, RescaledField) and not field.unit_gradient and field.convex
        assert ((field(a) - field(b)).abs() <= (a - b).norm(dim=-1) + 1e-12).all()
        d, grad = field.distance_and_gradient(a)
        d_auto, grad_auto = autograd_distance_and_gradient(field._distance, a)
        assert torch.allclose(d, d_auto) and torch.allclose(grad, grad_auto, atol=1e-12)
        assert (grad.norm(dim=-1) <= 1 + 1e-12).all() and (grad.norm(dim=-1) >= scale.min() / scale.max() - 1e-12).all()


def test_crossing_uses_the_inflated_obstacle():
    scenario = load_scenario({"obstacles": [{"type": "sphere", "center": [200, 200], "radius": 50}]})
    x = torch.linspace(0.0, 400.0, 401, dtype=F64)
    grazing = torch.stack([x, torch.full_like(x, 200.0 - 65.0)], -1)  # tangent to the circle inflated by the agent
    clear = grazing - torch.tensor([0.0, 0.1], dtype=F64)
    assert crossing_fraction(scenario, [grazing, clear]) == 0.5
    assert pixel_fields(scenario)[0](torch.tensor([200.0, 135.0], dtype=F64)).item() == pytest.approx(0.0)


# ---------------------------------------------------------------- physics, contacts, rendering
@pytest.mark.parametrize("name", ["circle", "box"])
def test_obstacles_stop_the_agent_and_count_contacts(name, normalizer):
    scenario = default_scenario(name)
    (spec,) = scenario.obstacles
    env = PushTObstacleEnv(scenario)
    cx, cy = spec["center"]
    env.reset(state=[cx, cy - 150, 60, 60, 0.0])  # above the obstacle, block out of the way
    (shape,) = env.obstacle_bodies[0].shapes
    field = scenario_fields(scenario, normalizer)[0]
    for t in range(300):
        step = env.step([cx + 40 * math.sin(t / 15), cy + 20])  # a target inside the obstacle
        position = tuple(env.env.agent.position)
        assert shape.point_query(position).distance > AGENT_RADIUS - 1.0, (t, position)
        assert step.clearance > -1.0
    assert step.obstacle_contact and not step.out_of_bounds
    assert 250 < step.counters.obstacle_contacts == step.counters.contacts <= step.counters.steps == 300
    agent = normalizer.normalize(torch.tensor(position, dtype=F64))
    assert abs(field(agent).item()) < 1e-6  # pressed against the obstacle: on the field's zero level
    env.reset(seed=0)
    assert env.counters.steps == 0


def test_bounds_violations_are_counted():
    env = PushTObstacleEnv(default_scenario("bounds"))
    env.reset(state=[100, 100, 300, 300, 0.0])
    first = env.step([100, 100])
    assert not first.out_of_bounds and first.clearance == pytest.approx(100 - 40 - AGENT_RADIUS)
    for _ in range(20):
        step = env.step([30, 100])  # the agent's disc crosses x0 + 15 = 55
    assert step.out_of_bounds and step.clearance == pytest.approx(30 - 55, abs=1e-3)
    assert 0 < step.counters.bounds_violations == step.counters.contacts < 21 and step.counters.obstacle_contacts == 0


def test_random_starts_avoid_the_constraints_and_keep_gym_pushts_seeds():
    plain = PushTObstacleEnv()
    import gymnasium as gym

    reference = gym.make("gym_pusht/PushT-v0").unwrapped
    assert np.allclose(plain.reset(seed=100000), reference.reset(seed=100000)[0])
    env = PushTObstacleEnv(default_scenario("circle_bounds"))
    starts = [env.reset(seed=s) for s in range(100000, 100050)]
    assert all(np.array_equal(a, b) for a, b in zip(starts, [env.reset(seed=s) for s in range(100000, 100050)]))
    (obstacle,) = env.obstacle_bodies[0].shapes
    for s in range(100000, 100050):
        env.reset(seed=s)
        assert env.clearance() > 0 and not any(b.shapes_collide(obstacle).points for b in env.env.block.shapes)
    env.reset(state=[100, 100, 380, 380, 0.0])  # the check sees a block placed on the obstacle
    (obstacle,) = env.obstacle_bodies[0].shapes
    assert any(b.shapes_collide(obstacle).points for b in env.env.block.shapes)


def test_rendered_frame_shows_the_obstacle_without_a_y_flip():
    scenario = load_scenario({"obstacles": [{"type": "box", "center": [256, 450], "half_extents": [60, 25]}]})
    env = PushTObstacleEnv(scenario, obs_type="pixels_agent_pos")
    obs = env.reset(state=[100, 100, 300, 250, 0.0])
    pixels = obs["pixels"]
    assert pixels.shape == (96, 96, 3) and pixels.dtype == np.uint8
    at = lambda x, y: pixels[int(y * 96 / 512), int(x * 96 / 512)]  # noqa: E731  (row = pymunk y)
    assert is_obstacle_colour(at(256, 450)) and is_obstacle_colour(at(210, 440))
    assert not is_obstacle_colour(at(256, 512 - 450)) and not is_obstacle_colour(at(256, 380))
    step = env.step([100, 100])
    assert is_obstacle_colour(step.observation["pixels"][int(450 * 96 / 512), 48])
    assert env.render(visualize=True).shape == (680, 680, 3)


def test_policy_frames_leave_the_obstacles_out_and_the_physics_keeps_them():
    scenario = load_scenario({"obstacles": [{"type": "box", "center": [256, 450], "half_extents": [60, 25]}]})
    env, free = PushTObstacleEnv(scenario), PushTObstacleEnv()
    state = [100, 100, 300, 250, 0.0]
    env.reset(state=state)
    free.reset(state=state)
    assert np.array_equal(env.render(obstacles=False), free.render())  # what the image policy was trained on
    assert not np.array_equal(env.render(), free.render())  # figures still show them
    assert len(env.obstacle_bodies) == 1 and all(s in env.env.space.shapes for s in env.obstacle_bodies[0].shapes)
