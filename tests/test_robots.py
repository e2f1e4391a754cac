"""Robots in configuration space: kinematics against MuJoCo, body points, the pullback metric, and the
whole-body barrier checked by MuJoCo's own distances (never casf's points)."""

import itertools
import json
import math

import mujoco
import numpy as np
import pytest
import torch
from torch._dynamo.utils import counters

from casf import CBFQP, PullbackCASF, Robot, Sphere
from casf.bench.arm_barrier import elbow_scene, elbow_starts, push_elbow, run_arm_barrier
from casf.methods import ROBOT_METHODS, make_handler
from casf.robots.scene import MujocoScene, add_obstacles, load_obstacles, scene_fields

F64 = torch.float64


@pytest.fixture(scope="module", params=["panda", "ur5e"])
def robot(request):
    return Robot.load(request.param)


@pytest.fixture(scope="module")
def panda():
    return Robot.load("panda")


def random_q(robot, n, seed, spread=0.4):
    g = torch.Generator().manual_seed(seed)
    q = robot.home + spread * torch.randn(n, robot.dof, generator=g, dtype=F64)
    return torch.minimum(torch.maximum(q, robot.joint_limits.lower + 0.02), robot.joint_limits.upper - 0.02)


def test_kinematics_match_mujoco_autograd_and_each_other(robot):
    q = random_q(robot, 6, 0)
    x, jac = robot.points_and_jacobians(q)  # 6 > SMALL_BATCH: the torch path
    x_small, jac_small = robot.points_and_jacobians(q[:2])  # the MuJoCo path
    assert torch.allclose(x[:2], x_small, atol=1e-10) and torch.allclose(jac[:2], jac_small, atol=1e-10)
    model, data = robot.mujoco_model(), mujoco.MjData(robot.mujoco_model())
    data.qpos[:] = q[0].numpy()
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)  # mj_jac reads cdof: without this it is silently wrong
    jp = np.zeros((3, model.nv))
    for p in range(robot.num_points):
        mujoco.mj_jac(model, data, jp, None, x[0, p].numpy(), int(robot.point_link[p]))
        assert np.allclose(jp, jac[0, p].numpy(), atol=1e-10)
    auto = torch.autograd.functional.jacobian(lambda z: robot.body_points(z[None])[0], q[0])
    assert torch.allclose(auto, jac[0], atol=1e-10)
    assert np.allclose(robot.ee_point(q[:1])[0].numpy(), data.xpos[robot.ee_index], atol=1e-10)
    ee, ee_jac = robot.ee_point_and_jacobian(q)  # the torch kernel against MuJoCo's mj_jacBody (small batches)
    ee_small, ee_jac_small = robot.ee_point_and_jacobian(q[:2].reshape(2, 1, -1))
    assert ee_small.shape == (2, 1, 3) and ee_jac_small.shape == (2, 1, 3, robot.dof)
    assert torch.allclose(ee[:2], ee_small[:, 0], atol=1e-10) and torch.allclose(ee_jac[:2], ee_jac_small[:, 0], atol=1e-10)
    auto = torch.autograd.functional.jacobian(lambda z: robot.ee_point(z), q[0])
    assert torch.allclose(auto, ee_jac[0], atol=1e-10)
    assert robot.body_points(q.float()).dtype == torch.float32
    assert robot.body_points(q.reshape(2, 3, -1)).shape == (2, 3, robot.num_points, 3)


def test_mujoco_frames_and_end_effector_are_reused_only_for_the_same_configuration(panda):
    q = random_q(panda, 1, 3)
    first = panda.frames(q)
    assert panda.frames(q.clone())[1] is first[1]  # equal values: the kept answer
    other = random_q(panda, 1, 4)
    for frames, config in ((panda.frames(other), other), (panda.frames(q.float()), q.float())):
        for got, want in zip(frames, panda.kinematics(config)):
            assert got.dtype == config.dtype and torch.allclose(got.double(), want.double(), atol=1e-6)
    ee = panda.ee_point_and_jacobian(q)
    assert panda.ee_point_and_jacobian(q.clone())[1].data_ptr() == ee[1].data_ptr()  # the end-effector's answer is kept alike
    assert not torch.allclose(panda.ee_point_and_jacobian(other)[1], ee[1])  # another configuration: computed again
    q2 = q.clone()
    panda.frames(q2)
    q2 += 0.1  # the caller changes its tensor in place: the kept key is a copy
    assert torch.allclose(panda.frames(q2)[1], panda.kinematics(q2)[1], atol=1e-10)
    with torch.inference_mode():  # frames made in inference mode stay there: autograd could not save them
        inside = panda.frames(q)
        assert inside[1].is_inference() and panda.frames(q)[1] is inside[1]
    outside = panda.frames(q)
    assert not outside[1].is_inference()
    (outside[1] * q.clone().requires_grad_().sum()).sum().backward()


