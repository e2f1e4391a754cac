"""The LASA protocol: its settings, the methods' rule and tuning grids, the policy's config, the obstacles and the starts.

Protocol (REFERENCE §4): positions min–max normalised per shape to [−1, 1], every
10th sample kept (101 per demonstration, Δt = 10 × the LASA time step); train on
demonstrations 0–5 and on ``detour_copies`` copies of each that are pushed off it at a
random phase and come back (:func:`casf.data.lasa.detour_copies`) — three policies per shape
(``ensemble``), run as the mean of their velocity fields, each trained a third as long as one
policy would be —, test from the start of
demonstration 6 and from ``starts − 1`` seeded perturbations of it (σ = 0.05); one
circular obstacle of radius 0.3 — centred on demonstration 6 at half its arc length
(``placement="demo"``, ours) or at the public prototype's fixed fractions of the
workspace (``placement="prototype"``, the paper's) — or a scenario file; closed-loop
rollouts for 1.2 × the demonstration's length, stopped at the goal. The robot is a point that reaches each commanded position;
the policy observes the measured position and the velocity it commanded (``commanded_velocity`` = λ = 1, :func:`rollout`).

Method parameters: one rule for all shapes, chosen on the training demonstrations
(``tuning="train"``, :data:`METHOD_PARAMS`), or per shape by the best masked F.D. of the
test rollouts with zero violation over each method's grid (``tuning="per-shape"``: tuning
on the test set, as the paper appears to do; labelled so in every row).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.data.lasa import SHAPES, LasaShape
from casf.eval.metrics import arc_length_resample
from casf.fields.spec import field_from_spec
from casf.methods import BARRIER_METHODS
from casf.policy import SFPConfig
from casf.shaping.casf import SIDES

DISPLACED_SIGMA0 = 0.1  # the flow tube (normalised units) when training with displaced observations
SINGLE_POLICY_STEPS = 2000  # the training steps of a single policy (ensemble = 1)
ENSEMBLE_STEPS = 2100  # an ensemble's training steps, split between its members: 700 each for the default 3
# Euler steps of the flow per streamed action at run time (SFPConfig's default is 2): chosen on the validation folds,
# docs/experiments.md "LASA: the integration step"
STEPS_PER_ACTION = 4
# The policies run in float32, where a distance of order 1 rounds to ~1e-7: the barrier keeps this clearance so
# that "never inside" holds in the metrics' float64 too (a rollout measured −3.4e−8 without it).
FLOAT32_MARGIN = 1e-6
OBSERVATION_DIMS = {"position-velocity": 4, "position": 2, "position-velocity-start": 6}  # what the policy sees per step
OBSERVATIONS = tuple(OBSERVATION_DIMS)
PLACEMENTS = ("demo", "prototype")
TUNINGS = ("train", "per-shape")
# The public prototype's obstacle placement: centre (−1 + 2 fx, 1 − 2 fy) in the normalised frame, radius 0.3.
PROTOTYPE_FRACTIONS = {
    "Khamesh": (0.6, 0.5), "NShape": (0.25, 0.2), "PShape": (0.25, 0.2), "RShape": (0.25, 0.2),
    **{s: (0.35, 0.5) for s in ("Sshape", "Line", "WShape", "Sine", "Worm", "Zshape")},
    **{s: (0.3, 0.75) for s in ("Saeghe", "Snake", "heee")},
    "Trapezoid": (0.3, 0.15), "BendedLine": (0.15, 0.15), "DoubleBendedLine": (0.15, 0.75),
}


@dataclass(frozen=True)
class LasaProtocol:
    """The evaluation protocol; every benchmark JSON records it."""

    downsample: int = 10
    train_demos: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
    test_demo: int = 6
    obstacle_radius: float = 0.3
    budget_factor: float = 1.2
    goal_tolerance: float = 0.05
    clear_margin: float = 0.02  # δ of the masked Fréchet distance
    observation: str = "position-velocity"  # what the policy sees per step: (x, ẋ), x alone, or (x, ẋ, x₀) with the
    # episode's start x₀ (needs start_copies: :func:`training_paths`)
    placement: str = "demo"  # "demo": on the test demonstration; "prototype": the paper's fixed fractions
    starts: int = 10  # rollouts per shape: the test start and starts − 1 seeded perturbations of it
    start_noise: float = 0.05
    early_fraction: float = 0.9  # the prototype rejects rollouts at the goal before this fraction of the GT length
    tuning: str = "train"  # "train": METHOD_PARAMS; "per-shape": the best zero-violation setting on the test rollouts
    start_copies: int = 0  # per training demonstration, copies with a start offset N(0, start_sigma²) fading to 0 at the goal
    start_sigma: float = 0.1
    detour_copies: int = 8  # per training demonstration, copies displaced N(0, detour_sigma²) at a random phase, coming back
    detour_sigma: float = 0.05  # chosen on the validation fold (train on demos 0–4, hold out 5)
    detour_decay: float = 0.1  # the offset's time constant as a fraction of the demonstration's length
    ensemble: int = 3  # policies per shape, trained with seeds seed … seed + N − 1 and run as the mean of their fields,
    # splitting ENSEMBLE_STEPS between them; chosen on validation folds 5 and 4 (docs/experiments.md, "LASA: an ensemble
    # at the training budget of one policy")
    commanded_velocity: float = 1.0  # λ of :func:`rollout`: the observed ẋ is the commanded velocity (1) or the executed one (0);
    # chosen on validation folds 5 and 4 over seeds 0–2 (docs/experiments.md, "LASA: observing the commanded velocity")
    restore_speed: float = 1.0  # the barrier methods give back the speed their shaping took, up to this factor (CASF's
    # restore_speed; 1: off — measured on validation folds 5 and 4, not kept: docs/experiments.md, "LASA: the speed given back")
    side: str = "plan"  # which way round the barrier methods go (CASF's side): "plan", where the policy's nominal plan
    # leaves the obstacle, or "flow", the way the shaped flow slides (the rule before); chosen on validation folds 5 and 4
    # (docs/experiments.md, "LASA: which way round")

    def __post_init__(self):
        choices = {"observation": OBSERVATIONS, "placement": PLACEMENTS, "tuning": TUNINGS, "side": SIDES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"LASA {name} must be one of {allowed}, got {getattr(self, name)!r}")
        for name in ("starts", "ensemble"):
            if getattr(self, name) < 1:
                raise ValueError(f"LASA {name} must be >= 1, got {getattr(self, name)}")
        train = tuple(self.train_demos)
        if not train or len(set(train)) != len(train) or min(train) < 0:
            raise ValueError(f"LASA train_demos must name distinct demonstrations (indices >= 0), at least one, got {train}")
        if self.test_demo in train:
            raise ValueError(f"LASA test_demo {self.test_demo} is one of the training demonstrations {self.train_demos}: "
                             "it would be evaluated on what it was trained on")
        if not 1.0 <= self.restore_speed < math.inf:
            raise ValueError(f"LASA restore_speed must be a finite factor >= 1 (1: off), got {self.restore_speed}")
        if not 0.0 <= self.commanded_velocity <= 1.0:
            raise ValueError(f"LASA commanded_velocity must be in [0, 1], got {self.commanded_velocity}")
        if self.start_copies < 0 or not 0.0 < self.start_sigma < math.inf:
            raise ValueError(f"need start_copies >= 0 and a finite start_sigma > 0, got {self.start_copies} and {self.start_sigma}")
        if self.observation == "position-velocity-start" and not self.start_copies:
            raise ValueError("observing the start (position-velocity-start) needs start_copies >= 1: from the training "
                             "demonstrations' few starts alone the policy does not generalise to a new one")
        if self.detour_copies < 0 or not 0.0 < self.detour_sigma < math.inf or not 0.0 < self.detour_decay < math.inf:
            raise ValueError(f"need detour_copies >= 0, finite detour_sigma > 0 and detour_decay > 0, got {self.detour_copies}, "
                             f"{self.detour_sigma} and {self.detour_decay}")


# One rule for all shapes, chosen by `casf bench lasa-sweep` on the training demonstrations (0–5) of the
# 9 paper shapes: zero penetration on every training rollout, then the lowest mean masked Fréchet distance.
# Swept with the default policies (detour copies) observing the commanded velocity: the CBF-QP's γ moved from
# 5 to 20 and the barrier's (κ, β) from (20, 0) to (50, −0.3) (training rollouts 0.1686 against 0.2044 for the
# old setting); casf and the directional barrier stayed (docs/experiments.md, "LASA: the rule, swept again").
METHOD_PARAMS: dict[str, dict] = {
    "none": {},
    "projection": {"margin": 0.0},
    "cbf": {"gamma": 20.0},
    "casf": {"kappa": 50.0, "alpha": 20.0, "beta": 0.0},
    "casf-barrier": {"kappa": 50.0, "alpha": 0.1, "beta": -0.3, "margin": FLOAT32_MARGIN},
    "casf-directional": {"kappa": 50.0, "alpha": 0.05, "beta": -0.3, "margin": FLOAT32_MARGIN},
}

# The grids of per-shape tuning: the prototype's for CBF γ and CASF α; for the barrier schedules six values of α0 at
# the rule's κ and β (docs/experiments.md, "LASA: the barrier's grid under the paper's protocol").
TUNING_GRIDS = {
    "cbf": [{"gamma": g} for g in (0.5, 1.0, 5.0, 10.0, 20.0, 50.0)],
    "casf": [{"kappa": 50.0, "alpha": a, "beta": 0.0} for a in (1.0, 5.0, 10.0, 20.0, 30.0, 50.0)],
    **{m: [{**METHOD_PARAMS[m], "alpha": a} for a in (0.02, 0.05, 0.1, 0.2, 0.3, 0.5)] for m in BARRIER_METHODS},
}


def method_params(method: str, params: dict, protocol: LasaProtocol) -> dict:
    """The parameters a method runs with under the protocol: ``params``, and for the barrier methods the protocol's
    ``restore_speed`` where it is on and its ``side`` where it is not the flow's (CASF's default)."""
    params = dict(params)
    if method in BARRIER_METHODS and protocol.restore_speed != 1.0:
        params["restore_speed"] = protocol.restore_speed
    if method in BARRIER_METHODS and protocol.side != "flow":
        params["side"] = protocol.side
    return params


def lasa_config(protocol: LasaProtocol | None = None, displaced: bool = False, **overrides) -> SFPConfig:
    """The default SFP for one LASA shape: obs = (x, ẋ) (or x) × 2, chunks of 16 positions, 8 executed; trained for
    SINGLE_POLICY_STEPS, or as one of ``protocol.ensemble`` = N > 1 members for ⌈ENSEMBLE_STEPS / N⌉ (the training
    time of one policy).

    The 8 executed actions per plan (T_a, ``--action-horizon``) stay: 13 looked better on one
    validation fold and not on a second one nor on the test fold (docs/experiments.md, "LASA: the
    actions executed per plan").

    The flow is integrated in STEPS_PER_ACTION Euler steps per streamed action (``--steps-per-action``): finer
    steps lowered the barrier's masked F.D. on both validation folds (docs/experiments.md, "LASA: the
    integration step").

    ``displaced``: train with the positions in the observations displaced by the flow's initial
    offset (:class:`casf.policy.SFPConfig`). It makes a toy policy return to its line within a
    chunk (test), but on LASA it made tracking and recovery worse (σ0 = 0.1: held-out Fréchet
    ≤ 0.1 on 1 of 9 shapes instead of 4; barrier masked F.D. 0.944 instead of 0.421), so it is off.
    """
    protocol = protocol or LasaProtocol()
    member_steps = SINGLE_POLICY_STEPS if protocol.ensemble == 1 else math.ceil(ENSEMBLE_STEPS / protocol.ensemble)
    base = dict(obs_dim=OBSERVATION_DIMS[protocol.observation], action_dim=2, obs_horizon=2, pred_horizon=16,
                action_horizon=8, steps_per_action=STEPS_PER_ACTION, hidden=256, depth=3, steps=member_steps, batch_size=256,
                lr=1e-3, warmup_steps=100,
                displaced_obs=(0, 1) if displaced else (), sigma0=DISPLACED_SIGMA0 if displaced else 0.05)
    return SFPConfig(**{**base, **overrides})



def default_obstacles(shape: LasaShape, protocol: LasaProtocol) -> list[dict]:
    """One sphere of radius ``obstacle_radius``: on the test demonstration at half its arc length ("demo"), or at
    (−1 + 2 fx, 1 − 2 fy) with the prototype's fractions for the shape, (0.5, 0.5) for the rest ("prototype")."""
    if protocol.placement == "prototype":
        fx, fy = PROTOTYPE_FRACTIONS.get(shape.name, (0.5, 0.5))
        centre = np.array([-1.0 + 2.0 * fx, 1.0 - 2.0 * fy])
    else:
        centre = arc_length_resample(shape.demos[protocol.test_demo].numpy(), 201)[100]
    return [{"type": "sphere", "center": centre.tolist(), "radius": protocol.obstacle_radius}]


def perturbed_starts(shape: LasaShape, protocol: LasaProtocol, seed: int = 0) -> Tensor:
    """(S, 2): the test demonstration's start, then S − 1 perturbations of it by N(0, start_noise²), seeded."""
    start = shape.demos[protocol.test_demo][0].float()
    g = torch.Generator().manual_seed(seed)
    noise = protocol.start_noise * torch.randn(protocol.starts - 1, 2, generator=g)
    return torch.cat([start[None], start + noise])


def load_scenario(path: str | Path) -> dict[str, list[dict]]:
    """A scenario file {"<Shape>": [field spec, ...]}, checked."""
    try:
        scenario = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read scenario {path}: {err}") from err
    if not isinstance(scenario, dict) or not all(isinstance(v, list) for v in scenario.values()):
        raise ValueError(f"{path}: a scenario maps shape names to lists of field specs")
    unknown = [shape for shape in scenario if shape not in SHAPES]
    if unknown:
        raise ValueError(f"{path}: unknown LASA shape {unknown[0]!r} (names are case-sensitive, e.g. 'Sshape')")
    for shape, specs in scenario.items():
        for i, spec in enumerate(specs):
            field = field_from_spec(spec, f"{path}: {shape}[{i}]")
            if field.dim != 2:
                raise ValueError(f"{path}: {shape}[{i}] is {field.dim}-D; LASA obstacles are 2-D")
    return scenario



def obstacle_fields(specs: Sequence[dict], where: str = "obstacles") -> list:
    """Fresh fields of the specs, one list per handler: a handler cast to float32 casts its fields in place, so
    no two handlers (nor the truth) share them."""
    return [field_from_spec(s, f"{where}[{i}]") for i, s in enumerate(specs)]

