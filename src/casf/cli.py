"""The `casf` command line: plots, benchmarks and the demo."""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from pathlib import Path

import torch

from casf.checks import require_number
from casf.cli_arm import add_arm_commands, cmd_train_arm, note_resume

DTYPES = {"float32": torch.float32, "float64": torch.float64}
MIN_SDF_SAMPLES = 100  # fit-sdf / bench sdf --samples: fewer leave too few surface points to fit or check


def _ints(text: str, option: str, least: int = 1) -> list[int]:
    """Integers >= ``least`` from "a,b" (a batch size, a count; with least 0 an index); anything else names the option."""
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        values = []
    if not values or min(values) < least:
        kind = "positive" if least == 1 else f">= {least}"
        raise ValueError(f"{option} must be comma-separated {kind} integers, got {text!r}")
    return values


def _floats(text: str, option: str) -> list[float]:
    """Positive finite numbers from "a,b"; anything else names the option."""
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        values = []
    if not values or not all(0.0 < v < float("inf") for v in values):
        raise ValueError(f"{option} must be comma-separated positive numbers, got {text!r}")
    return values


def _positive(args, *names: str) -> None:
    """Each named option (when given) must be a positive number: counts, steps, resolutions, time steps."""
    for name in names:
        value = getattr(args, name)
        if value is not None and not 0 < value < float("inf"):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {value}")


def cmd_plot_shaping(args) -> None:
    from casf.plots.shaping_figure import plot_shaping

    if args.resolution < 2:
        raise ValueError(f"--resolution must be >= 2 grid points per axis, got {args.resolution}")
    print(f"wrote {plot_shaping(args.out, resolution=args.resolution)}")


def cmd_plot_robot(args) -> None:
    from casf.plots.robot_figure import plot_robot

    print(f"wrote {plot_robot(args.robot, args.out)}")


def cmd_bench_speed(args) -> None:
    from casf.bench.report import write_report
    from casf.bench.speed import format_arm_table, format_table, run_arm_speed, run_speed

    torch.manual_seed(args.seed)
    _positive(args, "min_time")
    if args.threads < 0 or args.obstacles < 0:
        raise ValueError(f"--threads and --obstacles must be >= 0, got {args.threads} and {args.obstacles}")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        device = torch.device(args.device)
    except RuntimeError as err:
        raise ValueError(f"--device {args.device!r} is not a torch device: {err}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu or cuda[:N], got {args.device!r}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but torch.cuda.is_available() is False")
    progress = (lambda line: print(line, file=sys.stderr, flush=True)) if args.verbose else None
    dims, constraints, batches = _ints(args.dims, "--dims"), _ints(args.constraints, "--constraints"), _ints(args.batches, "--batches")
    robots = [name for name in args.robots.split(",") if name.strip()] if args.robots else []
    if robots:  # every option checked before the first measurement
        from casf.robots.model import model_path

        arm_batches = _ints(args.arm_batches, "--arm-batches")
        for name in robots:
            model_path(name)
    elif args.arm_only:
        raise ValueError("--arm-only measures the arm step only: name the robots with --robots")
    rows = [] if args.arm_only else run_speed(
        dims=dims, constraints=constraints, batches=batches, device=args.device, dtype=DTYPES[args.dtype], compile=args.compile,
        min_time=args.min_time, seed=args.seed, progress=progress,
    )
    if rows:
        print(format_table(rows))
    if robots:
        arm = run_arm_speed(robots=robots, obstacles=args.obstacles, batches=arm_batches,
                            dtype=DTYPES[args.dtype], min_time=args.min_time, seed=args.seed, progress=progress)
        print(format_arm_table(arm))
        rows += arm
    if args.json:
        print(f"wrote {write_report(args.json, rows, command=args.command_line, seed=args.seed, device=args.device, dtype=args.dtype)}")


def cmd_bench_barrier(args) -> None:
    from casf.bench.barrier import format_table, run_barrier
    from casf.bench.report import write_report

    scenes = args.scenes.split(",") if args.scenes else None
    _positive(args, "rollouts", "steps", "cap")
    rows = run_barrier(scenes=scenes, rollouts=args.rollouts, steps=args.steps, cap=args.cap, speeds=_floats(args.speeds, "--speeds"),
                       alpha=args.alpha, kappa=args.kappa, seed=args.seed,
                       progress=None if args.no_progress else (lambda row: print(row, file=sys.stderr, flush=True)))
    print(format_table(rows))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="barrier-interacting-constraints",
                            dtype="float64")
        print(f"wrote {path}")


