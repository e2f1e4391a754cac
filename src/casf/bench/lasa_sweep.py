"""`casf bench lasa-sweep`: choose each method's hyper-parameters by one rule, on training data only.

Rule: for every candidate setting, roll out from the starts of the *training*
demonstrations (0–5) of every shape with the shape's default obstacle; keep the
settings with zero penetration on every rollout (all of a method's settings if
none has); among those, take the lowest mean masked Fréchet distance to the
unshaped rollouts. The test demonstration is never looked at.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from casf.bench.lasa import LasaProtocol, clearance_function, default_obstacles, method_params, rollout, shape_policy
from casf.data.lasa import load_lasa
from casf.eval.metrics import masked_frechet, max_penetration_depth
from casf.fields.spec import field_from_spec
from casf.methods import make_handler
from casf.policy import SFPConfig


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


def sweep(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
          progress: bool = True, log: Callable[[str], None] = print) -> tuple[list[dict], dict[str, dict]]:
    """Rows {"method", "params", "masked_frechet", "mpd", "feasible"} per candidate, and the chosen params per method."""
    grid = candidates()
    scores: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for name in shapes:
        shape = load_lasa(name, protocol.downsample)
        policy = shape_policy(shape, protocol, config, cache, progress)
        obstacles = [field_from_spec(s) for s in default_obstacles(shape, protocol)]
        clearance = clearance_function(obstacles)

        starts = torch.stack([shape.demos[i][0] for i in protocol.train_demos]).float()
        goal = shape.demos[protocol.train_demos[0]][-1].float()
        steps = int(round(protocol.budget_factor * len(shape.demos[0])))
        run = lambda handler: rollout(policy, handler, starts, shape.dt, steps, goal, protocol.goal_tolerance,  # noqa: E731
                                      protocol.observation, protocol.commanded_velocity).numpy()
        unshaped = run(None)
        for method in methods:
            for index, params in enumerate(grid[method]):
                paths = run(make_handler(method, obstacles, **method_params(method, params, protocol)).float())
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
