"""Streaming flow policy: flows against closed forms, training, streaming inference, checkpoints, DDP."""

import json
import math
import os
import re
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

import casf
from casf import ConstraintHandler
from casf.data import make_windows
from casf.integrators import integrate
from casf.policy import SFPConfig, StreamingFlowPolicy, first_order_hold, load_policy, save_policy, stabilising_flow_sample, train_policy

F64 = torch.float64


def line_demos(n: int = 2, length: int = 30):
    """Demonstrations along straight lines y = c, x from 0 to 1 at constant speed; obs = position."""
    x = torch.linspace(0, 1, length)
    demos = [torch.stack([x, torch.full_like(x, 0.2 * i)], -1) for i in range(n)]
    return demos, demos


def tiny_config(**overrides) -> SFPConfig:
    base = dict(obs_dim=2, action_dim=2, obs_horizon=2, pred_horizon=6, action_horizon=3, hidden=64, depth=2, time_embed=16,
                steps=150, batch_size=64, lr=3e-3, warmup_steps=10, seed=0)
    return SFPConfig(**{**base, **overrides})


def trained(config: SFPConfig, out=None, resume=False, stop_after=None):
    obs, actions = line_demos()
    policy = StreamingFlowPolicy(config)
    policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
    data = make_windows(obs, actions, config.obs_horizon, config.pred_horizon)
    return policy, train_policy(policy, data, out, resume=resume, progress=False, stop_after=stop_after)


def test_first_order_hold_interpolates_and_differentiates():
    chunk = torch.tensor([[[0.0, 0.0], [1.0, 2.0], [1.0, 4.0]]], dtype=F64)  # segments at t = 0, 0.5, 1
    xi, xi_dot = first_order_hold(chunk.expand(3, -1, -1), torch.tensor([0.0, 0.25, 0.75], dtype=F64))
    assert torch.allclose(xi, torch.tensor([[0.0, 0.0], [0.5, 1.0], [1.0, 3.0]], dtype=F64))
    assert torch.allclose(xi_dot, torch.tensor([[2.0, 4.0], [2.0, 4.0], [0.0, 4.0]], dtype=F64))
    xi1, _ = first_order_hold(chunk, torch.tensor([1.0], dtype=F64))
    assert torch.allclose(xi1, chunk[:, -1])


def test_stabilising_flow_target_is_the_conditional_field_and_its_solution_contracts():
    g = torch.Generator().manual_seed(0)
    chunk = torch.randn(64, 5, 3, generator=g, dtype=F64)
    t = torch.rand(64, generator=g, dtype=F64)
    noise = torch.randn(64, 3, generator=g, dtype=F64)
    a, u = stabilising_flow_sample(chunk, t, noise, gain=2.0, sigma0=0.3)
    xi, xi_dot = first_order_hold(chunk, t)
    assert torch.allclose(u, xi_dot - 2.0 * (a - xi))  # u = v_ξ(a, t)
    assert torch.allclose(a - xi, 0.3 * torch.exp(-2.0 * t)[:, None] * noise)  # a(t) − ξ(t) = (a0 − ξ0) e^{−kt}


def test_constant_field_integrates_exactly_with_every_method():
    a0 = torch.tensor([[1.0, -2.0]], dtype=F64)
    for method in ("euler", "rk2", "rk4"):
        states = list(integrate(lambda a, t: torch.tensor([[0.5, 3.0]], dtype=F64), a0, 0.0, 2.0, 7, method))
        assert len(states) == 7 and torch.allclose(states[-1], a0 + 2.0 * torch.tensor([[0.5, 3.0]], dtype=F64))
    rk4 = list(integrate(lambda a, t: -a, a0, 0.0, 1.0, 20, "rk4"))[-1]
    assert torch.allclose(rk4, a0 * torch.exp(torch.tensor(-1.0, dtype=F64)), atol=1e-7)


def test_loss_decreases_on_a_two_demo_toy():
    _, result = trained(tiny_config(steps=200))
    first, last = sum(result.losses[:20]) / 20, sum(result.losses[-20:]) / 20
    assert last < 0.3 * first, (first, last)