def cmd_bench_arm_barrier(args) -> None:
    from casf.bench.arm_barrier import BARRIER_METHODS, run_arm_barrier
    from casf.bench.report import write_report

    methods = args.methods.split(",") if args.methods else list(BARRIER_METHODS)
    unknown = [m for m in methods if m not in BARRIER_METHODS]
    if unknown:
        raise ValueError(f"unknown method {unknown[0]!r}; choose from {', '.join(BARRIER_METHODS)}")
    _positive(args, "rollouts", "steps", "dt")
    rows = run_arm_barrier(args.robot, methods, rollouts=args.rollouts, steps=args.steps, dt=args.dt, seed=args.seed,
                           progress=None if args.no_progress else (lambda line: print(line, file=sys.stderr, flush=True)))
    print("| method | rollouts | collision rate | max penetration (mm) | min clearance (mm) | joint-limit crossings | mean h / dt |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['method']} | {r['rollouts']} | {r['collision_rate']:.3f} | {1000 * r['max_penetration']:.1f} | "
              f"{1000 * r['min_clearance']:.2f} | {r['joint_limit_crossings']} | {r['mean_step_fraction']:.2f} |")
    if args.json:
        print(f"wrote {write_report(args.json, rows, command=args.command_line, seed=args.seed, task='arm-barrier')}")


def _pusht_data(args) -> Path:
    path = args.data or os.environ.get("CASF_PUSHT_ZARR")
    if not path:
        raise ValueError("give the PushT demonstrations with --data PATH (or CASF_PUSHT_ZARR); "
                         "download: https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip")
    if not Path(path).exists():
        raise FileNotFoundError(f"PushT data not found: {path}")
    return Path(path)


def cmd_train_pusht(args) -> None:
    from casf.bench.pusht import pusht_config, train_pusht

    overrides = {k: v for k, v in (("steps", args.steps), ("hidden", args.hidden), ("seed", args.seed)) if v is not None}
    config = pusht_config(args.obs, **overrides)
    note_resume(args)
    policy = train_pusht(_pusht_data(args), args.out, config, resume=args.resume, progress=not args.no_progress,
                         time_budget=args.time_budget)
    print(f"wrote {Path(args.out) / 'policy.safetensors'} ({policy.config.steps} steps configured)")


def cmd_bench_pusht(args) -> None:
    from casf.bench.pusht import (
        demo_final_coverage,
        format_table,
        load_pusht_policy,
        observation_kind,
        paired_comparisons,
        pusht_protocol,
        run_pusht,
    )
    from casf.bench.report import write_report
    from casf.data.pusht import load_pusht
    from casf.envs.pusht import Scenario, crossing_fraction, default_scenario, load_scenario
    from casf.eval.stats import format_paired
    from casf.methods import parse_methods

    protocol = pusht_protocol(args.protocol, args.episodes, args.first_seed)  # a bad count fails before anything loads
    require_number(args.margin, "--margin")
    if args.protocol == "sfp" and (args.scenario or args.methods):
        raise ValueError("--protocol sfp runs the bare policy without obstacles: drop --scenario and --methods")
    policy = load_pusht_policy(args.policy)
    obs = observation_kind(policy.config)
    if args.obs not in (None, obs):
        raise ValueError(f"{args.policy} is a {obs} policy, not {args.obs}")
    data = load_pusht(_pusht_data(args))
    threshold = float(demo_final_coverage(data).min())
    print(f"success threshold: final coverage > {threshold:.4f} (the lowest final coverage of the {len(data)} demonstrations)")
    if args.protocol == "sfp":
        scenario, name, methods = Scenario(), "none (SFP protocol)", ["none"]
    else:
        name = args.scenario or "prototype"
        scenario = default_scenario(name) if not name.endswith(".json") else load_scenario(name)
        methods = parse_methods(args.methods)
        print(f"scenario {name}: {crossing_fraction(scenario, [s[:, :2] for s in data.states]):.3f} of the demonstrations cross it")
    rows, episodes = run_pusht(policy, scenario, name, methods, protocol, threshold, obs=obs, margin_px=args.margin,
                               log=lambda line: print(line, file=sys.stderr, flush=True))
    print(format_table(rows))
    paired = paired_comparisons(rows)
    if paired:
        print(format_paired(paired))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=protocol.first_seed, task="pusht", scenario=scenario.to_dict(),
                            success_coverage=threshold, paired=paired)
        print(f"wrote {path}")
    if args.plots:
        from casf.plots.pusht_figure import plot_pusht_rollouts

        print(f"wrote {plot_pusht_rollouts(episodes, scenario, Path(args.plots) / f'pusht_{Path(name).stem}.png', rows)}")
    if args.video:
        from casf.plots.pusht_figure import write_rollout_gifs

        for path in write_rollout_gifs(policy, episodes, scenario, methods, Path(args.plots or "."), name, protocol, threshold):
            print(f"wrote {path}")


