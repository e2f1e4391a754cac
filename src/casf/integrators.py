"""Fixed-step integration of ȧ = f(a, t): Euler, midpoint (RK2) and classic RK4.

One step function per method, all with the signature ``step(f, a, t, dt) -> a⁺``
for a of shape (..., D) and scalar t, dt. A constraint handler shapes the field
by wrapping f, so every evaluation inside a step is shaped.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

from torch import Tensor

VelocityField = Callable[[Tensor, float], Tensor]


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
