"""Per-shape LASA figure: one panel per method with the shaped policy field, the correction mask and the rollouts."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
import torch  # noqa: E402
from torch import Tensor  # noqa: E402

from casf.bench.lasa_observe import observe  # noqa: E402
from casf.fields import FieldStack  # noqa: E402
from casf.fields.spec import field_from_spec  # noqa: E402
from casf.methods import make_handler  # noqa: E402
from casf.plots.fields2d import draw_obstacles, draw_shaped_field  # noqa: E402
from casf.plots.files import save_figure
from casf.policy import FlowController  # noqa: E402

TEST_DEMO_COLOR = "lime"  # the held-out demonstration: visible on the dark end of the correction's colour map


def policy_field(policy: FlowController, demos: list[Tensor], dt: float, observation: str = "position-velocity",
                 start: Tensor | None = None):
    """x -> v(x, t = 0 | h(x)) in physical units (a policy or an ensemble), h(x) = two copies of the observation
    (:func:`casf.bench.lasa_observe.observe`) at x with ẋ_demo(x), the velocity of the nearest demo sample (and the start
    x₀ = ``start`` (2,), when observed).

    The policy's velocity depends on the history; the nearest demonstrated velocity makes
    a static picture of what the policy does at each point when it arrives as the demos did.
    """
    points = torch.cat([d[:-1] for d in demos]).float()
    velocities = torch.cat([(d[1:] - d[:-1]) / dt for d in demos]).float()

    def nominal(x: Tensor) -> Tensor:
        xf = x.float()
        v_demo = velocities[torch.cdist(xf, points).argmin(-1)]
        starts = None if start is None else start.float().expand_as(xf)
        obs = observe(xf, xf, dt, observation, commanded=v_demo, blend=1.0, start=starts)  # ẋ = ẋ_demo exactly
        obs = obs.unsqueeze(1).expand(-1, policy.config.obs_horizon, -1)
        with torch.no_grad():
            return policy.plan_velocity(obs)(xf, 0.0).to(x)

    return nominal


def plot_lasa_shape(run, out: str | Path, resolution: int = 45) -> Path:
    """Write the figure of one :class:`~casf.bench.lasa.ShapeRun` to ``out`` (the first start bold, the others thin)."""
    methods = [r["method"] for r in run.rows]
    obstacles = [field_from_spec(s) for s in run.specs]
    stack = FieldStack(obstacles)
    everything = torch.cat([torch.as_tensor(p).reshape(-1, 2) for p in [run.truth, *run.paths.values()]])
    lo, hi = everything.min(0).values - 0.25, everything.max(0).values + 0.25
    extent = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    nominal = policy_field(run.policy, run.shape.demos, run.shape.dt, run.observation, run.starts[0])
    cols = min(3, len(methods))
    rows = -(-len(methods) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.3 * cols, 4.3 * rows), squeeze=False, constrained_layout=True)
    image = None
    for ax, method in zip(axes.flat, methods):
        handler = make_handler(method, obstacles, **run.params.get(method, {}))
        image = draw_shaped_field(ax, handler, nominal, extent, resolution)
        draw_obstacles(ax, stack, extent)
        for demo in run.shape.demos:
            ax.plot(demo[:, 0], demo[:, 1], color="0.75", linewidth=0.6, zorder=2)
        ax.plot(run.truth[:, 0], run.truth[:, 1], color=TEST_DEMO_COLOR, linewidth=1.2, zorder=3.5)  # above the obstacle it crosses
        ax.plot(run.paths["none"][:, 0, 0], run.paths["none"][:, 0, 1], "--", color="tab:orange", linewidth=1.4, zorder=4)
        path = run.paths[method]
        ax.plot(path[:, 1:, 0], path[:, 1:, 1], color="tab:cyan", linewidth=0.6, alpha=0.6, zorder=5)
        ax.plot(path[:, 0, 0], path[:, 0, 1], color="tab:cyan", linewidth=2.0, zorder=5)
        ax.plot(*path[0, 0], "o", color="tab:cyan", zorder=6)
        row = next(r for r in run.rows if r["method"] == method)
        ax.set_title(f"{method}\nmFD {row['masked_frechet']:.3f} ± {row['masked_frechet_std']:.3f}, MPD {row['mpd']:.3f}", fontsize=10)
        ax.set(xlim=extent[:2], ylim=extent[2:], aspect="equal", xticks=[], yticks=[])
    for ax in list(axes.flat)[len(methods):]:
        ax.set_visible(False)
    key = [Line2D([], [], color="0.75", linewidth=0.8, label="demonstrations"),
           Line2D([], [], color=TEST_DEMO_COLOR, linewidth=1.2, label="held-out test demo"),
           Line2D([], [], color="tab:orange", linestyle="--", linewidth=1.4, label="unshaped SFP, first start"),
           Line2D([], [], color="tab:cyan", linewidth=2.0, marker="o", label="the panel's method, first start (thin: the others)"),
           Patch(facecolor="0.35", edgecolor="k", label="obstacle")]
    fig.legend(handles=key, loc="outside lower center", ncol=len(key), fontsize=9, frameon=False)
    fig.colorbar(image, ax=axes, shrink=0.6, label="correction ‖ṽ − v‖ of the policy field at t = 0")
    fig.suptitle(f"LASA {run.shape.name}: policy field shaped by each method, closed-loop rollouts from "
                 f"{run.paths['none'].shape[1]} starts")
    return save_figure(fig, out, dpi=100)


def plot_lasa_grid(runs, out: str | Path, method: str = "casf-barrier", cols: int = 6) -> Path:
    """One small panel per shape: demonstrations, obstacle, unshaped rollout (first start) and ``method`` from every start."""
    cols = min(cols, len(runs))
    rows = -(-len(runs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.6 * rows), squeeze=False, constrained_layout=True)
    for ax, run in zip(axes.flat, runs):
        stack = FieldStack([field_from_spec(s) for s in run.specs])
        extent = (-1.3, 1.3, -1.3, 1.3)
        draw_obstacles(ax, stack, extent, resolution=120)
        for demo in run.shape.demos:
            ax.plot(demo[:, 0], demo[:, 1], color="0.75", linewidth=0.5)
        ax.plot(run.paths["none"][:, 0, 0], run.paths["none"][:, 0, 1], "--", color="tab:orange", linewidth=1.0)
        if method in run.paths:
            path = run.paths[method]
            ax.plot(path[..., 0], path[..., 1], color="tab:cyan", linewidth=0.7)
            row = next(r for r in run.rows if r["method"] == method)
            ax.set_title(f"{run.shape.name}: mFD {row['masked_frechet']:.2f}, ok {row['success']:.0%}", fontsize=8)
        ax.set(xlim=extent[:2], ylim=extent[2:], aspect="equal", xticks=[], yticks=[])
    for ax in list(axes.flat)[len(runs):]:
        ax.set_visible(False)
    fig.suptitle(f"LASA: {method} from every start (cyan), unshaped SFP (orange), demonstrations (grey)")
    return save_figure(fig, out, dpi=90)
