"""LASA with obstacles: streaming flow policies per shape, every constraint handler, the paper's Table II.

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

import contextlib
import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.bench.report import npz_path
from casf.data import make_windows
from casf.data.lasa import SHAPES, LasaShape, detour_copies, linear_fade, load_lasa, start_offset_copies
from casf.eval.geometry import exact_clearance
from casf.eval.metrics import arc_length_resample, discrete_frechet, integrated_violation, masked_frechet, max_penetration_depth
from casf.fields import FieldStack
from casf.fields.spec import field_from_spec
from casf.handler import ConstraintHandler
from casf.methods import BARRIER_METHODS, make_handler
from casf.policy import FlowController, PolicyEnsemble, SFPConfig, StreamingFlowPolicy, load_policy, save_policy, train_policy
from casf.shaping.casf import SIDES

CACHE_VERSION = 1  # bump when data preparation changes, so cached policies retrain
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


def observe(positions: Tensor, previous: Tensor, dt: float, observation: str, commanded: Tensor | None = None,
            blend: float = 0.0, start: Tensor | None = None) -> Tensor:
    """One observation per row: [x, ẋ], x, or [x, ẋ, x₀]; positions, previous, start (the episode's, x₀) (..., 2).

    ẋ = (x − x_prev)/dt, or with a commanded velocity ẋ_cmd (..., 2) (per second) (1 − λ)(x − x_prev)/dt + λ ẋ_cmd,
    λ = ``blend``.
    """
    if observation == "position":
        return positions
    velocity = (positions - previous) / dt
    if commanded is not None and blend:
        velocity = (1.0 - blend) * velocity + blend * commanded
    if observation == "position-velocity-start":
        return torch.cat([positions, velocity, start], dim=-1)
    return torch.cat([positions, velocity], dim=-1)


def observe_path(positions: Tensor, dt: float, observation: str, start: Tensor | None = None) -> Tensor:
    """:func:`observe` along a path of positions (T, 2), float32: ẋ the backward difference, ẋ_0 = 0 (a path starts at
    rest), x₀ = ``start`` (2,) when observed."""
    previous = torch.cat([positions[:1], positions[:-1]])
    starts = None if start is None else start.expand_as(positions)
    return observe(positions, previous, dt, observation, start=starts).float()


def policy_cache_path(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path) -> Path:
    """Where the policy for (shape, data protocol, config) is cached: a hash of everything that defines it.

    T_a (``action_horizon``) and the Euler steps per action (``steps_per_action``) are how the policy is run, not
    trained: every setting of them shares the policy of SFPConfig's defaults (the key policies had before they
    could be chosen).
    """
    data = {"shape": shape.name, "downsample": protocol.downsample, "train": protocol.train_demos, "observation": protocol.observation}
    if protocol.start_copies:  # (keys without it are the policies cached before it existed)
        data.update(start_copies=protocol.start_copies, start_sigma=protocol.start_sigma)
    if protocol.detour_copies:
        data.update(detour_copies=protocol.detour_copies, detour_sigma=protocol.detour_sigma, detour_decay=protocol.detour_decay)
    trained = replace(config, action_horizon=SFPConfig.action_horizon, steps_per_action=SFPConfig.steps_per_action).to_dict()
    key = json.dumps({**data, "config": trained, "version": CACHE_VERSION}, sort_keys=True)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    return cache / "lasa" / f"{shape.name}-{digest}" / "policy.safetensors"


def training_paths(shape: LasaShape, protocol: LasaProtocol, seed: int) -> tuple[list[Tensor], list[Tensor]]:
    """The training paths (T_j, 2) and the start x₀ (2,) of the episode each belongs to.

    The training demonstrations, their ``start_copies`` (:func:`~casf.data.lasa.start_offset_copies`) and
    ``detour_copies`` (:func:`~casf.data.lasa.detour_copies`) — of the demonstrations, or, when the policy observes
    its start (``position-velocity-start``), of the start copies too: each detour then keeps the start of the path it
    left, so the policy learns to come back to the path of *its* start. Seeded by ``seed``.
    """
    demos = [shape.demos[i] for i in protocol.train_demos]
    bases = list(demos)
    if protocol.start_copies:
        bases += start_offset_copies(demos, protocol.start_copies, protocol.start_sigma, torch.Generator().manual_seed(seed))
    starts = [p[0] for p in bases]
    detoured = bases if protocol.observation == "position-velocity-start" else demos
    paths = list(bases)
    if protocol.detour_copies:
        paths += detour_copies(detoured, protocol.detour_copies, protocol.detour_sigma, protocol.detour_decay,
                               torch.Generator().manual_seed(seed))
        starts += [p[0] for p in detoured for _ in range(protocol.detour_copies)]  # they come path by path
    return paths, starts


def trained_policy(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, progress: bool = True) -> StreamingFlowPolicy:
    """The cached policy, or a newly trained one (then cached); it runs config's T_a and Euler steps per action."""
    path = policy_cache_path(shape, protocol, config, cache)
    if path.is_file():
        policy = load_policy(path)
        policy.config = replace(policy.config, action_horizon=config.action_horizon, steps_per_action=config.steps_per_action)
        return policy
    torch.manual_seed(config.seed)
    paths, starts = training_paths(shape, protocol, config.seed)
    obs = [observe_path(p, shape.dt, protocol.observation, x0) for p, x0 in zip(paths, starts)]
    actions = [p.float() for p in paths]
    policy = StreamingFlowPolicy(config)
    policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
    data = make_windows(obs, actions, config.obs_horizon, config.pred_horizon)
    result = train_policy(policy, data, progress=progress)
    save_policy(result.policy, path, {"task": "lasa", "shape": shape.name, "protocol": asdict(protocol),
                                      "final_loss": float(np.mean(result.losses[-50:])), "train_seconds": result.seconds})
    return result.policy


