"""PushT with obstacles and workspace bounds: streaming flow policies, every handler, the paper's Table I.

Data: the 206 Diffusion-Policy demonstrations. Observation per step: agent x, y, block x, y, θ
(state; θ fed as cos θ, sin θ, :func:`state_features`) or agent x, y and the frame (image) — history 2;
actions: target agent positions (pixels). A chunk is the current agent position followed by the next
15 commanded positions, so the flow starts where the agent is (ξ(0) = a(0) at run time); 8 of them
are executed, then the policy replans (receding horizon).

Protocols (:class:`PushTProtocol`):
- with obstacles (the paper's Table I): 50 episodes, seeds 100000–100049, 300 steps; success =
  final coverage above the lowest final coverage of the demonstration set (the paper's
  definition, measured from the data with the environment's coverage); beside it the
  Diffusion-Policy score (mean of the per-episode max reward), the coverage at the last step,
  the agent's path length, obstacle contacts (control steps per episode touching an obstacle or
  outside the bounds, from pymunk's collision callbacks) and steps to success; each success rate with
  its 95 % Wilson interval, and every CASF variant against each baseline on the same seeds (the
  paired difference in success and coverage with a bootstrap interval, :func:`paired_comparisons`);
- without obstacles, the SFP reference's: seeds 500–599, 200 steps, average score.

Handlers act in pixels (the policy's physical action units) on the scenario's fields for the
agent's centre (obstacles inflated by the agent's 15 px radius, bounds shrunk by it). Their
parameters are set in the policy's normalised action units and converted with the action
normaliser's half range s: κ / s², barrier α0 · s, projection margin · s (γ and the paper's α
are scale-free).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from casf.bench.lasa_protocol import FLOAT32_MARGIN
from casf.data import make_windows
from casf.data.pusht import PushTData, load_pusht
from casf.envs.pusht import TABLE_SIZE, PushTObstacleEnv, Scenario, pixel_fields
from casf.eval import stats
from casf.fields import Union
from casf.handler import ConstraintHandler
from casf.methods import BARRIER_METHODS, make_handler
from casf.policy import SFPConfig, StreamingFlowPolicy, load_policy, train_policy
from casf.policy.io import policy_path

OBSERVATIONS = ("state", "image")
IMAGE_FEATURES = 2 + 3 * 96 * 96  # per step: agent x, y, then the 96 × 96 × 3 frame (0–255)
STATE_FEATURES = 6  # per step: agent x, y, block x, y, cos θ, sin θ (:func:`state_features`)
RAW_STATE = 5  # per step: agent x, y, block x, y, θ — the observation of policies trained before the angle encoding
# In normalised action units (the policy's [−1, 1] frame), converted to pixels by :func:`pixel_params`: the one
# rule `casf bench lasa-sweep` chose on LASA's training demonstrations with the policies of the time (no detour
# copies, the executed velocity observed) — never on PushT's test seeds. Every PushT number was measured with it;
# LASA's own rule has since been swept again (casf.bench.lasa.METHOD_PARAMS).
METHOD_PARAMS: dict[str, dict] = {
    "none": {},
    "projection": {"margin": 0.0},
    "cbf": {"gamma": 5.0},
    "casf": {"kappa": 50.0, "alpha": 20.0, "beta": 0.0},
    "casf-barrier": {"kappa": 20.0, "alpha": 0.1, "beta": 0.0, "margin": FLOAT32_MARGIN},
    "casf-directional": {"kappa": 50.0, "alpha": 0.05, "beta": -0.3, "margin": FLOAT32_MARGIN},
}
SCALES = {"kappa": -2, "margin": 1}  # the power of s each parameter carries (barrier α0 handled below)


@dataclass(frozen=True)
class PushTProtocol:
    """An evaluation protocol: seeds, episode count and length, and what success means."""

    first_seed: int = 100_000
    episodes: int = 50
    max_steps: int = 300

    def __post_init__(self):
        for name in ("episodes", "max_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"PushT {name} must be a positive integer, got {getattr(self, name)!r}")
        if not isinstance(self.first_seed, int) or self.first_seed < 0:
            raise ValueError(f"PushT first_seed must be a non-negative integer, got {self.first_seed!r}")


SFP_PROTOCOL = PushTProtocol(first_seed=500, episodes=100, max_steps=200)
PROTOCOLS = {"table1": PushTProtocol(), "sfp": SFP_PROTOCOL}


def pusht_protocol(name: str, episodes: int | None = None, first_seed: int | None = None) -> PushTProtocol:
    """Table I's protocol (``"table1"``) or the SFP reference's (``"sfp"``), with ``episodes`` and ``first_seed`` if given
    (other seeds than the protocol's: validation seeds to choose settings on, never the test seeds)."""
    if name not in PROTOCOLS:
        raise ValueError(f"unknown PushT protocol {name!r}; choose from {', '.join(PROTOCOLS)}")
    changes = {k: v for k, v in (("episodes", episodes), ("first_seed", first_seed)) if v is not None}
    return replace(PROTOCOLS[name], **changes)


def pusht_config(obs: str = "state", **overrides) -> SFPConfig:
    """The SFP for PushT: 2 observations, chunks of 16 positions, 8 executed.

    ``obs="state"``: (agent xy, block xy, cos θ, sin θ), 20,000 steps (about 14 min on one thread). With
    raw θ the same policy scored 0.817 (mean max reward, validation seeds 1000–1499, no obstacle) and a
    60,000-step one 0.829; with (cos θ, sin θ) the 20,000-step policy scores 0.866.
    ``obs="image"``: (agent xy, the 96 × 96 frame), the CNN of :mod:`casf.policy.vision` in the encoder
    slot, random crops, and the block's pose as an auxiliary target of the image features
    (:func:`block_pose_targets`), 50,000 steps of 64 (80 min on one thread). Validation seeds 1000–1099:
    0.815; 0.747 at 25,000 steps, 0.637 at 10,000, where the same network without the target scored 0.548.
    (``displaced_obs`` is off: on LASA it made tracking and recovery worse.)
    """
    if obs not in OBSERVATIONS:
        raise ValueError(f"obs must be one of {OBSERVATIONS}, got {obs!r}")
    base = dict(obs_dim=STATE_FEATURES, action_dim=2, obs_horizon=2, pred_horizon=16, action_horizon=8, hidden=256, depth=4, steps=20_000,
                batch_size=256, lr=1e-3, warmup_steps=500, sigma0=0.05, gain=2.0, steps_per_action=2)
    if obs == "image":
        base.update(obs_dim=IMAGE_FEATURES, encoder="image", batch_size=64, steps=50_000, aux_dim=4)
    return SFPConfig(**{**base, **overrides})


def state_features(state: Tensor) -> Tensor:
    """(…, 5) agent x, y, block x, y, θ → (…, 6) agent x, y, block x, y, cos θ, sin θ.

    The block angle wraps at 2π (the environment reports θ mod 2π, as the demonstrations record it):
    91 of the 206 demonstrations cross the wrap, where raw θ jumps between ≈ 2π and ≈ 0 for blocks
    that barely turned — two ends of the normalised range for one pose. (cos θ, sin θ) is continuous.
    """
    if state.shape[-1] != RAW_STATE:
        raise ValueError(f"a PushT state has {RAW_STATE} values (agent x, y, block x, y, θ), got shape {tuple(state.shape)}")
    theta = state[..., 4:]
    return torch.cat([state[..., :4], theta.cos(), theta.sin()], dim=-1)


def step_observations(data: PushTData, obs: str) -> list[Tensor]:
    """Per episode the observation of every step: state features (T, 6) float32, or [agent xy, frame] (T, 27650) int16.

    Image observations stay integers (the agent's recorded positions are whole pixels; frames 0–255):
    2.8 GB for the whole set's windows instead of 5.7 GB as float32.
    """
    if obs == "state":
        return [state_features(s.double()).float() for s in data.states]
    if data.images is None:
        raise ValueError("image observations need the frames: load_pusht(path, images=True)")
    return [torch.cat([s[:, :2].round(), f.reshape(len(f), -1).double()], dim=-1).to(torch.int16)
            for s, f in zip(data.states, data.images)]


def block_pose_targets(states: Tensor) -> Tensor:
    """(…, 5) states -> (…, 4) the block's pose as the image policy's auxiliary targets: x, y mapped from
    the 512-px table to [−1, 1], cos θ, sin θ (what an image encoder must see to push the block)."""
    pose = state_features(states)[..., 2:]
    return torch.cat([pose[..., :2] / (TABLE_SIZE / 2) - 1.0, pose[..., 2:]], dim=-1)


def pusht_windows(data: PushTData, obs_horizon: int, pred_horizon: int, obs: str = "state") -> dict[str, Tensor]:
    """Training windows: obs (N, T_o, O) (:func:`step_observations`), action (N, T_p, 2) = [agent position_i, a_i, …, a_{i+T_p−2}];
    for images also aux (N, T_o, 4), the block pose of every history step (:func:`block_pose_targets`).

    The history repeats the first step before an episode's start; chunks repeat the last action after its end.
    """
    windows = make_windows(step_observations(data, obs), data.actions, obs_horizon, pred_horizon,
                           current=[states[:, :2] for states in data.states])
    out = {"obs": windows["obs"], "action": windows["action"].float()}
    if obs == "image":
        targets = [block_pose_targets(s.double()).float() for s in data.states]
        out["aux"] = make_windows(targets, data.actions, obs_horizon, pred_horizon)["obs"]
    return out


def observation_kind(config: SFPConfig) -> str:
    """What a PushT policy of this config observes: "image" (the CNN encoder) or "state"."""
    return "image" if config.encoder == "image" else "state"


def train_pusht(data_path: str | Path, out: str | Path, config: SFPConfig, *, resume: bool = False, progress: bool = True,
                time_budget: float | None = None, save_every: int = 1000) -> StreamingFlowPolicy:
    """Train (or continue) an SFP-state or SFP-image on the demonstrations; checkpoints in ``out`` (resumable)."""
    obs = observation_kind(config)
    data = load_pusht(data_path, images=obs == "image")
    windows = pusht_windows(data, config.obs_horizon, config.pred_horizon, obs)
    torch.manual_seed(config.seed)
    policy = StreamingFlowPolicy(config)
    if obs == "image":  # agent positions by their range, image values by their fixed range 0–255
        positions = torch.cat(data.states)[:, :2].float()
        lo = torch.cat([positions.min(0).values, torch.zeros(IMAGE_FEATURES - 2)])
        hi = torch.cat([positions.max(0).values, torch.full((IMAGE_FEATURES - 2,), 255.0)])
        policy.fit_normalizers(torch.stack([lo, hi]), torch.cat(data.actions).float())
    else:
        policy.fit_normalizers(torch.cat(step_observations(data, obs)), torch.cat(data.actions).float())
    result = train_policy(policy, windows, out, resume=resume, progress=progress, time_budget=time_budget, save_every=save_every,
                          notes={"task": "pusht", "obs": obs, "data": str(data_path)})
    return result.policy


def observation(env: PushTObstacleEnv, config: SFPConfig) -> Tensor:
    """The policy's observation of the environment now, (O,) float32: the state features, the raw state
    (a policy of ``obs_dim`` :data:`RAW_STATE`), or [agent xy, the 96 × 96 frame].

    Frames are rendered without the obstacles, like the demonstrations the policy learned from: drawn in,
    they put the image policy out of distribution (measured: coverage 0.10 on prototype-flipped, the
    block never pushed); the constraints are the shaper's input, not the policy's — as for the state policy.
    """
    state = torch.from_numpy(env.state())
    if config.encoder == "image":
        return torch.cat([state[:2], torch.from_numpy(env.render(obstacles=False).reshape(-1)).double()]).float()
    return (state if config.obs_dim == RAW_STATE else state_features(state)).float()


def demo_final_coverage(data: PushTData) -> np.ndarray:
    """The environment's coverage of every demonstration's final state (E,): the paper's success threshold is the minimum."""
    env = PushTObstacleEnv()
    coverage = []
    for states in data.states:
        env.reset(state=states[-1].numpy())
        coverage.append(env.coverage())
    env.close()
    return np.array(coverage)


def pixel_params(method: str, params: dict, scale: float) -> dict:
    """Parameters from normalised action units to pixels (s = the action normaliser's mean half range)."""
    out = dict(params)
    for key, power in SCALES.items():
        if key in out:
            out[key] = out[key] * scale**power
    if method in BARRIER_METHODS and "alpha" in out:
        out["alpha"] = out["alpha"] * scale  # α0 is a length
    return out


def pusht_handler(method: str, scenario: Scenario, policy: StreamingFlowPolicy, params: dict | None = None,
                  margin_px: float = 0.0) -> ConstraintHandler:
    """The method over the scenario's pixel fields, its parameters converted from normalised units.

    ``margin_px`` is an extra clearance the shaped *commands* keep (every method but ``none``): the agent
    trails its commanded position under gym-pusht's PD control (by 11.6 px at the median of the
    demonstrations, 28 px at the 90th percentile), so commands on an obstacle's boundary let the agent
    cut into it.
    """
    fields = pixel_fields(scenario)
    if method != "none" and not fields:
        raise ValueError(f"method {method!r} needs a scenario with obstacles or bounds")
    scale = float(policy.action_normalizer.scale(torch.zeros(1)).mean())
    converted = pixel_params(method, params if params is not None else METHOD_PARAMS[method], scale)
    if method != "none" and margin_px:
        _check_margin_leaves_room(fields, margin_px)
        converted["margin"] = converted.get("margin", 0.0) + margin_px
    return make_handler(method, fields, **converted)


def _check_margin_leaves_room(fields: Sequence, margin_px: float, spacing_px: float = 2.0) -> None:
    """Refuse a margin that leaves no point of the table (on a grid of ``spacing_px``) clear of every field by it."""
    axis = torch.arange(0.0, TABLE_SIZE + spacing_px / 2, spacing_px, dtype=torch.float64)
    grid = torch.cartesian_prod(axis, axis)  # (G², 2) pixels
    clearance = Union(fields)(grid)  # (G²,): min_k d_k
    if not float(clearance.max()) > margin_px:
        raise ValueError(f"margin {margin_px:g} px leaves no point of the table clear of the scenario's constraints "
                         f"(the most clearance anywhere is {float(clearance.max()):.1f} px)")


def rollout_episodes(policy: StreamingFlowPolicy, handler: ConstraintHandler | None, scenario: Scenario, seeds: Sequence[int],
                     max_steps: int, success_coverage: float, frames: bool = False) -> list[dict]:
    """Run one episode per seed, all at once (the policy batched over episodes, one simulator each).

    An episode ends at max_steps or when gym-pusht's coverage exceeds 0.95. Returns per episode:
    success (final coverage > ``success_coverage``), coverage (last step), max_reward, path_length
    (px), obstacle_contacts (steps with the *agent* touching an obstacle or outside the bounds, from
    the physics), command_violations (steps whose *commanded* position is inside an inflated
    obstacle or outside the shrunk bounds) and min_command_clearance (px), steps, steps_to_success
    (None if never), agent path (T, 2) and, with ``frames``, the rendered 96 × 96 frames.

    The commands are integrated and shaped in float64 from the agent's position (the network runs in
    its own dtype): the barrier's guarantee is a float64 one — in float32 a clearance of a few hundred
    pixels rounds to ~1e−4 px, and one circle-and-bounds command of 50 episodes came out 1.2e−4 px inside.
    """
    fields = pixel_fields(scenario)
    clearance = Union(fields) if fields else None  # min_k d_k of the commands
    envs = [PushTObstacleEnv(scenario) for _ in seeds]
    for env, seed in zip(envs, seeds):
        env.reset(seed=int(seed))
    observe = lambda: torch.stack([observation(env, policy.config) for env in envs])  # noqa: E731
    states = observe()
    done = np.zeros(len(envs), dtype=bool)
    paths = [[env.state()[:2]] for env in envs]
    max_reward = np.zeros(len(envs))
    coverage = np.array([env.coverage() for env in envs])
    first_success = [None] * len(envs)
    command_violations, command_clearance = np.zeros(len(envs), dtype=int), np.full(len(envs), np.inf)
    images = [[env.render()] for env in envs] if frames else None
    policy.reset()
    with torch.inference_mode():
        for step in range(max_steps):
            action_t = policy.act(states, states[:, :2].double(), handler)
            action = action_t.numpy()
            if clearance is not None:
                clear = clearance(action_t).numpy()
                command_violations += (clear < 0) & ~done
                command_clearance = np.where(done, command_clearance, np.minimum(command_clearance, clear))
            for i, env in enumerate(envs):
                if done[i]:
                    continue
                result = env.step(action[i])
                max_reward[i] = max(max_reward[i], result.reward)
                coverage[i] = result.coverage
                paths[i].append(env.state()[:2])
                if images is not None:
                    images[i].append(env.render())
                if result.coverage > success_coverage and first_success[i] is None:
                    first_success[i] = step + 1
                done[i] = result.coverage > 0.95
            states = observe()
            if done.all():
                break
    out = []
    for i, env in enumerate(envs):
        path = np.stack(paths[i])
        out.append({"seed": int(seeds[i]), "success": bool(coverage[i] > success_coverage), "coverage": float(coverage[i]),
                    "max_reward": float(max_reward[i]), "path_length": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()),
                    "obstacle_contacts": env.counters.contacts, "command_violations": int(command_violations[i]),
                    "min_command_clearance": float(command_clearance[i]),
                    "steps": env.counters.steps, "steps_to_success": first_success[i],
                    "path": path, "final_state": env.state(), **({"frames": np.stack(images[i])} if images is not None else {})})
        env.close()
    return out


