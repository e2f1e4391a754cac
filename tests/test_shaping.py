"""CASF shaping: metric properties, the Woodbury solve, directional gating and the barrier guarantee."""

import math

import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from casf import CASF, Box, HalfSpace, InsideBox, Sphere
from casf.shaping.linalg import solve_psd_entries

F64 = torch.float64


@st.composite
def scenes(draw, max_obstacles=6):
    """Random spheres in D dimensions, a CASF over them, and states outside every sphere."""
    dim = draw(st.sampled_from([2, 3, 7]))
    k = draw(st.integers(1, max_obstacles))
    seed = draw(st.integers(0, 2**31 - 1))
    g = torch.Generator().manual_seed(seed)
    centres = torch.randn(k, dim, generator=g, dtype=F64)
    radii = 0.2 + 0.3 * torch.rand(k, generator=g, dtype=F64)
    schedule = draw(st.sampled_from(["paper", "barrier"]))
    alpha = draw(st.floats(0.05, 30.0)) if schedule == "paper" else draw(st.floats(0.02, 1.0))
    beta = draw(st.floats(-0.8, 3.0))
    kappa = draw(st.floats(0.5, 50.0))
    directional = draw(st.booleans())
    shaper = CASF(Sphere(centres, radii), kappa=kappa, alpha=alpha, beta=beta, schedule=schedule, directional=directional)
    x = torch.randn(256, dim, generator=g, dtype=F64) * 1.5
    x = x[(torch.cdist(x, centres) - radii > 0.02).all(-1)]  # outside and off the boundary
    v = torch.randn(x.shape, generator=g, dtype=F64)
    return shaper, x, v


@given(scenes())
def test_metric_is_symmetric_positive_definite_and_solves(scene):
    shaper, x, v = scene
    u = shaper(x, v)
    m = shaper.metric(x, v)
    assert torch.allclose(m, m.mT)
    assert (torch.linalg.eigvalsh(m) > 0).all()
    residual = (m @ u.unsqueeze(-1)).squeeze(-1) - v
    assert residual.abs().max() <= 1e-8 * (1 + m.abs().amax((-2, -1)).max())


@given(scenes())
def test_metric_is_the_documented_sum_over_the_spheres(scene):
    """M = I + Σ_k w_k [max(α_k, β_k) n_k n_kᵀ + β_k (I − n_k n_kᵀ)], w = exp(−κ d²), α = α0 / d on the barrier,
    built here from the spheres' own distances and normals (where the tangent floor does not bind)."""
    shaper, x, _ = scene
    shaper.directional = False
    sphere = shaper.constraints.fields[0]
    d, g = sphere.components(x)  # (B, K), (B, K, D)
    w = torch.exp(-shaper.kappa * d * d)
    alpha = shaper.alpha / d if shaper.schedule == "barrier" else shaper.alpha.expand_as(d)
    beta = shaper.beta.expand_as(d)
    eye = torch.eye(x.shape[-1], dtype=F64)
    nn = g.unsqueeze(-1) * g.unsqueeze(-2)  # (B, K, D, D)
    expected = eye + (w[..., None, None] * (torch.maximum(alpha, beta)[..., None, None] * nn + beta[..., None, None] * (eye - nn))).sum(1)
    unfloored = 1 + (w * beta).sum(-1) > shaper.tangent_floor + 1e-9
    assert torch.allclose(shaper.metric(x)[unfloored], expected[unfloored], rtol=1e-9, atol=1e-12)


@given(scenes())
def test_matches_a_dense_solve(scene):
    shaper, x, v = scene
    m = shaper.metric(x, v)
    assert torch.allclose(shaper(x, v), torch.linalg.solve(m, v.unsqueeze(-1)).squeeze(-1), atol=1e-8)


@given(scenes())
def test_identity_far_from_constraints(scene):
    shaper, _, v = scene
    kappa = shaper.kappa.min().item()
    centres = shaper.constraints.fields[0].center
    far = centres.mean(0) + (centres.norm(dim=-1).max() + 1.0 + 5 / math.sqrt(kappa)) * torch.nn.functional.normalize(v, dim=-1)
    towards = -v  # heading back to the spheres: a directional gate is open, so only the distance makes it the identity
    assert torch.allclose(shaper(far, towards), towards, atol=1e-6)


