"""`casf bench speed` and `casf bench barrier`: the handlers on their own, time per call and the barrier's guarantee per Euler step."""

from __future__ import annotations

import argparse
import sys

from casf.cli.args import Commands, floats, ints, positive

DTYPES = ("float32", "float64")


def cmd_bench_speed(args: argparse.Namespace) -> None:
    import torch

    from casf.bench.report import write_report
    from casf.bench.speed import format_arm_table, format_table, run_arm_speed, run_speed

    torch.manual_seed(args.seed)
    positive(args, "min_time")
    if args.threads < 0 or args.obstacles < 0:
        raise ValueError(f"--threads and --obstacles must be >= 0, got {args.threads} and {args.obstacles}")
    if args.threads:  # one by default: with more on a busy machine tiny LAPACK calls can stall 100x
        torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}" + ("" if args.threads else " (torch's default: --threads 0)"), flush=True)
    try:
        device = torch.device(args.device)
    except RuntimeError as err:
        raise ValueError(f"--device {args.device!r} is not a torch device: {err}") from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"--device must be cpu or cuda[:N], got {args.device!r}")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but torch.cuda.is_available() is False")
    progress = (lambda line: print(line, file=sys.stderr, flush=True)) if args.verbose else None
    dims, constraints, batches = ints(args.dims, "--dims"), ints(args.constraints, "--constraints"), ints(args.batches, "--batches")
    robots = [name for name in args.robots.split(",") if name.strip()] if args.robots else []
    if robots:  # every option checked before the first measurement
        from casf.robots.model import model_path

        arm_batches = ints(args.arm_batches, "--arm-batches")
        for name in robots:
            model_path(name)
    elif args.arm_only:
        raise ValueError("--arm-only measures the arm step only: name the robots with --robots")
    dtype = getattr(torch, args.dtype)
    if args.moving:  # the moving world's tick against the still world's, and nothing else
        from casf.bench.speed import format_moving_table, run_moving_speed

        rows = run_moving_speed(robots=robots or ["panda"], obstacles=args.obstacles, min_time=max(args.min_time, 1.0),
                                seed=args.seed, progress=progress)
        print(format_moving_table(rows))
        if args.json:
            print(f"wrote {write_report(args.json, rows, command=args.command_line, seed=args.seed, device=args.device)}")
        return
    rows = [] if args.arm_only else run_speed(
        dims=dims, constraints=constraints, batches=batches, device=args.device, dtype=dtype, compile=args.compile,
        min_time=args.min_time, seed=args.seed, progress=progress,
    )
    if rows:
        print(format_table(rows))
    if robots:
        arm = run_arm_speed(robots=robots, obstacles=args.obstacles, batches=arm_batches,
                            dtype=dtype, min_time=args.min_time, seed=args.seed, progress=progress)
        print(format_arm_table(arm))
        rows += arm
    if args.json:
        print(f"wrote {write_report(args.json, rows, command=args.command_line, seed=args.seed, device=args.device, dtype=args.dtype)}")


def cmd_bench_barrier(args: argparse.Namespace) -> None:
    from casf.bench.barrier import format_table, run_barrier
    from casf.bench.report import write_report

    scenes = args.scenes.split(",") if args.scenes else None
    positive(args, "rollouts", "steps", "cap", "alpha", "kappa")  # α0 = 0: no barrier to test
    rows = run_barrier(scenes=scenes, rollouts=args.rollouts, steps=args.steps, cap=args.cap, speeds=floats(args.speeds, "--speeds"),
                       alpha=args.alpha, kappa=args.kappa, seed=args.seed,
                       progress=None if args.no_progress else (lambda row: print(row, file=sys.stderr, flush=True)))
    print(format_table(rows))
    if args.json:
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="barrier-interacting-constraints",
                            dtype="float64")
        print(f"wrote {path}")


def register(commands: Commands) -> None:
    speed = commands.bench.add_parser("speed", help="time per call / per sample of every handler")
    speed.add_argument("--json", help="write the rows and environment here")
    speed.add_argument("--device", default="cpu")
    speed.add_argument("--dtype", choices=DTYPES, default="float32")
    speed.add_argument("--dims", default="2,7")
    speed.add_argument("--constraints", default="1,8,32")
    speed.add_argument("--batches", default="1,64,1024,16384")
    speed.add_argument("--compile", action="store_true", help="also time CASF-barrier through torch.compile")
    speed.add_argument("--min-time", type=float, default=0.3, help="seconds of repeats per configuration")
    speed.add_argument("--threads", type=int, default=1,
                       help="torch threads (default 1: reproducible rows on a shared machine; 0: torch's default); the "
                            "output and the JSON's environment say how many ran")
    speed.add_argument("--robots", default="panda", help="arm rows for these robots ('' for none): Panda, 105 points, joint limits")
    speed.add_argument("--obstacles", type=int, default=8, help="workspace obstacles in the arm rows")
    speed.add_argument("--arm-batches", default="1,64,1024")
    speed.add_argument("--arm-only", action="store_true", help="only the arm rows")
    speed.add_argument("--moving", action="store_true", help="only the moving world's control tick (obstacles wrapped in Moving, "
                                                             "coming at the arm) against the still world's, eager and compiled")
    speed.add_argument("--seed", type=int, default=0)
    speed.add_argument("--verbose", "-v", action="store_true", help="print each row as it is measured")
    speed.set_defaults(func=cmd_bench_speed)

    barrier = commands.bench.add_parser("barrier", help="the barrier's Euler guarantee with many constraints at once: pushed rollouts")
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