def _lasa_setup(args):
    """(protocol, config, cache) from the common LASA arguments."""
    from casf.bench.lasa import LasaProtocol, lasa_config

    overrides = {"seed": args.seed}
    if args.quick:
        overrides.update(steps=300, hidden=128, depth=2, warmup_steps=30)
    _positive(args, "train_steps")
    if args.train_steps is not None:
        overrides["steps"] = args.train_steps
    if args.gain is not None:
        overrides["gain"] = args.gain
    if args.sigma0 is not None:
        overrides["sigma0"] = args.sigma0
    if args.action_horizon is not None:
        overrides["action_horizon"] = args.action_horizon
    _positive(args, "steps_per_action")
    if args.steps_per_action is not None:
        overrides["steps_per_action"] = args.steps_per_action
    chosen = ("observation", "placement", "tuning", "starts", "start_copies", "start_sigma", "detour_copies", "detour_sigma",
              "detour_decay", "ensemble", "commanded_velocity", "restore_speed", "side")
    values = {k: getattr(args, k) for k in chosen if getattr(args, k, None) is not None}  # unset: LasaProtocol's default
    if args.quick:
        values.setdefault("ensemble", 1)  # a smoke test trains one small policy
    protocol = LasaProtocol(**values)
    return protocol, lasa_config(protocol, displaced=args.displaced, **overrides), Path(args.cache)


def _write_lasa_outputs(args, runs, protocol, config) -> None:
    from dataclasses import asdict

    from casf.bench.lasa import METHOD_PARAMS, format_table, save_trajectories
    from casf.bench.report import write_report

    rows = [row for run in runs for row in run.rows]
    print(format_table(rows))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="lasa", protocol=asdict(protocol),
                            policy=config.to_dict(), method_params_train_rule=METHOD_PARAMS,
                            int_violation_dt="10 x the LASA time step of the shape (seconds)")
        print(f"wrote {path}")
    if args.trajectories:
        print(f"wrote {save_trajectories(args.trajectories, runs)}")
    if getattr(args, "plots", None) and len(runs) > 1:
        from casf.plots.lasa_figure import plot_lasa_grid

        print(f"wrote {plot_lasa_grid(runs, Path(args.plots) / 'lasa_grid_casf-barrier.png')}")


