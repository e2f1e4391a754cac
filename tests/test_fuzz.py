"""Degenerate but legal input: every public field and handler returns finite values of the right kind, never raises.

States at obstacle centres, on boundaries, inside one, two and three overlapping obstacles, on a
capsule's segment, on a box face, at ±1e6; velocities zero, random, huge and inward; D = 2, 3, 7;
float32 and float64; batch shapes (N, D), (1, D), (2, M, D). Anything but finite output of the
right shape, dtype and device fails (bad input is covered by the ValueError tests beside each module).
The joint-space handlers get the same treatment on a Panda: at, and beyond, its joint limits, with
the elbow inside an obstacle.
"""

import functools
import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from casf import (
    CASF,
    CBFQP,
    Box,
    Capsule,
    Cylinder,
    HalfSpace,
    HardProjection,
    InsideBox,
    Intersection,
    JointLimits,
    Negation,
    NeuralSDF,
    NoShaping,
    Polygon,
    Sphere,
    Union,
)

FUZZ = settings(max_examples=120, deadline=None, derandomize=True)


def make_fields(dim: int) -> dict:
    """Every public field type, including degenerate members (a sphere of radius 0), in D dimensions."""
    e0, e1 = torch.eye(dim, dtype=torch.float64)[0], torch.eye(dim, dtype=torch.float64)[1]
    fields = {
        "spheres": Sphere(torch.stack([0 * e0, 0.2 * e0, 0.2 * e1]), [0.5, 0.5, 0.5]),  # three overlapping
        "point": Sphere(0 * e0, 0.0),
        "box": Box(0 * e0, torch.full((dim,), 0.3)),
        "cylinder": Cylinder(0 * e0, e1, 0.3, 0.4),
        "capsule": Capsule(-0.5 * e0, 0.5 * e0, 0.2),
        "thin-capsule": Capsule(-0.5 * e0, 0.5 * e0, 0.0),
        "halfspace": HalfSpace(e1, 0.0),
        "bounds": InsideBox(torch.full((dim,), -1.0), torch.full((dim,), 1.0)),
        "joints": JointLimits(torch.full((dim,), -2.0), torch.full((dim,), 2.0)),
        "union": Union([Sphere(0 * e0, 0.4), Box(0.3 * e0, torch.full((dim,), 0.2))]),
        "smooth-union": Union([Sphere(0 * e0, 0.4), Sphere(0.3 * e0, 0.4)], smoothness=0.05),
        "intersection": Intersection([Sphere(0 * e0, 0.5), Sphere(0.2 * e0, 0.5)]),
        "negation": Negation(Sphere(0 * e0, 1.5)),
        "neural": NeuralSDF(dim, hidden=16, depth=2),
    }
    if dim == 2:
        fields["polygon"] = Polygon([[-0.5, -0.4], [0.5, -0.4], [0.5, 0.4], [0.25, 0.4], [0.25, -0.15], [-0.25, -0.15],
                                     [-0.25, 0.4], [-0.5, 0.4]])
    return fields


def make_handlers(dim: int) -> dict:
    """Every public handler over overlapping spheres, a box, a capsule, workspace bounds and a half-space."""
    f = make_fields(dim)
    scene = [f["spheres"], f["point"], f["box"], f["thin-capsule"], f["bounds"], f["halfspace"]]
    return {
        "none": NoShaping(),
        "projection": HardProjection(scene, margin=0.05),
        "cbf": CBFQP(scene, gamma=5.0),
        "cbf-solver": CBFQP(scene, gamma=5.0, closed_form=False),
        "casf": CASF(scene, schedule="paper"),
        "casf-barrier": CASF(scene, schedule="barrier"),
        "casf-barrier-margin": CASF(scene, schedule="barrier", margin=1e-9, beta=-0.9),
        "casf-directional": CASF(scene, schedule="barrier", directional=True),
        "casf-nonconvex": CASF([f["negation"], f["smooth-union"], f["neural"]], schedule="barrier"),
    }


STATES = ("centre", "boundary", "inside-two", "inside-three", "on-segment", "box-face", "far", "random")
VELOCITIES = ("zero", "random", "huge", "inward", "tiny")


