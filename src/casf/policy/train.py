"""Training loop for streaming flow policies: AdamW, warm-up + cosine schedule, EMA, checkpoints, resume, DDP.

Runs single-process by default and unchanged under ``torchrun`` (DDP on gloo for
CPU, nccl for CUDA, chosen from ``WORLD_SIZE``/``LOCAL_RANK``). Randomness is a
function of (seed, rank, step) and (seed, epoch), so a run resumed from a
checkpoint continues exactly as the uninterrupted run would have.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor, nn
from tqdm.auto import tqdm

from casf.checkpoint import load_checkpoint, load_state_into, save_checkpoint
from casf.policy.io import save_policy
from casf.policy.sfp import StreamingFlowPolicy

TRAIN_STATE_KIND = "casf-train-state"


@dataclass
class TrainResult:
    """The EMA policy (the one to deploy), per-step losses (this process) and timing."""

    policy: StreamingFlowPolicy
    losses: list[float] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def ema_decay(step: int, power: float, max_decay: float) -> float:
    """Diffusion Policy's EMA warm-up: 1 − (1 + step)^(−power), capped at ``max_decay``."""
    return min(max_decay, max(0.0, 1.0 - (1.0 + step) ** (-power)))


@torch.no_grad()
def update_ema(ema: nn.Module, model: nn.Module, decay: float) -> None:
    """ema ← decay · ema + (1 − decay) · model for parameters; buffers copied."""
    for e, p in zip(ema.parameters(), model.parameters()):
        e.lerp_(p, 1.0 - decay)
    for e, b in zip(ema.buffers(), model.buffers()):
        e.copy_(b)


