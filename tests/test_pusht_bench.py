"""PushT benchmark end to end on a tiny policy: windows, training with a time budget, every method on 3 episodes."""

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
import torch

DATA = os.environ.get("CASF_PUSHT_ZARR", "")
pytestmark = pytest.mark.skipif(not DATA or not Path(DATA).exists(), reason="CASF_PUSHT_ZARR is not set to the PushT demonstrations")


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    from casf.bench.pusht import pusht_config, train_pusht

    out = tmp_path_factory.mktemp("pusht")
    policy = train_pusht(DATA, out, pusht_config(hidden=64, depth=2, steps=60, warmup_steps=10, batch_size=64), progress=False)
    return policy, out


def test_windows_start_every_chunk_at_the_agent_position():
    from casf.bench.pusht import pusht_windows
    from casf.data.pusht import load_pusht

    data = load_pusht(DATA, episodes=[0, 1])
    w = pusht_windows(data, 2, 16)
    assert w["obs"].shape == (sum(len(s) for s in data.states), 2, 6) and w["action"].shape[1:] == (16, 2)
    assert torch.equal(w["action"][:, 0], w["obs"][:, -1, :2])  # ξ(0) = the current agent position
    assert torch.equal(w["action"][0, 1:], data.actions[0][:15].float())


def test_protocols_keep_their_own_episode_count_unless_told():
    from casf.bench.pusht import PushTProtocol, pusht_protocol

    assert (pusht_protocol("sfp").first_seed, pusht_protocol("sfp").episodes, pusht_protocol("sfp").max_steps) == (500, 100, 200)
    table1 = pusht_protocol("table1")
    assert (table1.first_seed, table1.episodes, table1.max_steps) == (100_000, 50, 300)
    assert pusht_protocol("sfp", 7).episodes == 7 and pusht_protocol("sfp", 7).first_seed == 500
    assert pusht_protocol("sfp", first_seed=1000) == PushTProtocol(first_seed=1000, episodes=100, max_steps=200)
    with pytest.raises(ValueError, match="first_seed must be a non-negative integer"):
        pusht_protocol("table1", first_seed=-1)
    with pytest.raises(ValueError, match="unknown PushT protocol"):
        pusht_protocol("dp")


