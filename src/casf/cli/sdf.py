"""`casf fit-sdf` and `casf bench sdf`: neural signed distance fields fitted to meshes, point clouds and scenes."""

from __future__ import annotations

import argparse
from pathlib import Path

from casf.cli.args import Commands, positive, suffixed

MIN_SDF_SAMPLES = 100  # fit-sdf / bench sdf --samples: fewer leave too few surface points to fit or check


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


def sdf_config(args: argparse.Namespace):
    """The :class:`~casf.fields.sdf_fit.SDFFitConfig` of the SDF options, checked."""
    from casf.fields.sdf_fit import SDFFitConfig

    positive(args, "samples")
    if args.samples < MIN_SDF_SAMPLES:
        raise ValueError(f"--samples must be at least {MIN_SDF_SAMPLES} (points to fit and to check the fit on), got {args.samples}")
    return SDFFitConfig(hidden=args.hidden, depth=args.depth, fourier=args.fourier, steps=args.steps, unsigned=args.unsigned,
                        lambda_eik=args.lambda_eik, seed=args.seed)


def cmd_fit_sdf(args: argparse.Namespace) -> None:
    import json

    from casf.bench.sdf import fit_source
    from casf.plots.sdf_figure import plot_sdf

    suffixed(args.out, ".safetensors", "--out")
    field, metrics, mesh, exact, data = fit_source(args.source, sdf_config(args), args.samples, not args.no_progress)
    print(f"wrote {field.save(args.out, notes=metrics)}")
    print(json.dumps(metrics, indent=2))
    if args.json:
        from casf.bench.report import write_report

        print(f"wrote {write_report(args.json, [metrics], command=args.command_line, seed=args.seed, task='fit-sdf', source=args.source)}")
    if args.plot:
        print(f"wrote {plot_sdf(field, args.plot, data.lo.numpy(), data.hi.numpy(), mesh, exact, title=args.source)}")


def cmd_bench_sdf(args: argparse.Namespace) -> None:
    from casf.bench.report import write_report
    from casf.bench.sdf import check_scene, fit_source, shaping_comparison
    from casf.plots.sdf_figure import plot_sdf

    scenes = [check_scene(scene) for scene in args.scenes.split(",")]  # every name before the first fit
    rows = []
    for scene in scenes:
        field, metrics, mesh, exact, data = fit_source(f"scene:{scene}", sdf_config(args), args.samples, not args.no_progress)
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
        path = write_report(args.json, rows, command=args.command_line, seed=args.seed, task="neural-sdf", config=vars(sdf_config(args)))
        print(f"wrote {path}")


def register(commands: Commands) -> None:
    fit = commands.top.add_parser("fit-sdf", help="fit a neural SDF to a mesh, a point cloud (.npz: points, normals) or scene:<name>")
    fit.add_argument("source", help="mesh file (stl/obj/ply/off), point cloud .npz, or scene:sphere|vase|box|torus|link|u-shape")
    fit.add_argument("--out", required=True, help="the field's .safetensors (a .json is written beside it)")
    fit.add_argument("--json", help="write the accuracy metrics here")
    fit.add_argument("--plot", help="write SDF slices (and the zero level set beside the mesh) here")
    add_sdf_arguments(fit)
    fit.set_defaults(func=cmd_fit_sdf)

    bench = commands.bench.add_parser("sdf", help="fit every scene, report accuracy and speed, shape with the learned U obstacle")
    bench.add_argument("--scenes", default="sphere,box,torus,vase,link,u-shape")
    bench.add_argument("--json")
    bench.add_argument("--plots", help="folder for one figure per scene")
    add_sdf_arguments(bench)
    bench.set_defaults(func=cmd_bench_sdf)
