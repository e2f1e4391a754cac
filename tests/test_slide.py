"""The barrier's slide: a step cut short goes on along the constraint that cut it, with the plain step's guarantee."""

from unittest import mock

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from casf import CASF, Box, HalfSpace, Sphere
from casf.integrators import handler_euler
from casf.shaping import steps
from casf.shaping.casf import STEP_FRACTION

F64 = torch.float64


def test_a_point_pressed_on_a_wall_slides_along_it_for_the_whole_step():
    """Pushed into the wall y >= 0 at 45°, the plain step stops short; the slide covers the whole Δt, moving along x
    as far as the shaped velocity's tangential part goes, and loses no more than θ of the clearance."""
    wall = HalfSpace([0.0, 1.0], 0.0)
    x = torch.tensor([[0.0, 0.01]], dtype=F64)
    v = torch.tensor([[10.0, -10.0]], dtype=F64)
    plain = CASF(wall, schedule="barrier", beta=0.0)
    sliding = CASF(wall, schedule="barrier", beta=0.0, slide=True)
    x_plain, h_plain = plain.euler_step(x, v, 0.1)
    x_slid, h_slid = sliding.euler_step(x, v, 0.1)
    shaped = plain(x, v)
    assert h_plain[0] < 0.05 and h_slid[0] == pytest.approx(0.1)
    assert x_slid[0, 0] == pytest.approx(0.1 * shaped[0, 0].item())  # the tangential part runs for the whole Δt
    assert x_slid[0, 1] == pytest.approx(x_plain[0, 1].item())  # the normal part only for the safe h
    assert x_slid[0, 1] >= (1 - STEP_FRACTION) * 0.01 - 1e-15
    assert x_slid[0, 0] > 2 * x_plain[0, 0]


def test_the_slide_changes_nothing_where_the_step_is_not_cut():
    sphere = Sphere([0.0, 0.0], 0.5)
    g = torch.Generator().manual_seed(1)
    x = torch.randn(500, 2, generator=g, dtype=F64) * 3.0
    x = x[sphere(x) > 0.5]
    v = torch.randn(x.shape, generator=g, dtype=F64) * 0.1
    a, ha = CASF(sphere, schedule="barrier").euler_step(x, v, 0.01)
    b, hb = CASF(sphere, schedule="barrier", slide=True).euler_step(x, v, 0.01)
    assert (ha == 0.01).all() and torch.equal(a, b) and torch.equal(ha, hb)


def test_pressed_into_a_corner_the_slide_runs_along_the_edge():
    """Pushed into the edge of x >= 0 and y >= 0 and along it: a slide along the first wall is stopped by the second;
    with both walls in its plane it covers the whole Δt along the edge, and neither wall loses more than θ."""
    walls = [HalfSpace([1.0, 0.0, 0.0], 0.0), HalfSpace([0.0, 1.0, 0.0], 0.0)]
    x = torch.tensor([[0.01, 0.02, 0.0]], dtype=F64)
    v = torch.tensor([[-10.0, -10.0, 5.0]], dtype=F64)
    plain = CASF(walls, schedule="barrier", beta=0.0)
    sliding = CASF(walls, schedule="barrier", beta=0.0, slide=True)
    _, h_cut = plain.euler_step(x, v, 0.1)
    with mock.patch.object(steps, "SLIDE_ROWS", 1):
        _, h_one = sliding.euler_step(x, v, 0.1)
    x_two, h_two = sliding.euler_step(x, v, 0.1)
    assert h_cut[0] < h_one[0] < 0.09 and h_two[0] == pytest.approx(0.1)
    assert x_two[0, 2] == pytest.approx(0.1 * plain(x, v)[0, 2].item())  # along the edge for the whole Δt
    assert (x_two[0, :2] >= (1 - STEP_FRACTION) * x[0, :2] - 1e-15).all()


def test_a_longer_slide_along_an_edge_does_not_win_by_dropping_the_motion():
    """Cut by x >= 0 while moving fast towards y >= 0 (still far) and slowly along z: the slide along the first wall
    goes far in y before the second wall stops it; the edge's slide would run the whole Δt but only along the slow z.
    The slide that goes furthest the way ṽ asks (s ‖ṽ′‖²) is kept: the one-row slide, exactly."""
    walls = [HalfSpace([1.0, 0.0, 0.0], 0.0), HalfSpace([0.0, 1.0, 0.0], 0.0)]
    x = torch.tensor([[0.01, 0.5, 0.0]], dtype=F64)
    v = torch.tensor([[-10.0, -10.0, 0.1]], dtype=F64)
    sliding = CASF(walls, schedule="barrier", beta=0.0, slide=True)
    with mock.patch.object(steps, "SLIDE_ROWS", 1):
        x_one, h_one = sliding.euler_step(x, v, 0.1)
    x_two, h_two = sliding.euler_step(x, v, 0.1)
    assert h_one[0] < 0.09 and torch.equal(x_two, x_one) and torch.equal(h_two, h_one)
    assert x_two[0, 1] < 0.1  # it went most of the way to the second wall


