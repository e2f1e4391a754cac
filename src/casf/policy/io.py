"""Saving and loading streaming flow policies: safetensors weights + JSON (config, normalisers, notes)."""

from __future__ import annotations

from pathlib import Path

import torch

from casf.checkpoint import load_checkpoint, load_state_into, save_checkpoint
from casf.checkpoint_meta import read_meta
from casf.policy.config import SFPConfig
from casf.policy.sfp import StreamingFlowPolicy

KIND = "casf-streaming-flow-policy"
NORMALIZERS = ("obs_normalizer", "action_normalizer")


def save_policy(policy: StreamingFlowPolicy, path: str | Path, notes: dict | None = None) -> Path:
    """Write ``path`` (.safetensors: network weights) and its .json (config, normaliser statistics, notes)."""
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith(NORMALIZERS)}
    normalizers = {name: {"lo": getattr(policy, name).lo.tolist(), "hi": getattr(policy, name).hi.tolist()} for name in NORMALIZERS}
    meta = {"config": policy.config.to_dict(), "normalizers": normalizers, "notes": notes or {}}
    return save_checkpoint(path, state, meta, KIND)


def load_policy(path: str | Path, map_location: str | torch.device = "cpu") -> StreamingFlowPolicy:
    """The policy saved at ``path``; clear errors for a missing, corrupt or mismatched file."""
    tensors, meta = load_checkpoint(path, KIND)
    try:
        config = SFPConfig.from_dict(meta["config"])
        normalizers = meta["normalizers"]
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: bad policy metadata: {err}") from err
    try:
        policy = StreamingFlowPolicy(config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: the config does not build a policy: {err}") from err
    for name in NORMALIZERS:
        norm = getattr(policy, name)
        bounds = {}
        for bound in ("lo", "hi"):
            where = f"{path}: normaliser {name}.{bound}"
            try:
                bounds[bound] = torch.as_tensor(normalizers[name][bound], dtype=norm.lo.dtype)
            except (KeyError, TypeError, ValueError, RuntimeError) as err:
                raise ValueError(f"{where} must be a list of {norm.lo.shape[0]} numbers ({type(err).__name__}: {err})") from err
            if bounds[bound].shape != norm.lo.shape or not torch.isfinite(bounds[bound]).all():
                raise ValueError(f"{where} must be {norm.lo.shape[0]} finite numbers")
        if (bounds["lo"] > bounds["hi"]).any():
            i = int((bounds["lo"] > bounds["hi"]).nonzero()[0, 0])
            raise ValueError(f"{path}: normaliser {name} has lo[{i}] = {bounds['lo'][i].item()} > hi[{i}] = {bounds['hi'][i].item()}")
        for bound, values in bounds.items():
            getattr(norm, bound).copy_(values)
            tensors[f"{name}.{bound}"] = getattr(norm, bound)
    load_state_into(policy, tensors, path)
    return policy.to(map_location).eval()


def policy_path(path: str | Path, what: str, command: str) -> Path:
    """The policy file ``path`` names (``policy.safetensors`` or the folder holding it), its files checked without
    loading its weights; ``what`` and ``command`` name the kind of policy and the command that trains one."""
    path = Path(path)
    path = path / "policy.safetensors" if path.is_dir() else path
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path} (train one with `{command}`)")
    read_meta(path, KIND)
    return path


def read_notes(path: str | Path) -> dict:
    """The notes a policy was saved with (what it was trained for), without loading its weights."""
    meta = read_meta(path, KIND)
    notes = meta.get("notes", {})
    return notes if isinstance(notes, dict) else {}
