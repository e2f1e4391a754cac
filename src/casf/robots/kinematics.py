"""Forward kinematics and point Jacobians of a kinematic tree, batched in torch, and the same from MuJoCo's C.

Two paths that are tested equal (to 1e-10 in float64):

- :class:`TreeKinematics` — an ``nn.Module`` over the tree's fixed poses; q (B, Q) ->
  body rotations (B, NB, 3, 3) and origins (B, NB, 3), joint axes and anchors in the
  world (B, Q, 3). One pass over the bodies (parents first), every step batched.
- :func:`mujoco_frames` — ``mj_kinematics`` on one configuration (C, a few µs): the
  small-batch path, free of torch's per-operation cost.

Body points p (in their link's frame) then follow in one batched step from either:
x_p = R_link p + o_link, and for every joint j that moves the link

    J_p[:, j] = a_j × (x_p − o_j)   (hinge, axis a_j through anchor o_j),    a_j   (slide),

which equals J_v,link − [x_p − o_link]× J_ω,link (the link's own Jacobian moved to the point).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from casf.robots.model import HINGE, KinematicTree


def _rodrigues(axis: Tensor, angle: Tensor) -> Tensor:
    """R = I + sin θ [a]× + (1 − cos θ) [a]×² for a unit axis a (3,) and angles θ (B,) -> (B, 3, 3)."""
    k = axis.new_zeros(3, 3)
    k[0, 1], k[0, 2], k[1, 2] = -axis[2], axis[1], -axis[0]
    k = k - k.T
    s, c = angle.sin()[:, None, None], angle.cos()[:, None, None]
    return torch.eye(3, dtype=axis.dtype, device=axis.device) + s * k + (1.0 - c) * (k @ k)


class TreeKinematics(nn.Module):
    """Batched forward kinematics of a tree of hinge and slide joints (float64 buffers, cast to q's dtype)."""

    def __init__(self, tree: KinematicTree):
        super().__init__()
        self.parent = tree.parent.tolist()
        self.register_buffer("body_pos", torch.as_tensor(tree.pos))
        self.register_buffer("body_rot", torch.as_tensor(tree.rot))
        self.register_buffer("joint_axis", torch.as_tensor(tree.joint_axis))
        self.register_buffer("joint_anchor", torch.as_tensor(tree.joint_anchor))
        self.register_buffer("qpos0", torch.as_tensor(tree.qpos0))
        self.joints_of = [[j for j, jb in enumerate(tree.joint_body.tolist()) if jb == b] for b in range(len(self.parent))]
        self.hinge = [k == HINGE for k in tree.joint_kind.tolist()]

    def forward(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """q (B, Q) -> rotations (B, NB, 3, 3), origins (B, NB, 3), joint axes (B, Q, 3), anchors (B, Q, 3), world frame."""
        like = dict(dtype=q.dtype, device=q.device)
        pos, rot = self.body_pos.to(**like), self.body_rot.to(**like)
        axis_l, anchor_l = self.joint_axis.to(**like), self.joint_anchor.to(**like)
        theta = q - self.qpos0.to(**like)
        b_count = q.shape[0]
        rots = [torch.eye(3, **like).expand(b_count, 3, 3)]
        origins = [q.new_zeros(b_count, 3)]
        axes, anchors = [None] * q.shape[-1], [None] * q.shape[-1]
        for b in range(1, len(self.parent)):
            r_p, o_p = rots[self.parent[b]], origins[self.parent[b]]
            r, o = r_p @ rot[b], o_p + r_p @ pos[b]
            for j in self.joints_of[b]:
                anchors[j] = o + r @ anchor_l[j]
                axes[j] = r @ axis_l[j]
                if self.hinge[j]:
                    r = r @ _rodrigues(axis_l[j], theta[:, j])
                    o = anchors[j] - r @ anchor_l[j]
                else:
                    o = o + axes[j] * theta[:, j, None]
            rots.append(r)
            origins.append(o)
        return torch.stack(rots, 1), torch.stack(origins, 1), torch.stack(axes, 1), torch.stack(anchors, 1)


def mujoco_frames(model, data, q: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, ...]:
    """The same four arrays as :class:`TreeKinematics` for one q (Q,), from ``mj_kinematics`` (NumPy, float64).

    ``joints`` (Q,) are the joint ids in the order of q (qpos order).
    """
    import mujoco

    data.qpos[model.jnt_qposadr[joints]] = q
    mujoco.mj_kinematics(model, data)
    return data.xmat.reshape(-1, 3, 3).copy(), data.xpos.copy(), data.xaxis[joints].copy(), data.xanchor[joints].copy()


def point_positions(rot: Tensor, origin: Tensor, local: Tensor, link: Tensor) -> Tensor:
    """x_p = R_link p + o_link: rot (B, NB, 3, 3), origin (B, NB, 3), local (P, 3), link (P,) -> (B, P, 3)."""
    return (rot[:, link] * local[:, None, :]).sum(-1) + origin[:, link]  # elementwise: batched 3x3 matmuls are slow on CPU


def points_and_jacobians(rot: Tensor, origin: Tensor, axes: Tensor, anchors: Tensor, local: Tensor, link: Tensor,
                         moves: Tensor, hinge: Tensor | None) -> tuple[Tensor, Tensor]:
    """World points (B, P, 3) and their Jacobians (B, P, 3, Q).

    rot (B, NB, 3, 3), origin (B, NB, 3), axes/anchors (B, Q, 3) from the kinematics; local (P, 3)
    points in their link's frame, link (P,) their body index, moves (P, Q) 1 where joint j moves
    point p's link, hinge (Q,) 1 for hinge joints, 0 for slides (None: all hinges, the common case, cheaper).
    """
    x = point_positions(rot, origin, local, link)  # (B, P, 3)
    lx, ly, lz = (x.unsqueeze(2) - anchors.unsqueeze(1)).unbind(-1)  # lever arms x_p − o_j, each (B, P, Q)
    ax, ay, az = (a.unsqueeze(1) for a in axes.unbind(-1))  # each (B, 1, Q)
    columns = [ay * lz - az * ly, az * lx - ax * lz, ax * ly - ay * lx]  # a_j × (x_p − o_j)
    if hinge is not None:  # a_j for slides
        columns = [hinge * c + (1.0 - hinge) * a for c, a in zip(columns, (ax, ay, az))]
    return x, torch.stack(columns, -2) * moves[:, None, :]  # (B, P, 3, Q)


def damped_pseudo_inverse(jac: Tensor, damping: float) -> Tensor:
    """J⁺ = Jᵀ (J Jᵀ + λ² I)⁻¹ (..., Q, 3) for task Jacobians J (..., 3, Q): damped least squares, finite at singularities."""
    eye = torch.eye(jac.shape[-2], dtype=jac.dtype, device=jac.device)
    return jac.mT @ torch.linalg.inv(jac @ jac.mT + damping**2 * eye)
