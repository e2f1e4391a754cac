"""`casf train pusht` and `casf bench pusht`: the PushT policies and the benchmark with obstacles and bounds."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from casf.cli.args import Commands, note_resume


def pusht_data(args: argparse.Namespace) -> Path:
    """The PushT demonstrations from --data or $CASF_PUSHT_ZARR, which must exist."""
    path = args.data or os.environ.get("CASF_PUSHT_ZARR")
    if not path:
        raise ValueError("give the PushT demonstrations with --data PATH (or CASF_PUSHT_ZARR); "
                         "download: https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip")
    if not Path(path).exists():
        raise FileNotFoundError(f"PushT data not found: {path}")
    return Path(path)


def cmd_train_pusht(args: argparse.Namespace) -> None:
    from casf.bench.pusht import pusht_config, train_pusht

    overrides = {k: v for k, v in (("steps", args.steps), ("hidden", args.hidden), ("seed", args.seed)) if v is not None}
    config = pusht_config(args.obs, **overrides)
    note_resume(args)
    _check_resumed_observation(args)
    policy = train_pusht(pusht_data(args), args.out, config, resume=args.resume, progress=not args.no_progress,
                         time_budget=args.time_budget)
    print(f"wrote {Path(args.out) / 'policy.safetensors'} ({policy.config.steps} steps configured)")


def _check_resumed_observation(args: argparse.Namespace) -> None:
    """--resume continues the training in --out: it must be of a policy that observes --obs (checked in the train
    state's metadata, before the demonstrations load)."""
    from casf.checkpoint_meta import read_meta
    from casf.policy.train import TRAIN_STATE_KIND

    state = Path(args.out) / "train_state.safetensors"
    if not (args.resume and state.is_file()):
        return
    trained = read_meta(state, TRAIN_STATE_KIND).get("notes", {}).get("obs")
    if trained not in (None, args.obs):
        raise ValueError(f"{state} is the training of a {trained} policy, not --obs {args.obs}: "
                         f"give --obs {trained}, or a fresh --out")


def cmd_bench_pusht(args: argparse.Namespace) -> None:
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
    from casf.checks import require_number
    from casf.data.pusht import load_pusht
    from casf.envs.pusht import Scenario, crossing_fraction, default_scenario, load_scenario
    from casf.eval.stats import format_paired
    from casf.methods import parse_methods

    protocol = pusht_protocol(args.protocol, args.episodes, args.first_seed)  # a bad count fails before anything loads
    require_number(args.margin, "--margin")
    if args.protocol == "sfp" and (args.scenario or args.methods):
        raise ValueError("--protocol sfp runs the bare policy without obstacles: drop --scenario and --methods")
    if args.protocol == "sfp":
        scenario, name, methods = Scenario(), "none (SFP protocol)", ["none"]
    else:  # the scenario and the methods named, before the policy and the data load
        name = args.scenario or "prototype"
        scenario = default_scenario(name) if not name.endswith(".json") else load_scenario(name)
        methods = parse_methods(args.methods)
    data_path = pusht_data(args)
    policy = load_pusht_policy(args.policy)
    obs = observation_kind(policy.config)
    if args.obs not in (None, obs):
        raise ValueError(f"{args.policy} is a {obs} policy, not {args.obs}")
    data = load_pusht(data_path)
    threshold = float(demo_final_coverage(data).min())
    print(f"success threshold: final coverage > {threshold:.4f} (the lowest final coverage of the {len(data)} demonstrations)")
    if args.protocol != "sfp":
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


def register(commands: Commands) -> None:
    train = commands.train.add_parser("pusht", help="an SFP on the PushT demonstrations (resumable)")
    train.add_argument("--obs", choices=("state", "image"), default="state")
    train.add_argument("--data", help="pusht_cchi_v7_replay.zarr (default $CASF_PUSHT_ZARR)")
    train.add_argument("--out", required=True, help="folder for policy.safetensors and train_state.safetensors")
    train.add_argument("--steps", type=int, help="training steps (default 20,000 state, 50,000 image)")
    train.add_argument("--hidden", type=int)
    train.add_argument("--time-budget", type=float, help="stop (checkpointed, resumable) after this many seconds")
    train.add_argument("--resume", action="store_true", help="continue from --out/train_state.safetensors")
    train.add_argument("--seed", type=int)
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(func=cmd_train_pusht, out_folder=True)

    bench = commands.bench.add_parser("pusht", help="PushT with obstacles / bounds: every method, the paper's Table I")
    bench.add_argument("--obs", choices=("state", "image"), help="checked against the policy (default: the policy's own)")
    bench.add_argument("--policy", required=True, help="a trained policy (folder or .safetensors)")
    bench.add_argument("--data", help="pusht_cchi_v7_replay.zarr (default $CASF_PUSHT_ZARR): the success threshold")
    bench.add_argument("--protocol", choices=("table1", "sfp"), default="table1",
                       help="table1: seeds 100000+, 300 steps, a scenario; sfp: no obstacle, seeds 500-599, 200 steps")
    bench.add_argument("--episodes", type=int,
                       help="episodes from the protocol's first seed (default: the protocol's, 50 for table1, 100 for sfp)")
    bench.add_argument("--first-seed", type=int, help="start at this seed instead of the protocol's (validation seeds, e.g. 1000)")
    bench.add_argument("--margin", type=float, default=0.0,
                       help="extra clearance (px) of the shaped commands, for the agent's PD lag behind them")
    bench.add_argument("--methods", help="comma-separated (default: all)")
    bench.add_argument("--scenario", help="prototype (default), circle, box, bounds, circle_bounds, or a JSON file")
    bench.add_argument("--json")
    bench.add_argument("--plots", help="folder for the rollout figure (and GIFs with --video)")
    bench.add_argument("--video", action="store_true", help="a GIF of the first episode per method")
    bench.set_defaults(func=cmd_bench_pusht)
