"""The shapers the arm tasks run with (``casf bench arm`` and ``casf run``): per-task parameters of the barrier variants."""

from __future__ import annotations

from casf.handler import ConstraintHandler
from casf.methods import BARRIER_METHODS, make_handler
from casf.robots.robot import Robot
from casf.robots.scene import scene_fields

# The barrier variants use the arm's redundancy (PullbackCASF's null-space escape γ = 6) and, on the saw and the
# hammer, brake later than PullbackCASF's default (α0 = 0.01 m instead of 0.05; the shelf earlier, 0.1, below): chosen per task on
# seeds 200,000+, never on the benchmark's seeds. Panda, body, covering spheres; successes over 24 episodes
# (barrier / directional):
#   γ = 6, α0 = 0.05: pillar 34 / 39 of 48, hammer 5 / 5, saw 4 / 3, shelf 3 / 3
#   γ = 6, α0 = 0.01: pillar 17 / 17, hammer 17 / 8, saw 8 / 13, shelf 5 / 7
#   γ = 3, α0 = 0.01: pillar 7 / 8, saw 5 / 7;  γ = 0, α0 = 0.01: pillar 3 / 4, saw 3 / 5
#   α0 = 0.005, γ = 6: pillar 12 / 13, hammer 19 / –, saw – / 13
# (surface points with their covering radius, barrier, pillar, 16 episodes: 0 at γ = 0, 7 at 6, 1 at 12.)
# The UR5e runs the Panda's choice per task (not tuned). The paper's schedule runs as the paper has it.
# Hand tracking (PullbackCASF's ``track``), chosen the same way (policies retrained, seeds 200,000+, 24 episodes,
# barrier / directional successes, τ = 0 → 1; the unobstructed policy's in brackets):
#   Panda: hammer 18 / 9 → 23 / 24 (24), saw 9 / 12 → 6 / 23 (23), shelf 5 / 6 → 8 / 9 (24), pillar 18 / 21 → 16 / 16
#   (22; τ = 0.25: 18 / 19, 0.5: 17 / 18): on the pillar the goal is reached only when the hand leaves the demonstrated path.
#   UR5e: hammer 1 / 1 → 0 / 1 (24), pillar 0 / 0 → 0 / 0 (23), saw 3 / 5 → 2 / 5 (20), shelf 6 / 8 → 7 / 9 (24): 24 → 24
#   over the four, no gain (its body obstacles need another hand path), so off (it costs a metric solve).
# Anticipation (PullbackCASF's ``anticipate`` η: the escape starts while a link approaches, at η × its influence),
# chosen the same way (seeds 200,000+, 24 episodes, successes η = 0 → 0.6; Panda body, UR5e body-avoidable):
#   Panda barrier: saw 6 → 18, shelf 8 → 9, hammer 23 → 23, pillar 18 → 16;
#   Panda directional: saw 23 → 23, shelf 12 → 15 (of 32), hammer 24 → 23, pillar 21 → 17;
#   UR5e barrier: saw 12 → 18, shelf 13 → 22; directional saw 22 → 23, shelf 24 → 24. So on the saw and the shelf,
#   both robots; the pillar and hammer tables predate the parameter (the same as η = 0).
# The shelf's α0 again after its policy changed (the recipe of casf.arm.demos: 150 demonstrations at 0.6 rad), seeds
# 200,000+, barrier / directional: Panda body, 48 episodes, α0 = 0.01 31 / 39, 0.05 34 / 47, 0.1 44 / 48 (24 episodes:
# 0.02 19 / 23, 0.2 15 / 23, 0.4 14 / 21); UR5e body-avoidable (its policy unchanged), 24 episodes, 0.01 22 / 24,
# 0.1 24 / 23 (with the Panda's earlier policy 0.01 had been the better: 5 / 7 against 3 / 3 at 0.05, above).
# Not for the saw and the hammer (their policies unchanged; Panda body, 24 episodes, α0 = 0.01 → 0.1): saw 18 / 23 →
# 21 / 20, hammer 23 / 24 → 11 / 22.
# The slide (CASF's ``slide``: a cut Euler step spends its remaining time along the constraint that cut it, in
# PullbackCASF the tangent velocity that moves the hand least) on every task. Seeds 200,000+, body, 8 episodes per
# (robot, task), barrier / directional, one process alternating per episode, Euler passes per control step without →
# with the (orthogonal) slide: Panda pillar 1.06 / 1.07 → 1.05 / 1.06, hammer 1.27 / 1.23 → 1.07 / 1.07, saw 1.20 /
# 1.13 → 1.05 / 1.05, shelf 1.14 / 1.04 → 1.02 / 1.02; UR5e pillar 1.40 / 1.52 → 1.09 / 1.09, hammer 2.35 / 2.34 →
# 1.16 / 1.15, saw 2.13 / 2.14 → 1.23 / 1.50, shelf 1.02 / 1.11 → 1.01 / 1.02, successes the same in 14 of 16 pairs.
# The benchmark's hammer seeds then showed the orthogonal slide moving the hand off the nail (directional: Panda 3 and
# UR5e `body-avoidable` 3 episodes lost), hence the hand's metric; chosen on 24 tuning episodes (seeds 200,000+,
# successes barrier / directional, none → orthogonal slide → hand's metric): Panda hammer 23 / 24 → 23 / 23 → 24 / 24,
# Panda saw 18 / 23 → 22 / 23 → 21 / 23, UR5e `body-avoidable` hammer 15 / 24 → 24 / 21 → 22 / 23, saw 18 / 23 →
# 18 / 23 → 18 / 23: 168 → 177 → 178 of 192, no collisions.
# The slide along two rows (casf.shaping.steps.SLIDE_ROWS = 2: where the row that stops the binding row's slide short
# joins it), the same protocol, 24 episodes (Panda body, UR5e body-avoidable), successes barrier / directional.
# Kept where it is the longer slide: one row → two, Panda pillar 18 / 21 → 18 / 21, hammer 24 / 24 → 24 / 24, saw
# 21 / 23 → 21 / 23, shelf 24 / 23 → 24 / 23; UR5e pillar 20 / 20 → 20 / 20, hammer 22 / 23 → 20 / 23, saw 18 / 23 →
# 18 / 23, shelf 24 / 23 → 24 / 23 (351 → 349 of 384): on the UR5e hammer's lost episodes the hand stopped 2.3–2.6
# cm above the nail, the edge's slide having run the whole step without the strike's downward motion. Kept where
# it goes further the way ṽ asks (s ‖ṽ′‖²_W, the rule in steps.slide): Panda saw 21 / 23 → 22 / 23, every other pair
# unchanged (351 → 352 of 384), no collisions. What it buys is time where the arm is held (UR5e body, 8 episodes,
# Euler passes per control step, barrier / directional: saw 1.21 / 1.46 → 1.04 / 1.05, hammer 1.16 / 1.22 → 1.12 /
# 1.12; docs/results/arm_slide_timing.json). Three rows (the longer-slide rule): 1.03 / 1.03 and 1.09 / 1.09
# against two rows' 1.04 / 1.04 and 1.11 / 1.11, their medians slower — so two.
BARRIER_ALPHA = {"pillar": 0.05, "shelf": 0.1, "saw": 0.01, "hammer": 0.01}
ANTICIPATE = {"pillar": 0.0, "shelf": 0.6, "saw": 0.6, "hammer": 0.0}
TRACK = {"panda": {"pillar": 0.0, "shelf": 1.0, "saw": 1.0, "hammer": 1.0}}
ESCAPE = 6.0


def method_params(robot: str, task: str, method: str, track: float | None = None) -> dict:
    """The parameters ``method`` runs with on ``robot``'s ``task`` (beyond make_handler's defaults), as chosen above;
    ``track`` overrides the hand tracking's τ."""
    if task not in ANTICIPATE:
        raise ValueError(f"unknown task {task!r}; known: {sorted(ANTICIPATE)}")
    if method not in BARRIER_METHODS:
        return {}
    chosen = TRACK.get(robot, {}).get(task, 0.0) if track is None else float(track)
    return {"escape": ESCAPE, "anticipate": ANTICIPATE[task], "alpha": BARRIER_ALPHA[task], "track": chosen, "slide": True}


def arm_handler(method: str, obstacles: list[dict], robot: Robot, task: str, margin: float,
                track: float | None = None) -> ConstraintHandler | None:
    """The handler ``method`` over the scene's obstacle specs, with the task's parameters (None for ``"none"``)."""
    if method == "none":
        return None
    params = method_params(robot.name, task, method, track)
    return make_handler(method, scene_fields(obstacles), robot=robot, margin=margin, **params)
