"""`casf gen-demos`, `train arm`, `bench arm`, `bench arm-barrier` and `run`: the arms, simulated and real (a UR over RTDE)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from casf.cli.args import Commands, note_resume, positive, suffixed

ARM_ROBOTS = ("panda", "ur5e")
# joint speed limits (rad/s) of the real arms, base to wrist
VELOCITY_LIMITS = {"panda": (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61), "ur5e": (3.1416,) * 6}


def _robot_name(name: str) -> str:
    if name not in ARM_ROBOTS:
        raise ValueError(f"unknown robot {name!r}; the arm tasks have {', '.join(ARM_ROBOTS)}")
    return name


def _robot(name: str):
    """The robot, loaded (seconds to a minute: every check of the command's options comes first)."""
    from casf.robots import Robot

    return Robot.load(_robot_name(name))


def _task(name: str) -> str:
    from casf.arm.tasks import TASKS

    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    return name


def cmd_gen_demos(args: argparse.Namespace) -> None:
    from tqdm.auto import tqdm

    from casf.arm.demos import PERTURBED_NOISE, generate_demos, recipe, save_demos
    from casf.checks import require_number

    task = _task(args.task)
    noise = PERTURBED_NOISE if args.noise is None else args.noise
    count = recipe(_robot_name(args.robot), task).count if args.count is None else args.count
    positive(args, "count")
    if args.perturbed < 0:
        raise ValueError(f"--perturbed must be >= 0, got {args.perturbed}")
    require_number(noise, "--noise", positive=True)
    if args.posture_noise is not None:
        require_number(args.posture_noise, "--posture-noise")
    out = args.out or f"{args.robot}_{task}.safetensors"
    suffixed(out, ".safetensors", "--out")
    robot = _robot(args.robot)
    bar = tqdm(total=count + args.perturbed, desc=f"demos {args.robot}/{task}", disable=args.no_progress)

    def progress(kept: int, attempts: int) -> None:
        bar.n = kept
        bar.set_postfix(attempts=attempts)
        bar.refresh()

    demos = generate_demos(robot, task, count, seed=args.seed, progress=progress, perturbed=args.perturbed, noise=noise,
                           posture_noise=args.posture_noise)
    bar.close()
    print(f"wrote {save_demos(demos, out)}: {len(demos.seeds)} demonstrations ({demos.perturbed} perturbed) kept of "
          f"{demos.attempts} expert replays (posture spread {demos.posture_noise:g} rad)")


def cmd_train_arm(args: argparse.Namespace) -> None:
    from casf.arm.demos import load_demos
    from casf.arm.policy import arm_config, train_arm

    demos = load_demos(args.demos)
    if demos.robot != args.robot or demos.task != args.task:
        raise ValueError(f"{args.demos} holds {demos.robot}/{demos.task} demonstrations, not {args.robot}/{args.task}")
    overrides = {k: v for k, v in (("steps", args.steps), ("hidden", args.hidden), ("seed", args.seed)) if v is not None}
    note_resume(args)
    policy = train_arm(demos, args.out, arm_config(demos, **overrides), resume=args.resume, progress=not args.no_progress,
                       time_budget=args.time_budget)
    print(f"wrote {Path(args.out) / 'policy.safetensors'} ({policy.config.steps} steps configured)")


def cmd_bench_arm(args: argparse.Namespace) -> None:
    if args.plots or args.video:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede mujoco's import
    from casf.arm.policy import arm_policy_path, load_arm_policy
    from casf.arm.scenarios import SCENARIOS
    from casf.bench.arm import format_table, paired_comparisons, run_arm, save_trajectories
    from casf.bench.report import write_report
    from casf.checks import require_number
    from casf.eval.stats import format_paired
    from casf.methods import ROBOT_METHODS
    from casf.robots.scene import load_obstacles

    _robot_name(args.robot)
    task = _task(args.task)
    if args.scenario not in SCENARIOS:
        if not Path(args.scenario).is_file():
            raise ValueError(f"unknown scenario {args.scenario!r}: {', '.join(SCENARIOS)}, or a scene JSON file")
        if not load_obstacles(args.scenario):
            raise ValueError(f"scene file {args.scenario} holds no obstacles; for episodes without any give --scenario free")
    if args.episodes < 1 or args.max_seeds < args.episodes:
        raise ValueError(f"need 1 <= --episodes <= --max-seeds, got {args.episodes} and {args.max_seeds}")
    methods = args.methods.split(",") if args.methods else list(ROBOT_METHODS)
    unknown = [m for m in methods if m not in ROBOT_METHODS]
    if unknown:
        raise ValueError(f"unknown method {unknown[0]!r}; choose from {', '.join(ROBOT_METHODS)}")
    budget, track = _budget(args.budget_ms), _track(args.track)
    require_number(args.margin, "--margin")
    arm_policy_path(args.policy, args.robot, task)  # its files and what it was trained for, before the robot loads
    robot = _robot(args.robot)
    policy = load_arm_policy(args.policy, args.robot, task)
    policy.substep_budget = budget
    rows, runs = run_arm(robot, task, args.scenario, policy, args.episodes, methods, margin=args.margin,
                         log=lambda line: print(line, file=sys.stderr, flush=True), progress=not args.no_progress,
                         track=track, max_seeds=args.max_seeds)
    print(format_table(rows))
    paired = paired_comparisons(rows)
    if paired:
        print(format_paired(paired))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=runs.seeds[0], task="arm", seeds=runs.seeds, paired=paired)
        print(f"wrote {path}")
    if args.trajectories:
        print(f"wrote {save_trajectories(args.trajectories, robot, task, args.scenario, runs)}")
    if args.plots or args.video:
        from casf.plots.arm_rollouts import plot_arm_rollouts

        for path in plot_arm_rollouts(robot, task, args.scenario, runs, Path(args.plots or "."), video=args.video):
            print(f"wrote {path}")