def test_gain_pulls_perturbed_states_back_to_the_demonstration():
    """Trained on lines y = 0 and y = 0.2, started 0.01 off a line: k = 4 closes the gap as e^{−kt}, k = 0 keeps it.

    The offset is 1/3 of σ0 in normalised units (inside the training tube): e^{−4} · 0.01 = 1.8e−4 at t = 1.
    """
    gaps = {}
    for gain in (0.0, 4.0):
        policy = trained(tiny_config(steps=400, gain=gain, sigma0=0.3, pred_horizon=11, action_horizon=10))[1].policy
        obs = torch.tensor([[[0.30, 0.0], [0.33, 0.0]]])  # on y = 0, moving along it
        start = torch.tensor([[0.33, 0.01]])  # pushed 0.01 off the demonstration
        end = policy.predict(obs, start)[:, -1]
        gaps[gain] = abs(float(end[0, 1]))
    assert gaps[4.0] < 0.1 * 0.01 and gaps[0.0] > 0.8 * 0.01, gaps


def test_displaced_observations_teach_the_policy_to_return_to_its_demonstration():
    """Pushed 0.05 off the line y = 0 — the observed positions too, as after a detour — the policy trained with
    displaced observations returns within one chunk; the one trained without them stays halfway off (it reads the
    displaced history as partly its own demonstration)."""
    gaps = {}
    for displaced in ((), (0, 1)):
        config = tiny_config(steps=600, gain=3.0, sigma0=0.4, pred_horizon=11, action_horizon=10, displaced_obs=displaced)
        policy = trained(config)[1].policy
        obs = torch.tensor([[[0.30, 0.05], [0.33, 0.05]]])  # the robot's own history, off the line
        end = policy.predict(obs, obs[:, -1])[:, -1]
        gaps[displaced] = abs(float(end[0, 1]))
    assert gaps[(0, 1)] < 0.1 * 0.05 and gaps[()] > 0.3 * 0.05, gaps  # measured 0.0007 vs 0.023
    with pytest.raises(ValueError, match="displaced_obs must name 2 distinct observation features"):
        tiny_config(displaced_obs=(0,))


def test_detour_copies_teach_the_policy_to_return_to_its_demonstration():
    """The same push as above, the history consistent with it: trained also on detour copies of the two lines
    (each displaced N(0, 0.05²) at a random phase, the offset decaying with a tenth of the line's length), the
    policy is back on y = 0 within one chunk; without them it stays halfway off."""
    from casf.data.lasa import detour_copies

    gaps = {}
    for copies in (0, 8):
        demos, _ = line_demos()
        paths = demos + detour_copies(demos, copies, 0.05, 0.1, torch.Generator().manual_seed(0))
        config = tiny_config(steps=600, gain=3.0, sigma0=0.4, pred_horizon=11, action_horizon=10)
        policy = StreamingFlowPolicy(config)
        policy.fit_normalizers(torch.cat(paths), torch.cat(paths))
        train_policy(policy, make_windows(paths, paths, config.obs_horizon, config.pred_horizon), progress=False)
        obs = torch.tensor([[[0.30, 0.05], [0.33, 0.05]]])  # pushed 0.05 off y = 0, and so observed
        gaps[copies] = abs(float(policy.predict(obs, obs[:, -1])[0, -1, 1]))
    assert gaps[8] < 0.1 * 0.05 and gaps[0] > 0.3 * 0.05, gaps  # measured 0.0010 vs 0.023


def test_streaming_yields_the_batch_actions_and_act_replans_every_horizon():
    policy = trained(tiny_config())[1].policy
    obs, start = torch.tensor([[[0.1, 0.0], [0.13, 0.0]]]), torch.tensor([[0.13, 0.0]])
    batch = policy.predict(obs, start)
    streamed = list(policy.stream(obs, start))
    assert batch.shape == (1, 3, 2) and torch.equal(torch.stack(streamed, 1), batch)
    policy.reset()
    first = policy.act(obs[:, 0], start)  # history = two copies of obs[:, 0]
    plan = policy.predict(obs[:, [0, 0]], start)  # (1, T_a, 2)
    assert torch.equal(first, plan[:, 0])
    horizon = policy.config.action_horizon
    moved = start + 0.05  # the measured action the next plan starts from
    rest = [policy.act(obs[:, 1], moved) for _ in range(horizon)]  # T_a − 1 more of the first plan, then a new one
    assert all(torch.equal(a, plan[:, i]) for i, a in zip(range(1, horizon), rest[:-1]))
    history = obs[:, [1, 1]]  # the T_o = 2 observations recorded last
    assert torch.equal(rest[-1], policy.predict(history, moved)[:, 0]) and not torch.equal(rest[-1], first)