@given(st.integers(0, 10_000), st.sampled_from(["paper", "barrier"]), st.floats(-0.8, 3.0))
def test_approach_speed_never_grows_with_one_constraint(seed, schedule, beta):
    g = torch.Generator().manual_seed(seed)
    sphere = Sphere([0.0, 0.0, 0.0], 0.5)
    shaper = CASF(sphere, kappa=5.0, beta=beta, schedule=schedule)
    x = torch.randn(512, 3, generator=g, dtype=F64)
    v = torch.randn(512, 3, generator=g, dtype=F64)
    d, n = sphere.distance_and_gradient(x)
    approach, shaped = (v * n).sum(-1), (shaper(x, v) * n).sum(-1)
    inward = approach < 0
    assert (shaped[inward].abs() <= approach[inward].abs() + 1e-12).all()
    assert (shaped * approach >= -1e-12).all()  # never reversed either
    w = torch.exp(-5.0 * d.clamp_min(0) ** 2)
    if schedule == "barrier":  # |ṽ·n| <= |v·n| d / (d + w α0) outside
        out = inward & (d > 0)
        bound = approach.abs() * d / (d + w * 0.1)
        assert (shaped[out].abs() <= bound[out] + 1e-12).all()
    # exactly: M n = (1 + w max(α(d), β)) n for one constraint (where the tangent floor 1 + wβ >= 0.25 does not bind)
    alpha = 0.1 / d if schedule == "barrier" else torch.full_like(d, 20.0)
    kept = (d > 0) & (1 + w * beta > 0.25 + 1e-9)
    expected = approach / (1 + w * torch.clamp_min(alpha, beta))
    assert torch.allclose(shaped[kept], expected[kept], rtol=1e-9, atol=1e-12)


@given(scenes())
def test_directional_mode_leaves_departing_velocity_unchanged(scene):
    shaper, x, _ = scene
    directional = CASF(shaper.constraints.fields[0], kappa=shaper.kappa, alpha=shaper.alpha, beta=shaper.beta,
                       schedule=shaper.schedule, directional=True)
    d, n = shaper.constraints(x)
    # a velocity that departs from or slides along every constraint: the normal of the nearest, minus inward parts
    v = n[torch.arange(len(x)), d.argmin(-1)]
    departing = ((n @ v.unsqueeze(-1)).squeeze(-1) >= 0).all(-1)
    assert torch.equal(directional(x[departing], v[departing]), v[departing])
    tangential = torch.stack([-v[:, 1], v[:, 0], *v[:, 2:].T], -1) if x.shape[-1] == 2 else None
    if tangential is not None and len(shaper.constraints.fields[0].radius) == 1:
        assert torch.allclose(directional(x, tangential), tangential)