def shape_policy(shape: LasaShape, protocol: LasaProtocol, config: SFPConfig, cache: Path, progress: bool = True) -> FlowController:
    """The policy a shape is evaluated with: :func:`trained_policy`, or with ``protocol.ensemble`` = N > 1 the
    :class:`~casf.policy.PolicyEnsemble` of N of them trained with seeds ``config.seed`` … ``config.seed + N − 1``
    (each cached as the single policy of its seed is)."""
    members = [trained_policy(shape, protocol, replace(config, seed=config.seed + i), cache, progress) for i in range(protocol.ensemble)]
    return members[0] if len(members) == 1 else PolicyEnsemble(members)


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


def rollout(policy: FlowController, handler: ConstraintHandler | None, starts: Tensor, dt: float, steps: int,
            goal: Tensor, tolerance: float, observation: str = "position-velocity", commanded: float = 0.0) -> Tensor:
    """Closed-loop rollouts of a point robot from starts (S, 2): positions (steps + 1, S, 2).

    Each step observes (x, ẋ), x alone, or (x, ẋ, x₀) with x₀ the rollout's start, and executes the
    policy's (shaped) next position; a rollout within ``tolerance`` of the goal stops there. The observed
    velocity blends the backward difference of executed positions with what the policy commanded at its
    last step, before shaping:

        ẋ_obs = (1 − λ) (x − x_prev)/dt + λ v(a, t | h)/((T_p − 1) dt),    λ = ``commanded`` ∈ [0, 1]

    (v is per unit flow time; one step is 1/(T_p − 1) of it; x alone observed: λ has no effect). With
    λ > 0 a shaped detour is seen as the motion the policy meant, a history nearer the demonstrations.
    """
    policy.reset()
    origin = starts.float()  # x₀, observed when the policy sees its start
    pos, prev = origin, origin
    path = [pos]
    per_second = 1.0 / ((policy.config.pred_horizon - 1) * dt)  # v is per unit flow time
    with single_thread():
        for _ in range(steps):
            v = policy.commanded_velocity
            action = policy.act(observe(pos, prev, dt, observation, None if v is None else per_second * v.float(), commanded,
                                        origin), pos, handler)
            done = ((pos - goal).norm(dim=-1, keepdim=True) < tolerance).float()
            prev, pos = pos, done * pos + (1.0 - done) * action
            path.append(pos)
    return torch.stack(path)


