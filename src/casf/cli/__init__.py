"""The `casf` command line: one module per family of commands, each registering its sub-commands here.

Importing this package and building the parser imports no torch, MuJoCo, matplotlib or gym: each command
imports what it needs when it runs, so ``casf --help`` and ``casf <command> --help`` answer at once.
"""

from __future__ import annotations

import shlex
import sys

from casf.cli import arm, demo, lasa, moving, plots, pusht, sdf, speed
from casf.cli.args import Commands, Parser, check_common_options

FAMILIES = (plots, speed, lasa, moving, pusht, sdf, demo, arm)  # the order their commands appear in --help


def build_parser() -> Parser:
    """The parser of every `casf` command; each parsed command carries its function as ``func``."""
    parser = Parser(prog="casf", description="Constraint-aware streaming flow policies.")
    top = parser.add_subparsers(dest="command", required=True)
    commands = Commands(
        top=top,
        plot=top.add_parser("plot", help="figures").add_subparsers(dest="figure", required=True),
        bench=top.add_parser("bench", help="benchmarks").add_subparsers(dest="benchmark", required=True),
        train=top.add_parser("train", help="train policies").add_subparsers(dest="task", required=True),
    )
    for family in FAMILIES:
        family.register(commands)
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
        check_common_options(args)
        args.func(args)
    except (ValueError, OSError) as err:  # OSError: a path or a host the user gave (missing, a directory, unreachable)
        parser.exit(2, f"casf: error: {err}\n")