def test_pair_distances_are_reused_until_the_configuration_or_an_obstacle_changes(panda):
    from casf.robots.constraints import RobotConstraints

    sphere = Sphere(torch.tensor([[0.4, 0.0, 0.5]], dtype=torch.float64), 0.05)
    constraints = RobotConstraints(panda, sphere)
    calls = []
    compute = constraints._pair_distances
    constraints._pair_distances = lambda x, *rest: calls.append(len(x)) or compute(x, *rest)
    q = random_q(panda, 2, 5)
    first = constraints.checked_t(q.T.contiguous())
    assert torch.equal(constraints.rows_t(q.T.contiguous()).checked, first)  # the rows reuse the check's distances
    assert calls == [2]  # computed once for both
    constraints.checked_t((q + 1e-3).T.contiguous())  # another configuration: recomputed
    assert calls == [2, 2]
    constraints.checked_t(q.T.contiguous())  # only the last answer is kept
    assert calls == [2, 2, 2]
    with torch.no_grad():
        sphere.center += 0.1  # moved in place: recomputed
    moved = constraints.checked_t(q.T.contiguous())
    assert calls == [2, 2, 2, 2]
    fresh = RobotConstraints(panda, Sphere(sphere.center.clone(), 0.05)).checked_t(q.T.contiguous())
    assert not torch.allclose(moved, first) and torch.equal(moved, fresh)
    with torch.inference_mode():  # an obstacle made here has no version counter: nothing is kept, a move is seen
        made = Sphere(sphere.center.clone(), 0.05)
        seen = RobotConstraints(panda, made)
        before = seen.checked_t(q.T.contiguous())
        made.center += 0.1
        assert not torch.allclose(seen.checked_t(q.T.contiguous()), before)
    leaves = [q.clone().requires_grad_() for _ in range(2)]  # equal leaves: each gets its own graph
    grads = [torch.autograd.grad(constraints.checked_t(leaf.T).sum(), leaf)[0] for leaf in leaves]
    assert torch.equal(grads[0], grads[1]) and grads[0].abs().sum() > 0


def test_body_spheres_cover_every_moving_link_tightly(robot):
    links = set(robot.point_link.tolist())
    assert robot.num_points == 15 * len(links) and len(links) == robot.dof
    assert (robot.point_radius > 0.005).all() and (robot.point_radius < 0.15).all()
    import trimesh

    from casf.robots.body_points import collision_parts, sample_surface_points

    surface = sample_surface_points(robot.mujoco_model(), sorted(links), 15)
    for link in links:  # how far a sphere reaches beyond its link (r − its centre's depth): < 4 cm, and less than
        sel = (robot.point_link == link).numpy()  # the covering radius of as many surface points
        parts = collision_parts(robot.mujoco_model(), link)
        depth = np.max([trimesh.proximity.signed_distance(p, robot.point_local[sel].numpy()) for p in parts], axis=0)
        reach = robot.point_radius[sel].numpy() - depth
        assert reach.max() < min(0.04, surface.covering_radius[link]), robot.body_names[link]


def test_body_spheres_lie_inside_and_cover_the_collision_surface_where_mujoco_places_it(robot):
    """At a random pose, every sphere centre is inside its link's collision geoms as MuJoCo poses them
    (geom_xpos / xmat), and fresh samples of the posed surface lie in some sphere of their link.

    (The first version caught a geom rotation that was dropped: points up to 6 cm off the Panda's link4.)
    """
    import mujoco
    import trimesh

    model = robot.mujoco_model()
    data = mujoco.MjData(model)
    q = random_q(robot, 1, 3)
    data.qpos[:] = q[0].numpy()
    mujoco.mj_kinematics(model, data)
    centres, radii, links = robot.body_points(q)[0].numpy(), robot.point_radius.numpy(), robot.point_link.numpy()
    for link in set(links.tolist()):
        hulls = []
        for g in np.flatnonzero((model.geom_bodyid == link) & ((model.geom_contype > 0) | (model.geom_conaffinity > 0))):
            kind, size = model.geom_type[g], model.geom_size[g]
            if kind == mujoco.mjtGeom.mjGEOM_MESH:
                mesh = model.geom_dataid[g]
                vert = model.mesh_vert[model.mesh_vertadr[mesh]: model.mesh_vertadr[mesh] + model.mesh_vertnum[mesh]].astype(np.float64)
            else:  # primitives in their geom frame (MuJoCo's sizes: half extents, radius and half length)
                geom = mujoco.mjtGeom
                primitive = {int(geom.mjGEOM_BOX): lambda: trimesh.creation.box(extents=2 * size),
                             int(geom.mjGEOM_SPHERE): lambda: trimesh.creation.icosphere(radius=size[0]),
                             int(geom.mjGEOM_CAPSULE): lambda: trimesh.creation.capsule(height=2 * size[1], radius=size[0]),
                             int(geom.mjGEOM_CYLINDER): lambda: trimesh.creation.cylinder(radius=size[0], height=2 * size[1])}
                assert int(kind) in primitive, f"link {robot.body_names[link]}: collision geom type {kind} not checked here"
                vert = primitive[int(kind)]().vertices
            hulls.append(trimesh.Trimesh(vert @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]).convex_hull)
        if not hulls:
            continue
        sel = links == link
        depth = np.max([trimesh.proximity.signed_distance(h, centres[sel]) for h in hulls], axis=0)  # > 0 inside
        assert depth.min() > -1e-6, f"link {robot.body_names[link]}: a sphere centre {-depth.min():.4f} m outside its hulls"
        samples = np.concatenate([trimesh.sample.sample_surface(h, 3000, seed=7)[0] for h in hulls])
        outside = (np.linalg.norm(samples[:, None] - centres[sel][None], axis=-1) - radii[sel]).min(1)
        assert outside.max() < 2e-3, f"link {robot.body_names[link]}: surface {outside.max():.4f} m outside every sphere"


