"""Min–max normalisation to [−1, 1] per feature, fitted on training data and stored with the policy."""

from __future__ import annotations

import torch
from torch import Tensor, nn


class MinMaxNormalizer(nn.Module):
    """y = 2 (x − lo) / (hi − lo) − 1 per feature; features with hi − lo < ``eps`` are only centred.

    Buffers ``lo`` and ``hi`` (shape (F,)) travel with the module's state dict.
    """

    def __init__(self, features: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.register_buffer("lo", -torch.ones(features))
        self.register_buffer("hi", torch.ones(features))

    @torch.no_grad()
    def fit(self, data: Tensor) -> MinMaxNormalizer:
        """Fit on data (..., F): lo, hi = per-feature min and max."""
        if data.shape[-1] != self.lo.shape[0]:
            raise ValueError(f"normaliser expects {self.lo.shape[0]} features, got data of shape {tuple(data.shape)}")
        flat = data.reshape(-1, data.shape[-1]).to(self.lo)
        if flat.shape[0] == 0 or not torch.isfinite(flat).all():
            raise ValueError("normaliser data must be non-empty and finite")
        self.lo.copy_(flat.min(0).values)
        self.hi.copy_(flat.max(0).values)
        return self

    def _scale(self) -> tuple[Tensor, Tensor]:
        half = ((self.hi - self.lo) / 2).clamp_min(self.eps)
        return (self.hi + self.lo) / 2, half

    def scale(self, like: Tensor) -> Tensor:
        """d unnormalised / d normalised per feature, (F,): (hi − lo) / 2."""
        return self._scale()[1].to(like)

    def normalize(self, x: Tensor) -> Tensor:
        centre, half = self._scale()
        return (x - centre.to(x)) / half.to(x)

    def unnormalize(self, y: Tensor) -> Tensor:
        centre, half = self._scale()
        return y * half.to(y) + centre.to(y)
