"""The LASA protocols: the prototype's obstacle placement, seeded perturbed starts, per-shape tuning's rule."""

import numpy as np
import pytest
import torch

from casf.bench.lasa import (
    METHOD_PARAMS,
    PROTOTYPE_FRACTIONS,
    TUNING_GRIDS,
    LasaProtocol,
    _tune,
    default_obstacles,
    perturbed_starts,
    policy_cache_path,
)
from casf.bench.lasa_sweep import validation_fold
from casf.data.lasa import detour_copies, load_lasa, start_offset_copies
from casf.handler import ConstraintHandler
from casf.policy import FlowController, SFPConfig


@pytest.mark.parametrize("shape, fractions", [("Khamesh", (0.6, 0.5)), ("NShape", (0.25, 0.2)), ("Sshape", (0.35, 0.5)),
                                              ("heee", (0.3, 0.75)), ("Trapezoid", (0.3, 0.15)), ("BendedLine", (0.15, 0.15)),
                                              ("DoubleBendedLine", (0.15, 0.75)), ("Spoon", (0.5, 0.5)), ("Angle", (0.5, 0.5))])
def test_prototype_placement_is_the_listed_fraction_of_the_workspace(shape, fractions):
    assert PROTOTYPE_FRACTIONS.get(shape, (0.5, 0.5)) == fractions
    (spec,) = default_obstacles(load_lasa(shape), LasaProtocol(placement="prototype"))
    fx, fy = fractions
    assert spec["center"] == pytest.approx([-1 + 2 * fx, 1 - 2 * fy]) and spec["radius"] == 0.3


def test_perturbed_starts_are_seeded_and_reproducible():
    shape = load_lasa("Sshape")
    protocol = LasaProtocol(starts=10)
    a, b, c = perturbed_starts(shape, protocol, 0), perturbed_starts(shape, protocol, 0), perturbed_starts(shape, protocol, 1)
    assert a.shape == (10, 2) and torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(a[0], shape.demos[6][0].float())  # the test demonstration's own start comes first
    spread = (a[1:] - a[0]).std()
    assert 0.02 < spread < 0.1


