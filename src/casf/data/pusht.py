"""The PushT demonstrations of Diffusion Policy (``pusht_cchi_v7_replay.zarr``, a zarr v2 store).

Layout of the store (N steps over E episodes, all float32 on disk):

- ``meta/episode_ends`` (E,): one past the last step of every episode;
- ``data/state`` (N, 5): agent x, y, block x, y, block angle θ (pixels of the 512 × 512 table, radians);
- ``data/action`` (N, 2): the commanded agent position (pixels);
- ``data/img`` (N, 96, 96, 3): rendered frames, 0–255 (2.8 GB as float32, so read per episode).

Needs ``zarr`` (``pip install "casf[pusht]"``). The path is always an argument: the package
knows no location of the data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

REQUIRED_KEYS = ("meta/episode_ends", "data/state", "data/action")


@dataclass
class PushTData:
    """Per-episode lists: ``states[e]`` (T_e, 5) and ``actions[e]`` (T_e, 2) float64 tensors in pixels
    (and radians for θ), ``images[e]`` (T_e, 96, 96, 3) uint8 tensors or None; ``episodes`` holds the
    store's episode indices in the order of the lists."""

    states: list[Tensor]
    actions: list[Tensor]
    images: list[Tensor] | None
    episodes: list[int]

    def __len__(self) -> int:
        return len(self.states)


def load_pusht(path: str | Path, episodes: Sequence[int] | None = None, images: bool = False) -> PushTData:
    """Read the demonstrations of ``episodes`` (None: all) from the zarr store at ``path``.

    Images, when asked for, are read one episode at a time and rounded to uint8.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: ``path`` is not a zarr store, the store lacks one of the arrays above (named), or an episode index is out of range.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"PushT data not found: {path}")
    try:
        import zarr
    except ImportError as err:
        raise ImportError('PushT data needs zarr: pip install "casf[pusht]"') from err
    try:
        store = zarr.open_group(str(path), mode="r")
    except zarr.errors.GroupNotFoundError as err:
        raise ValueError(f"{path} is not a zarr store (the PushT demonstrations: pusht_cchi_v7_replay.zarr)") from err
    for key in REQUIRED_KEYS + (("data/img",) if images else ()):
        if key not in store:
            raise ValueError(f"PushT store {path} has no array {key!r}")
    ends = np.asarray(store["meta/episode_ends"][:], dtype=np.int64)
    starts = np.r_[0, ends[:-1]]
    chosen = list(range(len(ends))) if episodes is None else [int(e) for e in episodes]
    bad = [e for e in chosen if not 0 <= e < len(ends)]
    if bad:
        raise ValueError(f"episodes must lie in [0, {len(ends)}), got {bad}")
    state = np.asarray(store["data/state"][:], dtype=np.float64)  # (N, 5), small
    action = np.asarray(store["data/action"][:], dtype=np.float64)  # (N, 2)
    frames = None
    if images:
        img = store["data/img"]
        frames = [torch.from_numpy(np.rint(img[starts[e] : ends[e]]).clip(0, 255).astype(np.uint8)) for e in chosen]
    return PushTData(
        states=[torch.from_numpy(state[starts[e] : ends[e]]) for e in chosen],
        actions=[torch.from_numpy(action[starts[e] : ends[e]]) for e in chosen],
        images=frames,
        episodes=chosen,
    )
