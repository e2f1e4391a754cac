"""The streaming flow policy: a history-conditioned velocity field v_θ(a, t | h), its training loss, its streaming control.

v_θ is learned by conditional flow matching on the stabilising flow around each demonstrated
chunk (:mod:`casf.policy.flows`); streaming, closed-loop, receding-horizon control on it is
:class:`casf.policy.controller.FlowController` (the contract of horizons is written there).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from casf.checks import check_finite
from casf.policy.config import SFPConfig
from casf.policy.controller import FlowController, Velocity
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


class StreamingFlowPolicy(FlowController):
    """A history-conditioned velocity field v_θ(a, t | h) learned by conditional flow matching.

    Interface: ``loss(batch)`` (also ``forward``), ``stream(obs, start)``,
    ``predict(obs, start)``, and the stateful controller ``reset()`` / ``act(observation, start)``.

    Args:
        config: the settings (horizons, flow gain and noise, network size, training, integration).
        encoder: maps normalised observation histories (B, T_o, O) to (B, hidden); default an MLP.
    """

    def __init__(self, config: SFPConfig, encoder: nn.Module | None = None):
        super().__init__(config)
        c = config
        self.obs_normalizer = MinMaxNormalizer(c.obs_dim)
        self.action_normalizer = MinMaxNormalizer(c.action_dim)
        with torch.random.fork_rng(devices=[]):  # weights are a function of config.seed alone
            torch.manual_seed(c.seed)
            encoder = encoder if encoder is not None else default_encoder(c)
            self.net = VelocityNet(c.action_dim, c.hidden, c.depth, c.time_embed, c.time_scale, encoder)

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
            features = torch.tensor(self.config.displaced_obs, device=obs.device)
            obs = obs.index_add(-1, features, shift.unsqueeze(1).expand(-1, obs.shape[1], -1))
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

    def plan_velocity(self, obs: Tensor) -> Velocity:
        """:meth:`velocity` for one plan: the history obs (B, T_o, O), unnormalised, normalised and encoded once."""
        features = self._features(self.obs_normalizer.normalize(obs))
        return lambda a, t: self._velocity(a, t, features)
