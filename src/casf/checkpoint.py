"""Safe checkpoints: tensors in safetensors, everything else in a JSON beside it. No pickle.

``save_checkpoint("x.safetensors", tensors, meta, kind)`` writes ``x.safetensors`` and
``x.json`` = {"format": kind, "version": FORMAT_VERSION, **meta}. Loading checks the
kind and version, parses both files, and refuses non-finite tensors, naming the file
and the key.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

from casf.checkpoint_meta import FORMAT_VERSION, checkpoint_paths, read_meta


def save_checkpoint(path: str | Path, tensors: dict[str, Tensor], meta: dict, kind: str) -> Path:
    """Write tensors and metadata; returns the .safetensors path."""
    weights, sidecar = checkpoint_paths(path)
    weights.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(weights))
    sidecar.write_text(json.dumps({"format": kind, "version": FORMAT_VERSION, **meta}, indent=2))
    return weights


def load_checkpoint(path: str | Path, kind: str) -> tuple[dict[str, Tensor], dict]:
    """(tensors, metadata) of a checkpoint written by :func:`save_checkpoint` with this ``kind``."""
    meta = read_meta(path, kind)
    weights, _ = checkpoint_paths(path)
    try:
        tensors = load_file(str(weights))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"{weights} is not a readable safetensors file: {err}") from err
    for key, t in tensors.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"{weights}: tensor {key!r} has non-finite entries")
    return tensors, meta


def load_state_into(module: torch.nn.Module, tensors: dict[str, Tensor], source: Path | str) -> None:
    """``module.load_state_dict(tensors)`` with errors that name the file and the keys or shapes."""
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    unexpected = sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise ValueError(f"{source}: weights do not match the model (missing {missing[:5]}, unexpected {unexpected[:5]})")
    for key, t in tensors.items():
        if t.shape != own[key].shape:
            raise ValueError(f"{source}: {key!r} has shape {tuple(t.shape)}, the model expects {tuple(own[key].shape)}")
    module.load_state_dict(tensors)
