"""Fixed-step integration of ȧ = f(a, t): Euler, midpoint (RK2) and classic RK4.

One step function per method, all with the signature ``step(f, a, t, dt) -> a⁺``
for a of shape (..., D) and scalar t, dt. A constraint handler shapes the field
by wrapping f, so every evaluation inside a step is shaped. :func:`handler_euler`
is the Euler step that lets the handler choose each sample's sub-steps (the
barrier's discrete-time guarantee).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import torch
from torch import Tensor

VelocityField = Callable[[Tensor, float], Tensor]
MAX_SUBSTEPS = 100  # per Euler step and sample; what is left after them is held (no motion)


def euler_step(f: VelocityField, a: Tensor, t: float, dt: float) -> Tensor:
    """a⁺ = a + Δt f(a, t)."""
    return a + dt * f(a, t)


def midpoint_step(f: VelocityField, a: Tensor, t: float, dt: float) -> Tensor:
    """RK2 (midpoint): a⁺ = a + Δt f(a + ½Δt f(a, t), t + ½Δt)."""
    return a + dt * f(a + 0.5 * dt * f(a, t), t + 0.5 * dt)


def rk4_step(f: VelocityField, a: Tensor, t: float, dt: float) -> Tensor:
    """Classic fourth-order Runge–Kutta."""
    k1 = f(a, t)
    k2 = f(a + 0.5 * dt * k1, t + 0.5 * dt)
    k3 = f(a + 0.5 * dt * k2, t + 0.5 * dt)
    k4 = f(a + dt * k3, t + dt)
    return a + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


STEPPERS = {"euler": euler_step, "rk2": midpoint_step, "rk4": rk4_step}


def stepper(method: str):
    """The step function for ``"euler"``, ``"rk2"`` or ``"rk4"``."""
    if method not in STEPPERS:
        raise ValueError(f"integration method must be one of {sorted(STEPPERS)}, got {method!r}")
    return STEPPERS[method]


def integrate(f: VelocityField, a0: Tensor, t0: float, t1: float, steps: int, method: str = "euler") -> Iterator[Tensor]:
    """Yield a(t0 + i Δt) for i = 1..steps, Δt = (t1 − t0)/steps: the states as they are produced."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    step = stepper(method)
    dt = (t1 - t0) / steps
    a = a0
    for i in range(steps):
        a = step(f, a, t0 + i * dt, dt)
        yield a


def handler_euler(f: Callable[[Tensor, Tensor], Tensor], handler, a: Tensor, t: Tensor | float, dt: float,
                  max_substeps: int = MAX_SUBSTEPS, deadline: float | None = None,
                  clock: Callable[[], float] = time.perf_counter) -> Tensor:
    """Advance every sample by dt of flow time with Euler sub-steps that ``handler.euler_step`` chooses per sample.

    a (B, D); t scalar or (B,); f(a, t) -> nominal velocities (B, D) for per-sample times t (B,).
    Each pass evaluates f on the whole batch and moves sample i by its own h_i <= its remaining
    time (masks, no loop over samples): a sample next to a constraint takes short steps without
    shortening anybody else's. A handler without a discrete-time guarantee takes h = dt: one
    pass, the plain Euler step. After ``max_substeps`` passes a sample still short of dt keeps
    its state for the rest of the step (a stall is safe). A pass in which every sample either
    took h = 0 or has no time left ends the step at once: every later pass would see the same
    states and times and repeat it exactly (a blocked arm held by the barrier: on the UR5e saw,
    about half the control steps that reach the budget). With a ``deadline`` (a ``clock()`` reading,
    seconds) no pass starts that would end after it if it took as long as the pass before: a
    wall-clock budget for a real-time loop, at least one pass, what is left of dt held as above;
    the handler gets the deadline too (its own search for a step stops there; it reads it against
    ``time.perf_counter``, the default clock).
    """
    remaining = torch.full(a.shape[:-1], float(dt), dtype=a.dtype, device=a.device)
    t = torch.as_tensor(t, dtype=a.dtype, device=a.device)
    if t.ndim and tuple(t.shape) != tuple(a.shape[:-1]):
        raise ValueError(f"t must be a number or one flow time per sample, shape {tuple(a.shape[:-1])}, got {tuple(t.shape)}")
    t = t.expand(a.shape[:-1])
    done = 1e-9 * dt
    for _ in range(max_substeps):
        began = None if deadline is None else clock()
        v = f(a, t)
        a, h = handler.euler_step(a, v, remaining) if deadline is None else handler.euler_step(a, v, remaining, deadline=deadline)
        remaining, t = remaining - h, t + h
        if bool((remaining <= done).all()) or bool(((h == 0) | (remaining <= 0)).all()):
            break
        if deadline is not None and 2.0 * clock() - began > deadline:  # now + the last pass's duration
            break
    return a
