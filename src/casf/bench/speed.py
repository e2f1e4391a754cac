"""`casf bench speed`: time per call and per sample of every handler over dimensions, constraints and batch sizes.

Scene: K spheres of radius 0.2 with centres uniform in [−1, 1]^D, states uniform in
[−1.5, 1.5]^D outside every sphere, unit-length random velocities, so that a good share of the samples is
within influence of a constraint. Each configuration is timed by repeating calls for
at least ``min_time`` seconds after a warm-up; the median of the repeats is reported.
"""

from __future__ import annotations

import itertools
import statistics
import time
from collections.abc import Callable, Iterable

import torch

from casf.baselines import CBFQP, HardProjection
from casf.checks import require_count, require_number
from casf.fields import Sphere
from casf.handler import ConstraintHandler
from casf.shaping import CASF

DIMS = (2, 7)
CONSTRAINTS = (1, 8, 32)
BATCHES = (1, 64, 1024, 16384)


def handlers(fields, k: int, compile: bool) -> dict[str, ConstraintHandler]:
    """The timed methods: CASF per schedule (and directional), closed-form CBF (K = 1), CBF-QP loop, projection."""
    out: dict[str, ConstraintHandler] = {
        "casf-paper": CASF(fields, schedule="paper"),
        "casf-barrier": CASF(fields, schedule="barrier"),
        "casf-directional": CASF(fields, schedule="barrier", directional=True),
        "cbf-qp-daqp-loop": CBFQP(fields, solver="daqp", closed_form=False),
        "projection": HardProjection(fields),
    }
    if k == 1:
        out["cbf-closed-form"] = CBFQP(fields)
    if compile:
        torch._dynamo.reset()  # one compilation per configuration; otherwise dynamo's recompile limit falls back to eager
        out["casf-barrier-compiled"] = CASF(fields, schedule="barrier", compile=True)
    return out


def feasible_states(fields: Sphere, batch: int, g: torch.Generator) -> torch.Tensor:
    """``batch`` states uniform in [−1.5, 1.5]^D outside every sphere (rejection sampling)."""
    kept: list[torch.Tensor] = []
    while sum(len(k) for k in kept) < batch:
        x = torch.rand(2 * batch, fields.dim, generator=g, dtype=torch.float64) * 3 - 1.5
        kept.append(x[(fields.components(x)[0] > 0).all(-1)])
    return torch.cat(kept)[:batch]


def time_call(fn: Callable[[], object], min_time: float, sync: Callable[[], None]) -> float:
    """Median seconds per call over repeats of at least ``min_time`` seconds in all (after a warm-up call)."""
    fn()
    sync()
    samples: list[float] = []
    start = time.perf_counter()
    while time.perf_counter() - start < min_time or len(samples) < 3:
        t0 = time.perf_counter()
        fn()
        sync()
        samples.append(time.perf_counter() - t0)
        if len(samples) >= 2000:
            break
    return statistics.median(samples)


def _counts(values: Iterable[int], name: str) -> list[int]:
    """A non-empty list of integers >= 1, checked (dimensions, constraint counts, batch sizes)."""
    values = [require_count(v, name) for v in values]
    if not values:
        raise ValueError(f"{name} must name at least one size")
    return values