def _lasa_shapes(text: str | None, default: list[str]) -> list[str]:
    """Shapes from "a,b", "all" (the 30) or the default; unknown names are a user error."""
    from casf.data.lasa import SHAPES

    if not text:
        return default
    names = list(SHAPES) if text == "all" else [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ValueError(f"no LASA shape named in {text!r}; choose from {', '.join(SHAPES)} or 'all'")
    unknown = [n for n in names if n not in SHAPES]
    if unknown:
        raise ValueError(f"unknown LASA shape {unknown[0]!r}; choose from {', '.join(SHAPES)} or 'all'")
    return names


def cmd_bench_lasa(args) -> None:
    from casf.bench.lasa import load_scenario, run_lasa
    from casf.data.lasa import PAPER_SHAPES
    from casf.methods import parse_methods

    protocol, config, cache = _lasa_setup(args)
    shapes = _lasa_shapes(args.shapes, ["Sshape"] if args.quick else list(PAPER_SHAPES))
    scenario = load_scenario(args.scenario) if args.scenario else None
    runs = run_lasa(shapes, parse_methods(args.methods), protocol, config, cache, scenario, args.leave_one_out,
                    Path(args.plots) if args.plots else None, progress=not args.no_progress)
    _write_lasa_outputs(args, runs, protocol, config)


def cmd_bench_lasa_sweep(args) -> None:
    from dataclasses import asdict

    from casf.bench.lasa_sweep import candidates, sweep
    from casf.bench.report import write_report
    from casf.data.lasa import PAPER_SHAPES
    from casf.methods import parse_methods

    protocol, config, cache = _lasa_setup(args)
    shapes = _lasa_shapes(args.shapes, list(PAPER_SHAPES))
    swept = tuple(candidates())  # the methods the sweep has grids for
    methods = parse_methods(args.methods or ",".join(swept))
    if any(m not in swept for m in methods):
        raise ValueError(f"lasa-sweep has grids for {', '.join(swept)}; got {', '.join(m for m in methods if m not in swept)}")
    folds = _ints(args.folds, "--folds", least=0) if args.folds else []
    rows, chosen = sweep(shapes, methods, protocol, config, cache, progress=not args.no_progress, folds=folds)
    for row in sorted(rows, key=lambda r: (r["method"], r["masked_frechet"])):
        feasible = "" if row["feasible"] else "penetrates"
        print(f"{row['method']:>17} {row['masked_frechet']:8.4f} mpd {row['mpd']:.4f} {feasible} {row['params']}")
    where = (f"rollouts from the held-out starts of validation folds {', '.join(map(str, folds))}" if folds
             else "rollouts from the training demonstrations' starts")
    print(f"chosen (zero penetration on every one of the {where}, then the lowest mean masked F.D.):")
    for method, params in chosen.items():
        print(f"  {method}: {params}")
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="lasa-sweep", shapes=shapes, chosen=chosen,
                            folds=folds, protocol=asdict(protocol), policy=config.to_dict())
        print(f"wrote {path}")


def _sdf_config(args):
    from casf.fields.sdf_fit import SDFFitConfig

    _positive(args, "samples")
    if args.samples < MIN_SDF_SAMPLES:
        raise ValueError(f"--samples must be at least {MIN_SDF_SAMPLES} (points to fit and to check the fit on), got {args.samples}")
    return SDFFitConfig(hidden=args.hidden, depth=args.depth, fourier=args.fourier, steps=args.steps, unsigned=args.unsigned,
                        lambda_eik=args.lambda_eik, seed=args.seed)


def cmd_fit_sdf(args) -> None:
    import json

    from casf.bench.sdf import fit_source
    from casf.plots.sdf_figure import plot_sdf

    field, metrics, mesh, exact, data = fit_source(args.source, _sdf_config(args), args.samples, not args.no_progress)
    print(f"wrote {field.save(args.out, notes=metrics)}")
    print(json.dumps(metrics, indent=2))
    if args.json:
        from casf.bench.report import write_report

        print(f"wrote {write_report(args.json, [metrics], command=args.command_line, seed=args.seed, task='fit-sdf', source=args.source)}")
    if args.plot:
        print(f"wrote {plot_sdf(field, args.plot, data.lo.numpy(), data.hi.numpy(), mesh, exact, title=args.source)}")


def cmd_bench_sdf(args) -> None:
    from casf.bench.report import write_report
    from casf.bench.sdf import check_scene, fit_source, shaping_comparison
    from casf.plots.sdf_figure import plot_sdf

    scenes = [check_scene(scene) for scene in args.scenes.split(",")]  # every name before the first fit
    rows = []
    for scene in scenes:
        field, metrics, mesh, exact, data = fit_source(f"scene:{scene}", _sdf_config(args), args.samples, not args.no_progress)
        if scene == "u-shape":
            metrics.update(shaping_comparison(exact, field, margin=metrics["surface_max_error"] * metrics["diagonal"]))
        rows.append(metrics)
        print(f"{scene:>8}: mean |φ−s| {100 * metrics['mean_abs_error']:.3f}% diag, p95 {100 * metrics['p95_abs_error']:.3f}%, "
              f"eikonal {metrics['eikonal_error']:.4f}, normals {metrics['normal_angle_deg']:.2f}°, sign {metrics['sign_accuracy']:.4f}, "
              f"fit {metrics['fit_seconds']:.1f} s (labels {metrics['label_seconds']:.1f} s), 1e5 pts+grad {metrics['eval_ms_1e5']:.1f} ms"
              + (f", MPD exact {metrics['mpd_exact']:.2e} learned {metrics['mpd_learned']:.2e}" if scene == "u-shape" else ""))
        if args.plots:
            figure = plot_sdf(field, Path(args.plots) / f"sdf_{scene}.png", data.lo.numpy(), data.hi.numpy(), mesh, exact, title=scene)
            print(f"wrote {figure}")
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="neural-sdf", config=vars(_sdf_config(args)))
        print(f"wrote {path}")


