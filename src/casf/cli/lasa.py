"""`casf bench lasa` and `casf bench lasa-sweep`: LASA with obstacles and the sweep that chooses the rule; the options the demo shares."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from casf.cli.args import Commands, ints, positive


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


def lasa_setup(args: argparse.Namespace):
    """(protocol, config, cache) from the common LASA arguments."""
    from casf.bench.lasa_protocol import LasaProtocol, lasa_config

    overrides = {"seed": args.seed}
    if args.quick:
        overrides.update(steps=300, hidden=128, depth=2, warmup_steps=30)
    positive(args, "train_steps")
    if args.train_steps is not None:
        overrides["steps"] = args.train_steps
    if args.gain is not None:
        overrides["gain"] = args.gain
    if args.sigma0 is not None:
        overrides["sigma0"] = args.sigma0
    if args.action_horizon is not None:
        overrides["action_horizon"] = args.action_horizon
    positive(args, "steps_per_action")
    if args.steps_per_action is not None:
        overrides["steps_per_action"] = args.steps_per_action
    chosen = ("observation", "placement", "tuning", "starts", "start_copies", "start_sigma", "detour_copies", "detour_sigma",
              "detour_decay", "ensemble", "commanded_velocity", "restore_speed", "side")
    values = {k: getattr(args, k) for k in chosen if getattr(args, k, None) is not None}  # unset: LasaProtocol's default
    if args.quick:
        values.setdefault("ensemble", 1)  # a smoke test trains one small policy
    protocol = LasaProtocol(**values)
    return protocol, lasa_config(protocol, displaced=args.displaced, **overrides), Path(args.cache)


def write_lasa_outputs(args: argparse.Namespace, runs, protocol, config) -> None:
    """The table of every run, and where asked the JSON report, the trajectories and the grid figure."""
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


def shape_figures(folder: str | Path | None):
    """What draws each shape's figure into ``folder`` (None: no figures)."""
    if folder is None:
        return None
    from casf.plots.lasa_figure import plot_lasa_shape

    return lambda run: plot_lasa_shape(run, Path(folder) / f"lasa_{run.shape.name}.png")


def lasa_shapes(text: str | None, default: list[str]) -> list[str]:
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


def cmd_bench_lasa(args: argparse.Namespace) -> None:
    from casf.bench.lasa import load_scenario, run_lasa
    from casf.data.lasa import PAPER_SHAPES
    from casf.methods import parse_methods

    protocol, config, cache = lasa_setup(args)
    shapes = lasa_shapes(args.shapes, ["Sshape"] if args.quick else list(PAPER_SHAPES))
    scenario = load_scenario(args.scenario) if args.scenario else None
    runs = run_lasa(shapes, parse_methods(args.methods), protocol, config, cache, scenario, args.leave_one_out,
                    shape_figures(args.plots), progress=not args.no_progress)
    write_lasa_outputs(args, runs, protocol, config)


def cmd_bench_lasa_sweep(args: argparse.Namespace) -> None:
    from dataclasses import asdict

    from casf.bench.lasa_sweep import candidates, sweep
    from casf.bench.report import write_report
    from casf.data.lasa import PAPER_SHAPES
    from casf.methods import parse_methods

    protocol, config, cache = lasa_setup(args)
    shapes = lasa_shapes(args.shapes, list(PAPER_SHAPES))
    swept = tuple(candidates())  # the methods the sweep has grids for
    methods = parse_methods(args.methods or ",".join(swept))
    if any(m not in swept for m in methods):
        raise ValueError(f"lasa-sweep has grids for {', '.join(swept)}; got {', '.join(m for m in methods if m not in swept)}")
    folds = ints(args.folds, "--folds", least=0) if args.folds else []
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


def register(commands: Commands) -> None:
    lasa = commands.bench.add_parser("lasa", help="LASA with obstacles: train an SFP per shape, every method, Table II")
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

    sweep = commands.bench.add_parser("lasa-sweep", help="choose method hyper-parameters on the training demos (one rule for all shapes)")
    sweep.add_argument("--shapes", help="comma-separated LASA shapes (default: the paper's 9)")
    sweep.add_argument("--methods", help="comma-separated methods (default: cbf,casf,casf-barrier,casf-directional)")
    sweep.add_argument("--json", help="write every candidate's score here")
    sweep.add_argument("--folds", metavar="I,J",
                       help="score on validation folds instead: per training demonstration I a policy trained on the "
                            "others, rolled out from I's start and its perturbations with the obstacle on I's path "
                            "(the test condition without the test demonstration; e.g. 5,4)")
    add_lasa_arguments(sweep)
    sweep.set_defaults(func=cmd_bench_lasa_sweep)
