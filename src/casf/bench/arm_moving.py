"""The arm in a moving world: a sphere or bar crosses a joint-space motion's links, every method, MuJoCo judges.

Episodes from :mod:`casf.arm.moving`; the arm tracks the commands under physics (:class:`casf.arm.sim.ArmSim`) with the
obstacle a MuJoCo mocap body moved at every 2 ms physics step along its path. Every control period (``DT``) the
handler is told where the obstacle is (and, but for ``casf-barrier-static``, how it moves) and steps the nominal joint
velocity from the measured q, in seconds, within the robot's joint speed limits; the command is where that step ends.

Methods: ``none`` (the nominal, unshaped); ``casf-barrier-static`` (the whole-body barrier told the obstacle's position
every period, not its velocity: today's barrier in a moving world); ``casf-barrier`` and ``casf-directional`` (the
relative barrier, giving way); ``cbf`` (the time-varying CBF-QP over every body sphere); ``projection``.

Truth: MuJoCo — the smallest distance between the arm's collision meshes and the obstacle at each period's end, or lower,
the deepest contact the physics met at any of its steps. Each episode is also judged by an oracle, :func:`witness`: is
there a joint motion within the speed limits, knowing the obstacle's whole future path, that stays clear by MuJoCo? It
tries the nominal itself, holding still, and a look-ahead QP (the time-varying CBF rows at several future poses of the
obstacle, with restarts over the horizon); an episode where one of them stays clear is *avoidable*, the others are
*not shown avoidable* (a search, not a proof of impossibility). Penetrations are reported apart for the two; no
episode is dropped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from casf.arm.moving import MovingEpisode, moving_episodes
from casf.arm.sim import ArmSim
from casf.qp import solve_halfspace_qp
from casf.eval import stats
from casf.fields import Moving
from casf.fields.spec import field_from_spec
from casf.integrators import handler_euler
from casf.methods import make_handler
from casf.robots import Robot
from casf.robots.constraints import RobotConstraints
from casf.robots.scene import MujocoScene

METHODS = ("none", "casf-barrier-static", "casf-barrier", "casf-directional", "cbf", "projection")
DT = 0.02  # s, the control period
MARGIN = 0.02  # m kept by the shaped commands (the arm trails them under physics)
MAX_SUBSTEPS = 10  # the barrier's sub-steps per control period
GOAL_TOLERANCE = 0.02  # m between the hand and where the nominal motion puts it at its end: at the goal (the hand, not every
# joint: under this computed-torque law the UR5e's last wrist joint lags by up to 0.5 rad on its friction, with the hand in place)
HORIZONS = (0.1, 0.3, 0.6)  # s: the oracle's look-ahead restarts
ORACLE_GAMMA = 10.0
ORACLE_MARGIN = 0.01  # m the oracle's QP keeps (its witness must stay clear by MuJoCo, > 0)


def episode_handler(method: str, episode: MovingEpisode, robot: Robot):
    """(handler, its Moving obstacle, whether it is told the velocity) for one episode; (None, None, False) for none."""
    if method == "none":
        return None, None, False
    obstacle = Moving(field_from_spec(episode.spec))
    base = "casf-barrier" if method == "casf-barrier-static" else method
    handler = make_handler(base, [obstacle], robot=robot, margin=MARGIN)
    return handler, obstacle, method != "casf-barrier-static"


def run_moving_episode(robot: Robot, episode: MovingEpisode, method: str) -> dict:
    """One episode under physics: MuJoCo's least clearance, success and time to goal, infeasible ticks, tick times."""
    sim = ArmSim(robot, [episode.spec], dt=DT, obstacle_path=lambda t: episode.position(t)[None])
    sim.reset(episode.q_start)
    handler, obstacle, told = episode_handler(method, episode, robot)
    steps = int(round(episode.seconds / DT))
    goal = robot.ee_point(torch.as_tensor(episode.q_goal)[None])[0].numpy()
    clearance, ticks, reached = [], [], None
    for k in range(steps):
        t = k * DT
        q = sim.q()
        v = torch.as_tensor(episode.nominal(q, t))[None]
        began = time.perf_counter()
        if handler is None:
            command = q + DT * v[0].numpy()
        else:
            obstacle.update(position=torch.as_tensor(episode.position(t)),
                            velocity=torch.as_tensor(episode.velocity(t)) if told else None)
            command = handler_euler(lambda a, s: v, handler, torch.as_tensor(q)[None], 0.0, DT, MAX_SUBSTEPS)[0].numpy()
        ticks.append(time.perf_counter() - began)
        sim.command(command)
        sim.step()
        clearance.append(sim.period_clearance())
        if reached is None and np.linalg.norm(sim.ee() - goal) < GOAL_TOLERANCE:
            reached = (k + 1) * DT
    infeasible = 0 if handler is None else getattr(handler, "infeasible_samples", getattr(handler, "relaxed_samples", 0))
    at_goal = bool(np.linalg.norm(sim.ee() - goal) < GOAL_TOLERANCE)
    tick_ms = 1000.0 * np.array(ticks)
    unstable = int(sim.data.warning[mujoco_bad_acceleration()].number)  # MuJoCo reset the physics (a deep, fast contact)
    return {"seed": episode.seed, "min_clearance": float(min(clearance)), "collision": bool(min(clearance) < 0.0),
            "success": at_goal, "time_to_goal": reached if at_goal else None, "infeasible_ticks": int(infeasible),
            "physics_resets": unstable,
            "tick_ms_mean": float(tick_ms.mean()), "tick_ms_p99": float(np.percentile(tick_ms, 99)),
            "tick_ms_max": float(tick_ms.max())}


