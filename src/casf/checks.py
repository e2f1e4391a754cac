"""Input validation shared by every public entry point.

Each check raises ``ValueError`` naming the argument and the offending shape or
value, so that a bad input fails where it enters instead of surfacing later as
a silent NaN.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor


def as_parameter(value, name: str, *, ndim: Sequence[int] | None = None) -> Tensor:
    """A float64 tensor from a number, sequence, array or tensor, checked finite.

    ``ndim`` lists the accepted numbers of dimensions (None: any).
    """
    try:
        t = torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be numeric, got {value!r}") from err
    t = t.detach().clone()
    if ndim is not None and t.ndim not in ndim:
        raise ValueError(f"{name} must have {' or '.join(map(str, ndim))} dimensions, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    return t


def require_positive(t: Tensor, name: str, *, allow_zero: bool = False) -> None:
    """Raise unless every entry of ``t`` is > 0 (or >= 0 with ``allow_zero``)."""
    bad = t < 0 if allow_zero else t <= 0
    if bad.any():
        bound = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{name} must be {bound}, got {t.tolist()}")


def per_entry(value, name: str, count: int, entry: str = "entry") -> Tensor:
    """A (count,) float64 tensor from a scalar (repeated) or ``count`` values: a shape's radii, a constraint's gains."""
    t = as_parameter(value, name, ndim=(0, 1))
    if t.ndim == 1 and t.shape[0] != count:
        raise ValueError(f"{name} must be a scalar or have one value per {entry} ({count}), got {t.shape[0]}")
    return t.expand(count).clone()


def require_number(value: float, name: str, *, positive: bool = False) -> float:
    """``value`` as a float, finite and >= 0 (> 0 with ``positive``): margins, noise levels, gains."""
    try:
        number = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a number, got {value!r}") from err
    if not (0.0 < number if positive else 0.0 <= number) or not math.isfinite(number):
        raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")
    return number


def require_count(value: int, name: str, *, minimum: int = 1) -> int:
    """``value`` as an int >= ``minimum``: rollouts, steps, batch sizes, dimensions."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_points(x: Tensor, dim: int, name: str = "x") -> None:
    """Raise unless ``x`` is a floating tensor of shape (..., dim) with finite entries."""
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.ndim == 0 or x.shape[-1] != dim:
        raise ValueError(f"{name} must have shape (..., {dim}), got {tuple(x.shape)}")
    check_finite(x, name)


def check_finite(x: Tensor, name: str) -> None:
    """Raise naming the first non-finite entry of ``x`` (one reduction on the happy path)."""
    if math.isfinite(x.sum().item()):
        return
    bad = ~torch.isfinite(x)
    if not bad.any():  # the sum overflowed, the entries are fine
        return
    index = tuple(int(i) for i in bad.nonzero()[0])
    raise ValueError(f"{name} has a non-finite entry {x[index].item()} at index {index} (shape {tuple(x.shape)})")


def check_same_shape(x: Tensor, v: Tensor, names: tuple[str, str] = ("x", "v")) -> None:
    """Raise unless ``x`` and ``v`` have equal shapes, dtypes and devices."""
    if x.shape != v.shape:
        raise ValueError(f"{names[0]} and {names[1]} must have the same shape, got {tuple(x.shape)} and {tuple(v.shape)}")
    if x.dtype != v.dtype or x.device != v.device:
        raise ValueError(
            f"{names[0]} and {names[1]} must share dtype and device, got {x.dtype}/{x.device} and {v.dtype}/{v.device}"
        )