def cmd_bench_arm_barrier(args: argparse.Namespace) -> None:
    from casf.bench.arm_barrier import BARRIER_METHODS, run_arm_barrier
    from casf.bench.report import write_report

    methods = args.methods.split(",") if args.methods else list(BARRIER_METHODS)
    unknown = [m for m in methods if m not in BARRIER_METHODS]
    if unknown:
        raise ValueError(f"unknown method {unknown[0]!r}; choose from {', '.join(BARRIER_METHODS)}")
    positive(args, "rollouts", "steps", "dt")
    rows = run_arm_barrier(args.robot, methods, rollouts=args.rollouts, steps=args.steps, dt=args.dt, seed=args.seed,
                           progress=None if args.no_progress else (lambda line: print(line, file=sys.stderr, flush=True)))
    print("| method | rollouts | collision rate | max penetration (mm) | min clearance (mm) | joint-limit crossings | mean h / dt |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['method']} | {r['rollouts']} | {r['collision_rate']:.3f} | {1000 * r['max_penetration']:.1f} | "
              f"{1000 * r['min_clearance']:.2f} | {r['joint_limit_crossings']} | {r['mean_step_fraction']:.2f} |")
    if args.json:
        print(f"wrote {write_report(args.json, rows, command=args.command_line, seed=args.seed, task='arm-barrier')}")