def test_a_plan_encodes_its_history_once_and_streams_the_plain_euler_integration():
    """The encoder runs once per plan; the actions are those of Euler steps on velocity() (to rounding: h is a tensor there)."""
    policy = trained(tiny_config(steps=20, steps_per_action=3, integrator="euler"))[1].policy
    obs, start = torch.tensor([[[0.1, 0.0], [0.13, 0.0]]]), torch.tensor([[0.13, 0.0]])
    calls = []
    policy.net.encoder.register_forward_hook(lambda *_: calls.append(1))
    streamed = policy.predict(obs, start)
    assert len(calls) == 1
    c = policy.config
    obs_n, dt = policy.obs_normalizer.normalize(obs), 1.0 / ((c.pred_horizon - 1) * c.steps_per_action)
    a, t, expected = start, torch.zeros(1), []
    for _ in range(c.action_horizon):
        for _ in range(c.steps_per_action):
            a, t = a + dt * policy.velocity(a, t, obs_n), t + dt
        expected.append(a)
    torch.testing.assert_close(streamed, torch.stack(expected, 1), rtol=1e-6, atol=1e-7)


def test_shaping_hook_is_called_on_every_integration_step():
    policy = trained(tiny_config(steps=20))[1].policy

    class Counting(ConstraintHandler):
        calls = 0

        def _shape(self, x, v):
            Counting.calls += 1
            return 0.5 * v

    handler = Counting()
    obs, start = torch.zeros(4, 2, 2), torch.zeros(4, 2)
    for method, evaluations in (("euler", 1), ("rk4", 4)):
        Counting.calls = 0
        policy.config.integrator, policy.config.steps_per_action = method, 3
        list(policy.stream(obs, start, handler))
        assert Counting.calls == 3 * 3 * evaluations


class Stalling(ConstraintHandler):
    """Grants a tenth of what is left per sub-step, counting its calls."""

    calls = 0

    def _shape(self, x, v):
        return v

    def euler_step(self, x, v, dt, deadline=None):
        Stalling.calls += 1
        h = 0.1 * torch.as_tensor(dt, dtype=x.dtype).expand(x.shape[:-1])
        return x + h[..., None] * v, h


def test_the_substep_budget_bounds_the_calls_of_a_stalling_handler():
    """A handler that grants a tenth of what is left per sub-step: max_substeps calls per integration step, no more."""
    policy = trained(tiny_config(steps=20))[1].policy
    obs, start = torch.zeros(2, 2, 2), torch.zeros(2, 2)
    policy.config.integrator, policy.config.steps_per_action = "euler", 1
    for budget in (1, 3):
        Stalling.calls = 0
        policy.max_substeps = budget
        list(policy.stream(obs, start, Stalling(), horizon=2))
        assert Stalling.calls == 2 * budget


def test_a_wall_clock_deadline_starts_no_pass_that_would_end_after_it():
    """A clock that ticks 1 per reading: each pass takes 1, so with the deadline 3.5 after the start the passes
    end at 1 and 3 and the one that would end at 5 is not started (the rest of dt is held)."""
    from casf.integrators import handler_euler

    ticks = iter(range(100))
    a = torch.zeros(2, 2, dtype=F64)
    Stalling.calls = 0
    out = handler_euler(lambda x, t: torch.ones_like(x), Stalling(), a, 0.0, 1.0, max_substeps=50, deadline=3.5,
                        clock=lambda: float(next(ticks)))
    assert Stalling.calls == 2 and torch.allclose(out, torch.full_like(a, 0.1 + 0.09))
    Stalling.calls = 0
    handler_euler(lambda x, t: torch.ones_like(x), Stalling(), a, 0.0, 1.0, max_substeps=50, deadline=-1.0)
    assert Stalling.calls == 1  # a deadline already past: one pass, never none
    with pytest.raises(ValueError, match=r"t must be a number or one flow time per sample, shape \(2,\), got \(3,\)"):
        handler_euler(lambda x, t: torch.ones_like(x), Stalling(), a, torch.zeros(3, dtype=F64), 1.0)


