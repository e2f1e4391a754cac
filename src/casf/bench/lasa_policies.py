"""The LASA policies: the training paths of a shape, each policy trained once and cached by a hash of what defines it, ensembles."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.bench.lasa_observe import observe_path
from casf.bench.lasa_protocol import LasaProtocol
from casf.data import make_windows
from casf.data.lasa import LasaShape, detour_copies, start_offset_copies
from casf.policy import FlowController, PolicyEnsemble, SFPConfig, StreamingFlowPolicy, load_policy, save_policy, train_policy

CACHE_VERSION = 1  # bump when data preparation changes, so cached policies retrain


def policy_cache_path(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path) -> Path:
    """Where the policy for (shape, data protocol, config) is cached: a hash of everything that defines it.

    T_a (``action_horizon``) and the Euler steps per action (``steps_per_action``) are how the policy is run, not
    trained: every setting of them shares the policy of SFPConfig's defaults (the key policies had before they
    could be chosen).
    """
    data = {"shape": shape.name, "downsample": protocol.downsample, "train": protocol.train_demos, "observation": protocol.observation}
    if protocol.start_copies:  # (keys without it are the policies cached before it existed)
        data.update(start_copies=protocol.start_copies, start_sigma=protocol.start_sigma)
    if protocol.detour_copies:
        data.update(detour_copies=protocol.detour_copies, detour_sigma=protocol.detour_sigma, detour_decay=protocol.detour_decay)
    trained = replace(config, action_horizon=SFPConfig.action_horizon, steps_per_action=SFPConfig.steps_per_action).to_dict()
    key = json.dumps({**data, "config": trained, "version": CACHE_VERSION}, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return cache / "lasa" / f"{shape.name}-{digest}" / "policy.safetensors"


def training_paths(shape: LasaShape, protocol: LasaProtocol, seed: int) -> tuple[list[Tensor], list[Tensor]]:
    """The training paths (T_j, 2) and the start x₀ (2,) of the episode each belongs to.

    The training demonstrations, their ``start_copies`` (:func:`~casf.data.lasa.start_offset_copies`) and
    ``detour_copies`` (:func:`~casf.data.lasa.detour_copies`) — of the demonstrations, or, when the policy observes
    its start (``position-velocity-start``), of the start copies too: each detour then keeps the start of the path it
    left, so the policy learns to come back to the path of *its* start. Seeded by ``seed``.
    """
    demos = [shape.demos[i] for i in protocol.train_demos]
    bases = list(demos)
    if protocol.start_copies:
        bases += start_offset_copies(demos, protocol.start_copies, protocol.start_sigma, torch.Generator().manual_seed(seed))
    starts = [p[0] for p in bases]
    detoured = bases if protocol.observation == "position-velocity-start" else demos
    paths = list(bases)
    if protocol.detour_copies:
        paths += detour_copies(detoured, protocol.detour_copies, protocol.detour_sigma, protocol.detour_decay,
                               torch.Generator().manual_seed(seed))
        starts += [p[0] for p in detoured for _ in range(protocol.detour_copies)]  # they come path by path
    return paths, starts


def trained_policy(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, progress: bool = True) -> StreamingFlowPolicy:
    """The cached policy, or a newly trained one (then cached); it runs config's T_a and Euler steps per action."""
    path = policy_cache_path(shape, protocol, config, cache)
    if path.is_file():
        policy = load_policy(path)
        policy.config = replace(policy.config, action_horizon=config.action_horizon, steps_per_action=config.steps_per_action)
        return policy
    torch.manual_seed(config.seed)
    paths, starts = training_paths(shape, protocol, config.seed)
    obs = [observe_path(p, shape.dt, protocol.observation, x0) for p, x0 in zip(paths, starts)]
    actions = [p.float() for p in paths]
    policy = StreamingFlowPolicy(config)
    policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
    data = make_windows(obs, actions, config.obs_horizon, config.pred_horizon)
    result = train_policy(policy, data, progress=progress)
    save_policy(result.policy, path, {"task": "lasa", "shape": shape.name, "protocol": asdict(protocol),
                                      "final_loss": float(np.mean(result.losses[-50:])), "train_seconds": result.seconds})
    return result.policy


def shape_policy(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, progress: bool = True) -> FlowController:
    """The policy a shape is evaluated with: :func:`trained_policy`, or with ``protocol.ensemble`` = N > 1 the
    :class:`~casf.policy.PolicyEnsemble` of N of them trained with seeds ``config.seed`` … ``config.seed + N − 1``
    (each cached as the single policy of its seed is)."""
    members = [trained_policy(shape, protocol, replace(config, seed=config.seed + i), cache, progress) for i in range(protocol.ensemble)]
    return members[0] if len(members) == 1 else PolicyEnsemble(members)

