"""Joint-space streaming flow policies for the arm tasks: config, training windows, training, loading.

Observation per step: [q (Q), the task's features (F)] (:mod:`casf.arm.episode`), history 2;
actions: joint-position targets, chunks of 16 starting at the measured q, 8 executed before
replanning — the PushT layout, with joints for pixels.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from casf.arm.demos import ArmDemos, recipe
from casf.data import make_windows
from casf.policy import SFPConfig, StreamingFlowPolicy, load_policy, train_policy
from casf.policy.io import policy_path, read_notes

JOINT_SPAN = 0.5  # rad: the smallest range a joint is normalised over
# One Euler step per streamed action, as the SFP reference's real-robot branch streams: every step is a
# network and a handler call. On the Panda pillar task (body, seeds 200,000+, 24 episodes) one step instead
# of two per action gave barrier / directional successes 19 / 21 instead of 17 / 20 and a mean control
# step of 4.4 / 4.6 instead of 7.9 / 9.5 ms (unshaped 1.2 against 1.5 ms).
REALTIME_STEPS_PER_ACTION = 1
# Barrier sub-steps per integration step in a control loop: a stalled sub-step costs a network and a handler
# call, and what is left of the step is held (safe). On the Panda pillar task (body, seeds 200,000+, 48
# episodes) a cap of 4 instead of 100 left the directional barrier's successes at 39/48 and cut its mean
# control step from 37 to 11 ms, the worst from 3.1 s to 0.15 s.
REALTIME_SUBSTEPS = 4
FEATURE_SPAN = 0.1  # m: the same for the task's positions


def arm_config(demos: ArmDemos, **overrides) -> SFPConfig:
    """The SFP for an arm task, trained for the task's :func:`casf.arm.demos.recipe` steps (overrides: any
    :class:`SFPConfig` field)."""
    obs_dim = demos.observations[0].shape[1]
    base = dict(obs_dim=obs_dim, action_dim=demos.dof, obs_horizon=2, pred_horizon=16, action_horizon=8, hidden=256, depth=3,
                steps=recipe(demos.robot, demos.task).train_steps, batch_size=256, lr=1e-3, warmup_steps=200, sigma0=0.05, gain=2.0,
                steps_per_action=REALTIME_STEPS_PER_ACTION)
    return SFPConfig(**{**base, **overrides})


def arm_windows(demos: ArmDemos, obs_horizon: int, pred_horizon: int) -> dict[str, torch.Tensor]:
    """Windows: obs (N, T_o, Q + F), action (N, T_p, Q) = [q_i measured, target_i, …, target_{i+T_p−2}], float32."""
    obs = [torch.from_numpy(o).float() for o in demos.observations]
    windows = make_windows(obs, [torch.from_numpy(t).float() for t in demos.targets], obs_horizon, pred_horizon,
                           current=[o[:, : demos.dof] for o in obs])
    return windows


def widened_range(data: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
    """[lo, hi] (2, F) of data (N, F), each feature widened about its centre to at least ``span`` (F,).

    A joint the demonstrations hardly move (the Panda's last joint: not at all) would otherwise be
    normalised by a near-zero range: any deviation from its demonstrated value — a perturbed start,
    a shaped detour — then reads as a huge normalised error and the policy diverges.
    """
    lo, hi = data.amin(0), data.amax(0)
    mid, half = (lo + hi) / 2, torch.maximum((hi - lo) / 2, span / 2)
    return torch.stack([mid - half, mid + half])


def train_arm(demos: ArmDemos, out: str | Path, config: SFPConfig, *, resume: bool = False, progress: bool = True,
              time_budget: float | None = None) -> StreamingFlowPolicy:
    """Train (or continue, ``resume``) the task's SFP; checkpoints in ``out`` with the robot and task in the notes."""
    windows = arm_windows(demos, config.obs_horizon, config.pred_horizon)
    policy = StreamingFlowPolicy(config)
    obs = torch.cat([torch.from_numpy(o) for o in demos.observations]).float()
    targets = torch.cat([torch.from_numpy(t) for t in demos.targets]).float()
    q, f = demos.dof, obs.shape[1] - demos.dof
    policy.fit_normalizers(widened_range(obs, torch.tensor([JOINT_SPAN] * q + [FEATURE_SPAN] * f)),
                           widened_range(targets, torch.full((q,), JOINT_SPAN)))
    result = train_policy(policy, windows, out, resume=resume, progress=progress, time_budget=time_budget, save_every=1000,
                          notes={"kind": "arm", "robot": demos.robot, "task": demos.task, "dt": demos.dt})
    return result.policy


def arm_policy_path(path: str | Path, robot: str, task: str) -> Path:
    """The arm policy file ``path`` names (``policy.safetensors`` or its folder), checked to be for ``robot`` and
    ``task`` without loading its weights (a command checks it before it loads the robot)."""
    path = policy_path(path, "arm policy", "casf train arm")
    notes = read_notes(path)
    if notes.get("kind") != "arm" or notes.get("robot") != robot or notes.get("task") != task:
        raise ValueError(f"{path} is a policy for robot {notes.get('robot')!r}, task {notes.get('task')!r}; "
                         f"wanted robot {robot!r}, task {task!r}")
    return path


def load_arm_policy(path: str | Path, robot: str, task: str) -> StreamingFlowPolicy:
    """A trained arm policy (:func:`arm_policy_path`) integrated in real time: :data:`REALTIME_STEPS_PER_ACTION`
    Euler step per action and at most :data:`REALTIME_SUBSTEPS` barrier sub-steps per Euler step (whatever the
    checkpoint's config says)."""
    policy = load_policy(arm_policy_path(path, robot, task))
    policy.config = dataclasses.replace(policy.config, steps_per_action=REALTIME_STEPS_PER_ACTION, integrator="euler")
    policy.max_substeps = REALTIME_SUBSTEPS
    return policy