def test_the_policys_wall_clock_budget_bounds_its_passes():
    """budget 0 streams exactly what max_substeps = 1 does; an hour's budget exactly what no budget does."""
    policy = trained(tiny_config(steps=20))[1].policy
    obs, start = torch.randn(2, 2, 2, generator=torch.Generator().manual_seed(0)), torch.zeros(2, 2)
    policy.config.integrator, policy.config.steps_per_action = "euler", 1
    policy.max_substeps = 1
    one_pass = policy.predict(obs, start, Stalling(), horizon=3)
    policy.max_substeps, policy.substep_budget = 4, 0.0
    Stalling.calls = 0
    assert torch.equal(policy.predict(obs, start, Stalling(), horizon=3), one_pass) and Stalling.calls == 3
    policy.substep_budget = None
    unbounded = policy.predict(obs, start, Stalling(), horizon=3)
    policy.substep_budget = 3600.0
    assert torch.equal(policy.predict(obs, start, Stalling(), horizon=3), unbounded)
    assert not torch.equal(unbounded, one_pass)


def test_a_held_sample_ends_the_euler_step_at_once_and_a_moving_one_does_not():
    """h = 0 at an unchanged state would repeat exactly: one call per integration step, not max_substeps; with a
    second sample that still moves, the passes go on (and the held one stays put)."""
    policy = trained(tiny_config(steps=20))[1].policy

    class Holding(ConstraintHandler):
        calls = 0
        moving = torch.tensor([False, False])

        def _shape(self, x, v):
            return v

        def euler_step(self, x, v, dt):
            Holding.calls += 1
            step = 0.1 * torch.as_tensor(dt, dtype=x.dtype).expand(x.shape[:-1])
            h = torch.where(Holding.moving, step, torch.zeros(x.shape[:-1], dtype=x.dtype))
            return x + h[..., None] * v, h

    obs, start = torch.zeros(2, 2, 2), torch.zeros(2, 2)
    policy.config.integrator, policy.config.steps_per_action = "euler", 1
    policy.max_substeps = 4
    list(policy.stream(obs, start, Holding(), horizon=2))
    assert Holding.calls == 2
    Holding.calls, Holding.moving = 0, torch.tensor([True, False])
    streamed = policy.predict(obs, start, Holding(), horizon=2)
    assert Holding.calls == 2 * 4 and torch.equal(streamed[1], start[1].expand(2, -1))


def test_a_float32_network_drives_a_float64_integration():
    policy = trained(tiny_config(steps=20))[1].policy.float()
    obs, start = torch.tensor([[[0.1, 0.0], [0.13, 0.0]]], dtype=F64), torch.tensor([[0.13, 0.0]], dtype=F64)
    streamed = policy.predict(obs, start)
    assert streamed.dtype == F64
    assert torch.allclose(streamed, policy.double().predict(obs, start), atol=1e-5)


def test_checkpoint_round_trip_gives_identical_actions(tmp_path):
    policy = trained(tiny_config(steps=30))[1].policy
    path = save_policy(policy, tmp_path / "p.safetensors")
    loaded = load_policy(path)
    obs, start = torch.rand(5, 2, 2), torch.rand(5, 2)
    assert torch.equal(policy.predict(obs, start), loaded.predict(obs, start))
    assert json.loads((tmp_path / "p.json").read_text())["normalizers"]["action_normalizer"]["lo"] == policy.action_normalizer.lo.tolist()


