"""Streaming, closed-loop, receding-horizon control on a learned velocity field — whatever supplies the field.

Contract (T_o observations in, T_a of T_p actions out per replan)::

    obs history  o_{i−T_o+1} … o_i      (B, T_o, O)
    chunk        a_i a_{i+1} … a_{i+T_p−1} at flow time t = 0, 1/(T_p−1), …, 1    (B, T_p, D)
    executed     a_{i+1} … a_{i+T_a}, streamed one by one as they are integrated

Flow time is execution time: integrating ȧ = v(a, t | h) from a(0) = the current action over
t ∈ [0, T_a/(T_p−1)] produces the next T_a actions in order. A constraint handler shapes every
evaluation: ȧ = handler(a, v(a, t | h)), in physical (unnormalised) action units. A subclass
supplies v for one plan, :meth:`FlowController.plan_velocity`; one trained field is
:class:`casf.policy.StreamingFlowPolicy`, the mean of several :class:`casf.policy.PolicyEnsemble`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import torch
from torch import Tensor, nn

from casf.checks import check_finite
from casf.handler import ConstraintHandler, NoShaping
from casf.integrators import MAX_SUBSTEPS, handler_euler, integrate, stepper
from casf.policy.config import SFPConfig

Velocity = Callable[[Tensor, "Tensor | float"], Tensor]  # (a (B, D), t scalar or (B,)) -> (B, D)


class FlowController(nn.Module):
    """``stream(obs, start)``, ``predict(obs, start)`` and the stateful ``reset()`` / ``act(observation, start)``.

    ``config`` names the horizons (T_o, T_p, T_a), the dimensions (O, D) and the integrator.
    """

    def __init__(self, config: SFPConfig):
        super().__init__()
        self.config = config
        self._history: list[Tensor] = []
        self._plan: Iterator[Tensor] | None = None
        self.max_substeps = MAX_SUBSTEPS  # per Euler step of the barrier (a run-time budget: lower it for a real-time loop)
        self.substep_budget: float | None = None  # seconds of wall clock per streamed action for the barrier's sub-steps
        # v(a, t | h) (B, D) at the last integration pass of the last streamed action: what the policy commanded
        # there before any shaping, physical units per unit flow time (None before the first action)
        self.commanded_velocity: Tensor | None = None

    def plan_velocity(self, obs: Tensor) -> Velocity:
        """The nominal field of one plan, (a (B, D), t) -> v(a, t | h) (B, D) in physical units; obs (B, T_o, O) unnormalised."""
        raise NotImplementedError

    def stream(
        self,
        obs: Tensor,
        start: Tensor,
        handler: ConstraintHandler | None = None,
        horizon: int | None = None,
    ) -> Iterator[Tensor]:
        """Yield the next ``horizon`` (default T_a) actions (B, D), each as soon as it is integrated.

        obs: (B, T_o, O) history, unnormalised; start: (B, D) the current action, a(0).
        Every integrator evaluation is shaped by ``handler`` when given.
        """
        c = self.config
        horizon = c.action_horizon if horizon is None else horizon
        if not 1 <= horizon <= c.pred_horizon - 1:
            raise ValueError(f"horizon must be in [1, {c.pred_horizon - 1}], got {horizon}")
        if obs.ndim != 3 or tuple(obs.shape[1:]) != (c.obs_horizon, c.obs_dim):
            raise ValueError(f"obs must have shape (B, {c.obs_horizon}, {c.obs_dim}), got {tuple(obs.shape)}")
        if start.shape != (obs.shape[0], c.action_dim):
            raise ValueError(f"start must have shape ({obs.shape[0]}, {c.action_dim}), got {tuple(start.shape)}")
        check_finite(obs, "obs")
        check_finite(start, "start")
        return self._integrate(obs, start, handler, horizon)

    @torch.no_grad()
    def _integrate(self, obs: Tensor, start: Tensor, handler: ConstraintHandler | None, horizon: int) -> Iterator[Tensor]:
        c = self.config
        velocity = self.plan_velocity(obs)  # the history encoded once per plan (an image encoder: once, not per step)
        step = stepper(c.integrator)
        dt = 1.0 / ((c.pred_horizon - 1) * c.steps_per_action)

        def nominal(a: Tensor, t: Tensor | float) -> Tensor:
            self.commanded_velocity = v = velocity(a, t)
            return v

        shaper = NoShaping() if handler is None else handler
        if handler is not None and handler.wants_plan:
            # the plan's unshaped path over its whole flow time, t ∈ [0, 1], (B, steps + 1, D)
            path = integrate(velocity, start, 0.0, 1.0, (c.pred_horizon - 1) * c.steps_per_action, c.integrator)
            shaper = handler.with_plan(torch.stack([start, *path], dim=1))

        def field(a: Tensor, t: float) -> Tensor:
            v = nominal(a, t)
            return v if handler is None else shaper(a, v)

        a, t = start, 0.0
        for _ in range(horizon):
            deadline = None if self.substep_budget is None else time.perf_counter() + self.substep_budget
            for _ in range(c.steps_per_action):
                if c.integrator == "euler":  # the handler picks each sample's safe sub-steps
                    a = handler_euler(nominal, shaper, a, t, dt, self.max_substeps, deadline)
                else:
                    a = step(field, a, t, dt)
                t += dt
            yield a

    def predict(self, obs: Tensor, start: Tensor, handler: ConstraintHandler | None = None, horizon: int | None = None) -> Tensor:
        """The streamed actions stacked: (B, horizon, D)."""
        return torch.stack(list(self.stream(obs, start, handler, horizon)), dim=1)

    def reset(self) -> None:
        """Forget the observation history and the current plan (call at the start of an episode)."""
        self._history, self._plan, self.commanded_velocity = [], None, None

    def act(self, observation: Tensor, start: Tensor, handler: ConstraintHandler | None = None) -> Tensor:
        """Closed-loop receding horizon, one control step: the next action (B, D).

        Records the observation (B, O) (the first of an episode fills the history);
        takes the next action of the current plan, integrated only now (streaming);
        after T_a actions replans from ``start``, the measured current action.
        """
        self._history = (self._history or [observation] * self.config.obs_horizon)[1:] + [observation]
        if self._plan is not None:
            action = next(self._plan, None)
            if action is not None:
                return action
        self._plan = self.stream(torch.stack(self._history, dim=1), start, handler)
        return next(self._plan)