PER_EPISODE = ("seed", "success", "coverage", "max_reward", "path_length", "obstacle_contacts", "command_violations")
BASELINES = ("none", "projection", "cbf")  # what the CASF variants are compared with, episode by episode
PAIRED_KEYS = ("success", "coverage")


def summarise(episodes: list[dict]) -> dict:
    """Table I's columns from per-episode results, the success rate's 95 % Wilson interval, and the
    per-episode values (``per_episode``: lists over the seeds, for paired comparisons)."""
    reached = [e["steps_to_success"] for e in episodes if e["steps_to_success"] is not None]
    successes = sum(bool(e["success"]) for e in episodes)
    return {
        "success_rate": float(np.mean([e["success"] for e in episodes])),
        "success_ci95": list(stats.wilson_interval(successes, len(episodes))),
        "coverage": float(np.mean([e["coverage"] for e in episodes])),
        "dp_score": float(np.mean([e["max_reward"] for e in episodes])),
        "path_length": float(np.mean([e["path_length"] for e in episodes])),
        "obstacle_contacts": float(np.mean([e["obstacle_contacts"] for e in episodes])),
        "command_violations": float(np.mean([e["command_violations"] for e in episodes])),
        "min_command_clearance": float(min(e["min_command_clearance"] for e in episodes)),
        "steps_to_success": float(np.mean(reached)) if reached else None,
        "episodes": len(episodes),
        "per_episode": {key: [e[key] for e in episodes] for key in PER_EPISODE},
    }


