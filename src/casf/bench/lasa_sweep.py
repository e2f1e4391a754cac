"""`casf bench lasa-sweep`: choose each method's hyper-parameters by one rule, on training data only.

Rule: for every candidate setting, roll out on every shape; keep the settings with zero penetration
on every rollout (all of a method's settings if none has); among those, take the lowest mean masked
Fréchet distance to the unshaped rollouts. The test demonstration is never rolled out from. Where:

- by default from the starts of the *training* demonstrations (0–5), the shape's default obstacle
  (on the test demonstration's path), the test fold's policy;
- with ``folds``, on validation folds: for each fold f among the training demonstrations a policy
  trained on the others, rolled out from f's start and its seeded perturbations with the obstacle
  on f's path — the test condition, without the test demonstration.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from casf.bench.lasa import protocol_rollouts
from casf.bench.lasa_policies import shape_policy
from casf.bench.lasa_protocol import METHOD_PARAMS, LasaProtocol, default_obstacles, method_params, obstacle_fields, perturbed_starts
from casf.data.lasa import LasaShape, load_lasa
from casf.eval.geometry import exact_clearance
from casf.eval.metrics import masked_frechet, max_penetration_depth
from casf.methods import make_handler
from casf.policy import FlowController, SFPConfig


def candidates() -> dict[str, list[dict]]:
    """The grid per method."""
    barrier = [{"kappa": k, "alpha": a, "beta": b}
               for k, a, b in itertools.product((10.0, 20.0, 50.0), (0.05, 0.1, 0.2), (0.0, -0.3, -0.5, -0.8))]
    return {
        "cbf": [{"gamma": g} for g in (1.0, 2.0, 5.0, 10.0, 20.0)],
        "casf": [{"kappa": k, "alpha": a, "beta": 0.0} for k, a in itertools.product((10.0, 20.0, 50.0), (5.0, 20.0))],
        "casf-barrier": barrier,
        "casf-directional": barrier,
    }


def validation_fold(protocol: LasaProtocol, fold: int) -> LasaProtocol:
    """The protocol that holds out training demonstration ``fold`` in place of the test demonstration."""
    if fold not in protocol.train_demos:
        raise ValueError(f"a validation fold must be one of the training demonstrations {protocol.train_demos}, got {fold}")
    return replace(protocol, train_demos=tuple(i for i in protocol.train_demos if i != fold), test_demo=fold)


class Scene(NamedTuple):
    """One batch of rollouts the sweep scores: a policy, the obstacles' specs, starts (S, 2), the goal (2,), and the
    length of the demonstration the rollout budget is measured in."""

    policy: FlowController
    obstacles: list[dict]
    starts: Tensor
    goal: Tensor
    length: int


def _scenes(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, folds: Sequence[int],
            progress: bool) -> Iterator[Scene]:
    """The scenes of one shape: the training starts with the test fold's policy, or one per validation fold."""
    if not folds:
        yield Scene(shape_policy(shape, protocol, config, cache, progress),
                    default_obstacles(shape, protocol),
                    torch.stack([shape.demos[i][0] for i in protocol.train_demos]).float(),
                    shape.demos[protocol.train_demos[0]][-1].float(), len(shape.demos[0]))
        return
    for fold in folds:
        held_out = validation_fold(protocol, fold)
        yield Scene(shape_policy(shape, held_out, config, cache, progress),
                    default_obstacles(shape, held_out),
                    perturbed_starts(shape, held_out, config.seed), shape.demos[fold][-1].float(), len(shape.demos[fold]))


def sweep(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
          progress: bool = True, log: Callable[[str], None] = print, folds: Sequence[int] = ()) -> tuple[list[dict], dict[str, dict]]:
    """Rows {"method", "params", "masked_frechet", "mpd", "feasible"} per candidate, and the chosen params per method.

    A candidate runs as the benchmark would run it (with :data:`~casf.bench.lasa.METHOD_PARAMS`' other settings,
    the barrier's float32 margin); its score is the mean over shapes (and ``folds``) of the mean masked F.D. over
    the starts."""
    grid = candidates()
    if len(set(folds)) != len(folds):
        raise ValueError(f"validation folds must differ, got {list(folds)}")
    for fold in folds:
        validation_fold(protocol, fold)  # every fold checked before anything trains
    scores: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for name in shapes:
        shape = load_lasa(name, protocol.downsample)
        for policy, obstacles, starts, goal, length in _scenes(shape, protocol, config, cache, folds, progress):
            clearance = exact_clearance(obstacles, name)
            run = partial(protocol_rollouts, policy, starts=starts, goal=goal, dt=shape.dt, length=length, protocol=protocol)
            unshaped = run(None)
            for method in methods:
                for index, params in enumerate(grid[method]):
                    full = method_params(method, {**METHOD_PARAMS[method], **params}, protocol)  # as the benchmark runs it
                    paths = run(make_handler(method, obstacle_fields(obstacles, name), **full).float())
                    mfd = np.nanmean([masked_frechet(paths[:, s], unshaped[:, s], clearance, protocol.clear_margin)
                                      for s in range(len(starts))])
                    mpd = max(max_penetration_depth(clearance(paths[:, s])) for s in range(len(starts)))
                    scores.setdefault((method, index), []).append((float(mfd), mpd))
        log(f"sweep: {name} done")
    rows, chosen = [], {}
    for method in methods:
        settings = []
        for index, params in enumerate(grid[method]):
            mfd = float(np.mean([s[0] for s in scores[(method, index)]]))
            mpd = float(max(s[1] for s in scores[(method, index)]))
            settings.append({"method": method, "params": params, "masked_frechet": mfd, "mpd": mpd})
        safe = [r for r in settings if r["mpd"] == 0.0] or settings
        chosen[method] = min(safe, key=lambda r: r["masked_frechet"])["params"]
        rows += [{**r, "feasible": r["mpd"] == 0.0} for r in settings]
    return rows, chosen
