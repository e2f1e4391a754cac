"""Episodes -> training windows (observation history, action chunk), padded at the episode ends."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def make_windows(observations: Sequence[Tensor], actions: Sequence[Tensor], obs_horizon: int, pred_horizon: int,
                 current: Sequence[Tensor] | None = None) -> dict[str, Tensor]:
    """One window per time step i of every episode.

    obs: o_{i−T_o+1} … o_i (the first observation repeated before the start),
    action: a_i … a_{i+T_p−1} (the last action repeated after the end).
    Episodes: observations[e] (T_e, O), actions[e] (T_e, D). Returns {"obs": (N, T_o, O), "action": (N, T_p, D)}.

    With ``current`` (per episode (T_e, D): the measured position at each step, of a robot that
    trails its commands), chunks are [current_i, a_i, …, a_{i+T_p−2}]: the flow starts where the
    robot is, and the commands follow.
    """
    if len(observations) != len(actions) or not observations:
        raise ValueError(f"need the same non-zero number of observation and action episodes, got {len(observations)} and {len(actions)}")
    obs_out, act_out = [], []
    for e, (o, a) in enumerate(zip(observations, actions)):
        if o.shape[0] != a.shape[0] or o.shape[0] == 0:
            raise ValueError(f"episode {e}: {o.shape[0]} observations but {a.shape[0]} actions")
        steps = torch.arange(o.shape[0])
        obs_index = (steps[:, None] + torch.arange(1 - obs_horizon, 1)).clamp(min=0)
        obs_out.append(o[obs_index])
        if current is None:
            act_out.append(a[(steps[:, None] + torch.arange(pred_horizon)).clamp(max=o.shape[0] - 1)])
        else:
            future = a[(steps[:, None] + torch.arange(pred_horizon - 1)).clamp(max=o.shape[0] - 1)]
            act_out.append(torch.cat([current[e][:, None].to(future), future], dim=1))
    return {"obs": torch.cat(obs_out), "action": torch.cat(act_out)}