@st.composite
def cases(draw):
    dim = draw(st.sampled_from([2, 3, 7]))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    batch = draw(st.sampled_from([(5,), (1,), (2, 3)]))
    state = draw(st.sampled_from(STATES))
    velocity = draw(st.sampled_from(VELOCITIES))
    seed = draw(st.integers(0, 2**16))
    g = torch.Generator().manual_seed(seed)
    n = math.prod(batch)
    e0, e1 = torch.eye(dim, dtype=torch.float64)[0], torch.eye(dim, dtype=torch.float64)[1]
    noise = torch.randn(n, dim, generator=g, dtype=torch.float64)
    x = {
        "centre": torch.zeros(n, dim, dtype=torch.float64),
        "boundary": 0.5 * torch.nn.functional.normalize(noise, dim=-1),
        "inside-two": 0.1 * e0 + 0.01 * noise,
        "inside-three": 0.1 * e0 + 0.1 * e1 + 0.01 * noise,
        "on-segment": torch.linspace(-0.5, 0.5, n, dtype=torch.float64)[:, None] * e0,
        "box-face": 0.3 * e0 + 0.3 * (noise.clamp(-1, 1) * (1 - e0)),
        "far": 1e6 * torch.sign(noise),
        "random": 2.0 * noise,
    }[state]
    v = {
        "zero": torch.zeros(n, dim, dtype=torch.float64),
        "random": torch.randn(n, dim, generator=g, dtype=torch.float64),
        "huge": 1e6 * torch.randn(n, dim, generator=g, dtype=torch.float64),
        "inward": -x - 1e-3 * e0,
        "tiny": 1e-30 * torch.randn(n, dim, generator=g, dtype=torch.float64),
    }[velocity]
    return dim, x.to(dtype).reshape(*batch, dim), v.to(dtype).reshape(*batch, dim)


def assert_finite_like(out: torch.Tensor, like: torch.Tensor, shape, what: str) -> None:
    assert out.shape == shape, f"{what}: shape {tuple(out.shape)}, expected {tuple(shape)}"
    assert out.dtype == like.dtype and out.device == like.device, f"{what}: {out.dtype}/{out.device}"
    assert torch.isfinite(out).all(), f"{what}: non-finite {out}"


@FUZZ
@given(cases())
def test_every_field_is_finite_on_degenerate_input(case):
    dim, x, _ = case
    for name, field in make_fields(dim).items():
        d, g = field.distance_and_gradient(x)
        assert_finite_like(d, x, x.shape[:-1], f"{name} distance")
        assert_finite_like(g, x, x.shape, f"{name} gradient")
        dk, gk = field.components(x)
        assert_finite_like(dk, x, (*x.shape[:-1], field.num_components), f"{name} components")
        assert_finite_like(gk, x, (*x.shape[:-1], field.num_components, dim), f"{name} component gradients")


@FUZZ
@given(cases())
def test_every_handler_is_finite_on_degenerate_input(case):
    dim, x, v = case
    for name, handler in make_handlers(dim).items():
        assert_finite_like(handler(x, v), x, x.shape, name)


@FUZZ
@given(cases(), st.sampled_from([0.0, 1e-3, 0.05]))
def test_safe_steps_are_defined_on_degenerate_input(case, dt):
    """max_euler_step is never NaN (0 or +inf where documented); euler_step moves finitely by h in [0, dt]."""
    dim, x, v = case
    for name, handler in make_handlers(dim).items():
        if isinstance(handler, CASF):
            bound = handler.max_euler_step(x, v)
            assert bound.shape == x.shape[:-1] and not torch.isnan(bound).any() and (bound >= 0).all(), name
        x_next, h = handler.euler_step(x, v, dt)
        assert_finite_like(x_next, x, x.shape, f"{name} euler_step")
        assert_finite_like(h, x, x.shape[:-1], f"{name} step length")
        assert ((h >= 0) & (h <= dt)).all(), name


@FUZZ
@given(cases())
def test_each_sample_is_shaped_as_it_would_be_alone(case):
    """A sample's shaped velocity does not depend on what else is in its batch, on degenerate states too (inside two
    and three obstacles, where several constraints are blocked at once and a solve can be singular; the blocked rows
    beyond the exact route's two had left the answer to rounding: 0.1 apart between batch 1 and batch 5)."""
    dim, x, v = case
    x, v = x.double().reshape(-1, dim), v.double().reshape(-1, dim)
    scale = 1e-6 * (1.0 + v.abs().amax())  # a stiff row left in B (g < 1/√eps) costs ~g·eps of the answer: rounding, not route
    for name, handler in make_handlers(dim).items():
        if name.startswith("casf") and name != "casf-nonconvex":  # not the float32 network
            together = handler(x, v)
            alone = torch.cat([handler(x[i:i + 1], v[i:i + 1]) for i in range(len(x))])
            assert torch.allclose(together, alone, rtol=0.0, atol=float(scale)), name


def tiny_policy():
    from casf.policy import SFPConfig, StreamingFlowPolicy

    config = SFPConfig(obs_dim=2, action_dim=2, pred_horizon=6, action_horizon=3, hidden=32, depth=1, time_embed=16, seed=3)
    policy = StreamingFlowPolicy(config)
    data = torch.rand(50, 2) * 2 - 1
    policy.fit_normalizers(data, data)
    return policy