def test_start_offset_copies_move_the_start_and_keep_the_goal():
    paths = load_lasa("Sshape").demos[:2]
    copies = start_offset_copies(paths, 3, 0.2, torch.Generator().manual_seed(0))
    again = start_offset_copies(paths, 3, 0.2, torch.Generator().manual_seed(0))
    assert len(copies) == 6 and all(torch.equal(a, b) for a, b in zip(copies, again))
    offsets = torch.stack([c - paths[i // 3] for i, c in enumerate(copies)])  # (6, T, 2)
    assert offsets[:, 0].norm(dim=-1).min() > 1e-3 and offsets[:, -1].abs().max() == 0  # displaced start, the same goal
    halfway = offsets.shape[1] // 2
    torch.testing.assert_close(offsets[:, halfway], offsets[:, 0] * (1 - halfway / (offsets.shape[1] - 1)))  # linear fade
    with pytest.raises(ValueError, match="sigma > 0"):
        start_offset_copies(paths, 1, 0.0, torch.Generator())


def test_detour_copies_start_displaced_at_a_phase_and_come_back():
    paths = load_lasa("Sshape").demos[:2]
    copies = detour_copies(paths, 4, 0.2, 0.1, torch.Generator().manual_seed(0))
    again = detour_copies(paths, 4, 0.2, 0.1, torch.Generator().manual_seed(0))
    assert len(copies) == 8 and all(torch.equal(a, b) for a, b in zip(copies, again))
    for i, c in enumerate(copies):
        demo = paths[i // 4]
        start = len(demo) - len(c)
        assert 0 <= start < 0.8 * len(demo) and len(c) > 0.2 * len(demo)
        offset = c - demo[start:]  # (T − i₀, 2)
        assert offset[0].norm() > 1e-3  # displaced where the copy starts
        k = torch.arange(len(c), dtype=c.dtype)[:, None]
        torch.testing.assert_close(offset, torch.exp(-k / (0.1 * len(demo))) * offset[0])  # exponentially back
    assert len({len(c) for c in copies}) > 1  # the phases differ
    with pytest.raises(ValueError, match="decay > 0"):
        detour_copies(paths, 1, 0.1, 0.0, torch.Generator())


def test_copies_enter_the_policy_cache_key_only_when_used(tmp_path):
    """Without copies the key is the one policies had before copies existed; an unused σ changes nothing."""
    from casf.bench.lasa import lasa_config

    shape, config = load_lasa("Line"), lasa_config(LasaProtocol(ensemble=1))  # the single policy of 2,000 steps
    plain = policy_cache_path(shape, LasaProtocol(detour_copies=0), config, tmp_path)
    assert plain.parent.name == "Line-f8c5ab4e10a5"  # the key of the policies cached before any copies
    assert plain == policy_cache_path(shape, LasaProtocol(detour_copies=0, start_sigma=0.5, detour_sigma=0.5, detour_decay=0.3),
                                      config, tmp_path)
    starts = policy_cache_path(shape, LasaProtocol(detour_copies=0, start_copies=8), config, tmp_path)
    starts_sigma = policy_cache_path(shape, LasaProtocol(detour_copies=0, start_copies=8, start_sigma=0.3), config, tmp_path)
    detour = policy_cache_path(shape, LasaProtocol(), config, tmp_path)  # the default: 8 detour copies
    detour_decay = policy_cache_path(shape, LasaProtocol(detour_decay=0.2), config, tmp_path)
    both = policy_cache_path(shape, LasaProtocol(start_copies=8), config, tmp_path)
    assert len({plain, starts, starts_sigma, detour, detour_decay, both}) == 6  # every used setting its own key


def test_the_actions_executed_per_plan_share_one_cached_policy(tmp_path):
    """T_a is how a policy runs, not how it trains: one cache entry, loaded to execute the T_a asked for."""
    from casf.bench.lasa import lasa_config, trained_policy

    shape, protocol = load_lasa("Line"), LasaProtocol(detour_copies=0)
    tiny = dict(steps=3, hidden=16, depth=1, time_embed=8, warmup_steps=1, batch_size=8)
    eight, thirteen = lasa_config(protocol, **tiny), lasa_config(protocol, action_horizon=13, **tiny)
    key = policy_cache_path(shape, protocol, eight, tmp_path)
    assert key == policy_cache_path(shape, protocol, thirteen, tmp_path)
    assert key != policy_cache_path(shape, protocol, lasa_config(protocol, **{**tiny, "steps": 4}), tmp_path)  # training does
    trained = trained_policy(shape, protocol, thirteen, tmp_path, progress=False)  # trains and caches
    loaded = trained_policy(shape, protocol, eight, tmp_path, progress=False)  # the same file, run with T_a = 8
    assert (trained.config.action_horizon, loaded.config.action_horizon) == (13, 8)
    torch.testing.assert_close(dict(loaded.state_dict()), dict(trained.state_dict()))
    obs, start = torch.zeros(1, 2, 4), shape.demos[0][:1].float()
    assert len(list(loaded.stream(obs, start))) == 8 and len(list(trained.stream(obs, start))) == 13


def test_per_shape_tuning_never_picks_a_violating_setting():
    grid = TUNING_GRIDS["cbf"]
    outcomes = {g["gamma"]: (mfd, mpd) for g, mfd, mpd in zip(grid, (0.1, 0.2, 0.3, 0.4, 0.5, 0.6), (0.01, 0.0, 0.0, 0.02, 0.0, 0.0))}
    params, metrics = _tune("cbf", lambda p: {"masked_frechet": outcomes[p["gamma"]][0], "mpd": outcomes[p["gamma"]][1]})
    assert params == {"gamma": 1.0} and metrics["mpd"] == 0.0  # 0.5 has the lowest mFD but penetrates
    params, _ = _tune("cbf", lambda p: {"masked_frechet": 0.1, "mpd": 0.01 * p["gamma"]})  # nothing safe: least penetration
    assert params == {"gamma": 0.5}


def test_bad_protocol_values_are_errors():
    with pytest.raises(ValueError, match="placement must be one of"):
        LasaProtocol(placement="random")
    with pytest.raises(ValueError, match="starts must be >= 1, got 0"):
        LasaProtocol(starts=0)
    with pytest.raises(ValueError, match="LASA side must be one of \\('flow', 'plan'\\), got 'left'"):
        LasaProtocol(side="left")
    for bad in (0.5, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="restore_speed must be a finite factor >= 1"):
            LasaProtocol(restore_speed=bad)
    for bad in ((), (0, 0), (-1, 2)):
        with pytest.raises(ValueError, match="train_demos must name distinct demonstrations"):
            LasaProtocol(train_demos=bad)
    with pytest.raises(ValueError, match="test_demo 2 is one of the training demonstrations"):
        LasaProtocol(test_demo=2)
    with pytest.raises(ValueError, match="train_demos must name distinct"):  # a validation fold that leaves none to train on
        validation_fold(LasaProtocol(train_demos=(3,)), 3)


def test_the_geometry_floor_presses_a_path_onto_the_boundary_and_keeps_the_rest():
    """A straight path through a circle: the points inside land on it (exact clearance 0), the others stay; its
    masked F.D. against the straight path is what going round a semicircle of radius 0.3 costs at the least."""
    from casf.bench.lasa import clearance_function, pressed_onto_boundary
    from casf.eval.metrics import masked_frechet
    from casf.fields import Sphere

    obstacles = [Sphere([0.0, 0.01], 0.3), Sphere([0.2, 0.05], 0.2)]  # overlapping: pressed out of the union
    line = np.stack([np.linspace(-1.0, 1.0, 401), np.zeros(401)], -1)
    pressed = pressed_onto_boundary(line, obstacles)
    clearance = clearance_function(obstacles)
    inside = clearance(line) < 0
    assert inside.sum() > 100 and np.allclose(pressed[~inside], line[~inside])
    assert np.abs(clearance(pressed)[inside]).max() < 1e-9  # on the union's boundary, not inside either circle
    floor = masked_frechet(pressed, line, clearance)
    assert 0.05 < floor < masked_frechet(line + np.array([0.0, 0.35]), line, clearance)  # below a path lifted clear of it


def test_an_ensemble_of_lasa_policies_trains_one_cached_policy_per_seed(tmp_path):
    """--ensemble N: seeds seed … seed + N − 1, each cached where the single policy of that seed is."""
    from dataclasses import replace

    from casf.bench.lasa import lasa_config, shape_policy, trained_policy
    from casf.policy import PolicyEnsemble

    shape = load_lasa("Line")
    tiny = dict(steps=3, hidden=16, depth=1, time_embed=8, warmup_steps=1, batch_size=8, seed=4)
    protocol, config = LasaProtocol(detour_copies=0, ensemble=2), lasa_config(LasaProtocol(detour_copies=0), **tiny)
    ensemble = shape_policy(shape, protocol, config, tmp_path, progress=False)
    assert isinstance(ensemble, PolicyEnsemble) and [m.config.seed for m in ensemble.members] == [4, 5]
    for member in ensemble.members:
        single = trained_policy(shape, replace(protocol, ensemble=1), member.config, tmp_path, progress=False)  # from the cache
        assert policy_cache_path(shape, protocol, member.config, tmp_path).is_file()
        torch.testing.assert_close(dict(single.state_dict()), dict(member.state_dict()))
    assert shape_policy(shape, replace(protocol, ensemble=1), config, tmp_path, progress=False).config.seed == 4
    with pytest.raises(ValueError, match="ensemble must be >= 1, got 0"):
        LasaProtocol(ensemble=0)


class _Halving(ConstraintHandler):
    """Executes half the commanded velocity: the executed and the commanded motion differ by 2x."""

    def __init__(self):
        super().__init__(None)

    def _shape(self, x, v):
        return 0.5 * v


class _ConstantField(FlowController):
    """v(a, t | h) = c everywhere; records the observations it is given."""

    def __init__(self, c):
        super().__init__(SFPConfig(obs_dim=4, action_dim=2, obs_horizon=2, pred_horizon=16, action_horizon=8))
        self.c, self.seen = torch.tensor(c), []

    def plan_velocity(self, obs):
        return lambda a, t: self.c.expand_as(a)

    def act(self, observation, start, handler=None):
        self.seen.append(observation.clone())
        return super().act(observation, start, handler)


@pytest.mark.parametrize("blend", [0.0, 0.5, 1.0])
def test_the_observed_velocity_blends_the_commanded_one_in(blend):
    """ẋ_obs = (1 − λ)(x − x_prev)/dt + λ v/((T_p − 1) dt): under a handler that halves v, the observed speed is
    (1 − λ) 0.5 + λ times the commanded one from the second step on; λ = 0 is the executed difference alone."""
    from casf.bench.lasa import rollout

    policy, dt = _ConstantField([1.5, -0.6]), 0.1
    starts = torch.tensor([[0.0, 0.0], [0.3, -0.2]])
    path = rollout(policy, _Halving(), starts, dt, 12, torch.tensor([9.0, 9.0]), 0.01, commanded=blend)
    commanded = policy.c / ((policy.config.pred_horizon - 1) * dt)
    torch.testing.assert_close(path[1] - path[0], 0.5 * commanded.expand(2, 2) * dt)  # the handler halves every step
    seen = torch.stack(policy.seen)  # (steps, S, 4)
    torch.testing.assert_close(seen[..., :2], path[:-1])
    assert bool((seen[0, :, 2:] == 0).all())  # the first step: nothing executed, nothing commanded yet
    torch.testing.assert_close(seen[1:, :, 2:], ((1.0 - blend) * 0.5 + blend) * commanded.expand(11, 2, 2))


def test_the_commanded_velocity_is_a_rollout_setting_not_a_policy_one(tmp_path):
    from casf.bench.lasa import lasa_config

    shape, config = load_lasa("Line"), lasa_config()
    assert policy_cache_path(shape, LasaProtocol(), config, tmp_path) == policy_cache_path(
        shape, LasaProtocol(commanded_velocity=0.5), config, tmp_path)
    with pytest.raises(ValueError, match=r"commanded_velocity must be in \[0, 1\], got 1.5"):
        LasaProtocol(commanded_velocity=1.5)
    # (x alone: no ẋ to blend)
    assert LasaProtocol().commanded_velocity == 1.0 and LasaProtocol(observation="position").commanded_velocity == 1.0


def test_barrier_grids_vary_alpha0_at_the_rule():
    for method in ("casf-barrier", "casf-directional"):
        grid = TUNING_GRIDS[method]
        assert len(grid) == 6 and METHOD_PARAMS[method] in grid  # the rule is one of the settings tuned over
        assert all({**g, "alpha": METHOD_PARAMS[method]["alpha"]} == METHOD_PARAMS[method] for g in grid)
        assert len({g["alpha"] for g in grid}) == 6


def test_an_ensemble_splits_one_policys_training():
    from casf.bench.lasa import ENSEMBLE_STEPS, SINGLE_POLICY_STEPS, lasa_config
    from casf.cli import build_parser
    from casf.cli.lasa import lasa_setup as _lasa_setup

    assert LasaProtocol().ensemble == 3 and lasa_config().steps == 700 == ENSEMBLE_STEPS // 3
    assert lasa_config(LasaProtocol(ensemble=1)).steps == SINGLE_POLICY_STEPS  # the single policy of earlier tables
    assert lasa_config(LasaProtocol(ensemble=4)).steps == 525 and lasa_config(LasaProtocol(ensemble=2), steps=9).steps == 9
    setup = lambda *a: _lasa_setup(build_parser().parse_args(["bench", "lasa", *a]))[:2]  # noqa: E731
    settings = (setup(), setup("--ensemble", "1"), setup("--quick"), setup("--quick", "--ensemble", "2"))
    assert [(p.ensemble, c.steps) for p, c in settings] == [(3, 700), (1, 2000), (1, 300), (2, 300)]


def test_observing_the_start_detours_every_path_and_keeps_its_start():
    """position-velocity-start: the detour copies are made of the start copies too, each observing the start of the
    path it left; without the start observed only the demonstrations are detoured (the paths of before)."""
    from casf.bench.lasa import observe_path, training_paths

    shape = load_lasa("Sshape")
    seen = LasaProtocol(train_demos=(0, 1), observation="position-velocity-start", start_copies=2, detour_copies=3)
    paths, starts = training_paths(shape, seen, 0)
    bases = 2 + 2 * 2
    assert len(paths) == len(starts) == bases + 3 * bases
    for j in range(bases, len(paths)):  # a detour copy comes back to its base path, whose start it keeps
        base = paths[(j - bases) // 3]
        assert torch.equal(starts[j], base[0])
        offset = paths[j] - base[len(base) - len(paths[j]):]
        k = torch.arange(len(offset), dtype=offset.dtype)[:, None]
        torch.testing.assert_close(offset, torch.exp(-k / (0.1 * len(base))) * offset[0])
    obs = observe_path(paths[-1], shape.dt, seen.observation, starts[-1])  # (T, 6)
    assert obs.shape == (len(paths[-1]), 6) and bool((obs[:, 4:] == starts[-1].float()).all())
    torch.testing.assert_close(obs[:, :4], observe_path(paths[-1], shape.dt, "position-velocity"))
    unseen, _ = training_paths(shape, LasaProtocol(train_demos=(0, 1), start_copies=2, detour_copies=3), 0)
    assert len(unseen) == bases + 3 * 2 and all(torch.equal(a, b) for a, b in zip(unseen, paths[:bases]))
    with pytest.raises(ValueError, match="needs start_copies >= 1"):
        LasaProtocol(observation="position-velocity-start")


def test_a_rollout_observes_its_own_start():
    from casf.bench.lasa import rollout

    policy = _ConstantField([1.5, -0.6])
    policy.config = SFPConfig(obs_dim=6, action_dim=2, obs_horizon=2, pred_horizon=16, action_horizon=8)
    starts = torch.tensor([[0.0, 0.0], [0.3, -0.2]])
    path = rollout(policy, None, starts, 0.1, 5, torch.tensor([9.0, 9.0]), 0.01, "position-velocity-start", commanded=1.0)
    seen = torch.stack(policy.seen)  # (steps, S, 6)
    torch.testing.assert_close(seen[..., :2], path[:-1])
    assert bool((seen[..., 4:] == starts).all())


def test_the_command_line_offers_every_observation():
    from casf.bench.lasa import OBSERVATIONS, lasa_config
    from casf.cli import build_parser

    (action,) = [a for a in build_parser()._subparsers._group_actions[0].choices["bench"]._subparsers._group_actions[0]
                 .choices["lasa"]._actions if a.dest == "observation"]
    assert tuple(action.choices) == OBSERVATIONS
    assert [lasa_config(LasaProtocol(observation=o, start_copies=1)).obs_dim for o in OBSERVATIONS] == [4, 2, 6]


@pytest.mark.parametrize("observation", ["position-velocity", "position", "position-velocity-start"])
def test_the_shape_figure_draws_the_field_of_every_observation(tmp_path, observation):
    from casf.bench.lasa import lasa_config, run_shape
    from casf.plots.lasa_figure import plot_lasa_shape

    protocol = LasaProtocol(observation=observation, start_copies=1, detour_copies=1, starts=2, ensemble=1, budget_factor=0.2)
    tiny = dict(steps=3, hidden=16, depth=1, time_embed=8, warmup_steps=1, batch_size=8)
    run = run_shape("Line", ["none", "casf-barrier"], protocol, lasa_config(protocol, **tiny), tmp_path, progress=False)
    assert run.observation == observation and torch.equal(run.starts[0], load_lasa("Line").demos[6][0].float())
    assert plot_lasa_shape(run, tmp_path / "line.png", resolution=6).stat().st_size > 0


def test_the_shape_figure_reads_alone(tmp_path, monkeypatch):
    """Every method's panel title clear of its neighbours' (two lines: the method, then its numbers), and a key whose
    every entry is drawn in a colour the dark end of the correction's colour map does not hide."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    import casf.plots.lasa_figure as figure
    from casf.bench.lasa import lasa_config, run_shape
    from casf.methods import METHODS

    drawn, save = [], figure.save_figure
    monkeypatch.setattr(figure, "save_figure", lambda fig, out, dpi: drawn.append(fig) or save(fig, out, dpi))
    protocol = LasaProtocol(detour_copies=1, starts=2, ensemble=1, budget_factor=0.2)
    tiny = dict(steps=3, hidden=16, depth=1, time_embed=8, warmup_steps=1, batch_size=8)
    figure.plot_lasa_shape(run_shape("Line", METHODS, protocol, lasa_config(protocol, **tiny), tmp_path, progress=False),
                           tmp_path / "line.png", resolution=6)
    (fig,) = drawn
    canvas = FigureCanvasAgg(fig)  # (save_figure closed the figure: laid out again on a canvas of its own)
    canvas.draw()
    renderer = canvas.get_renderer()
    titles = [ax.title.get_window_extent(renderer) for ax in fig.axes if ax.get_title()]
    assert len(titles) == len(METHODS)
    assert not any(a.overlaps(b) for i, a in enumerate(titles) for b in titles[i + 1:])
    (key,) = fig.legends
    assert "held-out test demo" in [t.get_text() for t in key.get_texts()]
    colours = [h.get_color() for h in key.legend_handles if hasattr(h, "get_color")]
    assert "k" not in colours and "black" not in colours


@pytest.mark.parametrize("setting", [{"restore_speed": 2.0}, {"side": "plan"}])
@pytest.mark.parametrize("tuning", ["train", "per-shape"])
def test_the_barrier_settings_reach_the_barrier_methods_and_no_other(tmp_path, tuning, setting, monkeypatch):
    """--restore-speed C, --side plan: every barrier handler is built with the setting (and its row says so), others without."""
    import casf.bench.lasa as lasa
    from casf.methods import make_handler

    built = []

    def recorded(method, obstacles, **params):
        built.append((method, params))
        return make_handler(method, obstacles, **params)

    monkeypatch.setattr(lasa, "make_handler", recorded)

    ((key, value),) = setting.items()
    protocol = LasaProtocol(**setting, detour_copies=1, starts=1, ensemble=1, budget_factor=0.1, tuning=tuning)
    tiny = dict(steps=3, hidden=16, depth=1, time_embed=8, warmup_steps=1, batch_size=8)
    run = lasa.run_shape("Line", ["cbf", "casf-barrier", "casf-directional"], protocol, lasa.lasa_config(protocol, **tiny),
                         tmp_path, progress=False)
    assert {m for m, _ in built} == {"cbf", "casf-barrier", "casf-directional"}
    assert all((p.get(key) == value) == (m != "cbf") for m, p in built)
    assert [r["params"].get(key) for r in run.rows] == [None, value, value]


def test_tracking_references_move_the_training_demonstrations_to_the_start():
    """Demonstrations that differ by a bump between fixed ends, the held-out one demonstration 1 moved to a new start:
    the oracle finds it (Fréchet 0), the mean is off by the mean bump's difference, and a second start adds its offset."""
    from casf.bench.lasa import TABLE_METRICS, format_table, tracking_references
    from casf.data.lasa import LasaShape, linear_fade

    s = torch.linspace(0.0, 1.0, 101, dtype=torch.float64)[:, None]
    line = torch.cat([s - 1.0, torch.zeros_like(s)], -1)  # (−1, 0) → (0, 0)
    bump = torch.cat([torch.zeros_like(s), torch.sin(torch.pi * s)], -1)  # 0 at both ends
    demos = [line + a * bump for a in (0.0, 0.2, 0.5)]
    start = torch.tensor([-1.3, 0.0], dtype=torch.float64)  # along the line: the bumps stay perpendicular to it
    held_out = demos[1] + linear_fade(101) * (start - demos[1][0])
    assert torch.equal(held_out[0], start) and torch.equal(held_out[-1], demos[1][-1])  # moved start, the same goal
    shape = LasaShape("toy", [*demos, held_out], 0.1, np.zeros(2), np.ones(2))
    every = tracking_references(shape, LasaProtocol(train_demos=(0, 1, 2), test_demo=3), start[None])
    assert every["tracking_reference_best"] < 1e-9  # the oracle picks demonstration 1
    assert every["tracking_reference_mean"] == pytest.approx(0.7 / 3 - 0.2, abs=1e-3)  # the mean bump against 0.2
    without = tracking_references(shape, LasaProtocol(train_demos=(0, 2), test_demo=3), start[None])
    assert without["tracking_reference_best"] == pytest.approx(0.2, abs=1e-3)  # the nearest bump, 0, is 0.2 away
    assert without["tracking_reference_mean"] == pytest.approx(0.05, abs=1e-3)  # (0 + 0.5) / 2 against 0.2
    starts = torch.stack([start, start + torch.tensor([0.0, 0.1], dtype=torch.float64)])
    two = tracking_references(shape, LasaProtocol(train_demos=(0, 1, 2), test_demo=3), starts)
    assert two["tracking_reference_best_first_start"] == every["tracking_reference_best"]
    assert two["tracking_reference_best"] == pytest.approx(0.05, abs=1e-3)  # (0 + 0.1) / 2: the second start's offset
    rows = [{"task": "toy", "method": m, **{k: 0.0 for k, _ in TABLE_METRICS}, "masked_frechet_floor": 0.0, **two}
            for m in ("none", "casf-barrier")]
    table = format_table(rows)
    assert "(best demo, oracle)" in table and "(demos' mean)" in table and "(geometry floor)" in table
    uneven = LasaShape("toy", [*demos[:2], demos[2][::2], held_out], 0.1, np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match=r"toy: tracking references need training demonstrations of one length, got \[51, 101\]"):
        tracking_references(uneven, LasaProtocol(train_demos=(0, 1, 2), test_demo=3), start[None])


def test_the_sweep_scores_validation_folds_from_their_held_out_starts(monkeypatch, tmp_path):
    """lasa-sweep --folds 5,4: each fold's policy trains without its demonstration and is rolled out from that
    demonstration's start and perturbations, the obstacle on its path; without folds, the test fold's policy from the
    training demonstrations' starts. The chosen setting is the feasible one of the lowest score; a fold outside the
    training demonstrations is refused before anything trains."""
    import casf.bench.lasa as lasa
    import casf.bench.lasa_sweep as lasa_sweep
    from casf.bench.lasa import clearance_function, lasa_config
    from casf.eval.metrics import arc_length_resample
    from casf.methods import make_handler

    # the protocols policies were asked for; per handler its obstacles' clearance at the held-out path's midpoint and
    # its parameters; per rollout its starts
    trained, seen, built, starts = [], [], [], []
    centre = {}

    def policy(shape, protocol, config, cache, progress):
        trained.append(protocol)
        centre["now"] = arc_length_resample(shape.demos[protocol.test_demo].numpy(), 201)[100][None]
        return _ConstantField([0.4, 0.4])

    def handler(method, obstacles, **params):
        seen.append(float(clearance_function(obstacles)(centre["now"])[0]))
        built.append(params)
        return make_handler(method, obstacles, **params)

    def rollout(policy, handler, s, *args, real=lasa.rollout):
        starts.append(s.clone())
        return real(policy, handler, s, *args)

    monkeypatch.setattr(lasa_sweep, "shape_policy", policy)
    monkeypatch.setattr(lasa_sweep, "make_handler", handler)
    monkeypatch.setattr(lasa, "rollout", rollout)

    protocol, shape = LasaProtocol(starts=3, budget_factor=0.05), load_lasa("Line")
    config = lasa_config(protocol)
    rows, chosen = lasa_sweep.sweep(["Line"], ["cbf"], protocol, config, tmp_path, progress=False, log=lambda _: None, folds=[5, 4])
    assert [(p.train_demos, p.test_demo) for p in trained] == [((0, 1, 2, 3, 4), 5), ((0, 1, 2, 3, 5), 4)]
    per_fold = 1 + len(lasa_sweep.candidates()["cbf"])  # the unshaped rollouts, then every candidate's
    assert len(starts) == 2 * per_fold and seen == pytest.approx([-protocol.obstacle_radius] * (2 * (per_fold - 1)))
    for i, fold in enumerate([5, 4]):
        expected = perturbed_starts(shape, lasa_sweep.validation_fold(protocol, fold), config.seed)
        assert torch.equal(expected[0], shape.demos[fold][0].float())
        assert all(torch.equal(s, expected) for s in starts[i * per_fold:(i + 1) * per_fold])
    best = min([r for r in rows if r["feasible"]] or rows, key=lambda r: r["masked_frechet"])
    assert len(rows) == per_fold - 1 and chosen == {"cbf": best["params"]}

    trained.clear()
    starts.clear()
    lasa_sweep.sweep(["Line"], ["cbf"], protocol, config, tmp_path, progress=False, log=lambda _: None)
    assert trained == [protocol]
    assert torch.equal(starts[0], torch.stack([shape.demos[i][0] for i in protocol.train_demos]).float())
    with pytest.raises(ValueError, match=r"a validation fold must be one of the training demonstrations \(0, 1, 2, 3, 4, 5\), got 6"):
        lasa_sweep.sweep(["Line"], ["cbf"], protocol, config, tmp_path, folds=[5, 6])
    assert len(trained) == 1  # refused before the first fold trained

    # a candidate runs with the rule's other settings, as the benchmark runs it: the barrier keeps its float32 margin
    # and the protocol's side
    built.clear()
    monkeypatch.setattr(lasa_sweep, "candidates", lambda: {"casf-barrier": [{"kappa": 20.0, "alpha": 0.2, "beta": 0.0}]})
    lasa_sweep.sweep(["Line"], ["casf-barrier"], protocol, config, tmp_path, progress=False, log=lambda _: None, folds=[5])
    assert built == [{"kappa": 20.0, "alpha": 0.2, "beta": 0.0, "margin": METHOD_PARAMS["casf-barrier"]["margin"], "side": "plan"}]