def cmd_run(args: argparse.Namespace) -> None:
    import numpy as np

    from casf.arm.demos import start_configuration, task_origin
    from casf.arm.handlers import arm_handler
    from casf.arm.policy import arm_policy_path, load_arm_policy
    from casf.arm.sim import ArmSim
    from casf.arm.tasks import TaskProgress, sample_task
    from casf.checks import require_number
    from casf.deploy import ServoSettings, SimRTDE, StreamingController, connect_ur
    from casf.robots.scene import MujocoScene, load_obstacles

    name, task = _robot_name(args.robot), _task(args.task)
    if bool(args.host) == bool(args.sim):
        raise ValueError("give exactly one of --host IP (a real arm) and --sim (MuJoCo behind the same interface)")
    if args.host and name != "ur5e":
        raise ValueError(f"--host drives a Universal Robots arm over RTDE: --robot ur5e, got {name!r} (use --sim for it)")
    require_number(args.margin, "--margin")
    budget, track = _budget(args.budget_ms), _track(args.track)
    try:
        scene = json.loads(Path(args.scene).read_text()) if args.scene else {"obstacles": []}
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read scene {args.scene}: {err}") from None
    if args.scene and not isinstance(scene, dict):
        raise ValueError(f"{args.scene}: a scene is {{\"obstacles\": [...], \"features\": [...]}}")
    obstacles = load_obstacles(scene) if scene.get("obstacles") else []
    features = scene.get("features")
    if features is not None and not (isinstance(features, list)
                                     and all(isinstance(f, (int, float)) and not isinstance(f, bool) for f in features)):
        raise ValueError(f"{args.scene}: \"features\" must be a list of numbers, got {features!r}")
    arm_policy_path(args.policy, name, task)  # after the cheap checks of the scene, before the robot loads
    robot = _robot(name)
    progress = TaskProgress(sample_task(task, task_origin(robot), args.seed))
    observe_features = (lambda: list(features)) if features is not None else progress.features
    policy = load_arm_policy(args.policy, name, task).double()
    wanted = policy.config.obs_dim - robot.dof
    if len(observe_features()) != wanted:  # before any arm is connected
        raise ValueError(f"{args.scene or 'the task'}: the policy observes {wanted} task features after the joints, "
                         f"the scene gives {len(observe_features())}")
    policy.substep_budget = budget
    handler = arm_handler(args.method, obstacles, robot, task, args.margin, track)
    dt = 0.05  # the policies' control period
    if args.sim:
        sim = ArmSim(robot, obstacles, visuals=progress.instance.geoms, dt=dt)
        sim.reset(start_configuration(robot, args.seed))
        control = receive = SimRTDE(sim)
    else:
        control, receive = connect_ur(args.host)
    if obstacles:  # the scene at the measured joints, by MuJoCo: never start from inside an obstacle
        start = float((sim.scene if args.sim else MujocoScene(robot, obstacles)).clearance(np.asarray(receive.getActualQ()))[0])
        if start < 0.0:
            control.stopScript()
            raise ValueError(f"the arm starts inside an obstacle of the scene (MuJoCo: {1000 * start:.1f} mm at the measured "
                             "joints); not starting — move it clear or fix the scene")
    settings = ServoSettings(rate_hz=1.0 / dt, max_steps=args.steps, velocity_limits=VELOCITY_LIMITS[name])

    def observe(q):
        return np.concatenate([q, observe_features()])

    result = StreamingController(policy, handler, control, receive, observe, settings).run()
    print(f"{result.reason.value}: {result.message}")
    if args.sim:  # (no obstacle: no clearance to give)
        print(f"MuJoCo clearance at the end: {f'{1000 * sim.clearance():.1f} mm' if obstacles else 'n/a (no obstacles)'}")
    if result.reason.value != "finished":
        sys.exit(1)


def _track(value: float | None) -> float | None:
    if value is not None and not 0.0 <= value <= 1.0:
        raise ValueError(f"--track must be in [0, 1], got {value}")
    return value


def _budget(ms: float | None) -> float | None:
    """--budget-ms in seconds (None: no wall-clock budget)."""
    if ms is not None and not ms >= 0.0:
        raise ValueError(f"--budget-ms must be >= 0, got {ms}")
    return None if ms is None else ms / 1000.0


BUDGET_HELP = ("wall-clock budget per streamed action for the barrier's Euler sub-steps, ms: no sub-step starts that would "
               "end after it, nor, inside a sub-step, another end-of-step check or a slide (at least one sub-step runs; what "
               "is not proven safe in time is held, which is safe). Default: none")


def _robot_and_task(parser, robot: str = "panda") -> None:
    parser.add_argument("--robot", default=robot, help="panda or ur5e")
    parser.add_argument("--task", default="pillar", help="pillar, shelf, saw or hammer")