@pytest.mark.parametrize("weighted", [False, True])
def test_a_row_nearly_parallel_to_the_plane_does_not_join_it(weighted):
    """A second normal 0.01 rad from the first (sin² 1e-4 < SLIDE_PARALLEL) would leave the slide almost no direction
    and amplify rounding by 1e4: it changes nothing and is marked out of the plane (its Gram entry inf, so the
    slide bounds it by its own approach); at 0.1 rad (sin² 1e-2) it joins and u′ has no approach to either."""
    weight = torch.diag(torch.tensor([1.0, 4.0, 2.0], dtype=F64))[None] if weighted else None
    first = torch.tensor([[0.0], [1.0], [0.0]], dtype=F64)
    u = torch.tensor([[3.0], [-2.0], [1.0]], dtype=F64)
    for tilt, joins in ((0.01, False), (0.1, True)):
        tilted = torch.tensor([[0.0], [torch.cos(torch.tensor(tilt)).item()], [torch.sin(torch.tensor(tilt)).item()]], dtype=F64)
        basis = []
        along = steps.project_out(first, u, basis, weight)
        again = steps.project_out(tilted, along, basis, weight)
        assert bool(basis[1][2].isfinite().all()) == joins
        if joins:
            assert abs(float((tilted * again).sum())) < 1e-12 and abs(float((first * again).sum())) < 1e-12
        else:
            assert torch.equal(again, along)


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 7), st.integers(1, 3), st.integers(0, 2**31 - 1), st.booleans())
def test_project_out_is_the_closest_velocity_on_the_rows_tangent_plane(dim, m, seed, weighted):
    """Row by row, u′ equals u − W⁻¹N (NᵀW⁻¹N)⁻¹ Nᵀu: no approach to any row, the W-closest such velocity; a row
    parallel to one already out changes nothing."""
    m = min(m, dim - 1)
    g = torch.Generator().manual_seed(seed)
    normals = torch.nn.functional.normalize(torch.randn(4, m, dim, generator=g, dtype=F64), dim=-1)  # (B, m, D)
    u = torch.randn(4, dim, generator=g, dtype=F64)
    a = torch.randn(4, dim, dim, generator=g, dtype=F64)
    weight = a @ a.mT + 0.1 * torch.eye(dim, dtype=F64) if weighted else None
    w = weight if weighted else torch.eye(dim, dtype=F64).expand(4, dim, dim)
    basis, along = [], u.T
    for j in range(m):
        along = steps.project_out(normals[:, j].T, along, basis, weight)
    n = normals.mT  # (B, D, m)
    towards = torch.linalg.solve(w, n)
    expected = u - (towards @ torch.linalg.solve(n.mT @ towards, n.mT @ u[..., None]))[..., 0]
    assert torch.allclose(along.T, expected, atol=1e-9 * (1 + u.abs().max()))
    assert (n.mT @ along.T[..., None]).abs().max() < 1e-9 * (1 + u.abs().max())
    again = steps.project_out(normals[:, 0].T, along, basis, weight)
    assert torch.equal(again, along)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from([2, 3, 7]), st.integers(1, 6), st.integers(0, 2**31 - 1), st.floats(-0.8, 1.0), st.booleans(),
       st.integers(1, 3))
def test_a_slid_step_keeps_every_convex_constraint_as_the_plain_step_does(dim, k, seed, beta, directional, rows):
    """Random spheres and a half-space, fast pushes, slides along 1–3 rows: the slid step is at least the plain step's
    length, at most Δt, and every constraint keeps d⁺ >= (1 − θ) d (the plain step's guarantee)."""
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(k, dim, generator=g, dtype=F64)
    radii = 0.2 + 0.3 * torch.rand(k, generator=g, dtype=F64)
    normal = torch.nn.functional.normalize(torch.randn(dim, generator=g, dtype=F64), dim=0)
    fields = [Sphere(centres, radii), HalfSpace(normal.tolist(), -2.0)]
    x = torch.randn(256, dim, generator=g, dtype=F64) * 1.5
    plain = CASF(fields, schedule="barrier", beta=beta, directional=directional)
    d0 = plain.constraints(x)[0]
    keep = (d0 > 0.01).all(-1)
    x, d0 = x[keep], d0[keep]
    v = 20.0 * torch.randn(x.shape, generator=g, dtype=F64)
    _, h_plain = plain.euler_step(x, v, 0.1)
    with mock.patch.object(steps, "SLIDE_ROWS", rows):
        slid, h = CASF(fields, schedule="barrier", beta=beta, directional=directional, slide=True).euler_step(x, v, 0.1)
    assert (h >= h_plain).all() and (h <= 0.1 + 1e-15).all()
    assert (plain.constraints(slid)[0] >= (1 - STEP_FRACTION) * d0 - 1e-12).all()


