"""Fields in motion and the relative barrier: ∂d/∂t, the still case, giving way, speed limits, bad updates."""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from casf import CASF, CBFQP, Box, Capsule, HardProjection, Moving, PullbackCASF, Sphere, Union
from casf.fields import FieldStack
from casf.integrators import handler_euler

F64 = torch.float64


def rotation(axis_angle) -> torch.Tensor:
    """A 3-D rotation matrix from an axis-angle vector (Rodrigues, float64)."""
    a = torch.as_tensor(axis_angle, dtype=F64)
    theta = float(a.norm())
    if theta == 0.0:
        return torch.eye(3, dtype=F64)
    k = a / theta
    skew = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=F64)
    return torch.eye(3, dtype=F64) + math.sin(theta) * skew + (1 - math.cos(theta)) * skew @ skew


FIELDS_3D = [lambda: Sphere([0.1, 0.0, 0.0], 0.2), lambda: Box([0.0, 0.1, 0.0], [0.2, 0.1, 0.3]),
             lambda: Capsule([0.0, 0.0, -0.2], [0.0, 0.0, 0.2], 0.1),
             lambda: Union([Sphere([0.3, 0.0, 0.0], 0.1), Box([0.0, 0.0, 0.0], [0.1, 0.1, 0.1])], smoothness=0.05)]


@pytest.mark.parametrize("make", FIELDS_3D)
def test_time_derivative_is_the_finite_difference_of_the_moving_field(make):
    g = torch.Generator().manual_seed(0)
    moving = Moving(make())
    moving.update(position=torch.randn(3, generator=g, dtype=F64), velocity=torch.randn(3, generator=g, dtype=F64),
                  rotation=rotation([0.3, -0.2, 0.5]), angular_velocity=torch.randn(3, generator=g, dtype=F64))
    x = moving.position + 0.6 * torch.randn(200, 3, generator=g, dtype=F64)
    rate = moving.time_derivative(x)
    eps = 1e-6
    before = moving(x)
    moving.advance(eps)
    after = moving(x)
    assert torch.allclose((after - before) / eps, rate, atol=2e-4)


def test_a_batch_of_obstacle_states_moves_each_sample_by_its_own():
    moving = Moving(Sphere([0.0, 0.0], 0.3))
    positions = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]], dtype=F64)
    velocities = torch.tensor([[-1.0, 0.0], [0.0, 0.5], [0.0, 0.0]], dtype=F64)
    moving.update(position=positions, velocity=velocities)
    x = torch.zeros(3, 2, dtype=F64)
    assert torch.allclose(moving(x), positions.norm(dim=-1) - 0.3)
    assert torch.allclose(moving.time_derivative(x), torch.tensor([-1.0, 0.5, 0.0], dtype=F64))
    moving.advance(torch.tensor([0.5, 1.0, 2.0]))  # per-sample clocks
    assert torch.allclose(moving(x), torch.tensor([0.2, 2.2, math.sqrt(2) - 0.3], dtype=F64))
    with pytest.raises(ValueError, match="3 samples, and is asked about 2 points"):
        moving(torch.zeros(2, 2, dtype=F64))


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=25, deadline=None)
def test_a_still_moving_field_equals_the_field_it_wraps_exactly(seed):
    g = torch.Generator().manual_seed(seed)
    field = Box(torch.randn(3, generator=g, dtype=F64), torch.rand(3, generator=g, dtype=F64) + 0.1)
    x = torch.randn(5, 7, 3, generator=g, dtype=F64)
    moving = Moving(field)
    assert torch.equal(moving(x), field(x)) and torch.equal(moving.gradient(x), field.gradient(x))
    assert torch.equal(moving.time_derivative(x), torch.zeros(5, 7, dtype=F64))
    d, n = FieldStack([moving]).evaluate_t(x.reshape(-1, 3).T)[:2]
    assert torch.equal(d, FieldStack([field]).transposed(x.reshape(-1, 3).T)[0])


