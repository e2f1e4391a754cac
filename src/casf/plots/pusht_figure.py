"""PushT pictures: per method one episode's final frame with the agent's path over the scene (the paper's
Figure 3), and GIFs of an episode per method."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from casf.envs.pusht import TABLE_SIZE, PushTObstacleEnv, Scenario  # noqa: E402
from casf.plots.files import save_figure


def final_frame(scenario: Scenario, state: np.ndarray) -> np.ndarray:
    """The rendered table (H, W, 3) at ``state`` with the scenario's obstacles."""
    env = PushTObstacleEnv(scenario)
    env.reset(state=state)
    frame = env.render(visualize=True)
    env.close()
    return frame


def plot_pusht_rollouts(episodes: dict[str, list[dict]], scenario: Scenario, out: str | Path, rows: list[dict], index: int = 0) -> Path:
    """One panel per method: episode ``index``'s final frame, its agent path, coverage and steps in the title."""
    methods = list(episodes)
    cols = min(3, len(methods))
    nrows = -(-len(methods) // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 4.4 * nrows), squeeze=False, constrained_layout=True)
    for ax, method in zip(axes.flat, methods):
        episode = episodes[method][index]
        frame = final_frame(scenario, episode["final_state"])
        scale = frame.shape[0] / TABLE_SIZE
        ax.imshow(frame)
        ax.plot(episode["path"][:, 0] * scale, episode["path"][:, 1] * scale, color="tab:cyan", linewidth=1.5)
        ax.plot(*(episode["path"][0] * scale), "o", color="tab:cyan")
        row = next(r for r in rows if r["method"] == method)
        ax.set_title(f"{method} (seed {episode['seed']}): coverage {episode['coverage']:.2f}, {episode['steps']} steps\n"
                     f"all episodes: success {row['success_rate']:.2f}, contacts {row['obstacle_contacts']:.1f}", fontsize=8)
        ax.set(xticks=[], yticks=[])
    for ax in list(axes.flat)[len(methods):]:
        ax.set_visible(False)
    return save_figure(fig, out, dpi=100)


def write_gif(frames: np.ndarray, out: str | Path, upscale: int = 4, fps: int = 10) -> Path:
    """Frames (T, H, W, 3) uint8 to an animated GIF, each pixel ``upscale`` × ``upscale``."""
    from PIL import Image

    big = np.repeat(np.repeat(frames, upscale, axis=1), upscale, axis=2)
    images = [Image.fromarray(f) for f in big]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return out


def write_rollout_gifs(policy, episodes: dict[str, list[dict]], scenario: Scenario, methods, folder: Path, name: str, protocol,
                       success_coverage: float) -> list[Path]:
    """Re-run the first episode of every method with frames and write ``pusht_<scenario>_<method>.gif``."""
    from casf.bench.pusht import pusht_handler, rollout_episodes

    paths = []
    for method in methods:
        handler = None if method == "none" else pusht_handler(method, scenario, policy).float()
        (episode,) = rollout_episodes(policy, handler, scenario, [episodes[method][0]["seed"]], protocol.max_steps, success_coverage,
                                      frames=True)
        paths.append(write_gif(episode["frames"], folder / f"pusht_{Path(name).stem}_{method}.gif"))
    return paths
