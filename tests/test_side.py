"""CASF's side="plan": a blocked flow goes round on the side where the nominal plan leaves the constraint."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from casf import CASF, ConstraintHandler, Sphere
from casf.integrators import handler_euler
from casf.policy import SFPConfig
from casf.policy.controller import FlowController
from casf.shaping.side import plan_exits

RADIUS = 0.5


def circle():
    return Sphere(torch.zeros(2, dtype=torch.float64), RADIUS)


def under_plan(batch: int = 1, points: int = 61) -> torch.Tensor:
    """(B, P, 2): from (−1.2, 0) through the circle's lower half (y = −0.4 at x = 0) and out low on its right."""
    x = torch.linspace(-1.2, 1.2, points, dtype=torch.float64)
    path = torch.stack([x, -0.4 * torch.sin(math.pi * (x + 1.2) / 2.4)], dim=-1)
    return path.expand(batch, points, 2)


def test_the_exit_is_the_first_point_after_the_plan_last_leaves_a_row():
    d = torch.tensor([[1.0, -1.0, -1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0, 5.0], [1.0, 1.0, -1.0, 1.0, -1.0]])[:, :, None]  # (R, P, B)
    plan = torch.arange(10.0).reshape(5, 2, 1)  # (P, D, B): point p is (2p, 2p + 1)
    exits = plan_exits(d, plan)
    assert exits.crosses[:, 0].tolist() == [True, False, True]
    assert exits.points[0, :, 0].tolist() == [6.0, 7.0]  # left at p = 3
    assert exits.points[2, :, 0].tolist() == [8.0, 9.0]  # ends inside: its last point