def test_corrupt_checkpoints_give_clear_errors(tmp_path):
    policy = trained(tiny_config(steps=5))[1].policy
    path = save_policy(policy, tmp_path / "p.safetensors")
    meta = json.loads(path.with_suffix(".json").read_text())
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match=r"p\.json is a checkpoint's metadata: give its weights, .*p\.safetensors"):
        load_policy(path.with_suffix(".json"))
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_policy(path)
    path.with_suffix(".json").write_text(json.dumps({**meta, "format": "something-else"}))
    with pytest.raises(ValueError, match="is not a 'casf-streaming-flow-policy' checkpoint"):
        load_policy(path)
    path.with_suffix(".json").write_text(json.dumps({**meta, "config": {**meta["config"], "hidden": 32}}))
    with pytest.raises(ValueError, match="has shape"):
        load_policy(path)
    norms = meta["normalizers"]
    for normalizers, message in (({**norms, "obs_normalizer": {"lo": norms["obs_normalizer"]["lo"]}}, r"obs_normalizer\.hi must be a list"),
                                 (None, r"obs_normalizer\.lo must be a list"),
                                 ({**norms, "action_normalizer": {"lo": ["a", "b"], "hi": [1, 1]}},
                                  r"action_normalizer\.lo must be a list"),
                                 ({**norms, "obs_normalizer": {"lo": norms["obs_normalizer"]["hi"], "hi": norms["obs_normalizer"]["lo"]}},
                                  r"normaliser obs_normalizer has lo\[0\] = .* > hi\[0\]")):  # swapped: would scale by −1e8
        path.with_suffix(".json").write_text(json.dumps({**meta, "normalizers": normalizers}))
        with pytest.raises(ValueError, match=message):
            load_policy(path)
    path.with_suffix(".json").write_text(json.dumps({**meta, "config": {**meta["config"], "time_embed": 3}}))
    with pytest.raises(ValueError, match="time_embed must be even"):
        load_policy(path)
    path.with_suffix(".json").write_text(json.dumps(meta))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_policy(path)


def test_nan_weights_are_refused(tmp_path):
    policy = trained(tiny_config(steps=5))[1].policy
    with torch.no_grad():
        policy.net.inp.weight[0, 0] = float("nan")
    path = save_policy(policy, tmp_path / "p.safetensors")
    with pytest.raises(ValueError, match="'net.inp.weight' has non-finite entries"):
        load_policy(path)