def cmd_demo(args) -> None:
    from casf.bench.lasa import run_lasa
    from casf.methods import METHODS
    from casf.plots.shaping_figure import plot_shaping

    out = Path(args.out)
    args.json, args.trajectories = str(out / "lasa_sshape.json"), str(out / "lasa_sshape_trajectories.npz")
    protocol, config, cache = _lasa_setup(args)
    print(f"wrote {plot_shaping(out / 'shaping.png')}")
    runs = run_lasa(["Sshape"], METHODS, protocol, config, cache, plots=out, progress=not args.no_progress)
    _write_lasa_outputs(args, runs, protocol, config)


def add_lasa_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cache", default=os.environ.get("CASF_CACHE", "casf-cache"),
                        help="trained policies are cached here (default $CASF_CACHE or ./casf-cache)")
    parser.add_argument("--quick", action="store_true", help="one small policy trained for 300 steps (smoke test)")
    parser.add_argument("--train-steps", type=int, help="override the training steps (of each member of an ensemble)")
    parser.add_argument("--gain", type=float, default=None, help="override the flow gain k")
    parser.add_argument("--sigma0", type=float, default=None, help="override the flow noise σ0 (normalised units)")
    parser.add_argument("--action-horizon", type=int, default=None,
                        help="override the actions executed per plan, T_a (default 8 of the 16 planned)")
    parser.add_argument("--steps-per-action", type=int, default=None,
                        help="Euler steps of the flow per streamed action at run time (default "
                             "casf.bench.lasa.STEPS_PER_ACTION; the cached policies serve every value)")
    parser.add_argument("--observation", choices=("position-velocity", "position", "position-velocity-start"),
                        help="what the policy observes per step (default position-velocity; position-velocity-start adds "
                             "the episode's start, needs --start-copies, and tracks a new start better)")
    parser.add_argument("--start-copies", type=int,
                        help="train also on N (default 0) copies of each demonstration whose start is displaced by N(0, σ²), the "
                             "offset fading to 0 at the goal (observing (x, xdot): tracks a new start better, returns after a detour "
                             "worse)")
    parser.add_argument("--start-sigma", type=float, help="σ of --start-copies (normalised units, default 0.1)")
    parser.add_argument("--detour-copies", type=int,
                        help="train also on N (default 8) copies of each demonstration displaced by N(0, σ²) at a random phase, the "
                             "offset decaying back to the demonstration (teaches the return after a detour; 0: none)")
    parser.add_argument("--detour-sigma", type=float, help="σ of --detour-copies (normalised units, default 0.05)")
    parser.add_argument("--detour-decay", type=float,
                        help="the detour copies' time constant, as a fraction of the demonstration's length (default 0.1)")
    parser.add_argument("--displaced", action="store_true",
                        help="train with displaced observations (SFPConfig.displaced_obs; measured worse on LASA)")
    parser.add_argument("--seed", type=int, default=0,
                        help="draws the policies' initial weights, batches and training copies, and the perturbed starts; "
                             "an ensemble's members take seed ... seed+N-1 (the barrier's 9-shape mean over draws 0, 3, 6 "
                             "has a std of 0.005, one policy's over seeds 0-2 0.026; docs/experiments.md)")
    parser.add_argument("--ensemble", type=int, default=None,
                        help="run the mean velocity field of N policies per shape, trained with seeds seed ... seed+N-1 "
                             "for 2100/N steps each, the training time of one policy (default 3; 1 with --quick; 1: one "
                             "policy of 2000 steps, the tables before the ensemble)")
    parser.add_argument("--commanded-velocity", type=float, metavar="LAMBDA",
                        help="observe the velocity as (1-LAMBDA) x the executed positions' difference + LAMBDA x the "
                             "policy's own commanded velocity before shaping (default 1: what it commanded; 0: what the "
                             "robot did, the rule before; rollouts only, the cached policies stay)")
    parser.add_argument("--restore-speed", type=float, metavar="C",
                        help="the barrier methods give back the speed their shaping took, up to C times the shaped speed "
                             "(CASF restore_speed; default 1: off; the bound on the approach grows by C, zero violation stays)")
    parser.add_argument("--side", choices=("flow", "plan"),
                        help="which way round the barrier methods go (CASF side): plan (default), towards where the policy's "
                             "nominal plan leaves the obstacle; flow, the way the shaped flow slides (the rule before)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_sdf_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=int, default=30_000, help="labelled training points")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--depth", type=int, default=3)
    parser.add_argument("--fourier", type=int, default=0, help="Fourier feature frequencies (0: none)")
    parser.add_argument("--lambda-eik", type=float, default=0.02, help="weight of the Eikonal term")
    parser.add_argument("--unsigned", action="store_true", help="regress |s| (the paper's variant)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")


