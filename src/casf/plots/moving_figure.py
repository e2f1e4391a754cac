"""The moving-obstacle figure: the give-way field and the rollouts at three instants as a circle crosses a LASA path."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from casf.plots.files import save_figure

SHOWN = {"none": ("unshaped", "tab:gray"), "casf-barrier-static": ("static-world barrier", "tab:orange"),
         "casf-barrier": ("relative barrier (gives way)", "tab:blue"), "cbf": ("time-varying CBF-QP", "tab:green")}


def plot_moving_crossing(figure: dict, out: str | Path, resolution: int = 25) -> Path:
    """Three panels (before, at and after the crossing time t_c): the test demonstration, the circle where it is then, the
    first start's rollouts up to then (a dot where each is), and the relative barrier's answer to a still policy (v = 0)
    on a grid — the motion it adds to give way. ``figure``: {"scene", "paths", "shape", "protocol"} of
    :func:`casf.bench.moving2d.run_moving2d`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from casf.bench.moving2d import moving_handler

    scene, paths, shape = figure["scene"], figure["paths"], figure["shape"]
    truth = shape.demos[figure["protocol"].test_demo].numpy()
    dt = shape.dt
    instants = [scene.time - 0.5 * scene.passing_time(), scene.time, scene.time + 0.5 * scene.passing_time()]
    everything = np.concatenate([truth, *[p[:, 0] for p in paths.values()]])
    lo, hi = everything.min(0) - 0.3, everything.max(0) + 0.3
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], resolution), np.linspace(lo[1], hi[1], resolution))
    grid = torch.tensor(np.stack([gx.ravel(), gy.ravel()], -1))
    fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.8), constrained_layout=True)
    for ax, t in zip(axes, instants):
        handler, circle, _ = moving_handler("casf-barrier", scene, 1.0)
        handler = handler.double()
        circle.update(position=torch.as_tensor(scene.centre(t)), velocity=torch.as_tensor(scene.velocity))
        give = handler(grid, torch.zeros_like(grid)).numpy()
        speed = np.linalg.norm(give, axis=-1)
        moving = speed > 1e-3 * max(speed.max(), 1e-12)
        step = (hi[0] - lo[0]) / resolution  # the fastest arrow spans one grid cell
        ax.quiver(grid[moving, 0], grid[moving, 1], give[moving, 0], give[moving, 1], speed[moving], cmap="Purples",
                  angles="xy", scale_units="xy", scale=max(speed.max(), 1e-12) / step, width=0.004)
        ax.plot(truth[:, 0], truth[:, 1], color="black", lw=1.0, ls=":", label="test demonstration")
        ax.add_patch(Circle(scene.centre(t), scene.radius, color="tab:red", alpha=0.35, label="moving circle"))
        ax.arrow(*scene.centre(t), *(0.5 * scene.velocity / max(np.linalg.norm(scene.velocity), 1e-12)), color="tab:red",
                 width=0.01, length_includes_head=True)
        k = min(int(round(t / dt)), min(len(p) for p in paths.values()) - 1)
        for method, (label, colour) in SHOWN.items():
            if method in paths:
                path = paths[method][:, 0]
                ax.plot(path[: k + 1, 0], path[: k + 1, 1], color=colour, lw=1.6, label=label)
                ax.plot(*path[k], "o", color=colour, ms=5)
        ax.set_title(f"t = {t:.2f} s ({'before' if t < scene.time else 'after' if t > scene.time else 'at'} the crossing)")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
    axes[0].legend(loc="lower left", fontsize=7)
    fig.suptitle(f"LASA {shape.name}: a circle crossing {scene.direction} at {scene.factor:g} x the demonstration's speed; "
                 "arrows: what the relative barrier adds to a still policy (v = 0) to give way", fontsize=10)
    return save_figure(fig, out, dpi=110)