def test_moving_one_sphere_of_several_in_place_is_seen_by_the_stack():
    spheres = [Sphere([0.0, 0.0], 0.3), Sphere([2.0, 0.0], 0.3)]
    stack = FieldStack(spheres)
    x = torch.tensor([[1.0, 0.0]], dtype=F64)
    before = stack(x)[0]
    with torch.no_grad():
        spheres[1].center[0, 0] = 1.5
    assert torch.allclose(stack(x)[0], torch.tensor([[0.7, 0.2]], dtype=F64)) and not torch.allclose(stack(x)[0], before)
    spheres[0].center = torch.tensor([[0.8, 0.0]], dtype=F64)  # replaced, not moved in place
    assert torch.allclose(stack(x)[0], torch.tensor([[-0.1, 0.2]], dtype=F64))


def head_on_rollouts(handler_of, count: int, seed: int = 0, steps: int = 120, dt: float = 0.02, static: bool = False):
    """Rollouts of states pushed at random by a policy while a circle of radius 0.3 is aimed at each (speed up to 0.8),
    judged by exact geometry at the end and the middle of every sub-step: the smallest clearance over all.
    ``static``: the handler is told where the circle is at every sub-step, not how it moves (the static-world barrier)."""
    g = torch.Generator().manual_seed(seed)
    heading = torch.rand(count, generator=g, dtype=F64) * 2 * math.pi
    direction = torch.stack([heading.cos(), heading.sin()], -1)
    start = torch.randn(count, 2, generator=g, dtype=F64) * 0.2
    centre0 = start - (0.4 + 0.6 * torch.rand(count, 1, generator=g, dtype=F64)) * direction  # behind, coming at it
    velocity = (0.8 * torch.rand(count, 1, generator=g, dtype=F64)) * direction + 0.1 * torch.randn(count, 2, generator=g, dtype=F64)
    velocity = velocity * (0.8 / velocity.norm(dim=-1, keepdim=True)).clamp(max=1.0)
    push = torch.randn(count, 2, generator=g, dtype=F64)
    obstacle = Moving(Sphere([0.0, 0.0], 0.3))
    handler = handler_of([obstacle])

    def place(time):  # the circle at time (count,) s
        obstacle.update(position=centre0 + time[:, None] * velocity, velocity=None if static else velocity)

    x, worst = start.clone(), float("inf")
    for i in range(steps):
        t = torch.full((count,), i * dt, dtype=F64)
        policy = push * math.sin(0.3 * i) - 0.5 * x  # towards and away from the obstacle, at random

        def truth(state, time):
            return float(((state - (centre0 + time[:, None] * velocity)).norm(dim=-1) - 0.3).min())

        remaining = torch.full((count,), dt, dtype=F64)
        for _ in range(20):
            place(t + dt - remaining)
            x_next, h = handler.euler_step(x, policy, remaining)
            now = t + dt - remaining
            worst = min(worst, truth(x_next, now + h), truth(0.5 * (x + x_next), now + 0.5 * h))
            x, remaining = x_next, remaining - h
            if bool((remaining <= 1e-12).all()):
                break
    return worst


def test_the_relative_barrier_never_lets_an_approaching_obstacle_in_by_exact_geometry():
    """1,000 starts, a circle aimed at each at up to 0.8 per second, a speed limit of 1 per axis: never inside."""
    for directional in (False, True):
        worst = head_on_rollouts(lambda f: CASF(f, schedule="barrier", directional=directional, velocity_limits=1.0), 1000)
        assert worst >= 0.0, (directional, worst)


def test_the_static_world_barrier_is_driven_through_by_the_same_obstacles():
    """The control: the barrier told where the circle is at every sub-step, not how it moves, is run over."""
    assert head_on_rollouts(lambda f: CASF(f, schedule="barrier", velocity_limits=1.0), 200, static=True) < -0.05


