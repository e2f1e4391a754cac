"""The `casf` command line: plots, benchmarks and the demo."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t]


def cmd_plot_shaping(args) -> None:
    from casf.plots.shaping_figure import plot_shaping

    print(f"wrote {plot_shaping(args.out, resolution=args.resolution)}")


def cmd_bench_speed(args) -> None:
    from casf.bench.report import write_report
    from casf.bench.speed import format_table, run_speed

    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        sys.exit("--device cuda requested but torch.cuda.is_available() is False")
    rows = run_speed(
        dims=_ints(args.dims), constraints=_ints(args.constraints), batches=_ints(args.batches), device=args.device,
        dtype=DTYPES[args.dtype], compile=args.compile, min_time=args.min_time, seed=args.seed,
        progress=(lambda line: print(line, file=sys.stderr, flush=True)) if args.verbose else None,
    )
    print(format_table(rows))
    if args.json:
        print(f"wrote {write_report(args.json, rows, seed=args.seed, device=args.device, dtype=args.dtype)}")


def _lasa_setup(args):
    """(protocol, config, cache) from the common LASA arguments."""
    from casf.bench.lasa import LasaProtocol, lasa_config

    overrides = {"seed": args.seed}
    if args.quick:
        overrides.update(steps=300, hidden=128, depth=2, warmup_steps=30)
    if args.train_steps:
        overrides["steps"] = args.train_steps
    if args.gain is not None:
        overrides["gain"] = args.gain
    return LasaProtocol(), lasa_config(**overrides), Path(args.cache)


def _write_lasa_outputs(args, runs, protocol, config) -> None:
    from dataclasses import asdict

    from casf.bench.lasa import METHOD_PARAMS, format_table, save_trajectories
    from casf.bench.report import write_report

    rows = [row for run in runs for row in run.rows]
    print(format_table(rows))
    if args.json:
        path = write_report(args.json, rows, seed=args.seed, task="lasa", protocol=asdict(protocol), policy=config.to_dict(),
                            method_params=METHOD_PARAMS, int_violation_dt="10 x the LASA time step of the shape (seconds)")
        print(f"wrote {path}")
    if args.trajectories:
        print(f"wrote {save_trajectories(args.trajectories, runs)}")


def cmd_bench_lasa(args) -> None:
    from casf.bench.lasa import load_scenario, run_lasa
    from casf.data.lasa import PAPER_SHAPES
    from casf.methods import parse_methods

    protocol, config, cache = _lasa_setup(args)
    shapes = args.shapes.split(",") if args.shapes else (["Sshape"] if args.quick else list(PAPER_SHAPES))
    scenario = load_scenario(args.scenario) if args.scenario else None
    runs = run_lasa(shapes, parse_methods(args.methods), protocol, config, cache, scenario, args.leave_one_out,
                    Path(args.plots) if args.plots else None, progress=not args.no_progress)
    _write_lasa_outputs(args, runs, protocol, config)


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
    parser.add_argument("--quick", action="store_true", help="a small policy trained for 300 steps (smoke test)")
    parser.add_argument("--train-steps", type=int, default=0, help="override the training steps")
    parser.add_argument("--gain", type=float, default=None, help="override the flow gain k")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="casf", description="Constraint-aware streaming flow policies.")
    sub = parser.add_subparsers(dest="command", required=True)

    plot = sub.add_parser("plot", help="figures").add_subparsers(dest="figure", required=True)
    shaping = plot.add_parser("shaping", help="every handler on a 2-D toy field: streamlines, rollouts, correction mask")
    shaping.add_argument("--out", default="shaping.png")
    shaping.add_argument("--resolution", type=int, default=60, help="grid points per axis")
    shaping.set_defaults(func=cmd_plot_shaping)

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
    speed.add_argument("--seed", type=int, default=0)
    speed.add_argument("--verbose", "-v", action="store_true", help="print each row as it is measured")
    speed.set_defaults(func=cmd_bench_speed)

    lasa = bench.add_parser("lasa", help="LASA with obstacles: train an SFP per shape, every method, Table II")
    lasa.add_argument("--shapes", help="comma-separated LASA shapes (default: the paper's 9; --quick: Sshape)")
    lasa.add_argument("--methods", help="comma-separated methods (default: all)")
    lasa.add_argument("--scenario", help='JSON {"<Shape>": [{"type": "sphere", "center": [x, y], "radius": r}, ...]}')
    lasa.add_argument("--json", help="write rows, protocol, command, seed and versions here")
    lasa.add_argument("--plots", help="write one figure per shape into this folder")
    lasa.add_argument("--trajectories", help="save every rollout and the ground truth to this .npz")
    lasa.add_argument("--leave-one-out", action="store_true", help="7 folds per shape, each demo held out once")
    add_lasa_arguments(lasa)
    lasa.set_defaults(func=cmd_bench_lasa)

    demo = sub.add_parser("demo", help="the main job on built-in data: SFP on LASA Sshape, every method, table + figures")
    demo.add_argument("--out", default="casf-demo")
    add_lasa_arguments(demo)
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
