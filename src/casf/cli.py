"""The `casf` command line: plots, benchmarks and the demo."""

from __future__ import annotations

import argparse
import sys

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


def cmd_demo(args) -> None:
    from pathlib import Path

    from casf.plots.shaping_figure import plot_shaping

    out = Path(args.out)
    print(f"wrote {plot_shaping(out / 'shaping.png')}")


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

    demo = sub.add_parser("demo", help="the main job on built-in data")
    demo.add_argument("--out", default="casf-demo")
    demo.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    args.func(args)


if __name__ == "__main__":
    main()
