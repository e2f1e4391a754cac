"""PushT benchmark end to end on a tiny policy: windows, training with a time budget, every method on 3 episodes."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

DATA = os.environ.get("CASF_PUSHT_ZARR", "")
pytestmark = pytest.mark.skipif(not Path(DATA).exists(), reason="CASF_PUSHT_ZARR is not set to the PushT demonstrations")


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
    assert w["obs"].shape == (sum(len(s) for s in data.states), 2, 5) and w["action"].shape[1:] == (16, 2)
    assert torch.equal(w["action"][:, 0], w["obs"][:, -1, :2])  # ξ(0) = the current agent position
    assert torch.equal(w["action"][0, 1:], data.actions[0][:15].float())


def test_training_resumes_and_respects_a_time_budget(tiny_policy, tmp_path):
    from casf.bench.pusht import load_pusht_policy, pusht_config, train_pusht

    policy, out = tiny_policy
    loaded = load_pusht_policy(out)
    obs, start = torch.rand(2, 2, 5) * 400, torch.rand(2, 2) * 400
    assert torch.allclose(loaded.predict(obs, start), policy.predict(obs, start))
    train_pusht(DATA, tmp_path, pusht_config(hidden=64, depth=2, steps=100_000, batch_size=32), progress=False, time_budget=1.0)
    step = json.loads((tmp_path / "train_state.json").read_text())["step"]
    assert 0 < step < 100_000 and (tmp_path / "policy.safetensors").is_file()  # stopped by the budget, checkpointed
    train_pusht(DATA, tmp_path, pusht_config(hidden=64, depth=2, steps=100_000, batch_size=32), progress=False, time_budget=0.5,
                resume=True)
    assert json.loads((tmp_path / "train_state.json").read_text())["step"] > step  # resumed, went on
    with pytest.raises(FileNotFoundError, match="PushT policy not found"):
        load_pusht_policy(tmp_path / "nothing")


def test_every_method_runs_three_episodes_and_the_barrier_commands_stay_clear(tiny_policy):
    from casf.bench.pusht import PushTProtocol, pusht_handler, run_pusht
    from casf.envs.pusht import default_scenario, pixel_fields
    from casf.methods import METHODS

    policy, _ = tiny_policy
    scenario = default_scenario("circle")
    rows, episodes = run_pusht(policy, scenario, "circle", METHODS, PushTProtocol(episodes=3, max_steps=40), 0.77, log=lambda _: None)
    assert [r["method"] for r in rows] == list(METHODS)
    for r in rows:
        assert r["episodes"] == 3 and 0.0 <= r["coverage"] <= 1.0 and r["path_length"] >= 0.0
    # the barrier's commanded positions never enter the inflated obstacle (the shaped flow in pixels)
    handler = pusht_handler("casf-barrier", scenario, policy).float()
    fields = pixel_fields(scenario)
    policy.reset()
    start = torch.tensor([[380.0 - 50.0 - 15.0 - 30.0, 380.0]])  # left of the circle, 30 px clear
    obs = torch.cat([start, torch.tensor([[256.0, 300.0, 0.5]])], -1)
    actions = torch.stack([policy.act(obs, start, handler) for _ in range(16)])
    assert min(f(actions.double()).min().item() for f in fields) > 0.0
    assert np.isfinite([e["coverage"] for e in episodes["casf-barrier"]]).all()
