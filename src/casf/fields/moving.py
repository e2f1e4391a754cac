"""A distance field in rigid motion: an obstacle that moves, and how fast it approaches each point.

The wrapped field d₀ is written in the obstacle's own frame; :meth:`Moving.update` says where that frame is
now (position p, rotation R) and how it moves (velocity v, angular velocity ω, 3-D only):

    d(x) = d₀(Rᵀ (x − p)),    ∂d/∂t = −∇d(x) · u(x),    u(x) = v + ω × (x − p).

Between updates the frame moves on at that velocity (the twist held constant over a step): a handler's
:meth:`casf.ConstraintHandler.euler_step` advances the field's clock by the step it took, so the sub-steps of one
control tick see the obstacle where it is by then, and the next :meth:`Moving.update` sets the clock back to 0.
An obstacle whose motion is not known is ``Moving(field, speed_bound=U)``: only its pose is updated, and all a
handler may assume is ∂d/∂t >= −U (‖∇d‖ = 1), so between updates its distance is d₀(Rᵀ(x − p)) − U τ, τ the time
since the last update.

What the step bounds use (:class:`casf.fields.Motion`): over a step of length h from x with velocity ẋ,

- translation: d_{t+h}(x + h ẋ) = d_t(x + h (ẋ − v)) >= d + h (∇d·ẋ + ∂d/∂t) for a convex d₀ — exact, the tangent bound
  in the obstacle's frame;
- rotation adds at most h² ‖ω‖ (‖ω‖ ‖x − p‖ / 2 + ‖v‖ + ‖ẋ‖): the frame map's preimage of x + h ẋ is
  p + E (x + h ẋ − p − h v) with E = exp(−h [ω]×), ‖E − I‖ <= h ‖ω‖ and ‖E − I + h [ω]×‖ <= h² ‖ω‖² / 2;
- any point x is moved by the frame by at most h (‖v‖ + ‖ω‖ ‖x − p‖) (+ h² ‖ω‖ ‖ẋ‖ as x moves), which bounds the
  distances of pairs that are not rows (a robot's far term), whatever their direction.

A state batch of S samples (position (..., D) with S = ∏ ...) applies to the points' columns c (batch last) by c mod S:
x's own batch when x holds S points, and every body point of each of S robot configurations in a robot's rows.
"""

from __future__ import annotations

import torch
from torch import Tensor

from casf.checks import as_parameter, check_points, require_number
from casf.fields.base import DistanceField, Motion
from casf.fields.primitives import Primitive

ORTHONORMAL_TOLERANCE = 1e-6  # ‖RᵀR − I‖_max and |det R − 1| a rotation may miss by