def test_a_still_policy_steps_aside_and_is_left_alone_once_the_obstacle_leaves():
    obstacle = Moving(Sphere([0.0, 0.0], 0.3))
    shaper = CASF([obstacle], schedule="barrier")
    x, v = torch.tensor([[0.0, 0.0]], dtype=F64), torch.zeros(1, 2, dtype=F64)
    obstacle.update(position=torch.tensor([0.35, 0.02], dtype=F64), velocity=torch.tensor([-1.0, 0.0], dtype=F64))
    u = shaper(x, v)
    assert u[0, 0] < -0.1  # pushed away from the coming circle (5 cm away, within w α0 = 9.5 cm: ρ > 1/2)
    obstacle.update(position=torch.tensor([0.45, 0.05], dtype=F64), velocity=torch.tensor([-1.0, 0.0], dtype=F64))
    assert torch.equal(shaper(x, v), v)  # coming, 15 cm away, beyond w α0 = 6.3 cm: not yet
    obstacle.update(position=torch.tensor([0.35, 0.02], dtype=F64), velocity=torch.tensor([1.0, 0.0], dtype=F64))
    assert torch.equal(shaper(x, v), v)  # leaving: untouched
    obstacle.update(position=torch.tensor([5.0, 0.0], dtype=F64), velocity=torch.tensor([-1.0, 0.0], dtype=F64))
    assert torch.equal(shaper(x, v), v)  # coming, but far


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=30, deadline=None)
def test_velocity_limits_are_never_exceeded(seed):
    g = torch.Generator().manual_seed(seed)
    obstacles = [Moving(Sphere([0.0, 0.0], 0.3)), Moving(Box([0.0, 0.0], [0.2, 0.1]))]
    for o in obstacles:
        o.update(position=torch.randn(2, generator=g, dtype=F64), velocity=3 * torch.randn(2, generator=g, dtype=F64))
    limits = torch.tensor([0.5, 2.0], dtype=F64)
    x = torch.randn(64, 2, generator=g, dtype=F64)
    v = 5 * torch.randn(64, 2, generator=g, dtype=F64)
    for shaper in (CASF(obstacles, schedule="barrier", velocity_limits=limits),
                   CASF(obstacles, schedule="barrier", directional=True, velocity_limits=limits),
                   CBFQP(obstacles, velocity_limits=limits), HardProjection(obstacles, margin=0.1, velocity_limits=limits)):
        u = shaper(x, v)
        assert u.isfinite().all() and (u.abs() <= limits * (1 + 1e-9)).all(), type(shaper).__name__
        x_next, h = shaper.euler_step(x, v, 0.05)
        assert ((x_next - x).abs() <= h[:, None] * limits * (1 + 1e-9) + 1e-15).all()


def test_an_obstacle_faster_than_the_limits_is_reported_infeasible_not_nan():
    obstacle = Moving(Sphere([0.0, 0.0], 0.3))
    obstacle.update(position=torch.tensor([0.31, 0.0], dtype=F64), velocity=torch.tensor([-5.0, 0.0], dtype=F64))
    shaper = CASF([obstacle], schedule="barrier", velocity_limits=0.5)
    u = shaper(torch.zeros(1, 2, dtype=F64), torch.zeros(1, 2, dtype=F64))
    assert u.isfinite().all() and u[0, 0] == pytest.approx(-0.5) and shaper.infeasible_samples == 1
    assert bool(shaper.last_infeasible[0])


def test_the_time_varying_cbf_keeps_out_of_an_approaching_obstacle():
    assert head_on_rollouts(lambda f: CBFQP(f, gamma=5.0, velocity_limits=1.0), 200) >= -1e-9


def test_a_speed_bounded_obstacle_shrinks_the_field_between_updates_and_is_given_way_to():
    obstacle = Moving(Sphere([0.0, 0.0], 0.3), speed_bound=0.5)
    obstacle.update(position=torch.tensor([1.0, 0.0], dtype=F64))
    x = torch.zeros(1, 2, dtype=F64)
    assert obstacle(x).item() == pytest.approx(0.7)
    obstacle.advance(0.4)
    assert obstacle(x).item() == pytest.approx(0.5) and obstacle.time_derivative(x).item() == pytest.approx(-0.5)
    obstacle.update(position=torch.tensor([0.35, 0.0], dtype=F64))
    assert CASF([obstacle], schedule="barrier")(x, torch.zeros(1, 2, dtype=F64))[0, 0] < 0  # away from where it was seen


