"""An image encoder for the policy's encoder slot: a small CNN trained from scratch, with random-crop augmentation.

Observations are flat per step: [position (P values), image (S·S·3 values, channels last, 0–255)], the
way the data and the simulator give them; the policy's min–max normaliser maps both to [−1, 1]
(images by their fixed range 0–255). Per step: a 2 × 2 average pool (96 → 48 pixels: a CPU budget —
the full-resolution network measured 0.87 s per training step of 64 samples here), a random crop of
C/2 (C = 84 at full resolution: 42) while training, the centre crop at inference, four 3 × 3
convolutions of 32 channels, a spatial soft-argmax (32 keypoints, as in Diffusion Policy's vision
encoders, but trained here from scratch: no pretrained weights can be fetched), a linear layer;
then the T_o steps' features and positions through a two-layer MLP to (B, hidden). With ``aux_dim`` > 0 a
linear head regresses auxiliary targets from each step's image features (:meth:`ImageEncoder.encode`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class SpatialSoftArgmax(nn.Module):
    """(N, K, H, W) feature maps -> (N, 2K) expected (x, y) in [−1, 1] of each map's softmax."""

    def forward(self, maps: Tensor) -> Tensor:
        n, k, h, w = maps.shape
        weights = torch.softmax(maps.flatten(2), dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, dtype=maps.dtype, device=maps.device)
        xs = torch.linspace(-1.0, 1.0, w, dtype=maps.dtype, device=maps.device)
        return torch.cat([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)


def random_crops(images: Tensor, size: int, generator: torch.Generator | None = None) -> Tensor:
    """Per image a random ``size`` × ``size`` window: (N, C, H, W) -> (N, C, size, size), batched by indexing."""
    n, _, h, w = images.shape
    oy = torch.randint(0, h - size + 1, (n,), generator=generator, device=images.device)
    ox = torch.randint(0, w - size + 1, (n,), generator=generator, device=images.device)
    offsets = torch.arange(size, device=images.device)
    rows, cols = (oy[:, None] + offsets)[:, :, None], (ox[:, None] + offsets)[:, None, :]  # (N, size, 1), (N, 1, size)
    return images[torch.arange(n, device=images.device)[:, None, None], :, rows, cols].permute(0, 3, 1, 2)


class ImageEncoder(nn.Module):
    """Observation history (B, T_o, P + S·S·3), normalised, -> (B, hidden).

    Args:
        positions: P, the non-image features first in every step (the agent position).
        image_size: S; crop: C <= S.
        obs_horizon: T_o; hidden: the output width.
        aux_dim: outputs of the auxiliary head (0: none).
    """

    def __init__(self, positions: int, image_size: int, crop: int, obs_horizon: int, hidden: int, keypoints: int = 32,
                 aux_dim: int = 0):
        super().__init__()
        if not 8 <= crop <= image_size:
            raise ValueError(f"crop must be in [8, image_size = {image_size}], got {crop}")
        self.positions, self.image_size, self.crop = positions, image_size, crop

        def block(cin, cout, kernel, stride):
            return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride), nn.GroupNorm(8, cout), nn.SiLU())

        self.cnn = nn.Sequential(block(3, 32, 3, 2), block(32, 32, 3, 2), block(32, 32, 3, 1),
                                 nn.Conv2d(32, keypoints, 3, 1), SpatialSoftArgmax(), nn.Linear(2 * keypoints, 64))
        self.mix = nn.Sequential(nn.Linear(obs_horizon * (64 + positions), hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.aux = nn.Linear(64, aux_dim) if aux_dim else None

    def forward(self, obs: Tensor) -> Tensor:
        return self.encode(obs)[0]

    def encode(self, obs: Tensor) -> tuple[Tensor, Tensor | None]:
        """(B, T_o, P + S·S·3) -> features (B, hidden) and the auxiliary head's (B, T_o, aux_dim) (None without one)."""
        b, steps, features = obs.shape
        s, p = self.image_size, self.positions
        if features != p + 3 * s * s:
            raise ValueError(f"image observations must have {p} + 3·{s}·{s} features per step, got {features}")
        images = nn.functional.avg_pool2d(obs[..., p:].reshape(b * steps, s, s, 3).permute(0, 3, 1, 2), 2)
        crop = self.crop // 2
        if self.training:
            images = random_crops(images, crop)
        else:
            start = (images.shape[-1] - crop) // 2
            images = images[..., start:start + crop, start:start + crop]
        keys = self.cnn(images.contiguous()).view(b, steps, -1)
        mixed = self.mix(torch.cat([obs[..., :p], keys], dim=-1).flatten(1))
        return mixed, (self.aux(keys) if self.aux is not None else None)
