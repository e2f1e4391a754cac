"""`casf demo`: the main job on built-in data, SFP on LASA Sshape under every method, its table and figures."""

from __future__ import annotations

import argparse
from pathlib import Path

from casf.cli.args import Commands
from casf.cli.lasa import add_lasa_arguments, lasa_setup, shape_figures, write_lasa_outputs


def cmd_demo(args: argparse.Namespace) -> None:
    from casf.bench.lasa import run_lasa
    from casf.methods import METHODS
    from casf.plots.shaping_figure import plot_shaping

    out = Path(args.out)
    args.json, args.trajectories = str(out / "lasa_sshape.json"), str(out / "lasa_sshape_trajectories.npz")
    protocol, config, cache = lasa_setup(args)
    print(f"wrote {plot_shaping(out / 'shaping.png')}")
    runs = run_lasa(["Sshape"], METHODS, protocol, config, cache, figure=shape_figures(out), progress=not args.no_progress)
    write_lasa_outputs(args, runs, protocol, config)


def register(commands: Commands) -> None:
    demo = commands.top.add_parser("demo", help="the main job on built-in data: SFP on LASA Sshape, every method, table + figures")
    demo.add_argument("--out", default="casf-demo")
    add_lasa_arguments(demo)
    demo.set_defaults(func=cmd_demo, out_folder=True)