def mujoco_bad_acceleration() -> int:
    """The index of MuJoCo's warning counter for a non-finite acceleration (after which it resets the state)."""
    import mujoco

    return int(mujoco.mjtWarning.mjWARN_BADQACC)


class Judge:
    """MuJoCo's clearance between the arm and one episode's obstacle at (q, t) — the oracle's truth."""

    def __init__(self, robot: Robot, episode: MovingEpisode):
        self.scene, self.episode = MujocoScene(robot, [episode.spec], moving=True), episode

    def __call__(self, q: np.ndarray, t: float) -> float:
        self.scene.place_obstacles(self.episode.position(t)[None])
        return float(self.scene.clearance(q)[0])


def _clear_along(judge: Judge, qs: np.ndarray, times: np.ndarray) -> bool:
    """Whether a kinematic motion qs (T, Q) at times (T,) — checked there and half-way between — stays clear."""
    mids = 0.5 * (qs[1:] + qs[:-1])
    mid_t = 0.5 * (times[1:] + times[:-1])
    return all(judge(q, t) > 0.0 for q, t in zip(qs, times)) and all(judge(q, t) > 0.0 for q, t in zip(mids, mid_t))


def _look_ahead(robot: Robot, episode: MovingEpisode, horizon: float, limits: torch.Tensor) -> np.ndarray:
    """The kinematic motion (T, Q) of the look-ahead QP: min ‖q̇ − v‖² s.t. d_i(q, p(t + τ)) + τ ∇d_i·q̇ >= m and
    ḋ_i >= −γ (d_i − m) − ∂d_i/∂t at τ ∈ {0, h/2, h} for every body sphere, |q̇| <= the joint speed limits."""
    obstacle = Moving(field_from_spec(episode.spec))
    rows = RobotConstraints(robot, [obstacle], nearest=10**9, limits=True)
    steps = int(round(episode.seconds / DT))
    q = torch.as_tensor(episode.q_start, dtype=torch.float64)
    out = [q.numpy().copy()]
    for k in range(steps):
        t = k * DT
        normals, bounds = [], []
        for tau in (0.0, 0.5 * horizon, horizon):
            obstacle.update(position=torch.as_tensor(episode.position(t + tau)), velocity=torch.as_tensor(episode.velocity(t + tau)))
            r = rows.rows_t(q[:, None])
            rate = r.rate.clamp_min(1e-9)
            d = (r.d - ORACLE_MARGIN)[:, 0]
            drift = torch.zeros_like(d) if r.drift is None else r.drift[:, 0]
            if tau == 0.0:  # the time-varying CBF now
                bounds.append((-ORACLE_GAMMA * d - drift) / rate[:, 0])
            else:  # stay clear of where it will be if q̇ is kept for τ
                bounds.append(-d / (tau * rate[:, 0]))
            normals.append(r.n[:, :, 0])
        n, b = torch.cat(normals)[None], torch.cat(bounds)[None]
        v = torch.as_tensor(episode.nominal(q.numpy(), t))[None].clamp(-limits, limits)
        u = solve_halfspace_qp(v, n, b, torch.ones_like(b, dtype=torch.bool), "daqp", limits=limits)[0]
        q = q + DT * u
        out.append(q.numpy().copy())
    return np.stack(out)


def witness(robot: Robot, episode: MovingEpisode) -> str | None:
    """The name of a motion within the joint speed limits that stays clear of the obstacle by MuJoCo, knowing its path
    (``"nominal"``, ``"hold"``, ``"look-ahead <h> s"``), or None where none of them does."""
    judge = Judge(robot, episode)
    steps = int(round(episode.seconds / DT))
    times = DT * np.arange(steps + 1)
    limits = robot.velocity_limits.clamp(max=1e6)
    nominal = [episode.q_start]
    for k in range(steps):  # the nominal integrated as the controllers see it, within the limits
        v = np.clip(episode.nominal(nominal[-1], k * DT), -limits.numpy(), limits.numpy())
        nominal.append(nominal[-1] + DT * v)
    candidates = {"nominal": lambda: np.stack(nominal), "hold": lambda: np.repeat(episode.q_start[None], steps + 1, axis=0)}
    candidates.update({f"look-ahead {h:g} s": (lambda h=h: _look_ahead(robot, episode, h, limits)) for h in HORIZONS})
    for name, motion in candidates.items():
        if _clear_along(judge, motion(), times):
            return name
    return None