def test_sphere_clearance_implies_mujoco_clearance_and_is_tight(panda):
    """Random spheres near random poses: whenever every covering sphere clears the obstacle, MuJoCo agrees;
    and where MuJoCo has more than 2 cm of clearance, the spheres mostly see it too (they are not inflated far)."""
    g = torch.Generator().manual_seed(5)
    cleared, checked, mujoco_clear, seen = 0, 0, 0, 0
    for trial in range(40):
        q = random_q(panda, 1, 100 + trial)
        points = panda.body_points(q)[0]
        centre = points[torch.randint(len(points), (1,), generator=g)][0] + 0.12 * torch.randn(3, generator=g, dtype=F64)
        spec = [{"type": "sphere", "center": centre.tolist(), "radius": 0.04}]
        point_clear = ((points - centre).norm(dim=-1) - 0.04 - panda.point_radius).min() > 0
        true_clearance = MujocoScene(panda, spec).clearance(q.numpy())[0]
        if point_clear:
            checked += 1
            cleared += int(true_clearance > 0)
        if true_clearance > 0.02:
            mujoco_clear += 1
            seen += int(point_clear)
    assert checked >= 10 and cleared == checked
    assert mujoco_clear >= 10 and seen >= 0.8 * mujoco_clear


def test_pullback_metric_is_spd_solves_and_is_the_identity_far_away(robot):
    q = random_q(robot, 64, 1)
    near = robot.body_points(robot.home[None])[0, robot.num_points // 2] + torch.tensor([0.0, 0.0, 0.2], dtype=F64)
    shaper = PullbackCASF(robot, [Sphere(near.tolist(), 0.05)], schedule="barrier")
    v = torch.randn(64, robot.dof, dtype=F64)
    m = shaper.metric(q, v)
    assert torch.allclose(m, m.mT) and (torch.linalg.eigvalsh(m) > 0).all()
    assert (m - torch.eye(robot.dof, dtype=F64)).abs().amax() > 1e-2  # the obstacle shapes some samples
    u = shaper(q, v)
    assert torch.allclose((m @ u.unsqueeze(-1)).squeeze(-1), v, atol=1e-6 * (1 + m.abs().amax()))
    far = PullbackCASF(robot, [Sphere([25.0, 25.0, 25.0], 0.1)], limits=False, velocity_limits=False)  # the metric alone
    assert torch.allclose(far(q, v), v, atol=1e-12) and torch.allclose(far.metric(q, v), torch.eye(robot.dof, dtype=F64).expand(64, -1, -1))


@pytest.mark.parametrize("variant", [{}, {"escape": 6.0}, {"track": 1.0}, {"directional": True}])
def test_each_sample_is_shaped_alike_alone_and_in_a_batch_even_inside_an_obstacle(panda, variant):
    """Each sample's shaped velocity is its own, alone or among 40, with states whose body points are deep inside the
    obstacle among them (one LAPACK solve per call had fallen back to the dependency-dropping solver for the whole batch
    when any system failed Cholesky: one such sample moved 5.2x as fast as the policy asked alone, 0.97x in the batch;
    and the blocked rows beyond the exact route's two had left B to rounding), in directional mode too."""
    q = random_q(panda, 40, 0)
    shaper = PullbackCASF(panda, Sphere(panda.body_points(panda.home[None])[0, panda.num_points // 2].tolist(), 0.15), **variant)
    v = torch.randn(40, panda.dof, generator=torch.Generator().manual_seed(1), dtype=F64)
    inside = (shaper.gains(q, v)[0][..., :shaper.num_pair_rows] < 0).any(-1)
    assert inside.sum() >= 5  # the case at stake is present
    batch = shaper(q, v)
    alone = torch.cat([shaper(q[i:i + 1], v[i:i + 1]) for i in range(40)])
    assert torch.allclose(batch, alone, atol=1e-7)  # √eps: a stiff row left in B (g < 1/√eps) costs g·eps


@pytest.mark.slow
def test_whole_body_barrier_keeps_the_elbow_out_by_mujoco_distance(panda):
    specs, link = elbow_scene(panda)
    scene = MujocoScene(panda, specs)
    target = torch.tensor(specs[0]["center"], dtype=F64)
    q = elbow_starts(panda, scene, 160, seed=2)
    ee_clearance = (panda.ee_point(q) - target).norm(dim=-1) - 0.06
    assert len(q) > 100 and ee_clearance.min() > 0.25  # the end-effector never comes near: only the body sees it
    results = {}
    variants = {"escape": {"escape": 6.0}, "tracking": {"escape": 6.0, "track": 1.0},
                "anticipation": {"escape": 6.0, "anticipate": 0.6, "track": 1.0},
                "slide": {"escape": 6.0, "anticipate": 0.6, "track": 1.0, "slide": True}}
    for name, params in (("none", {}), ("ee-casf", {}), ("casf-barrier", {}), *variants.items()):
        shaper = make_handler("casf-barrier" if name in variants else name, scene_fields(specs), robot=panda, **params)
        lowest = np.full(len(q), np.inf)
        for q_t, _ in push_elbow(panda, shaper, q.clone(), link, target, 80):
            lowest = np.minimum(lowest, scene.clearance(q_t.numpy()))
        results[name] = lowest
    assert (results["none"] < 0).mean() > 0.9  # the push really drives the elbow in
    assert (results["ee-casf"] < 0).mean() > 0.9  # the end-effector-only filter does not see it
    assert (results["casf-barrier"] > 0).all(), results["casf-barrier"].min()
    assert (results["escape"] > 0).all(), results["escape"].min()  # the null-space escape keeps the guarantee
    assert (results["tracking"] > 0).all(), results["tracking"].min()  # and so does the hand tracking
    assert (results["anticipation"] > 0).all(), results["anticipation"].min()  # and the anticipated escape
    assert (results["slide"] > 0).all(), results["slide"].min()  # and the slide along the blocked link's constraint


def test_past_its_deadline_the_arm_barrier_starts_no_slide_and_mujoco_sees_no_contact(panda):
    """A deadline already past: no slide starts (nor its end check, nor a second check of the line search), one check
    per Euler step, and still no contact by MuJoCo; a deadline never reached changes nothing."""
    specs, link = elbow_scene(panda)
    scene = MujocoScene(panda, specs)
    target = torch.tensor(specs[0]["center"], dtype=F64)
    q0 = elbow_starts(panda, scene, 40, seed=3)
    shaper = make_handler("casf-barrier", scene_fields(specs), robot=panda, escape=6.0, slide=True)
    checks = []
    check_end = shaper._ends_t
    shaper._ends_t = lambda *args: (checks.append(1), check_end(*args))[1]

    class WithDeadline:
        def __init__(self, deadline):
            self.deadline, self.per_step = deadline, []

        def euler_step(self, q, v, dt):
            checks.clear()
            out = shaper.euler_step(q, v, dt, deadline=self.deadline)
            self.per_step.append(len(checks))
            return out

    runs = {}
    for name, deadline in (("none", None), ("never", math.inf), ("past", -math.inf)):
        stepper = WithDeadline(deadline)
        path = [q for q, _ in push_elbow(panda, stepper, q0.clone(), link, target, 60)]
        runs[name] = (torch.stack(path), stepper.per_step)
    assert torch.equal(runs["never"][0], runs["none"][0])
    assert max(runs["none"][1]) > 1  # the slide's end check ran somewhere ...
    assert max(runs["past"][1]) == 1  # ... and past the deadline never
    lowest = scene.clearance(runs["past"][0].reshape(-1, panda.dof).numpy())
    assert (lowest > 0).all(), lowest.min()
    assert not torch.equal(runs["past"][0], runs["none"][0])


def stalled_elbow(panda):
    """The Panda walked by the plain directional barrier, elbow first, up to the elbow scene's obstacle:
    (fields, q (1, Q), the last unit push (1, Q), approach(u) = the blocked point's rate of approach under q̇ = u)."""
    specs, link = elbow_scene(panda)
    target = torch.tensor(specs[0]["center"], dtype=F64)
    fields = scene_fields(specs)
    q = panda.home[None] + 0.0
    sel = panda.point_link == link
    plain = make_handler("casf-directional", fields, robot=panda)
    for _ in range(60):
        x, jac = panda.points_and_jacobians(q)
        push = (jac[:, sel].mean(1).mT @ (target - x[:, sel].mean(1)).unsqueeze(-1)).squeeze(-1)
        q, _ = plain.euler_step(q, push / push.norm(), 0.02)
    x, jac = panda.points_and_jacobians(q)
    d = (x[0, sel] - target).norm(dim=-1)
    nearest = d.argmin()
    normal = (x[0, sel][nearest] - target) / d[nearest]
    return fields, q, push / push.norm(), lambda u: -float(normal @ (jac[0, sel][nearest] @ u[0]))


def test_anticipation_moves_an_approaching_link_aside_in_the_null_space_before_the_brake(panda):
    """A point driven at a sphere 8 cm away: the late brake (α0 = 0.01) barely acts and the escape alone
    barely pushes; with anticipation the arm moves aside, the hand's velocity no more changed than without."""
    q = panda.home[None] + 0.0
    x, jac = panda.points_and_jacobians(q)
    towards = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    centre = x[0, 50] + (0.08 + float(panda.point_radius[50]) + 0.05) * towards
    fields = [Sphere(centre.tolist(), 0.05)]
    v = (jac[0, 50].T @ towards)[None]
    v = v / v.norm()
    _, j_ee = panda.ee_point_and_jacobian(q)
    hand_change, moved = {}, {}
    for eta in (0.0, 0.6):
        u = make_handler("casf-directional", fields, robot=panda, escape=6.0, anticipate=eta, alpha=0.01, limits=False)(q, v)
        moved[eta] = float((u - v).norm())
        hand_change[eta] = float((j_ee[0] @ (u - v)[0]).norm())
    assert moved[0.0] < 0.15 and moved[0.6] > 0.3  # anticipation moves the arm while the link is still 8 cm away
    assert hand_change[0.6] <= hand_change[0.0] + 0.01  # in the hand's null space
    with pytest.raises(ValueError, match="needs escape"):
        make_handler("casf-barrier", fields, robot=panda, anticipate=0.5)
    with pytest.raises(ValueError, match="anticipate must be >= 0"):
        make_handler("casf-barrier", fields, robot=panda, escape=6.0, anticipate=-1.0)


def test_the_null_space_escape_frees_a_stalled_arm_and_the_blocked_point_still_does_not_approach(panda):
    """Pushed straight at the obstacle the plain shaper stalls (q̇ ≈ 0); with the escape the arm moves, and the
    blocked point still does not approach (M⁻¹ brakes the sum). (What moves is measured, not designed: here
    mostly the wrist — M⁻¹ brakes the escape's elbow part, and the rest of it is no longer in the null space.)"""
    fields, q, push, approach = stalled_elbow(panda)
    plain = make_handler("casf-directional", fields, robot=panda)
    escape = make_handler("casf-directional", fields, robot=panda, escape=6.0)
    u_plain, u_escape = plain(q, push), escape(q, push)
    assert u_plain.norm() < 0.25 < u_escape.norm()  # stalled vs moving
    assert approach(u_escape) < 1e-4  # the blocked point does not approach


def test_hand_tracking_gives_back_the_hand_velocity_the_metric_took_and_the_blocked_point_still_does_not_approach(panda):
    """At a stalled elbow, a policy velocity that moves the hand: the escape alone loses most of the hand's velocity;
    tracking (τ = 1) gives part of it back through the other joints, and the blocked point still does not approach."""
    fields, q, v, approach = stalled_elbow(panda)
    _, jac_ee = panda.ee_point_and_jacobian(q)
    hand = jac_ee[0] @ v[0]
    assert hand.norm() > 0.1  # the push moves the hand too
    lost = {}
    for tau in (0.0, 1.0):
        for name in ("casf-barrier", "casf-directional"):
            u = make_handler(name, fields, robot=panda, escape=6.0, track=tau, velocity_limits=False)(q, v)
            lost[name, tau] = float((jac_ee[0] @ u[0] - hand).norm() / hand.norm())
            assert approach(u) < 1e-4, (name, tau)  # the blocked point does not approach
    for name in ("casf-barrier", "casf-directional"):
        # here ‖e‖ <= ‖v‖ binds (the push drives the elbow straight in): 0.82 of the hand's velocity lost → 0.62
        assert lost[name, 0.0] > 0.7 and lost[name, 1.0] < lost[name, 0.0] - 0.15, lost
    # 64 random policy velocities at the same state, one batch: the median loss falls by far more
    # (measured: barrier 0.60 → 0.19, directional 0.074 → 0.001)
    v = torch.randn(64, panda.dof, generator=torch.Generator().manual_seed(0), dtype=F64)
    qs = q.expand(64, -1).contiguous()
    _, jac_ee = panda.ee_point_and_jacobian(qs)
    hand = (jac_ee @ v[..., None])[..., 0]
    for name in ("casf-barrier", "casf-directional"):
        median = {}
        for tau in (0.0, 1.0):
            u = make_handler(name, fields, robot=panda, escape=6.0, track=tau, velocity_limits=False)(qs, v)
            median[tau] = float((((jac_ee @ u[..., None])[..., 0] - hand).norm(dim=-1) / hand.norm(dim=-1)).median())
        assert median[1.0] < 0.4 * median[0.0], (name, median)


def test_the_arm_barrier_benchmark_runs_the_escape_and_tracking_variants_and_mujoco_sees_no_collision():
    rows = run_arm_barrier("panda", ["none", "casf-directional+escape+track"], rollouts=24, steps=40)
    assert [r["method"] for r in rows] == ["none", "casf-directional+escape+track"]
    assert rows[0]["collision_rate"] > 0.5 and rows[1]["collision_rate"] == 0 and rows[1]["min_clearance"] > 0


def test_hand_tracking_changes_nothing_far_from_obstacles_and_checks_its_arguments(robot):
    q = random_q(robot, 16, 5)
    v = torch.randn(16, robot.dof, generator=torch.Generator().manual_seed(6), dtype=F64)
    far = [Sphere([25.0, 25.0, 25.0], 0.1)]
    for track in (0.0, 0.5, 1.0):
        assert torch.allclose(PullbackCASF(robot, far, limits=False, escape=6.0, anticipate=0.6, track=track,
                                           velocity_limits=False)(q, v), v, atol=1e-12)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="track must be in"):
            PullbackCASF(robot, far, track=bad)
    with pytest.raises(ValueError, match="not with points='ee'"):
        PullbackCASF(robot, far, points="ee", track=1.0)


@pytest.mark.parametrize("slide", [False, True])
def test_joint_limits_are_never_crossed(panda, slide):
    shaper = PullbackCASF(panda, [], schedule="barrier", slide=slide)
    q = random_q(panda, 100, 3)
    push = torch.sign(torch.randn(100, panda.dof, generator=torch.Generator().manual_seed(4), dtype=F64)) * 2.0
    lower, upper = panda.joint_limits.lower, panda.joint_limits.upper
    for _ in range(300):
        q, _ = shaper.euler_step(q, push, 0.02)
        assert ((q >= lower - 1e-12) & (q <= upper + 1e-12)).all()
    assert ((q - lower).abs().min(-1).values < 0.05).float().mean() > 0.5  # most did reach a limit


def test_max_euler_step_covers_the_kinematics_curvature(panda):
    """A step just below the bound keeps every point pair above zero clearance, by exact FK."""
    specs, _ = elbow_scene(panda)
    shaper = PullbackCASF(panda, scene_fields(specs), schedule="barrier", inflate=False, alpha=1e-6)  # almost unshaped
    q = random_q(panda, 200, 6, spread=0.3)
    v = 5.0 * torch.randn(200, panda.dof, generator=torch.Generator().manual_seed(7), dtype=F64)
    d0 = shaper.constraints.checked_t(q.T.contiguous()).min(0).values
    keep = d0 > 0
    q, v = q[keep], v[keep]
    bound = shaper.max_euler_step(q, v)
    assert (bound > 0).all() and not torch.isnan(bound).any()
    step = torch.where(torch.isfinite(bound), 0.999 * bound, torch.full_like(bound, 0.05))
    shaped = shaper(q, v)
    assert (shaper.constraints.checked_t((q + step[:, None] * shaped).T.contiguous()).min(0).values > 0).all()
    rash = q + 30.0 * step.clamp_max(0.05)[:, None] * shaped  # the pushes are real: far longer steps do enter
    assert (shaper.constraints.checked_t(rash.T.contiguous()).min(0).values <= 0).any()


def test_every_robot_method_runs_and_is_finite(panda):
    specs, _ = elbow_scene(panda)
    q, v = random_q(panda, 5, 8), torch.randn(5, panda.dof, dtype=F64)
    for name in ROBOT_METHODS:
        u = make_handler(name, scene_fields(specs), robot=panda)(q, v)
        assert u.shape == q.shape and torch.isfinite(u).all(), name
    cbf = make_handler("cbf", scene_fields(specs), robot=panda)
    assert isinstance(cbf, CBFQP) and cbf.constraints.num_pairs_rows == panda.num_points  # one row per point


def test_arm_speed_rows_time_calls_at_alternating_configurations(monkeypatch):
    """`casf bench speed --arm-only`: one row per (method, batch); no timed call repeats the last q, so the
    kinematics and distance memos never answer (a control loop's every call is at a new configuration)."""
    from casf.bench import speed
    from casf.robots.constraints import RobotConstraints

    seen = []
    original = RobotConstraints.rows_t
    monkeypatch.setattr(RobotConstraints, "rows_t", lambda self, qt, *frames: seen.append(qt.clone()) or original(self, qt, *frames))
    rows = speed.run_arm_speed(robots=("panda",), obstacles=2, batches=(1, 3), methods=("casf-barrier",), min_time=0.01)
    assert [(r["method"], r["batch"]) for r in rows] == [("casf-barrier", 1), ("casf-barrier", 3)]
    assert all(r["us_per_call"] > 0 and r["points"] == 105 for r in rows)
    assert len(seen) > 4 and not any(a.shape == b.shape and torch.equal(a, b) for a, b in itertools.pairwise(seen))


def test_scene_json_builds_the_same_obstacles_in_mujoco_and_casf(tmp_path):
    """Tiny probe spheres around each obstacle: MuJoCo's distance plus the probe radius is the casf field's distance."""
    specs = [{"type": "sphere", "center": [0.5, 0.0, 0.5], "radius": 0.05},
             {"type": "box", "center": [0.4, 0.3, 0.3], "half_extents": [0.05, 0.1, 0.2],
              "rotation": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]},
             {"type": "cylinder", "center": [0.3, -0.3, 0.4], "axis": [0, 1, 1], "radius": 0.04, "half_height": 0.1},
             {"type": "capsule", "a": [0.6, 0.2, 0.1], "b": [0.6, -0.2, 0.3], "radius": 0.03}]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"obstacles": specs}))
    fields = scene_fields(load_obstacles(path))
    g = torch.Generator().manual_seed(9)
    spec = mujoco.MjSpec()
    names = add_obstacles(spec, specs)
    probes = []
    for i, obstacle in enumerate(specs):
        centre = torch.tensor(obstacle.get("center", obstacle.get("a")), dtype=F64)
        for j in range(20):
            x = centre + 0.15 * torch.randn(3, generator=g, dtype=F64)
            spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[1e-3, 0, 0], pos=x.tolist(), name=f"probe{i}_{j}")
            probes.append((i, j, x))
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    fromto = np.zeros(6)
    for i, j, x in probes:
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, names[i])
        probe = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"probe{i}_{j}")
        d_mujoco = mujoco.mj_geomDistance(model, data, probe, geom, 1.0, fromto) + 1e-3
        d_casf = fields[i](x[None]).item()
        if d_casf > 0.002:  # outside (MuJoCo's penetration depth is not the signed distance inside)
            assert abs(d_mujoco - d_casf) < 1e-4, (specs[i]["type"], d_mujoco, d_casf)