class Moving(DistanceField):
    """``field`` moved rigidly: d(x) = d₀(Rᵀ (x − p)), with ∂d/∂t = −∇d · (v + ω × (x − p)).

    Args:
        field: any distance field (2-D or 3-D; analytic, composed or neural), in the obstacle's own frame.
        speed_bound: U > 0 (world units per second) for an obstacle whose velocity is unknown: ∂d/∂t >= −U is
            all a handler assumes; :meth:`update` then takes its pose alone. None: the velocity is given.

    Until the first :meth:`update` the frame is the world's and still: ``Moving(f)`` equals ``f`` exactly.

    Example:
        >>> obstacle = Moving(Sphere([0.0, 0.0], 0.3))
        >>> obstacle.update(position=torch.tensor([1.0, 0.0]), velocity=torch.tensor([-0.5, 0.0]))
        >>> obstacle.time_derivative(torch.tensor([[0.0, 0.0]]))  # it comes at 0.5 per second
        tensor([-0.5000], dtype=torch.float64)
    """

    moves = True

    def __init__(self, field: DistanceField, speed_bound: float | None = None):
        if not isinstance(field, DistanceField):
            raise ValueError(f"field must be a DistanceField, got {type(field).__name__}")
        if field.moves:
            raise ValueError("field is already moving: wrap the still field once")
        super().__init__(field.dim)
        self.field = field
        self.unit_gradient = field.unit_gradient
        self.convex = field.convex
        self.speed_bound = None if speed_bound is None else require_number(speed_bound, "speed_bound", positive=True)
        self.register_buffer("position", torch.zeros(1, field.dim, dtype=torch.float64))  # (S, D)
        self.register_buffer("velocity", torch.zeros(1, field.dim, dtype=torch.float64))  # (S, D)
        self.register_buffer("rotation", None)  # (S, D, D) or None: the identity
        self.register_buffer("angular_velocity", None)  # (S, 3) or None: no spin (3-D only)
        self.register_buffer("clock", torch.zeros(1, dtype=torch.float64))  # (T,) s since the last update, per sample
        self.rotates = False  # whether the frame spins (a Python flag: the second-order terms are skipped without)

    @property
    def num_components(self) -> int:
        return self.field.num_components

    def component_convexity(self) -> list[bool]:
        """A rigid motion keeps each component's convexity."""
        return self.field.component_convexity()

    def update(self, position, velocity=None, rotation=None, angular_velocity=None) -> None:
        """Where the obstacle's frame is now and how it moves; the clock goes back to 0.

        position, velocity: (D,) or (..., D) (one state per sample), world units and units per second;
        rotation: (D, D) or (..., D, D), the frame's orientation (None: the world's); angular_velocity: (3,) or
        (..., 3), rad/s, 3-D only. A speed-bounded field takes its pose only. Every argument is checked (finite,
        shapes, a proper rotation) before any is kept: a bad call leaves the previous state.
        """
        dim = self.dim
        p = _state(position, "position", (dim,))
        if self.speed_bound is not None and (velocity is not None or angular_velocity is not None):
            raise ValueError("a speed-bounded Moving field's motion is unknown: give its position (and rotation) only")
        v = torch.zeros_like(p[:1]) if velocity is None else _state(velocity, "velocity", (dim,))
        r = None if rotation is None else _rotation(_state(rotation, "rotation", (dim, dim)))
        if angular_velocity is not None and dim != 3:
            raise ValueError(f"angular_velocity is for 3-D fields; this field is {dim}-D")
        w = None if angular_velocity is None else _state(angular_velocity, "angular_velocity", (3,))
        _sample_count([t for t in (p, v, r, w) if t is not None])
        # the registered buffers replaced directly (nn.Module's __setattr__ costs ~10 us a name, at every control tick)
        self._buffers.update(position=p, velocity=v, rotation=r, angular_velocity=w, clock=torch.zeros(1, dtype=torch.float64))
        self.rotates = w is not None and bool((w != 0).any())

    def advance(self, elapsed: Tensor | float) -> None:
        """Move the clock on by ``elapsed`` seconds (a number, or one per sample (B,)): the frame moves on with its twist."""
        h = torch.as_tensor(elapsed, dtype=torch.float64).detach().reshape(-1).to(self.clock.device)
        self._buffers["clock"] = self.clock + h

    def time_derivative(self, x: Tensor) -> Tensor:
        """∂d/∂t at fixed x (..., D) -> (...): the nearest component's −∇d · u(x) (−U ‖∇d‖ for a speed bound)."""
        check_points(x, self.dim)
        d, _, motion = self.evaluate_t(x.reshape(-1, self.dim).T)
        nearest = d.argmin(0, keepdim=True)
        return motion.drift.gather(0, nearest)[0].reshape(x.shape[:-1])

    def evaluate_t(self, xt: Tensor, ahead: Tensor | float | None = None, motion: bool = True) -> tuple[Tensor, Tensor, Motion | None]:
        """Batch last, at the pose the clock (plus ``ahead``: a number or one per sample) says:
        xt (D, C) -> distances (K, C), gradients (K, D, C) and the :class:`casf.fields.Motion` of every component
        (None without ``motion``: an end-of-step check reads the distances alone)."""
        like = xt
        dim, columns = xt.shape
        tau = self.clock.to(like)
        if ahead is not None:
            tau = tau + torch.as_tensor(ahead).to(like).reshape(-1)
        p, v = self.position.to(like), self.velocity.to(like)
        r = None if self.rotation is None else self.rotation.to(like)
        w = self.angular_velocity.to(like) if self.rotates else None
        slots = _sample_count([t for t in (p, v, r, w, tau) if t is not None], columns)
        p, v, tau = p.expand(slots, dim), v.expand(slots, dim), tau.expand(slots)
        w = None if w is None else w.expand(slots, 3)
        x = xt.reshape(dim, columns // slots, slots)  # column c = i S + s -> sample s
        centre = p if self.speed_bound is not None else p + tau[:, None] * v  # (S, D)
        rot = _spun(r, w, tau)  # (S, D, D) or None
        rot = None if rot is None else rot.expand(slots, dim, dim)
        rel = x - centre.T[:, None, :]  # (D, C/S, S)
        local = rel if rot is None else torch.einsum("sde,dis->eis", rot, rel)  # Rᵀ (x − p)
        d, g = self.field._components_t(local.reshape(dim, columns))  # (K, C), (K, D, C)
        k = d.shape[0]
        if rot is not None:
            g = torch.einsum("sde,keis->kdis", rot, g.reshape(k, dim, -1, slots)).reshape(k, dim, columns)  # R ∇d₀
        if self.speed_bound is not None:
            bound = self.speed_bound
            zeros = torch.zeros_like(d)
            d = d - bound * tau.repeat(columns // slots)[None]
            return d, g, Motion(-bound * g.norm(dim=1), torch.full_like(d, bound), zeros, zeros) if motion else None
        if not motion:
            return d, g, None

        def per_column(t: Tensor) -> Tensor:  # (E, S) per sample -> (1, E, C)
            return t.T[:, None, :].expand(t.shape[1], columns // slots, slots).reshape(1, t.shape[1], columns)

        return d, g, rigid_motion(g, rel.reshape(1, dim, columns), per_column(v), None if w is None else per_column(w))

    def pose_primitive(self, ahead: Tensor | float | None = None) -> tuple | None:
        """Where a primitive field is now, as a primitive (:meth:`casf.fields.Primitive.moved`), with the frame's origin
        (D,), velocity (D,) and spin (3,) or None — or None where that does not describe it (another field, a speed
        bound, a state or a clock per sample, a look ``ahead`` per sample). A field stack then evaluates it merged with
        the other primitives of its class (:class:`casf.fields.FieldStack`)."""
        ahead_one = ahead is None or torch.as_tensor(ahead).numel() == 1
        single = all(t is None or t.shape[0] == 1 for t in (self.position, self.velocity, self.rotation, self.angular_velocity))
        if not (isinstance(self.field, Primitive) and self.speed_bound is None and self.clock.numel() == 1 and single and ahead_one):
            return None
        tau = self.clock[0] + (0.0 if ahead is None else torch.as_tensor(ahead, dtype=torch.float64).reshape(()))
        w = self.angular_velocity[0] if self.rotates else None
        rot = _spun(None if self.rotation is None else self.rotation, None if w is None else w[None], tau[None])
        origin = self.position[0] + tau * self.velocity[0]
        return self.field.moved(None if rot is None else rot[0], origin), origin, self.velocity[0], w

    def _components_t(self, xt: Tensor) -> tuple[Tensor, Tensor]:
        d, g, _ = self.evaluate_t(xt)
        return d, g

    def _components(self, x: Tensor) -> tuple[Tensor, Tensor]:
        batch = x.shape[:-1]
        d, g, _ = self.evaluate_t(x.reshape(-1, self.dim).T)
        return d.T.reshape(*batch, d.shape[0]), g.permute(2, 0, 1).reshape(*batch, *g.shape[:2])


def _state(value, name: str, tail: tuple[int, ...]) -> Tensor:
    """A state entry as (S, *tail) float64, checked finite and shaped (*tail) or (..., *tail)."""
    t = as_parameter(value, name)
    if t.ndim < len(tail) or tuple(t.shape[t.ndim - len(tail):]) != tail:
        want = ", ".join(map(str, tail))
        raise ValueError(f"{name} must have shape ({want}) or (..., {want}), got {tuple(t.shape)}")
    return t.reshape(-1, *tail)


def _rotation(r: Tensor) -> Tensor:
    """r (S, D, D) if every matrix is a rotation (orthonormal, det +1) within ``ORTHONORMAL_TOLERANCE``."""
    eye = torch.eye(r.shape[-1], dtype=r.dtype)
    off = (r.mT @ r - eye).abs().amax()
    det = torch.linalg.det(r)
    if off > ORTHONORMAL_TOLERANCE or ((det - 1.0).abs() > ORTHONORMAL_TOLERANCE).any():
        raise ValueError(f"rotation must be a rotation matrix (RᵀR = I, det R = 1); got ‖RᵀR − I‖ = {off:.3g}, "
                         f"det R = {det.flatten()[:4].tolist()}")
    return r


def _sample_count(tensors: list[Tensor], columns: int | None = None) -> int:
    """The number of samples S of a state whose entries hold 1 or S each (their leading axis); with ``columns``,
    checked to divide the number of points asked about."""
    counts = {t.shape[0] for t in tensors} - {1}
    if len(counts) > 1:
        raise ValueError(f"the obstacle's state entries hold different numbers of samples: {sorted(counts)}")
    count = counts.pop() if counts else 1
    if columns is not None and columns % count:
        raise ValueError(f"the obstacle's state holds {count} samples, and is asked about {columns} points "
                         f"(not a multiple: one state per sample)")
    return count


def _spun(r: Tensor | None, w: Tensor | None, tau: Tensor) -> Tensor | None:
    """The frame's rotation after τ (S,) of spin ω (S, 3): exp(τ [ω]×) R (Rodrigues), (S, D, D); None: the identity."""
    if w is None:
        return r
    a = tau[:, None] * w  # (S, 3) axis-angle
    theta = a.norm(dim=-1)[:, None, None]
    zero = torch.zeros_like(a[:, 0])
    skew = torch.stack([zero, -a[:, 2], a[:, 1], a[:, 2], zero, -a[:, 0], -a[:, 1], a[:, 0], zero], -1).reshape(-1, 3, 3)
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    e = eye + torch.sinc(theta / torch.pi) * skew + 0.5 * torch.sinc(theta / (2 * torch.pi)).square() * (skew @ skew)
    return e if r is None else e @ r


def rigid_motion(g: Tensor, rel: Tensor, velocity: Tensor, spin: Tensor | None) -> Motion:
    """The :class:`casf.fields.Motion` (K, C) of components with gradients g (K, D, C) at points x whose offsets from their
    frames' origins are rel = x − p (K or 1, D, C), the frames moving at ``velocity`` v and spinning at ``spin`` ω (K or 1, D
    or 3, C or 1): ∂d/∂t = −∇d · (v + ω × (x − p)), W = ‖v‖ + ‖ω‖ ‖x − p‖, ‖ω‖ and ‖ω‖ (‖ω‖ ‖x − p‖ / 2 + ‖v‖)."""
    k, columns = g.shape[0], g.shape[-1]
    linear = velocity.norm(dim=1)  # (K|1, C|1)
    u = velocity if spin is None else velocity + torch.linalg.cross(spin.expand_as(rel), rel, dim=1)
    drift = -(g * u).sum(1)  # (K, C)

    def full(t: Tensor) -> Tensor:
        return t.expand(k, columns)

    if spin is None:
        zeros = torch.zeros_like(drift)
        return Motion(drift, full(linear), zeros, zeros)
    turn, reach = spin.norm(dim=1), rel.norm(dim=1)
    return Motion(drift, full(linear + turn * reach), full(turn), full(turn * (0.5 * turn * reach + linear)))