def paired_comparisons(rows: list[dict]) -> list[dict]:
    """Every CASF variant against every baseline that ran, episode by episode on the same seeds: the paired
    difference in success and in final coverage with 95 % bootstrap intervals (:mod:`casf.eval.stats`)."""
    methods = [r["method"] for r in rows if r["method"].startswith("casf")]
    return stats.paired_comparisons({r["method"]: r["per_episode"] for r in rows}, methods, BASELINES, PAIRED_KEYS)


def run_pusht(policy: StreamingFlowPolicy, scenario: Scenario, scenario_name: str, methods: Sequence[str], protocol: PushTProtocol,
              success_coverage: float, params: dict[str, dict] | None = None, obs: str = "state", margin_px: float = 0.0,
              log: Callable[[str], None] = print) -> tuple[list[dict], dict[str, list[dict]]]:
    """Every method on the protocol's seeds: Table I rows and the per-episode results per method."""
    seeds = list(range(protocol.first_seed, protocol.first_seed + protocol.episodes))
    rows, episodes = [], {}
    params = {**METHOD_PARAMS, **(params or {})}
    # every handler before the first episode: a bad setting fails before any work
    handlers = {m: None if m == "none" else pusht_handler(m, scenario, policy, params[m], margin_px) for m in methods}
    for method in methods:
        began = time.perf_counter()
        episodes[method] = rollout_episodes(policy, handlers[method], scenario, seeds, protocol.max_steps, success_coverage)
        row = {"obs": obs, "scenario": scenario_name, "method": method, **summarise(episodes[method]),
               "params_normalised": params[method], "margin_px": margin_px if method != "none" else 0.0,
               "seconds": time.perf_counter() - began, "protocol": asdict(protocol)}
        rows.append(row)
        log(f"{method:>17}: success {row['success_rate']:.3f}, coverage {row['coverage']:.3f}, DP score {row['dp_score']:.3f}, "
            f"path {row['path_length']:.0f} px, contacts {row['obstacle_contacts']:.2f} ({row['seconds']:.0f} s)")
    return rows, episodes


