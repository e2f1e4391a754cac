"""The streaming flow policy: training loss, streaming integration, closed-loop receding-horizon control.

Contract (T_o observations in, T_a of T_p actions out per replan)::

    obs history  o_{i−T_o+1} … o_i      (B, T_o, O)
    chunk        a_i a_{i+1} … a_{i+T_p−1} at flow time t = 0, 1/(T_p−1), …, 1    (B, T_p, D)
    executed     a_{i+1} … a_{i+T_a}, streamed one by one as they are integrated

Flow time is execution time: integrating ȧ = v_θ(a, t | h) from a(0) = the current
action over t ∈ [0, T_a/(T_p−1)] produces the next T_a actions in order. A
constraint handler shapes every evaluation: ȧ = handler(a, v_θ(a, t | h)), in
the policy's physical (unnormalised) action units.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import torch
from torch import Tensor, nn

from casf.checks import check_finite
from casf.handler import ConstraintHandler, NoShaping
from casf.integrators import MAX_SUBSTEPS, handler_euler, stepper
from casf.policy.config import SFPConfig
from casf.policy.flows import stabilising_flow_sample
from casf.policy.network import StateEncoder, VelocityNet
from casf.policy.normalizer import MinMaxNormalizer
from casf.policy.vision import ImageEncoder


def default_encoder(config: SFPConfig) -> nn.Module:
    """The encoder the config names: an MLP over state vectors, or the CNN of :mod:`casf.policy.vision`."""
    if config.encoder == "image":
        return ImageEncoder(config.image_positions, config.image_size, config.image_crop, config.obs_horizon, config.hidden,
                            aux_dim=config.aux_dim)
    return StateEncoder(config.obs_dim, config.obs_horizon, config.hidden)


class StreamingFlowPolicy(nn.Module):
    """A history-conditioned velocity field v_θ(a, t | h) learned by conditional flow matching.

    Interface: ``loss(batch)`` (also ``forward``), ``stream(obs, start)``,
    ``predict(obs, start)``, and the stateful controller ``reset()`` / ``act(observation, start)``.

    Args:
        config: the settings (horizons, flow gain and noise, network size, training, integration).
        encoder: maps normalised observation histories (B, T_o, O) to (B, hidden); default an MLP.
    """

    def __init__(self, config: SFPConfig, encoder: nn.Module | None = None):
        super().__init__()
        self.config = config
        c = config
        self.obs_normalizer = MinMaxNormalizer(c.obs_dim)
        self.action_normalizer = MinMaxNormalizer(c.action_dim)
        with torch.random.fork_rng(devices=[]):  # weights are a function of config.seed alone
            torch.manual_seed(c.seed)
            encoder = encoder if encoder is not None else default_encoder(c)
            self.net = VelocityNet(c.action_dim, c.hidden, c.depth, c.time_embed, c.time_scale, encoder)
        self._history: list[Tensor] = []
        self._plan: Iterator[Tensor] | None = None
        self.max_substeps = MAX_SUBSTEPS  # per Euler step of the barrier (a run-time budget: lower it for a real-time loop)
        self.substep_budget: float | None = None  # seconds of wall clock per streamed action for the barrier's sub-steps

    # ---- training ----
    @torch.no_grad()
    def fit_normalizers(self, obs: Tensor, actions: Tensor) -> None:
        """Fit the normalisers on training observations (..., O) and actions (..., D)."""
        self.obs_normalizer.fit(obs)
        self.action_normalizer.fit(actions)

    def forward(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        return self.loss(batch, generator)

    def loss(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> Tensor:
        """Conditional flow matching: E ‖v_θ(a, t | h) − u‖², (a, u) from the stabilising flow.

        ``batch["obs"]`` (B, T_o, O) and ``batch["action"]`` (B, T_p, D), unnormalised.
        t ~ U[0, 1), ε ~ N(0, I), a = ξ(t) + σ0 e^{−kt} ε, u = ξ̇(t) − k σ0 e^{−kt} ε,
        built here, batched on the batch's device. With ``config.displaced_obs`` the observed
        actions are shifted by the same σ0 ε (in physical units), see :class:`SFPConfig`. With
        ``config.aux_dim`` the batch carries ``"aux"`` (B, T_o, aux_dim) and the loss adds
        ``aux_weight`` · ‖head(image features) − aux‖² (mean).
        """
        obs, chunk = self._check_batch(batch)
        obs = obs.to(chunk.dtype)  # image observations may be stored as integers
        chunk_n = self.action_normalizer.normalize(chunk)
        b = chunk.shape[0]
        t = torch.rand(b, generator=generator, device=chunk.device, dtype=chunk.dtype)
        noise = torch.randn(b, chunk.shape[-1], generator=generator, device=chunk.device, dtype=chunk.dtype)
        a, target = stabilising_flow_sample(chunk_n, t, noise, self.config.gain, self.config.sigma0)
        if self.config.displaced_obs:  # observe the displacement a(0) − ξ(0) the flow starts from
            shift = self.config.sigma0 * noise * self.action_normalizer.scale(chunk)  # (B, D), physical units
            obs = obs.index_add(-1, torch.tensor(self.config.displaced_obs, device=obs.device), shift.unsqueeze(1).expand(-1, obs.shape[1], -1))
        obs_n = self.obs_normalizer.normalize(obs)
        features, aux = self.net.encoder.encode(obs_n) if self.config.aux_dim else (self.net.encoder(obs_n), None)
        loss = nn.functional.mse_loss(self.net.flow(a, t, features), target)
        if aux is not None:
            loss = loss + self.config.aux_weight * nn.functional.mse_loss(aux, batch["aux"].to(aux.dtype))
        return loss

    def _check_batch(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        c = self.config
        keys = (("obs", (c.obs_horizon, c.obs_dim)), ("action", (c.pred_horizon, c.action_dim)))
        for key, shape in keys + ((("aux", (c.obs_horizon, c.aux_dim)),) if c.aux_dim else ()):
            if key not in batch:
                raise ValueError(f"batch needs the key {key!r}, got keys {sorted(batch)}")
            if batch[key].ndim != 3 or tuple(batch[key].shape[1:]) != shape:
                raise ValueError(f"batch[{key!r}] must have shape (B, {shape[0]}, {shape[1]}), got {tuple(batch[key].shape)}")
            check_finite(batch[key], f"batch[{key!r}]")
        return batch["obs"], batch["action"]

    # ---- inference ----
    def velocity(self, a: Tensor, t: Tensor | float, obs_n: Tensor) -> Tensor:
        """v_θ in physical units per unit flow time: scale ⊙ v_θ(normalise(a), t | h); a (B, D), t scalar or (B,) -> (B, D).

        Computed in the network's dtype and returned in a's: a float32 network can drive a float64
        integration (the shaping's guarantee wants float64; the network does not).
        """
        return self._velocity(a, t, self._features(obs_n))

    def _features(self, obs_n: Tensor) -> Tensor:
        """The encoded normalised history (B, hidden), in the network's dtype."""
        return self.net.encoder(obs_n.to(self.action_normalizer.lo.dtype))

    def _velocity(self, a: Tensor, t: Tensor | float, features: Tensor) -> Tensor:
        """:meth:`velocity` from encoded features: the same numbers, without re-encoding the history at every step."""
        net_dtype = self.action_normalizer.lo.dtype
        a_net = a.to(net_dtype)
        t_batch = torch.as_tensor(t, dtype=net_dtype, device=a.device).expand(a.shape[:1])
        v_n = self.net.flow(self.action_normalizer.normalize(a_net), t_batch, features)
        return (self.action_normalizer.scale(a_net) * v_n).to(a.dtype)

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
        features = self._features(self.obs_normalizer.normalize(obs))  # once per plan (an image encoder: once, not per step)
        step = stepper(c.integrator)
        dt = 1.0 / ((c.pred_horizon - 1) * c.steps_per_action)

        def nominal(a: Tensor, t: Tensor | float) -> Tensor:
            return self._velocity(a, t, features)

        def field(a: Tensor, t: float) -> Tensor:
            v = nominal(a, t)
            return v if handler is None else handler(a, v)

        shaper = NoShaping() if handler is None else handler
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
        self._history, self._plan = [], None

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
