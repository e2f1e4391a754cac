"""Which way round: a shaped flow goes round a constraint on the side where the nominal plan leaves it.

Shaping is local. Where a flow meets an obstacle head-on, the metric slows the approach and the flow slides
along the surface the way its own tangential part points there — which can be the long way round: on LASA's
Worm the flow climbs into the obstacle and slides up and over it, while the unshaped path, through the obstacle,
comes out low on the far side. A streaming policy knows where it was heading: its nominal plan, the unshaped
field integrated over the plan's flow time, goes through constraint k and leaves it at an exit point e_k (a plan
that ends inside stands for its exit with its last point: the way through can be longer than the plan). Where
the nominal velocity v does not already head towards that exit, ``side="plan"`` turns the shaped velocity u's
tangential part round and gives the speed the shaping took back along the tangent towards the exit (batch
last; per sample the most influential crossing row k):

    t = P_k (e_k − x) / ‖P_k (e_k − x)‖,   P_k = I − n_k n_kᵀ,
    λ = w_k g(γ − v·t/‖v‖) g(γ − v·n_k/‖v‖),   g the approach gate of width γ (schedules.approach_gate),
    u′ = u − 2 λ min(0, u·t) t,
    u″ = u′ + λ (σ − u′·t)⁺ t,   σ = √(‖v‖² − ‖u′ − (u′·t) t‖²)⁺,

w_k = exp(−κ_k d_k²) the row's influence. The gates are 1 where v heads away from the exit or straight into
the constraint, and 0 where it already heads towards the exit, or away from the constraint, by a cosine of γ
or more: there the velocity is the flow's own (past the obstacle, a plan made before it still points back at
its exit). On the boundary (w = 1) a part sliding away is mirrored and a flow blocked head-on (u = 0, where
any local shaping stalls) leaves along the surface towards the exit at v's speed; far from the constraint
nothing changes; a plan that does not enter it changes nothing. ‖u″‖ <= max(‖u‖, ‖v‖). n_k·u is unchanged,
so the barrier's bound on the approach to k holds as before; the safe Euler step is computed from the
velocity executed, so every constraint keeps its discrete-time guarantee (a turned part that approaches
another constraint shortens the steps, it does not cross it). Where the plan goes straight through the
constraint's middle, the side it gives is a coin toss (LASA's Zshape: 3–4 of 10 starts the long way round).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from casf.shaping.metric import largest_onehot
from casf.shaping.schedules import approach_gate


class PlanExits(NamedTuple):
    """Where the nominal plan leaves each row, batch last: ``points`` (R, D, B), ``crosses`` (R, B) whether it enters it."""

    points: Tensor
    crosses: Tensor


def plan_exits(d: Tensor, plan: Tensor) -> PlanExits:
    """The first point after the plan's last one inside each row: d (R, P, B) the rows' distances at the plan's points
    plan (P, D, B); a plan that ends inside exits at its last point. Rows it never enters: ``crosses`` False."""
    inside = d < 0.0  # (R, P, B)
    steps = plan.shape[0]
    index = torch.arange(steps, device=d.device)[None, :, None]
    last = torch.where(inside, index, torch.full_like(index, -1)).amax(1)  # (R, B)
    exit_index = (last + 1).clamp(max=steps - 1)  # (R, B)
    rows, dim, batch = d.shape[0], plan.shape[1], plan.shape[2]
    gather = exit_index.T[:, :, None].expand(batch, rows, dim)  # (B, R, D)
    points = plan.permute(2, 0, 1).gather(1, gather)  # (B, R, D)
    return PlanExits(points.permute(1, 2, 0), inside.any(1))


def toward_exit(u: Tensor, v: Tensor, x: Tensor, normals: Tensor, influence: Tensor, exits: PlanExits, width: float) -> Tensor:
    """u″ (D, B): the shaped velocity u (D, B) turned towards the exit of its most influential crossing row, with the
    speed the shaping took from the nominal v (D, B) given back along it, where v neither heads there nor departs from
    the row by a cosine of ``width`` already; x (D, B) the state, normals (R, D, B), influence w (R, B)."""
    tiny = torch.finfo(u.dtype).tiny
    offset = exits.points - x.unsqueeze(0)  # e_k − x, (R, D, B)
    tangent = offset - normals * (normals * offset).sum(1, keepdim=True)  # P_k (e_k − x)
    length = tangent.norm(dim=1)  # (R, B)
    weight = influence * (exits.crosses & (length > 0)).to(u.dtype)  # (R, B)
    pick = largest_onehot(weight)  # (R, B)
    t = (pick.unsqueeze(1) * tangent).sum(0) / (pick * length).sum(0).clamp_min(tiny)  # (D, B)
    speed = (v * v).sum(0).sqrt()
    heading = (v * t).sum(0) / speed.clamp_min(tiny)  # the cosine of v towards the exit ...
    departing = (v * (pick.unsqueeze(1) * normals).sum(0)).sum(0) / speed.clamp_min(tiny)  # ... and away from the row
    share = (pick * weight).sum(0) * approach_gate(width - heading, width) * approach_gate(width - departing, width)  # λ (B,)
    turned = u - 2.0 * share * (u * t).sum(0).clamp_max(0.0) * t  # u′
    along = (turned * t).sum(0)
    sigma = (speed * speed - (turned * turned).sum(0) + along * along).clamp_min(0.0).sqrt()  # ‖v‖² − ‖u′ − (u′·t) t‖²
    return turned + share * (sigma - along).clamp_min(0.0) * t