def protocol_rollouts(policy: FlowController, handler: ConstraintHandler | None, starts: Tensor, goal: Tensor, dt: float,
                      length: int, protocol: LasaProtocol) -> np.ndarray:
    """Positions (steps + 1, S, 2) of the protocol's closed-loop :func:`rollout` from ``starts`` (S, 2) towards ``goal``
    (2,): ``budget_factor`` × ``length`` (a demonstration's) steps of ``dt``, the protocol's observation and blend."""
    steps = int(round(protocol.budget_factor * length))
    return rollout(policy, handler, starts, dt, steps, goal, protocol.goal_tolerance, protocol.observation,
                   protocol.commanded_velocity).numpy()


@contextlib.contextmanager
def single_thread():
    """One torch thread while the batch is a handful of rollouts: faster than two, and no oversubscription."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def obstacle_fields(specs: Sequence[dict], where: str = "obstacles") -> list:
    """Fresh fields of the specs, one list per handler: a handler cast to float32 casts its fields in place, so
    no two handlers (nor the truth) share them."""
    return [field_from_spec(s, f"{where}[{i}]") for i, s in enumerate(specs)]


def clearance_function(obstacles: Sequence) -> Callable[[np.ndarray], np.ndarray]:
    """points (N, 2) -> the distance to the nearest obstacle (N,), in NumPy for the metrics."""
    stack = FieldStack(obstacles)
    return lambda points: stack(torch.as_tensor(points, dtype=torch.float64))[0].amin(-1).numpy()


def pressed_onto_boundary(path: np.ndarray, obstacles: Sequence, passes: int = 8) -> np.ndarray:
    """Points (..., D) — a path (T, 2), or rollouts (T, S, 2) — with every point inside the obstacles moved out
    along the normal of its deepest one, x ← x − d_k(x) n_k(x) (exact for a sphere; repeated for overlaps): not a
    controller — it knows the whole path and teleports — but the geometry's share of any masked F.D., the floor the
    methods are read against."""
    stack = FieldStack(obstacles)
    x = torch.as_tensor(path, dtype=torch.float64)
    for _ in range(passes):
        d, n = stack(x)  # (..., K), (..., K, D)
        k = d.argmin(-1, keepdim=True)  # (..., 1)
        depth = d.gather(-1, k).clamp_max(0.0)  # (..., 1)
        x = x - depth * n.gather(-2, k[..., None].expand(*k.shape, x.shape[-1])).squeeze(-2)
    return x.numpy()


def tracking_references(shape: LasaShape, protocol: LasaProtocol, starts: Tensor) -> dict[str, float]:
    """What the unshaped policy's Fréchet distance to the held-out demonstration is read against, no policy involved:
    the training demonstrations p_j moved to each rollout's start x₀ with an offset that fades to 0 at the goal,
    p_j + (1 − i/(T − 1)) (x₀ − p_j(0)) (:func:`~casf.data.lasa.linear_fade`), and their Fréchet distance to the
    held-out demonstration, means over the starts (S, 2) (and from the first start, the test demonstration's own):

    - ``tracking_reference_mean``: the moved demonstrations' index-aligned mean — a predictor that needs no learning;
    - ``tracking_reference_best``: the moved demonstration nearest the held-out one, chosen *with* it — an oracle.
    """
    truth = arc_length_resample(shape.demos[protocol.test_demo].numpy())
    lengths = {len(shape.demos[i]) for i in protocol.train_demos}
    if len(lengths) != 1:  # LASA's demonstrations share their length; the fade and the index-aligned mean need it
        raise ValueError(f"{shape.name}: tracking references need training demonstrations of one length, got {sorted(lengths)}")
    demos = torch.stack([shape.demos[i] for i in protocol.train_demos])  # (N, T, 2)
    x0 = starts.to(demos.dtype)[:, None, None, :]  # (S, 1, 1, 2)
    moved = (demos + linear_fade(demos.shape[1], demos.dtype) * (x0 - demos[:, :1])).numpy()  # (S, N, T, 2)
    frechet = lambda path: discrete_frechet(arc_length_resample(path), truth)  # noqa: E731
    mean = np.array([frechet(m.mean(0)) for m in moved])  # (S,)
    best = np.array([min(frechet(p) for p in m) for m in moved])  # (S,)
    return {"tracking_reference_mean": float(mean.mean()), "tracking_reference_best": float(best.mean()),
            "tracking_reference_mean_first_start": float(mean[0]), "tracking_reference_best_first_start": float(best[0])}


def trajectory_metrics(path: np.ndarray, unshaped: np.ndarray, truth: np.ndarray, clearance: Callable[[np.ndarray], np.ndarray],
                       goal: np.ndarray, dt: float, protocol: LasaProtocol) -> dict:
    """The JSON metrics of one rollout (T, 2) against the unshaped rollout and the ground truth."""
    d = clearance(path)
    goal_distance = float(np.linalg.norm(path[-1] - goal))
    mpd = max_penetration_depth(d)
    return {
        "masked_frechet": masked_frechet(path, unshaped, clearance, protocol.clear_margin),
        "masked_frechet_gt": masked_frechet(path, truth, clearance, protocol.clear_margin),
        "frechet_gt": discrete_frechet(arc_length_resample(path), arc_length_resample(truth)),
        "mpd": mpd,
        "int_violation": integrated_violation(d, dt),
        "min_clearance": float(d.min()),
        "goal_distance": goal_distance,
        "success": bool(goal_distance <= protocol.goal_tolerance and mpd == 0.0),
    }


@dataclass
class ShapeRun:
    """What one shape's evaluation produced: rows, paths per method (T, S, 2), and the scene for figures."""

    rows: list[dict]
    paths: dict[str, np.ndarray]
    truth: np.ndarray
    shape: LasaShape
    specs: list[dict]
    policy: FlowController
    params: dict[str, dict]
    observation: str  # what the policy observes (LasaProtocol.observation)
    starts: Tensor  # (S, 2) the rollouts' starts, the first the test demonstration's


def _evaluate(paths: np.ndarray, unshaped: np.ndarray, truth: np.ndarray, clearance, goal: np.ndarray, dt: float,
              protocol: LasaProtocol) -> dict:
    """Metrics of S rollouts (T, S, 2), each against the unshaped rollout from its start: means, spreads, worst cases."""
    per = [trajectory_metrics(paths[:, s], unshaped[:, s], truth, clearance, goal, dt, protocol) for s in range(paths.shape[1])]
    truth_length = float(np.linalg.norm(np.diff(truth, axis=0), axis=1).sum())
    early = 0
    for s, m in enumerate(per):
        travelled = np.linalg.norm(np.diff(paths[:, s], axis=0), axis=1).sum()
        early += int(m["goal_distance"] <= protocol.goal_tolerance and travelled < protocol.early_fraction * truth_length)
    mean = lambda key: float(np.nanmean([m[key] for m in per])) if not all(np.isnan(m[key]) for m in per) else float("nan")  # noqa: E731
    return {
        "masked_frechet": mean("masked_frechet"), "masked_frechet_std": float(np.nanstd([m["masked_frechet"] for m in per])),
        "masked_frechet_per_start": [m["masked_frechet"] for m in per],
        "masked_frechet_gt": mean("masked_frechet_gt"), "frechet_gt": mean("frechet_gt"),
        "frechet_gt_first_start": per[0]["frechet_gt"], "masked_frechet_first_start": per[0]["masked_frechet"],
        "mpd": max(m["mpd"] for m in per), "int_violation": mean("int_violation"),
        "min_clearance": min(m["min_clearance"] for m in per), "goal_distance": mean("goal_distance"),
        "success": float(np.mean([m["success"] for m in per])), "starts": len(per), "early_at_goal": early,
    }


def _tune(method: str, evaluate: Callable[[dict], dict]) -> tuple[dict, dict]:
    """The grid setting with zero violation on every start and the lowest mean masked F.D. (if none is safe, the
    lowest M.P.D.): (params, metrics)."""
    results = [(params, evaluate(params)) for params in TUNING_GRIDS[method]]
    safe = [r for r in results if r[1]["mpd"] == 0.0]
    if safe:
        return min(safe, key=lambda r: (np.nan_to_num(r[1]["masked_frechet"], nan=np.inf)))
    return min(results, key=lambda r: r[1]["mpd"])


def run_shape(name: str, methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
              specs: list[dict] | None = None, params: dict[str, dict] | None = None, progress: bool = True) -> ShapeRun:
    """Train (or load) the shape's policy and evaluate every method from the test starts."""
    shape = load_lasa(name, protocol.downsample)
    specs = specs if specs is not None else default_obstacles(shape, protocol)
    obstacles = obstacle_fields(specs, name)
    clearance = exact_clearance(specs, name)  # the truth: shapely geometry, not the fields that shape
    truth = shape.demos[protocol.test_demo].numpy()
    starts, goal = perturbed_starts(shape, protocol, config.seed), shape.demos[protocol.test_demo][-1].float()
    inside = clearance(starts.numpy())
    if not inside.min() > 0.0:  # before training: from inside there is nothing to shape (a goal inside is only never reached)
        i = int(np.flatnonzero(~(inside > 0.0))[0])
        raise ValueError(f"{name}: start {i} ({starts[i, 0]:.3f}, {starts[i, 1]:.3f}) lies inside its obstacles "
                         f"(clearance {inside[i]:.3g}); move or shrink them")
    policy = shape_policy(shape, protocol, config, cache, progress)
    run = partial(protocol_rollouts, policy, starts=starts, goal=goal, dt=shape.dt, length=len(truth), protocol=protocol)
    paths = {"none": run(None)}
    evaluate = lambda p: _evaluate(p, paths["none"], truth, clearance, goal.numpy(), shape.dt, protocol)  # noqa: E731
    pressed = pressed_onto_boundary(paths["none"], obstacles)  # (T, S, 2)
    floor = float(np.nanmean([masked_frechet(pressed[:, s], paths["none"][:, s], clearance, protocol.clear_margin)
                              for s in range(len(starts))]))
    crosses = bool(clearance(truth).min() < 0.0)
    references = tracking_references(shape, protocol, starts)
    chosen = {**METHOD_PARAMS, **(params or {})}
    rows = []
    for method in methods:
        if protocol.tuning == "per-shape" and method in TUNING_GRIDS:
            tuned = {}

            def score(p, method=method):
                handler = make_handler(method, obstacle_fields(specs, name), **method_params(method, p, protocol)).float()
                tuned[json.dumps(p, sort_keys=True)] = path = run(handler)
                return evaluate(path)

            best, metrics = _tune(method, score)
            paths[method] = tuned[json.dumps(best, sort_keys=True)]
            chosen[method] = method_params(method, best, protocol)
        else:
            chosen[method] = method_params(method, chosen[method], protocol)
            if method != "none":
                paths[method] = run(make_handler(method, obstacle_fields(specs, name), **chosen[method]).float())
            metrics = evaluate(paths[method])
        tuning = "per-shape (tuned on the test set)" if protocol.tuning == "per-shape" and method in TUNING_GRIDS else "train"
        rows.append({"task": name, "method": method, **metrics, "masked_frechet_floor": floor, **references,
                     "params": chosen[method], "tuning": tuning,
                     "placement": protocol.placement, "test_demo_crosses_obstacle": crosses})
    if "cbf" in methods:  # paired: the same start under both, so which way round each went is compared like with like
        cbf = np.array(next(r for r in rows if r["method"] == "cbf")["masked_frechet_per_start"])
        for row in rows:
            row["starts_below_cbf"] = int((np.array(row["masked_frechet_per_start"]) < cbf).sum())
    return ShapeRun(rows, paths, truth, shape, specs, policy, chosen, protocol.observation, starts)


TABLE_METRICS = (
    ("masked_frechet", "masked F.D. vs unshaped SFP"),
    ("masked_frechet_gt", "masked F.D. vs ground truth"),
    ("mpd", "M.P.D."),
    ("int_violation", "IntViolation (Δt = 10 × LASA dt, s)"),
    ("min_clearance", "min clearance"),
    ("goal_distance", "final distance to goal"),
    ("success", "success rate over the starts"),
    ("masked_frechet_std", "masked F.D. vs unshaped, std over the starts"),
    ("starts_below_cbf", "starts whose masked F.D. is below the CBF-QP's from the same start (paired)"),
    ("frechet_gt", "Fréchet to the held-out demo, unshaped row = tracking without shaping; below: the training demos moved to each start"),
    ("early_at_goal", "rollouts at the goal before 0.9 x the demo's length (the prototype rejects them)"),
)


# Lines printed under a metric's block, from per-shape quantities every row carries: (label, row key).
REFERENCE_LINES = {
    "masked_frechet": (("(geometry floor)", "masked_frechet_floor"),),  # the unshaped rollouts pressed onto the boundary
    "frechet_gt": (("(demos' mean)", "tracking_reference_mean"), ("(best demo, oracle)", "tracking_reference_best")),
}


def format_table(rows: list[dict]) -> str:
    """The paper's Table II layout: one block per metric, a row per method, a column per shape (and the mean).

    Several rows of one (shape, method) — leave-one-out folds — are averaged. Cells are means over the
    rollouts from every start, except M.P.D. and min clearance (the worst start). Under the masked F.D. a line
    "(geometry floor)": the unshaped rollouts pressed onto the obstacles' boundary (:func:`pressed_onto_boundary`);
    under the Fréchet distance to the held-out demonstration the training demonstrations moved to each start, their
    mean and the nearest in hindsight (:func:`tracking_references`). Where the CBF-QP ran, each method's starts whose
    masked F.D. is below the CBF-QP's from the same start: a mean can be decided by a few starts that went the other
    way round.
    """
    shapes = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = max(10, *(len(s) for s in shapes))
    lines = []
    for key, title in TABLE_METRICS:
        if not all(key in r for r in rows):  # a paired count needs the CBF-QP among the methods
            continue
        lines.append(f"{title}")
        lines.append(f"  {'method':<17}" + "".join(f"{s[:width]:>{width + 1}}" for s in shapes) + f"{'mean':>{width + 1}}")
        for m in methods:
            values = [float(np.mean([float(r[key]) for r in rows if r["task"] == s and r["method"] == m])) for s in shapes]
            mean = np.nanmean(values) if not all(np.isnan(values)) else float("nan")
            lines.append(f"  {m:<17}" + "".join(f"{v:>{width + 1}.4f}" for v in [*values, mean]))
        for label, reference in REFERENCE_LINES.get(key, ()):
            if all(reference in r for r in rows):
                values = [float(np.mean([r[reference] for r in rows if r["task"] == s])) for s in shapes]
                lines.append(f"  {label:<17}" + "".join(f"{v:>{width + 1}.4f}" for v in [*values, np.nanmean(values)]))
        lines.append("")
    return "\n".join(lines)


def save_trajectories(path: str | Path, runs: Sequence[ShapeRun]) -> Path:
    """Every rollout, the unshaped rollout and the ground truth per shape, as arrays "<shape>/<method>" in an .npz."""
    arrays = {}
    for run in runs:
        arrays[f"{run.shape.name}/ground_truth"] = run.truth
        arrays[f"{run.shape.name}/obstacles"] = np.array(json.dumps(run.specs))
        for method, path_ in run.paths.items():
            arrays[f"{run.shape.name}/{method}"] = path_
    path = npz_path(path)
    np.savez_compressed(path, **arrays)
    return path


def run_lasa(shapes: Sequence[str], methods: Sequence[str], protocol: LasaProtocol, config: SFPConfig, cache: Path,
             scenario: dict[str, list[dict]] | None = None, leave_one_out: bool = False, plots: Path | None = None,
             progress: bool = True, log: Callable[[str], None] = print) -> list[ShapeRun]:
    """Every shape (and, with ``leave_one_out``, every held-out demonstration) through :func:`run_shape`."""
    from casf.plots.lasa_figure import plot_lasa_shape

    runs = []
    for name in shapes:
        folds = range(7) if leave_one_out else [protocol.test_demo]
        for test in folds:
            fold = protocol if not leave_one_out else LasaProtocol(**{**asdict(protocol), "test_demo": test,
                                                                      "train_demos": tuple(i for i in range(7) if i != test)})
            run = run_shape(name, methods, fold, config, cache, (scenario or {}).get(name), progress=progress)
            for row in run.rows:
                row["test_demo"] = test
            runs.append(run)
            if plots is not None and test == folds[0]:
                log(f"wrote {plot_lasa_shape(run, plots / f'lasa_{name}.png')}")
            cells = ", ".join(f"{r['method']} mFD {r['masked_frechet']:.3f} MPD {r['mpd']:.3f}" for r in run.rows)
            log(f"{name} (test demo {test}): {cells}")
    return runs