class Parser(argparse.ArgumentParser):
    """argparse with its errors as every other user mistake: one line ``casf: error: ...``, exit status 2
    (argparse prints its usage block first; the line names the command's --help instead)."""

    def error(self, message: str):
        self.exit(2, f"casf: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="casf", description="Constraint-aware streaming flow policies.")
    sub = parser.add_subparsers(dest="command", required=True)

    plot = sub.add_parser("plot", help="figures").add_subparsers(dest="figure", required=True)
    shaping = plot.add_parser("shaping", help="every handler on a 2-D toy field: streamlines, rollouts, correction mask")
    shaping.add_argument("--out", default="shaping.png")
    shaping.add_argument("--resolution", type=int, default=60, help="grid points per axis")
    shaping.set_defaults(func=cmd_plot_shaping)
    robot_plot = plot.add_parser("robot", help="collision meshes with body points; whole-body shaping at one pose")
    robot_plot.add_argument("--robot", default="panda", help="panda, ur5e, or an MJCF / URDF file")
    robot_plot.add_argument("--out", default="robot.png")
    robot_plot.set_defaults(func=cmd_plot_robot)

    bench = sub.add_parser("bench", help="benchmarks").add_subparsers(dest="benchmark", required=True)
    speed = bench.add_parser("speed", help="time per call / per sample of every handler")
    speed.add_argument("--json", help="write the rows and environment here")
    speed.add_argument("--device", default="cpu")
    speed.add_argument("--dtype", choices=sorted(DTYPES), default="float32")
    speed.add_argument("--dims", default="2,7")
    speed.add_argument("--constraints", default="1,8,32")
    speed.add_argument("--batches", default="1,64,1024,16384")
    speed.add_argument("--compile", action="store_true", help="also time CASF-barrier through torch.compile")
    speed.add_argument("--min-time", type=float, default=0.3, help="seconds of repeats per configuration")
    speed.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    speed.add_argument("--robots", default="panda", help="arm rows for these robots ('' for none): Panda, 105 points, joint limits")
    speed.add_argument("--obstacles", type=int, default=8, help="workspace obstacles in the arm rows")
    speed.add_argument("--arm-batches", default="1,64,1024")
    speed.add_argument("--arm-only", action="store_true", help="only the arm rows")
    speed.add_argument("--seed", type=int, default=0)
    speed.add_argument("--verbose", "-v", action="store_true", help="print each row as it is measured")
    speed.set_defaults(func=cmd_bench_speed)

    barrier = bench.add_parser("barrier", help="the barrier's Euler guarantee with many constraints at once: pushed rollouts")
    barrier.add_argument("--scenes", help="comma-separated scenes (default: all; see casf.bench.barrier)")
    barrier.add_argument("--rollouts", type=int, default=1000)
    barrier.add_argument("--steps", type=int, default=300, help="Euler steps per rollout")
    barrier.add_argument("--cap", type=float, default=0.01, help="the nominal step; each sample takes min(cap, its safe step)")
    barrier.add_argument("--speeds", default="1,10", help="comma-separated push speeds")
    barrier.add_argument("--alpha", type=float, default=0.1, help="α0 of the barrier schedule")
    barrier.add_argument("--kappa", type=float, default=20.0)
    barrier.add_argument("--json", help="write the rows, command, seed and versions here")
    barrier.add_argument("--seed", type=int, default=0)
    barrier.add_argument("--no-progress", action="store_true")
    barrier.set_defaults(func=cmd_bench_barrier)

    arm_barrier = bench.add_parser("arm-barrier", help="joint-space handlers under a persistent push into the elbow, judged by MuJoCo")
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

    lasa = bench.add_parser("lasa", help="LASA with obstacles: train an SFP per shape, every method, Table II")
    lasa.add_argument("--shapes", help="comma-separated LASA shapes or 'all' (default: the paper's 9; --quick: Sshape)")
    lasa.add_argument("--methods", help="comma-separated methods (default: all)")
    lasa.add_argument("--scenario", help='JSON {"<Shape>": [{"type": "sphere", "center": [x, y], "radius": r}, ...]}')
    lasa.add_argument("--json", help="write rows, protocol, command, seed and versions here")
    lasa.add_argument("--plots", help="write one figure per shape into this folder")
    lasa.add_argument("--trajectories", help="save every rollout and the ground truth to this .npz")
    lasa.add_argument("--leave-one-out", action="store_true", help="7 folds per shape, each demo held out once")
    lasa.add_argument("--placement", choices=("demo", "prototype"),
                      help="demo (default): obstacle on the test demo (ours); prototype: the paper's fixed workspace fractions")
    lasa.add_argument("--tuning", choices=("train", "per-shape"),
                      help="train (default): one rule from the training demos; per-shape: best setting on the test rollouts "
                           "(test-set tuning)")
    lasa.add_argument("--starts", type=int, help="rollouts per shape: the test start and seeded perturbations (0.05); default 10")
    add_lasa_arguments(lasa)
    lasa.set_defaults(func=cmd_bench_lasa)

    lasa_sweep = bench.add_parser("lasa-sweep", help="choose method hyper-parameters on the training demos (one rule for all shapes)")
    lasa_sweep.add_argument("--shapes", help="comma-separated LASA shapes (default: the paper's 9)")
    lasa_sweep.add_argument("--methods", help="comma-separated methods (default: cbf,casf,casf-barrier,casf-directional)")
    lasa_sweep.add_argument("--json", help="write every candidate's score here")
    lasa_sweep.add_argument("--folds", metavar="I,J",
                            help="score on validation folds instead: per training demonstration I a policy trained on the "
                                 "others, rolled out from I's start and its perturbations with the obstacle on I's path "
                                 "(the test condition without the test demonstration; e.g. 5,4)")
    add_lasa_arguments(lasa_sweep)
    lasa_sweep.set_defaults(func=cmd_bench_lasa_sweep)

    train = sub.add_parser("train", help="train policies").add_subparsers(dest="task", required=True)
    train_pusht = train.add_parser("pusht", help="an SFP on the PushT demonstrations (resumable)")
    train_pusht.add_argument("--obs", choices=("state", "image"), default="state")
    train_pusht.add_argument("--data", help="pusht_cchi_v7_replay.zarr (default $CASF_PUSHT_ZARR)")
    train_pusht.add_argument("--out", required=True, help="folder for policy.safetensors and train_state.safetensors")
    train_pusht.add_argument("--steps", type=int, help="training steps (default 20,000 state, 50,000 image)")
    train_pusht.add_argument("--hidden", type=int)
    train_pusht.add_argument("--time-budget", type=float, help="stop (checkpointed, resumable) after this many seconds")
    train_pusht.add_argument("--resume", action="store_true", help="continue from --out/train_state.safetensors")
    train_pusht.add_argument("--seed", type=int)
    train_pusht.add_argument("--no-progress", action="store_true")
    train_pusht.set_defaults(func=cmd_train_pusht)

    pusht = bench.add_parser("pusht", help="PushT with obstacles / bounds: every method, the paper's Table I")
    pusht.add_argument("--obs", choices=("state", "image"), help="checked against the policy (default: the policy's own)")
    pusht.add_argument("--policy", required=True, help="a trained policy (folder or .safetensors)")
    pusht.add_argument("--data", help="pusht_cchi_v7_replay.zarr (default $CASF_PUSHT_ZARR): the success threshold")
    pusht.add_argument("--protocol", choices=("table1", "sfp"), default="table1",
                       help="table1: seeds 100000+, 300 steps, a scenario; sfp: no obstacle, seeds 500-599, 200 steps")
    pusht.add_argument("--episodes", type=int,
                       help="episodes from the protocol's first seed (default: the protocol's, 50 for table1, 100 for sfp)")
    pusht.add_argument("--first-seed", type=int, help="start at this seed instead of the protocol's (validation seeds, e.g. 1000)")
    pusht.add_argument("--margin", type=float, default=0.0,
                       help="extra clearance (px) of the shaped commands, for the agent's PD lag behind them")
    pusht.add_argument("--methods", help="comma-separated (default: all)")
    pusht.add_argument("--scenario", help="prototype (default), circle, box, bounds, circle_bounds, or a JSON file")
    pusht.add_argument("--json")
    pusht.add_argument("--plots", help="folder for the rollout figure (and GIFs with --video)")
    pusht.add_argument("--video", action="store_true", help="a GIF of the first episode per method")
    pusht.set_defaults(func=cmd_bench_pusht)

    fit = sub.add_parser("fit-sdf", help="fit a neural SDF to a mesh, a point cloud (.npz: points, normals) or scene:<name>")
    fit.add_argument("source", help="mesh file (stl/obj/ply/off), point cloud .npz, or scene:sphere|vase|box|torus|link|u-shape")
    fit.add_argument("--out", required=True, help="the field's .safetensors (a .json is written beside it)")
    fit.add_argument("--json", help="write the accuracy metrics here")
    fit.add_argument("--plot", help="write SDF slices (and the zero level set beside the mesh) here")
    add_sdf_arguments(fit)
    fit.set_defaults(func=cmd_fit_sdf)

    sdf = bench.add_parser("sdf", help="fit every scene, report accuracy and speed, shape with the learned U obstacle")
    sdf.add_argument("--scenes", default="sphere,box,torus,vase,link,u-shape")
    sdf.add_argument("--json")
    sdf.add_argument("--plots", help="folder for one figure per scene")
    add_sdf_arguments(sdf)
    sdf.set_defaults(func=cmd_bench_sdf)

    demo = sub.add_parser("demo", help="the main job on built-in data: SFP on LASA Sshape, every method, table + figures")
    demo.add_argument("--out", default="casf-demo")
    add_lasa_arguments(demo)
    demo.set_defaults(func=cmd_demo)
    add_arm_commands(sub, bench, train)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Run a command. A user's mistake (a ValueError from checked input, a missing file or host) prints
    ``casf: error: ...`` and exits 2, as argparse does for bad options; anything else is a bug and
    keeps its traceback."""
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.command_line = shlex.join(["casf", *argv])
    try:
        _check_common_options(args)
        args.func(args)
    except (ValueError, OSError) as err:  # OSError: a path or a host the user gave (missing, a directory, unreachable)
        parser.exit(2, f"casf: error: {err}\n")


def _check_common_options(args) -> None:
    """Before any work: seeds are non-negative (numpy refuses the others, torch takes them); output files must
    not be directories, output folders must not be files."""
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed < 2**63:
        raise ValueError(f"--seed must be a non-negative integer below 2**63, got {seed}")
    outputs = [("json", False), ("trajectories", False), ("plots", True), ("cache", True), ("plot", False),
               ("out", args.func in (cmd_train_pusht, cmd_train_arm, cmd_demo))]  # --out: a folder for these, else a file
    for name, folder in outputs:
        value = getattr(args, name, None)
        if not value or not isinstance(value, str):
            continue
        if Path(value).exists() and Path(value).is_dir() != folder:
            raise ValueError(f"--{name} {value!r} is {'a file' if folder else 'a directory'}; give {'a folder' if folder else 'a file'}")
        above = next((p for p in Path(value).parents if p.exists() and not p.is_dir()), None)
        if above is not None:
            raise ValueError(f"--{name} {value!r} lies under {str(above)!r}, which is a file")
    if getattr(args, "plot", None):  # a picture: matplotlib must know the format before the work that draws it
        from matplotlib.figure import Figure

        formats = Figure().canvas.get_supported_filetypes()
        if Path(args.plot).suffix.lstrip(".").lower() not in formats:
            raise ValueError(f"--plot {args.plot!r}: give a picture file ({', '.join('.' + f for f in sorted(formats))})")


if __name__ == "__main__":
    main()