POLICY = tiny_policy()
POLICY_HANDLERS = {k: v for k, v in make_handlers(2).items() if k != "cbf-solver"}


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.sampled_from(sorted(POLICY_HANDLERS)), st.sampled_from(["random", "far", "constant"]),
       st.sampled_from(["free", "centre", "boundary", "far"]), st.integers(0, 1000))
def test_policy_never_streams_a_non_finite_action(handler_name, obs_kind, start_kind, seed):
    g = torch.Generator().manual_seed(seed)
    obs = {"random": torch.randn(3, 2, 2, generator=g), "far": 1e4 * torch.randn(3, 2, 2, generator=g),
           "constant": torch.full((3, 2, 2), 0.5)}[obs_kind]
    start = {"free": torch.full((3, 2), 0.8), "centre": torch.zeros(3, 2), "boundary": torch.tensor([[0.5, 0.0]] * 3),
             "far": torch.full((3, 2), 1e4)}[start_kind]
    handler = POLICY_HANDLERS[handler_name]
    for action in POLICY.stream(obs, start, handler):
        assert_finite_like(action, start, start.shape, handler_name)
    POLICY.reset()
    for _ in range(4):
        assert_finite_like(POLICY.act(obs[:, -1], start, handler), start, start.shape, handler_name)


def test_a_nan_observation_is_a_value_error():
    import pytest

    obs, start = torch.zeros(1, 2, 2), torch.zeros(1, 2)
    bad = obs.clone()
    bad[0, 1, 0] = math.nan
    with pytest.raises(ValueError, match=r"obs has a non-finite entry nan at index \(0, 1, 0\)"):
        POLICY.stream(bad, start)
    POLICY.reset()
    with pytest.raises(ValueError, match="obs has a non-finite entry"):
        POLICY.act(bad[:, 1], start)
    with pytest.raises(ValueError, match="start has a non-finite entry"):
        POLICY.stream(obs, torch.full((1, 2), math.inf))


@functools.cache
def robot_handlers():
    """Every joint-space method over an obstacle the home pose's elbow is inside of, and one in free space."""
    from casf.methods import ROBOT_METHODS, make_handler
    from casf.robots import Robot

    robot = Robot.load("panda")
    elbow = robot.body_points(robot.home[None])[0, 50]
    fields = [Sphere(elbow.tolist(), 0.08), Box([0.5, 0.0, 0.3], [0.05, 0.05, 0.05])]
    handlers = {name: make_handler(name, fields, robot=robot) for name in ROBOT_METHODS}
    handlers["casf-directional, escape"] = make_handler("casf-directional", fields, robot=robot, escape=6.0)
    handlers["casf-barrier, escape, tracking"] = make_handler("casf-barrier", fields, robot=robot, escape=6.0, track=1.0)
    handlers["casf-directional, anticipated escape, tracking"] = make_handler("casf-directional", fields, robot=robot, escape=6.0,
                                                                             anticipate=0.6, track=1.0)
    return robot, handlers


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.sampled_from(["home", "at-limits", "beyond-limits", "random"]), st.sampled_from(VELOCITIES[:4]),
       st.sampled_from([torch.float32, torch.float64]), st.integers(0, 1000))
def test_joint_space_handlers_are_finite_on_degenerate_input(state, velocity, dtype, seed):
    robot, handlers = robot_handlers()
    g = torch.Generator().manual_seed(seed)
    lower, upper = robot.joint_limits.lower, robot.joint_limits.upper
    q = {"home": robot.home.expand(3, -1), "at-limits": torch.stack([lower, upper, lower]),
         "beyond-limits": torch.stack([lower - 0.5, upper + 0.5, robot.home]),
         "random": robot.home + torch.randn(3, robot.dof, generator=g, dtype=torch.float64)}[state]
    v = {"zero": torch.zeros(3, robot.dof, dtype=torch.float64), "random": torch.randn(3, robot.dof, generator=g, dtype=torch.float64),
         "huge": 1e6 * torch.randn(3, robot.dof, generator=g, dtype=torch.float64), "inward": robot.home - q}[velocity]
    q, v = q.to(dtype).contiguous(), v.to(dtype)
    for name, handler in handlers.items():
        assert_finite_like(handler(q, v), q, q.shape, name)
        q_next, h = handler.euler_step(q, v, 0.01)
        assert_finite_like(q_next, q, q.shape, f"{name} euler_step")
        assert ((h >= 0) & (h <= 0.01)).all(), name
        if hasattr(handler, "max_euler_step"):
            bound = handler.max_euler_step(q, v)
            assert not torch.isnan(bound).any() and (bound >= 0).all(), name
