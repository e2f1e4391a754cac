"""Writing figures: one place that makes the folder, saves and closes."""

from __future__ import annotations

from pathlib import Path


def save_figure(fig, out: str | Path, dpi: int) -> Path:
    """Save a matplotlib figure to ``out`` (its folder created; PNG where ``out`` has no suffix), close it, return the path."""
    import matplotlib.pyplot as plt

    out = Path(out) if Path(out).suffix else Path(out).with_name(Path(out).name + ".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return out