def register(commands: Commands) -> None:
    gen = commands.top.add_parser("gen-demos", help="scripted expert demonstrations of an arm task under MuJoCo physics")
    _robot_and_task(gen)
    gen.add_argument("--count", type=int, help="successful demonstrations to keep (default: the task's recipe, "
                     "casf.arm.demos.RECIPES: 150 for the Panda shelf, 50 for the others)")
    gen.add_argument("--posture-noise", type=float, help="std of the expert's null-space posture about home per joint, rad "
                     "(default: the task's recipe, 0.6 for the Panda shelf, 0.3 for the others)")
    gen.add_argument("--perturbed", type=int, default=0,
                     help="then this many executed with command noise, labelled with the clean plan (DART; default 0)")
    gen.add_argument("--noise", type=float, help="the perturbation's std per joint, rad (default casf.arm.demos.PERTURBED_NOISE)")
    gen.add_argument("--out", help="the .safetensors (default ROBOT_TASK.safetensors)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--no-progress", action="store_true")
    gen.set_defaults(func=cmd_gen_demos)

    arm_train = commands.train.add_parser("arm", help="a joint-space SFP on generated demonstrations (resumable)")
    _robot_and_task(arm_train)
    arm_train.add_argument("--demos", required=True, help="from `casf gen-demos`")
    arm_train.add_argument("--out", required=True, help="folder for policy.safetensors and train_state.safetensors")
    arm_train.add_argument("--steps", type=int,
                           help="training steps (default: the task's recipe, 6,000 for the Panda shelf, 3,000 for the others)")
    arm_train.add_argument("--hidden", type=int)
    arm_train.add_argument("--time-budget", type=float, help="stop (checkpointed, resumable) after this many seconds")
    arm_train.add_argument("--resume", action="store_true")
    arm_train.add_argument("--seed", type=int)
    arm_train.add_argument("--no-progress", action="store_true")
    arm_train.set_defaults(func=cmd_train_arm, out_folder=True)

    arm_barrier = commands.bench.add_parser("arm-barrier",
                                            help="joint-space handlers under a persistent push into the elbow, judged by MuJoCo")
    arm_barrier.add_argument("--robot", default="panda", help="panda, ur5e, or an MJCF / URDF file")
    arm_barrier.add_argument("--methods", help="comma-separated (default: all joint-space methods, casf-barrier+escape, "
                                               "casf-directional+escape+track and the same +slide)")
    arm_barrier.add_argument("--rollouts", type=int, default=1000, help="random starts (those in contact are dropped)")
    arm_barrier.add_argument("--steps", type=int, default=80)
    arm_barrier.add_argument("--dt", type=float, default=0.02)
    arm_barrier.add_argument("--json")
    arm_barrier.add_argument("--seed", type=int, default=0)
    arm_barrier.add_argument("--no-progress", action="store_true")
    arm_barrier.set_defaults(func=cmd_bench_arm_barrier)

    arm = commands.bench.add_parser("arm",
                                    help="whole-body constraint handling under MuJoCo physics: every method, obstacles across the arm")
    _robot_and_task(arm)
    arm.add_argument("--policy", required=True, help="from `casf train arm` (folder or .safetensors)")
    arm.add_argument("--scenario", default="body", help="free, ee, body, body-avoidable (the body placements an arm can "
                     "avoid with its hand on the expert's path), or a scene JSON file")
    arm.add_argument("--episodes", type=int, default=50)
    arm.add_argument("--methods", help="comma-separated (default: all joint-space methods)")
    arm.add_argument("--margin", type=float, default=0.01, help="clearance (m) the shaped commands keep, for the tracking lag")
    arm.add_argument("--max-seeds", type=int, default=2000, help="seeds from 100,000 scanned for placements (default 2000)")
    arm.add_argument("--track", type=float,
                     help="the barrier variants' hand tracking τ in [0, 1] (default: the task's, casf.arm.handlers.TRACK)")
    arm.add_argument("--budget-ms", type=float, help=BUDGET_HELP + " (timing-dependent: the rows vary between runs)")
    arm.add_argument("--json")
    arm.add_argument("--plots", help="folder for the end-effector paths, the swept-robot overlays (and GIFs with --video)")
    arm.add_argument("--trajectories", help="save every joint trajectory to this .npz")
    arm.add_argument("--video", action="store_true", help="a GIF of the first episode per method")
    arm.add_argument("--no-progress", action="store_true")
    arm.set_defaults(func=cmd_bench_arm)

    run = commands.top.add_parser("run", help="stream a policy to an arm: a real UR through ur-rtde (--host) or MuJoCo (--sim)")
    _robot_and_task(run, robot="ur5e")
    run.add_argument("--policy", required=True)
    run.add_argument("--scene", help='JSON {"obstacles": [...], "features": [the task\'s positions as the policy observes them]}')
    run.add_argument("--host", help="the robot controller's IP address (needs casf[ur])")
    run.add_argument("--sim", action="store_true", help="MuJoCo behind the same RTDE interface")
    run.add_argument("--method", default="casf-barrier", help="the handler (none to disable shaping)")
    run.add_argument("--margin", type=float, default=0.01)
    run.add_argument("--track", type=float, help="the barrier variants' hand tracking τ in [0, 1] (default: the task's)")
    run.add_argument("--steps", type=int, default=200, help="control periods (20 Hz)")
    run.add_argument("--budget-ms", type=float, help=BUDGET_HELP)
    run.add_argument("--seed", type=int, default=100_000, help="the simulated task instance and start")
    run.set_defaults(func=cmd_run)