def test_sliding_rollouts_stay_outside_and_advance_further_than_plain_ones():
    """500 rollouts spiralled fast (inward and sideways) into a sphere beside another sphere and a box, one Euler pass
    per step (a real-time budget): none enters with the slide, and they travel further round the sphere they press on
    (the plain barrier's cut steps leave the rest of their time unspent)."""
    g = torch.Generator().manual_seed(7)
    obstacles = [Sphere(torch.tensor([[0.0, 0.0], [1.2, 0.4]], dtype=F64), torch.tensor([0.5, 0.3], dtype=F64)),
                 Box([-0.6, 1.2], [0.3, 0.2])]
    angle = 2 * torch.pi * torch.rand(500, generator=g, dtype=F64)
    start = (0.52 + 0.2 * torch.rand(500, generator=g, dtype=F64))[:, None] * torch.stack([angle.cos(), angle.sin()], -1)
    start = start[(CASF(obstacles).constraints(start)[0] > 0.01).all(-1)]

    def spiral(a, t):
        inward = torch.nn.functional.normalize(-a, dim=-1)
        return 20.0 * torch.nn.functional.normalize(inward + 0.3 * torch.stack([-inward[:, 1], inward[:, 0]], -1), dim=-1)
    travelled = {}
    for slide in (False, True):
        shaper = CASF(obstacles, schedule="barrier", beta=0.0, margin=1e-9, slide=slide)
        x = start.clone()
        path = torch.zeros(len(x), dtype=F64)
        for _ in range(100):
            x_next = handler_euler(spiral, shaper, x, 0.0, 0.01, max_substeps=1)
            path += (x_next - x).norm(dim=-1)
            x = x_next
            assert (shaper.constraints(x)[0] > 0).all()
        travelled[slide] = path
    assert len(start) > 300
    assert travelled[True].mean() > 1.5 * travelled[False].mean(), (travelled[True].mean(), travelled[False].mean())


def test_a_weighted_slide_is_the_closest_tangent_velocity_in_its_metric():
    """With a metric W the slide's velocity has no approach to the binding wall and is W-closer to ṽ than the
    orthogonal tangent (the arm's W = J_eeᵀ J_ee + ε I: the hand moves least)."""
    weight = torch.diag(torch.tensor([1.0, 1.0, 100.0], dtype=F64))

    class Weighted(CASF):
        def _slide_weight_t(self, xt):
            return weight.expand(xt.shape[1], 3, 3)
    normal = torch.nn.functional.normalize(torch.tensor([1.0, 0.0, 1.0], dtype=F64), dim=0)
    wall = HalfSpace(normal.tolist(), 0.0)
    x = 0.01 * normal[None]
    v = torch.tensor([[-10.0, 3.0, -10.0]], dtype=F64)
    plain, weighted = (cls(wall, schedule="barrier", beta=0.0, slide=True) for cls in (CASF, Weighted))
    shaped = plain(x, v)[0]
    (x_p, h_p), (x_w, h_w) = plain.euler_step(x, v, 0.1), weighted.euler_step(x, v, 0.1)
    assert h_p[0] == pytest.approx(0.1) and h_w[0] == pytest.approx(0.1)
    _, h_cut = CASF(wall, schedule="barrier", beta=0.0).euler_step(x, v, 0.1)
    # both keep the wall's first-order loss to the cut step's: the slides have no approach
    for end in (x_p, x_w):
        assert float(end[0] @ normal) == pytest.approx(float(x[0] @ normal + h_cut[0] * shaped @ normal), rel=1e-9)
    s = 0.1 - h_cut[0]
    slid_p, slid_w = (x_p[0] - x[0] - h_cut[0] * shaped) / s, (x_w[0] - x[0] - h_cut[0] * shaped) / s

    def cost(u):
        return float((u - shaped) @ weight @ (u - shaped))
    assert cost(slid_w) < 0.5 * cost(slid_p)


def test_slide_needs_the_barrier_schedule():
    with pytest.raises(ValueError, match="needs schedule='barrier'"):
        CASF(Sphere([0.0, 0.0], 0.5), schedule="paper", slide=True)
