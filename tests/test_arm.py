"""Manipulation under MuJoCo physics: the expert's demonstrations, the tracking controller, the scenarios,
short benchmark episodes per robot, the `casf` arm commands and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from casf.arm.avoidability import TOLERANCE, avoidable_placements, hand_path_deviation
from casf.arm.demos import PERTURBED_RAMP, PERTURBED_TIME, command_noise, expert_plans, generate_demos, load_demos, recipe, save_demos
from casf.arm.policy import REALTIME_STEPS_PER_ACTION, REALTIME_SUBSTEPS, arm_config, load_arm_policy, train_arm
from casf.arm.scenarios import EE_CLEAR, place_obstacles
from casf.arm.sim import ArmSim
from casf.arm.tasks import TASKS
from casf.bench.arm import episode_seeds, paired_comparisons, run_arm, save_trajectories
from casf.cli import main
from casf.eval.stats import wilson_interval
from casf.robots import Robot
from casf.robots.scene import MujocoScene

ROWS = ("robot", "task", "scenario", "method", "episodes", "collision_rate", "max_penetration", "min_clearance", "success_rate",
        "path_length", "deviation", "joint_limit_violations", "step_ms")


@pytest.fixture(scope="module")
def panda():
    return Robot.load("panda")


@pytest.fixture(scope="module")
def ur5e():
    return Robot.load("ur5e")


@pytest.fixture(scope="module")
def tiny_policy(panda, tmp_path_factory):
    """A Panda hammer policy trained for a few hundred steps on 6 demonstrations: (policy folder, demos path)."""
    folder = tmp_path_factory.mktemp("arm")
    demos = generate_demos(panda, "hammer", count=6)
    path = save_demos(demos, folder / "demos.safetensors")
    train_arm(demos, folder / "policy", arm_config(demos, steps=300, hidden=64, depth=2, warmup_steps=20), progress=False)
    return folder / "policy", path


@pytest.mark.parametrize("task", TASKS)
def test_the_scripted_expert_succeeds_on_every_task_under_physics(panda, task):
    demos = generate_demos(panda, task, count=2)
    assert demos.attempts == 2 and len(demos.seeds) == 2  # each kept replay succeeded (run_episode judges)
    for q in demos.targets:
        assert np.isfinite(q).all() and q.shape[1] == 7
        # joint targets move smoothly (IK warm-started along the path), after the first steps, which turn the redundant
        # joints towards the drawn posture (up to a third of its offset per step: 0.26 rad on the shelf's 0.6 rad spread)
        steps = np.abs(np.diff(q, axis=0))
        assert steps[5:].max() < 0.15 and steps.max() < 0.3


def test_demonstrations_round_trip_and_the_ur5e_expert_succeeds(ur5e, tmp_path):
    demos = generate_demos(ur5e, "pillar", count=2, seed=1)
    loaded = load_demos(save_demos(demos, tmp_path / "d.safetensors"))
    assert (loaded.robot, loaded.task, loaded.seeds) == ("ur5e", "pillar", demos.seeds)
    for a, b in zip(loaded.targets, demos.targets):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(FileNotFoundError, match="demonstrations not found"):
        load_demos(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="d.json is not a demonstrations file"):
        load_demos(tmp_path / "d.json")
    sidecar = tmp_path / "d.json"  # metadata edited by hand: a missing dt, then a negative one
    meta = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({k: v for k, v in meta.items() if k != "dt"}))
    with pytest.raises(ValueError, match="lacks dt"):
        load_demos(tmp_path / "d.safetensors")
    sidecar.write_text(json.dumps({**meta, "dt": -1}))
    with pytest.raises(ValueError, match="dt must be > 0, got -1"):
        load_demos(tmp_path / "d.safetensors")
    for bad in ({**meta, "seeds": 5}, {**meta, "dt": "abc"}):
        sidecar.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="the demonstrations' JSON has a bad dt, seeds"):
            load_demos(tmp_path / "d.safetensors")


def test_perturbed_demonstrations_leave_the_plan_and_are_labelled_with_it(panda, tmp_path):
    demos = generate_demos(panda, "hammer", count=1, perturbed=1, noise=0.03)
    assert demos.perturbed == 1 and len(demos.seeds) == 2 and demos.seeds[1] != demos.seeds[0]
    _, (plan,) = expert_plans(panda, "hammer", demos.seeds[1:])
    np.testing.assert_array_equal(demos.targets[1], plan[1:])  # the label is the clean plan ...
    clean = generate_demos(panda, "hammer", count=1, seed=0)
    np.testing.assert_array_equal(clean.observations[0], demos.observations[0])  # (the clean ones are unchanged)
    q = demos.observations[1][:, :7]
    assert np.abs(q[1:] - plan[1:len(q)]).max() > 0.03  # ... while the arm was driven off it
    loaded = load_demos(save_demos(demos, tmp_path / "p.safetensors"))
    assert loaded.perturbed == 1 and loaded.seeds == demos.seeds


def test_the_posture_spread_moves_the_arm_and_keeps_the_hand_path(panda):
    seeds = [3, 4, 5, 6]
    _, homes = expert_plans(panda, "pillar", seeds, posture_noise=0.0)
    shift = {}
    for noise in (0.3, 0.6):
        _, plans = expert_plans(panda, "pillar", seeds, posture_noise=noise)
        shift[noise] = np.mean([np.abs(p - h).max() for p, h in zip(plans, homes)])
        for p, h in zip(plans, homes):
            hand = panda.ee_point(torch.from_numpy(p[1:])) - panda.ee_point(torch.from_numpy(h[1:]))
            assert hand.norm(dim=-1).max() < 0.01  # the same hand path, to the IK's residual
    assert 0.05 < shift[0.3] < shift[0.6]


def test_the_shelf_recipe_is_the_default_and_is_recorded(panda, tmp_path):
    demos = generate_demos(panda, "shelf", count=1)
    assert demos.posture_noise == recipe("panda", "shelf").posture_noise == 0.6
    assert recipe("panda", "hammer").posture_noise == recipe("ur5e", "shelf").posture_noise == 0.3
    _, (plan,) = expert_plans(panda, "shelf", demos.seeds, posture_noise=0.6)
    np.testing.assert_array_equal(demos.targets[0], plan[1:])
    assert load_demos(save_demos(demos, tmp_path / "s.safetensors")).posture_noise == 0.6
    assert arm_config(demos).steps == recipe("panda", "shelf").train_steps == 6000
    assert arm_config(generate_demos(panda, "hammer", count=1)).steps == 3000
    assert generate_demos(panda, "hammer", count=1, posture_noise=0.6).posture_noise == 0.6


def test_command_noise_is_seeded_faded_in_and_of_the_stated_size():
    eta = command_noise(7, 4000, seed=3, noise=0.05)
    np.testing.assert_array_equal(eta, command_noise(7, 4000, seed=3, noise=0.05))
    assert not np.array_equal(eta, command_noise(7, 4000, seed=4, noise=0.05))
    assert (eta[0] == 0).all() and np.abs(eta[1]).max() < 0.05 / PERTURBED_RAMP * 3
    assert 0.04 < eta[1000:].std() < 0.06  # stationary std σ
    lag1 = np.corrcoef(eta[1000:-1].ravel(), eta[1001:].ravel())[0, 1]
    assert abs(lag1 - np.exp(-0.05 / PERTURBED_TIME)) < 0.01  # correlated over τ, not white: a smooth push


def test_the_computed_torque_controller_tracks_a_ramp(panda):
    sim = ArmSim(panda, [])
    sim.reset(panda.home.numpy())
    target = panda.home.numpy().copy()
    for _ in range(20):
        target[1] += 0.02  # 0.4 rad/s on the shoulder
        sim.command(target)
        sim.step()
    assert np.abs(sim.q() - target).max() < 0.01
    with pytest.raises(ValueError, match="finite"):
        sim.command(np.full(7, np.nan))


def test_a_contact_between_two_control_steps_counts_as_a_collision(panda):
    """A fast base turn skims a sphere placed 2 mm inside the hand's kinematic sweep: the physics' contact at a
    sub-step is recorded, though MuJoCo's distance at every period's end reads clear."""
    import mujoco

    qa = panda.home.numpy().copy()
    qb = qa.copy()
    qb[0] += 0.2
    free = MujocoScene(panda, [])
    free.data.qpos[free.qpos] = 0.5 * (qa + qb)
    mujoco.mj_kinematics(free.model, free.data)
    ee = free.data.xpos[panda.ee_index].copy()
    radial = np.array([ee[0], ee[1], 0.0]) / np.linalg.norm(ee[:2])
    centre = (ee + 0.06 * radial).tolist()
    probe = MujocoScene(panda, [{"type": "sphere", "center": centre, "radius": 1e-3}])
    sweep = probe.clearance(qa + np.linspace(0, 1, 101)[:, None] * (qb - qa), distmax=5.0) + 1e-3
    sim = ArmSim(panda, [{"type": "sphere", "center": centre, "radius": float(sweep.min() + 0.002)}])
    sim.reset(qa)
    ends, periods = [], []
    for _ in range(4):
        sim.command(qb)
        sim.step()
        ends.append(sim.clearance())
        periods.append(sim.period_clearance())
    assert min(ends) > 0 and min(periods) < 0 and all(p <= e for p, e in zip(periods, ends))
    assert sum(p < e for p, e in zip(periods, ends)) == 1  # only the period with the contact reads lower


def test_bad_arm_inputs_name_what_is_wrong(panda):
    from casf.arm.handlers import arm_handler

    scene = MujocoScene(panda, [{"type": "sphere", "center": [0.3, 0.0, 0.6], "radius": 0.1}])
    with pytest.raises(ValueError, match=r"q has a non-finite entry nan at index \(0, 2\)"):
        scene.clearance(np.where(np.arange(7) == 2, np.nan, panda.home.numpy()))  # NaN had read as far away
    with pytest.raises(ValueError, match=r"q must have shape \(N, 7\)"):
        scene.clearance(np.zeros((2, 3, 7)))
    for q0 in (np.zeros(6), np.full(7, np.nan)):
        with pytest.raises(ValueError, match="q0 must be 7 finite joint values"):
            ArmSim(panda, []).reset(q0)
    with pytest.raises(ValueError, match="home has a non-finite entry"):
        Robot.load("panda", home=[float("nan")] * 7)
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        arm_handler("casf-barrier", [], panda, "nope", 0.01)
    empty = torch.zeros(0, 7, dtype=torch.float64)
    assert panda.body_points(empty).shape == (0, panda.point_local.shape[0], 3) and panda.ee_point(empty).shape == (0, 3)


def test_body_obstacles_meet_the_arm_but_stay_out_of_the_end_effectors_range(panda):
    seeds, placed = episode_seeds(panda, "pillar", "body", 4)  # the first seeds that admit a placement
    assert len(set(seeds)) == 4 and min(seeds) >= 100_000
    _, plans = expert_plans(panda, "pillar", seeds)
    for obstacles, plan in zip(placed, plans):
        assert len(obstacles) == 1
        centre, radius = torch.tensor(obstacles[0]["center"], dtype=torch.float64), obstacles[0]["radius"]
        q = torch.from_numpy(plan)
        ee_gap = ((panda.ee_point(q) - centre).norm(dim=-1) - radius).min()
        body_gap = MujocoScene(panda, obstacles).clearance(plan).min()  # MuJoCo's distance, robot to obstacle
        assert ee_gap >= EE_CLEAR and body_gap < 0  # following the expert, a link runs into it; the hand never comes near
    ee_placed = place_obstacles(panda, "pillar", "ee", seeds[:1])[0]
    plan_ee = panda.ee_point(torch.from_numpy(plans[0]))
    assert ((plan_ee - torch.tensor(ee_placed[0]["center"], dtype=torch.float64)).norm(dim=-1) < ee_placed[0]["radius"]).any()


def test_the_avoidability_oracle_clears_a_panda_body_obstacle_and_not_one_on_the_hands_path(panda):
    seeds, placed = episode_seeds(panda, "pillar", "body", 1)
    ee_placed = place_obstacles(panda, "pillar", "ee", seeds)
    _, plans = expert_plans(panda, "pillar", seeds * 2)
    obstacles = placed + ee_placed
    centres = torch.tensor([o[0]["center"] for o in obstacles], dtype=torch.float64)
    radii = torch.tensor([o[0]["radius"] for o in obstacles], dtype=torch.float64)
    deviation, clearance, path = hand_path_deviation(panda, torch.from_numpy(np.stack(plans)), centres, radii)
    assert deviation[0] <= TOLERANCE < deviation[1]  # a link can step aside; the hand cannot pass through its own obstacle
    assert (clearance >= 0).all()
    assert MujocoScene(panda, placed[0]).clearance(path[0].numpy()).min() > 0  # MuJoCo agrees: the oracle's arm is clear
    assert MujocoScene(panda, placed[0]).clearance(plans[0]).min() < 0  # and the expert's was not
    assert avoidable_placements(panda, plans, [placed[0], ee_placed[0]]) == [True, False]
    assert avoidable_placements(panda, plans, [[], placed[0] * 2]) == [None, None]  # no sphere, or several: not judged
    with pytest.raises(ValueError, match="one sphere per plan"):
        hand_path_deviation(panda, torch.from_numpy(np.stack(plans)), centres[:1], radii[:1])
    with pytest.raises(ValueError, match="one plan per placement"):
        avoidable_placements(panda, plans, placed)


def test_body_avoidable_keeps_the_body_obstacles_that_the_ur5e_can_avoid(ur5e):
    seeds = list(range(100_000, 100_006))
    body = place_obstacles(ur5e, "pillar", "body", seeds)
    avoid = place_obstacles(ur5e, "pillar", "body-avoidable", seeds)
    assert all(a is None or a == b for a, b in zip(avoid, body))  # the same obstacle where it is kept
    assert [s for s, a in zip(seeds, avoid) if a is not None] == [100_005]  # the upper arm cannot dodge the others
    with pytest.raises(ValueError, match="only 1 of the 6 seeds from 100000 admit a 'body-avoidable' placement"):
        episode_seeds(ur5e, "pillar", "body-avoidable", 2, max_seeds=6)


def test_short_benchmark_episodes_under_physics_write_rows_and_trajectories(panda, tiny_policy, tmp_path):
    policy = load_arm_policy(tiny_policy[0], "panda", "hammer")
    assert (policy.config.steps_per_action, policy.max_substeps) == (REALTIME_STEPS_PER_ACTION, REALTIME_SUBSTEPS) == (1, 4)
    rows, runs = run_arm(panda, "hammer", "body", policy, episodes=1, methods=["none", "casf-barrier", "cbf"], progress=False,
                         log=lambda line: None)
    assert [r["method"] for r in rows] == ["none", "none", "casf-barrier", "cbf"] and rows[0]["scenario"] == "free (reference)"
    for row in rows:
        assert set(ROWS) <= set(row) and all(np.isfinite(row[k]) for k in ROWS[4:] if k != "deviation")
        assert row["step_ms_max"] >= row["step_ms"] > 0  # the worst control step beside the mean
    assert rows[1]["ee_min_distance"] >= EE_CLEAR - 0.05  # the unshaped hand stays far from the body obstacle
    for row in rows:  # 95 % intervals around the rates, per-episode values on the benchmark's seeds
        n = len(runs.seeds)
        assert row["success_ci95"] == list(wilson_interval(round(n * row["success_rate"]), n))
        assert row["collision_ci95"] == list(wilson_interval(round(n * row["collision_rate"]), n))
        assert row["per_episode"]["seed"] == runs.seeds and row["per_episode"]["collision"] == [row["collision_rate"] == 1.0]
        assert row["per_episode"]["avoidable"] == [row["avoidable_rate"] == 1.0]  # the oracle's verdict on the obstacle
        assert row["success_rate_avoidable"] == (row["success_rate"] if row["avoidable_rate"] == 1.0 else None)
    pairs = paired_comparisons(rows)
    assert [(p["method"], p["against"]) for p in pairs] == [("casf-barrier", b) for b in ("reference", "none", "cbf")]
    for p in pairs:
        against = rows[0] if p["against"] == "reference" else next(r for r in rows[1:] if r["method"] == p["against"])
        assert p["collision_difference"] == rows[2]["collision_rate"] - against["collision_rate"]
    assert rows[2]["params"]["track"] == 1.0  # the Panda hammer's hand tracking (casf.arm.handlers.TRACK)
    written = save_trajectories(tmp_path / "sub" / "t", panda, "hammer", "body", runs)  # no suffix, no folder yet
    assert written == tmp_path / "sub" / "t.npz"  # the file numpy writes, as the CLI reports it
    data = np.load(written)
    assert data["casf-barrier/q"].shape[0] == 1 and data["casf-barrier/q"].shape[2] == 7
    assert str(data["robot"]) == "panda" and json.loads(str(data["obstacles"]))[0][0]["type"] == "sphere"


def test_one_ur5e_episode_end_to_end(ur5e, tmp_path):
    demos = generate_demos(ur5e, "hammer", count=3)
    policy = train_arm(demos, tmp_path / "p", arm_config(demos, steps=50, hidden=32, depth=1, warmup_steps=5), progress=False)
    rows, runs = run_arm(ur5e, "hammer", "free", policy, episodes=1, methods=["casf-barrier"], progress=False, log=lambda line: None,
                         track=0.5)
    q = torch.as_tensor(runs.results["casf-barrier"][0].q)
    assert q.shape[1] == 6 and len(q) > 10 and torch.isfinite(q).all()
    assert rows[1]["joint_limit_violations"] == 0 and ur5e.joint_limits(q).min() > -1e-3  # measured q, under physics
    assert rows[1]["params"]["track"] == 0.5  # the override reaches the handler's parameters


def test_arm_commands_report_user_errors_in_one_line(tiny_policy, tmp_path, capsys):
    policy, demos = tiny_policy
    bad_scene = tmp_path / "bad.json"
    bad_scene.write_text("{not json")
    cases = [
        (["gen-demos", "--task", "juggle"], "unknown task 'juggle'"),
        (["gen-demos", "--robot", "kuka"], "unknown robot 'kuka'"),
        (["gen-demos", "--task", "hammer", "--perturbed", "-1"], "--perturbed must be >= 0"),
        (["gen-demos", "--task", "hammer", "--posture-noise", "-1"], "--posture-noise must be a finite number >= 0, got -1.0"),
        (["train", "arm", "--robot", "ur5e", "--task", "hammer", "--demos", str(demos), "--out", str(tmp_path / "x")],
         "holds panda/hammer demonstrations"),
        (["train", "arm", "--task", "hammer", "--demos", str(tmp_path / "none"), "--out", str(tmp_path / "x")],
         "demonstrations not found"),
        (["bench", "arm", "--robot", "ur5e", "--task", "hammer", "--policy", str(policy)], "policy for robot 'panda'"),
        (["bench", "arm", "--task", "hammer", "--policy", str(policy), "--scenario", str(bad_scene)], "not valid JSON"),
        (["bench", "arm", "--task", "hammer", "--policy", str(policy), "--scenario", "nowhere"], "unknown scenario"),
        (["bench", "arm", "--task", "hammer", "--policy", str(policy), "--track", "2"], "--track must be in [0, 1]"),
        (["run", "--robot", "panda", "--task", "hammer", "--policy", str(policy)], "exactly one of --host"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        err = capsys.readouterr().err
        assert stop.value.code == 2 and message in err and err.count("\n") == 1, (argv, err)


def test_casf_run_streams_to_the_simulated_arm_through_the_rtde_interface(tiny_policy, capsys):
    main(["run", "--robot", "panda", "--task", "hammer", "--policy", str(tiny_policy[0]), "--sim", "--steps", "10"])
    out = capsys.readouterr().out
    assert "finished: 10 steps at 20 Hz" in out and "MuJoCo clearance" in out
    engulf = tiny_policy[0].parent / "engulf.json"  # a sphere round the whole arm: refused before any command
    engulf.write_text(json.dumps({"obstacles": [{"type": "sphere", "center": [0.0, 0.0, 0.5], "radius": 0.6}]}))
    with pytest.raises(SystemExit) as stop:
        main(["run", "--robot", "panda", "--task", "hammer", "--policy", str(tiny_policy[0]), "--sim", "--scene", str(engulf)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "the arm starts inside an obstacle of the scene" in err and err.count("\n") == 1, err
    long = tiny_policy[0].parent / "long.json"  # the wrong number of task features: refused before any arm is connected
    long.write_text(json.dumps({"features": [0.0] * 32}))
    with pytest.raises(SystemExit) as stop:
        main(["run", "--robot", "panda", "--task", "hammer", "--policy", str(tiny_policy[0]), "--sim", "--scene", str(long)])
    err = capsys.readouterr().err
    assert stop.value.code == 2 and "task features after the joints, the scene gives 32" in err, err