def test_bad_input_gives_clear_errors(panda, tmp_path):
    with pytest.raises(ValueError, match="unknown robot 'kuka'"):
        Robot.load("kuka")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body><joint type='hinge'/></body></worldbody")
    with pytest.raises(ValueError, match="bad.xml: MuJoCo could not load the model"):
        Robot.load(bad)
    with pytest.raises(FileNotFoundError, match="robot model file not found"):
        Robot.load(tmp_path / "missing.xml")
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\)"):
        panda.body_points(torch.zeros(3, 6, dtype=F64))
    with pytest.raises(ValueError, match="obstacles\\[0\\]: type must be one of"):
        load_obstacles({"obstacles": [{"type": "torus"}]})
    with pytest.raises(ValueError, match="workspace fields must be 3-D"):
        PullbackCASF(panda, [Sphere([0.0, 0.0], 0.1)])
    assert math.isfinite(float(panda.point_radius.max()))


def test_full_pullback_also_slows_sliding_along_the_obstacle_and_normal_does_not(panda):
    """The paper's J_iᵀ M_x,i J_i (with the identity) brakes tangential elbow motion; the default normal-only term barely."""
    from casf.plots.robot_figure import elbow_obstacle

    centre, elbow = elbow_obstacle(panda, 0.05, clearance=0.02)
    q = panda.home[None].clone()
    x, jac = panda.points_and_jacobians(q)
    sel = panda.point_link == elbow
    x_e, j_e = x[0, sel].mean(0), jac[0, sel].mean(0)
    n = torch.nn.functional.normalize(x_e - centre, dim=0)
    ratios = {}
    tangential = torch.nn.functional.normalize(torch.linalg.cross(n, torch.tensor([1.0, 0, 0], dtype=F64)), dim=0)
    for name, direction in (("tangential", tangential), ("approach", -n)):
        v = torch.linalg.pinv(j_e) @ direction
        v = (v / v.norm())[None]
        for pullback in ("normal", "full"):
            u = PullbackCASF(panda, [Sphere(centre.tolist(), 0.05)], schedule="barrier", pullback=pullback)(q, v)
            ratios[name, pullback] = float((j_e @ u[0]) @ direction / ((j_e @ v[0]) @ direction))
    assert ratios["tangential", "normal"] > 0.9 and ratios["tangential", "full"] < 0.8
    assert ratios["approach", "normal"] < 0.9 and ratios["approach", "full"] < 0.9
    with pytest.raises(ValueError, match="not with directional"):
        PullbackCASF(panda, [Sphere(centre.tolist(), 0.05)], pullback="full", directional=True)
    full = PullbackCASF(panda, [Sphere(centre.tolist(), 0.05)], schedule="paper", beta=0.3, pullback="full")
    extra = full.constraints.rows_t(q.T.contiguous()).extra  # the identity's stiffness on the tangent rows, in q's float64
    assert extra.dtype == F64 and (extra == 1.3).sum() == 2 * full.num_pair_rows


