"""An ensemble of streaming flow policies: the mean of their velocity fields, streamed as one policy.

    v̄(a, t | h) = (1/N) Σ_i v_i(a, t | h)

Each member keeps its own normalisers and encodes the history itself (once per plan); the mean is
taken in physical action units, so members trained with different seeds (or data) average where
their fields agree and damp one member's error where they do not.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import torch
from torch import Tensor, nn

from casf.policy.controller import FlowController, Velocity
from casf.policy.sfp import StreamingFlowPolicy

# What the members must agree on to be streamed as one policy: the contract of horizons, the dimensions, the integrator.
SHARED = ("obs_dim", "action_dim", "obs_horizon", "pred_horizon", "action_horizon", "integrator", "steps_per_action")


class PolicyEnsemble(FlowController):
    """N streaming flow policies run as one: ``stream``, ``predict``, ``act`` and ``reset`` on v̄ = mean_i v_i.

    Args:
        members: policies whose configs agree on :data:`SHARED`; the ensemble's ``config`` is the first's.
    """

    def __init__(self, members: Sequence[StreamingFlowPolicy]):
        if not members:
            raise ValueError("a policy ensemble needs at least one member")
        first = members[0].config
        for i, member in enumerate(members[1:], start=1):
            for name in SHARED:
                if getattr(member.config, name) != getattr(first, name):
                    raise ValueError(f"ensemble member {i} has {name} = {getattr(member.config, name)!r}, "
                                     f"member 0 has {getattr(first, name)!r}")
        super().__init__(replace(first))
        self.members = nn.ModuleList(members)

    def plan_velocity(self, obs: Tensor) -> Velocity:
        """The mean of the members' plan velocities: (a (B, D), t) -> v̄(a, t | h) (B, D); obs (B, T_o, O) unnormalised."""
        fields = [member.plan_velocity(obs) for member in self.members]
        return lambda a, t: torch.stack([field(a, t) for field in fields]).mean(0)