def run_arm_moving(robot: Robot, speeds: Sequence[float], episodes: int, methods: Sequence[str] = METHODS,
                   first_seed: int | None = None, progress: bool = True, log: Callable[[str], None] = print) -> list[dict]:
    """Per speed: every episode under every method, and the oracle's verdict; one row per (speed, method)."""
    from casf.arm.moving import FIRST_SEED

    rows = []
    for speed in speeds:
        drawn = moving_episodes(robot, speed, episodes, FIRST_SEED if first_seed is None else first_seed)
        verdicts = [witness(robot, e) for e in tqdm(drawn, desc=f"oracle {speed:g} m/s", disable=not progress, leave=False)]
        avoidable = [v is not None for v in verdicts]
        for method in methods:
            began = time.perf_counter()
            results = [run_moving_episode(robot, e, method)
                       for e in tqdm(drawn, desc=f"{method} {speed:g} m/s", disable=not progress, leave=False)]
            row = summarise(robot, speed, method, results, avoidable, verdicts)
            row["seconds"] = time.perf_counter() - began
            rows.append(row)
            log(f"{robot.name} {speed:g} m/s {method:>19}: penetrated {row['collisions']} of {row['episodes']} "
                f"(avoidable {row['collisions_avoidable']} of {row['avoidable']}), success {row['success_rate']:.2f}, "
                f"min clearance {1000 * row['min_clearance']:.1f} mm, infeasible ticks {row['infeasible_ticks']}, "
                f"tick {row['tick_ms_mean']:.2f} ms (p99 {row['tick_ms_p99']:.2f})")
    return rows


def summarise(robot: Robot, speed: float, method: str, results: list[dict], avoidable: list[bool], verdicts: list) -> dict:
    """One row: collisions over all / avoidable / not-shown-avoidable episodes (MuJoCo), success, time to goal,
    clearance, infeasible ticks, tick times, and the per-episode flags."""
    hit = [r["collision"] for r in results]
    times = [r["time_to_goal"] for r in results if r["time_to_goal"] is not None]
    return {"robot": robot.name, "speed": speed, "method": method, "episodes": len(results),
            "collisions": int(sum(hit)), "collision_ci95": list(stats.wilson_interval(sum(hit), len(hit))),
            "avoidable": int(sum(avoidable)), "collisions_avoidable": int(sum(h for h, a in zip(hit, avoidable) if a)),
            "collisions_unavoidable": int(sum(h for h, a in zip(hit, avoidable) if not a)),
            "success_rate": float(np.mean([r["success"] for r in results])),
            "time_to_goal": float(np.mean(times)) if times else None,
            "min_clearance": float(min(r["min_clearance"] for r in results)),
            "infeasible_ticks": int(sum(r["infeasible_ticks"] for r in results)),
            "physics_resets": int(sum(r["physics_resets"] > 0 for r in results)),
            "tick_ms_mean": float(np.mean([r["tick_ms_mean"] for r in results])),
            "tick_ms_p99": float(np.percentile([r["tick_ms_p99"] for r in results], 50)),
            "tick_ms_max": float(max(r["tick_ms_max"] for r in results)),
            "per_episode": {"seed": [r["seed"] for r in results], "collision": hit, "success": [r["success"] for r in results],
                            "min_clearance": [r["min_clearance"] for r in results], "avoidable": avoidable,
                            "witness": verdicts}}


def format_table(rows: list[dict]) -> str:
    """The rows as a Markdown table."""
    lines = ["| robot | speed (m/s) | method | episodes | penetrated | penetrated, avoidable | penetrated, not shown avoidable | "
             "success | time to goal (s) | min clearance (mm) | infeasible ticks | tick mean / p99 (ms) |", "| --- " * 12 + "|"]
    for r in rows:
        ttg = "–" if r["time_to_goal"] is None else f"{r['time_to_goal']:.2f}"
        lines.append(f"| {r['robot']} | {r['speed']:g} | {r['method']} | {r['episodes']} | {r['collisions']} | "
                     f"{r['collisions_avoidable']} of {r['avoidable']} | "
                     f"{r['collisions_unavoidable']} of {r['episodes'] - r['avoidable']} | "
                     f"{r['success_rate']:.2f} | {ttg} | {1000 * r['min_clearance']:.1f} | {r['infeasible_ticks']} | "
                     f"{r['tick_ms_mean']:.2f} / {r['tick_ms_p99']:.2f} |")
    return "\n".join(lines)