TOY_ARM = """<mujoco model="toy">
  <worldbody>
    <body name="base">
      <joint name="slide" type="slide" axis="1 0 0" range="-0.5 0.5"/>
      <geom type="box" size="0.05 0.05 0.05" contype="1" conaffinity="1"/>
      <body name="upper" pos="0 0 0.1">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-2 2"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.3" size="0.03" contype="1" conaffinity="1"/>
        <body name="lower" pos="0 0 0.3" quat="0.9238795 0 0.3826834 0">
          <joint name="elbow" type="hinge" axis="0 1 0" pos="0 0 0.01"/>
          <geom type="cylinder" fromto="0 0 0 0 0 0.25" size="0.02" contype="1" conaffinity="1"/>
          <geom type="sphere" pos="0 0 0.27" size="0.035" contype="1" conaffinity="1"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>"""


def test_any_mjcf_loads_with_slides_primitives_and_unlimited_joints(tmp_path):
    path = tmp_path / "toy.xml"
    path.write_text(TOY_ARM)
    toy = Robot.load(path)
    assert toy.dof == 3 and toy.joint_names == ["slide", "shoulder", "elbow"] and toy.model_path == path
    assert toy.joint_limits.upper[2] > 1e5  # the elbow is unlimited
    q = torch.tensor([[0.2, 0.4, -0.7], [0.0, -0.3, 1.2], [0.1, 0.1, 0.1], [0.3, 0.2, 0.5], [-0.2, 0.9, 0.0]], dtype=F64)
    x, jac = toy.points_and_jacobians(q)  # torch (5 > 4) and MuJoCo paths
    x_small, jac_small = toy.points_and_jacobians(q[:1])
    assert torch.allclose(x[:1], x_small, atol=1e-10) and torch.allclose(jac[:1], jac_small, atol=1e-10)
    auto = torch.autograd.functional.jacobian(lambda z: toy.body_points(z[None])[0], q[0])
    assert torch.allclose(auto, jac[0], atol=1e-10)
    assert torch.allclose(jac[0, :, :, 0], torch.tensor([1.0, 0.0, 0.0], dtype=F64).expand(toy.num_points, 3))  # the slide
    shaper = PullbackCASF(toy, [Sphere([0.3, 0.0, 0.45], 0.05)], schedule="barrier")
    assert torch.isfinite(shaper(q, torch.randn(5, 3, dtype=F64))).all()


