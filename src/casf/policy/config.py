"""Settings of a streaming flow policy, validated on construction."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from casf.integrators import STEPPERS

ENCODERS = ("mlp", "image")


@dataclass
class SFPConfig:
    """Everything that defines a streaming flow policy and how it is trained.

    Horizons follow Diffusion Policy: the network sees ``obs_horizon`` observations
    (T_o), predicts a chunk of ``pred_horizon`` actions (T_p) over flow time
    t ∈ [0, 1] (action i at t = i / (T_p − 1), action 0 = the current action),
    and the controller executes ``action_horizon`` of them (T_a) before replanning.

    Conditional stabilising flow around a chunk ξ: a(0) ~ N(ξ(0), σ0² I),
    v_ξ(a, t) = ξ̇(t) − k (a − ξ(t)); ``gain`` is k, ``sigma0`` is σ0.

    ``displaced_obs`` lists the observation features that *are* the current action (the
    positions of a point robot, the joints of an arm), in the action's order. Training then
    shifts them, in every history step, by the flow's own initial offset a(0) − ξ(0) = σ0 ε:
    the network sees itself displaced from the demonstration and learns the flow that returns
    (at rate k) — what a policy needs after a constraint has pushed it off its path.

    ``aux_dim`` > 0 (image encoder only) adds an auxiliary head that regresses, from every history
    step's image features, ``aux_dim`` quantities the demonstrations record but the policy never
    observes at run time (PushT: the block's pose); the training batch then carries ``"aux"``
    (B, T_o, aux_dim) and the loss adds ``aux_weight`` × their mean squared error. It shapes the
    encoder only; inference is unchanged.
    """

    obs_dim: int
    action_dim: int
    obs_horizon: int = 2
    pred_horizon: int = 16
    action_horizon: int = 8
    gain: float = 2.0
    sigma0: float = 0.05
    displaced_obs: tuple[int, ...] = ()
    # observation encoder: "mlp" (state vectors) or "image" (per step: image_positions values, then an
    # image_size × image_size × 3 image, 0–255; random crops of image_crop while training)
    encoder: str = "mlp"
    image_positions: int = 2
    image_size: int = 96
    image_crop: int = 84
    aux_dim: int = 0
    aux_weight: float = 1.0
    # network
    hidden: int = 256
    depth: int = 4
    time_embed: int = 64
    time_scale: float = 100.0
    # training
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 200
    steps: int = 4000
    batch_size: int = 256
    ema_power: float = 0.75
    ema_max_decay: float = 0.999
    seed: int = 0
    # inference
    steps_per_action: int = 2
    integrator: str = "euler"

    def __post_init__(self):
        def integer(name: str, least: int) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"SFPConfig.{name} must be an integer >= {least}, got {value!r}")

        def number(name: str, positive: bool) -> None:
            value = getattr(self, name)
            real = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not real or not (value > 0 if positive else value >= 0):
                raise ValueError(f"SFPConfig.{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")

        for name in ("obs_dim", "action_dim", "obs_horizon", "hidden", "depth", "time_embed", "steps", "batch_size",
                     "steps_per_action", "image_size", "image_crop"):
            integer(name, 1)
        for name in ("warmup_steps", "aux_dim", "image_positions", "seed"):
            integer(name, 0)
        integer("pred_horizon", 2)  # a chunk spans flow time [0, 1]
        integer("action_horizon", 1)
        if self.action_horizon > self.pred_horizon - 1:
            raise ValueError(
                f"SFPConfig.action_horizon must be in [1, pred_horizon - 1 = {self.pred_horizon - 1}], got {self.action_horizon}"
            )
        if self.time_embed % 2:
            raise ValueError(f"SFPConfig.time_embed must be even (sines and cosines), got {self.time_embed}")
        for name in ("gain", "weight_decay", "aux_weight"):
            number(name, positive=False)
        for name in ("sigma0", "lr", "time_scale", "ema_power"):
            number(name, positive=True)
        number("ema_max_decay", positive=False)
        if not self.ema_max_decay < 1.0:
            raise ValueError(f"SFPConfig.ema_max_decay must be in [0, 1), got {self.ema_max_decay}")
        raw = self.displaced_obs if isinstance(self.displaced_obs, (tuple, list)) else None
        if raw is None or not all(isinstance(i, int) and not isinstance(i, bool) for i in raw):
            raise ValueError(f"SFPConfig.displaced_obs must be a list of observation indices, got {self.displaced_obs!r}")
        self.displaced_obs = tuple(raw)
        in_range = all(0 <= i < self.obs_dim for i in self.displaced_obs) and len(set(self.displaced_obs)) == len(self.displaced_obs)
        if self.displaced_obs and (len(self.displaced_obs) != self.action_dim or not in_range):
            raise ValueError(f"SFPConfig.displaced_obs must name {self.action_dim} distinct observation features in [0, {self.obs_dim}) "
                             f"(one per action dimension), got {self.displaced_obs}")
        if self.encoder not in ENCODERS:
            raise ValueError(f"SFPConfig.encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.encoder == "image" and self.obs_dim != self.image_positions + 3 * self.image_size**2:
            raise ValueError(f"SFPConfig.obs_dim must be image_positions + 3 * image_size**2 = "
                             f"{self.image_positions + 3 * self.image_size**2} for the image encoder, got {self.obs_dim}")
        if self.encoder == "image" and self.image_crop > self.image_size:
            raise ValueError(f"SFPConfig.image_crop must be <= image_size = {self.image_size}, got {self.image_crop}")
        if self.aux_dim and self.encoder != "image":
            raise ValueError(f"SFPConfig.aux_dim needs the image encoder (auxiliary targets regress image features), "
                             f"got encoder {self.encoder!r}")
        if not isinstance(self.integrator, str) or self.integrator not in STEPPERS:
            raise ValueError(f"SFPConfig.integrator must be one of {sorted(STEPPERS)}, got {self.integrator!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> SFPConfig:
        """Build from a dict, naming unknown keys (a checkpoint from another version, a typo)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown SFPConfig settings {unknown}; known: {sorted(known)}")
        return cls(**data)
