"""`casf plot shaping` and `casf plot robot`: the figures that need no benchmark run."""

from __future__ import annotations

import argparse

from casf.cli.args import Commands, picture


def cmd_plot_shaping(args: argparse.Namespace) -> None:
    picture(args.out, "--out")
    if args.resolution < 2:
        raise ValueError(f"--resolution must be >= 2 grid points per axis, got {args.resolution}")
    from casf.plots.shaping_figure import plot_shaping  # (after the checks: it imports torch)

    print(f"wrote {plot_shaping(args.out, resolution=args.resolution)}")


def cmd_plot_robot(args: argparse.Namespace) -> None:
    picture(args.out, "--out")
    from casf.plots.robot_figure import plot_robot  # (after the check: it imports torch and MuJoCo)

    print(f"wrote {plot_robot(args.robot, args.out)}")


def register(commands: Commands) -> None:
    shaping = commands.plot.add_parser("shaping", help="every handler on a 2-D toy field: streamlines, rollouts, correction mask")
    shaping.add_argument("--out", default="shaping.png")
    shaping.add_argument("--resolution", type=int, default=60, help="grid points per axis")
    shaping.set_defaults(func=cmd_plot_shaping)
    robot = commands.plot.add_parser("robot", help="collision meshes with body points; whole-body shaping at one pose")
    robot.add_argument("--robot", default="panda", help="panda, ur5e, or an MJCF / URDF file")
    robot.add_argument("--out", default="robot.png")
    robot.set_defaults(func=cmd_plot_robot)