def test_the_robot_figure_puts_its_obstacle_just_above_the_elbow(tmp_path):
    """`casf plot robot`: the sphere sits 1 cm above the elbow link's highest covering sphere, and the figure is drawn."""
    import imageio.v3 as iio

    from casf.plots.robot_figure import elbow_obstacle, plot_robot

    robot = Robot.load("panda")
    centre, elbow = elbow_obstacle(robot, 0.05)
    sel = robot.point_link == elbow
    points = robot.body_points(robot.home[None])[0][sel]
    gaps = (points - centre).norm(dim=-1) - robot.point_radius[sel] - 0.05
    assert float(gaps.min()) == pytest.approx(0.01, abs=1e-6) and float(centre[2]) > float(points[:, 2].max())
    image = iio.imread(plot_robot("panda", tmp_path / "panda.png"))
    assert image.ndim == 3 and image.std() > 5


def test_compiled_whole_body_shaping_keeps_the_robots_kinematics_outside_its_graph(panda):
    """torch.compile's stage of a robot's shaper gets the frames from ``prepare_t`` (MuJoCo's C kinematics at a small
    batch), so no graph break cuts it; it shapes as the eager shaper does."""
    specs, _ = elbow_scene(panda)
    fields = scene_fields(specs)
    q, v = random_q(panda, 1, 7, spread=0.1), torch.randn(1, panda.dof, generator=torch.Generator().manual_seed(7), dtype=F64)
    eager = PullbackCASF(panda, fields, schedule="barrier")
    compiled = PullbackCASF(panda, fields, schedule="barrier", compile=True)
    qt = q.T.contiguous()
    assert torch.equal(compiled.constraints.rows_t(qt, compiled.constraints.prepare_t(qt)).d, compiled.constraints.rows_t(qt).d)
    counters.clear()
    shaped = compiled(q, v)
    assert not counters["graph_break"], dict(counters["graph_break"])
    assert torch.allclose(shaped, eager(q, v), rtol=1e-9, atol=1e-12)
