"""Baselines: the CBF-QP satisfies every constraint and is optimal; projection removes inward motion."""

import numpy as np
import pytest
import qpsolvers
import torch
from hypothesis import given
from hypothesis import strategies as st

from casf import CBFQP, HalfSpace, HardProjection, InsideBox, NoShaping, Sphere
from casf.baselines import solve_halfspace_qp

F64 = torch.float64


def random_scene(seed: int, dim: int, k: int):
    g = torch.Generator().manual_seed(seed)
    spheres = Sphere(torch.randn(k, dim, generator=g, dtype=F64), 0.2 + 0.3 * torch.rand(k, generator=g, dtype=F64))
    x = torch.randn(200, dim, generator=g, dtype=F64) * 1.5
    v = torch.randn(200, dim, generator=g, dtype=F64) * 2.0
    return spheres, x, v


@given(st.integers(0, 10_000), st.sampled_from([2, 3, 7]), st.integers(1, 6), st.floats(0.5, 20.0))
def test_cbf_satisfies_every_constraint_and_matches_the_solver(seed, dim, k, gamma):
    spheres, x, v = random_scene(seed, dim, k)
    fast = CBFQP(spheres, gamma=gamma)
    u = fast(x, v)
    d, n = spheres.components(x)
    feasible = (d < 0).sum(-1) < 2  # inside at most one sphere: the hard QP has a solution
    assert ((n @ u.unsqueeze(-1)).squeeze(-1) >= -gamma * d - 1e-7)[feasible].all()
    assert (fast.last_slack.amax(-1)[feasible] <= 1e-9).all()  # slack only where the hard QP is infeasible
    slow = CBFQP(spheres, gamma=gamma, solver="quadprog", closed_form=False)(x, v)
    assert torch.allclose(u, slow, atol=1e-6)


def test_cbf_closed_form_for_one_constraint():
    sphere = Sphere([0.0, 0.0], 0.5)
    x, v = torch.tensor([[-1.0, 0.0]], dtype=F64), torch.tensor([[3.0, 1.0]], dtype=F64)
    u = CBFQP(sphere, gamma=2.0)(x, v)  # n = (−1, 0), d = 0.5: −u_x >= −1 -> u_x <= 1
    assert torch.allclose(u, torch.tensor([[1.0, 1.0]], dtype=F64))


# Two walls through the origin at 45° to each other: u_x >= 0 and u_x + u_y >= 0. From v = (−1, −2) the joint
# optimum is (0.5, −0.5) (only the second binds at the optimum); one wall after the other gives (0, −2), then (1, −1).
OBLIQUE_WALLS = [HalfSpace([1.0, 0.0], 0.0), HalfSpace([1.0, 1.0], 0.0)]
OBLIQUE_PUSH = torch.tensor([[-1.0, -2.0]], dtype=F64)


def test_cbf_with_two_binding_constraints_uses_the_solver(monkeypatch):
    calls = []
    solve = qpsolvers.solve_qp
    monkeypatch.setattr(qpsolvers, "solve_qp", lambda *a, **k: calls.append(k.get("solver")) or solve(*a, **k))
    x = torch.zeros(1, 2, dtype=F64)
    u = CBFQP(OBLIQUE_WALLS, gamma=1.0)(x, OBLIQUE_PUSH)  # both rows at d = 0: n_k·u >= 0
    assert torch.allclose(u, torch.tensor([[0.5, -0.5]], dtype=F64), atol=1e-9)
    assert calls == ["daqp"]  # two active rows: not the single-row closed form
    normals = np.array([[1.0, 0.0], [1.0, 1.0]]) / np.array([[1.0], [np.sqrt(2.0)]])
    expected = solve(np.eye(2), -OBLIQUE_PUSH[0].numpy(), -normals, np.zeros(2), solver="quadprog")
    assert np.allclose(u[0].numpy(), expected)


@given(st.integers(0, 10_000), st.sampled_from([2, 3]), st.integers(1, 5), st.floats(0.0, 0.5))
def test_projection_leaves_no_inward_component_on_active_constraints(seed, dim, k, margin):
    spheres, x, v = random_scene(seed, dim, k)
    u = HardProjection(spheres, margin=margin)(x, v)
    d, n = spheres.components(x)
    inward = (n @ u.unsqueeze(-1)).squeeze(-1)
    active = d <= margin
    assert (inward[active] >= -1e-9).all()
    untouched = ~active.any(-1)
    assert torch.equal(u[untouched], v[untouched])
    # optimal: the same point another solver finds for every sample
    reference = solve_halfspace_qp(v, n, torch.zeros_like(d), active, "quadprog", fast_path=False)
    assert torch.allclose(u, reference, atol=1e-6)