def format_table(rows: list[dict]) -> str:
    """Table I's layout: a row per method; success rate (with its 95 % interval), coverage, DP score, path length, contacts."""
    lines = ["| scenario | method | success rate | goal coverage | DP score | path length (px) | obstacle contacts (agent) | "
             "command violations | min command clearance (px) | steps to success |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        reach = "—" if r["steps_to_success"] is None else f"{r['steps_to_success']:.0f}"
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['scenario']} | {r['method']} | {r['success_rate']:.3f} [{lo:.2f}, {hi:.2f}] | {r['coverage']:.3f} | "
                     f"{r['dp_score']:.3f} | "
                     f"{r['path_length']:.0f} | {r['obstacle_contacts']:.2f} | {r['command_violations']:.2f} | "
                     f"{r['min_command_clearance']:.1f} | {reach} |")
    return "\n".join(lines)


def load_pusht_policy(path: str | Path) -> StreamingFlowPolicy:
    """A trained PushT policy (``policy.safetensors`` or the folder holding it), checked to be one."""
    path = policy_path(path, "PushT policy", "casf train pusht")
    policy = load_policy(path)
    if policy.config.obs_dim not in (STATE_FEATURES, RAW_STATE, IMAGE_FEATURES) or policy.config.action_dim != 2:
        raise ValueError(f"{path} is not a PushT policy (obs_dim {policy.config.obs_dim}, action_dim {policy.config.action_dim})")
    return policy
