"""Workspace obstacles and joint limits as constraint rows in configuration space.

Every body point x_i(q) and workspace constraint k give a distance d_ik = d_k(x_i) − r_i
(r_i the radius of the covering sphere centred at x_i, so that sphere clearance implies surface
clearance) with configuration-space gradient

    g_ik = J_iᵀ n_ik,    ḋ_ik = g_ikᵀ q̇,    a row with normal m_ik = g_ik / ‖g_ik‖ and rate ‖g_ik‖.

For a revolute joint j moving the point, g_ik[j] = n_ik · (a_j × (x_i − o_j)), so the
rows need no full Jacobian: only the ``nearest`` pairs per sample (smallest d_ik) become
rows; the others enter the step bound through one "far" term (their smallest distance,
and the speed bound |ẋ_i| <= L_i ‖q̇‖₁, L_i the point's lever). Joint limits are 2Q more
rows (rate 1, no curvature), always present.

The curvature term: along q + s u, |d²x_i/ds²| <= 2 L_i ‖u‖₁² (revolute chains), so a
step of length h moves x_i within L_i ‖u‖₁² h² of its first-order prediction, and a convex
obstacle's distance then obeys d(x_i(q + h u)) >= d_ik − a h − L_i ‖u‖₁² h².
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from casf.fields import ConstraintRows, DistanceField, FieldStack, Motion
from casf.fields.base import perpendicular_unit, unit_or_fallback
from casf.robots.kinematics import point_positions
from casf.robots.memo import LastAnswer
from casf.robots.robot import Robot

POINT_SETS = ("body", "ee")


class RobotConstraints(nn.Module):
    """The constraint set of a robot among workspace fields: rows over q for the shapers and the baselines.

    Args:
        robot: the kinematic model.
        fields: workspace distance fields (3-D, world metres); None or [] for joint limits only.
        points: ``"body"`` (every link's points) or ``"ee"`` (the end-effector point alone).
        inflate: subtract each sphere's radius from its centre's distances (default True).
        nearest: how many (point, constraint) pairs per sample become rows.
        limits: include the joint limits.
        identity: None (default) for the normal term alone; a tangent stiffness τ for the paper's full
            pullback J_iᵀ [I + α n nᵀ + β (I − n nᵀ)] J_i: each pair's normal row gets a constant extra
            stiffness 1 and two more rows along J_iᵀ t (t ⟂ n) get τ = 1 + β (metric only).
    """

    def __init__(self, robot: Robot, fields: DistanceField | Sequence[DistanceField] | None, *, points: str = "body",
                 inflate: bool = True, nearest: int = 48, limits: bool = True, identity: float | None = None):
        super().__init__()
        if points not in POINT_SETS:
            raise ValueError(f"points must be one of {POINT_SETS}, got {points!r}")
        if nearest < 1:
            raise ValueError(f"nearest must be >= 1, got {nearest}")
        self.robot = robot
        self.dim = robot.dof
        has_fields = fields is not None and not (isinstance(fields, Sequence) and len(fields) == 0)
        self.workspace = FieldStack(fields) if has_fields else None
        if self.workspace is not None and self.workspace.dim != 3:
            raise ValueError(f"workspace fields must be 3-D (world metres), got dimension {self.workspace.dim}")
        if points == "body":
            local, link, moves, lever = robot.point_local, robot.point_link, robot.point_moves, robot.point_lever
            offset = robot.point_radius if inflate else torch.zeros_like(lever)
        else:
            local, link = torch.zeros(1, 3, dtype=torch.float64), torch.tensor([robot.ee_index])
            moves, lever = robot.ee_moves[None], robot.ee_lever
            offset = torch.zeros(1, dtype=torch.float64)
        self.register_buffer("local", local.clone())
        self.register_buffer("link", link.clone())
        self.register_buffer("moves", moves.clone())
        self.register_buffer("lever", lever.clone())
        self.register_buffer("offset", offset.clone())
        self.max_lever = float(lever.max())  # a number, not a tensor read at every call (a graph break under torch.compile)
        self.points = points
        k = 0 if self.workspace is None else self.workspace.num_components
        self.pairs = local.shape[0] * k
        self.num_pairs_rows = min(nearest, self.pairs)
        self.limits = robot.joint_limits if limits else None
        self.identity = None if identity is None else float(identity)
        self.num_tangent_rows = 0 if identity is None else 2 * self.num_pairs_rows
        self.num_components = self.num_pairs_rows + self.num_tangent_rows + (2 * robot.dof if limits else 0)
        if self.num_components == 0:
            raise ValueError("no constraints: give workspace fields or keep the joint limits")
        self._last_pairs = LastAnswer()  # of the last _pairs call

    # ---- what the shapers call (batch last) ----
    def prepare_t(self, qt: Tensor) -> tuple[Tensor, ...] | None:
        """The robot's frames at qt (Q, B) where MuJoCo's C kinematics computes them (a small CPU batch,
        :meth:`casf.robots.Robot.frames`), for :meth:`rows_t`, before a compiled stage, which that C call would cut
        in pieces (at batch 1 a third of the compiled shaping call: the pieces' guards, not the kinematics); None
        elsewhere (the torch kernel is traced into the stage) and without workspace obstacles."""
        q = qt.T
        return self.robot.frames(q) if self.workspace is not None and self.robot.in_mujoco(q) else None

    def rows_t(self, qt: Tensor, frames: tuple[Tensor, ...] | None = None) -> ConstraintRows:
        """qt (Q, B) -> rows: the nearest pairs, then the joint limits (d (R, B), n (R, Q, B), rate, curvature, checked, far);
        ``frames`` those of :meth:`prepare_t` at qt, computed here when not given."""
        q = qt.T
        parts_d, parts_n, parts_rate, parts_curv = [], [], [], []
        checked = far = far_motion = moving = None
        if self.workspace is not None:
            frames = self.robot.frames(q) if frames is None else frames
            _, _, axes, anchors = frames
            x, d_all, n_all, motion = self._pairs(q, frames)  # (B, P, 3), (B, P·K), (B, P·K, 3), Motion (B, P·K) or None
            checked = d_all.T
            m = self.num_pairs_rows
            far_needed = self.pairs > m
            d_sel, idx = torch.topk(d_all, m + far_needed, dim=-1, largest=False, sorted=True)  # (B, M [+ 1])
            if far_needed:  # the (M+1)-th nearest pair bounds every pair that is not a row
                far = torch.stack([d_sel[:, -1], torch.full_like(d_sel[:, -1], self.max_lever)])
                d_sel, idx = d_sel[:, :m], idx[:, :m]
                if motion is not None:  # every pair's frame speed W and spin, at most (a bound for those behind far)
                    far_motion = torch.stack([motion.speed.amax(-1), motion.spin.amax(-1) * self.max_lever])
            k = self.workspace.num_components
            point = idx // k
            if motion is not None:
                drift, sweep0, spin = (torch.gather(t, 1, idx).T for t in (motion.drift, motion.sweep, motion.spin))
                moving = (drift, torch.stack([sweep0, spin * self.lever.to(q)[point].T]))  # s₁ = ‖ω‖ L_i: the point's speed
            x_sel = torch.gather(x, 1, point.unsqueeze(-1).expand(-1, -1, 3))  # (B, M, 3)
            n_sel = torch.gather(n_all, 1, idx.unsqueeze(-1).expand(-1, -1, 3))  # (B, M, 3)
            g = self._gradients(x_sel, n_sel, axes, anchors, self.moves.to(q)[point])  # (B, M, Q)
            normal, rate = unit_or_fallback(g)
            parts_d.append(d_sel.T)
            parts_n.append(normal.permute(1, 2, 0))
            parts_rate.append(rate.T)
            parts_curv.append(self.lever.to(q)[point].T)
            if self.identity is not None:  # the pulled-back identity's tangent directions J_iᵀ t1, J_iᵀ t2
                t1 = perpendicular_unit(n_sel)
                for t in (t1, torch.linalg.cross(n_sel, t1, dim=-1)):
                    tangent, t_rate = unit_or_fallback(self._gradients(x_sel, t, axes, anchors, self.moves.to(q)[point]))
                    parts_d.append(d_sel.T)
                    parts_n.append(tangent.permute(1, 2, 0))
                    parts_rate.append(t_rate.T)
                    parts_curv.append(torch.zeros_like(d_sel.T))
        if self.limits is not None:
            d_l, n_l = self.limits._components_t(qt)
            parts_d.append(d_l)
            parts_n.append(n_l)
            parts_rate.append(torch.ones_like(d_l))
            parts_curv.append(torch.zeros_like(d_l))
        rows = ConstraintRows(torch.cat(parts_d), torch.cat(parts_n), torch.cat(parts_rate), torch.cat(parts_curv),
                              checked=checked, far=far, far_motion=far_motion)
        if moving is not None:  # the pairs' drift and rotation terms; the other rows (tangent rows repeat their pair's) are still
            rows = rows._replace(drift=self._padded(moving[0], rows.d),
                                 sweep=torch.stack([self._padded(t, rows.d) for t in moving[1]]) if self.workspace.rotates else None)
        if self.identity is None:
            return rows
        m, limits = self.num_pairs_rows, rows.d.shape[0] - 3 * self.num_pairs_rows
        like = dict(dtype=q.dtype, device=q.device)  # made in q's precision: 1.3 in float32 is 1.2999999523
        extra = torch.cat([torch.ones(m, **like), torch.full((2 * m,), self.identity, **like), torch.zeros(limits, **like)])
        tangent = torch.cat([torch.zeros(m), torch.ones(2 * m), torch.zeros(limits)]).to(device=q.device, dtype=torch.bool)
        return rows._replace(extra=extra[:, None].expand_as(rows.d), tangent=tangent)

    @property
    def moving(self) -> list:
        """The workspace fields in motion (:class:`casf.fields.Moving`)."""
        return [] if self.workspace is None else self.workspace.moving

    def advance(self, elapsed: Tensor | float) -> None:
        """Move the clocks of the workspace fields in motion on by ``elapsed`` s (a number or one per sample)."""
        if self.workspace is not None:
            self.workspace.advance(elapsed)

    def _padded(self, pairs: Tensor, like: Tensor) -> Tensor:
        """A value of the pair rows (M, B) for every row (R, B): repeated for their tangent rows, 0 for the joint limits."""
        tangents = [pairs, pairs] if self.identity is not None else []
        return torch.cat([pairs, *tangents, like.new_zeros(like.shape[0] - pairs.shape[0] * (1 + len(tangents)), like.shape[1])])

    def checked_t(self, qt: Tensor, ahead: Tensor | float | None = None) -> Tensor:
        """Every pair's distance at qt (Q, B) -> (P·K, B): the end-of-step check; fields in motion at their pose ``ahead``
        s later (one per sample)."""
        return self._pairs(qt.T, ahead=ahead, motion=False)[1].T

    def _pairs(self, q: Tensor, frames: tuple[Tensor, ...] | None = None, ahead: Tensor | float | None = None,
               motion: bool = True) -> tuple[Tensor, Tensor, Tensor, Motion | None]:
        """q (B, Q) (and its frames, when known) -> the body points (B, P, 3), every pair's inflated distance (B, P·K),
        workspace normal (B, P·K, 3) and, where fields move, :class:`casf.fields.Motion` (B, P·K) (at their pose
        ``ahead`` later; None without ``motion``); the last answer is kept (the check's accepted state is the next step's) while the
        obstacles' tensors are unchanged (their version counters). Not kept under torch.compile, which traces the
        arithmetic, nor ahead of the fields' clocks, nor where an obstacle tensor has no version counter (made under
        torch.inference_mode: a move in place would not be seen) or takes part in autograd (each backward needs its own graph)."""
        tensors = (*self.workspace.parameters(), *self.workspace.buffers())
        partial = not motion and bool(self.workspace.moving)  # no motion: not an answer rows_t could take
        memo = not (ahead is not None or partial or torch.compiler.is_compiling() or any(t.is_inference() for t in tensors)
                    or (torch.is_grad_enabled() and any(t.requires_grad for t in tensors)))
        if memo:
            state = tuple((id(t), t._version) for t in tensors)
            kept = self._last_pairs.get(q, state)
            if kept is not None:
                return kept
        rot, origin, _, _ = self.robot.frames(q) if frames is None else frames
        x = point_positions(rot, origin, self.local.to(q), self.link)
        pairs = (x, *self._pair_distances(x, ahead, motion))
        return self._last_pairs.put(q, pairs, state) if memo else pairs

    def _pair_distances(self, x: Tensor, ahead: Tensor | float | None = None, motion: bool = True) -> tuple[Tensor, Tensor, Motion | None]:
        """Points (B, P, 3) -> every pair's inflated distance (B, P·K), workspace normal (B, P·K, 3) and motion (or None)."""
        b, p, _ = x.shape
        offset = self.offset.to(x)[:, None]
        if not self.workspace.moving:
            d, n = self.workspace.transposed(x.reshape(-1, 3).T.contiguous())  # (K, B·P), (K, 3, B·P)
            k = d.shape[0]
            d = d.T.reshape(b, p, k) - offset
            n = n.permute(2, 0, 1).reshape(b, p, k, 3)
            return d.reshape(b, p * k), n.reshape(b, p * k, 3), None
        # point-major columns (p B + b), so that a state per sample applies to every point of its sample
        d, n, motion = self.workspace.evaluate_t(x.transpose(0, 1).reshape(-1, 3).T.contiguous(), ahead, motion)  # (K, P·B), (K, 3, P·B)
        k = d.shape[0]

        def per_pair(t: Tensor) -> Tensor:  # (K, P·B) -> (B, P·K)
            return t.reshape(k, p, b).permute(2, 1, 0).reshape(b, p * k)

        d = (d.reshape(k, p, b).permute(2, 1, 0) - offset).reshape(b, p * k)
        n = n.reshape(k, 3, p, b).permute(3, 2, 0, 1).reshape(b, p * k, 3)
        return d, n, None if motion is None else Motion(*(per_pair(t) for t in motion))

    def _gradients(self, x: Tensor, n: Tensor, axes: Tensor, anchors: Tensor, moves: Tensor) -> Tensor:
        """g = J_iᵀ n (B, M, Q): per joint, n · (a_j × (x − o_j)) for hinges, n · a_j for slides."""
        lever = x.unsqueeze(2) - anchors.unsqueeze(1)  # (B, M, Q, 3)
        a = axes.unsqueeze(1)  # (B, 1, Q, 3)
        nx, ny, nz = (c.unsqueeze(-1) for c in n.unbind(-1))  # (B, M, 1)
        lx, ly, lz = lever.unbind(-1)
        ax, ay, az = a.unbind(-1)
        g = nx * (ay * lz - az * ly) + ny * (az * lx - ax * lz) + nz * (ax * ly - ay * lx)
        if not self.robot.all_hinge:
            hinge = self.robot.hinge.to(x)
            g = hinge * g + (1.0 - hinge) * (nx * ax + ny * ay + nz * az)
        return g * moves