def test_resume_continues_exactly_where_it_stopped(tmp_path):
    straight = trained(tiny_config(steps=40))[1]
    trained(tiny_config(steps=40), tmp_path, stop_after=20)  # interrupted half way
    resumed = trained(tiny_config(steps=40), tmp_path, resume=True)[1]
    assert resumed.losses == pytest.approx(straight.losses, rel=1e-5)
    for a, b in zip(straight.policy.state_dict().values(), resumed.policy.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("bad, message", [
    (dict(pred_horizon=1), "pred_horizon must be an integer >= 2"),
    (dict(action_horizon=8, pred_horizon=8), "action_horizon must be in"),
    (dict(sigma0=0.0), "sigma0 must be a finite number > 0"),
    (dict(integrator="dopri5"), "integrator must be one of"),
    (dict(hidden=0), "hidden must be an integer >= 1"),
    (dict(lr=math.inf), "lr must be a finite number > 0, got inf"),
    (dict(gain=None), "gain must be a finite number >= 0, got None"),
    (dict(obs_dim=True), "obs_dim must be an integer >= 1, got True"),
    (dict(action_horizon=1.5), "action_horizon must be an integer >= 1"),
    (dict(time_embed=3), "time_embed must be even"),
    (dict(displaced_obs=(0, 0)), "2 distinct observation features"),
    (dict(displaced_obs=(0.7, 1.9)), "displaced_obs must be a list of observation indices"),
    (dict(integrator=["euler"]), "integrator must be one of"),
])
def test_config_validation(bad, message):
    with pytest.raises(ValueError, match=message):
        tiny_config(**bad)


def test_bad_batches_and_inputs():
    policy = StreamingFlowPolicy(tiny_config())
    with pytest.raises(ValueError, match=r"batch\['action'\] must have shape \(B, 6, 2\)"):
        policy.loss({"obs": torch.zeros(3, 2, 2), "action": torch.zeros(3, 5, 2)})
    with pytest.raises(ValueError, match="non-finite"):
        policy.loss({"obs": torch.full((3, 2, 2), float("nan")), "action": torch.zeros(3, 6, 2)})
    with pytest.raises(ValueError, match=r"start must have shape \(3, 2\)"):
        policy.stream(torch.zeros(3, 2, 2), torch.zeros(2, 2))


DDP_SCRIPT = """
import sys
import torch
from casf.data import make_windows
from casf.policy import SFPConfig, StreamingFlowPolicy, train_policy
import torch.distributed as dist
x = torch.linspace(0, 1, 20)
demos = [torch.stack([x, torch.full_like(x, 0.2 * i)], -1) for i in range(2)]
config = SFPConfig(obs_dim=2, action_dim=2, pred_horizon=6, action_horizon=3, hidden=32, depth=1, time_embed=16, steps=5, batch_size=16)
policy = StreamingFlowPolicy(config)
policy.fit_normalizers(torch.cat(demos), torch.cat(demos))
data = make_windows(demos, demos, 2, 6)  # 40 windows: one epoch = 40 / (2 ranks x 8) = 2 steps; 5 steps cross epochs
result = train_policy(policy, data, progress=False)
weights = torch.cat([p.detach().flatten() for p in policy.parameters()])
gathered = [torch.zeros_like(weights) for _ in range(dist.get_world_size())]
dist.all_gather(gathered, weights)
assert torch.equal(gathered[0], gathered[1]), "ranks diverged"
sys.stdout.write(f"rank {dist.get_rank()} ok {result.steps}\\n"); sys.stdout.flush()
dist.destroy_process_group()
"""


def test_ddp_two_cpu_processes_on_gloo(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(DDP_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517", str(script)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "rank 0 ok 5" in done.stdout and "rank 1 ok 5" in done.stdout


def test_bench_lasa_quick_end_to_end(tmp_path):
    out = tmp_path / "lasa.json"
    cmd = [sys.executable, "-m", "casf.cli", "bench", "lasa", "--quick", "--cache", str(tmp_path / "cache"), "--json", str(out),
           "--trajectories", str(tmp_path / "t.npz"), "--plots", str(tmp_path / "plots"), "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env={**os.environ, "MPLBACKEND": "Agg"}, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(out.read_text())
    assert {r["method"] for r in report["rows"]} == {"none", "projection", "cbf", "casf", "casf-barrier", "casf-directional"}
    assert report["seed"] == 0 and "torch" in report["environment"] and report["command"].startswith("casf bench lasa")
    root = Path(casf.__file__).resolve().parents[2]
    source = report["environment"]["source"]
    assert re.fullmatch("[0-9a-f]{64}", source["sha256"])  # the code's own digest, checkout or not
    if (root / ".git").exists():  # a checkout: the JSON names the commit it ran from
        assert re.fullmatch("[0-9a-f]{40}", source["commit"])
    barrier, unshaped = (next(r for r in report["rows"] if r["method"] == m) for m in ("casf-barrier", "none"))
    assert barrier["mpd"] == 0.0 and barrier["int_violation"] == 0.0 and unshaped["mpd"] > 0.0  # the obstacle is in the way
    assert "masked F.D. vs unshaped SFP" in done.stdout and "below the CBF-QP's from the same start (paired)" in done.stdout
    cbf = next(r for r in report["rows"] if r["method"] == "cbf")["masked_frechet_per_start"]
    for row in report["rows"]:  # the mean is over the starts listed; the paired count compares them start by start
        per_start = row["masked_frechet_per_start"]
        assert len(per_start) == row["starts"] and np.nanmean(per_start) == pytest.approx(row["masked_frechet"])
        assert row["starts_below_cbf"] == sum(a < b for a, b in zip(per_start, cbf))
    assert next(r for r in report["rows"] if r["method"] == "cbf")["starts_below_cbf"] == 0
    assert (tmp_path / "plots" / "lasa_Sshape.png").stat().st_size > 10_000
    saved = np.load(tmp_path / "t.npz")
    assert {"Sshape/ground_truth", "Sshape/none", "Sshape/casf-barrier"} <= set(saved.files)


@pytest.mark.parametrize("budget", [0.0, -1.0, float("nan")])
def test_a_time_budget_must_be_positive_seconds(budget):
    config = tiny_config(steps=2)
    obs, actions = line_demos()
    policy = StreamingFlowPolicy(config)
    policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
    with pytest.raises(ValueError, match="time_budget must be a positive number of seconds"):
        train_policy(policy, make_windows(obs, actions, 2, 6), progress=False, time_budget=budget)


def test_resume_refuses_another_runs_state(tmp_path):
    """A train_state of another task or config is refused; the same run may be extended (more steps)."""
    obs, actions = line_demos()

    def train(config, notes, resume):
        policy = StreamingFlowPolicy(config)
        policy.fit_normalizers(torch.cat(obs), torch.cat(actions))
        return train_policy(policy, make_windows(obs, actions, 2, 6), tmp_path, resume=resume, progress=False, notes=notes)

    train(tiny_config(steps=4), {"robot": "ur5e", "task": "saw"}, False)
    with pytest.raises(ValueError, match="written by another run \\(task: 'saw', not 'hammer'\\)"):
        train(tiny_config(steps=8), {"robot": "ur5e", "task": "hammer"}, True)
    with pytest.raises(ValueError, match="written with another config \\(lr: 0.003, not 0.001\\)"):
        train(tiny_config(steps=8, lr=1e-3), {"robot": "ur5e", "task": "saw"}, True)
    assert train(tiny_config(steps=8), {"robot": "ur5e", "task": "saw"}, True).steps == 8  # extended
    state = tmp_path / "train_state.json"
    meta = json.loads(state.read_text())
    for bad in ({k: v for k, v in meta.items() if k != "step"}, {**meta, "losses": 5}, {**meta, "step": -100}):
        state.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match="bad training state"):
            train(tiny_config(steps=8), {"robot": "ur5e", "task": "saw"}, True)


def test_an_ensemble_streams_the_euler_integration_of_its_members_mean_velocity():
    """v̄ = ½ (v_0 + v_1), each member with its own normalisers; an ensemble of one is the member itself."""
    from casf.policy import PolicyEnsemble

    config = tiny_config(steps=20, steps_per_action=2, integrator="euler")
    first, second = trained(config)[1].policy, trained(replace(config, seed=1))[1].policy
    second.action_normalizer.lo += 0.05  # members may normalise differently: the mean is in physical units
    obs, start = torch.tensor([[[0.1, 0.0], [0.13, 0.02]]]), torch.tensor([[0.13, 0.02]])
    torch.testing.assert_close(PolicyEnsemble([first]).predict(obs, start), first.predict(obs, start), rtol=0, atol=0)
    ensemble = PolicyEnsemble([first, second])
    dt = 1.0 / ((config.pred_horizon - 1) * config.steps_per_action)
    a, t, expected = start, 0.0, []
    with torch.no_grad():
        mean = lambda a, t: 0.5 * (first.velocity(a, t, first.obs_normalizer.normalize(obs))  # noqa: E731
                                   + second.velocity(a, t, second.obs_normalizer.normalize(obs)))
        for _ in range(config.action_horizon):
            for _ in range(config.steps_per_action):
                a, t = a + dt * mean(a, t), t + dt
            expected.append(a)
    streamed = ensemble.predict(obs, start)
    torch.testing.assert_close(streamed, torch.stack(expected, 1), rtol=1e-6, atol=1e-7)
    assert not torch.allclose(streamed, first.predict(obs, start), atol=1e-4)  # the second member moves it
    ensemble.reset()
    first_action = ensemble.act(obs[:, 1], start)  # the closed-loop controller on the same field (history: obs[:, 1] twice)
    assert torch.equal(first_action, ensemble.predict(obs[:, [1, 1]], start)[:, 0])


def test_an_ensemble_refuses_members_that_do_not_share_the_contract():
    from casf.policy import PolicyEnsemble

    with pytest.raises(ValueError, match="at least one member"):
        PolicyEnsemble([])
    members = [StreamingFlowPolicy(tiny_config()), StreamingFlowPolicy(tiny_config(action_horizon=4))]
    with pytest.raises(ValueError, match="member 1 has action_horizon = 4, member 0 has 3"):
        PolicyEnsemble(members)