def run_speed(
    dims: Iterable[int] = DIMS,
    constraints: Iterable[int] = CONSTRAINTS,
    batches: Iterable[int] = BATCHES,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    compile: bool = False,
    min_time: float = 0.3,
    max_loop_batch: int = 1024,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> list[dict]:
    """Rows {"method", "dim", "constraints", "batch", "us_per_call", "ns_per_sample"}.

    The per-sample solver loop is timed up to ``max_loop_batch`` samples (its cost is linear in the batch).
    """
    dims, constraints, batches = _counts(dims, "dims"), _counts(constraints, "constraints"), _counts(batches, "batches")
    require_number(min_time, "min_time", positive=True)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    g = torch.Generator().manual_seed(seed)
    rows = []
    for dim in dims:
        for k in constraints:
            centres = torch.rand(k, dim, generator=g, dtype=torch.float64) * 2 - 1
            fields = Sphere(centres, 0.2)
            for name, handler in handlers(fields, k, compile).items():
                handler = handler.to(device=device, dtype=dtype)
                for batch in batches:
                    if name == "cbf-qp-daqp-loop" and batch > max_loop_batch:
                        continue
                    x = feasible_states(fields, batch, g).to(device=device, dtype=dtype)
                    v = torch.nn.functional.normalize(torch.randn(batch, dim, generator=g), dim=-1).to(device=device, dtype=dtype)
                    with torch.no_grad():
                        seconds = time_call(lambda: handler(x, v), min_time, sync)
                    row = {
                        "method": name,
                        "dim": dim,
                        "constraints": k,
                        "batch": batch,
                        "us_per_call": seconds * 1e6,
                        "ns_per_sample": seconds * 1e9 / batch,
                    }
                    rows.append(row)
                    if progress:
                        progress(f"{name:>22} D={dim} K={k:<3} B={batch:<6} {row['us_per_call']:10.1f} us/call "
                                 f"{row['ns_per_sample']:10.1f} ns/sample")
    return rows


ARM_METHODS = ("casf-barrier", "casf-barrier-compiled", "casf-directional", "ee-casf", "cbf")
ARM_BATCHES = (1, 64, 1024)
MOVING_REACH = (0.15, 0.30)  # m from a body point to a moving obstacle's centre: near the arm, not on it


def arm_scene(robot, obstacles: int, seed: int, reach: tuple[float, float] = (0.05, 0.20)) -> list[dict]:
    """``obstacles`` spheres, boxes and cylinders (in turn) centred ``reach`` (5–20 cm) from random body points of the home pose."""
    g = torch.Generator().manual_seed(seed)
    points = robot.body_points(robot.home[None])[0]
    specs = []
    for i in range(obstacles):
        centre = points[torch.randint(len(points), (1,), generator=g)][0]
        centre = (centre + torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=torch.float64), dim=0)
                  * (reach[0] + (reach[1] - reach[0]) * torch.rand(1, generator=g, dtype=torch.float64))).tolist()
        specs.append([{"type": "sphere", "center": centre, "radius": 0.05},
                      {"type": "box", "center": centre, "half_extents": [0.04, 0.05, 0.06]},
                      {"type": "cylinder", "center": centre, "axis": [0.0, 0.0, 1.0], "radius": 0.03, "half_height": 0.1}][i % 3])
    return specs