@pytest.mark.parametrize("call, message", [
    (lambda m: m.update(position=[float("nan"), 0.0, 0.0]), "position must be finite"),
    (lambda m: m.update(position=[0.0, 0.0]), r"position must have shape \(3\)"),
    (lambda m: m.update(position=[0.0, 0.0, 0.0], velocity=torch.zeros(3, 2)), "velocity must have shape"),
    (lambda m: m.update(position=torch.zeros(4, 3), velocity=torch.zeros(2, 3)), "different numbers of samples"),
    (lambda m: m.update(position=[0.0, 0.0, 0.0], rotation=2 * torch.eye(3)), "rotation must be a rotation matrix"),
    (lambda m: m.update(position=[0.0, 0.0, 0.0], rotation=torch.diag(torch.tensor([1.0, 1.0, -1.0]))), "det R = "),
    (lambda m: m.update(position=[0.0, 0.0, 0.0], angular_velocity=[0.0, float("inf"), 0.0]), "angular_velocity must be finite"),
])
def test_bad_updates_are_refused_with_clear_errors_and_keep_the_last_state(call, message):
    moving = Moving(Sphere([0.0, 0.0, 0.0], 0.1))
    moving.update(position=[1.0, 0.0, 0.0], velocity=[0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match=message):
        call(moving)
    assert moving.position.tolist() == [[1.0, 0.0, 0.0]] and moving.velocity.tolist() == [[0.5, 0.0, 0.0]]


def test_moving_fields_refuse_what_they_cannot_mean():
    with pytest.raises(ValueError, match="angular_velocity is for 3-D fields"):
        Moving(Sphere([0.0, 0.0], 0.1)).update(position=[0.0, 0.0], angular_velocity=[0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="motion is unknown"):
        Moving(Sphere([0.0, 0.0], 0.1), speed_bound=1.0).update(position=[0.0, 0.0], velocity=[1.0, 0.0])
    with pytest.raises(ValueError, match="speed_bound must be a finite number > 0"):
        Moving(Sphere([0.0, 0.0], 0.1), speed_bound=0.0)
    with pytest.raises(ValueError, match="already moving"):
        Moving(Moving(Sphere([0.0, 0.0], 0.1)))
    with pytest.raises(ValueError, match="wrap the result in Moving"):
        Union([Moving(Sphere([0.0, 0.0], 0.1)), Sphere([1.0, 0.0], 0.1)])


def test_a_handler_in_another_time_unit_shapes_as_one_in_seconds():
    """A streaming policy's flow time: velocities per unit T s, steps in units; the same motion as in seconds."""
    obstacle = Moving(Sphere([0.0, 0.0], 0.3))
    obstacle.update(position=[0.5, 0.0], velocity=[-0.4, 0.1])
    x, v = torch.tensor([[0.0, 0.05]], dtype=F64), torch.tensor([[0.3, 0.0]], dtype=F64)
    seconds = CASF([obstacle], schedule="barrier", velocity_limits=0.5)
    flow = CASF([obstacle], schedule="barrier", velocity_limits=0.5)
    flow.time_unit = 0.75
    assert torch.allclose(flow(x, 0.75 * v), 0.75 * seconds(x, v))
    x_s, h_s = seconds.euler_step(x, v, 0.1)
    obstacle.update(position=[0.5, 0.0], velocity=[-0.4, 0.1])
    x_f, h_f = flow.euler_step(x, 0.75 * v, 0.1 / 0.75)
    assert torch.allclose(x_s, x_f) and torch.allclose(h_s, 0.75 * h_f)


def test_the_arm_gives_way_to_a_sphere_coming_at_its_hand_by_mujoco_distance():
    """A still Panda, a sphere of 8 cm coming at the hand at 0.5 m/s: the arm moves away within its joint speed limits
    and MuJoCo's distance between the arm's collision meshes and the sphere stays positive; without giving way
    (the static-world barrier) it is hit."""
    from casf import Robot
    from casf.robots.scene import MujocoScene

    robot = Robot.load("panda")
    for give_way in (True, False):
        q = robot.home[None].clone()
        target = robot.body_points(q)[0, -5]
        direction = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
        obstacle = Moving(Sphere([0.0, 0.0, 0.0], 0.08))
        shaper = PullbackCASF(robot, [obstacle], schedule="barrier", margin=0.01)
        worst, speeds = float("inf"), []
        for i in range(60):
            centre = target + (0.35 - 0.5 * 0.02 * i) * direction
            obstacle.update(position=centre, velocity=-0.5 * direction if give_way else torch.zeros(3, dtype=F64))
            q_next = handler_euler(lambda a, t: torch.zeros_like(a), shaper, q, 0.0, 0.02, max_substeps=10)
            speeds.append(((q_next - q) / 0.02).abs()[0])
            q = q_next
            spec = [{"type": "sphere", "center": (centre - 0.5 * 0.02 * direction).tolist(), "radius": 0.08}]
            worst = min(worst, float(MujocoScene(robot, spec).clearance(q.numpy())[0]))
        if give_way:
            assert worst > 0.0 and (torch.stack(speeds) <= robot.velocity_limits * (1 + 1e-9)).all()
        else:
            assert worst < -0.01


def test_velocity_limits_of_the_built_in_robots_are_the_data_sheets():
    from casf import Robot

    assert Robot.load("panda").velocity_limits.tolist() == [2.175] * 4 + [2.61] * 3
    assert np.allclose(Robot.load("ur5e").velocity_limits.numpy(), np.pi)
    assert Robot.load("panda", velocity_limits=1.0).velocity_limits.tolist() == [1.0] * 7


@given(st.integers(0, 2**31 - 1))
@settings(max_examples=20, deadline=None)
def test_a_stack_merges_moving_primitives_where_they_are_and_moves_them_as_each_alone(seed):
    """Moving primitives of one class with one state each are evaluated merged, posed where they are: the distances,
    normals and motion equal each field's own (the general path), in float32 too."""
    g = torch.Generator().manual_seed(seed)
    fields = [Moving(Sphere([0.1, 0.0, 0.0], 0.2)), Box([0.5, 0.0, 0.2], [0.1, 0.2, 0.1]), Moving(Box([0.0, 0.1, 0.0], [0.2, 0.1, 0.3])),
              Sphere([0.0, 0.5, 0.0], 0.1), Moving(Capsule([0.0, 0.0, -0.2], [0.0, 0.0, 0.2], 0.1))]
    for f in fields:
        if f.moves:
            f.update(position=torch.randn(3, generator=g, dtype=F64), velocity=torch.randn(3, generator=g, dtype=F64),
                     rotation=rotation(torch.randn(3, generator=g)), angular_velocity=torch.randn(3, generator=g, dtype=F64))
    stack = FieldStack(fields)
    assert len(stack.fields) == 3  # spheres, boxes, the capsule
    x = torch.randn(3, 40, generator=g, dtype=F64)
    for dtype in (F64, torch.float32):
        d, n, motion = stack.evaluate_t(x.to(dtype), 0.05)
        alone = [f.evaluate_t(x, 0.05) if f.moves else (*FieldStack([f]).transposed(x), None) for f in fields]
        assert torch.allclose(d.double(), torch.cat([a[0] for a in alone]), atol=1e-5)
        assert torch.allclose(n.double(), torch.cat([a[1] for a in alone]), atol=1e-4)
        for name in ("drift", "speed", "spin", "sweep"):
            own = torch.cat([getattr(a[2], name) if a[2] is not None else torch.zeros_like(a[0]) for a in alone])
            assert torch.allclose(getattr(motion, name).double(), own, atol=1e-4), name
