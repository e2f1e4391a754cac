"""The end-of-step check of rows no first-order bound covers (non-convex fields, a robot's body points): what a step lost, and
the line search that cuts a step that lost too much.

A checked distance d (C, B) may lose at most θ d⁺ over a step (``allowance``); inside its constraint (below −``CHECK_DEPTH``)
it may not go deeper than the rounding of the check and of the approach speeds allow. A failed step is cut and
checked again, never below the proven bound of the rows where they have one.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import torch
from torch import Tensor

from casf.fields import ConstraintRows
from casf.shaping.steps import step_bound

MAX_SHRINKS = 30  # failed end-of-step checks before the sample holds (halving: 2⁻³⁰ ≈ 1e-9)
CHECK_ROUNDING = 16  # × eps: a checked distance's own rounding (3.6e-15 in float64), not a loss ...
CHECK_DEPTH = 1e-6  # ... where the distance is below −CHECK_DEPTH (a state well inside, as a robot's measured start in the margin band)
SHRINK_SAFETY = 0.9  # a failed step is cut to this fraction of the largest step its loss model allows ...
MAX_SHRINK = 0.9  # ... and to at most this fraction of itself

Ends = Callable[[Tensor, Tensor], Tensor]  # (x_next (D, B), h (B)) -> the checked distances there (C, B), less the margin


def past(deadline: float | None) -> bool:
    """Whether a ``time.perf_counter()`` deadline is set and has passed."""
    return deadline is not None and time.perf_counter() >= deadline


def end_losses(ends: Tensor, rows: ConstraintRows, h: Tensor, tau: Tensor, allowance: Tensor) -> tuple[Tensor, Tensor]:
    """The checked distances' losses (C, B) over a step of length h (B) that ends where they are ``ends`` (C, B), and per
    sample (B) whether one ends below d − θ d⁺ (``allowance`` = θ d⁺ (C, B)): lost more than the fraction θ of its clearance,
    or (inside, below −``CHECK_DEPTH``) gone deeper than the rounding of the check and of the approach speeds (τ (B)) allow."""
    loss = rows.checked - ends  # (C, B)
    deep = rows.checked < -CHECK_DEPTH  # (C, B): no rounding can move these across the boundary
    return loss, (loss > allowance + deep * (CHECK_ROUNDING * torch.finfo(h.dtype).eps + h * tau)).any(0)


def checked_step(ends_at: Ends, xt: Tensor, ut: Tensor, vt: Tensor, rows: ConstraintRows, h: Tensor, allowance: Tensor,
                 tau: Tensor, theta: float, deadline: float | None = None) -> Tensor:
    """Shorten h (B) where a checked distance loses more than θ of its clearance over the step x → x + h u (xt, ut (D, B)).

    A failed step is cut and checked again: halved for non-convex fields (whose losses may be
    anything: 0 along one wall of a polygon, then steep past its corner), and for a robot's body
    points by :func:`cut_step`, a line search on the measured losses whose model a s + c s² is
    the structure of their proven bound (first order plus the kinematics' curvature). Never below
    that bound where the rows have one (a step at it is accepted unchecked); without one, after
    ``MAX_SHRINKS`` failures the sample gets h = 0. Past the ``deadline`` no further check starts: the
    failing samples take that bound (0 without one) at once. ``allowance`` θ d⁺ (C, B) and ``tau`` (B,) are
    the check's tolerances (:func:`end_losses`); ``ends_at`` evaluates the checked distances at a step's end.
    """
    proven = None  # computed at the first failed check (most steps pass at once)
    last = None  # the previous failed (h, losses)
    for _ in range(MAX_SHRINKS + 1):
        loss, failed = end_losses(ends_at(xt + h * ut, h), rows, h, tau, allowance)
        if proven is None and bool(failed.any()):
            proven = torch.zeros_like(h) if rows.curvature is None else step_bound(rows, ut, vt, theta)
        bad = failed if proven is None else failed & (h > proven)
        if not bool(bad.any()):
            return h
        if past(deadline):
            break
        cut = 0.5 * h if rows.curvature is None else cut_step(h, loss, allowance, last)
        last = (h, loss)
        h = torch.where(bad, torch.maximum(cut, torch.minimum(proven, h)), h)
    return torch.where(bad, torch.minimum(proven, h), h)


def cut_step(h: Tensor, loss: Tensor, allowance: Tensor, last: tuple[Tensor, Tensor] | None) -> Tensor:
    """The next step to try (B) after h (B) lost ``loss`` (C, B) of the checked distances, over their ``allowance`` (C, B).

    Each failing row's loss is modelled as ℓ(s) = a s + c s² (first-order approach plus curvature) and
    the step cut to ``SHRINK_SAFETY`` × the largest s that keeps every failing row within its allowance A:

    - first failure: c alone, s = h √(A / ℓ(h)), but at least h / 2 (a mild failure is cut just enough;
      after a steep one the next trial, h / 2, gives the fit below its second point);
    - later failures: a and c fitted through the last two trials, ℓ(s)/s = a + c s; where the fit has
      c <= 0 or no root below h, the secant s = h A / ℓ(h), which passes whenever ℓ(s)/s is
      non-decreasing (any convex loss through 0).

    A row on or inside its constraint (A = 0) is bisected on its first failure (s = h / 2); after that the
    fit gives s = −a / c where the row departs at first order (a < 0) and curvature brings it back, and 0
    where it approaches (a >= 0: no step passes, the sample takes the proven bound) — where bisecting
    used to go on down to that bound, one check at a time.
    Every cut is at most ``MAX_SHRINK`` × h, so the trials shrink geometrically whatever the model says;
    the check, not the model, decides what is accepted.
    """
    tiny = torch.finfo(h.dtype).tiny
    ratio = allowance / loss.clamp_min(tiny)
    if last is None:  # c alone; a row without clearance (A = 0): bisect, for a second point to fit
        guess = torch.where(allowance > 0, h * ratio.sqrt().clamp_min(0.5), 0.5 * h)
    else:
        h0, loss0 = last
        slope = (loss0 / h0 - loss / h) / (h0 - h)  # c  (h < h0: every cut shrinks)
        rate = loss / h - slope * h  # a
        root = (rate * rate + 4.0 * slope.clamp_min(0.0) * allowance).sqrt()
        fitted = torch.where(rate > 0, 2.0 * allowance / (rate + root).clamp_min(tiny), (root - rate) / (2.0 * slope).clamp_min(tiny))
        guess = torch.where((slope > 0) & (fitted < h), fitted, h * ratio)
    step = torch.where(loss > allowance, guess, torch.full_like(guess, float("inf"))).amin(0)
    return torch.minimum(SHRINK_SAFETY * step, MAX_SHRINK * h)