@given(scenes(), st.floats(1.0, 4.0))
def test_restore_speed_gives_back_only_the_speed_the_shaping_took(scene, cap):
    """ṽ_c = ṽ · clamp(‖v‖/‖ṽ‖, 1, c): the shaped direction, never faster than v or c ṽ, unchanged where not slowed."""
    shaper, x, v = scene
    restored = CASF(shaper.constraints.fields[0], kappa=shaper.kappa, alpha=shaper.alpha, beta=shaper.beta,
                    schedule=shaper.schedule, directional=shaper.directional, restore_speed=cap)
    u, r = shaper(x, v), restored(x, v)
    speed, shaped, out = v.norm(dim=-1), u.norm(dim=-1), r.norm(dim=-1)
    torch.testing.assert_close(out, torch.minimum(torch.maximum(shaped, speed), cap * shaped), rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(r * shaped[:, None], u * out[:, None], rtol=1e-10, atol=1e-14)  # parallel to ṽ
    faster = shaped >= speed * (1 + 1e-12)  # (where ‖ṽ‖ = ‖v‖ to rounding the two norms may order either way)
    assert torch.equal(r[faster], u[faster])


@given(st.integers(0, 10_000), st.floats(1.0, 4.0))
def test_restored_speed_keeps_the_barrier_bound_times_the_cap(seed, cap):
    """One sphere, the barrier: |ṽ·n| <= c |v·n| d / (d + w α0) outside, and the approach is never reversed."""
    g = torch.Generator().manual_seed(seed)
    sphere = Sphere([0.0, 0.0, 0.0], 0.5)
    shaper = CASF(sphere, kappa=5.0, schedule="barrier", restore_speed=cap)
    x = torch.randn(512, 3, generator=g, dtype=F64)
    v = torch.randn(512, 3, generator=g, dtype=F64)
    d, n = sphere.distance_and_gradient(x)
    approach, shaped = (v * n).sum(-1), (shaper(x, v) * n).sum(-1)
    out = (approach < 0) & (d > 0)
    bound = cap * approach.abs() * d / (d + torch.exp(-5.0 * d.square()) * 0.1)
    assert (shaped[out].abs() <= bound[out] * (1 + 1e-12) + 1e-12).all()
    assert (shaped * approach >= -1e-12).all()


@given(st.sampled_from([(), (7,), (3, 5)]), st.integers(0, 1000), st.sampled_from([1, 2, 5]))
def test_batch_shapes_give_the_same_per_sample_answers(batch, seed, k):
    g = torch.Generator().manual_seed(seed)
    shaper = CASF(Sphere(torch.randn(k, 2, generator=g, dtype=F64), 0.3), schedule="barrier", directional=seed % 2 == 0)
    x = torch.randn(*batch, 2, generator=g, dtype=F64)
    v = torch.randn(*batch, 2, generator=g, dtype=F64)
    u = shaper(x, v)
    assert u.shape == x.shape
    if x.dim() > 1:
        each = torch.stack([shaper(a, b) for a, b in zip(x.reshape(-1, 2), v.reshape(-1, 2))])
    else:  # one unbatched sample against the same sample in a batch of one
        each = shaper(x[None], v[None])
    assert torch.allclose(u.reshape(-1, 2), each.reshape(-1, 2))


def test_float32_and_float64_agree():
    g = torch.Generator().manual_seed(0)
    fields = [Sphere(torch.randn(4, 3, generator=g, dtype=F64), 0.3), InsideBox([-3, -3, -3], [3, 3, 3])]
    x, v = torch.randn(1000, 3, generator=g, dtype=F64), torch.randn(1000, 3, generator=g, dtype=F64)
    for schedule in ("paper", "barrier"):
        shaper = CASF(fields, schedule=schedule)
        u64, u32 = shaper(x, v), shaper(x.float(), v.float())
        assert u32.dtype == torch.float32
        assert torch.allclose(u32.double(), u64, atol=1e-4, rtol=1e-4)


def test_inside_an_obstacle_the_result_is_finite_and_does_not_push_further_in():
    sphere = Sphere([0.0, 0.0], 1.0)
    x = torch.tensor([[0.5, 0.0], [0.0, -0.2], [0.0, 0.0]], dtype=F64)
    v = torch.tensor([[-1.0, 0.3], [0.0, 1.0], [1.0, 1.0]], dtype=F64)
    n = sphere.gradient(x)
    paper = CASF(sphere, schedule="paper")(x, v)
    assert torch.isfinite(paper).all()
    assert ((paper * n).sum(-1).abs() < 0.1 * (v * n).sum(-1).abs()).all()  # the paper's metric only attenuates the normal part
    u = CASF(sphere, schedule="barrier")(x, v)
    assert torch.isfinite(u).all()
    assert ((u * n).sum(-1).abs() <= 1e-12).all()  # blocked: no motion along the normal at all, in or out


def test_k_greater_than_d_exact_when_constraints_are_blocked():
    # a corner of a box one must stay inside, plus an obstacle touching it: 5 constraints in 2-D, 2 blocked
    fields = [InsideBox([0.0, 0.0], [4.0, 4.0]), Sphere([2.0, 2.0], 0.5)]
    shaper = CASF(fields, schedule="barrier")
    x = torch.tensor([[0.0, 0.0], [0.0, 1.0]], dtype=F64)
    v = torch.tensor([[-1.0, -2.0], [-1.0, 0.5]], dtype=F64)
    u = shaper(x, v)
    assert torch.allclose(u[0], torch.zeros(2, dtype=F64), atol=1e-14)  # both walls blocked
    # slides along the wall x = 0: the default β = −0.5 at full weight (w(0) = 1) halves M's tangential eigenvalue,
    # so the tangential 0.5 becomes 1; the next wall (y = 0, d = 1) weighs e^{−κ} = e^{−20}, a 4e−10 change
    assert abs(u[1, 0].item()) <= 1e-14 and u[1, 1].item() == pytest.approx(1.0, abs=1e-8)


@pytest.mark.parametrize("margin, floor, restore", [(1e-9, 0.0, 1.0), (0.0, -1e-13, 1.0), (1e-9, 0.0, 2.0)])
def test_barrier_keeps_1000_euler_rollouts_outside_and_the_paper_schedule_does_not(margin, floor, restore):
    """Persistent pushes into two spheres and a box for 1,500 Euler steps, each the shaper's safe step under a cap.

    With margin 0 the distance decays to the rounding of |x − c| − r (~1e-16); a margin of
    1e-9 keeps it strictly positive, also with the speed restored up to 2×. The paper schedule,
    stepping the same cap, penetrates.
    """
    g = torch.Generator().manual_seed(7)
    obstacles = [Sphere(torch.tensor([[0.0, 0.0], [1.2, 0.4]], dtype=F64), torch.tensor([0.5, 0.3], dtype=F64)),
                 Box([-0.6, 1.2], [0.3, 0.2])]
    barrier = CASF(obstacles, schedule="barrier", margin=margin, restore_speed=restore)
    paper = CASF(obstacles, schedule="paper")
    start = torch.randn(1000, 2, generator=g, dtype=F64) * 2.0
    start = start[(barrier.constraints(start)[0] > 0.05).all(-1)]
    target = torch.randn(len(start), 2, generator=g, dtype=F64) * 0.3  # aimed at the obstacles

    def exact_clearance(x: torch.Tensor) -> torch.Tensor:  # closed forms, not casf's fields: the judge is independent
        spheres = torch.stack([(x - torch.tensor(c, dtype=F64)).norm(dim=-1) - r for c, r in (([0.0, 0.0], 0.5), ([1.2, 0.4], 0.3))])
        q = (x - torch.tensor([-0.6, 1.2], dtype=F64)).abs() - torch.tensor([0.3, 0.2], dtype=F64)
        box = q.clamp_min(0.0).norm(dim=-1) + q.max(-1).values.clamp_max(0.0)
        return torch.cat([spheres, box[None]]).min(0).values

    for shaper, expect_safe in ((barrier, True), (paper, False)):
        x = start.clone()
        min_d = torch.full((len(x),), math.inf, dtype=F64)
        for _ in range(1500):
            push = torch.nn.functional.normalize(target - x, dim=-1)  # a persistent inward push
            x, _ = shaper.euler_step(x, push, 0.01)
            min_d = torch.minimum(min_d, exact_clearance(x))
        if expect_safe:
            assert (min_d > floor).all(), f"{int((min_d <= floor).sum())} rollouts crossed, min d = {min_d.min():.3g}"
        else:
            assert (min_d < 0).any()


def psd_solve(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """solve_psd_entries on batch-first tensors a (..., n, n), b (..., n, r)."""
    n = a.shape[-1]
    at, bt = a.movedim((-2, -1), (0, 1)), b.movedim((-2, -1), (0, 1))
    x = solve_psd_entries([[at[i, j] for j in range(i + 1)] for i in range(n)], list(bt))
    return torch.stack(x).movedim((0, 1), (-2, -1))


def test_psd_solve_matches_lapack_and_drops_dependent_rows():
    g = torch.Generator().manual_seed(0)
    for n in (1, 2, 5, 8):
        a = torch.randn(64, n, n, generator=g, dtype=F64)
        a = a @ a.mT + 0.1 * torch.eye(n, dtype=F64)
        b = torch.randn(64, n, 3, generator=g, dtype=F64)
        assert torch.allclose(psd_solve(a, b), torch.linalg.solve(a, b), atol=1e-9)
    u = torch.randn(4, 2, generator=g, dtype=F64)
    rank2 = torch.cat([u, u[:, :1] + u[:, 1:]], -1)  # (4, 3) of rank 2
    a = rank2.T @ rank2
    b = a @ torch.randn(3, 1, generator=g, dtype=F64)  # consistent
    x = psd_solve(a, b)
    assert torch.isfinite(x).all() and torch.allclose(a @ x, b, atol=1e-9)


def test_small_batch_solve_gives_each_system_its_own_answer_whatever_else_is_in_the_batch():
    """A system that only just passes LAPACK's Cholesky (pivot ~4 eps) is solved as a dependent one, alone or beside
    a singular system that fails it: the batch's make-up never picks a system's route (a whole-body metric deep inside an
    obstacle had sped one sample to 5.2x the policy's speed alone and 0.97x in a batch); the gradients stay finite."""
    from casf.shaping.linalg import solve_psd_first

    near = torch.tensor([[1.0, 1.0], [1.0, 1.0 + 1e-15]], dtype=F64)  # Cholesky passes, pivot 1e-15
    singular = torch.ones(2, 2, dtype=F64)  # Cholesky fails
    definite = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    a = torch.stack([near, singular, definite])
    b = torch.tensor([[1.0, 1.0 + 1e-12], [2.0, 2.0], [1.0, -1.0]], dtype=F64)[..., None]  # the first off its range by rounding
    together = solve_psd_first(a, b)
    alone = torch.cat([solve_psd_first(a[i:i + 1], b[i:i + 1]) for i in range(3)])
    assert torch.equal(together, alone)
    assert torch.allclose(together[0], torch.tensor([[1.0], [0.0]], dtype=F64))  # the dependent unknown dropped
    assert torch.allclose(a[2] @ together[2], b[2], atol=1e-14)
    a_grad, b_grad = a.clone().requires_grad_(), b.clone().requires_grad_()
    solve_psd_first(a_grad, b_grad).sum().backward()
    assert torch.isfinite(a_grad.grad).all() and torch.isfinite(b_grad.grad).all()


@pytest.mark.parametrize("dim, k", [(2, 5), (3, 9), (7, 62)])
def test_inverse_metric_routes_agree_and_take_several_right_hand_sides(dim, k, monkeypatch):
    """The small-batch route (batch-first LAPACK) equals the batch-last route (LAPACK on small batches, the
    entry-wise passes of large ones), with blocked rows (ρ = 1, two at once: the exact route) and a dependent
    blocked pair (its capacitance singular), and R right-hand sides (D, R, B) equal R separate solves."""
    from casf.shaping import linalg
    from casf.shaping.metric import _inverse_batch_last, _inverse_few_samples, apply_inverse_metric

    g = torch.Generator().manual_seed(dim)
    batch = 6
    n = torch.nn.functional.normalize(torch.randn(k, dim, batch, generator=g, dtype=F64), dim=1)
    n[1, :, 5] = -n[0, :, 5]  # sample 5: two blocked rows along one line
    rho = 0.95 * torch.rand(k, batch, generator=g, dtype=F64)
    rho[0] = 1.0
    rho[1, 3:] = 1.0
    c = 0.5 + torch.rand(batch, generator=g, dtype=F64)
    v = torch.randn(dim, 4, batch, generator=g, dtype=F64)
    few, last = _inverse_few_samples(v, n, rho, c), _inverse_batch_last(v, n, rho, c)
    assert torch.isfinite(few).all()
    assert torch.allclose(few, last, atol=1e-12)
    each = torch.stack([apply_inverse_metric(v[:, j], n, rho, c) for j in range(4)], dim=1)
    assert torch.allclose(apply_inverse_metric(v, n, rho, c), each, atol=1e-14)
    monkeypatch.setattr(linalg, "SMALL_BATCH", 0)  # every batch "large": the entry-wise passes
    assert torch.allclose(apply_inverse_metric(v, n, rho, c), few, atol=1e-12)
    each = torch.stack([apply_inverse_metric(v[:, j], n, rho, c) for j in range(4)], dim=1)
    assert torch.allclose(each, few, atol=1e-12)
    for row in (0, 1):  # blocked: no motion against the rows' normals where both are blocked
        assert ((n[row].unsqueeze(1) * few).sum(0)[:, 3:].abs() < 1e-12).all()


def test_speed_benchmark_rows_cover_every_handler_and_batch():
    """`casf bench speed`: one row per (handler, D, K, batch), the per-sample daqp loop only up to its batch cap."""
    from casf.bench.speed import format_table, handlers, run_speed

    rows = run_speed(dims=(2,), constraints=(3,), batches=(1, 8), min_time=0.002, max_loop_batch=1)
    names = list(handlers(Sphere(torch.zeros(3, 2, dtype=F64), 0.2), 3, compile=False))
    expected = [(n, b) for n in names for b in (1, 8) if not (n == "cbf-qp-daqp-loop" and b > 1)]
    assert [(r["method"], r["batch"]) for r in rows] == expected
    assert all(r["us_per_call"] > 0 and r["ns_per_sample"] == pytest.approx(1e3 * r["us_per_call"] / r["batch"]) for r in rows)
    assert "casf-barrier" in format_table(rows)


def test_bad_input_errors():
    shaper = CASF(Sphere([0.0, 0.0], 0.5))
    with pytest.raises(ValueError, match="same shape"):
        shaper(torch.zeros(3, 2), torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"v has a non-finite entry inf at index \(1, 0\)"):
        shaper(torch.zeros(3, 2), torch.tensor([[0.0, 0.0], [math.inf, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 2\)"):
        shaper(torch.zeros(3, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="dtype and device"):
        shaper(torch.zeros(3, 2), torch.zeros(3, 2, dtype=F64))
    with pytest.raises(ValueError, match="beta must be > -1"):
        CASF(Sphere([0.0, 0.0], 0.5), beta=-1.0)
    with pytest.raises(ValueError, match="schedule must be one of"):
        CASF(Sphere([0.0, 0.0], 0.5), schedule="magic")
    with pytest.raises(ValueError, match="one value per constraint"):
        CASF([Sphere([0.0, 0.0], 0.5), Box([1.0, 1.0], [0.1, 0.1])], kappa=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="needs the velocity"):
        CASF(Sphere([0.0, 0.0], 0.5), directional=True).metric(torch.zeros(2))
    with pytest.raises(ValueError, match=r"v has a non-finite entry nan at index \(0, 1\)"):
        CASF(Sphere([0.0, 0.0], 0.5), directional=True).metric(torch.zeros(1, 2), torch.tensor([[1.0, math.nan]]))
    for bad in (0.5, math.nan, math.inf):
        with pytest.raises(ValueError, match="restore_speed"):
            CASF(Sphere([0.0, 0.0], 0.5), schedule="barrier", restore_speed=bad)


def test_an_empty_batch_gives_empty_results():
    from casf.baselines import CBFQP, HardProjection

    sphere = Sphere([0.0, 0.0], 0.3)
    x = v = torch.zeros(0, 2)
    d, n, rho, c = CASF(sphere).gains(x, v)
    assert d.shape == rho.shape == (0, 1) and n.shape == (0, 1, 2) and c.shape == (0,)
    assert CASF(sphere).metric(x).shape == (0, 2, 2)
    for handler in (CASF(sphere), CBFQP(sphere), HardProjection(sphere)):
        assert handler(x, v).shape == (0, 2)


@pytest.mark.parametrize("directional", [False, True])
def test_max_euler_step_is_safe_and_tight(directional):
    """One Euler step of 0.99 Δt* never crosses the sphere; steps of 3 Δt* cross for fast head-on approaches."""
    g = torch.Generator().manual_seed(3)
    sphere = Sphere([0.0, 0.0], 0.5)
    shaper = CASF(sphere, schedule="barrier", alpha=0.05, kappa=20.0, beta=-0.5, directional=directional)
    directions = torch.nn.functional.normalize(torch.randn(4000, 2, generator=g, dtype=F64), dim=-1)
    x = directions * (0.5 + 0.3 * torch.rand(4000, 1, generator=g, dtype=F64))  # (the draws in their old order)
    v = -x * (1 + 20 * torch.rand(4000, 1, generator=g, dtype=F64)) + 0.3 * torch.randn(4000, 2, generator=g, dtype=F64)
    dt = shaper.max_euler_step(x, v)
    assert (dt > 0).all()
    finite = torch.isfinite(dt)
    safe = x[finite] + 0.99 * dt[finite, None] * shaper(x[finite], v[finite])
    assert (sphere(safe) > 0).all()
    rash = x[finite] + 3.0 * dt[finite, None] * shaper(x[finite], v[finite])
    assert (sphere(rash) < 0).any()
    assert torch.isinf(CASF(sphere).max_euler_step(x, v)).all()


def test_max_euler_step_on_and_inside_a_constraint_is_finite_and_documented():
    """On or inside a constraint: 0 where the shaped velocity would go deeper, +inf where nothing approaches."""
    walls = [InsideBox([0.0, 0.0], [1.0, 1.0])]
    x = torch.tensor([[0.0, 0.5], [-0.1, 0.5], [0.0, 0.5], [-0.1, 0.5], [0.5, 0.5]], dtype=F64)
    v = torch.tensor([[-1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]], dtype=F64)
    for directional in (False, True):
        shaper = CASF(walls, schedule="barrier", directional=directional)
        step, u = shaper.max_euler_step(x, v), shaper(x, v)
        assert not torch.isnan(step).any()
        assert torch.isinf(step[[0, 1, 4]]).all()  # blocked (nothing left approaching) or not moving
        if directional:  # departing: only the far wall, 1 away, bounds it
            assert u[2, 0] > 0.99 and step[2].item() == pytest.approx(1.0 / u[2, 0].item(), rel=1e-9)
        else:  # on the wall the plain barrier's metric is infinite in every direction: departing is held too
            assert torch.equal(u[2], torch.zeros(2, dtype=F64)) and torch.isinf(step[2])
        # sliding along the wall it is inside: only the far wall, 0.5 away, bounds it
        assert u[3, 1] > 0.0 and step[3].item() == pytest.approx(0.5 / u[3, 1].item(), rel=1e-9)
    # three walls blocked at once in 2-D (a corner with a third wall through it): a defined step that goes nowhere deeper
    corner = CASF([InsideBox([0.0, 0.0], [1.0, 1.0]), HalfSpace([1.0, 1.0], 0.0)], schedule="barrier")
    x0, v0 = torch.zeros(1, 2, dtype=F64), torch.tensor([[-1.0, -0.5]], dtype=F64)
    step = corner.max_euler_step(x0, v0)
    assert not torch.isnan(step).any() and (step >= 0).all()
    x1, _ = corner.euler_step(x0, v0, 0.01)
    assert corner.constraints(x1)[0].min() >= -1e-15


def test_the_step_bound_is_zero_on_or_inside_a_row_the_step_approaches():
    """steps.step_bound: h = 0 where d <= 0 and u goes deeper; θ d / a outside; departing rows allow what keeps them."""
    from casf.fields import ConstraintRows
    from casf.shaping.steps import step_bound

    d = torch.tensor([[0.0, -0.1, 0.5, 0.0, -0.1]], dtype=F64)  # one row, five samples (R, B)
    n = torch.tensor([0.0, 1.0], dtype=F64)[None, :, None].expand(1, 2, 5)  # (R, D, B)
    ut = torch.tensor([[0.0] * 5, [-2.0, -2.0, -2.0, 2.0, 2.0]], dtype=F64)  # approaching (a = 2) thrice, then departing
    linear = step_bound(ConstraintRows(d, n), ut, ut, theta=0.5)
    assert linear[:2].tolist() == [0.0, 0.0] and linear[2].item() == pytest.approx(0.5 * 0.5 / 2.0)
    assert torch.isinf(linear[3:]).all()
    curved = step_bound(ConstraintRows(d, n, curvature=torch.full((1, 5), 3.0, dtype=F64)), ut, ut, theta=0.5)
    assert curved[:2].tolist() == [0.0, 0.0] and 0.0 < curved[2].item() < linear[2].item()
    assert curved[3:].tolist() == pytest.approx([2.0 / (3.0 * 2.0 ** 2)] * 2)  # departing: d(x + h u) >= d while 2h >= 3 (2h)²


def test_max_euler_step_is_the_tangent_bound_when_barely_shaped():
    shaper = CASF(Sphere([0.0, 0.0], 1.0), schedule="paper")
    barrier = CASF(Sphere([0.0, 0.0], 1.0), schedule="barrier", alpha=1e-300, kappa=1e-6)  # almost no shaping outside
    x = torch.tensor([[0.0, 1.0 + 1e-3]], dtype=F64)
    v = torch.tensor([[0.0, -1.0]], dtype=F64)
    step = barrier.max_euler_step(x, v)
    assert step.item() == pytest.approx(1e-3, rel=1e-9)  # d / a with ṽ = v: the tangent bound, no more, no less
    assert torch.isinf(shaper.max_euler_step(x, v)).all()  # the paper schedule promises nothing


@pytest.mark.parametrize("name", ["two-touching-spheres", "three-halfspaces-2d", "twenty-halfspaces-7d", "wedge",
                                  "box-corner", "sphere-beside-halfspace", "inside-sphere-3d", "u-shape"])
@pytest.mark.parametrize("directional", [False, True])
def test_interacting_constraints_are_never_entered(name, directional):
    """The cases of the interacting-constraints issue (and two non-convex ones), 200 rollouts at speed 10."""
    from casf.bench.barrier import barrier_scenes, push_rollouts

    scene = barrier_scenes()[name]
    for margin, floor in ((0.0, -1e-12), (1e-9, 0.0)):
        shaper = CASF(scene.fields, kappa=20.0, alpha=0.1, beta=0.0, schedule="barrier", directional=directional, margin=margin)
        result = push_rollouts(shaper, scene, rollouts=200, speed=10.0, cap=0.01, steps=150, seed=1)
        assert result["nonfinite"] == 0
        assert result["min_clearance"] > floor if margin else result["min_clearance"] >= floor, result
        if scene.convex:  # moving samples keep most of the nominal step
            assert result["mean_step_fraction"] > 0.6, result


def test_non_convex_fields_are_checked_at_the_end_of_the_step():
    """Inside a sphere (concave distance), the tangent bound alone would let a sliding step leave; the check stops it."""
    from casf import Negation

    ball = Negation(Sphere([0.0, 0.0], 1.0))
    shaper = CASF(ball, schedule="barrier", alpha=1e-300, kappa=1e-6)
    x = torch.tensor([[0.0, 0.999]], dtype=F64)
    v = torch.tensor([[1.0, 0.0]], dtype=F64)  # tangent: the first-order bound says any step is safe
    assert torch.isinf(shaper.max_euler_step(x, v)).all()
    x_next, h = shaper.euler_step(x, v, 1.0)
    assert 0 < h.item() < 0.1 and ball(x_next).item() >= 0.1 * ball(x).item() - 1e-15
    assert ball(x + 1.0 * v).item() < 0  # the whole step would have left the ball


def _line_search(loss, allowance: float) -> tuple[float, int]:
    """The check loop of a robot's rows on one synthetic loss ℓ(s): (the accepted step, the checks it took)."""
    from casf.shaping.checked import cut_step as _cut_step

    h, last, checks = torch.ones(1, dtype=F64), None, 0
    allow = torch.full((1, 1), allowance, dtype=F64)
    while True:
        checks += 1
        lost = torch.tensor([[loss(h.item())]], dtype=F64)
        if lost.item() <= allowance or checks > 30:
            return h.item(), checks
        h, last = _cut_step(h, lost, allow, last), (h, lost)


def test_past_its_deadline_the_end_of_step_search_stops_and_holds_what_it_cannot_prove():
    """The step above with a deadline already past: one check, and h = 0 (a plain non-convex field has no proven
    bound: the sample holds, which is safe); a deadline never reached gives exactly the step without one."""
    from casf import Negation

    ball = Negation(Sphere([0.0, 0.0], 1.0))
    shaper = CASF(ball, schedule="barrier", alpha=1e-300, kappa=1e-6)
    x = torch.tensor([[0.0, 0.999], [0.0, 0.0]], dtype=F64)  # the second sample's whole step passes its check
    v = torch.tensor([[1.0, 0.0], [0.1, 0.0]], dtype=F64)
    checks = []
    check_end = shaper._ends_t
    shaper._ends_t = lambda *args: (checks.append(1), check_end(*args))[1]
    free = shaper.euler_step(x, v, 1.0)
    searched = len(checks)
    never = shaper.euler_step(x, v, 1.0, deadline=math.inf)
    assert torch.equal(never[0], free[0]) and torch.equal(never[1], free[1])
    checks.clear()
    x_next, h = shaper.euler_step(x, v, 1.0, deadline=-math.inf)
    assert searched > 3 and len(checks) == 1
    assert h[0] == 0 and torch.equal(x_next[0], x[0]) and h[1] == 1.0 and torch.equal(x_next[1], free[0][1])


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.0, 10.0), st.floats(0.0, 100.0), st.floats(1e-4, 1.0))
def test_the_line_search_finds_most_of_the_largest_passing_step_in_three_checks(a, c, allowance):
    """ℓ(s) = a s + c s² (first order plus curvature, a robot row's form): ≤ 3 checks, never below 45 % of the largest passing step.

    Halving from the whole step lands anywhere down to half of it too, but after up to log₂(1 / s*) + 1 checks.
    """
    assume(a + c > allowance)  # the whole step fails
    h, checks = _line_search(lambda s: a * s + c * s * s, allowance)
    largest = (2 * allowance / (a + math.sqrt(a * a + 4 * c * allowance)) if a > 0 else
               (-a + math.sqrt(a * a + 4 * c * allowance)) / (2 * c))
    assert a * h + c * h * h <= allowance * (1 + 1e-12)
    assert 0.45 * largest <= h <= largest * (1 + 1e-12) and checks <= 3, (h, largest, checks)


@pytest.mark.parametrize("a, c", [(0.0, 1e4), (50.0, 0.0), (20.0, 3e3)])
def test_the_line_search_lands_near_a_small_step(a, c):
    """Curvature, first order, both: a passing step of about 1 % of the first trial is found within 90 % ± rounding in 3 checks."""
    allowance = 1.0
    h, checks = _line_search(lambda s: a * s + c * s * s, allowance)
    largest = 2 * allowance / (a + math.sqrt(a * a + 4 * c * allowance))
    assert 0.89 * largest <= h <= largest and checks <= 3, (h, largest, checks)


@pytest.mark.parametrize("a, c, expected", [(-1.0, 50.0, 0.9 * 1.0 / 50.0), (1e-3, 50.0, 0.0), (0.5, 0.0, 0.0)])
def test_a_row_without_clearance_is_bisected_once_then_fitted(a, c, expected):
    """Allowance 0 (on or inside): the first failure halves; the second fits ℓ = a s + c s² and steps to −a/c or gives up (0)."""
    from casf.shaping.checked import cut_step as _cut_step

    zero = torch.zeros(1, 1, dtype=F64)
    h0 = torch.tensor([0.4], dtype=F64)
    loss = lambda s: torch.tensor([[a * s + c * s * s]], dtype=F64)  # noqa: E731
    h1 = _cut_step(h0, loss(0.4), zero, None)
    assert h1.item() == pytest.approx(0.9 * 0.2) and loss(h1.item()).item() > 0  # still failing
    h2 = _cut_step(h1, loss(h1.item()), zero, (h0, loss(0.4)))
    assert h2.item() == pytest.approx(expected, abs=1e-12)


def test_the_distances_rounding_is_not_a_loss():
    """In the margin band of a polygon, sliding along a diagonal edge loses nothing but rounding: whole steps."""
    from casf import Polygon

    diamond = Polygon([[0.0, 0.0], [1.0, 1.0], [0.0, 2.0], [-1.0, 1.0]])
    shaper = CASF(diamond, schedule="barrier", margin=2e-3)
    g = torch.Generator().manual_seed(0)
    along = torch.rand(200, generator=g, dtype=F64) * 0.6 + 0.2
    out = torch.rand(200, generator=g, dtype=F64) * 1e-3  # below the margin: d − margin < 0
    x = torch.stack([along + out / 2**0.5, along - out / 2**0.5], -1)
    v = torch.tensor([[0.1, 0.1]], dtype=F64).expand(200, 2)
    x_next, h = shaper.euler_step(x, v, 1.0)
    assert (h == 1.0).all(), h.min()
    assert (diamond(x_next) >= diamond(x) - 1e-12).all()


def test_euler_step_advances_each_sample_at_its_own_pace():
    """A sample pressed against a wall takes short steps; one in free space takes the whole step."""
    from casf.integrators import handler_euler

    shaper = CASF(Sphere([0.0, 0.0], 1.0), schedule="barrier")
    x = torch.tensor([[-1.05, 0.0], [5.0, 5.0]], dtype=F64)
    v = torch.tensor([[40.0, 0.0], [1.0, 0.0]], dtype=F64)
    _, h = shaper.euler_step(x, v, 0.01)
    assert h[0] < 0.01 and h[1] == 0.01
    calls = []

    def field(a, t):
        calls.append(t.clone())
        return v
    out = handler_euler(field, shaper, x, 0.0, 0.01)
    assert torch.allclose(out[1], x[1] + 0.01 * v[1])  # one whole step, not shortened by its neighbour
    assert len(calls) > 1 and calls[1][1] >= 0.01 - 1e-15  # later passes leave the finished sample's time at dt
    assert shaper.constraints(out)[0].min() > 0