def test_projection_corner_is_handled_jointly():
    walls = InsideBox([0.0, 0.0], [1.0, 1.0])
    x = torch.tensor([[0.0, 0.0]], dtype=F64)
    v = torch.tensor([[-1.0, 0.5]], dtype=F64)  # presses into x = 0, leaves y = 0
    assert torch.allclose(HardProjection(walls)(x, v), torch.tensor([[0.0, 0.5]], dtype=F64))
    v = torch.tensor([[-1.0, -1.0]], dtype=F64)
    assert torch.allclose(HardProjection(walls)(x, v), torch.zeros(1, 2, dtype=F64), atol=1e-9)
    # oblique walls: the joint projection, not one wall after the other ((1, −1))
    u = HardProjection(OBLIQUE_WALLS)(torch.zeros(1, 2, dtype=F64), OBLIQUE_PUSH)
    assert torch.allclose(u, torch.tensor([[0.5, -0.5]], dtype=F64), atol=1e-9)


def test_no_shaping_is_the_identity_and_checks_input():
    x, v = torch.randn(4, 3), torch.randn(4, 3)
    assert torch.equal(NoShaping()(x, v), v)
    with pytest.raises(ValueError, match="same shape"):
        NoShaping()(x, v[:2])
    with pytest.raises(ValueError, match="non-finite"):
        NoShaping()(x, v * float("nan"))


def test_unknown_solver_and_bad_parameters():
    with pytest.raises(ValueError, match="not installed; available"):
        CBFQP(Sphere([0.0, 0.0], 0.5), solver="nonexistent")
    with pytest.raises(ValueError, match="gamma must be > 0"):
        CBFQP(Sphere([0.0, 0.0], 0.5), gamma=0.0)
    with pytest.raises(ValueError, match="margin must be a finite number >= 0"):
        HardProjection(Sphere([0.0, 0.0], 0.5), margin=-1.0)


def test_shaping_figure_has_a_panel_per_method(tmp_path, monkeypatch):
    import casf.plots.shaping_figure as shaping_figure
    from casf.plots.shaping_figure import plot_shaping

    figures = []
    save = shaping_figure.save_figure
    monkeypatch.setattr(shaping_figure, "save_figure", lambda fig, out, dpi: figures.append(fig) or save(fig, out, dpi))
    out = plot_shaping(tmp_path / "shaping.png", methods=("none", "cbf", "casf-barrier"), resolution=15)
    assert out.is_file() and out.stat().st_size > 10_000
    panels = [ax for ax in figures[0].axes if ax.get_visible() and ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["none", "cbf", "casf-barrier"]
    assert all(len(ax.lines) >= 5 for ax in panels)  # the five rollouts in every panel


def test_cbf_inside_two_opposing_obstacles_relaxes_instead_of_raising():
    """Both rows ask to leave an obstacle at once along opposite normals: infeasible, so the slack takes it."""
    spheres = Sphere(torch.tensor([[-0.2, 0.0], [0.2, 0.0]], dtype=F64), torch.tensor([0.3, 0.3], dtype=F64))
    x = torch.tensor([[0.0, 0.0], [0.0, 0.1], [2.0, 2.0]], dtype=F64)
    v = torch.tensor([[1.0, 0.0], [0.0, 0.0], [1.0, 0.0]], dtype=F64)
    cbf = CBFQP(spheres, gamma=5.0)
    u = cbf(x, v)
    assert torch.isfinite(u).all()
    assert cbf.last_slack.shape == (3, 2)
    assert (cbf.last_slack[0] > 0).all() and torch.allclose(cbf.last_slack[0], cbf.last_slack[0].flip(0), atol=1e-3)
    assert (cbf.last_slack[1:] == 0).all()  # inside both but both can be left upwards; far away: nothing relaxed
    assert cbf.relaxed_samples == 1
    # the relaxed optimum: the violation is shared evenly, and the velocity along the free axis is kept
    assert abs(u[0, 0].item()) < 1e-3
    cbf.reset_stats()
    assert cbf.last_slack is None and cbf.relaxed_samples == 0
    assert torch.equal(HardProjection(spheres)(x[:1], v[:1]), torch.zeros(1, 2, dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_constraint_takes_the_closed_form_in_either_precision(dtype, monkeypatch):
    """K = 1 never needs the solver, and a correction's float32 rounding (~1e−7 of its terms) is not a relaxation."""
    import casf.qp as qp

    def no_solver(*args):
        raise AssertionError("one constraint went to the per-sample solver")

    monkeypatch.setattr(qp, "_solve_each", no_solver)
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(1000, 2, generator=g, dtype=dtype) - 0.5) * 3
    x = x[x.norm(dim=-1) > 0.31][:500]
    v = -3 * x + 0.3 * torch.randn(x.shape, generator=g, dtype=dtype)
    for handler in (CBFQP([Sphere([0.0, 0.0], 0.3)], gamma=5.0), HardProjection([Sphere([0.0, 0.0], 0.3)], margin=0.5)):
        u = handler(x, v)
        assert u.dtype == dtype and handler.relaxed_samples == 0