def run_arm_speed(robots: Iterable[str] = ("panda",), obstacles: int = 8, batches: Iterable[int] = ARM_BATCHES,
                  methods: Iterable[str] = ARM_METHODS, dtype: torch.dtype = torch.float32, min_time: float = 0.3,
                  max_qp_batch: int = 64, seed: int = 0, progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows {"method", "robot", "dof", "points", "obstacles", "batch", "us_per_call", "ns_per_sample"}: the full
    joint-space step (kinematics, point Jacobians or row gradients, metric, solve) of each handler at q near home.

    The CBF-QP (one daqp call per sample, one row per body point and obstacle plus the joint limits)
    is timed up to ``max_qp_batch`` samples; ``casf-barrier-compiled`` is the barrier with ``compile=True``
    (its compilation, tens of seconds, happens in the untimed warm-up call).
    """
    from casf.methods import make_handler
    from casf.robots import Robot
    from casf.robots.scene import scene_fields

    batches = _counts(batches, "batches")
    require_count(obstacles, "obstacles", minimum=0)
    require_number(min_time, "min_time", positive=True)
    g = torch.Generator().manual_seed(seed)
    rows = []
    for name in robots:
        robot = Robot.load(name)
        fields = scene_fields(arm_scene(robot, obstacles, seed))
        for method in methods:
            compiled = method.endswith("-compiled")
            if compiled:
                torch._dynamo.reset()
            handler = make_handler(method.removesuffix("-compiled"), fields, robot=robot, **({"compile": True} if compiled else {}))
            handler = handler.to(dtype=dtype)
            for batch in batches:
                if method == "cbf" and batch > max_qp_batch:
                    continue
                q = (robot.home + 0.2 * torch.randn(batch, robot.dof, generator=g, dtype=torch.float64)).to(dtype)
                v = torch.nn.functional.normalize(torch.randn(batch, robot.dof, generator=g), dim=-1).to(dtype)
                configurations, calls = (q, q + 1e-3), itertools.count()  # alternated: no call repeats the last q,
                with torch.no_grad():  # so the kinematics and distance memos cannot answer (a control loop's q is new)
                    seconds = time_call(lambda: handler(configurations[next(calls) % 2], v), min_time, lambda: None)
                row = {"method": method, "robot": name, "dof": robot.dof, "points": robot.num_points, "obstacles": obstacles,
                       "batch": batch, "us_per_call": seconds * 1e6, "ns_per_sample": seconds * 1e9 / batch}
                rows.append(row)
                if progress:
                    progress(f"{method:>17} {name} B={batch:<6} {row['us_per_call']:10.1f} us/call {row['ns_per_sample']:10.1f} ns/sample")
    return rows


def run_moving_speed(robots: Iterable[str] = ("panda",), obstacles: int = 8, speed: float = 0.5, dt: float = 0.02,
                     dtype: torch.dtype = torch.float64, min_time: float = 1.0, seed: int = 0,
                     progress: Callable[[str], None] | None = None) -> list[dict]:
    """Rows of one control tick at batch 1 — the whole-body barrier's ``euler_step`` over ``dt`` — for the still world
    (``static``: today's fields, ``MOVING_REACH`` from the arm) and for every obstacle a :class:`casf.Moving` moving at
    ``speed`` m/s in a random direction, its ``update`` part of the tick (``moving``: the relative barrier, giving way
    where one comes close), eager and compiled. The two
    worlds' ticks alternate, one call each, for ``min_time`` seconds (the machine's load falls on both alike), medians
    reported; q alternates too, so no memo answers. ``ratio`` is moving over static."""
    from casf.fields import Moving
    from casf.methods import make_handler
    from casf.robots import Robot
    from casf.robots.scene import scene_fields

    require_number(min_time, "min_time", positive=True)
    g = torch.Generator().manual_seed(seed)
    rows = []
    for name in robots:
        robot = Robot.load(name)
        specs = arm_scene(robot, obstacles, seed, MOVING_REACH)
        q = (robot.home + 0.05 * torch.randn(1, robot.dof, generator=g, dtype=torch.float64)).to(dtype)
        v = torch.nn.functional.normalize(torch.randn(1, robot.dof, generator=g, dtype=torch.float64), dim=-1).to(dtype)
        configurations, calls = (q, q + 1e-3), itertools.count()
        for compiled in (False, True):
            torch._dynamo.reset()
            ticks = {}
            for world in ("static", "moving"):
                fields = [Moving(f) for f in scene_fields(specs)] if world == "moving" else scene_fields(specs)
                towards = [torch.nn.functional.normalize(torch.randn(3, generator=torch.Generator().manual_seed(seed + i),
                                                                     dtype=torch.float64), dim=0) * speed for i in range(len(specs))]
                handler = make_handler("casf-barrier", fields, robot=robot, compile=compiled).to(dtype=dtype)
                zero = torch.zeros(3, dtype=torch.float64)

                def tick(fields=fields, towards=towards, handler=handler, world=world):
                    if world == "moving":  # a tracker's update, part of the tick
                        for f, u in zip(fields, towards):
                            f.update(position=zero, velocity=u)
                    return handler.euler_step(configurations[next(calls) % 2], v, dt)

                ticks[world] = tick
            samples = {world: [] for world in ticks}
            with torch.no_grad():
                for tick in ticks.values():  # warm-up (compilation)
                    tick(), tick()
                began = time.perf_counter()
                while time.perf_counter() - began < min_time or len(samples["static"]) < 5:
                    for world, tick in ticks.items():
                        t0 = time.perf_counter()
                        tick()
                        samples[world].append(time.perf_counter() - t0)
            median = {world: statistics.median(x) for world, x in samples.items()}
            method = "casf-barrier" + ("-compiled" if compiled else "")
            for world in ticks:
                rows.append({"method": method, "world": world, "robot": name, "obstacles": obstacles, "batch": 1,
                             "us_per_tick": median[world] * 1e6, "ticks": len(samples[world]),
                             "ratio": median["moving"] / median["static"]})
            if progress:
                progress(f"{method:>22} {name}: static {median['static'] * 1e6:8.1f} us, moving {median['moving'] * 1e6:8.1f} us "
                         f"per tick (x{median['moving'] / median['static']:.2f})")
    return rows


def format_moving_table(rows: list[dict]) -> str:
    """The tick rows, one line per (robot, method): static and moving µs per tick, and their ratio."""
    lines = [f"{'method':>22} {'robot':>6} {'static us':>10} {'moving us':>10} {'ratio':>6}"]
    for static, moving in zip(rows[::2], rows[1::2]):
        lines.append(f"{static['method']:>22} {static['robot']:>6} {static['us_per_tick']:>10.1f} {moving['us_per_tick']:>10.1f} "
                     f"{moving['ratio']:>6.2f}")
    return "\n".join(lines)


def format_arm_table(rows: list[dict]) -> str:
    lines = [f"{'method':>17} {'robot':>6} {'Q':>2} {'points':>6} {'obst':>4} {'batch':>6} {'us/call':>10} {'ns/sample':>10}"]
    for r in rows:
        lines.append(f"{r['method']:>17} {r['robot']:>6} {r['dof']:>2} {r['points']:>6} {r['obstacles']:>4} {r['batch']:>6} "
                     f"{r['us_per_call']:>10.1f} {r['ns_per_sample']:>10.1f}")
    return "\n".join(lines)


def format_table(rows: list[dict]) -> str:
    """A fixed-width table, one line per configuration, grouped by (D, K)."""
    lines = [f"{'method':>22} {'D':>2} {'K':>3} {'batch':>6} {'us/call':>10} {'ns/sample':>10}"]
    for r in sorted(rows, key=lambda r: (r["dim"], r["constraints"], r["method"], r["batch"])):
        lines.append(f"{r['method']:>22} {r['dim']:>2} {r['constraints']:>3} {r['batch']:>6} {r['us_per_call']:>10.1f} "
                     f"{r['ns_per_sample']:>10.1f}")
    return "\n".join(lines)