@pytest.mark.parametrize("side", ["flow", "plan"])
def test_a_flow_tilted_over_the_top_goes_round_underneath_where_the_plan_does(side):
    """v = (1, 0.2) into a circle: by itself the barrier slides up and over; with the plan that leaves low it goes
    under, never entering (judged by the exact distance)."""
    handler = CASF(circle(), kappa=20.0, schedule="barrier", beta=-0.3, side=side)
    starts = torch.tensor([[-1.2, 0.0], [-1.2, -0.05], [-1.2, 0.05]], dtype=torch.float64)
    shaper = handler.with_plan(under_plan(len(starts)))
    v = torch.tensor([1.0, 0.2], dtype=torch.float64)
    x, lowest, highest, closest = starts, starts[:, 1].clone(), starts[:, 1].clone(), torch.full((3,), math.inf, dtype=torch.float64)
    for _ in range(400):
        x = handler_euler(lambda a, t: v.expand_as(a), shaper, x, 0.0, 0.01)
        closest = torch.minimum(closest, x.norm(dim=-1) - RADIUS)
        beside = x[:, 0].abs() < 0.05  # passing the centre
        lowest = torch.where(beside, torch.minimum(lowest, x[:, 1]), lowest)
        highest = torch.where(beside, torch.maximum(highest, x[:, 1]), highest)
    assert bool((closest >= 0.0).all()) and bool((x[:, 0] > 1.0).all())  # outside throughout, and past it
    if side == "plan":
        assert bool((lowest < -RADIUS).all()), lowest
    else:
        assert bool((highest > RADIUS).all()), highest


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10**6))
def test_turning_keeps_the_approach_and_changes_the_velocity_by_at_most_the_influence(seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(64, 2, generator=g, dtype=torch.float64)
    x = x / x.norm(dim=-1, keepdim=True) * (RADIUS + 0.4 * torch.rand(64, 1, generator=g, dtype=torch.float64))
    v = torch.randn(64, 2, generator=g, dtype=torch.float64)
    plain = CASF(circle(), kappa=20.0, schedule="barrier", beta=-0.3)
    turned = CASF(circle(), kappa=20.0, schedule="barrier", beta=-0.3, side="plan").with_plan(under_plan(64))
    u, w = plain(x, v), turned(x, v)
    n = x / x.norm(dim=-1, keepdim=True)
    assert torch.allclose((w * n).sum(-1), (u * n).sum(-1), atol=1e-12)  # the approach to the circle is the metric's
    assert bool((w.norm(dim=-1) <= torch.maximum(u.norm(dim=-1), v.norm(dim=-1)) + 1e-12).all())
    influence = torch.exp(-20.0 * (x.norm(dim=-1) - RADIUS) ** 2)  # each change is at most this fraction of a speed:
    bound = influence * (3.0 * u.norm(dim=-1) + v.norm(dim=-1))  # the mirror 2 w |u·t|, then w (σ − u′·t) <= w (‖v‖ + ‖u‖)
    assert bool(((w - u).norm(dim=-1) <= bound + 1e-12).all())


def test_a_plan_that_misses_the_constraint_and_no_plan_change_nothing():
    x = torch.tensor([[-0.55, 0.02], [0.0, 0.6]], dtype=torch.float64)
    v = torch.tensor([[1.0, 0.1], [0.3, -1.0]], dtype=torch.float64)
    plain = CASF(circle(), schedule="barrier")
    side = CASF(circle(), schedule="barrier", side="plan")
    missing = torch.stack([torch.linspace(-2, 2, 9, dtype=torch.float64), torch.full((9,), 1.0, dtype=torch.float64)], -1)
    assert torch.equal(side(x, v), plain(x, v))  # no plan given: the flow's own side
    assert torch.equal(side.with_plan(missing.expand(2, 9, 2))(x, v), plain(x, v))
    assert plain.with_plan(under_plan(2)) is plain  # side="flow" ignores plans


def test_a_flow_that_already_heads_for_the_exit_or_departs_is_the_flows_own():
    """Beside the circle, moving down and right, where the plan leaves low, or away from the circle: the gates are shut,
    nothing is turned; moving up and right, into it and away from the exit, the velocity is turned."""
    x = torch.tensor([[-0.52, -0.05], [-0.6, -0.1]], dtype=torch.float64)
    v = torch.tensor([[1.0, -0.5], [0.8, -0.6]], dtype=torch.float64)
    plain = CASF(circle(), schedule="barrier", beta=-0.3)
    side = CASF(circle(), schedule="barrier", beta=-0.3, side="plan").with_plan(under_plan(2))
    assert torch.equal(side(x, v), plain(x, v))
    assert torch.equal(side(x, -v), plain(x, -v))  # nor where it departs from the circle
    assert not torch.equal(side(x, v * torch.tensor([1.0, -1.0])), plain(x, v * torch.tensor([1.0, -1.0])))  # up: turned


class _Tilted(FlowController):
    """v(a, t | h) = (1, 0.2) everywhere."""

    def __init__(self):
        super().__init__(SFPConfig(obs_dim=2, action_dim=2, obs_horizon=2, pred_horizon=16, action_horizon=8, steps_per_action=2))

    def plan_velocity(self, obs):
        return lambda a, t: torch.tensor([1.0, 0.2], dtype=a.dtype).expand_as(a)


class _Recorder(ConstraintHandler):
    def __init__(self):
        super().__init__(None)
        self.plans = []

    @property
    def wants_plan(self):
        return True

    def with_plan(self, plan):
        self.plans.append(plan)
        return self

    def _shape(self, x, v):
        return v


def test_the_policy_passes_each_plan_its_nominal_path_over_the_whole_flow_time():
    policy, recorder = _Tilted(), _Recorder()
    start = torch.tensor([[0.0, 0.0], [1.0, -1.0]], dtype=torch.float64)
    obs = torch.zeros(2, 2, 2, dtype=torch.float64)
    policy.predict(obs, start, recorder)
    (plan,) = recorder.plans
    assert plan.shape == (2, 15 * 2 + 1, 2)  # (T_p − 1) actions of 2 Euler steps each, and the start
    assert torch.allclose(plan[:, 0], start) and torch.allclose(plan[:, -1], start + torch.tensor([1.0, 0.2], dtype=torch.float64))


def test_bad_side_settings_are_errors():
    with pytest.raises(ValueError, match="side must be one of \\('flow', 'plan'\\), got 'left'"):
        CASF(circle(), side="left")
    handler = CASF(circle(), schedule="barrier", side="plan")
    with pytest.raises(ValueError, match="plan must have shape \\(B, P, 2\\), got \\(5, 2\\)"):
        handler.with_plan(torch.zeros(5, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="plan has a non-finite entry nan at index \\(0, 0, 0\\)"):
        handler.with_plan(torch.full((1, 3, 2), math.nan, dtype=torch.float64))
    with pytest.raises(ValueError, match="given a plan for 2 samples, and is asked about 3"):
        handler.with_plan(under_plan(2))(torch.zeros(3, 2, dtype=torch.float64) + 0.9, torch.ones(3, 2, dtype=torch.float64))
