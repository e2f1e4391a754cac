"""Neural signed distance fields: an MLP φ_ψ(x) that is a drop-in distance field for every handler."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import Tensor, nn

from casf.checkpoint import load_checkpoint, load_state_into, save_checkpoint
from casf.fields.base import DistanceField

KIND = "casf-neural-sdf"


class SmoothReLU(nn.Module):
    """Softplus with sharpness β, its input floored at −20/β: identical to 1e−9/β, and no subnormal
    arithmetic (exp of very negative numbers), which is two orders of magnitude slower on x86."""

    def __init__(self, beta: float = 100.0):
        super().__init__()
        self.beta = beta

    def forward(self, x: Tensor) -> Tensor:
        return nn.functional.softplus(x.clamp_min(-20.0 / self.beta), beta=self.beta)


class NeuralSDF(DistanceField):
    """φ(x) = s · MLP(γ((x − c) / s)), positive outside (feasible), in the units of x.

    The input is centred and scaled (c, s: buffers set from the training volume) so the
    network sees [−1, 1]^D; γ is the identity, or with ``fourier`` > 0 the identity and
    [sin 2πBx̂, cos 2πBx̂] with a fixed Gaussian B (F, D) of std ``fourier_scale``.
    Softplus(β) activations keep φ smooth (smaller β: smoother gradients); the plain MLP is initialised to the
    sphere SDF ‖x̂‖ − 0.5 (geometric initialisation, Atzmon & Lipman 2020).
    Gradients come from autograd (no graph kept at inference); handlers normalise them.
    The network computes in the dtype of its parameters (float32 as built and loaded; ``.double()``
    for float64 arithmetic) and returns φ in the dtype of x.

    Args:
        dim: D. hidden, depth: MLP width and number of hidden layers.
        fourier: number of Fourier frequencies F (0: none). fourier_scale: std of B.
        beta: softplus sharpness (100 is close to ReLU, whose piecewise-constant gradients make noisy normals).
        center, scale: the input normalisation (defaults 0 and 1).
    """

    unit_gradient = False

    def __init__(self, dim: int, hidden: int = 128, depth: int = 4, fourier: int = 0, fourier_scale: float = 1.0,
                 center=None, scale: float = 1.0, seed: int = 0, beta: float = 100.0):
        super().__init__(dim)
        if hidden < 1 or depth < 1 or fourier < 0 or not scale > 0:
            raise ValueError(f"NeuralSDF needs hidden, depth >= 1, fourier >= 0, scale > 0; got {hidden}, {depth}, {fourier}, {scale}")
        self.hparams = {"dim": dim, "hidden": hidden, "depth": depth, "fourier": fourier, "fourier_scale": fourier_scale, "seed": seed,
                        "beta": beta}
        center = torch.zeros(dim) if center is None else torch.as_tensor(center, dtype=torch.float32)
        self.register_buffer("center", center.reshape(dim).float())
        self.register_buffer("scale", torch.tensor(float(scale)))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.register_buffer("freqs", torch.randn(fourier, dim) * fourier_scale)
            width_in = dim + 2 * fourier
            layers: list[nn.Module] = []
            for i in range(depth):
                layers += [nn.Linear(width_in if i == 0 else hidden, hidden), SmoothReLU(beta)]
            layers.append(nn.Linear(hidden, 1))
            self.mlp = nn.Sequential(*layers)
            if fourier == 0:
                self._geometric_init(hidden)

    def _geometric_init(self, hidden: int) -> None:
        linears = [m for m in self.mlp if isinstance(m, nn.Linear)]
        for layer in linears[:-1]:
            nn.init.normal_(layer.weight, 0.0, math.sqrt(2.0) / math.sqrt(layer.out_features))
            nn.init.zeros_(layer.bias)
        nn.init.normal_(linears[-1].weight, math.sqrt(math.pi) / math.sqrt(hidden), 1e-4)
        nn.init.constant_(linears[-1].bias, -0.5)

    def _features(self, x_hat: Tensor) -> Tensor:
        if self.freqs.shape[0] == 0:
            return x_hat
        angle = 2 * math.pi * x_hat @ self.freqs.T
        return torch.cat([x_hat, angle.sin(), angle.cos()], dim=-1)

    def _distance(self, x: Tensor) -> Tensor:
        param = self.scale
        x_hat = (x.to(param) - self.center) / param
        return (param * self.mlp(self._features(x_hat)).squeeze(-1)).to(x.dtype)

    def distance_and_gradient_with_graph(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(φ, ∇φ) keeping the graph, for losses on the gradient (Eikonal term): x (N, D) with requires_grad."""
        x = x.requires_grad_(True)
        phi = self._distance(x)
        (grad,) = torch.autograd.grad(phi.sum(), x, create_graph=True)
        return phi, grad

    # ---- files ----
    def save(self, path: str | Path, notes: dict | None = None) -> Path:
        """Write ``path`` (.safetensors) and its .json (architecture, notes)."""
        return save_checkpoint(path, dict(self.state_dict()), {"hparams": self.hparams, "notes": notes or {}}, KIND)

    @classmethod
    def load(cls, path: str | Path) -> NeuralSDF:
        """A field saved with :meth:`save`; clear errors for missing, corrupt or mismatched files."""
        tensors, meta = load_checkpoint(path, KIND)
        try:
            field = cls(**meta["hparams"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: bad NeuralSDF metadata: {err}") from err
        load_state_into(field, tensors, path)
        return field.eval()