def test_state_features_are_continuous_where_the_angle_wraps():
    from casf.bench.pusht import state_features

    state = torch.tensor([[100.0, 200.0, 300.0, 400.0, 1e-3], [100.0, 200.0, 300.0, 400.0, 2 * torch.pi - 1e-3]], dtype=torch.float64)
    features = state_features(state)
    assert features.shape == (2, 6) and torch.equal(features[:, :4], state[:, :4])
    assert (features[0] - features[1]).abs().max() < 3e-3  # raw θ differs by ≈ 2π for these two almost equal blocks
    assert torch.allclose(features[:, 4] ** 2 + features[:, 5] ** 2, torch.ones(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="a PushT state has 5 values"):
        state_features(state[:, :4])


def test_training_resumes_and_respects_a_time_budget(tiny_policy, tmp_path):
    from casf.bench.pusht import load_pusht_policy, pusht_config, train_pusht

    policy, out = tiny_policy
    loaded = load_pusht_policy(out)
    obs, start = torch.rand(2, 2, 6) * 400, torch.rand(2, 2) * 400
    assert torch.allclose(loaded.predict(obs, start), policy.predict(obs, start))
    train_pusht(DATA, tmp_path, pusht_config(hidden=64, depth=2, steps=100_000, batch_size=32), progress=False, time_budget=1.0)
    step = json.loads((tmp_path / "train_state.json").read_text())["step"]
    assert 0 < step < 100_000 and (tmp_path / "policy.safetensors").is_file()  # stopped by the budget, checkpointed
    train_pusht(DATA, tmp_path, pusht_config(hidden=64, depth=2, steps=100_000, batch_size=32), progress=False, time_budget=0.5,
                resume=True)
    assert json.loads((tmp_path / "train_state.json").read_text())["step"] > step  # resumed, went on
    with pytest.raises(FileNotFoundError, match="PushT policy not found"):
        load_pusht_policy(tmp_path / "nothing")


def test_the_command_line_checks_the_policy_kind_and_the_protocol(tiny_policy, capsys):
    from casf.cli import main

    for argv, message in (([f"--policy={tiny_policy[1]}", "--obs", "image"], "is a state policy, not image"),
                          (["--policy=p", "--protocol", "sfp", "--scenario", "circle"], "--protocol sfp runs the bare policy")):
        with pytest.raises(SystemExit) as exit_info:
            main(["bench", "pusht", *argv, "--episodes", "1"])
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_info.value.code == 2 and len(err) == 1 and message in err[0], err


def test_a_margin_that_leaves_no_room_is_refused_before_any_episode(tiny_policy, monkeypatch):
    import casf.bench.pusht as bench
    from casf.envs.pusht import default_scenario

    policy, _ = tiny_policy
    monkeypatch.setattr(bench, "rollout_episodes", lambda *a, **k: pytest.fail("an episode ran before the margin was checked"))
    protocol = bench.PushTProtocol(episodes=1, max_steps=2)
    # the bounds [40, 472]² less the agent's 15 px leave at most 201 px of clearance, at the table's centre
    for scenario, margin in (("circle", 1e9), ("bounds", 202.0)):
        with pytest.raises(ValueError, match=re.escape(f"margin {margin:g} px leaves no point of the table clear")):
            bench.run_pusht(policy, default_scenario(scenario), scenario, ["none", "casf-barrier"], protocol, 0.77,
                            margin_px=margin, log=lambda _: None)
    assert bench.pusht_handler("casf-barrier", default_scenario("bounds"), policy, margin_px=200.0) is not None


def test_every_method_runs_three_episodes_and_the_barrier_commands_stay_clear(tiny_policy):
    from casf.bench.pusht import PushTProtocol, paired_comparisons, pusht_handler, run_pusht
    from casf.envs.pusht import default_scenario, pixel_fields
    from casf.eval.stats import format_paired, paired_difference, wilson_interval
    from casf.methods import METHODS

    policy, _ = tiny_policy
    scenario = default_scenario("circle")
    rows, episodes = run_pusht(policy, scenario, "circle", METHODS, PushTProtocol(episodes=3, max_steps=40), 0.77, log=lambda _: None)
    assert [r["method"] for r in rows] == list(METHODS)
    for r in rows:
        assert r["episodes"] == 3 and 0.0 <= r["coverage"] <= 1.0 and r["path_length"] > 0.0  # every method moved the agent
    # the barrier's commanded positions never enter the inflated obstacle (the shaped flow in pixels)
    # Starts 0.5 px outside the inflated circle (50 + 15 px) all round it: whichever way the policy moves, some
    # unshaped commands enter; the barrier's never do.
    fields = pixel_fields(scenario)
    angle = torch.arange(16, dtype=torch.float64) * (2 * torch.pi / 16)
    start = torch.tensor([380.0, 380.0], dtype=torch.float64) + 65.5 * torch.stack([angle.cos(), angle.sin()], -1)  # (16, 2)
    block = torch.tensor([256.0, 300.0, 0.5 ** 0.5, 0.5 ** 0.5], dtype=torch.float64).expand(16, 4)
    obs = torch.cat([start, block], -1).float()
    clearance = {}
    for method in ("none", "casf-barrier", "casf-directional"):
        handler = None if method == "none" else pusht_handler(method, scenario, policy)  # float64, as the benchmark shapes
        policy.reset()
        actions = torch.stack([policy.act(obs, start, handler) for _ in range(16)])  # (16 steps, 16 starts, 2)
        clearance[method] = min(f(actions).min().item() for f in fields)
        assert actions.dtype == torch.float64
    assert clearance["none"] < 0.0 < min(clearance["casf-barrier"], clearance["casf-directional"]), clearance
    assert all(r["min_command_clearance"] >= 0.0 for r in rows if r["method"] in ("cbf", "casf-barrier", "casf-directional"))
    assert np.isfinite([e["coverage"] for e in episodes["casf-barrier"]]).all()
    # intervals and per-episode values in every row; every CASF variant against every baseline, on the same seeds
    for r in rows:
        assert r["success_ci95"] == list(wilson_interval(sum(e["success"] for e in episodes[r["method"]]), 3))
        assert r["per_episode"]["success"] == [e["success"] for e in episodes[r["method"]]]
    pairs = paired_comparisons(rows)
    assert {(p["method"], p["against"]) for p in pairs} == {(m, b) for m in ("casf", "casf-barrier", "casf-directional")
                                                            for b in ("none", "projection", "cbf")}
    for p in pairs:
        a, b = (np.mean([e["success"] for e in episodes[k]]) for k in (p["method"], p["against"]))
        assert p["success_difference"] == pytest.approx(a - b)
        d = paired_difference([e["success"] for e in episodes[p["method"]]], [e["success"] for e in episodes[p["against"]]])
        assert p["success_difference_ci95"] == [d["lo"], d["hi"]] and p["success_difference"] == d["difference"]
    assert "casf-barrier − cbf" in format_paired(pairs)
    shuffled = [{**r, "per_episode": {k: v[::-1] for k, v in r["per_episode"].items()}} if r["method"] == "cbf" else r for r in rows]
    with pytest.raises(ValueError, match="different seeds"):
        paired_comparisons(shuffled)


def test_image_encoder_runs_on_real_frames_and_round_trips(tmp_path):
    from casf.bench.pusht import IMAGE_FEATURES, pusht_config, pusht_windows
    from casf.data.pusht import load_pusht
    from casf.policy import StreamingFlowPolicy, load_policy, save_policy
    from casf.policy.vision import random_crops

    data = load_pusht(DATA, episodes=[0], images=True)
    w = pusht_windows(data, 2, 16, "image")
    assert w["obs"].dtype == torch.int16 and w["obs"].shape[-1] == IMAGE_FEATURES
    assert torch.equal(w["obs"][5, -1, 2:].reshape(96, 96, 3), data.images[0][5].to(torch.int16))  # the frame, channels last
    state = data.states[0][5]  # the auxiliary target: the block pose of every history step, x, y in [−1, 1]
    assert torch.allclose(w["aux"][5, -1].double(), torch.stack([state[2] / 256 - 1, state[3] / 256 - 1, state[4].cos(), state[4].sin()]))
    assert w["aux"].shape == (w["obs"].shape[0], 2, 4) and w["aux"].abs().max() <= 1.0
    policy = StreamingFlowPolicy(pusht_config("image", hidden=32, depth=1, aux_dim=4))
    lo = torch.cat([torch.tensor([12.0, 25.0]), torch.zeros(IMAGE_FEATURES - 2)])
    hi = torch.cat([torch.tensor([511.0, 511.0]), torch.full((IMAGE_FEATURES - 2,), 255.0)])
    policy.fit_normalizers(torch.stack([lo, hi]), torch.cat(data.actions).float())
    batch = {key: value[:8] for key, value in w.items()}
    loss = policy.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    assert policy.net.encoder.aux.weight.grad.abs().sum() > 0  # the head learns from the block pose
    no_aux = policy.loss({"obs": batch["obs"], "action": batch["action"]} | {"aux": batch["aux"] + 10.0})
    assert no_aux > loss + 50.0  # the auxiliary error is in the loss
    with pytest.raises(ValueError, match="aux"):
        policy.loss({"obs": batch["obs"], "action": batch["action"]})
    policy.eval()
    obs = w["obs"][:3].float()
    actions = policy.predict(obs, obs[:, -1, :2])
    assert actions.shape == (3, 8, 2) and torch.isfinite(actions).all()
    assert torch.equal(load_policy(save_policy(policy, tmp_path / "p.safetensors")).predict(obs, obs[:, -1, :2]), actions)
    crops = random_crops(torch.arange(2 * 3 * 10 * 10.0).reshape(2, 3, 10, 10), 4, torch.Generator().manual_seed(0))
    assert crops.shape == (2, 3, 4, 4) and crops[0, 0, 0, 1] - crops[0, 0, 0, 0] == 1  # contiguous windows


def test_the_pictures_show_every_methods_first_episode(tiny_policy, tmp_path):
    """`casf bench pusht --plots DIR --video`: a panel per method of its first episode, and that episode re-run as a GIF."""
    import imageio.v3 as iio

    from casf.bench.pusht import PushTProtocol, run_pusht
    from casf.envs.pusht import default_scenario
    from casf.plots.pusht_figure import plot_pusht_rollouts, write_rollout_gifs

    policy, _ = tiny_policy
    scenario, protocol, methods = default_scenario("circle"), PushTProtocol(episodes=1, max_steps=6), ["none", "casf-barrier"]
    rows, episodes = run_pusht(policy, scenario, "circle", methods, protocol, 0.77, log=lambda _: None)
    figure = iio.imread(plot_pusht_rollouts(episodes, scenario, tmp_path / "figs" / "pusht_circle.png", rows))
    assert figure.ndim == 3 and figure.std() > 5  # drawn, not blank
    gifs = write_rollout_gifs(policy, episodes, scenario, methods, tmp_path / "figs", "circle", protocol, 0.77)
    assert [g.name for g in gifs] == ["pusht_circle_none.gif", "pusht_circle_casf-barrier.gif"]
    frames = iio.imread(gifs[1], index=None)  # (T, H, W, C): the re-run episode, 4× upscaled
    assert frames.shape[0] == episodes["casf-barrier"][0]["steps"] + 1 and frames.shape[1] % 4 == 0