def _distributed() -> tuple[int, int]:
    """(rank, world size), initialising the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, Tensor], list[dict]]:
    state = opt.state_dict()
    tensors = {f"optim.{i}.{k}": v for i, s in state["state"].items() for k, v in s.items()}
    return tensors, state["param_groups"]


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, Tensor], groups: list[dict]) -> None:
    state: dict[int, dict[str, Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, i, name = key.split(".", 2)
            state.setdefault(int(i), {})[name] = value
    opt.load_state_dict({"state": state, "param_groups": groups})


def train_policy(
    policy: StreamingFlowPolicy,
    data: dict[str, Tensor],
    out: str | Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    save_every: int = 0,
    stop_after: int | None = None,
    time_budget: float | None = None,
    notes: dict | None = None,
) -> TrainResult:
    """Train ``policy`` (normalisers already fitted) on windows data["obs"] (N, T_o, O), data["action"] (N, T_p, D)
    and any further per-window keys its loss reads (``"aux"``, see :class:`SFPConfig`).

    With ``out``, writes ``out/policy.safetensors`` (+ .json; EMA weights) and
    ``out/train_state.safetensors`` (+ .json) at the end and every ``save_every`` steps;
    ``resume=True`` continues from ``out/train_state`` when it exists. ``stop_after``
    ends this call after that many steps, ``time_budget`` after that many seconds (a
    time-limited job; the learning-rate schedule still runs to ``config.steps``, so a
    resumed run continues it), checkpointing first.
    """
    cfg = policy.config
    rank, world = _distributed()
    if time_budget is not None and not 0.0 < time_budget < float("inf"):
        raise ValueError(f"time_budget must be a positive number of seconds, got {time_budget}")
    if time_budget is not None and world > 1:
        raise ValueError("time_budget is for single-process training (ranks would stop at different steps)")
    device = next(policy.parameters()).device
    if "obs" not in data or "action" not in data:
        raise ValueError(f"training data needs the keys 'obs' and 'action', got {sorted(data)}")
    data = {key: value.to(device) for key, value in data.items()}
    n = data["obs"].shape[0]
    if n == 0 or any(value.shape[0] != n for value in data.values()):
        raise ValueError(f"training data must hold the same non-zero number of windows, got {({k: v.shape[0] for k, v in data.items()})}")
    ema = copy.deepcopy(policy).requires_grad_(False)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    start, losses = 0, []
    out = Path(out) if out is not None else None
    state_path = out / "train_state.safetensors" if out is not None else None
    if resume and state_path is not None and state_path.is_file():
        tensors, meta = load_checkpoint(state_path, TRAIN_STATE_KIND)
        _check_same_run(meta, notes, cfg, state_path)
        load_state_into(policy, {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, state_path)
        load_state_into(ema, {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}, state_path)
        try:
            _restore_optimizer(opt, tensors, meta["param_groups"])
            start, losses = int(meta["step"]), [float(x) for x in meta["losses"]]
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{state_path}: bad training state ({type(err).__name__}: {err}); remove it to train afresh") from err
        if not 0 <= start <= cfg.steps or len(losses) != start:
            raise ValueError(f"{state_path}: bad training state: step {start} of {cfg.steps} with {len(losses)} losses recorded")
    model = nn.parallel.DistributedDataParallel(policy) if world > 1 else policy
    per_rank = max(1, cfg.batch_size // world)
    batches_per_epoch = max(1, (n // world) // per_rank)
    noise = torch.Generator(device=device)
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress or rank != 0, desc="train SFP", unit="step")
    began = time.perf_counter()
    step = start
    end = cfg.steps if stop_after is None else min(cfg.steps, start + stop_after)
    while step < end:
        epoch, batch_index = divmod(step, batches_per_epoch)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed * 100_003 + epoch))[rank::world]
        index = order[batch_index * per_rank : (batch_index + 1) * per_rank].to(device)
        noise.manual_seed((cfg.seed * 1_000_003 + rank) * 10_000_019 + step)
        for group in opt.param_groups:
            group["lr"] = cfg.lr * lr_factor(step, cfg.warmup_steps, cfg.steps)
        loss = model({key: value[index] for key, value in data.items()}, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        update_ema(ema, policy, ema_decay(step, cfg.ema_power, cfg.ema_max_decay))
        losses.append(loss.item())
        if not math.isfinite(losses[-1]):
            raise FloatingPointError(f"training loss became {losses[-1]} at step {step}")
        step += 1
        bar.update(1)
        if step % 25 == 0 or step == cfg.steps:
            bar.set_postfix(loss=f"{sum(losses[-25:]) / len(losses[-25:]):.4f}")
        if time_budget is not None and time.perf_counter() - began > time_budget:
            end = step  # out of time: checkpoint below and return
        if out is not None and rank == 0 and (step == end or (save_every and step % save_every == 0)):
            _save(out, policy, ema, opt, step, losses, notes)
    bar.close()
    return TrainResult(ema.eval(), losses, step, time.perf_counter() - began)


def _save(out: Path, policy, ema, opt, step: int, losses: list[float], notes: dict | None) -> None:
    save_policy(ema, out / "policy.safetensors", {**(notes or {}), "step": step})
    optim_tensors, groups = _optimizer_tensors(opt)
    tensors = {**{f"model.{k}": v for k, v in policy.state_dict().items()},
               **{f"ema.{k}": v for k, v in ema.state_dict().items()}, **optim_tensors}
    save_checkpoint(out / "train_state.safetensors", tensors, {"step": step, "losses": losses, "param_groups": groups,
                                                               "notes": notes or {}, "config": policy.config.to_dict()},
                    TRAIN_STATE_KIND)


def _check_same_run(meta: dict, notes: dict | None, config, path: Path) -> None:
    """A resumed run must be the one the state was written by: the same notes (robot, task, ...) and the same
    config but for ``steps`` (a run may be extended). States written before these were recorded pass."""
    saved = {k: v for k, v in meta.get("config", {}).items() if k != "steps"}
    now = {k: v for k, v in json.loads(json.dumps(config.to_dict())).items() if k != "steps"}  # as JSON stored it
    for what, theirs, ours in (("by another run", meta.get("notes", {}), notes or {}), ("with another config", saved, now)):
        differ = sorted(k for k in set(theirs) & set(ours) if theirs[k] != ours[k])
        if differ:
            raise ValueError(f"{path} was written {what} ({', '.join(f'{k}: {theirs[k]!r}, not {ours[k]!r}' for k in differ)}); "
                             "give a fresh --out or drop --resume")
