"""`casf bench moving2d` and `casf bench arm-moving`: obstacles that move, on LASA and on the arm."""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from casf.cli.args import Commands, floats, positive
from casf.cli.lasa import add_lasa_arguments, lasa_setup, lasa_shapes


def names(text: str | None, allowed: tuple[str, ...], option: str) -> list[str]:
    """Names from "a,b" among ``allowed`` (all of them when None); an unknown one names the option."""
    if text is None:
        return list(allowed)
    chosen = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in chosen if n not in allowed] or ([] if chosen else [text])
    if unknown:
        raise ValueError(f"{option}: unknown {unknown[0]!r}; choose from {', '.join(allowed)}")
    return chosen


def cmd_bench_moving2d(args: argparse.Namespace) -> None:
    from casf.bench.moving2d import DIRECTIONS, METHODS, format_table, run_moving2d, summary
    from casf.bench.report import write_report
    from casf.data.lasa import PAPER_SHAPES

    speeds = floats(args.speeds, "--speeds")
    directions = names(args.directions, DIRECTIONS, "--directions")
    methods = names(args.methods, METHODS, "--methods")
    protocol, config, cache = lasa_setup(args)
    shapes = lasa_shapes(args.shapes, ["Sshape"] if args.quick else list(PAPER_SHAPES))
    rows, figure = run_moving2d(shapes, methods, protocol, config, cache, speeds, directions, progress=not args.no_progress)
    table = summary(rows)
    print(format_table(table))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="moving2d", shapes=shapes,
                            protocol=asdict(protocol), policy=config.to_dict(), summary=table)
        print(f"wrote {path}")
    if args.plots and figure:
        from casf.plots.moving_figure import plot_moving_crossing

        name = f"moving2d_{figure['shape'].name}_{figure['scene'].direction}.png"
        print(f"wrote {plot_moving_crossing(figure, Path(args.plots) / name)}")


def cmd_bench_arm_moving(args: argparse.Namespace) -> None:
    from casf.bench.arm_moving import METHODS, format_table, run_arm_moving
    from casf.bench.report import write_report

    positive(args, "episodes")
    speeds = floats(args.speeds, "--speeds")
    methods = names(args.methods, METHODS, "--methods")
    if args.robot not in ("panda", "ur5e"):
        raise ValueError(f"--robot must be panda or ur5e (the moving episodes cross their named links), got {args.robot!r}")
    import torch

    from casf.robots import Robot

    torch.set_num_threads(1)  # a batch of one per step: one thread is faster and keeps the tick times honest
    robot = Robot.load(args.robot)
    rows = run_arm_moving(robot, speeds, args.episodes, methods, args.first_seed, progress=not args.no_progress)
    print(format_table(rows))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.first_seed, task="arm-moving",
                            robot=args.robot)
        print(f"wrote {path}")


def register(commands: Commands) -> None:
    moving2d = commands.bench.add_parser("moving2d", help="LASA with a moving circle that crosses each test path: the relative "
                                                          "barrier against the static-world one, the time-varying CBF, projection")
    moving2d.add_argument("--shapes", help="comma-separated LASA shapes or 'all' (default: the paper's 9; --quick: Sshape)")
    moving2d.add_argument("--methods", help="comma-separated (default: none, casf-barrier-static, casf-barrier, "
                                            "casf-directional, cbf, projection)")
    moving2d.add_argument("--speeds", default="0.25,0.5,1.0", help="the circle's speeds, x the demonstration's mean speed")
    moving2d.add_argument("--directions", help="comma-separated: head-on, side, behind (default: all)")
    moving2d.add_argument("--json", help="write rows, summary, protocol, command, seed and versions here")
    moving2d.add_argument("--plots", help="write the three-instant figure of the first shape into this folder")
    moving2d.add_argument("--starts", type=int, help="rollouts per shape: the test start and seeded perturbations; default 10")
    add_lasa_arguments(moving2d)
    moving2d.set_defaults(func=cmd_bench_moving2d)

    arm = commands.bench.add_parser("arm-moving", help="a sphere or bar crossing the links of a joint-space motion at given "
                                                       "speeds, every method under physics, MuJoCo and an oracle judge")
    arm.add_argument("--robot", default="panda", help="panda or ur5e")
    arm.add_argument("--speeds", default="0.25,0.5,1.0,2.0", help="the obstacle's speeds (m/s)")
    arm.add_argument("--episodes", type=int, default=200, help="episodes per speed")
    arm.add_argument("--methods", help="comma-separated (default: none, casf-barrier-static, casf-barrier, casf-directional, "
                                       "cbf, projection)")
    arm.add_argument("--first-seed", type=int, default=300_000, help="episode i draws from seed first-seed + i")
    arm.add_argument("--json", help="write the rows (per-episode flags included), command and versions here")
    arm.add_argument("--no-progress", action="store_true")
    arm.set_defaults(func=cmd_bench_arm_moving)
